//! Tuple mining, the paper's Algorithms 1 and 2: hard positives (HP) and pairwise negatives (PN)
//! against a feature cache, random positives and negatives by rejection sampling, and the
//! quadruplet's other negative.
//!
//! # Layout
//! - [`MiningConfig`]: counts, radii, HP/PN switches and the reference-code compatibility mode.
//! - [`Miner`]: mines batches of anchors; [`Miner::mine_range`] a range of an epoch in parallel.
//! - [`Tuple`]: what the trainer needs (ids, anchor–positive metric distances, cache version).
//! - [`reference`]: a faithful port of the released reference code's mining (the benchmark's baseline).
//!
//! # Determinism
//! The tuple for (seed, epoch, anchor index) is the same whatever the number of threads or
//! processes: every random choice comes from a generator seeded by that triple, and the feature
//! search runs in fixed batches of [`BATCH`] consecutive indices (so shards of an epoch must start
//! at multiples of [`BATCH`]).

pub mod reference;
pub mod windows;

pub use windows::PaperWindows;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

use quarry_features::search::{exact_dist, search_with_lists, F32Gemm, Lists, Neighbour, Rows, Scorer, SearchOrder};
use quarry_features::{FeatureCache, RowSource, NEVER};
use quarry_geo::{GeoConfig, GeoError, GeoIndex, PointSet};
use quarry_proto::{TuplePlan, LAYOUT_VERSION, MAX_NEGATIVES, MAX_POSITIVES, NO_IMAGE, NO_STEP};

/// Anchors whose feature searches are batched into one GEMM: a mining batch of the plan stream.
pub const BATCH: usize = quarry_proto::PLANS_PER_BATCH as usize;

/// How tuples are mined.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct MiningConfig {
    /// Positives per tuple (paper: 12).
    pub positives: usize,
    /// Of which hard (farthest in feature space), when `hp` (paper: 6).
    pub hard_positives: usize,
    /// Negatives per tuple (paper: 12 for triplet losses, 11 for quadruplet).
    pub negatives: usize,
    /// Of which hard (nearest in feature space) (paper: 6).
    pub hard_negatives: usize,
    /// Mine the quadruplet's other negative (beyond r2 of the anchor and of every negative).
    pub other_negative: bool,
    /// Hard positives on (off: all positives random).
    pub hp: bool,
    /// Pairwise negatives on (every negative beyond r2 of every other).
    pub pn: bool,
    /// Radii and heading limit.
    pub geo: GeoConfig,
    /// Reproduce the released code where it differs from the paper (see [`MiningConfig::compat`]).
    pub compat: bool,
}

/// Cache entries the released code ranks (of its 1250): the 250 farthest are never seen.
pub const COMPAT_RANKED: usize = 1000;

impl Default for MiningConfig {
    fn default() -> Self {
        Self::triplet()
    }
}

impl MiningConfig {
    /// The paper's triplet-style tuple: 12 positives (6 hard), 12 negatives (6 hard), HP + PN.
    pub fn triplet() -> Self {
        Self {
            positives: 12,
            hard_positives: 6,
            negatives: 12,
            hard_negatives: 6,
            other_negative: false,
            hp: true,
            pn: true,
            geo: GeoConfig::default(),
            compat: false,
        }
    }

    /// The quadruplet tuple: 12 positives, 11 negatives and 1 other negative.
    pub fn quadruplet() -> Self {
        Self { negatives: 11, other_negative: true, ..Self::triplet() }
    }

    /// The released reference code's behaviour: the cache query returns only the 1000 nearest of
    /// 1250 cached images, random positives are drawn with replacement, and the yaw difference
    /// is taken without wrap-around.
    pub fn compat(self) -> Self {
        Self { compat: true, geo: GeoConfig { wrap_yaw: false, ..self.geo }, ..self }
    }

    /// Checks counts and radii.
    pub fn validate(&self) -> Result<(), MiningError> {
        self.geo.validate().map_err(MiningError::Geo)?;
        if self.positives == 0 || self.negatives == 0 {
            return Err(MiningError::BadConfig("a tuple needs at least one positive and one negative".into()));
        }
        if self.hard_positives > self.positives || self.hard_negatives > self.negatives {
            return Err(MiningError::BadConfig(format!(
                "hard counts exceed totals: {} of {} positives, {} of {} negatives",
                self.hard_positives, self.positives, self.hard_negatives, self.negatives
            )));
        }
        Ok(())
    }

    /// Images per tuple (anchor + positives + negatives + other).
    pub fn tuple_size(&self) -> usize {
        1 + self.positives + self.negatives + self.other_negative as usize
    }
}

/// Why mining failed.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum MiningError {
    /// A geometric request cannot be met.
    #[error(transparent)]
    Geo(#[from] GeoError),
    /// Settings are inconsistent.
    #[error("bad mining settings: {0}")]
    BadConfig(String),
}

/// One mined tuple. Indices are train indices of the [`GeoIndex`] (= cache rows); use
/// [`GeoIndex::image_id`] for store ids.
#[derive(Clone, Debug, PartialEq)]
pub struct Tuple {
    /// Epoch.
    pub epoch: u64,
    /// Index of the anchor in the epoch.
    pub index: u64,
    /// Anchor.
    pub anchor: u32,
    /// Positives, hard ones first.
    pub positives: Vec<u32>,
    /// Negatives, hard ones first.
    pub negatives: Vec<u32>,
    /// The quadruplet's other negative.
    pub other: Option<u32>,
    /// Metric distance anchor–positive, metres (for the distance losses).
    pub pos_dist_m: Vec<f32>,
    /// How many positives are hard.
    pub hard_positives: usize,
    /// How many negatives are hard.
    pub hard_negatives: usize,
    /// Hard slots asked for (hard positives when HP is on, plus hard negatives); those not
    /// filled fell back to random examples.
    pub hard_wanted: usize,
    /// Version of the cache mined against.
    pub cache_version: u64,
    /// Oldest training step among the cache rows the tuple's hard examples came from (None when none was used).
    pub oldest_row_step: Option<i64>,
    /// True when there were fewer positives than wanted and some were repeated.
    pub repeated_positives: bool,
}

impl Tuple {
    /// The wire form of the tuple, with store image ids.
    /// `batch` is the mining batch it belongs to, numbered across epochs.
    pub fn to_plan(&self, geo: &GeoIndex, batch: u64) -> Result<TuplePlan, MiningError> {
        if self.positives.len() > MAX_POSITIVES || self.negatives.len() > MAX_NEGATIVES {
            return Err(MiningError::BadConfig(format!(
                "a plan holds at most {MAX_POSITIVES} positives and {MAX_NEGATIVES} negatives, the tuple has {} and {}",
                self.positives.len(),
                self.negatives.len()
            )));
        }
        let mut plan = TuplePlan {
            layout_version: LAYOUT_VERSION,
            n_positives: self.positives.len() as u8,
            n_negatives: self.negatives.len() as u8,
            has_other: self.other.is_some() as u8,
            flags: 0,
            hard_wanted: self.hard_wanted as u8,
            hard_found: (self.hard_positives + self.hard_negatives) as u8,
            reserved: [0; 6],
            epoch: self.epoch,
            index: self.index,
            batch,
            cache_version: self.cache_version,
            oldest_row_step: self.oldest_row_step.map(|s| s.max(0) as u64).unwrap_or(NO_STEP),
            // The miner that publishes it knows the trainer's clock and sets the bound.
            train_step_bound: NO_STEP,
            window: quarry_proto::NO_WINDOW,
            anchor: geo.image_id(self.anchor),
            positives: [NO_IMAGE; MAX_POSITIVES],
            negatives: [NO_IMAGE; MAX_NEGATIVES],
            other_negative: self.other.map(|o| geo.image_id(o)).unwrap_or(NO_IMAGE),
            pos_dist_m: [0.0; MAX_POSITIVES],
        };
        for (k, &p) in self.positives.iter().enumerate() {
            plan.positives[k] = geo.image_id(p);
            plan.pos_dist_m[k] = self.pos_dist_m[k];
        }
        for (k, &n) in self.negatives.iter().enumerate() {
            plan.negatives[k] = geo.image_id(n);
        }
        Ok(plan)
    }
}

/// The cache as mining sees it: the rows that count as cached (a policy's members, or every
/// computed row), and a version counter.
pub struct CacheView<'a> {
    cache: &'a dyn RowSource,
    members: Option<Vec<u32>>,
    is_member: Vec<bool>,
    /// kd-tree over the members (subset views): finds an anchor's cached positives directly.
    member_set: Option<PointSet>,
    /// Incremented by whoever updates the cache; stamped on tuples.
    pub version: u64,
}

impl<'a> CacheView<'a> {
    /// Every computed row counts (the whole-database policy).
    pub fn whole(cache: &'a dyn RowSource, version: u64) -> Self {
        let is_member = (0..cache.len()).map(|i| cache.step(i) != NEVER).collect();
        Self { cache, members: None, is_member, member_set: None, version }
    }

    /// Only `members` count (the paper's sliding window); `geo` indexes the same rows as the cache.
    pub fn subset(cache: &'a dyn RowSource, geo: &GeoIndex, mut members: Vec<u32>, version: u64) -> Self {
        members.retain(|&m| (m as usize) < cache.len() && cache.step(m as usize) != NEVER);
        members.sort_unstable();
        members.dedup();
        let mut is_member = vec![false; cache.len()];
        members.iter().for_each(|&m| is_member[m as usize] = true);
        let member_set = Some(geo.subset(&members));
        Self { cache, members: Some(members), is_member, member_set, version }
    }

    /// True when row `i` is cached and computed.
    #[inline]
    pub fn has(&self, i: u32) -> bool {
        self.is_member[i as usize]
    }

    /// The underlying rows.
    pub fn cache(&self) -> &dyn RowSource {
        self.cache
    }

    fn rows(&self) -> Rows<'_> {
        match &self.members {
            Some(m) => Rows::Subset(m),
            None => Rows::All,
        }
    }

    fn member_count(&self) -> usize {
        self.members.as_ref().map(Vec::len).unwrap_or(self.cache.len())
    }
}

fn splitmix(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// The generator for one tuple: a function of (seed, epoch, index) only.
pub fn tuple_rng(seed: u64, epoch: u64, index: u64) -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(splitmix(splitmix(splitmix(seed) ^ epoch) ^ index))
}

/// Squared feature distance of a query to a cache row, as every search ranks it ([`exact_dist`]).
pub fn feature_dist(cache: &FeatureCache, a: &[f32], row: u32) -> f32 {
    exact_dist(a, cache.row(row as usize))
}

/// The same for a row of any source, as it is now (infinite when it went absent).
fn source_dist(cache: &dyn RowSource, a: &[f32], row: u32) -> f32 {
    cache.row_f32(row as usize).map_or(f32::INFINITY, |r| r.iter().zip(a).map(|(x, q)| (x - q) * (x - q)).sum())
}

/// Mines tuples against a geo index and a cache.
pub struct Miner<'a> {
    geo: &'a GeoIndex,
    cfg: MiningConfig,
    scorer: &'a dyn Scorer,
}

/// What the batched feature search found for one anchor.
struct Features<'a> {
    /// The anchor's feature.
    anchor: &'a [f32],
    /// Nearest cached valid negatives (or, in compat mode, the nearest cache entries), best first.
    ranked: &'a [u32],
    /// Farthest cached positives, hardest first.
    hard_pos: &'a [u32],
}

/// Result of mining one anchor: a tuple, or `None` when the anchor has no positive (skipped).
pub type MineResult = Result<Option<Tuple>, MiningError>;

impl<'a> Miner<'a> {
    /// A miner; the configuration is validated here.
    pub fn new(geo: &'a GeoIndex, cfg: MiningConfig) -> Result<Self, MiningError> {
        cfg.validate()?;
        Ok(Self { geo, cfg, scorer: &F32Gemm })
    }

    /// The same miner scoring its feature searches through `scorer` (e.g. bf16 on matrix
    /// units); the tuples do not change, the searches re-score exactly.
    pub fn with_scorer(self, scorer: &'a dyn Scorer) -> Self {
        Self { scorer, ..self }
    }

    /// The configuration.
    pub fn config(&self) -> &MiningConfig {
        &self.cfg
    }

    /// Mines `anchors[range]` of an epoch (`range.start` a multiple of [`BATCH`]) in parallel on
    /// the current rayon pool; results in index order.
    pub fn mine_range(
        &self,
        view: &CacheView<'_>,
        seed: u64,
        epoch: u64,
        anchors: &[u32],
        range: std::ops::Range<usize>,
    ) -> Vec<MineResult> {
        assert!(
            range.start.is_multiple_of(BATCH),
            "shards must start at a multiple of BATCH ({BATCH}) for determinism"
        );
        let starts: Vec<usize> = range.clone().step_by(BATCH).collect();
        starts
            .par_iter()
            .flat_map_iter(|&s| {
                let e = (s + BATCH).min(range.end);
                let items: Vec<(u64, u32)> = (s..e).map(|i| (i as u64, anchors[i])).collect();
                self.mine_batch(view, seed, epoch, &items)
            })
            .collect()
    }

    /// Mines one batch of (epoch index, anchor) items.
    pub fn mine_batch(&self, view: &CacheView<'_>, seed: u64, epoch: u64, items: &[(u64, u32)]) -> Vec<MineResult> {
        let cfg = &self.cfg;
        let geo = self.geo;
        let d = view.cache().dim();
        let r2sq = cfg.geo.r2 * cfg.geo.r2;
        // Cached positives of each anchor (for hard positives), and all positives where they are
        // needed anyway. A subset view finds its cached positives in its own small tree, so the
        // (often thousands of) positives are never enumerated; easy ones are sampled later.
        // Without hard positives nothing needs them: easy positives are sampled from the grid.
        let want_hp = cfg.hp && cfg.hard_positives > 0;
        let (all_pos, cached_pos): (Vec<Option<Vec<u32>>>, Vec<Vec<u32>>) = items
            .par_iter()
            .map(|&(_, a)| match &view.member_set {
                _ if !want_hp && !cfg.compat => (None, Vec::new()),
                Some(set) if !cfg.compat => (None, set.positives(geo, a, &cfg.geo)),
                _ => {
                    let all = geo.positives(a, &cfg.geo);
                    let mut cached: Vec<u32> = all.iter().copied().filter(|&p| view.has(p)).collect();
                    cached.sort_unstable();
                    (Some(all), cached)
                }
            })
            .unzip();
        // Anchors with a cached feature (and maybe something to mine) take part in the feature
        // search; an anchor row being rewritten right now sits this batch out.
        let mut queries = Vec::with_capacity(items.len() * d);
        let with_feature: Vec<usize> = (0..items.len())
            .filter(|&k| view.has(items[k].1) && all_pos[k].as_ref().is_none_or(|p| !p.is_empty()))
            .filter(|&k| match view.cache().row_f32(items[k].1 as usize) {
                Some(row) => {
                    queries.extend(row);
                    true
                }
                None => false,
            })
            .collect();
        let k0 = if cfg.compat {
            COMPAT_RANKED.min(view.member_count())
        } else {
            (4 * cfg.hard_negatives + 16).min(view.member_count())
        };
        let k_hn = if cfg.hard_negatives > 0 || cfg.compat { k0 } else { 0 };
        // Hard positives ride on the same score blocks: the farthest of each anchor's cached positives.
        let hp_lists: Vec<Vec<u32>> = if cfg.hp && !cfg.compat {
            with_feature.iter().map(|&k| cached_pos[k].clone()).collect()
        } else {
            vec![Vec::new(); with_feature.len()]
        };
        let (ranked, hard_pos) = if with_feature.is_empty() {
            (Vec::new(), Vec::new())
        } else {
            let anchors: Vec<u32> = with_feature.iter().map(|&k| items[k].1).collect();
            // Compat ranks the whole cache like the released code; otherwise only valid negatives enter the heaps.
            let accept = |q: usize, r: u32| cfg.compat || geo.dist2(anchors[q], r) > r2sq;
            let lists = Lists { lists: &hp_lists, k: cfg.hard_positives, order: SearchOrder::Farthest };
            let (main, hp) = search_with_lists(
                self.scorer,
                view.cache(),
                &queries,
                k_hn,
                SearchOrder::Nearest,
                view.rows(),
                &accept,
                Some(lists),
            );
            let rows = |v: Vec<Vec<Neighbour>>| -> Vec<Vec<u32>> {
                v.into_iter().map(|l| l.into_iter().map(|n| n.row).collect()).collect()
            };
            (rows(main), rows(hp))
        };
        let mut slot = vec![usize::MAX; items.len()];
        with_feature.iter().enumerate().for_each(|(j, &k)| slot[k] = j);
        (0..items.len())
            .into_par_iter()
            .zip(all_pos)
            .map(|(k, positives_all)| {
                let (index, anchor) = items[k];
                let feat = (slot[k] != usize::MAX).then(|| {
                    let j = slot[k];
                    Features { anchor: &queries[j * d..(j + 1) * d], ranked: &ranked[j], hard_pos: &hard_pos[j] }
                });
                self.mine_one(view, seed, epoch, index, anchor, positives_all, feat, k0)
            })
            .collect()
    }

    /// Mines `items` (epoch index, anchor) of `epoch`, each against its paper window only (the
    /// rows of `windows.members(w)` in `cache`). `ready(w)` runs before window `w` is first used
    /// (a miner waits there for the window's refresh); when it returns false, mining stops and
    /// `None` is returned.
    pub fn mine_paper(
        &self,
        windows: &PaperWindows<'_>,
        cache: &dyn RowSource,
        seed: u64,
        epoch: u64,
        items: &[(u64, u32)],
        ready: &mut dyn FnMut(u64) -> bool,
    ) -> Option<Vec<MineResult>> {
        let mut out = Vec::with_capacity(items.len());
        let mut start = 0;
        while start < items.len() {
            let w = windows.window_of(epoch, items[start].0);
            let end = start + items[start..].iter().take_while(|(i, _)| windows.window_of(epoch, *i) == w).count();
            if !ready(w) {
                return None;
            }
            let view = CacheView::subset(cache, self.geo, windows.members(w), w);
            out.extend(self.mine_batch(&view, seed, epoch, &items[start..end]));
            start = end;
        }
        Some(out)
    }

    #[allow(clippy::too_many_arguments)]
    fn mine_one(
        &self,
        view: &CacheView<'_>,
        seed: u64,
        epoch: u64,
        index: u64,
        anchor: u32,
        positives_all: Option<Vec<u32>>,
        feat: Option<Features<'_>>,
        k0: usize,
    ) -> MineResult {
        let cfg = &self.cfg;
        let geo = self.geo;
        if positives_all.as_ref().is_some_and(|p| p.is_empty()) {
            return Ok(None);
        }
        let mut rng = tuple_rng(seed, epoch, index);
        let mut oldest: Option<i64> = None;
        let mut note = |row: u32| {
            let v = view.cache().step(row as usize);
            if v != NEVER {
                oldest = Some(oldest.map_or(v, |o: i64| o.min(v)));
            }
        };
        // Hard positives: the cached positives farthest from the anchor in feature space.
        let mut pos: Vec<u32> = Vec::with_capacity(cfg.positives);
        if let (true, Some(f)) = (cfg.hp && cfg.hard_positives > 0, &feat) {
            if cfg.compat {
                // The released code only sees the ranked (nearest 1000) part of its cache.
                let seen: std::collections::HashSet<u32> = f.ranked.iter().copied().collect();
                let mut cand: Vec<(f32, u32)> = positives_all
                    .as_deref()
                    .unwrap_or_default()
                    .iter()
                    .copied()
                    .filter(|p| seen.contains(p))
                    .map(|p| (source_dist(view.cache(), f.anchor, p), p))
                    .collect();
                cand.sort_by(|x, y| y.0.total_cmp(&x.0).then(x.1.cmp(&y.1)));
                pos.extend(cand.iter().take(cfg.hard_positives).map(|c| c.1));
            } else {
                pos.extend_from_slice(f.hard_pos);
            }
        }
        let hard_positives = pos.len();
        pos.iter().for_each(|&p| note(p));
        // Easy positives: random, without replacement from the rest (the released code: with
        // replacement): sampled from the grid when the positives were not enumerated.
        let need = cfg.positives - pos.len();
        let mut repeated = false;
        let sampled = match &positives_all {
            None if !cfg.compat => geo.sample_positives(anchor, &cfg.geo, need, &pos, &mut rng),
            _ => None,
        };
        if let Some(v) = sampled {
            pos.extend(v);
        } else {
            // Few positives (or compat mode): enumerate them.
            let positives_all = positives_all.unwrap_or_else(|| geo.positives(anchor, &cfg.geo));
            if positives_all.is_empty() {
                return Ok(None);
            }
            if cfg.compat {
                pos.extend((0..need).map(|_| positives_all[rng.random_range(0..positives_all.len())]));
            } else if positives_all.len() - hard_positives >= need {
                // Rejection keeps the draw uniform without replacement; cheap because at most
                // `positives` indices are ever excluded.
                let mut picked: Vec<usize> = Vec::with_capacity(need);
                while picked.len() < need {
                    let t = rng.random_range(0..positives_all.len());
                    if !picked.contains(&t) && !pos[..hard_positives].contains(&positives_all[t]) {
                        picked.push(t);
                    }
                }
                pos.extend(picked.into_iter().map(|i| positives_all[i]));
            } else {
                pos.extend(positives_all.iter().copied().filter(|p| !pos.contains(p)).collect::<Vec<_>>());
                repeated = true;
                while pos.len() < cfg.positives {
                    pos.push(positives_all[rng.random_range(0..positives_all.len())]);
                }
            }
        }
        // Hard negatives: nearest valid negatives, greedily under the PN rule.
        let mut negs: Vec<u32> = Vec::with_capacity(cfg.negatives + 1);
        if let (true, Some(f)) = (cfg.hard_negatives > 0, &feat) {
            let (a, ranked) = (f.anchor, f.ranked);
            let r2 = cfg.geo.r2;
            let greedy = |list: &[u32], negs: &mut Vec<u32>| {
                for &c in list {
                    if negs.len() == cfg.hard_negatives {
                        break;
                    }
                    if geo.valid_negative(anchor, c, negs, cfg.pn, r2) {
                        negs.push(c);
                    }
                }
            };
            greedy(ranked, &mut negs);
            // The batched search returns a prefix of the ranking (k0 long when the cache had
            // that many valid negatives); when PN used it up, search again 4× deeper, for as
            // many rounds as it takes or until the ranking holds every valid negative.
            let (mut k, mut got) = (k0, ranked.len());
            while !cfg.compat && negs.len() < cfg.hard_negatives && got == k && k < view.member_count() {
                k = (k * 4).min(view.member_count());
                negs.clear();
                let r2sq = r2 * r2;
                let accept = |_: usize, r: u32| geo.dist2(anchor, r) > r2sq;
                let (longer, _) = search_with_lists(
                    self.scorer,
                    view.cache(),
                    a,
                    k,
                    SearchOrder::Nearest,
                    view.rows(),
                    &accept,
                    None,
                );
                let list: Vec<u32> = longer[0].iter().map(|n| n.row).collect();
                greedy(&list, &mut negs);
                got = list.len();
            }
        }
        let hard_negatives = negs.len();
        negs.iter().for_each(|&n| note(n));
        let missing = cfg.negatives - negs.len();
        geo.random_negatives(anchor, &mut negs, missing, cfg.pn, cfg.geo.r2, &mut rng)?;
        let other = if cfg.other_negative {
            let mut all = negs.clone();
            geo.random_negatives(anchor, &mut all, 1, true, cfg.geo.r2, &mut rng)?;
            all.pop()
        } else {
            None
        };
        let pos_dist_m = pos.iter().map(|&p| geo.dist2(anchor, p).sqrt() as f32).collect();
        Ok(Some(Tuple {
            epoch,
            index,
            anchor,
            positives: pos,
            negatives: negs,
            other,
            pos_dist_m,
            hard_positives,
            hard_negatives,
            hard_wanted: if cfg.hp { cfg.hard_positives } else { 0 } + cfg.hard_negatives,
            cache_version: view.version,
            oldest_row_step: oldest,
            repeated_positives: repeated,
        }))
    }
}

#[cfg(test)]
mod tests;
