//! `quarry bench cache`: the run's shared feature cache at scale (N = 1M, 10M random rows).
//! A writer process writes rows in place as fast as it can (what the feature-cache service
//! does with the trainer's and refreshers' updates) while this process searches the same
//! shared memory the way a miner does (512 queries, exact top-k over every fresh row); the
//! same search runs without the writer, interleaved, in the same run. Reported beside them:
//! the shared-memory size, each process's RSS, and the refresh rate one refresher reaches with
//! the small CNN on this CPU (and, with `--vgg16`, VGG16 + NetVLAD at 240 × 180).

use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::{ensure, Context, Result};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

use quarry_features::search::{search, Rows, SearchOrder};
use quarry_features::SharedCache;

use crate::cli::BenchCacheArgs;

fn log(msg: &str) {
    eprintln!("[bench cache] {msg}");
}

fn unit_row(rng: &mut ChaCha8Rng, d: usize) -> Vec<f32> {
    let mut v: Vec<f32> = (0..d).map(|_| rng.random_range(-1.0f32..1.0)).collect();
    let n = v.iter().map(|x| x * x).sum::<f32>().sqrt();
    v.iter_mut().for_each(|x| *x /= n);
    v
}

/// The feature cache's periodic snapshot of `full` (every row present) and of a cache of the
/// same size with `--snapshot-present` of its rows present, scattered over the matrix as a
/// paper-policy run's windows are (random train images): the snapshot the service writes
/// (present rows only) beside the dense file of the same rows (`FeatureCache::save`, every
/// row's slot written, as snapshots were before); seconds and the disk blocks each file takes.
fn snapshots(full: &SharedCache, args: &BenchCacheArgs) -> Result<()> {
    use std::os::unix::fs::MetadataExt;
    std::fs::create_dir_all(&args.snapshot_dir).with_context(|| format!("creating {}", args.snapshot_dir.display()))?;
    let (n, d) = (full.len(), full.dim());
    let sparse_path = args.dir.join(format!("quarry-bench-cache-{}-sparse.shm", std::process::id()));
    struct Remove(Vec<std::path::PathBuf>);
    impl Drop for Remove {
        fn drop(&mut self) {
            for p in &self.0 {
                let _ = std::fs::remove_file(p);
            }
        }
    }
    let (a, b) = (args.snapshot_dir.join("bench-snapshot.bin"), args.snapshot_dir.join("bench-snapshot-dense.bin"));
    let _rm = Remove(vec![sparse_path.clone(), a.clone(), b.clone()]);
    let part =
        SharedCache::create(&sparse_path, n, d).with_context(|| format!("creating {}", sparse_path.display()))?;
    let present = ((n as f64 * args.snapshot_present.clamp(0.0, 1.0)).round() as usize).min(n);
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    // Rows drawn at random, as a paper window's members are (its epoch's shuffled train order).
    let mut rows: Vec<usize> = (0..n).collect();
    rand::seq::SliceRandom::shuffle(rows.as_mut_slice(), &mut rng);
    for &r in &rows[..present] {
        part.write_row(r, &unit_row(&mut rng, d), 1)?;
    }
    let mb = |p: &Path| -> Result<(f64, f64)> {
        let m = std::fs::metadata(p)?;
        Ok((m.len() as f64 / 1e6, m.blocks() as f64 * 512.0 / 1e6))
    };
    println!(
        "  snapshot of the cache (the service writes one every [cache] snapshot_s; to {}):",
        args.snapshot_dir.display()
    );
    for (what, m) in [(format!("{present} of {n} rows present"), &part), (format!("all {n} rows present"), full)] {
        let t = Instant::now();
        m.save_snapshot(&a)?;
        let streamed = t.elapsed().as_secs_f64();
        let dense_cache = m.to_cache()?;
        let t = Instant::now();
        dense_cache.save(&b)?;
        let dense = t.elapsed().as_secs_f64();
        let ((_, on_disk_a), (len, on_disk_b)) = (mb(&a)?, mb(&b)?);
        println!(
            "    {what}: snapshot (present rows) {streamed:.2} s, {on_disk_a:.0} MB on disk; dense file {dense:.2} s, {on_disk_b:.0} MB on disk ({len:.0} MB file)"
        );
    }
    Ok(())
}

/// RSS of process `pid`, MiB.
fn rss_mib(pid: u32) -> f64 {
    std::fs::read_to_string(format!("/proc/{pid}/status"))
        .ok()
        .and_then(|s| {
            s.lines().find(|l| l.starts_with("VmRSS:")).and_then(|l| l.split_whitespace().nth(1)?.parse::<f64>().ok())
        })
        .map_or(0.0, |kb| kb / 1024.0)
}

/// The writer process: rows written in place, round-robin over the matrix, until its time is
/// up; prints the rows written per second.
fn writer(path: &Path, seconds: f64, rate: f64) -> Result<()> {
    // SAFETY: the benchmark's own file; nothing truncates it while mapped.
    let m = unsafe { SharedCache::open(path, true) }?;
    let mut rng = ChaCha8Rng::seed_from_u64(99);
    let rows: Vec<Vec<f32>> = (0..256).map(|_| unit_row(&mut rng, m.dim())).collect();
    let t = Instant::now();
    let mut n = 0u64;
    let mut step = m.newest_step() + 1;
    while t.elapsed().as_secs_f64() < seconds {
        for _ in 0..1024 {
            let i = (n as usize * 7919) % m.len();
            m.write_row(i, &rows[n as usize % rows.len()], step)?;
            n += 1;
        }
        step += 1;
        if rate > 0.0 {
            // Paced: sleep until the rows written so far are due.
            let due = Duration::from_secs_f64(n as f64 / rate);
            if let Some(wait) = due.checked_sub(t.elapsed()) {
                std::thread::sleep(wait);
            }
        }
    }
    println!("{:.0}", n as f64 / t.elapsed().as_secs_f64());
    Ok(())
}

/// Searches of 512 queries over every row for `seconds`; returns queries/s.
fn search_rate(m: &SharedCache, queries: &[f32], seconds: f64) -> f64 {
    let (t, mut q) = (Instant::now(), 0usize);
    while t.elapsed().as_secs_f64() < seconds {
        let fresh = m.fresh(None, 0);
        let r = search(&fresh, queries, 40, SearchOrder::Nearest, Rows::All, &|_, _| true);
        q += r.len();
        std::hint::black_box(r);
    }
    q as f64 / t.elapsed().as_secs_f64()
}

/// Rows/s one refresher embeds with `arch` (random weights: the cost is the same).
fn refresh_rate(store: &Path, arch: quarry_trainer::Arch, images: usize) -> Result<f64> {
    let store = crate::open_store(store)?;
    let ids: Vec<u64> = (0..store.len() as u64).step_by((store.len() / images.max(1)).max(1)).take(images).collect();
    let e = quarry_trainer::embed::Embedder::new(arch, 256, 1, tch::Device::Cpu)?;
    let mut img = quarry_store::RgbImage::new(1, 1);
    drop(e.embed(&store, &ids[..ids.len().min(8)], &mut img)?); // warm-up
    let t = Instant::now();
    for chunk in ids.chunks(64) {
        drop(std::hint::black_box(e.embed(&store, chunk, &mut img)?));
    }
    Ok(ids.len() as f64 / t.elapsed().as_secs_f64())
}

/// Runs the benchmark.
pub fn run(args: &BenchCacheArgs) -> Result<()> {
    if let Some(p) = &args.writer {
        return writer(p, args.seconds, args.update_rate);
    }
    ensure!(args.images > 0 && (1..=4096).contains(&args.dim), "--images must be positive and --dim 1..=4096");
    let n = args.images as usize;
    let path = args.dir.join(format!("quarry-bench-cache-{}.shm", std::process::id()));
    struct Remove<'a>(&'a Path);
    impl Drop for Remove<'_> {
        fn drop(&mut self) {
            let _ = std::fs::remove_file(self.0);
        }
    }
    let _rm = Remove(&path);
    let t = Instant::now();
    let m = SharedCache::create(&path, n, args.dim).with_context(|| format!("creating {}", path.display()))?;
    (0..n).into_par_iter().chunks(1 << 14).for_each(|chunk| {
        let mut rng = ChaCha8Rng::seed_from_u64(chunk[0] as u64);
        for i in chunk {
            m.write_row(i, &unit_row(&mut rng, args.dim), 0).expect("in range");
        }
    });
    log(&format!(
        "{n} × {} rows in shared memory ({:.0} MiB) in {:.1}s",
        args.dim,
        m.bytes() as f64 / 1048576.0,
        t.elapsed().as_secs_f64()
    ));
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let queries: Vec<f32> = (0..512).flat_map(|_| unit_row(&mut rng, args.dim)).collect();
    let exe = std::env::current_exe()?;
    let (mut base, mut busy, mut writes) = (Vec::new(), Vec::new(), Vec::new());
    let mut writer_rss = 0.0;
    let pool = rayon::ThreadPoolBuilder::new().num_threads(args.threads.max(1)).build()?;
    for round in 0..args.rounds.max(1) {
        log(&format!("round {}: search without updates, {:.0}s ...", round + 1, args.seconds));
        base.push(pool.install(|| search_rate(&m, &queries, args.seconds)));
        log(&format!("round {}: search while a writer process updates rows in place ...", round + 1));
        let child = Command::new(&exe)
            .args(["bench", "cache", "--writer"])
            .arg(&path)
            .args(["--seconds", &(args.seconds + 1.0).to_string(), "--dim", &args.dim.to_string()])
            .args(["--update-rate", &args.update_rate.to_string()])
            .stdout(Stdio::piped())
            .spawn()
            .context("starting the writer process")?;
        std::thread::sleep(Duration::from_millis(500));
        writer_rss = rss_mib(child.id());
        busy.push(pool.install(|| search_rate(&m, &queries, args.seconds)));
        let out = child.wait_with_output()?;
        ensure!(out.status.success(), "the writer process failed");
        writes.push(String::from_utf8_lossy(&out.stdout).trim().parse::<f64>().unwrap_or(0.0));
    }
    let own_rss = rss_mib(std::process::id());
    let median = |v: &[f64]| {
        let mut s = v.to_vec();
        s.sort_by(f64::total_cmp);
        s[s.len() / 2]
    };
    let (b, u, w) = (median(&base), median(&busy), median(&writes));
    let threads = args.threads.max(1);
    println!("quarry bench cache — N = {n}, d = {}, {threads} search threads, this host's CPU", args.dim);
    println!("  shared memory: {:.0} MiB, one copy for any number of miners", m.bytes() as f64 / 1048576.0);
    println!("  RSS: searching process {own_rss:.0} MiB, writer process {writer_rss:.0} MiB (both count the shared pages they touched)");
    let pace =
        if args.update_rate > 0.0 { format!("paced at {:.0} rows/s", args.update_rate) } else { "flat out".into() };
    println!(
        "  in-place updates while the search runs ({pace}): {w:.0} rows/s (rounds {:?})",
        writes.iter().map(|x| x.round()).collect::<Vec<_>>()
    );
    println!(
        "  search, 512 queries, exact top-40 over every row (medians): {u:.1} queries/s with updates vs {b:.1} without = {:.1}% (rounds {:?} vs {:?}; target >= 90%)",
        100.0 * u / b,
        busy.iter().map(|x| x.round()).collect::<Vec<_>>(),
        base.iter().map(|x| x.round()).collect::<Vec<_>>()
    );
    snapshots(&m, args)?;
    drop(m);
    // Rows a training step the bound asks for.
    let need = n as f64 / args.max_age_steps.max(1) as f64;
    if args.store.join("manifest.toml").exists() {
        tch::set_num_threads(1);
        let small = refresh_rate(&args.store, quarry_trainer::Arch::Small, args.refresh_images)?;
        println!(
            "  refresh, one refresher, small CNN + NetVLAD on 1 CPU thread ({}): {small:.0} rows/s",
            args.store.display()
        );
        println!(
            "  a bound of {} steps needs N/S = {need:.0} rows a training step: at {} steps/s, {:.0} rows/s = {:.1} such refreshers",
            args.max_age_steps,
            args.steps_per_s,
            need * args.steps_per_s,
            need * args.steps_per_s / small
        );
        if args.vgg16 {
            let vgg = refresh_rate(&args.store, quarry_trainer::Arch::Vgg16Netvlad, 16)?;
            println!("  refresh, VGG16 + NetVLAD at the store's 240 × 180 on 1 CPU thread: {vgg:.2} rows/s");
        }
    } else {
        println!("  refresh rate: skipped ({} has no store; `quarry demo` builds it)", args.store.display());
    }
    // Whatever the device, a training step is a forward and a backward pass (~3 forward passes'
    // work) over its images, and the bound asks N/S forward passes a step: their ratio is the
    // refresh devices per training device when both run the network equally fast.
    let ratio = need / (3.0 * args.step_images as f64);
    println!(
        "  estimate: N/S = {need:.0} forward passes a step against ~3 x {} of the step's own training: refresh devices per training device ~ {ratio:.1} (bf16 inference without gradients runs faster than training, so this is an upper estimate)",
        args.step_images
    );
    Ok(())
}
