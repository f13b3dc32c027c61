//! `quarry localize`: where were these images taken? A trained network's descriptors of a
//! database store (PCA-whitened as `quarry eval` does, computed once per store and weights and
//! cached beside the checkpoint) against query images (a store, or a folder of plain images),
//! exact nearest neighbours; the top-1's position is the estimate. Writes CSV or JSON.

use std::io::Write;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use tch::{Device, Kind, Tensor};

use crate::cli::{DatabaseImages, LocalizeArgs, QueryImages};
use crate::eval_cmd::{pca_ids, Whitening};
use quarry_store::{codec, RgbImage, Split, Store};
use quarry_trainer::Network;

/// An image the network could not see: which, and why.
struct Failed {
    name: String,
    reason: String,
}

/// Descriptors (rows of a tensor) of the images `load(i)` gives for i in 0..n, resized to
/// `size` where needed, `batch` at a time; images that fail to load are listed, not embedded.
/// Returns the descriptors and the indices they belong to.
fn describe(
    net: &Network,
    n: usize,
    size: (u32, u32),
    batch: usize,
    what: &str,
    load: &(dyn Fn(usize) -> Result<RgbImage, (String, String)> + Sync),
) -> Result<(Tensor, Vec<usize>, Vec<Failed>)> {
    let (w, h) = size;
    let pb = crate::progress::bar(n as u64, what);
    let (mut rows, mut kept, mut failed) = (Vec::new(), Vec::new(), Vec::new());
    for lo in (0..n).step_by(batch.max(1)) {
        let chunk = lo..(lo + batch.max(1)).min(n);
        let mut px = Vec::with_capacity(chunk.len() * (w * h * 3) as usize);
        let mut idx = Vec::with_capacity(chunk.len());
        for i in chunk.clone() {
            match load(i) {
                Ok(img) => {
                    let img = if (img.width, img.height) == (w, h) { img } else { codec::resize(&img, w, h) };
                    px.extend_from_slice(&img.pixels);
                    idx.push(i);
                }
                Err((name, reason)) => failed.push(Failed { name, reason }),
            }
        }
        if !idx.is_empty() {
            let t = Tensor::from_slice(&px).view([idx.len() as i64, h as i64, w as i64, 3]);
            rows.push(tch::no_grad(|| net.forward(&t)).to_device(Device::Cpu).to_kind(Kind::Float));
            kept.extend(idx);
        }
        pb.inc(chunk.len() as u64);
    }
    pb.finish_and_clear();
    if rows.is_empty() {
        bail!("none of the {n} {what} images could be decoded");
    }
    Ok((Tensor::cat(&rows, 0), kept, failed))
}

/// A store image by id, as [`describe`] loads it.
fn store_image(store: &Store, label: &str, id: u64) -> Result<RgbImage, (String, String)> {
    store.decode(id).map_err(|e| (format!("{label} image {id}"), e.to_string()))
}

/// CRC-32C of a file's bytes, streamed.
fn file_crc(path: &Path) -> Result<u32> {
    let mut f = std::fs::File::open(path).with_context(|| format!("reading {}", path.display()))?;
    let mut buf = vec![0u8; 1 << 20];
    let mut crc = 0u32;
    loop {
        let n = std::io::Read::read(&mut f, &mut buf).with_context(|| format!("reading {}", path.display()))?;
        if n == 0 {
            return Ok(crc);
        }
        crc = crc32c::crc32c_append(crc, &buf[..n]);
    }
}

/// What the cached database descriptors depend on: the store's manifest and index (every
/// record's position, offset and length), the weights, and the settings that shape them.
fn cache_key(store: &Store, weights: &Path, images: DatabaseImages, args: &LocalizeArgs) -> Result<String> {
    let dir = store.dir();
    let (manifest, index) = (file_crc(&dir.join("manifest.toml"))?, file_crc(&dir.join("index.bin"))?);
    let pixels = std::fs::metadata(dir.join("images.bin")).map(|m| m.len()).unwrap_or(0);
    let store_crc = crc32c::crc32c_append(crc32c::crc32c_append(manifest, &index.to_le_bytes()), &pixels.to_le_bytes());
    Ok(format!("{store_crc:08x}-{:08x}-{images:?}-d{}-p{}", file_crc(weights)?, args.dim, args.pca_images)
        .to_lowercase())
}

/// The database: whitened descriptors of its images, their ids and the whitening, loaded from
/// the cache beside the checkpoint when store and weights are the same, else computed and saved.
struct Database {
    ids: Vec<u64>,
    rows: Tensor,
    white: Whitening,
    failed: Vec<Failed>,
}

impl Database {
    fn load(path: &Path, key: &str) -> Option<Self> {
        let named = Tensor::read_safetensors(path).ok()?;
        let get = |name: &str| named.iter().find(|(n, _)| n == name).map(|(_, t)| t.shallow_clone());
        let stored_key = Vec::<u8>::try_from(get("key")?).ok()?;
        if stored_key != key.as_bytes() {
            return None;
        }
        let ids = Vec::<i64>::try_from(get("ids")?).ok()?.into_iter().map(|i| i as u64).collect();
        Some(Self {
            ids,
            rows: get("rows")?,
            white: Whitening::from_parts(get("mean")?, get("w")?),
            failed: Vec::new(),
        })
    }

    /// Written to a temporary file, fsynced, renamed: a killed run leaves no half file.
    fn save(&self, path: &Path, key: &str) -> Result<()> {
        let dir = path.parent().expect("a file in a folder");
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        let tmp = path.with_extension("tmp");
        let ids: Vec<i64> = self.ids.iter().map(|&i| i as i64).collect();
        let (mean, w) = self.white.parts();
        let tensors = [
            ("key", Tensor::from_slice(key.as_bytes())),
            ("ids", Tensor::from_slice(&ids)),
            ("rows", self.rows.shallow_clone()),
            ("mean", mean.shallow_clone()),
            ("w", w.shallow_clone()),
        ];
        Tensor::write_safetensors(&tensors, &tmp).with_context(|| format!("writing {}", tmp.display()))?;
        std::fs::File::open(&tmp).and_then(|f| f.sync_all()).with_context(|| format!("fsync {}", tmp.display()))?;
        std::fs::rename(&tmp, path).with_context(|| format!("renaming {} into place", tmp.display()))?;
        std::fs::File::open(dir).and_then(|f| f.sync_all()).ok();
        Ok(())
    }
}

/// The database image ids `images` selects in `store`.
fn database_ids(store: &Store, images: DatabaseImages) -> Result<(Vec<u64>, DatabaseImages)> {
    let e = store.entries();
    let reference: Vec<u64> = e.iter().filter(|e| e.split == Split::Reference as u8).map(|e| e.image_id).collect();
    let picked = match images {
        DatabaseImages::Auto if !reference.is_empty() => DatabaseImages::Reference,
        DatabaseImages::Auto => DatabaseImages::All,
        other => other,
    };
    let ids = match picked {
        DatabaseImages::Reference => reference,
        _ => e.iter().map(|e| e.image_id).collect(),
    };
    if ids.is_empty() {
        bail!("{}: no {picked:?} images to localize against", store.dir().display());
    }
    Ok((ids, picked))
}

/// One query's answer.
#[derive(serde::Serialize)]
struct Answer {
    query: String,
    /// The top-1's position: easting, northing (m), yaw (rad).
    estimate: [f64; 3],
    /// Where the query was taken, when known (a query store).
    truth: Option<[f64; 3]>,
    /// Distance between estimate and truth, metres.
    error_m: Option<f64>,
    top: Vec<Neighbour>,
}

#[derive(serde::Serialize)]
struct Neighbour {
    id: u64,
    easting: f64,
    northing: f64,
    yaw: f64,
    /// Squared distance of the whitened, L2-normalised descriptors (0..4).
    distance: f32,
}

fn csv_field(s: &str) -> String {
    if s.contains([',', '"', '\n']) {
        format!("\"{}\"", s.replace('"', "\"\""))
    } else {
        s.to_string()
    }
}

fn write_answers(answers: &[Answer], out: &Path) -> Result<()> {
    let mut text = Vec::new();
    if out.extension().is_some_and(|e| e.eq_ignore_ascii_case("json")) {
        serde_json::to_writer_pretty(&mut text, answers)?;
        text.push(b'\n');
    } else {
        writeln!(text, "query,rank,db_id,db_easting,db_northing,db_yaw,distance,query_easting,query_northing,error_m")?;
        for a in answers {
            for (r, n) in a.top.iter().enumerate() {
                let (qe, qn) = a
                    .truth
                    .map_or((String::new(), String::new()), |t| (format!("{:.3}", t[0]), format!("{:.3}", t[1])));
                let err = if r == 0 { a.error_m.map(|e| format!("{e:.3}")).unwrap_or_default() } else { String::new() };
                writeln!(
                    text,
                    "{},{},{},{:.3},{:.3},{:.4},{:.6},{qe},{qn},{err}",
                    csv_field(&a.query),
                    r + 1,
                    n.id,
                    n.easting,
                    n.northing,
                    n.yaw,
                    n.distance
                )?;
            }
        }
    }
    if let Some(dir) = out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    quarry_store::writer::write_atomic(out, &text).with_context(|| format!("writing {}", out.display()))?;
    Ok(())
}

/// The plain images of a folder (jpg, jpeg, png), sorted by name.
fn folder_images(dir: &Path) -> Result<Vec<PathBuf>> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(dir)
        .with_context(|| format!("reading the image folder {}", dir.display()))?
        .flatten()
        .map(|e| e.path())
        .filter(|p| {
            p.is_file()
                && p.extension()
                    .and_then(|e| e.to_str())
                    .is_some_and(|e| ["jpg", "jpeg", "png"].contains(&e.to_ascii_lowercase().as_str()))
        })
        .collect();
    v.sort();
    if v.is_empty() {
        bail!("{} holds no .jpg, .jpeg or .png images", dir.display());
    }
    Ok(v)
}

/// The store a folder of images with positions (`csv` over `root`) becomes: imported once into
/// `dir/store-<key>`, keyed by the CSV's bytes and each listed image's size and time.
fn csv_database(csv: &Path, root: &Path, dir: &Path) -> Result<PathBuf> {
    let (items, parts, report) = quarry_import::csv_import::read(csv, root, Some(Split::Train))
        .with_context(|| format!("reading the database list {}", csv.display()))?;
    if items.is_empty() {
        bail!("{}: no images to build the database from ({})", csv.display(), report);
    }
    let mut key = file_crc(csv)?;
    for it in &items {
        let m = std::fs::metadata(&it.path).ok();
        let stamp = m.map(|m| (m.len(), m.modified().ok().and_then(|t| t.duration_since(std::time::UNIX_EPOCH).ok())));
        key = crc32c::crc32c_append(key, format!("{}:{stamp:?}", it.path.display()).as_bytes());
    }
    let out = dir.join(format!("store-{key:08x}"));
    // SAFETY: a store this command built and nothing else modifies.
    if unsafe { Store::open(&out) }.is_ok() {
        eprintln!("database: {} imported before, into {}", csv.display(), out.display());
        return Ok(out);
    }
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let opts = quarry_import::ImportOptions {
        out: out.clone(),
        encode: quarry_store::EncodeOptions::default(),
        longer_side: 240,
        resume: false,
        source: format!("quarry localize --database-csv {}", csv.display()),
    };
    let pb = crate::progress::bar(items.len() as u64, "importing the database");
    let report = quarry_import::pipeline::write_store(
        &items,
        parts,
        &opts,
        report,
        &quarry_import::pipeline::load_rgb,
        &|done, _| pb.set_position(done),
    )
    .with_context(|| format!("importing {} into {}", csv.display(), out.display()))?;
    pb.finish_and_clear();
    eprintln!("database: {} imported into {}: {report}", csv.display(), out.display());
    Ok(out)
}

/// `quarry localize`.
pub fn run(args: &LocalizeArgs) -> Result<()> {
    if args.k == 0 {
        bail!("--k 0: ask for at least one neighbour");
    }
    tch::set_num_threads(args.threads.max(1) as i32);
    let device = quarry_trainer::device::choose(&args.device).map_err(anyhow::Error::msg)?;
    let ckpt = crate::eval_cmd::resolve_checkpoint(&args.checkpoint)?;
    let database = match (&args.database, &args.database_csv, &args.database_root) {
        (Some(d), _, _) => d.clone(),
        (None, Some(csv), Some(root)) => csv_database(csv, root, &ckpt.join("localize"))?,
        _ => bail!("give the database as --database STORE, or --database-csv FILE --database-root DIR"),
    };
    let db_store = crate::open_store(&database)?;
    let crate::eval_cmd::Loaded { net, step, size: trained_at } = crate::eval_cmd::load_checkpoint(&ckpt, device)?;
    let (ids, picked) = database_ids(&db_store, args.database_images)?;
    let first = db_store.entry(ids[0]).map_err(|e| anyhow::anyhow!("{}: {e}", database.display()))?;
    // Every image at the size the network trained at (else the database's own).
    let size = trained_at.unwrap_or((first.width as u32, first.height as u32));
    let key = cache_key(&db_store, &ckpt.join("weights.safetensors"), picked, args)?;
    let cached = ckpt.join("localize").join(format!("database-{key}.safetensors"));
    let db = match Database::load(&cached, &key) {
        Some(db) => {
            eprintln!("database: {} images, descriptors reused from {}", db.ids.len(), cached.display());
            db
        }
        None => {
            if cached.exists() {
                tracing::warn!(path = %cached.display(), "cached database descriptors unreadable; computing them again");
            }
            let pca = pca_ids(&db_store, args.pca_images);
            let pca = if pca.len() >= 2 { pca } else { ids.clone() };
            let (p, _, _) =
                describe(&net, pca.len(), size, args.batch, "PCA images", &|i| store_image(&db_store, "PCA", pca[i]))?;
            let white = Whitening::fit(&p, args.dim as i64)?;
            let (raw, kept, failed) = describe(&net, ids.len(), size, args.batch, "database", &|i| {
                store_image(&db_store, "database", ids[i])
            })?;
            let db = Database { ids: kept.iter().map(|&i| ids[i]).collect(), rows: white.apply(&raw), white, failed };
            db.save(&cached, &key)?;
            eprintln!(
                "database: {} images ({:?} of {}), descriptors computed with checkpoint step {step} and saved to {}",
                db.ids.len(),
                picked,
                database.display(),
                cached.display()
            );
            db
        }
    };
    for f in &db.failed {
        eprintln!("warning: {} could not be decoded ({}); it is left out of the database", f.name, f.reason);
    }
    // The queries: names, positions when known, descriptors.
    let (names, truth, q, failed) = match (&args.queries, &args.images) {
        (Some(dir), None) => {
            let qs = crate::open_store(dir)?;
            let split = match args.query_images {
                QueryImages::Query => Some(Split::Query),
                QueryImages::Test => Some(Split::Test),
                QueryImages::All => None,
            };
            let qids: Vec<u64> =
                qs.entries().iter().filter(|e| split.is_none_or(|s| e.split == s as u8)).map(|e| e.image_id).collect();
            if qids.is_empty() {
                bail!("{}: no {:?} images to localize", dir.display(), args.query_images);
            }
            let (raw, kept, failed) =
                describe(&net, qids.len(), size, args.batch, "queries", &|i| store_image(&qs, "query", qids[i]))?;
            let entries = qs.entries();
            let names: Vec<String> = kept.iter().map(|&i| qids[i].to_string()).collect();
            let truth = kept
                .iter()
                .map(|&i| {
                    let e = &entries[qids[i] as usize];
                    Some([e.easting, e.northing, e.yaw])
                })
                .collect();
            (names, truth, raw, failed)
        }
        (None, Some(dir)) => {
            let files = folder_images(dir)?;
            let (raw, kept, failed) = describe(&net, files.len(), size, args.batch, "queries", &|i| {
                quarry_import::pipeline::load_rgb(&files[i]).map_err(|e| (files[i].display().to_string(), e))
            })?;
            let names: Vec<String> =
                kept.iter().map(|&i| files[i].file_name().unwrap().to_string_lossy().into_owned()).collect();
            (names, vec![None; kept.len()], raw, failed)
        }
        _ => bail!("give the queries as --queries STORE or --images DIR"),
    };
    for f in &failed {
        eprintln!("warning: {} could not be decoded ({}); no answer for it", f.name, f.reason);
    }
    let q = db.white.apply(&q);
    let k = args.k.min(db.ids.len());
    let entries = db_store.entries();
    let mut answers = Vec::with_capacity(names.len());
    let mut at = 0usize;
    // Unit rows: squared distance = 2 - 2 cos; the k most similar, a block of queries at a time.
    for block in q.split(1024, 0) {
        let (sim, idx) = block.matmul(&db.rows.transpose(0, 1)).topk(k as i64, 1, true, true);
        let sim = Vec::<f32>::try_from(sim.flatten(0, 1))?;
        let idx = Vec::<i64>::try_from(idx.flatten(0, 1))?;
        for r in 0..block.size()[0] as usize {
            let top: Vec<Neighbour> = (0..k)
                .map(|j| {
                    let id = db.ids[idx[r * k + j] as usize];
                    let e = &entries[id as usize];
                    Neighbour {
                        id,
                        easting: e.easting,
                        northing: e.northing,
                        yaw: e.yaw,
                        distance: (2.0 - 2.0 * sim[r * k + j]).max(0.0),
                    }
                })
                .collect();
            let estimate = [top[0].easting, top[0].northing, top[0].yaw];
            let truth: Option<[f64; 3]> = truth[at];
            let error_m = truth.map(|t| (t[0] - estimate[0]).hypot(t[1] - estimate[1]));
            answers.push(Answer { query: names[at].clone(), estimate, truth, error_m, top });
            at += 1;
        }
    }
    write_answers(&answers, &args.out)?;
    let mut errors: Vec<f64> = answers.iter().filter_map(|a| a.error_m).collect();
    print!("{} queries localized against {} database images", answers.len(), db.ids.len());
    if !failed.is_empty() {
        print!(", {} could not be decoded", failed.len());
    }
    if !errors.is_empty() {
        errors.sort_by(f64::total_cmp);
        let within = |m: f64| 100.0 * errors.iter().filter(|&&e| e <= m).count() as f64 / errors.len() as f64;
        print!(
            "; error median {:.1} m, within 5 / 10 / 25 m: {:.1} / {:.1} / {:.1} %",
            errors[errors.len() / 2],
            within(5.0),
            within(10.0),
            within(25.0)
        );
    }
    println!("\nresults: {}", args.out.display());
    Ok(())
}
