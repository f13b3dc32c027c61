//! `quarry bench mining`: tuples/s of quarry's mining beside a faithful port of the released
//! reference algorithm, with the work each row did (hard positives and hard negatives found per
//! tuple) and equal-thread ratios.
//!
//! Rows, each at 1 thread and at all threads (the reference only at 1, as released):
//! - geometry only: random positives and negatives, no feature search (what the hard-example
//!   work costs is the gap to the next rows);
//! - (a) the paper's cache: 1000 train images of a shuffled order plus the next 250 anchors,
//!   rebuilt every 250 anchors (125 batches of 2) exactly as the paper slides it, so every
//!   anchor is mined against a cache that holds it; with and without the rebuild (its search
//!   structure; the forward pass is the trainer's) in the rate;
//! - (b) an exact search of the whole N-row cache, through the f32 route and, where the CPU has
//!   AMX-BF16 (or when asked), the bf16 route;
//! - (c) the reference port, sliding the same windows.
//!
//! Beside them: geo queries/s, top-k search rate against the f32 GEMM peak of the same shape,
//! what the exact re-scoring costs, and memory.

use std::time::Instant;

use anyhow::{ensure, Context, Result};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::Serialize;

use quarry_features::policy::CachePolicy;
use quarry_features::search::{gemm_nt, rescored_total, search_with_lists, Rows, Scorer, SearchOrder, BLOCK};
use quarry_features::FeatureCache;
use quarry_geo::{epoch_anchors, EpochMode, GeoConfig, GeoIndex, Radii};
use quarry_mining::{reference, CacheView, MineResult, Miner, MiningConfig, MiningError, BATCH};
use quarry_store::Split;
use quarry_world::{World, WorldConfig};

use crate::cli::{BenchMiningArgs, SearchRoute};

/// Anchors mined against one window of the paper's cache (its lookahead).
const WINDOW_ANCHORS: usize = 250;

/// The mining set: train positions, the reference track, random unit features.
struct Data {
    geo: GeoIndex,
    track: Vec<[f64; 2]>,
    cache: FeatureCache,
    source: String,
    geo_cfg: GeoConfig,
}

fn log(msg: &str) {
    eprintln!("[bench mining] {msg}");
}

fn build(args: &BenchMiningArgs, n: u64) -> Result<Data> {
    let t = Instant::now();
    let radii = Radii { r1: args.r1, r2: args.r2, max_yaw_deg: args.max_yaw_deg };
    let (geo, track, source, base) = if let Some(dir) = &args.store {
        let store = crate::open_store(dir)?;
        let geo = GeoIndex::from_store(&store, Split::Train)?;
        let base = GeoConfig::of_store(&store);
        (geo, quarry_geo::reference_track(&store), format!("store {}", dir.display()), base)
    } else {
        let world = World::generate(WorldConfig::new(args.seed, n));
        let p = &world.poses;
        let geo = GeoIndex::new(
            p.iter().map(|p| p.image_id).collect(),
            p.iter().map(|p| [p.x, p.y]).collect(),
            p.iter().map(|p| p.yaw).collect(),
        )?;
        let track: Vec<[f64; 2]> = p.iter().filter(|p| p.traversal == 0).map(|p| [p.x, p.y]).collect();
        let src = format!(
            "synthetic metadata-only world, seed {}: {} traversals of a {:.1} km route",
            args.seed,
            world.traversals.len(),
            world.route_length() / 1000.0
        );
        (geo, track, src, GeoConfig::default())
    };
    let cache = random_unit_cache(geo.len(), args.dim, args.seed)?;
    log(&format!(
        "N = {}: index and {}-d random unit features ready in {:.1}s",
        geo.len(),
        args.dim,
        t.elapsed().as_secs_f64()
    ));
    Ok(Data { geo, track, cache, source, geo_cfg: base.with(radii) })
}

/// What a row's tuples hold.
#[derive(Serialize, Clone, Copy, Debug, Default)]
struct Work {
    tuples: usize,
    /// Anchors skipped (no positive, or no room for the negatives).
    skipped: usize,
    hard_positives: usize,
    hard_negatives: usize,
    /// Tuples with every hard negative asked for.
    full_hard_negatives: usize,
}

impl Work {
    fn add(&mut self, hp: usize, hn: usize, want_hn: usize) {
        self.tuples += 1;
        self.hard_positives += hp;
        self.hard_negatives += hn;
        self.full_hard_negatives += (want_hn > 0 && hn == want_hn) as usize;
    }

    fn absorb(&mut self, results: &[MineResult], want_hn: usize) -> Result<()> {
        for r in results {
            match r {
                Ok(Some(t)) => self.add(t.hard_positives, t.hard_negatives, want_hn),
                Ok(None) | Err(MiningError::Geo(quarry_geo::GeoError::NoNegative { .. })) => self.skipped += 1,
                Err(e) => anyhow::bail!("mining failed: {e}"),
            }
        }
        Ok(())
    }

    fn per_tuple(&self, x: usize) -> f64 {
        x as f64 / self.tuples.max(1) as f64
    }

    /// "HP 6.00, HN 5.98 (99.7% with all 6)", or the words saying no hard example was mined.
    fn text(&self, want_hn: usize) -> String {
        if self.hard_positives == 0 && self.hard_negatives == 0 {
            return "no hard examples: random positives and negatives only".into();
        }
        format!(
            "HP {:.2}, HN {:.2} ({:.1}% with all {want_hn})",
            self.per_tuple(self.hard_positives),
            self.per_tuple(self.hard_negatives),
            100.0 * self.per_tuple(self.full_hard_negatives)
        )
    }
}

/// One measured row.
#[derive(Serialize, Clone, Debug)]
struct Row {
    name: String,
    threads: usize,
    tuples_per_s: f64,
    /// (a) only: the rate with the window rebuilds left out.
    tuples_per_s_without_rebuild: Option<f64>,
    work: Work,
}

/// Mining context shared by every row.
struct Bench<'a> {
    data: &'a Data,
    cfg: MiningConfig,
    seed: u64,
}

impl Bench<'_> {
    fn anchors(&self, epoch: u64) -> Vec<u32> {
        epoch_anchors(&self.data.geo, &self.data.track, EpochMode::ReferenceMetre, self.seed, epoch)
    }

    /// A shuffled train order, the paper's window source.
    fn order(&self) -> Vec<u32> {
        use rand::seq::SliceRandom;
        let mut order: Vec<u32> = (0..self.data.geo.len() as u32).collect();
        order.shuffle(&mut ChaCha8Rng::seed_from_u64(self.seed ^ 0xCAC4E));
        order
    }

    /// (a): `count` tuples (whole windows), each window's view built and then mined; returns
    /// (rate with rebuilds, rate without, work).
    fn paper(&self, miner: &Miner<'_>, count: usize, pool: &rayon::ThreadPool) -> Result<(f64, f64, Work)> {
        let (geo, cache) = (&self.data.geo, &self.data.cache);
        let order = self.order();
        let (mut build_s, mut mine_s, mut work) = (0.0, 0.0, Work::default());
        let mut epoch = 0;
        while work.tuples + work.skipped < count {
            let anchors = self.anchors(epoch);
            ensure!(!anchors.is_empty(), "the epoch has no anchors (is there a reference traversal?)");
            let windows = anchors.len().div_ceil(WINDOW_ANCHORS);
            let need = (count - work.tuples - work.skipped).div_ceil(WINDOW_ANCHORS).min(windows);
            // Chunks of windows keep the views' memory bounded (each has an N-long bitmap).
            for chunk in (0..need).collect::<Vec<_>>().chunks(64) {
                let t = Instant::now();
                let views: Vec<CacheView<'_>> = pool.install(|| {
                    chunk
                        .par_iter()
                        .map(|&r| {
                            CacheView::subset(cache, geo, CachePolicy::PAPER.members(r, &order, &anchors), r as u64)
                        })
                        .collect()
                });
                build_s += t.elapsed().as_secs_f64();
                let t = Instant::now();
                let results: Vec<Vec<MineResult>> = pool.install(|| {
                    chunk
                        .par_iter()
                        .zip(&views)
                        .map(|(&r, view)| {
                            let lo = r * WINDOW_ANCHORS;
                            let items: Vec<(u64, u32)> = (lo..(lo + WINDOW_ANCHORS).min(anchors.len()))
                                .map(|i| (i as u64, anchors[i]))
                                .collect();
                            miner.mine_batch(view, self.seed, epoch, &items)
                        })
                        .collect()
                });
                mine_s += t.elapsed().as_secs_f64();
                for r in &results {
                    work.absorb(r, self.cfg.hard_negatives)?;
                }
            }
            epoch += 1;
        }
        Ok((work.tuples as f64 / (build_s + mine_s), work.tuples as f64 / mine_s, work))
    }

    /// (b) and the geometry-only row: `count` anchors (whole batches) against the whole cache.
    fn whole(&self, miner: &Miner<'_>, count: usize, pool: &rayon::ThreadPool) -> Result<(f64, Work)> {
        let view = CacheView::whole(&self.data.cache, 1);
        let anchors = self.anchors(0);
        let count = count.div_ceil(BATCH) * BATCH;
        let mut work = Work::default();
        let t = Instant::now();
        let mut epoch = 0;
        while work.tuples + work.skipped < count {
            let take = (count - work.tuples - work.skipped).min(anchors.len());
            let results = pool.install(|| miner.mine_range(&view, self.seed, epoch, &anchors, 0..take));
            work.absorb(&results, self.cfg.hard_negatives)?;
            epoch += 1;
        }
        Ok((work.tuples as f64 / t.elapsed().as_secs_f64(), work))
    }

    /// (c): the reference port for `seconds`, sliding the same windows as (a).
    fn reference(&self, seconds: f64) -> (f64, Work) {
        let order = self.order();
        let anchors = self.anchors(0);
        let mut rng = ChaCha8Rng::seed_from_u64(self.seed);
        let mut work = Work::default();
        let t = Instant::now();
        let mut members = Vec::new();
        for (k, &a) in anchors.iter().enumerate() {
            if t.elapsed().as_secs_f64() >= seconds {
                break;
            }
            if k % WINDOW_ANCHORS == 0 {
                members = CachePolicy::PAPER.members(k / WINDOW_ANCHORS, &order, &anchors);
                members.retain(|&m| self.data.cache.has(m as usize));
            }
            match reference::mine(&self.data.geo, &self.data.cache, &members, &self.cfg, a, &mut rng) {
                Some(rt) => work.add(rt.hard_positives, rt.hard_negatives, self.cfg.hard_negatives),
                None => work.skipped += 1,
            }
        }
        (work.tuples as f64 / t.elapsed().as_secs_f64(), work)
    }
}

fn rss_mib(key: &str) -> f64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines().find(|l| l.starts_with(key)).and_then(|l| l.split_whitespace().nth(1)?.parse::<f64>().ok())
        })
        .map(|kb| kb / 1024.0)
        .unwrap_or(0.0)
}

/// GEMM peak: one pass of the same blocked shape as the top-k search (Q queries × BLOCK rows ×
/// d over N rows), rows already f32, no conversion, no selection; threads take disjoint blocks
/// as in the search. Returns GFLOP/s.
fn gemm_pass(q: usize, n: usize, d: usize) -> f64 {
    let threads = rayon::current_num_threads();
    let lhs: Vec<f32> = (0..q * d).map(|i| ((i * 31 % 97) as f32 - 48.0) / 97.0).collect();
    let rhs: Vec<f32> = (0..BLOCK * d).map(|i| ((i * 17 % 89) as f32 - 44.0) / 89.0).collect();
    let blocks = n.div_ceil(BLOCK);
    let t = Instant::now();
    (0..threads).into_par_iter().for_each(|k| {
        let mut dst = vec![0f32; q * BLOCK];
        for _ in (k..blocks).step_by(threads) {
            gemm_nt(q, BLOCK, d, &lhs, &rhs, &mut dst);
        }
        std::hint::black_box(&dst);
    });
    2.0 * (q * blocks * BLOCK * d) as f64 / t.elapsed().as_secs_f64() / 1e9
}

/// Top-k rate of `scorer` over the whole cache, GFLOP/s of the equivalent f32 product, and the
/// candidates re-scored exactly per query.
fn topk_pass(scorer: &dyn Scorer, cache: &FeatureCache, queries: &[f32], k: usize) -> (f64, f64) {
    let d = cache.dim();
    let qn = queries.len() / d;
    let before = rescored_total();
    let t = Instant::now();
    let res = search_with_lists(scorer, cache, queries, k, SearchOrder::Nearest, Rows::All, &|_, _| true, None);
    let gflops = 2.0 * (qn * cache.len() * d) as f64 / t.elapsed().as_secs_f64() / 1e9;
    std::hint::black_box(res);
    (gflops, (rescored_total() - before) as f64 / qn.max(1) as f64)
}

#[derive(Serialize)]
struct Report {
    source: String,
    n: usize,
    dim: usize,
    threads: usize,
    mining: String,
    rows: Vec<Row>,
    reference: Row,
    scoring_route: String,
    geo_queries_per_s_1t: f64,
    geo_queries_per_s: f64,
    topk_gflops: Vec<(String, f64, f64)>,
    gemm_peak_gflops: f64,
    rss_mib: f64,
    peak_rss_mib: f64,
    cache_mib: f64,
    scaling: Vec<Row>,
}

/// The measured rows of one world at 1 thread and at `pools`' sizes.
fn measure(
    bench: &Bench<'_>,
    args: &BenchMiningArgs,
    pools: &[rayon::ThreadPool],
    scorers: &[(String, Box<dyn Scorer>)],
    label: &str,
) -> Result<Vec<Row>> {
    let data = bench.data;
    let miner = Miner::new(&data.geo, bench.cfg)?;
    let geo_only = MiningConfig { hp: false, hard_positives: 0, hard_negatives: 0, ..bench.cfg };
    let geo_miner = Miner::new(&data.geo, geo_only)?;
    let mut rows = Vec::new();
    for pool in pools {
        let th = pool.current_num_threads();
        let (tps, work) = bench.whole(&geo_miner, args.paper_tuples.min(20 * BATCH), pool)?;
        log(&format!("  {label} geometry only, {th} thread(s): {tps:.0} tuples/s"));
        rows.push(Row {
            name: "geometry only (no feature search)".into(),
            threads: th,
            tuples_per_s: tps,
            tuples_per_s_without_rebuild: None,
            work,
        });
        let (tps, no_rebuild, work) = bench.paper(&miner, args.paper_tuples, pool)?;
        log(&format!(
            "  {label} (a) paper's sliding cache, {th} thread(s): {tps:.0} tuples/s ({})",
            work.text(bench.cfg.hard_negatives)
        ));
        rows.push(Row {
            name: "(a) paper's cache, 1000 + 250, slid every 250 anchors".into(),
            threads: th,
            tuples_per_s: tps,
            tuples_per_s_without_rebuild: Some(no_rebuild),
            work,
        });
        for (name, scorer) in scorers {
            let m = Miner::new(&data.geo, bench.cfg)?.with_scorer(scorer.as_ref());
            // One untimed batch first (page faults of the cache, allocator warm-up).
            bench.whole(&m, BATCH, pool)?;
            let (tps, work) = bench.whole(&m, args.whole_tuples, pool)?;
            log(&format!(
                "  {label} (b) whole cache, {name}, {th} thread(s): {tps:.1} tuples/s ({})",
                work.text(bench.cfg.hard_negatives)
            ));
            rows.push(Row {
                name: format!("(b) whole N-row cache, exact, {name}"),
                threads: th,
                tuples_per_s: tps,
                tuples_per_s_without_rebuild: None,
                work,
            });
        }
    }
    Ok(rows)
}

/// Runs the benchmark and prints the table.
pub fn run(args: &BenchMiningArgs) -> Result<()> {
    ensure!((1..=4096).contains(&args.dim), "--dim must be within 1..=4096");
    let all = rayon::ThreadPoolBuilder::new().num_threads(args.threads.unwrap_or(0)).build()?;
    let threads = all.current_num_threads();
    let mut pools = vec![rayon::ThreadPoolBuilder::new().num_threads(1).build()?];
    if threads > 1 {
        pools.push(all);
    }
    let top = pools.last().expect("a pool");
    let data = top.install(|| build(args, args.images))?;
    let mut cfg = if args.quadruplet { MiningConfig::quadruplet() } else { MiningConfig::triplet() };
    cfg.geo = GeoConfig { wrap_yaw: cfg.geo.wrap_yaw, ..data.geo_cfg };
    cfg.hp = !args.no_hp;
    cfg.pn = !args.no_pn;
    if args.compat {
        cfg = cfg.compat();
    }
    let n = data.geo.len();
    let bench = Bench { data: &data, cfg, seed: args.seed };
    let amx = quarry_features::search::cpu_has_amx_bf16();
    let mut scorers: Vec<(String, Box<dyn Scorer>)> =
        vec![("f32 route".into(), Box::new(quarry_features::search::F32Gemm))];
    let bf16_note = match (args.search, amx) {
        (SearchRoute::F32, _) => Some("not run (--search f32)".to_string()),
        (SearchRoute::Auto, false) => Some(
            "not run: this CPU has no AMX-BF16, where bf16 products are emulated (about 100x slower than f32); \
             force it with --search bf16"
                .to_string(),
        ),
        _ => {
            let bf16 = quarry_features::search::scorer_for(quarry_features::search::Route::Bf16)
                .map_err(anyhow::Error::msg)?;
            scorers.push(("bf16 route".into(), bf16));
            None
        }
    };
    let route = if scorers.len() > 1 { scorers[1].1.name() } else { scorers[0].1.name() };

    log(&format!("N = {n}: rows at 1 and {threads} threads ..."));
    let rows = measure(&bench, args, &pools, &scorers, &format!("N={n}"))?;
    log(&format!("(c) reference port, 1 thread as released, {:.0}s budget ...", args.reference_seconds));
    let (c_tps, c_work) = bench.reference(args.reference_seconds);
    let reference = Row {
        name: "(c) reference algorithm (Rust port: full sort, O(N) scans)".into(),
        threads: 1,
        tuples_per_s: c_tps,
        tuples_per_s_without_rebuild: None,
        work: c_work,
    };
    log(&format!("    {c_tps:.2} tuples/s ({})", c_work.text(cfg.hard_negatives)));

    log("geo queries (positives within r1 and the yaw limit) ...");
    let geo_rate = |pool: &rayon::ThreadPool| {
        let t = Instant::now();
        let geo_n = 200_000.min(n * 4);
        let hits: usize = pool.install(|| {
            (0..geo_n).into_par_iter().map(|i| data.geo.positives(((i * 7919) % n) as u32, &cfg.geo).len()).sum()
        });
        std::hint::black_box(hits);
        geo_n as f64 / t.elapsed().as_secs_f64()
    };
    let (geo_1, geo_all) = (geo_rate(&pools[0]), geo_rate(top));

    log("top-k search against the GEMM peak (all threads) ...");
    let anchors = bench.anchors(0);
    let queries: Vec<f32> = anchors.iter().take(BATCH).flat_map(|&a| data.cache.row_f32(a as usize)).collect();
    let qn = queries.len() / args.dim;
    let k = 4 * cfg.hard_negatives + 16;
    // The VM's speed drifts between seconds: interleave and keep the best of each.
    let mut topk: Vec<(String, f64, f64)> = scorers.iter().map(|(n, _)| (n.clone(), 0.0, 0.0)).collect();
    let mut peak = 0f64;
    for _ in 0..3 {
        for (slot, (_, s)) in topk.iter_mut().zip(&scorers) {
            let (g, resc) = top.install(|| topk_pass(s.as_ref(), &data.cache, &queries, k));
            slot.1 = slot.1.max(g);
            slot.2 = resc;
        }
        peak = peak.max(top.install(|| gemm_pass(qn, n, args.dim)));
    }
    let (rss, peak_rss) = (rss_mib("VmRSS:"), rss_mib("VmHWM:"));
    let cache_mib = (n * args.dim * 2 + n * 12) as f64 / 1048576.0;

    let mut scaling = Vec::new();
    if !args.no_scaling && args.store.is_none() {
        for &sn in args.scaling.iter().filter(|&&s| s < args.images) {
            let d = top.install(|| build(args, sn))?;
            let b = Bench {
                data: &d,
                cfg: MiningConfig { geo: GeoConfig { wrap_yaw: cfg.geo.wrap_yaw, ..d.geo_cfg }, ..cfg },
                seed: args.seed,
            };
            let f32_only = &scorers[..1];
            scaling.extend(measure(&b, args, &pools, f32_only, &format!("N={}", d.geo.len()))?.into_iter().map(
                |mut r| {
                    r.name = format!("N = {}: {}", d.geo.len(), r.name);
                    r
                },
            ));
        }
    }

    let mining = describe(&cfg);
    println!("quarry bench mining — {} | N = {n}, d = {}, {mining}", data.source, args.dim);
    println!(
        "  radii: r1 = {} m, r2 = {} m, yaw limit {:.0}°; every row mines the same anchors (the paper's epoch: one per metre of the reference traversal)",
        cfg.geo.r1,
        cfg.geo.r2,
        cfg.geo.max_yaw.to_degrees()
    );
    print_rows(&rows, &reference, cfg.hard_negatives);
    println!("  ratios at equal thread counts (1 thread; the reference runs single-threaded as released):");
    for r in rows.iter().filter(|r| r.threads == 1) {
        println!("    {:<62} {:>10.1}x (c)", r.name, r.tuples_per_s / reference.tuples_per_s);
    }
    if threads > 1 {
        println!("  thread scaling ({threads} threads over 1, same row):");
        for r in rows.iter().filter(|r| r.threads == threads) {
            let one = rows.iter().find(|o| o.threads == 1 && o.name == r.name).map_or(f64::NAN, |o| o.tuples_per_s);
            println!("    {:<62} {:>10.2}x", r.name, r.tuples_per_s / one);
        }
    }
    if let Some(note) = &bf16_note {
        println!("  (b) bf16 route: {note}");
    }
    println!("  whole-cache search route of the miners (auto): {route}");
    println!("  geo queries: {geo_1:.0} positive queries/s on 1 thread, {geo_all:.0} on {threads}");
    for (name, g, resc) in &topk {
        println!(
            "  top-k search ({name}, k = {k}, {qn} queries, {threads} threads): {g:.1} GFLOP/s = {:.0}% of the f32 GEMM peak {peak:.1} GFLOP/s (same shape, same run); exact re-scoring: {resc:.1} candidates per query",
            100.0 * g / peak
        );
    }
    println!("  memory: RSS {rss:.0} MiB (peak {peak_rss:.0} MiB), of which the feature cache {cache_mib:.0} MiB (f16 rows + versions + norms)");
    let a1 = rows.iter().find(|r| r.threads == 1 && r.name.starts_with("(a)")).map_or(0.0, |r| r.tuples_per_s);
    println!(
        "  target (a) >= 20000 tuples/s at 1 thread: {}",
        if a1 >= 20_000.0 { "met".to_string() } else { format!("MISSED ({a1:.0}/s)") }
    );
    if !scaling.is_empty() {
        println!("  scaling over N (f32 route):");
        print_rows(&scaling, &reference, cfg.hard_negatives);
    }
    if let Some(path) = &args.json {
        let report = Report {
            source: data.source.clone(),
            n,
            dim: args.dim,
            threads,
            mining,
            rows,
            reference,
            scoring_route: route,
            geo_queries_per_s_1t: geo_1,
            geo_queries_per_s: geo_all,
            topk_gflops: topk,
            gemm_peak_gflops: peak,
            rss_mib: rss,
            peak_rss_mib: peak_rss,
            cache_mib,
            scaling,
        };
        quarry_store::writer::write_atomic(path, serde_json::to_string_pretty(&report)?.as_bytes())
            .context("writing --json")?;
    }
    Ok(())
}

fn print_rows(rows: &[Row], reference: &Row, want_hn: usize) {
    println!("  {:<70} {:>7} {:>12} {:>14}  work per tuple", "row", "threads", "tuples/s", "w/o rebuild");
    for r in rows.iter().chain(std::iter::once(reference)) {
        let nr = r.tuples_per_s_without_rebuild.map_or(String::new(), |x| format!("{x:.0}"));
        println!(
            "  {:<70} {:>7} {:>12.1} {:>14}  {} tuples: {}",
            r.name,
            r.threads,
            r.tuples_per_s,
            nr,
            r.work.tuples,
            r.work.text(want_hn)
        );
    }
}

/// One line naming the tuple layout and switches, e.g. "triplet 12 pos (6 hard) + 12 neg (6 hard), HP on, PN on".
fn describe(c: &MiningConfig) -> String {
    format!(
        "{} {} pos ({} hard) + {} neg ({} hard){}, HP {}, PN {}{}",
        if c.other_negative { "quadruplet" } else { "triplet" },
        c.positives,
        if c.hp { c.hard_positives } else { 0 },
        c.negatives,
        c.hard_negatives,
        if c.other_negative { " + 1 other" } else { "" },
        if c.hp { "on" } else { "off" },
        if c.pn { "on" } else { "off" },
        if c.compat { ", reference-code compatibility mode" } else { "" }
    )
}

/// A cache of `n` random unit rows of dimension `d` (seeded), every row at step 0: stands in for
/// trained embeddings where only the cost of mining matters.
pub fn random_unit_cache(n: usize, d: usize, seed: u64) -> Result<FeatureCache> {
    let mut cache = FeatureCache::new(n, d)?;
    // In chunks, so a 10M-row cache never holds its f32 rows all at once.
    for lo in (0..n).step_by(1 << 16) {
        let hi = (lo + (1 << 16)).min(n);
        let rows: Vec<Vec<f32>> = (lo..hi)
            .into_par_iter()
            .map(|i| {
                let mut rng = ChaCha8Rng::seed_from_u64(seed ^ (i as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15));
                let mut v: Vec<f32> = (0..d).map(|_| rng.random_range(-1.0f32..1.0)).collect();
                let norm = v.iter().map(|x| x * x).sum::<f32>().sqrt();
                v.iter_mut().for_each(|x| *x /= norm);
                v
            })
            .collect();
        for (k, v) in rows.iter().enumerate() {
            cache.set_row(lo + k, v, 0)?;
        }
    }
    Ok(cache)
}
