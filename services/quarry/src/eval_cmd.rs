//! `quarry eval`: the paper's table for a store. Extracts descriptors of the reference and
//! query traversals, PCA-whitens network descriptors to 256-d (fitted on up to 5000 train
//! images, then L2-normalised), retrieves with exact nearest neighbour and prints % of queries
//! whose top-1 reference is within 5 / 10 / 15 m (0.5 / 1 / 1.5 m for COLD-like stores) per
//! query condition, the cross-condition mean and the ground-truth upper bound. Rows for raw
//! pixels, an untrained network and any number of checkpoints sit side by side. Writes the
//! table as JSON and an accuracy-versus-threshold plot.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use tch::{Device, Kind, Tensor};

use crate::cli::{EvalArgs, EvalSplit};
use crate::store_cmd::{raw_pixel_descriptors, QuerySet};
use quarry_eval::AccuracyTable;
use quarry_store::{Split, Store};
use quarry_trainer::{Arch, Network};

/// A PCA-whitening fitted on training descriptors.
pub struct Whitening {
    mean: Tensor,
    w: Tensor,
}

impl Whitening {
    /// Fits `k` components on rows of `x` (n × D, f32): the covariance's eigenvectors when
    /// D ≤ n, else the Gram matrix's (the same components, at n × n cost).
    pub fn fit(x: &Tensor, k: i64) -> Result<Self> {
        let x = x.to_kind(Kind::Double);
        let (n, d) = (x.size()[0], x.size()[1]);
        if n < 2 {
            bail!("PCA needs at least 2 training descriptors, got {n}");
        }
        let k = k.min(d).min(n - 1);
        let mean = x.mean_dim(0i64, true, Kind::Double);
        let xc = &x - &mean;
        let eps = 1e-9;
        let w = if d <= n {
            let cov = xc.transpose(0, 1).matmul(&xc) / (n - 1) as f64;
            let (evals, evecs) = cov.linalg_eigh("L");
            let (ev, vecs) = (evals.narrow(0, d - k, k), evecs.narrow(1, d - k, k));
            vecs / (ev.clamp_min(0.0) + eps).sqrt().unsqueeze(0)
        } else {
            let gram = xc.matmul(&xc.transpose(0, 1)) / (n - 1) as f64;
            let (evals, evecs) = gram.linalg_eigh("L");
            let (ev, u) = (evals.narrow(0, n - k, k).clamp_min(eps), evecs.narrow(1, n - k, k));
            // Covariance eigenvectors: Xcᵀ u / sqrt((n − 1) λ); whitening divides by sqrt(λ) again.
            let v = xc.transpose(0, 1).matmul(&u) / (&ev * (n - 1) as f64).sqrt().unsqueeze(0);
            v / (&ev + eps).sqrt().unsqueeze(0)
        };
        Ok(Self { mean: mean.to_kind(Kind::Float), w: w.to_kind(Kind::Float) })
    }

    /// A whitening from its mean (1 × D) and projection (D × k), as [`Whitening::parts`] gave them.
    pub fn from_parts(mean: Tensor, w: Tensor) -> Self {
        Self { mean, w }
    }

    /// The mean and the projection (to save them).
    pub fn parts(&self) -> (&Tensor, &Tensor) {
        (&self.mean, &self.w)
    }

    /// Whitened, L2-normalised rows.
    pub fn apply(&self, x: &Tensor) -> Tensor {
        let y = (x - &self.mean).matmul(&self.w);
        &y / y.norm_scalaropt_dim(2, [1i64], true).clamp_min(1e-12)
    }
}

fn to_tensor(v: Vec<f32>, n: usize) -> Tensor {
    let d = v.len() / n.max(1);
    Tensor::from_slice(&v).view([n as i64, d as i64])
}

fn to_vec(t: &Tensor) -> Vec<f32> {
    Vec::<f32>::try_from(t.to_kind(Kind::Float).flatten(0, 1)).expect("f32 tensor")
}

/// Evenly spaced train images, at most `max` (the PCA set of `quarry eval` and `quarry look`).
pub(crate) fn pca_ids(store: &Store, max: usize) -> Vec<u64> {
    let train: Vec<u64> =
        store.entries().iter().filter(|e| e.split == Split::Train as u8).map(|e| e.image_id).collect();
    let step = (train.len() as f64 / max.max(1) as f64).max(1.0);
    (0..train.len().min(max)).map(|k| train[(k as f64 * step) as usize]).collect()
}

/// A network's row: descriptors of refs, queries and the PCA set (images resized to `size`,
/// None: the store's), whitened.
fn network_row(
    net: &Network,
    store: &Store,
    set: &QuerySet,
    table: &mut AccuracyTable,
    name: &str,
    size: Option<(u32, u32)>,
    args: &EvalArgs,
) -> Result<()> {
    let queries = set.queries();
    let pca = pca_ids(store, args.pca_images);
    let total = (set.refs.len() + queries.len() + pca.len()) as u64;
    let pb = crate::progress::bar(total, "extracting");
    let extract = |ids: &[u64], offset: u64| -> Result<Tensor> {
        let v = quarry_trainer::extract::extract(net, store, ids, size, args.batch, &|n| {
            pb.set_position(offset + n as u64)
        })
        .map_err(|e| anyhow::anyhow!("extracting {name} descriptors: {e}"))?;
        Ok(to_tensor(v, ids.len()))
    };
    let p = extract(&pca, 0)?;
    let r = extract(&set.refs, pca.len() as u64)?;
    let q = extract(&queries, (pca.len() + set.refs.len()) as u64)?;
    pb.finish_and_clear();
    let white = Whitening::fit(&p, args.dim as i64)?;
    let (r, q) = (white.apply(&r), white.apply(&q));
    let dim = r.size()[1] as usize;
    set.add_row(store, table, name, &to_vec(&r), &to_vec(&q), dim);
    Ok(())
}

/// The checkpoint `path` names: itself, or the one its `latest` points to.
pub fn resolve_checkpoint(path: &Path) -> Result<PathBuf> {
    Ok(if path.join("latest").exists() { quarry_trainer::checkpoint::latest(path)? } else { path.to_path_buf() })
}

/// A trained network read from a checkpoint.
pub struct Loaded {
    /// The network with its weights.
    pub net: Network,
    /// Steps it trained.
    pub step: u64,
    /// The image size `(width, height)` it trained at, when the checkpoint records it: its
    /// descriptors are computed at that size (None: the store's).
    pub size: Option<(u32, u32)>,
}

/// Loads a checkpoint's network (its `state.json` names the architecture), its step and size.
pub fn load_checkpoint(path: &Path, device: Device) -> Result<Loaded> {
    let ckpt = resolve_checkpoint(path)?;
    let state = quarry_trainer::checkpoint::read_state(&ckpt)?;
    let mut net = Network::new(state.arch, device);
    let w = ckpt.join("weights.safetensors");
    net.vs.load(&w).with_context(|| format!("loading {}", w.display()))?;
    Ok(Loaded { net, step: state.step, size: state.input_size.map(|[w, h]| (w, h)) })
}

/// The metres between frames of a Nordland store (`quarry store import nordland`), else None.
pub fn nordland_spacing(store: &Store) -> Option<f64> {
    let m = store.manifest();
    m.mining.filter(|_| m.source.contains("import nordland")).map(quarry_import::nordland::spacing_m)
}

/// The table for `args` (also used by the demo).
pub fn evaluate(args: &EvalArgs) -> Result<AccuracyTable> {
    let store = crate::open_store(&args.store)?;
    if let (line, true) = crate::store_cmd::separation(&store) {
        eprintln!("warning: {}: {line}", args.store.display());
    }
    let set = match args.split {
        EvalSplit::Test => QuerySet::of(&store, args.max_queries),
        EvalSplit::Val => QuerySet::validation(&store, args.max_queries),
    }
    .with_context(|| {
        format!("{} has no reference traversal or no {:?} queries to evaluate", args.store.display(), args.split)
    })?
    .with_spacing(&store, args.spacing);
    let nordland = nordland_spacing(&store);
    let thresholds = match args.thresholds.as_deref() {
        Some(t) => t
            .split(',')
            .map(|x| x.trim().parse::<f64>().with_context(|| format!("threshold `{x}`")))
            .collect::<Result<Vec<_>>>()?,
        // COLD stores (indoor, metres apart) use the paper's tenfold smaller thresholds.
        None if store.manifest().source.contains("import cold") => vec![0.5, 1.0, 1.5],
        // Nordland: the same frame (strict), and ±1 frame (lenient).
        None => match nordland {
            Some(s) => vec![s / 2.0, 1.5 * s],
            None => vec![5.0, 10.0, 15.0],
        },
    };
    let (mut table, ..) = set.table(&store, &thresholds);
    // COLD's radius is tenfold smaller too, as its thresholds are.
    table.recall_m = args.recall_m.unwrap_or(match nordland {
        // Nordland's Recall@N counts the same frame only.
        Some(s) => s / 2.0,
        None if thresholds.iter().all(|&t| t < 2.0) => quarry_eval::RECALL_M / 10.0,
        None => quarry_eval::RECALL_M,
    });
    tch::set_num_threads(args.threads.max(1) as i32);
    let device = quarry_trainer::device::choose(&args.device).map_err(anyhow::Error::msg)?;
    if !args.no_raw_pixels {
        let refs = raw_pixel_descriptors(&store, &set.refs);
        let dim = refs.len() / set.refs.len().max(1);
        set.add_row(&store, &mut table, "raw pixels", &refs, &raw_pixel_descriptors(&store, &set.queries()), dim);
    }
    if let Some(arch) = &args.untrained {
        let arch = Arch::parse(arch).with_context(|| format!("--untrained {arch}: use {}", Arch::NAMES))?;
        tch::manual_seed(args.seed as i64);
        let net = Network::new(arch, device);
        network_row(&net, &store, &set, &mut table, &format!("untrained {}", arch.name()), args.size, args)?;
    }
    for (i, c) in args.checkpoint.iter().enumerate() {
        let Loaded { net, step, size } = load_checkpoint(c, device)?;
        let name = args.names.get(i).cloned().unwrap_or_else(|| format!("trained {}", net.arch.name()));
        network_row(&net, &store, &set, &mut table, &name, args.size.or(size), args)?;
        table.rows.last_mut().expect("network_row adds a row").step = step;
    }
    set.add_upper_bound(&store, &mut table);
    Ok(table)
}

/// Writes the table as JSON and an accuracy-versus-threshold plot per row (one curve per query
/// condition and the mean upper bound), under `out`: `eval-<k>-<row>.png` for every row, and
/// `eval.png` for the last one (the network being evaluated). One chart per row keeps each
/// legend to a few entries. TensorBoard scalars go beside them (see [`write_scalars`]).
/// Returns the JSON and `eval.png`.
pub fn write_outputs(table: &AccuracyTable, out: &Path) -> Result<(PathBuf, PathBuf)> {
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let json = out.join("eval.json");
    let means: Vec<serde_json::Value> = table
        .rows
        .iter()
        .map(|r| serde_json::json!({ "name": r.name, "mean": table.mean(r), "recall_mean": table.recall_mean(r) }))
        .collect();
    let v = serde_json::json!({ "table": table, "means": means });
    quarry_store::writer::write_atomic(&json, serde_json::to_string_pretty(&v)?.as_bytes())?;
    write_scalars(table, out)?;
    let upper = table.rows.iter().find(|r| r.name == "upper bound");
    let rows: Vec<_> = table.rows.iter().filter(|r| r.name != "upper bound").collect();
    anyhow::ensure!(!rows.is_empty(), "nothing to plot: the table has only the upper bound row");
    let main = out.join("eval.png");
    let ts = table.curve_thresholds();
    let at = mark_at(table);
    for (k, r) in rows.iter().enumerate() {
        let mut curves: Vec<crate::charts::Curve> = table
            .mean_conditions()
            .into_iter()
            .map(|c| crate::charts::Curve {
                name: format!("{} ({:.1}% at {at} m)", table.conditions[c], 100.0 * r.within(c, at)),
                points: ts.iter().map(|&t| (t, 100.0 * r.within(c, t))).collect(),
                marks: table.thresholds.iter().map(|&t| (t, 100.0 * r.within(c, t))).collect(),
                ..Default::default()
            })
            .collect();
        curves.push(crate::charts::Curve {
            name: format!("mean ({:.1}% at {at} m)", 100.0 * table.mean_within(r, at)),
            points: ts.iter().map(|&t| (t, 100.0 * table.mean_within(r, t))).collect(),
            marks: table.thresholds.iter().map(|&t| (t, 100.0 * table.mean_within(r, t))).collect(),
            bold: true,
            ..Default::default()
        });
        if let Some(u) = upper {
            let points = ts.iter().map(|&t| (t, 100.0 * table.mean_within(u, t))).collect();
            curves.push(crate::charts::Curve {
                name: "upper bound (mean)".into(),
                points,
                reference: true,
                ..Default::default()
            });
        }
        let chart = crate::charts::LineChart {
            title: format!("{}: top-1 reference within d", r.name),
            x_label: "distance threshold d (m); dots at the table's thresholds".into(),
            y_label: "% of queries".into(),
            curves,
            bands: vec![],
            hlines: vec![],
            y_range: Some((0.0, 100.0)),
            integer_x: false,
        };
        let slug: String =
            r.name.chars().map(|c| if c.is_ascii_alphanumeric() { c.to_ascii_lowercase() } else { '-' }).collect();
        chart.save_png(&out.join(format!("eval-{}-{}.png", k + 1, slug.trim_matches('-'))))?;
        if k + 1 == rows.len() {
            chart.save_png(&main)?;
        }
    }
    Ok((json, main))
}

/// TensorBoard scalars of the table in `out` (replacing an earlier evaluation's): for every
/// row but the upper bound, top-1 within each threshold per condition and for the mean, as
/// `eval/<row>/<condition> within <t> m`, and Recall@N as `eval/<row>/<condition> recall@<N>`,
/// at the row's training step.
pub fn write_scalars(table: &AccuracyTable, out: &Path) -> Result<()> {
    let mut tb = quarry_tensorboard::ScalarWriter::create_fresh(out)?;
    for r in table.rows.iter().filter(|r| r.name != "upper bound") {
        let row = r.name.replace('/', "-");
        let columns = (0..table.conditions.len()).filter(|&c| table.counts[c] > 0);
        for c in columns {
            for (k, t) in table.thresholds.iter().enumerate() {
                tb.scalar(&format!("eval/{row}/{} within {t} m", table.conditions[c]), r.step, 100.0 * r.acc[c][k])?;
            }
        }
        for (t, m) in table.thresholds.iter().zip(table.mean(r)) {
            tb.scalar(&format!("eval/{row}/mean within {t} m"), r.step, 100.0 * m)?;
        }
        if !r.recall.is_empty() {
            for c in (0..table.conditions.len()).filter(|&c| table.counts[c] > 0) {
                for (i, n) in table.recall_n.iter().enumerate() {
                    tb.scalar(
                        &format!("eval/{row}/{} recall@{n}", table.conditions[c]),
                        r.step,
                        100.0 * r.recall[c][i],
                    )?;
                }
            }
            for (n, m) in table.recall_n.iter().zip(table.recall_mean(r)) {
                tb.scalar(&format!("eval/{row}/mean recall@{n}"), r.step, 100.0 * m)?;
            }
        }
    }
    tb.flush()?;
    Ok(())
}

/// The threshold the legend quotes: the middle one of the table's (10 m by default).
fn mark_at(table: &AccuracyTable) -> f64 {
    table.thresholds[table.thresholds.len() / 2]
}

/// The demo's verdict against the bar at `at` metres: the trained network's cross-condition
/// mean at least `margin` points above raw pixels and the untrained network, and no condition
/// below the untrained network; then one line per condition.
pub fn verdict(table: &AccuracyTable, at: f64, margin: f64) -> String {
    let w = match quarry_eval::worlds::Worlds::combine(&[("this world".into(), table.clone())], at) {
        Ok(w) => w,
        Err(e) => return format!("(no verdict: {e})"),
    };
    let Some(bar) = w.bar(margin).and_then(|b| b.into_iter().next()) else {
        return "(no verdict: the table lacks a trained, an untrained or a raw-pixel row)".into();
    };
    let mut out = vec![format!("bar at {at} m, {margin} points needed: {bar}")];
    if let Some((t, u, r)) = w.bar_rows() {
        for (c, name) in w.columns.iter().enumerate().filter(|(_, n)| !n.starts_with("same:")) {
            let (a, b, d) = (100.0 * w.acc[t][c][0], 100.0 * w.acc[u][c][0], 100.0 * w.acc[r][c][0]);
            let word = if a >= b && a >= d {
                "above both"
            } else if a >= b {
                "below raw pixels"
            } else {
                "BELOW untrained"
            };
            out.push(format!("  {name:<13} trained {a:5.1}  untrained {b:5.1}  raw pixels {d:5.1}  ({word})"));
        }
    }
    out.join("\n")
}

/// The table of an eval.json, or of a directory holding `eval.json` or `eval/eval.json` (a
/// demo's `--dir`), as [`write_outputs`] wrote it.
pub fn read_table(input: &Path) -> Result<AccuracyTable> {
    let path = [input.join("eval").join("eval.json"), input.join("eval.json"), input.to_path_buf()]
        .into_iter()
        .find(|p| p.is_file())
        .with_context(|| format!("{}: no eval.json there (nor in its eval/)", input.display()))?;
    let text = std::fs::read_to_string(&path).with_context(|| format!("reading {}", path.display()))?;
    let v: serde_json::Value = serde_json::from_str(&text).with_context(|| format!("{}: not JSON", path.display()))?;
    serde_json::from_value(v["table"].clone())
        .with_context(|| format!("{}: no eval table (write it with `quarry eval` or `quarry demo`)", path.display()))
}

/// `quarry eval-worlds`: the multi-world table and the bar on each world.
pub fn worlds(args: &crate::cli::EvalWorldsArgs) -> Result<()> {
    let mut tables = Vec::new();
    for input in &args.inputs {
        tables.push((input.display().to_string(), read_table(input)?));
    }
    let w = quarry_eval::worlds::Worlds::combine(&tables, args.at).map_err(anyhow::Error::msg)?;
    println!("{w}");
    let bar = w.bar(args.margin);
    match &bar {
        Some(bar) => {
            println!(
                "bar: trained cross mean >= {} points above raw pixels and untrained, no condition below untrained",
                args.margin
            );
            for b in bar {
                println!("  {:<28} {b}", b.world);
            }
        }
        None => println!("(no bar: the tables lack a trained, an untrained or a raw-pixel row)"),
    }
    if let Some(p) = &args.json {
        let v = serde_json::json!({ "worlds": w, "bar": bar });
        quarry_store::writer::write_atomic(p, serde_json::to_string_pretty(&v)?.as_bytes())?;
    }
    Ok(())
}

/// `quarry eval`.
pub fn run(args: &EvalArgs) -> Result<()> {
    let table = evaluate(args)?;
    println!("{table}");
    let (json, png) = write_outputs(&table, &args.out)?;
    println!("wrote {} and {}", json.display(), png.display());
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_demo_verdict_names_the_bar_and_each_condition() {
        let row = |name: &str, acc: [f64; 3]| quarry_eval::AccuracyRow {
            name: name.into(),
            acc: acc.iter().map(|&a| vec![a]).collect(),
            dist_m: vec![],
            step: 0,
            recall: vec![],
        };
        let table = AccuracyTable {
            thresholds: vec![10.0],
            conditions: vec!["same:overcast".into(), "sun".into(), "rain".into()],
            counts: vec![5, 5, 5],
            in_mean: vec![false, true, true],
            rows: vec![
                row("raw pixels", [0.9, 0.3, 0.4]),
                row("untrained small", [0.9, 0.2, 0.6]),
                row("trained small", [0.9, 0.8, 0.5]),
            ],
            recall_n: vec![],
            recall_m: 25.0,
        };
        let v = verdict(&table, 10.0, 5.0);
        assert!(v.starts_with("bar at 10 m, 5 points needed: MISSED"), "{v}");
        assert!(v.contains("below untrained: rain 50.0 < 60.0"), "{v}");
        assert!(v.contains("rain          trained  50.0  untrained  60.0  raw pixels  40.0  (BELOW untrained)"), "{v}");
        assert!(!v.contains("overcast"), "the same-condition control is not judged: {v}");
        assert!(verdict(&table, 5.0, 5.0).contains("no verdict"));
    }

    #[test]
    fn eval_reports_recall_at_n_as_a_brute_force_count_in_its_table_json_and_scalars() {
        use crate::cli::EvalSplit;
        let tmp = tempfile::tempdir().unwrap();
        let dir = tmp.path().join("s");
        let opts =
            quarry_store::BuildOptions { encode: Default::default(), metadata_only: false, source: "test".into() };
        quarry_world::World::generate(quarry_world::WorldConfig::new(3, 700))
            .write_store(&dir, opts, false, &|_, _| {})
            .unwrap();
        let args = EvalArgs {
            store: dir.clone(),
            checkpoint: vec![],
            names: vec![],
            untrained: None,
            seed: 1,
            no_raw_pixels: false,
            dim: 256,
            pca_images: 100,
            max_queries: 40,
            split: EvalSplit::Test,
            thresholds: None,
            spacing: 0.0,
            recall_m: Some(15.0),
            batch: 8,
            device: "cpu".into(),
            threads: 1,
            size: None,
            out: tmp.path().join("eval"),
        };
        let table = evaluate(&args).unwrap();
        assert_eq!((table.recall_n.as_slice(), table.recall_m), (&quarry_eval::RECALL_N[..], 15.0));
        // Brute force over the raw-pixel descriptors: every reference scored, sorted, the top N
        // searched for one within 15 m.
        let store = crate::open_store(&dir).unwrap();
        let set = QuerySet::of(&store, 40).unwrap();
        let refs = raw_pixel_descriptors(&store, &set.refs);
        let queries = raw_pixel_descriptors(&store, &set.queries());
        let dim = refs.len() / set.refs.len();
        let pos = |id: u64| {
            let e = &store.entries()[id as usize];
            [e.easting, e.northing]
        };
        let raw = &table.rows[0];
        let mut q = 0;
        for (c, (_, ids)) in set.columns.iter().enumerate() {
            let mut hits = [0usize; 4];
            for &id in ids {
                let qd = &queries[q * dim..(q + 1) * dim];
                let mut order: Vec<(f32, usize)> = refs
                    .chunks_exact(dim)
                    .enumerate()
                    .map(|(r, d)| (d.iter().zip(qd).map(|(a, b)| a * b).sum(), r))
                    .collect();
                order.sort_by(|a, b| b.0.total_cmp(&a.0).then(a.1.cmp(&b.1)));
                let p = pos(id);
                let near = |&(_, r): &(f32, usize)| {
                    let e = pos(set.refs[r]);
                    ((e[0] - p[0]).powi(2) + (e[1] - p[1]).powi(2)).sqrt() <= 15.0
                };
                for (i, &n) in quarry_eval::RECALL_N.iter().enumerate() {
                    hits[i] += usize::from(order[..n.min(order.len())].iter().any(near));
                }
                q += 1;
            }
            for (i, &h) in hits.iter().enumerate() {
                assert_eq!(
                    raw.recall[c][i],
                    h as f64 / ids.len() as f64,
                    "{}, R@{}",
                    set.columns[c].0,
                    table.recall_n[i]
                );
            }
        }
        assert!(raw.recall.iter().flatten().any(|&r| r > 0.0 && r < 1.0), "a table that can tell: {:?}", raw.recall);
        let (json, _) = write_outputs(&table, &args.out).unwrap();
        let v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(json).unwrap()).unwrap();
        assert_eq!(v["table"]["rows"][0]["recall"][0][3].as_f64(), Some(raw.recall[0][3]));
        assert_eq!(v["means"][0]["recall_mean"].as_array().map(|a| a.len()), Some(4));
        let events = std::fs::read_dir(&args.out)
            .unwrap()
            .flatten()
            .find(|e| e.file_name().to_string_lossy().starts_with("events.out.tfevents"))
            .expect("scalars written");
        let bytes = std::fs::read(events.path()).unwrap();
        assert!(bytes.windows(21).any(|w| w == b"raw pixels/mean recal"), "TensorBoard has Recall@N");
        assert!(table.to_string().contains("% Recall@N (15 m)"));
    }

    #[test]
    fn whitening_decorrelates_and_both_routes_agree() {
        tch::manual_seed(4);
        let mix = Tensor::randn([6, 6], (Kind::Float, Device::Cpu));
        let x = Tensor::randn([400, 6], (Kind::Float, Device::Cpu)).matmul(&mix);
        let w = Whitening::fit(&x, 4).unwrap();
        let y = (&x - &w.mean).matmul(&w.w);
        let cov = y.transpose(0, 1).matmul(&y) / 399.0;
        let err = (cov - Tensor::eye(4, (Kind::Float, Device::Cpu))).abs().max().double_value(&[]);
        assert!(err < 1e-3, "whitened covariance is the identity (err {err})");
        // Fewer samples than dimensions: the Gram route.
        let few = x.narrow(0, 0, 5);
        let g = Whitening::fit(&few, 3).unwrap();
        let yg = (&few - &g.mean).matmul(&g.w);
        let cg = yg.transpose(0, 1).matmul(&yg) / 4.0;
        let err = (cg - Tensor::eye(3, (Kind::Float, Device::Cpu))).abs().max().double_value(&[]);
        assert!(err < 1e-3, "Gram route whitens too (err {err})");
    }
}
