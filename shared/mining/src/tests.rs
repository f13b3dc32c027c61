//! Mining invariants on random worlds, checked against brute force.

use proptest::prelude::*;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use quarry_features::FeatureCache;
use quarry_geo::{yaw_diff, GeoIndex};

use super::*;

/// Traversals of a rectangular loop with lateral jitter, and random features (some rows missing).
fn world(seed: u64, traversals: usize, side: f64, d: usize) -> (GeoIndex, FeatureCache) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let (mut pos, mut yaw) = (Vec::new(), Vec::new());
    let perimeter = 4.0 * side;
    for _ in 0..traversals {
        let mut s = rng.random_range(0.0..2.0);
        while s < perimeter {
            let (leg, t) = ((s / side) as usize, s % side);
            let (p, h) = match leg {
                0 => ([t, 0.0], 0.0),
                1 => ([side, t], std::f64::consts::FRAC_PI_2),
                2 => ([side - t, side], std::f64::consts::PI),
                _ => ([0.0, side - t], -std::f64::consts::FRAC_PI_2),
            };
            pos.push([p[0] + rng.random_range(-3.0..3.0), p[1] + rng.random_range(-3.0..3.0)]);
            yaw.push(h + rng.random_range(-0.2..0.2));
            s += rng.random_range(1.0..3.0);
        }
    }
    let n = pos.len();
    let geo = GeoIndex::new((0..n as u64).collect(), pos, yaw).unwrap();
    let mut cache = FeatureCache::new(n, d).unwrap();
    for i in 0..n {
        if i % 5 == 3 {
            continue;
        }
        let mut v: Vec<f32> = (0..d).map(|_| rng.random_range(-1.0..1.0)).collect();
        let norm = v.iter().map(|x| x * x).sum::<f32>().sqrt();
        v.iter_mut().for_each(|x| *x /= norm);
        cache.set_row(i, &v, i as i64).unwrap();
    }
    (geo, cache)
}

fn f64_dist(cache: &dyn RowSource, a: u32, b: u32) -> f64 {
    let (x, y) = (cache.row_f32(a as usize).unwrap(), cache.row_f32(b as usize).unwrap());
    x.iter().zip(&y).map(|(p, q)| ((p - q) as f64).powi(2)).sum()
}

fn check_tuple(geo: &GeoIndex, view: &CacheView<'_>, cfg: &MiningConfig, t: &Tuple) -> Result<(), TestCaseError> {
    let (r1, r2) = (cfg.geo.r1, cfg.geo.r2);
    let a = t.anchor;
    prop_assert_eq!(t.positives.len(), cfg.positives);
    prop_assert_eq!(t.negatives.len(), cfg.negatives);
    prop_assert_eq!(t.other.is_some(), cfg.other_negative);
    for &p in &t.positives {
        prop_assert!(geo.dist2(a, p) <= r1 * r1, "positive {} at {} m", p, geo.dist2(a, p).sqrt());
        prop_assert!(yaw_diff(geo.yaw(a), geo.yaw(p), true) < cfg.geo.max_yaw);
        prop_assert!(p != a);
    }
    for (i, &n) in t.negatives.iter().enumerate() {
        prop_assert!(geo.dist2(a, n) > r2 * r2);
        if cfg.pn {
            for &o in &t.negatives[..i] {
                prop_assert!(geo.dist2(o, n) > r2 * r2, "PN violated between {} and {}", o, n);
            }
        }
    }
    if let Some(o) = t.other {
        prop_assert!(geo.dist2(a, o) > r2 * r2);
        prop_assert!(t.negatives.iter().all(|&n| geo.dist2(n, o) > r2 * r2));
    }
    // No duplicate ids, unless the anchor had too few positives (then only positives repeat).
    let mut ids: Vec<u32> = t.negatives.iter().copied().chain(t.other).chain([a]).collect();
    let mut p = t.positives.clone();
    p.sort_unstable();
    if !t.repeated_positives {
        prop_assert!(p.windows(2).all(|w| w[0] != w[1]), "duplicate positive");
    }
    p.dedup();
    ids.extend(p);
    let total = ids.len();
    ids.sort_unstable();
    ids.dedup();
    prop_assert_eq!(ids.len(), total, "duplicate id in tuple");
    // Hard positives: exactly the farthest cached positives.
    if cfg.hp && view.has(a) {
        let af = view.cache().row_f32(a as usize).unwrap();
        let mut cached: Vec<(f32, u32)> = geo
            .positives(a, &cfg.geo)
            .into_iter()
            .filter(|&p| view.has(p))
            .map(|p| (source_dist(view.cache(), &af, p), p))
            .collect();
        cached.sort_by(|x, y| y.0.total_cmp(&x.0).then(x.1.cmp(&y.1)));
        let want: Vec<u32> = cached.iter().take(cfg.hard_positives).map(|c| c.1).collect();
        prop_assert_eq!(&t.positives[..t.hard_positives], &want[..]);
    } else {
        prop_assert_eq!(t.hard_positives, 0);
    }
    // Hard negatives: the brute-force greedy walk over all cached valid negatives by distance.
    if view.has(a) && cfg.hard_negatives > 0 {
        let mut all: Vec<(f64, u32)> = (0..geo.len() as u32)
            .filter(|&c| view.has(c) && geo.dist2(a, c) > r2 * r2)
            .map(|c| (f64_dist(view.cache(), a, c), c))
            .collect();
        all.sort_by(|x, y| x.0.total_cmp(&y.0).then(x.1.cmp(&y.1)));
        let mut want: Vec<u32> = Vec::new();
        for &(_, c) in &all {
            if want.len() == cfg.hard_negatives {
                break;
            }
            if geo.valid_negative(a, c, &want, cfg.pn, r2) {
                want.push(c);
            }
        }
        prop_assert_eq!(t.hard_negatives, want.len());
        for (g, w) in t.negatives[..t.hard_negatives].iter().zip(&want) {
            if g != w {
                // Only a float near-tie (f32 GEMM against this f64 reference) may swap two candidates.
                let (dg, dw) = (f64_dist(view.cache(), a, *g), f64_dist(view.cache(), a, *w));
                prop_assert!(
                    (dg - dw).abs() < 1e-4,
                    "hard negative {} ({}) where brute force has {} ({})",
                    g,
                    dg,
                    w,
                    dw
                );
                break;
            }
        }
    }
    for (k, &p) in t.positives.iter().enumerate() {
        prop_assert!((t.pos_dist_m[k] as f64 - geo.dist2(a, p).sqrt()).abs() < 1e-3);
    }
    Ok(())
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(48))]

    #[test]
    fn tuples_satisfy_every_invariant(
        seed in 0u64..10_000,
        traversals in 2usize..6,
        side in 80.0f64..220.0,
        d in 4usize..24,
        hp in any::<bool>(),
        pn in any::<bool>(),
        quad in any::<bool>(),
        window in any::<bool>(),
    ) {
        let (geo, cache) = world(seed, traversals, side, d);
        let mut cfg = if quad { MiningConfig::quadruplet() } else { MiningConfig::triplet() };
        cfg.hp = hp;
        cfg.pn = pn;
        let view = if window {
            let members: Vec<u32> = (0..geo.len() as u32).filter(|i| i % 3 != 0).collect();
            CacheView::subset(&cache, &geo, members, 4)
        } else {
            CacheView::whole(&cache, 4)
        };
        let miner = Miner::new(&geo, cfg).unwrap();
        let anchors: Vec<u32> = (0..geo.len() as u32).step_by(7).collect();
        let results = miner.mine_range(&view, seed, 0, &anchors, 0..anchors.len());
        let mut mined = 0;
        for r in results {
            match r {
                Ok(Some(t)) => {
                    check_tuple(&geo, &view, &cfg, &t)?;
                    let plan = t.to_plan(&geo, 3).unwrap();
                    prop_assert_eq!(plan.n_positives as usize, cfg.positives);
                    prop_assert_eq!(plan.anchor, geo.image_id(t.anchor));
                    prop_assert_eq!(plan.negatives[cfg.negatives - 1], geo.image_id(t.negatives[cfg.negatives - 1]));
                    prop_assert_eq!(t.cache_version, 4);
                    mined += 1;
                }
                Ok(None) => {}
                // A small loop cannot always hold 12 mutually distant negatives: allowed, but
                // then it must be the clear geometric error.
                Err(MiningError::Geo(quarry_geo::GeoError::NoNegative { .. })) => prop_assert!(side * 4.0 < 12.0 * 25.0 * 2.5),
                Err(e) => prop_assert!(false, "{}", e),
            }
        }
        prop_assert!(mined > 0 || side * 4.0 < 12.0 * 25.0 * 2.5);
    }
}

#[test]
fn same_tuples_for_any_thread_count_and_shard() {
    let (geo, cache) = world(11, 5, 300.0, 16);
    let view = CacheView::whole(&cache, 1);
    let miner = Miner::new(&geo, MiningConfig::triplet()).unwrap();
    let anchors: Vec<u32> = (0..geo.len() as u32).rev().collect();
    let n = anchors.len();
    let run = |threads: usize| {
        let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
        pool.install(|| miner.mine_range(&view, 3, 2, &anchors, 0..n))
    };
    let one = run(1);
    assert_eq!(one, run(2));
    assert_eq!(one, run(3));
    // Two shards (as two miner processes would) give the same stream.
    let split = BATCH * 2;
    let mut sharded = miner.mine_range(&view, 3, 2, &anchors, 0..split);
    sharded.extend(miner.mine_range(&view, 3, 2, &anchors, split..n));
    assert_eq!(one, sharded);
    assert!(one.iter().filter(|r| matches!(r, Ok(Some(_)))).count() > n / 2);
    // Another epoch or seed changes the tuples.
    assert_ne!(one, pool_mine(&miner, &view, 4, 2, &anchors));
}

fn pool_mine(miner: &Miner<'_>, view: &CacheView<'_>, seed: u64, epoch: u64, anchors: &[u32]) -> Vec<MineResult> {
    miner.mine_range(view, seed, epoch, anchors, 0..anchors.len())
}

#[test]
fn anchors_without_positives_are_skipped_and_impossible_worlds_error() {
    // Two far-apart points: no positives for either.
    let geo = GeoIndex::new(vec![0, 1], vec![[0.0, 0.0], [500.0, 0.0]], vec![0.0, 0.0]).unwrap();
    let cache = FeatureCache::new(2, 4).unwrap();
    let view = CacheView::whole(&cache, 0);
    let miner = Miner::new(&geo, MiningConfig::triplet()).unwrap();
    assert_eq!(miner.mine_range(&view, 1, 0, &[0, 1], 0..2), vec![Ok(None), Ok(None)]);
    // A dense cluster: positives exist, but no negative can be beyond 25 m.
    let n = 50;
    let geo = GeoIndex::new((0..n).collect(), (0..n).map(|i| [i as f64 * 0.3, 0.0]).collect(), vec![0.0; n as usize])
        .unwrap();
    let cache = FeatureCache::new(n as usize, 4).unwrap();
    let view = CacheView::whole(&cache, 0);
    let miner = Miner::new(&geo, MiningConfig::triplet()).unwrap();
    let r = miner.mine_range(&view, 1, 0, &[3], 0..1);
    assert!(matches!(&r[0], Err(MiningError::Geo(quarry_geo::GeoError::NoNegative { .. }))), "{r:?}");
    let bad = MiningConfig { hard_positives: 13, ..MiningConfig::triplet() };
    assert!(Miner::new(&geo, bad).is_err());
}

#[test]
fn compat_mode_reproduces_the_reference_port() {
    // With no hard examples requested beyond what both agree on, compat mode's hard positives
    // are the farthest cached positives among the 1000 nearest cache entries, like the reference.
    let (geo, cache) = world(5, 4, 250.0, 8);
    let members: Vec<u32> = (0..geo.len() as u32).filter(|&i| cache.has(i as usize)).take(1250).collect();
    let view = CacheView::subset(&cache, &geo, members.clone(), 0);
    let cfg = MiningConfig::triplet().compat();
    let miner = Miner::new(&geo, cfg).unwrap();
    let anchors: Vec<u32> = members.iter().copied().step_by(11).collect();
    let ours = miner.mine_range(&view, 9, 0, &anchors, 0..anchors.len());
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    for (r, &a) in ours.iter().zip(&anchors) {
        let reference = reference::mine(&geo, &cache, &members, &cfg, a, &mut rng);
        match (r, reference) {
            (Ok(Some(t)), Some(rt)) => {
                assert_eq!(&t.positives[..t.hard_positives], &rt.positives[..t.hard_positives], "anchor {a}");
                assert_eq!(t.hard_negatives, cfg.hard_negatives);
                // The reference's PN sets and ours agree on which ranked items qualify.
                assert_eq!(&t.negatives[..t.hard_negatives], &rt.negatives[..cfg.hard_negatives], "anchor {a}");
            }
            (Ok(None), None) => {}
            (a, b) => panic!("disagree: {a:?} vs {b:?}"),
        }
    }
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(24))]

    /// PN with clustered neighbours: the cached negatives nearest the anchor in feature space all
    /// lie within r2 of each other (one town block), so the first ranked prefix yields one hard
    /// negative and the search must be extended, round after round, to find the rest. The hard
    /// negatives must equal the brute-force greedy selection over every cached valid negative.
    #[test]
    fn pairwise_negatives_with_clustered_neighbours_match_brute_force(
        cluster in 41usize..900,
        seed in 0u64..1000,
        d in 4usize..12,
    ) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let (mut pos, mut yaw) = (vec![[0.0, 0.0], [3.0, 0.0]], vec![0.0, 0.0]);
        // The cluster: within 10 m of (200, 0), so pairwise within r2 = 25 m.
        for _ in 0..cluster {
            pos.push([200.0 + rng.random_range(-5.0..5.0), rng.random_range(-5.0..5.0)]);
            yaw.push(0.0);
        }
        // Spread-out negatives on a wide ring, far from the cluster and from each other.
        for k in 0..60 {
            let t = k as f64 / 60.0 * std::f64::consts::TAU;
            pos.push([1500.0 * t.cos(), 1500.0 * t.sin()]);
            yaw.push(0.0);
        }
        let n = pos.len();
        let geo = GeoIndex::new((0..n as u64).collect(), pos, yaw).unwrap();
        let mut cache = FeatureCache::new(n, d).unwrap();
        // Feature distance to the anchor grows with the row index (distinct, no near-ties):
        // the cluster comes first in the ranking, then the ring.
        for i in 0..n {
            let mut v = vec![0f32; d];
            v[0] = 1.0;
            v[1] = (i as f32) * 0.01;
            cache.set_row(i, &v, 0).unwrap();
        }
        let view = CacheView::whole(&cache, 1);
        let cfg = MiningConfig::triplet();
        let miner = Miner::new(&geo, cfg).unwrap();
        let r = miner.mine_batch(&view, seed, 0, &[(0, 0)]);
        let t = match &r[0] {
            Ok(Some(t)) => t.clone(),
            other => return Err(TestCaseError::fail(format!("no tuple: {other:?}"))),
        };
        prop_assert_eq!(t.hard_negatives, cfg.hard_negatives, "PN turned hard negatives random");
        check_tuple(&geo, &view, &cfg, &t)?;
    }
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(12))]

    /// The miners' paper policy is the library's `CachePolicy::PAPER`: anchor i of an epoch is
    /// mined against window i / 250 only — 1000 images of the epoch's shuffled train order,
    /// sliding by 1000 per window, plus anchors 250·r .. 250·r + 250 — and gives exactly the
    /// tuple an in-process computation with that window gives.
    #[test]
    fn paper_policy_tuples_follow_cache_policy_paper(seed in 0u64..500, epoch in 0u64..3, start in 0usize..3) {
        let (geo, cache) = world(seed, 10, 160.0, 8);
        // The loop itself (the world's traversals jitter around it).
        let track: Vec<[f64; 2]> = (0..640)
            .map(|k| {
                let (leg, t) = (k / 160, (k % 160) as f64);
                [[t, 0.0], [160.0, t], [160.0 - t, 160.0], [0.0, 160.0 - t]][leg]
            })
            .collect();
        let windows = PaperWindows::new(&geo, &track, seed, quarry_geo::EpochMode::ReferenceMetre, quarry_features::policy::CachePolicy::PAPER);
        let anchors = windows.anchors(epoch);
        prop_assume!(anchors.len() > 300);
        let mut cfg = MiningConfig::triplet();
        cfg.negatives = 4;
        cfg.hard_negatives = 2;
        let miner = Miner::new(&geo, cfg).unwrap();
        let lo = (start * 170).min(anchors.len() - 1);
        let items: Vec<(u64, u32)> = (lo..(lo + 300).min(anchors.len())).map(|i| (i as u64, anchors[i])).collect();
        let mut asked = Vec::new();
        let got = miner.mine_paper(&windows, &cache, seed, epoch, &items, &mut |w| { asked.push(w); true }).unwrap();
        let order = windows.order(epoch);
        let mut sorted = order.clone();
        sorted.sort_unstable();
        prop_assert_eq!(sorted, (0..geo.len() as u32).collect::<Vec<_>>(), "the order is a permutation of the train rows");
        for (k, &(i, a)) in items.iter().enumerate() {
            let r = i as usize / 250;
            let members = quarry_features::policy::CachePolicy::PAPER.members(r, &order, &anchors);
            prop_assert!(members.contains(&a), "anchor {} is in its window", i);
            prop_assert!(asked.contains(&windows.window_of(epoch, i)));
            let view = CacheView::subset(&cache, &geo, members.clone(), 0);
            let want = miner.mine_batch(&view, seed, epoch, &[(i, a)]).remove(0);
            match (&got[k], &want) {
                (Ok(Some(g)), Ok(Some(w))) => {
                    prop_assert_eq!(&g.positives, &w.positives);
                    prop_assert_eq!(&g.negatives, &w.negatives);
                    for h in g.positives[..g.hard_positives].iter().chain(&g.negatives[..g.hard_negatives]) {
                        prop_assert!(members.contains(h), "hard example {} outside window {}", h, r);
                    }
                }
                (g, w) => prop_assert_eq!(format!("{g:?}"), format!("{w:?}")),
            }
        }
    }
}
