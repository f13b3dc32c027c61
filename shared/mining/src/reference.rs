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
}

/// Mines one tuple the reference way; `members` are the 1250 cached train indices.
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
        if pos.len() == cfg.hard_positives {
            break;
        }
        if positives.contains(&m) {
            pos.push(m);
        }
    }
    while pos.len() < cfg.positives {
        pos.push(positives[rng.random_range(0..positives.len())]);
    }
    // Hard negatives: near to far, outside the excluded set; PN adds each one's r2 ball.
    let mut excluded: HashSet<u32> = geo.within(geo.pos(anchor), cfg.geo.r2).into_iter().collect();
    let mut negs = Vec::new();
    for &(_, m) in &ranked {
        if negs.len() == cfg.hard_negatives {
            break;
        }
        if !excluded.contains(&m) {
            negs.push(m);
            excluded.extend(geo.within(geo.pos(m), cfg.geo.r2));
        }
    }
    // Random negatives: each from an O(N) scan of the not-excluded list.
    let scan_pick = |excluded: &HashSet<u32>, rng: &mut dyn rand::RngCore| -> Option<u32> {
        let free: Vec<u32> = (0..geo.len() as u32).filter(|i| !excluded.contains(i)).collect();
        (!free.is_empty()).then(|| free[rng.random_range(0..free.len())])
    };
    while negs.len() < cfg.negatives {
        let n = scan_pick(&excluded, rng)?;
        negs.push(n);
        excluded.extend(geo.within(geo.pos(n), cfg.geo.r2));
    }
    let other = if cfg.other_negative { Some(scan_pick(&excluded, rng)?) } else { None };
    Some(RefTuple { anchor, positives: pos, negatives: negs, other })
}
