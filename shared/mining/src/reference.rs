//! A faithful Rust port of the released reference code's mining (janinethoma/learning1M), the
//! baseline of `quarry bench mining`. It keeps the reference's data structures and their costs:
//! the cache ranked by a full sort and cut to 1000 of 1250, hard positives found by linear
//! membership tests, PN as sets of indices within r2 of each chosen negative, and every random
//! negative drawn from a fresh O(N) scan of the not-excluded images.

use std::collections::HashSet;

use rand::Rng;

use quarry_features::FeatureCache;
use quarry_geo::GeoIndex;

use crate::{feature_dist, MiningConfig, COMPAT_RANKED};

/// A tuple as the reference code builds it.
#[derive(Clone, Debug, PartialEq)]
pub struct RefTuple {
    /// Anchor.
    pub anchor: u32,
    /// Positives (hard first).
    pub positives: Vec<u32>,
    /// Negatives (hard first).
    pub negatives: Vec<u32>,
    /// Other negative (quadruplet).
    pub other: Option<u32>,
    /// How many positives are hard (found in the ranked cache).
    pub hard_positives: usize,
    /// How many negatives are hard.
    pub hard_negatives: usize,
}

/// Mines one tuple the reference way; `members` are the 1250 cached train indices. Where the
/// released code cannot switch hard positives or pairwise negatives off, this port honours
/// `cfg.hp` and `cfg.pn` the obvious way (no hard positives; negatives only beyond r2 of the
/// anchor, each chosen one excluded from later draws), so baselines compare like with like.
pub fn mine(
    geo: &GeoIndex,
    cache: &FeatureCache,
    members: &[u32],
    cfg: &MiningConfig,
    anchor: u32,
    rng: &mut impl Rng,
) -> Option<RefTuple> {
    let geo_cfg = quarry_geo::GeoConfig { wrap_yaw: false, ..cfg.geo };
    let positives = geo.positives(anchor, &geo_cfg);
    if positives.is_empty() {
        return None;
    }
    let a = cache.row_f32(anchor as usize);
    // Rank the cache by feature distance (full sort), keep the 1000 nearest.
    let mut ranked: Vec<(f32, u32)> = members.iter().map(|&m| (feature_dist(cache, &a, m), m)).collect();
    ranked.sort_by(|x, y| x.0.total_cmp(&y.0));
    ranked.truncate(COMPAT_RANKED);
    // Hard positives: far to near, linear membership test in the positives list.
    let mut pos = Vec::new();
    for &(_, m) in ranked.iter().rev() {
        if !cfg.hp || pos.len() == cfg.hard_positives {
            break;
        }
        if positives.contains(&m) {
            pos.push(m);
        }
    }
    let hard_positives = pos.len();
    while pos.len() < cfg.positives {
        pos.push(positives[rng.random_range(0..positives.len())]);
    }
    // Hard negatives: near to far, outside the excluded set; PN adds each one's r2 ball.
    let mut excluded: HashSet<u32> = geo.within(geo.pos(anchor), cfg.geo.r2).into_iter().collect();
    // PN: a chosen negative excludes its r2 ball; without PN, only itself.
    let exclude = |excluded: &mut HashSet<u32>, m: u32| {
        if cfg.pn {
            excluded.extend(geo.within(geo.pos(m), cfg.geo.r2));
        } else {
            excluded.insert(m);
        }
    };
    let mut negs = Vec::new();
    for &(_, m) in &ranked {
        if negs.len() == cfg.hard_negatives {
            break;
        }
        if !excluded.contains(&m) {
            negs.push(m);
            exclude(&mut excluded, m);
        }
    }
    let hard_negatives = negs.len();
    // Random negatives: each from an O(N) scan of the not-excluded list.
    let scan_pick = |excluded: &HashSet<u32>, rng: &mut dyn rand::RngCore| -> Option<u32> {
        let free: Vec<u32> = (0..geo.len() as u32).filter(|i| !excluded.contains(i)).collect();
        (!free.is_empty()).then(|| free[rng.random_range(0..free.len())])
    };
    while negs.len() < cfg.negatives {
        let n = scan_pick(&excluded, rng)?;
        negs.push(n);
        exclude(&mut excluded, n);
    }
    let other = if cfg.other_negative {
        // The other negative is beyond r2 of every negative, with or without PN.
        for &n in &negs {
            excluded.extend(geo.within(geo.pos(n), cfg.geo.r2));
        }
        Some(scan_pick(&excluded, rng)?)
    } else {
        None
    };
    Some(RefTuple { anchor, positives: pos, negatives: negs, other, hard_positives, hard_negatives })
}
