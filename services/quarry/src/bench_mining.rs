//! `quarry bench mining`: tuples/s of quarry's HP+PN mining with the paper's 1250-image cache
//! and with the whole N-image cache, beside a faithful port of the reference algorithm, the
//! geo-query rate, and the top-k search speed next to the GEMM peak measured in the same run.

use std::time::Instant;

use anyhow::{ensure, Context, Result};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::Serialize;

use quarry_features::policy::CachePolicy;
use quarry_features::search::{gemm_nt, search, Rows, SearchOrder, BLOCK};
use quarry_features::FeatureCache;
use quarry_geo::{epoch_anchors, EpochMode, GeoIndex};
use quarry_mining::{reference, CacheView, Miner, MiningConfig, BATCH};
use quarry_store::Split;
use quarry_world::{World, WorldConfig};

use crate::cli::BenchMiningArgs;

/// The mining set and its anchors.
struct Data {
    geo: GeoIndex,
    anchors: Vec<u32>,
    cache: FeatureCache,
    source: String,
}

fn log(msg: &str) {
    eprintln!("[bench mining] {msg}");
}

fn build(args: &BenchMiningArgs, n: u64) -> Result<Data> {
    let t = Instant::now();
    let (geo, track, source) = if let Some(dir) = &args.store {
        let store = crate::open_store(dir)?;
        let geo = GeoIndex::from_store(&store, Split::Train)?;
        (geo, quarry_geo::reference_track(&store), format!("store {}", dir.display()))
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
        (geo, track, src)
    };
    let anchors = epoch_anchors(&geo, &track, EpochMode::ReferenceMetre, args.seed, 0);
    ensure!(!anchors.is_empty(), "the epoch has no anchors (is there a reference traversal in the train split?)");
    let d = args.dim;
    let cache = random_unit_cache(geo.len(), d, args.seed)?;
    log(&format!(
        "N = {}: index, {} epoch anchors and {d}-d random unit features ready in {:.1}s",
        geo.len(),
        anchors.len(),
        t.elapsed().as_secs_f64()
    ));
    Ok(Data { geo, anchors, cache, source })
}

/// The paper cache's first window: 1000 images of a shuffled train order plus the next 250 anchors.
fn paper_members(n: usize, anchors: &[u32], seed: u64) -> Vec<u32> {
    use rand::seq::SliceRandom;
    let mut order: Vec<u32> = (0..n as u32).collect();
    order.shuffle(&mut ChaCha8Rng::seed_from_u64(seed));
    CachePolicy::PAPER.members(0, &order, anchors)
}

/// Mines `count` anchors (whole batches) and returns (tuples/s, tuples mined, anchors skipped
/// for want of positives or of room for pairwise negatives).
fn mine_rate(
    miner: &Miner<'_>,
    view: &CacheView<'_>,
    anchors: &[u32],
    count: usize,
    seed: u64,
) -> Result<(f64, usize, usize)> {
    let t = Instant::now();
    let (mut mined, mut skipped, mut epoch) = (0, 0, 0u64);
    // Several epochs over the same anchor order when one epoch has fewer anchors than asked for.
    while mined + skipped < count {
        let take = (count - mined - skipped).min(anchors.len());
        for r in miner.mine_range(view, seed, epoch, anchors, 0..take) {
            match r {
                Ok(Some(_)) => mined += 1,
                Ok(None) | Err(quarry_mining::MiningError::Geo(quarry_geo::GeoError::NoNegative { .. })) => {
                    skipped += 1
                }
                Err(e) => return Err(e.into()),
            }
        }
        epoch += 1;
    }
    Ok((mined as f64 / t.elapsed().as_secs_f64(), mined, skipped))
}

#[derive(Serialize, Clone)]
struct Row {
    n: usize,
    threads: usize,
    paper_cache_tps: f64,
    whole_cache_tps: f64,
    /// Anchors skipped (no positive, or no room for the pairwise negatives in a small world).
    skipped_pct: f64,
}

#[derive(Serialize)]
struct Report {
    source: String,
    n: usize,
    dim: usize,
    threads: usize,
    paper_cache_tps: f64,
    whole_cache_tps: f64,
    reference_tps: f64,
    reference_tuples: usize,
    geo_queries_per_s: f64,
    topk_gflops: f64,
    gemm_peak_gflops: f64,
    rss_mib: f64,
    cache_mib: f64,
    scaling: Vec<Row>,
}

fn rss_mib() -> f64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines().find(|l| l.starts_with("VmRSS:")).and_then(|l| l.split_whitespace().nth(1)?.parse::<f64>().ok())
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

/// Runs the benchmark and prints the table.
pub fn run(args: &BenchMiningArgs) -> Result<()> {
    ensure!((1..=4096).contains(&args.dim), "--dim must be within 1..=4096");
    let pool = rayon::ThreadPoolBuilder::new().num_threads(args.threads.unwrap_or(0)).build()?;
    let threads = pool.current_num_threads();
    let mut cfg = if args.quadruplet { MiningConfig::quadruplet() } else { MiningConfig::triplet() };
    cfg.hp = !args.no_hp;
    cfg.pn = !args.no_pn;
    if args.compat {
        cfg = cfg.compat();
    }
    let data = pool.install(|| build(args, args.images))?;
    let (geo, anchors, cache) = (&data.geo, &data.anchors, &data.cache);
    let n = geo.len();
    let miner = Miner::new(geo, cfg)?;
    let members = paper_members(n, anchors, args.seed);
    let paper_view = CacheView::subset(cache, geo, members.clone(), 1);
    let whole_view = CacheView::whole(cache, 1);

    log("(a) HP+PN with the paper's 1250-image cache ...");
    let (a_tps, a_n, a_skip) =
        pool.install(|| mine_rate(&miner, &paper_view, anchors, args.paper_tuples, args.seed))?;
    log(&format!("    {a_n} tuples ({a_skip} anchors skipped: no positive, or no room for 12 pairwise negatives): {a_tps:.0} tuples/s"));
    log("(b) HP+PN over the whole N-image cache (after one untimed warm-up batch) ...");
    pool.install(|| mine_rate(&miner, &whole_view, anchors, BATCH, args.seed + 1))?;
    let (b_tps, b_n, _) =
        pool.install(|| mine_rate(&miner, &whole_view, anchors, args.whole_tuples.max(1), args.seed))?;
    log(&format!("    {b_n} tuples: {b_tps:.1} tuples/s"));

    log(&format!("(c) reference-code port, single-threaded as released, {:.0}s budget ...", args.reference_seconds));
    let mut rng = ChaCha8Rng::seed_from_u64(args.seed);
    let t = Instant::now();
    let mut c_n = 0usize;
    let mut k = 0usize;
    while t.elapsed().as_secs_f64() < args.reference_seconds && k < anchors.len() {
        if reference::mine(geo, cache, &members, &cfg, anchors[k], &mut rng).is_some() {
            c_n += 1;
        }
        k += 1;
    }
    let c_tps = c_n as f64 / t.elapsed().as_secs_f64();
    log(&format!("    {c_n} tuples: {c_tps:.2} tuples/s"));

    log("geo queries (positives within r1 and the yaw limit) ...");
    let t = Instant::now();
    let geo_n = 200_000.min(n * 4);
    let hits: usize = pool
        .install(|| (0..geo_n).into_par_iter().map(|i| geo.positives(((i * 7919) % n) as u32, &cfg.geo).len()).sum());
    let geo_rate = geo_n as f64 / t.elapsed().as_secs_f64();
    log(&format!("    {geo_rate:.0} queries/s, {:.0} positives per anchor on average", hits as f64 / geo_n as f64));

    log("top-k search against the GEMM peak ...");
    let q = BATCH;
    let queries: Vec<f32> = anchors.iter().take(q).flat_map(|&a| cache.row_f32(a as usize)).collect();
    let qn = queries.len() / args.dim;
    // The VM's speed drifts between seconds: interleave the two and keep the best of each.
    let (mut topk, mut peak) = (0f64, 0f64);
    for _ in 0..3 {
        let t = Instant::now();
        let res = pool.install(|| {
            search(cache, &queries, 4 * cfg.hard_negatives + 16, SearchOrder::Nearest, Rows::All, &|_, _| true)
        });
        topk = topk.max(2.0 * (qn * n * args.dim) as f64 / t.elapsed().as_secs_f64() / 1e9);
        std::hint::black_box(res);
        peak = peak.max(pool.install(|| gemm_pass(qn, n, args.dim)));
    }
    log(&format!("    top-k {topk:.1} GFLOP/s, GEMM peak {peak:.1} GFLOP/s (best of 3 interleaved passes)"));
    let rss = rss_mib();
    let cache_mib = (n * args.dim * 2 + n * 12) as f64 / 1048576.0;

    let mut scaling = Vec::new();
    if !args.no_scaling {
        for &sn in &[10_000u64, 100_000, 1_000_000] {
            if sn > args.images.max(10_000) {
                continue;
            }
            let d = if sn == args.images { None } else { Some(pool.install(|| build(args, sn))?) };
            let dd = d.as_ref().unwrap_or(&data);
            for th in [1usize, 2] {
                let p = rayon::ThreadPoolBuilder::new().num_threads(th).build()?;
                let m = Miner::new(&dd.geo, cfg)?;
                let mem = paper_members(dd.geo.len(), &dd.anchors, args.seed);
                let pv = CacheView::subset(&dd.cache, &dd.geo, mem, 1);
                let wv = CacheView::whole(&dd.cache, 1);
                let (pa, pn, ps) = p.install(|| mine_rate(&m, &pv, &dd.anchors, args.paper_tuples / 2, args.seed))?;
                let wn = (args.whole_tuples * 1_000_000 / (dd.geo.len().max(1) * 2)).clamp(BATCH, 8 * BATCH);
                let (wa, ..) = p.install(|| mine_rate(&m, &wv, &dd.anchors, wn, args.seed))?;
                log(&format!("    scaling N={} threads={th}: paper {pa:.0}/s, whole {wa:.1}/s", dd.geo.len()));
                let skipped_pct = 100.0 * ps as f64 / (pn + ps).max(1) as f64;
                scaling.push(Row {
                    n: dd.geo.len(),
                    threads: th,
                    paper_cache_tps: pa,
                    whole_cache_tps: wa,
                    skipped_pct,
                });
            }
        }
    }

    println!(
        "quarry bench mining — {} | N = {n}, d = {}, {threads} threads, {}",
        data.source,
        args.dim,
        describe(&cfg)
    );
    println!("  {:<58} {:>14} {:>12}", "measurement", "tuples/s", "vs (c)");
    println!("  {:<58} {:>14.0} {:>11.0}x", "(a) quarry, paper's 1250-image cache", a_tps, a_tps / c_tps);
    println!("  {:<58} {:>14.1} {:>11.1}x", "(b) quarry, whole N-image cache (exact)", b_tps, b_tps / c_tps);
    println!("  {:<58} {:>14.2} {:>11}", "(c) reference algorithm (Rust port, O(N) scans, 1 thread)", c_tps, "1x");
    println!("  geo queries: {geo_rate:.0} positive queries/s");
    println!(
        "  top-k search: {topk:.1} GFLOP/s = {:.0}% of the GEMM peak {peak:.1} GFLOP/s (same shape, same run)",
        100.0 * topk / peak
    );
    println!("  memory: RSS {rss:.0} MiB, of which the feature cache {cache_mib:.0} MiB (f16 rows + versions + norms)");
    println!(
        "  targets: (a) >= 20000/s: {}; (b) >= 200/s: {}; (a)/(c) >= 1000x: {}; top-k >= 70% of peak: {}",
        yes(a_tps >= 20_000.0),
        yes(b_tps >= 200.0),
        yes(a_tps / c_tps >= 1000.0),
        yes(topk >= 0.7 * peak)
    );
    if !scaling.is_empty() {
        println!("  scaling            N  threads   (a) tuples/s   (b) tuples/s   (a) anchors skipped");
        for r in &scaling {
            println!(
                "  {:>18} {:>8} {:>14.0} {:>14.1} {:>20.1}%",
                r.n, r.threads, r.paper_cache_tps, r.whole_cache_tps, r.skipped_pct
            );
        }
        println!("  (skipped: small worlds lack room for 12 negatives pairwise beyond 25 m; each costs the full draw budget)");
    }
    if let Some(path) = &args.json {
        let report = Report {
            source: data.source.clone(),
            n,
            dim: args.dim,
            threads,
            paper_cache_tps: a_tps,
            whole_cache_tps: b_tps,
            reference_tps: c_tps,
            reference_tuples: c_n,
            geo_queries_per_s: geo_rate,
            topk_gflops: topk,
            gemm_peak_gflops: peak,
            rss_mib: rss,
            cache_mib,
            scaling,
        };
        quarry_store::writer::write_atomic(path, serde_json::to_string_pretty(&report)?.as_bytes())
            .context("writing --json")?;
    }
    Ok(())
}

/// One line naming the tuple layout and switches, e.g. "triplet 12 pos (6 hard) + 12 neg (6 hard), HP + PN".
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

fn yes(ok: bool) -> &'static str {
    if ok {
        "met"
    } else {
        "MISSED"
    }
}

/// A cache of `n` random unit rows of dimension `d` (seeded), every row at step 0: stands in for
/// trained embeddings where only the cost of mining matters.
pub fn random_unit_cache(n: usize, d: usize, seed: u64) -> Result<FeatureCache> {
    let mut cache = FeatureCache::new(n, d)?;
    let rows: Vec<Vec<f32>> = (0..n)
        .into_par_iter()
        .map(|i| {
            let mut rng = ChaCha8Rng::seed_from_u64(seed ^ (i as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15));
            let mut v: Vec<f32> = (0..d).map(|_| rng.random_range(-1.0f32..1.0)).collect();
            let norm = v.iter().map(|x| x * x).sum::<f32>().sqrt();
            v.iter_mut().for_each(|x| *x /= norm);
            v
        })
        .collect();
    for (i, v) in rows.iter().enumerate() {
        cache.set_row(i, v, 0)?;
    }
    Ok(cache)
}
