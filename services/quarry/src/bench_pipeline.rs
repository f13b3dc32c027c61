//! `quarry bench pipeline`: tuples/s the multi-process pipeline delivers to the null trainer,
//! for several miner and decoder counts, beside what bounds it, all in one run:
//! - (i) the limit: decode-only throughput of the same records in this process on every core,
//!   divided by the images per tuple;
//! - (ii) the reference's shape: mining and decoding inline in the training loop, one thread;
//! - (iii) the decoder → trainer transport: zero-copy iceoryx2 samples against a copying Unix
//!   socket, batch for batch, with and without decoding in the loop;
//! - the trainer's input stall at a simulated step a little longer than one batch's decode.
//!
//! Writes the table as JSON and a PNG plot of tuples/s against workers.

use std::io::{Read, Write};
use std::path::Path;
use std::sync::atomic::AtomicBool;
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::cli::BenchPipelineArgs;
use quarry_store::{RgbImage, Split, Store};

fn log(s: &str) {
    eprintln!("{s}");
}

/// Decode-only throughput: `ids` decoded from the store on `threads` threads; images/s.
fn decode_rate(store: &Store, ids: &[u64], threads: usize) -> Result<f64> {
    let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build()?;
    let t = Instant::now();
    pool.install(|| {
        use rayon::prelude::*;
        ids.par_chunks(ids.len().div_ceil(threads)).try_for_each(|chunk| {
            let e = store.entry(chunk[0])?;
            let mut img = RgbImage::new(e.width as u32, e.height as u32);
            for &id in chunk {
                store.decode_into(id, &mut img)?;
                std::hint::black_box(&img.pixels);
            }
            Ok::<_, quarry_store::RecordError>(())
        })
    })?;
    Ok(ids.len() as f64 / t.elapsed().as_secs_f64())
}

/// One launched pipeline's figures.
#[derive(Clone, Debug, serde::Serialize)]
struct PipelineRow {
    miners: usize,
    decoders: usize,
    step_ms: u64,
    tuples_per_s: f64,
    limit_tuples_per_s: f64,
    of_limit: f64,
    efficiency_per_worker: f64,
    input_stall: f64,
    cpu_s: Vec<(String, f64)>,
}

/// The `[trainer]` a benchmark launch runs: the Rust null trainer, or a Python script through
/// the client.
enum Trainer<'a> {
    Null { step_ms: u64 },
    Python(&'a Path),
}

fn spec_text(
    store: &Path,
    args: &BenchPipelineArgs,
    miners: usize,
    decoders: usize,
    trainer: &Trainer,
    read_ahead: bool,
) -> String {
    let trainer = match trainer {
        Trainer::Null { step_ms } => format!("kind = \"null\"\nstep_ms = {step_ms}\n"),
        Trainer::Python(script) => format!("kind = \"python\"\ncommand = [\"python\", \"{}\"]\n", script.display()),
    };
    format!(
        "[run]\nstore = \"{}\"\nsteps = {}\nseed = {}\nread_ahead = {read_ahead}\n\n[mining]\nnegatives = {}\nhard_negatives = {}\n\n\
         [miners]\ncount = {miners}\n\n[decoders]\ncount = {decoders}\nprefetch = {}\n\n[cache]\ndim = {}\n\n\
         [trainer]\n{trainer}",
        store.display(),
        args.steps,
        args.seed,
        args.negatives,
        args.negatives / 2,
        args.prefetch,
        args.dim,
    )
}

/// One benchmark launch of `miners` × `decoders` feeding `trainer`, decoders and refreshers
/// reading ahead when `read_ahead` (the `[run]` key); its summary.
fn launch(
    store: &Path,
    args: &BenchPipelineArgs,
    miners: usize,
    decoders: usize,
    trainer: &Trainer,
    read_ahead: bool,
) -> Result<quarry_launcher::Summary> {
    let what = match trainer {
        Trainer::Null { step_ms } => step_ms.to_string(),
        Trainer::Python(_) => "py".into(),
    };
    let ra = if read_ahead { "" } else { "-no-ra" };
    let name = format!("bench-{}-{miners}x{decoders}-{what}{ra}", std::process::id());
    let spec_path = args.out.join(format!("{name}.toml"));
    std::fs::write(&spec_path, spec_text(store, args, miners, decoders, trainer, read_ahead))
        .with_context(|| format!("writing {}", spec_path.display()))?;
    let launch = quarry_launcher::Launch::from_file(&spec_path, Some(&name))?;
    let opts = quarry_launcher::Options {
        exe: quarry_launcher::own_exe().context("locating the quarry executable")?,
        log_dir: args.out.join("logs").join(&name),
        progress: false,
        resume: false,
        force: false,
    };
    let summary = quarry_launcher::run(&launch, &opts, &AtomicBool::new(false))?;
    let _ = std::fs::remove_file(&spec_path);
    Ok(summary)
}

/// A decoded 240×180 batch's worth of bytes, sent `n` times from a producer thread to this one
/// over iceoryx2 (written in place into the loaned sample) or a Unix socket (built in a buffer,
/// written, read into the consumer's buffer); the consumer checksums every byte either way.
/// `fill` produces the batch (a copy of decoded images, or decoding itself). Returns batches/s.
fn transport_rate(zero_copy: bool, n: usize, len: usize, fill: &(dyn Fn(&mut [u8]) + Sync)) -> Result<f64> {
    let run = format!("bench-transport-{}-{}", std::process::id(), zero_copy as u8);
    let service = quarry_proto::batch_service(&run, 0, 0);
    let qos = quarry_ipc::batches_qos(4);
    std::thread::scope(|s| -> Result<f64> {
        if zero_copy {
            let node = quarry_ipc::node("bench-consumer")?;
            let rx: quarry_ipc::SliceReceiver<quarry_proto::BatchHeader> =
                quarry_ipc::SliceReceiver::open_slice(&node, &service, qos)?;
            let producer = s.spawn(|| -> Result<()> {
                let node = quarry_ipc::node("bench-producer")?;
                let tx: quarry_ipc::SliceSender<quarry_proto::BatchHeader> =
                    quarry_ipc::SliceSender::open_slice(&node, &service, qos, len)?;
                tx.wait_for_subscribers(1, Duration::from_secs(30))?;
                for k in 0..n {
                    tx.send_with(len, |h, px| {
                        fill(px);
                        h.step = k as u64;
                    })?;
                }
                tx.linger(&AtomicBool::new(false));
                Ok(())
            });
            let t = Instant::now();
            let mut sum = 0u64;
            for _ in 0..n {
                let got = rx.recv_with(Duration::from_secs(30), |_, px| quarry_proto::pixel_checksum(px))?;
                sum ^= got.context("the producer stopped sending")?;
            }
            let rate = n as f64 / t.elapsed().as_secs_f64();
            drop(rx);
            producer.join().expect("producer thread")?;
            std::hint::black_box(sum);
            Ok(rate)
        } else {
            let (mut a, mut b) = std::os::unix::net::UnixStream::pair()?;
            let producer = s.spawn(move || -> Result<()> {
                let mut buf = vec![0u8; len];
                for _ in 0..n {
                    fill(&mut buf);
                    a.write_all(&buf)?;
                }
                Ok(())
            });
            let t = Instant::now();
            let mut buf = vec![0u8; len];
            let mut sum = 0u64;
            for _ in 0..n {
                b.read_exact(&mut buf)?;
                sum ^= quarry_proto::pixel_checksum(&buf);
            }
            let rate = n as f64 / t.elapsed().as_secs_f64();
            producer.join().expect("producer thread")?;
            std::hint::black_box(sum);
            Ok(rate)
        }
    })
}

/// Mining and decoding inline in a single-threaded training loop (the released code's shape):
/// per step, mine `tuples` tuples against the whole cache, decode their images, checksum them.
fn inline_rate(store: &Store, args: &BenchPipelineArgs, steps: usize) -> Result<f64> {
    use quarry_geo::{epoch_anchors, reference_track, EpochMode, GeoIndex};
    let geo = GeoIndex::from_store(store, Split::Train)?;
    let track = reference_track(store);
    let anchors = epoch_anchors(&geo, &track, EpochMode::ReferenceMetre, args.seed, 0);
    let cache = crate::bench_mining::random_unit_cache(geo.len(), args.dim, args.seed)?;
    let mut cfg = quarry_mining::MiningConfig::triplet();
    cfg.negatives = args.negatives;
    cfg.hard_negatives = args.negatives / 2;
    let miner = quarry_mining::Miner::new(&geo, cfg)?;
    let view = quarry_mining::CacheView::whole(&cache, 0);
    let pool = rayon::ThreadPoolBuilder::new().num_threads(1).build()?;
    let e = store.entry(0)?;
    let mut img = RgbImage::new(e.width as u32, e.height as u32);
    let (mut done, mut index) = (0usize, 0usize);
    let t = Instant::now();
    pool.install(|| -> Result<()> {
        while done < steps * 2 {
            let items: Vec<(u64, u32)> =
                (0..2).map(|k| ((index + k) as u64, anchors[(index + k) % anchors.len()])).collect();
            index += 2;
            for r in miner.mine_batch(&view, args.seed, 0, &items) {
                let Ok(Some(tuple)) = r else { continue };
                let ids = std::iter::once(tuple.anchor)
                    .chain(tuple.positives.iter().copied())
                    .chain(tuple.negatives.iter().copied());
                for i in ids {
                    store.decode_into(geo.image_id(i), &mut img)?;
                    std::hint::black_box(quarry_proto::pixel_checksum(&img.pixels));
                }
                done += 1;
            }
        }
        Ok(())
    })?;
    Ok(done as f64 / t.elapsed().as_secs_f64())
}

/// One launch of the page-cache comparison.
#[derive(Clone, Debug, serde::Serialize)]
struct CacheRow {
    what: &'static str,
    read_ahead: bool,
    evicted: bool,
    tuples_per_s: f64,
    stall: f64,
    resident_before: u64,
}

/// The page-cache comparison: the launches and the size of the store's image file.
struct ColdRuns {
    rows: Vec<CacheRow>,
    file_bytes: u64,
}

/// The `m` × `d` layout launched three times: the store's pages evicted first, with the
/// decoders' read-ahead off, then on; then again without evicting (what the page cache holds
/// after them, read-ahead on).
fn cold_runs(store: &Store, dir: &Path, args: &BenchPipelineArgs, m: usize, d: usize) -> Result<ColdRuns> {
    let mut rows = Vec::new();
    for (what, evicted, read_ahead) in [
        ("cold page cache, decoder read-ahead off", true, false),
        ("cold page cache, decoder read-ahead on", true, true),
        ("as the page cache holds it, read-ahead on", false, true),
    ] {
        if evicted {
            store.evict().with_context(|| format!("evicting {} from the page cache", dir.display()))?;
        }
        let resident_before = store.resident_bytes();
        log(&format!(
            "page cache: {what} ({m} x {d}, {} steps, {:.0} MB resident) ...",
            args.steps,
            resident_before as f64 / 1e6
        ));
        let s = launch(dir, args, m, d, &Trainer::Null { step_ms: 0 }, read_ahead)?;
        rows.push(CacheRow {
            what,
            read_ahead,
            evicted,
            tuples_per_s: s.trainer_steps_per_s * 2.0,
            stall: s.stall,
            resident_before,
        });
    }
    Ok(ColdRuns { rows, file_bytes: store.manifest().images_len })
}

fn parse_layouts(s: &str) -> Result<Vec<(usize, usize)>> {
    s.split(',')
        .map(|p| {
            let (m, d) =
                p.trim().split_once('x').with_context(|| format!("`{p}`: expected MINERSxDECODERS, e.g. 1x2"))?;
            let (m, d): (usize, usize) = (m.parse()?, d.parse()?);
            if m == 0 || d == 0 {
                bail!("`{p}`: counts start at 1");
            }
            Ok((m, d))
        })
        .collect()
}

/// `quarry bench pipeline`.
pub fn run(args: &BenchPipelineArgs) -> Result<()> {
    quarry_ipc::quiet_logs();
    let layouts = parse_layouts(&args.layouts)?;
    std::fs::create_dir_all(&args.out).with_context(|| format!("creating {}", args.out.display()))?;
    let store_dir = args.store.clone();
    if !store_dir.join("manifest.toml").exists() {
        bail!(
            "no store at {}: build one with `quarry synth --preset small --out {}` (or `quarry demo`)",
            store_dir.display(),
            store_dir.display()
        );
    }
    let store = crate::open_store(&store_dir)?;
    let threads = std::thread::available_parallelism().map_or(2, |n| n.get());
    let per_tuple = 1 + 12 + args.negatives;
    let images_per_step = 2 * per_tuple;
    let train: Vec<u64> =
        store.entries().iter().filter(|e| e.split == Split::Train as u8).map(|e| e.image_id).collect();
    // Distinct random train images, as the pipeline's tuples draw them.
    let mut rng = ChaCha8Rng::seed_from_u64(args.seed);
    let mut sample = train.clone();
    for i in 0..args.decode_images.min(sample.len()) {
        let j = rng.random_range(i..sample.len());
        sample.swap(i, j);
    }
    sample.truncate(args.decode_images.min(train.len()));
    log(&format!(
        "quarry bench pipeline — store {} ({} images, {} train) | tuple 1 + 12 + {} = {per_tuple} images, 2 tuples a step | {threads} cores",
        store_dir.display(),
        store.len(),
        train.len(),
        args.negatives
    ));

    // (i) The limit. The VM's speed drifts by tens of percent over minutes, so it is measured
    // right before and right after every launched run, and each run is compared with the mean
    // of its two neighbours.
    let one_core = decode_rate(&store, &sample[..sample.len() / 2], 1)?;
    let batch_decode_ms = 1000.0 * images_per_step as f64 / one_core;
    let mut limits = vec![decode_rate(&store, &sample, threads)?];
    log(&format!(
        "(i) decode-only: {:.0} images/s on {threads} threads ({one_core:.0} on one) = {:.1} tuples/s; one batch decodes in {batch_decode_ms:.1} ms",
        limits[0],
        limits[0] / per_tuple as f64
    ));
    let mut rows: Vec<PipelineRow> = Vec::new();
    for &(m, d) in &layouts {
        log(&format!("pipeline {m} miner(s) x {d} decoder(s), {} steps ...", args.steps));
        let s = launch(&store_dir, args, m, d, &Trainer::Null { step_ms: 0 }, true)?;
        limits.push(decode_rate(&store, &sample, threads)?);
        let local = (limits[limits.len() - 2] + limits[limits.len() - 1]) / 2.0 / per_tuple as f64;
        let tuples_per_s = s.trainer_steps_per_s * 2.0;
        rows.push(PipelineRow {
            miners: m,
            decoders: d,
            step_ms: 0,
            tuples_per_s,
            limit_tuples_per_s: local,
            of_limit: tuples_per_s / local,
            efficiency_per_worker: 0.0,
            input_stall: s.stall,
            cpu_s: s.cpu_s.clone(),
        });
    }
    let step_ms = (batch_decode_ms * 1.25).ceil() as u64;
    let &(sm, sd) = layouts.last().expect("at least one layout");
    log(&format!("stall run: {sm} x {sd}, simulated step {step_ms} ms (1.25 x one batch's decode) ..."));
    let stall = launch(&store_dir, args, sm, sd, &Trainer::Null { step_ms }, true)?;
    // The Python client as a null trainer on the last layout, between two Rust null runs of the
    // same layout (the machine's speed drifts): what the client costs per step.
    let python = if args.python_client == "none" {
        None
    } else {
        let script = std::path::absolute(&args.python_client)?;
        if !script.is_file() {
            bail!("--python-client {}: no such script (run from the repository root, or pass none)", script.display());
        }
        log(&format!("python client: {sm} x {sd}, {} steps, beside the Rust null trainer ...", args.steps));
        let before = launch(&store_dir, args, sm, sd, &Trainer::Null { step_ms: 0 }, true)?;
        let py = launch(&store_dir, args, sm, sd, &Trainer::Python(&script), true)?;
        let after = launch(&store_dir, args, sm, sd, &Trainer::Null { step_ms: 0 }, true)?;
        let rust = (before.trainer_steps_per_s + after.trainer_steps_per_s) / 2.0;
        Some((py.trainer_steps_per_s, rust, py.stall, (before.stall + after.stall) / 2.0))
    };
    let cold = if args.cold { Some(cold_runs(&store, &store_dir, args, sm, sd)?) } else { None };
    let limit = limits.iter().sum::<f64>() / limits.len() as f64 / per_tuple as f64;
    let spread = limits.iter().fold((f64::MAX, 0f64), |(a, b), &l| (a.min(l), b.max(l)));

    log("(ii) inline mining + decoding, one thread ...");
    let inline = inline_rate(&store, args, 20)?;

    // (iii) Transport: a decoded batch's bytes, zero-copy vs socket; then with decoding.
    let e = store.entry(sample[0])?;
    let image_len = e.width as usize * e.height as usize * 3;
    let len = images_per_step * image_len;
    let decoded: Vec<Vec<u8>> =
        sample[..images_per_step].iter().map(|&id| store.decode(id).map(|i| i.pixels)).collect::<Result<_, _>>()?;
    let copy_fill = |px: &mut [u8]| {
        for (k, img) in decoded.iter().enumerate() {
            px[k * image_len..(k + 1) * image_len].copy_from_slice(img);
        }
    };
    let decode_fill = |px: &mut [u8]| {
        let mut img = RgbImage::new(e.width as u32, e.height as u32);
        for (k, &id) in sample[..images_per_step].iter().enumerate() {
            if store.decode_into(id, &mut img).is_ok() {
                px[k * image_len..(k + 1) * image_len].copy_from_slice(&img.pixels);
            }
        }
    };
    let (mut zc, mut sock) = (0f64, 0f64);
    for _ in 0..3 {
        zc = zc.max(transport_rate(true, args.transport_batches, len, &copy_fill)?);
        sock = sock.max(transport_rate(false, args.transport_batches, len, &copy_fill)?);
    }
    let (mut zc_dec, mut sock_dec) = (0f64, 0f64);
    for _ in 0..2 {
        zc_dec = zc_dec.max(transport_rate(true, 60, len, &decode_fill)?);
        sock_dec = sock_dec.max(transport_rate(false, 60, len, &decode_fill)?);
    }

    let base = rows.first().map_or(1.0, |r| r.tuples_per_s / r.decoders as f64).max(1e-9);
    for r in &mut rows {
        r.efficiency_per_worker = r.tuples_per_s / (base * r.decoders as f64);
    }
    let best = rows.iter().map(|r| r.tuples_per_s).fold(0.0, f64::max);
    let best_of_limit = rows.iter().map(|r| r.of_limit).fold(0.0, f64::max);

    println!(
        "quarry bench pipeline — {} ({} images) | {images_per_step} images ({}x{}) a step | {threads} cores | {} steps per run",
        store_dir.display(),
        store.len(),
        e.width,
        e.height,
        args.steps
    );
    println!("  measurement                                                   tuples/s    vs limit");
    println!(
        "  (i)  limit: decode-only, {threads} threads, one process, / {per_tuple}          {limit:>10.1}      1.000   (mean of {}, range {:.1}-{:.1})",
        limits.len(),
        spread.0 / per_tuple as f64,
        spread.1 / per_tuple as f64
    );
    for r in &rows {
        println!(
            "  pipeline: {} miner(s), {} decoder(s), null trainer                {:>10.1}      {:.3}   (limit beside it {:.1})",
            r.miners, r.decoders, r.tuples_per_s, r.of_limit, r.limit_tuples_per_s
        );
    }
    println!(
        "  (ii) inline: mine + decode in the training loop, 1 thread        {inline:>10.1}      {:.3}",
        inline / limit
    );
    println!("  best pipeline / inline: {:.1}x", best / inline.max(1e-9));
    println!("  (iii) decoder -> trainer transport, {:.1} MB batches                 batches/s", len as f64 / 1e6);
    println!("       zero-copy iceoryx2 (written in place)                     {zc:>10.1}");
    println!(
        "       copying Unix socket (buffer, write, read)                 {sock:>10.1}      zero-copy {:.2}x",
        zc / sock
    );
    println!(
        "       with decoding in the producer: zero-copy {zc_dec:.1}, socket {sock_dec:.1} ({:.2}x)",
        zc_dec / sock_dec
    );
    if let Some((py, rust, py_stall, rust_stall)) = python {
        println!(
            "  trainer in Python ({sm} x {sd}): the client as a null trainer (touches every pixel) {:.1} batches/s, stall {:.1}%;",
            py,
            100.0 * py_stall
        );
        println!(
            "       the Rust null trainer (checksums every pixel, publishes features) beside it {:.1} batches/s, stall {:.1}%: Python {:.1}% of Rust (target >= 95%: {})",
            rust,
            100.0 * rust_stall,
            100.0 * py / rust.max(1e-9),
            if py >= 0.95 * rust { "met" } else { "missed" }
        );
    }
    if let Some(c) = &cold {
        println!("  page cache ({sm} x {sd}, null trainer; images.bin {:.0} MB):", c.file_bytes as f64 / 1e6);
        for r in &c.rows {
            println!(
                "       {:<44} {:>8.1} tuples/s, stall {:>5.1}%  ({:.0} MB resident at its start)",
                r.what,
                r.tuples_per_s,
                100.0 * r.stall,
                r.resident_before as f64 / 1e6
            );
        }
    }
    println!(
        "  input stall at a simulated {step_ms} ms step ({sm} x {sd}): {:.2}% ({:.1} tuples/s)",
        100.0 * stall.stall,
        stall.trainer_steps_per_s * 2.0
    );
    println!("  scaling         miners  decoders   tuples/s   of limit   efficiency/worker   stall");
    for r in &rows {
        println!(
            "                  {:>6}  {:>8}   {:>8.1}   {:>8.3}   {:>17.2}   {:>4.1}%",
            r.miners,
            r.decoders,
            r.tuples_per_s,
            r.of_limit,
            r.efficiency_per_worker,
            100.0 * r.input_stall
        );
    }
    let target = |ok: bool| if ok { "met" } else { "missed" };
    println!(
        "  targets: pipeline >= 90% of limit: {} ({:.1}%); zero-copy beats copying: {} ({:.2}x); stall < 1%: {} ({:.2}%)",
        target(best_of_limit >= 0.9),
        100.0 * best_of_limit,
        target(zc > 1.5 * sock),
        zc / sock,
        target(stall.stall < 0.01),
        100.0 * stall.stall
    );

    let json = serde_json::json!({
        "store": store_dir,
        "images_per_step": images_per_step,
        "threads": threads,
        "steps": args.steps,
        "limit_tuples_per_s": limit,
        "decode_images_per_s": { "all_cores": limits, "one_core": one_core },
        "pipelines": rows,
        "inline_tuples_per_s": inline,
        "transport_batches_per_s": { "zero_copy": zc, "socket": sock, "zero_copy_decoding": zc_dec, "socket_decoding": sock_dec },
        "stall": { "step_ms": step_ms, "miners": sm, "decoders": sd, "input_stall": stall.stall },
        "page_cache": cold.as_ref().map(|c| &c.rows),
        "python_client": python.map(|(py, rust, py_stall, rust_stall)| serde_json::json!({
            "miners": sm, "decoders": sd, "python_batches_per_s": py, "rust_batches_per_s": rust,
            "python_stall": py_stall, "rust_stall": rust_stall,
        })),
    });
    let json_path = args.out.join("pipeline.json");
    quarry_store::writer::write_atomic(&json_path, serde_json::to_string_pretty(&json)?.as_bytes())?;
    let mut curves: Vec<crate::charts::Curve> = Vec::new();
    let mut miners: Vec<usize> = rows.iter().map(|r| r.miners).collect();
    miners.dedup();
    for m in miners {
        let points: Vec<(f64, f64)> =
            rows.iter().filter(|r| r.miners == m).map(|r| (r.decoders as f64, r.tuples_per_s)).collect();
        curves.push(crate::charts::Curve {
            name: format!("pipeline, {m} miner(s)"),
            marks: points.clone(),
            points,
            ..Default::default()
        });
    }
    let chart = crate::charts::LineChart {
        title: "quarry bench pipeline: tuples/s to the null trainer".into(),
        x_label: "decoder processes".into(),
        y_label: "tuples/s".into(),
        curves,
        bands: vec![crate::charts::Band {
            name: format!("limit: decode-only, min-max of {} runs", limits.len()),
            lo: spread.0 / per_tuple as f64,
            hi: spread.1 / per_tuple as f64,
        }],
        hlines: vec![crate::charts::HLine { name: "inline, 1 thread".into(), y: inline }],
        y_range: None,
        integer_x: true,
    };
    let png = args.out.join("pipeline.png");
    chart.save_png(&png)?;
    println!("  wrote {} and {}", json_path.display(), png.display());
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn layouts_parse_and_bad_ones_are_named() {
        assert_eq!(parse_layouts("1x1, 2x2").unwrap(), vec![(1, 1), (2, 2)]);
        assert!(parse_layouts("2").unwrap_err().to_string().contains("MINERSxDECODERS"));
        assert!(parse_layouts("0x1").is_err());
    }
}
