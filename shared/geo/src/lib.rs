//! Geometry of mining: a kd-tree (`kiddo`) over the train images' positions, positives by
//! radius and heading, negatives by rejection sampling, and the paper's epoch of anchors.
//!
//! # Layout
//! - [`GeoConfig`]: radii r1/r2, the yaw limit and whether yaw differences wrap around.
//! - [`GeoIndex`]: positions and headings of the train split, the tree, positives and negatives.
//! - [`epoch_anchors`]: one anchor per metre of the reference traversal (or every train image).
//!
//! Negatives never scan the N images: a random train image is drawn and rejected if it lies
//! within r2 of the anchor (or, with pairwise negatives, of any negative already chosen). The
//! draw count is bounded, so an impossible request is an error, never an endless loop.

use kiddo::{ImmutableKdTree, SquaredEuclidean};

mod mapped;
pub use mapped::Sharing;
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use quarry_store::{Split, Store};

/// Radii and heading limit of positives and negatives.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct GeoConfig {
    /// Positives lie within this distance of the anchor, metres (paper: 10; COLD: 1).
    pub r1: f64,
    /// Negatives lie beyond this distance, metres (paper: 25; COLD: 4).
    pub r2: f64,
    /// Positives differ in heading by less than this, radians (paper: 30°).
    pub max_yaw: f64,
    /// Take the heading difference with wrap-around (off only in the reference-code compatibility mode).
    pub wrap_yaw: bool,
    /// Positives only from other traversals than the anchor's. The paper takes any image within
    /// r1; at ~1 m spacing that includes the anchor's own neighbours, near-duplicates under the
    /// same condition, which the closest-positive losses then pick and learn no invariance from.
    pub other_traversal: bool,
}

impl Default for GeoConfig {
    fn default() -> Self {
        Self { r1: 10.0, r2: 25.0, max_yaw: 30f64.to_radians(), wrap_yaw: true, other_traversal: false }
    }
}

impl GeoConfig {
    /// The paper's radii for COLD Freiburg (indoor, metres are small).
    pub fn cold() -> Self {
        Self { r1: 1.0, r2: 4.0, ..Self::default() }
    }

    /// A store's own radii (its manifest's `mining`, e.g. COLD's metre-scale ones), else the
    /// paper's.
    pub fn of_store(store: &Store) -> Self {
        let d = Self::default();
        match store.manifest().mining {
            Some(m) => Self { r1: m.r1_m, r2: m.r2_m, max_yaw: m.max_yaw_deg.to_radians(), ..d },
            None => d,
        }
    }

    /// These radii with the ones `set` names replaced.
    pub fn with(self, set: Radii) -> Self {
        Self {
            r1: set.r1.unwrap_or(self.r1),
            r2: set.r2.unwrap_or(self.r2),
            max_yaw: set.max_yaw_deg.map_or(self.max_yaw, f64::to_radians),
            ..self
        }
    }

    /// cos(max_yaw) when the wrapped heading test can be a dot product of unit headings
    /// (|Δyaw| < limit ⟺ cos Δyaw > cos limit for limits up to π); None otherwise.
    pub fn heading_cos(&self) -> Option<f64> {
        (self.wrap_yaw && self.max_yaw <= std::f64::consts::PI).then(|| self.max_yaw.cos())
    }

    /// Checks the radii make sense (r1 < r2, both positive and finite).
    pub fn validate(&self) -> Result<(), GeoError> {
        if !(self.r1 > 0.0
            && self.r2.is_finite()
            && self.r1 < self.r2
            && self.max_yaw > 0.0
            && self.max_yaw.is_finite())
        {
            return Err(GeoError::BadConfig(format!(
                "need 0 < r1 < r2 and max_yaw > 0, got r1 = {}, r2 = {}, max_yaw = {}°",
                self.r1,
                self.r2,
                self.max_yaw.to_degrees()
            )));
        }
        Ok(())
    }
}

/// Radii a run sets (spec keys or flags); the ones left unset come from the store's manifest,
/// then the paper ([`GeoConfig::of_store`], [`GeoConfig::with`]).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Radii {
    /// Positive radius, metres.
    pub r1: Option<f64>,
    /// Negative radius, metres.
    pub r2: Option<f64>,
    /// Heading limit of positives, degrees.
    pub max_yaw_deg: Option<f64>,
}

/// Absolute heading difference in radians; with `wrap`, the shorter way round (in [0, π]).
pub fn yaw_diff(a: f64, b: f64, wrap: bool) -> f64 {
    let d = (a - b).abs();
    if wrap {
        let d = d.rem_euclid(std::f64::consts::TAU);
        d.min(std::f64::consts::TAU - d)
    } else {
        d
    }
}

/// Why a geometric query failed.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum GeoError {
    /// No valid negative could be found within the draw budget.
    #[error(
        "no valid negative for anchor {anchor}: found {have} of {want} after {draws} random draws among {n} train images \
         (each must lie beyond r2 = {r2} m of the anchor{pn}); the world is too small or too dense for these settings: \
         lower the negative count or r2{hint}"
    )]
    NoNegative {
        /// Anchor (train index).
        anchor: u32,
        /// Negatives found.
        have: usize,
        /// Negatives wanted.
        want: usize,
        /// Draws made.
        draws: usize,
        /// Train images.
        n: usize,
        /// r2, metres.
        r2: f64,
        /// " and of every other chosen negative" with PN.
        pn: &'static str,
        /// ", or disable pairwise negatives" with PN.
        hint: &'static str,
    },
    /// Settings are inconsistent.
    #[error("bad geometry settings: {0}")]
    BadConfig(String),
    /// The train split is empty.
    #[error("the store has no {0} images to mine from")]
    Empty(&'static str),
}

/// Positions and headings of the mining set (the train split) with a kd-tree over them, all in
/// one flat buffer: built here ([`GeoIndex::new`]) or mapped from the file beside the store that
/// every process of a run shares ([`GeoIndex::from_store`], module `mapped`).
pub struct GeoIndex {
    pos: &'static [[f64; 2]],
    yaw: &'static [f64],
    /// Unit heading vectors: with wrap-around, |Δyaw| < limit ⟺ cos Δyaw > cos limit, one dot product.
    heading: &'static [[f64; 2]],
    ids: &'static [u64],
    /// Traversal (store sequence) of each point, for [`GeoConfig::other_traversal`]; without
    /// them every image counts as its own traversal.
    traversal: Option<&'static [u32]>,
    /// Condition (the store's condition number) of each point, for
    /// [`EpochMode::ConditionBalanced`]; without them every image shares one condition.
    condition: Option<&'static [u8]>,
    tree: &'static mapped::ArchivedTree,
    /// Hashed grid of [`GRID_CELL`] cells over the points, for drawing random positives without
    /// enumerating all of them.
    grid: Grid,
    sharing: Sharing,
    /// Whether `ids` ascend (they do in an index of a store): [`GeoIndex::index_of`] searches.
    ids_ascending: bool,
    /// What every slice above points into (never moved or freed before them: the heap buffer
    /// or the map stays where it is while the struct moves).
    bytes: mapped::Bytes,
}

/// Cell size of the sampling grid, metres (the default r1).
pub const GRID_CELL: f64 = 10.0;
/// Draws per wanted random positive before [`GeoIndex::sample_positives`] gives up.
const DRAWS_PER_POSITIVE: usize = 48;

/// Points bucketed by cell: the occupied cells only, hashed, each naming its run of `items`
/// (points sorted by cell). Memory is bounded by the number of points, whatever the extent: a
/// store spanning 1,000 km, or one outlier fix at (0, 0), costs no more than a compact one.
struct Grid {
    cells: std::collections::HashMap<(i64, i64), (u32, u32)>,
    items: &'static [u32],
}

impl Grid {
    fn cell_of(p: &[f64; 2]) -> (i64, i64) {
        mapped::cell_of(p, GRID_CELL)
    }

    /// The item ranges of the occupied cells covering the square of half-side `r` around `p`.
    fn ranges(&self, p: [f64; 2], r: f64) -> Vec<(u32, u32)> {
        let (lo, hi) = (Self::cell_of(&[p[0] - r, p[1] - r]), Self::cell_of(&[p[0] + r, p[1] + r]));
        let mut out = Vec::new();
        // A radius spanning more cells than there are points: walk the points' cells instead.
        let span = (hi.0.saturating_sub(lo.0).saturating_add(1) as u128)
            * (hi.1.saturating_sub(lo.1).saturating_add(1) as u128);
        if span > self.cells.len() as u128 {
            let mut v: Vec<(u32, u32)> = self
                .cells
                .iter()
                .filter(|(c, _)| (lo.0..=hi.0).contains(&c.0) && (lo.1..=hi.1).contains(&c.1))
                .map(|(_, &r)| r)
                .collect();
            v.sort_unstable();
            return v;
        }
        for cy in lo.1..=hi.1 {
            for cx in lo.0..=hi.0 {
                if let Some(&r) = self.cells.get(&(cx, cy)) {
                    out.push(r);
                }
            }
        }
        out
    }
}

/// Draws per wanted negative before giving up (a valid one is found in a few draws in any real world).
const DRAWS_PER_NEGATIVE: usize = 2000;

impl GeoIndex {
    /// Builds the index over points (store id, easting/northing, yaw), in this process.
    pub fn new(ids: Vec<u64>, pos: Vec<[f64; 2]>, yaw: Vec<f64>) -> Result<Self, GeoError> {
        if pos.is_empty() {
            return Err(GeoError::Empty("train"));
        }
        assert!(ids.len() == pos.len() && yaw.len() == pos.len(), "ids, positions and yaws differ in length");
        Ok(Self::built(mapped::Parts { ids, pos, yaw, traversal: None, condition: None }))
    }

    fn built(parts: mapped::Parts) -> Self {
        Self::from_bytes(mapped::Bytes::Owned(mapped::encode(&parts, 0, GRID_CELL)), Sharing::Private)
    }

    /// The index over bytes in the file's layout, checked when they were mapped or built here.
    fn from_bytes(bytes: mapped::Bytes, sharing: Sharing) -> Self {
        let (l, n, n_cells) =
            mapped::check(bytes.as_slice(), None, GRID_CELL, false).expect("index bytes checked before use");
        let base = bytes.as_slice().as_ptr();
        /// A section of `n` values at byte `at` of the buffer at `base`.
        ///
        /// # Safety
        /// The section must lie inside the buffer, aligned for `T`, and the buffer must outlive
        /// every use of the slice.
        unsafe fn slice<T: bytemuck::Pod>(base: *const u8, at: usize, n: usize) -> &'static [T] {
            // SAFETY: the caller's contract; `T: Pod` is valid for any bits.
            unsafe { std::slice::from_raw_parts(base.add(at).cast::<T>(), n) }
        }
        // SAFETY: every section lies inside the buffer (`check` matched the layout to its length)
        // and starts 64-byte aligned in a buffer that is (an AlignedVec<64>, or a page-aligned
        // map); the buffer neither moves nor is freed while `self.bytes` lives, and the slices
        // never leave `self` with a longer lifetime. The archived tree was written by rkyv from a
        // tree over `pos` (when mapped, the checksum says the bytes are as written).
        let (pos, heading, yaw, ids, items, traversal, condition, cells, tree) = unsafe {
            (
                slice::<[f64; 2]>(base, l.pos, n),
                slice::<[f64; 2]>(base, l.heading, n),
                slice::<f64>(base, l.yaw, n),
                slice::<u64>(base, l.ids, n),
                slice::<u32>(base, l.items, n),
                l.traversal.map(|at| slice::<u32>(base, at, n)),
                l.condition.map(|at| slice::<u8>(base, at, n)),
                slice::<mapped::Cell>(base, l.cells, n_cells),
                rkyv::access_unchecked::<mapped::ArchivedTree>(slice::<u8>(base, l.tree, l.end - l.tree)),
            )
        };
        let cells = cells.iter().map(|c| ((c.cx, c.cy), (c.start, c.end))).collect();
        let ids_ascending = ids.windows(2).all(|w| w[0] < w[1]);
        Self {
            pos,
            yaw,
            heading,
            ids,
            traversal,
            condition,
            tree,
            grid: Grid { cells, items },
            sharing,
            ids_ascending,
            bytes,
        }
    }

    /// The points' columns, copied out (to build a variant of this index).
    fn parts(&self) -> mapped::Parts {
        mapped::Parts {
            ids: self.ids.to_vec(),
            pos: self.pos.to_vec(),
            yaw: self.yaw.to_vec(),
            traversal: self.traversal.map(<[u32]>::to_vec),
            condition: self.condition.map(<[u8]>::to_vec),
        }
    }

    /// Sets the traversal of every point (the store's sequence numbers).
    pub fn with_traversals(self, traversal: Vec<u32>) -> Self {
        assert_eq!(traversal.len(), self.pos.len(), "one traversal per point");
        Self::built(mapped::Parts { traversal: Some(traversal), ..self.parts() })
    }

    /// Sets the condition of every point (the store's condition numbers).
    pub fn with_conditions(self, condition: Vec<u8>) -> Self {
        assert_eq!(condition.len(), self.pos.len(), "one condition per point");
        Self::built(mapped::Parts { condition: Some(condition), ..self.parts() })
    }

    /// Condition of index `i` (0 when the index has none).
    pub fn condition(&self, i: u32) -> u8 {
        self.condition.map_or(0, |c| c[i as usize])
    }

    /// The index over a store's images of `split`, mapped from the file beside the store that
    /// the run's processes share (built there first by whichever process comes first; a
    /// private copy when the store's directory cannot hold it).
    pub fn from_store(store: &Store, split: Split) -> Result<Self, GeoError> {
        let (key, n) = mapped::key_of(store, split);
        if n == 0 {
            return Err(GeoError::Empty(split.name()));
        }
        let (bytes, sharing) = mapped::shared_bytes(store, split, key, GRID_CELL);
        Ok(Self::from_bytes(bytes, sharing))
    }

    /// Whether this index is shared with the run's other processes, and where from.
    pub fn sharing(&self) -> &Sharing {
        &self.sharing
    }

    /// Bytes the index takes (shared through the page cache when mapped).
    pub fn byte_len(&self) -> usize {
        self.bytes.as_slice().len()
    }

    /// Number of indexed images.
    pub fn len(&self) -> usize {
        self.pos.len()
    }

    /// True when empty (never: construction refuses it).
    pub fn is_empty(&self) -> bool {
        self.pos.is_empty()
    }

    /// Position of index `i`.
    pub fn pos(&self, i: u32) -> [f64; 2] {
        self.pos[i as usize]
    }

    /// Heading of index `i`.
    pub fn yaw(&self, i: u32) -> f64 {
        self.yaw[i as usize]
    }

    /// Store image id of index `i`.
    pub fn image_id(&self, i: u32) -> u64 {
        self.ids[i as usize]
    }

    /// Index of the image with store id `id` (None when it is not indexed): a binary search of
    /// the ids, which an index of a store holds in ascending order; a scan otherwise.
    pub fn index_of(&self, id: u64) -> Option<u32> {
        match self.ids_ascending {
            true => self.ids.binary_search(&id).ok(),
            false => self.ids.iter().position(|&x| x == id),
        }
        .map(|i| i as u32)
    }

    /// Squared distance between two indexed images.
    #[inline]
    pub fn dist2(&self, a: u32, b: u32) -> f64 {
        let (p, q) = (self.pos[a as usize], self.pos[b as usize]);
        (p[0] - q[0]) * (p[0] - q[0]) + (p[1] - q[1]) * (p[1] - q[1])
    }

    /// Indices within `r` of `p` (inclusive), sorted.
    pub fn within(&self, p: [f64; 2], r: f64) -> Vec<u32> {
        let mut v: Vec<u32> =
            self.tree.within_unsorted::<SquaredEuclidean>(&p, r * r).into_iter().map(|n| n.item as u32).collect();
        v.sort_unstable();
        v
    }

    /// Positives of anchor `a`: within r1 and |Δyaw| < max_yaw, the anchor itself excluded.
    /// The order is the tree's traversal order: arbitrary but the same on every run and process.
    pub fn positives(&self, a: u32, cfg: &GeoConfig) -> Vec<u32> {
        let near = self.tree.within_unsorted::<SquaredEuclidean>(&self.pos[a as usize], cfg.r1 * cfg.r1);
        let cos = cfg.heading_cos();
        near.into_iter()
            .map(|n| n.item as u32)
            .filter(|&i| i != a && self.traversal_ok(a, i, cfg) && self.heading_ok(a, i, cfg, cos))
            .collect()
    }

    /// True when `i` is a positive of `a` (within r1, heading close, not `a` itself, and of
    /// another traversal when [`GeoConfig::other_traversal`]).
    #[inline]
    pub fn is_positive(&self, a: u32, i: u32, cfg: &GeoConfig) -> bool {
        i != a
            && self.traversal_ok(a, i, cfg)
            && self.dist2(a, i) <= cfg.r1 * cfg.r1
            && self.heading_ok(a, i, cfg, cfg.heading_cos())
    }

    /// The traversal test of positives.
    #[inline]
    fn traversal_ok(&self, a: u32, i: u32, cfg: &GeoConfig) -> bool {
        match (self.traversal, cfg.other_traversal) {
            (Some(t), true) => t[a as usize] != t[i as usize],
            _ => true,
        }
    }

    /// The heading test; `cos` is [`GeoConfig::heading_cos`], computed once per query by callers.
    #[inline]
    fn heading_ok(&self, a: u32, i: u32, cfg: &GeoConfig, cos: Option<f64>) -> bool {
        match cos {
            Some(min_cos) => {
                let (h, g) = (self.heading[a as usize], self.heading[i as usize]);
                h[0] * g[0] + h[1] * g[1] > min_cos
            }
            None => yaw_diff(self.yaw[i as usize], self.yaw[a as usize], cfg.wrap_yaw) < cfg.max_yaw,
        }
    }

    /// Draws `count` distinct positives of `a` uniformly at random, none of them in `exclude`,
    /// without enumerating the positives: candidates are drawn uniformly from the grid cells
    /// around the anchor and kept when they are positives. Returns `None` when the draw budget
    /// runs out (an anchor with few or no positives); the caller then enumerates them.
    pub fn sample_positives(
        &self,
        a: u32,
        cfg: &GeoConfig,
        count: usize,
        exclude: &[u32],
        rng: &mut impl Rng,
    ) -> Option<Vec<u32>> {
        let ranges = self.grid.ranges(self.pos[a as usize], cfg.r1);
        let total: u32 = ranges.iter().map(|(x, y)| y - x).sum();
        let mut out = Vec::with_capacity(count);
        if total == 0 {
            return (count == 0).then_some(out);
        }
        for _ in 0..DRAWS_PER_POSITIVE * count.max(1) {
            if out.len() == count {
                break;
            }
            let mut u = rng.random_range(0..total);
            let mut item = 0;
            for &(x, y) in &ranges {
                if u < y - x {
                    item = self.grid.items[(x + u) as usize];
                    break;
                }
                u -= y - x;
            }
            if self.is_positive(a, item, cfg) && !exclude.contains(&item) && !out.contains(&item) {
                out.push(item);
            }
        }
        (out.len() == count).then_some(out)
    }

    /// A kd-tree over a subset of the indexed images (e.g. the cached ones), for radius queries
    /// that only concern that subset.
    pub fn subset(&self, members: &[u32]) -> PointSet {
        let pos: Vec<[f64; 2]> = members.iter().map(|&m| self.pos[m as usize]).collect();
        let tree = (!pos.is_empty()).then(|| ImmutableKdTree::new_from_slice(&pos));
        PointSet { tree, items: members.to_vec() }
    }

    /// True when `c` may join `chosen` as a negative of `anchor`: beyond r2 of the anchor, not
    /// already chosen, and with `pn` beyond r2 of every chosen negative.
    #[inline]
    pub fn valid_negative(&self, anchor: u32, c: u32, chosen: &[u32], pn: bool, r2: f64) -> bool {
        let r2sq = r2 * r2;
        self.dist2(anchor, c) > r2sq && !chosen.contains(&c) && (!pn || chosen.iter().all(|&o| self.dist2(o, c) > r2sq))
    }

    /// Adds `count` random negatives of `anchor` to `chosen` by rejection sampling (PN rule
    /// applied against everything already in `chosen` when `pn`).
    pub fn random_negatives(
        &self,
        anchor: u32,
        chosen: &mut Vec<u32>,
        count: usize,
        pn: bool,
        r2: f64,
        rng: &mut impl Rng,
    ) -> Result<(), GeoError> {
        let want = chosen.len() + count;
        let budget = DRAWS_PER_NEGATIVE * count.max(1);
        let mut draws = 0;
        while chosen.len() < want {
            if draws == budget {
                return Err(GeoError::NoNegative {
                    anchor,
                    have: chosen.len(),
                    want,
                    draws,
                    n: self.len(),
                    r2,
                    pn: if pn { " and of every other chosen negative" } else { "" },
                    hint: if pn { ", or disable pairwise negatives" } else { "" },
                });
            }
            draws += 1;
            let c = rng.random_range(0..self.len() as u32);
            if self.valid_negative(anchor, c, chosen, pn, r2) {
                chosen.push(c);
            }
        }
        Ok(())
    }
}

/// A subset of a [`GeoIndex`] with its own kd-tree.
pub struct PointSet {
    tree: Option<ImmutableKdTree<f64, 2>>,
    items: Vec<u32>,
}

impl PointSet {
    /// The subset's members that are positives of `a` (an index of `geo`), sorted.
    pub fn positives(&self, geo: &GeoIndex, a: u32, cfg: &GeoConfig) -> Vec<u32> {
        let Some(tree) = &self.tree else { return Vec::new() };
        let mut v: Vec<u32> = tree
            .within_unsorted::<SquaredEuclidean>(&geo.pos(a), cfg.r1 * cfg.r1)
            .into_iter()
            .map(|n| self.items[n.item as usize])
            .filter(|&i| geo.is_positive(a, i, cfg))
            .collect();
        v.sort_unstable();
        v
    }
}

/// How an epoch's anchors are chosen.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum EpochMode {
    /// The paper's: one anchor per metre of the reference traversal, a random train image within
    /// 1 m of that point (any traversal).
    ReferenceMetre,
    /// One anchor per metre of the reference traversal as in [`EpochMode::ReferenceMetre`], but
    /// drawn in two stages: a condition uniformly among those with a train image within 1 m, then
    /// an image of it. Each condition is then an anchor equally often wherever every condition
    /// passed, however many traversals of each the store holds.
    ConditionBalanced,
    /// Every train image once.
    AllTrain,
}

/// [`EpochMode::parse`] as a clap value parser, naming the choices when it fails.
pub fn parse_epoch_mode(s: &str) -> Result<EpochMode, String> {
    EpochMode::parse(s).ok_or_else(|| format!("`{s}`: use reference-metre or condition-balanced"))
}

impl EpochMode {
    /// Parses the spec/CLI name: `reference-metre` or `condition-balanced`.
    pub fn parse(s: &str) -> Option<Self> {
        match s {
            "reference-metre" => Some(Self::ReferenceMetre),
            "condition-balanced" => Some(Self::ConditionBalanced),
            _ => None,
        }
    }

    /// The spec/CLI name.
    pub fn name(self) -> &'static str {
        match self {
            Self::ReferenceMetre => "reference-metre",
            Self::ConditionBalanced => "condition-balanced",
            Self::AllTrain => "all-train",
        }
    }
}

/// Points along a track every `step` metres, not bridging gaps longer than `max_gap`.
pub fn resample_track(track: &[[f64; 2]], step: f64, max_gap: f64) -> Vec<[f64; 2]> {
    let mut out = Vec::new();
    let mut carry = 0.0;
    for w in track.windows(2) {
        let (a, b) = (w[0], w[1]);
        let len = ((b[0] - a[0]).powi(2) + (b[1] - a[1]).powi(2)).sqrt();
        if len > max_gap {
            carry = 0.0;
            continue;
        }
        let mut s = carry;
        while s < len {
            let t = s / len;
            out.push([a[0] + (b[0] - a[0]) * t, a[1] + (b[1] - a[1]) * t]);
            s += step;
        }
        carry = s - len;
    }
    out
}

/// Where an epoch's anchors are drawn (a random train image within 1 m of each point): every
/// metre of the reference track where it is dense (steps of at most [`MAX_TRACK_GAP_M`]), and
/// every reference position no such point comes near, so a track of places farther apart
/// (Pittsburgh's, Nordland's frames 100 m apart) gives one anchor per place instead of none.
pub fn anchor_points(track: &[[f64; 2]]) -> Vec<[f64; 2]> {
    let mut points = resample_track(track, 1.0, MAX_TRACK_GAP_M);
    // A dense stretch's positions lie within a metre of its samples; the rest are places alone.
    let near = nearest_distances(track, &points);
    points.extend(track.iter().zip(near).filter(|(_, d)| *d > 1.5).map(|(p, _)| *p));
    points
}

/// The longest step of the reference track that its per-metre anchors bridge, metres.
pub const MAX_TRACK_GAP_M: f64 = 20.0;

/// The anchors (train indices) of `epoch`, shuffled deterministically from `(seed, epoch)`.
/// `reference_track` is the reference traversal's train-split positions in time order.
pub fn epoch_anchors(
    index: &GeoIndex,
    reference_track: &[[f64; 2]],
    mode: EpochMode,
    seed: u64,
    epoch: u64,
) -> Vec<u32> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ epoch.wrapping_mul(0x9E37_79B9_7F4A_7C15));
    let mut anchors: Vec<u32> = match mode {
        EpochMode::AllTrain => (0..index.len() as u32).collect(),
        EpochMode::ReferenceMetre => anchor_points(reference_track)
            .into_iter()
            .filter_map(|p| {
                let near = index.within(p, 1.0);
                (!near.is_empty()).then(|| near[rng.random_range(0..near.len())])
            })
            .collect(),
        EpochMode::ConditionBalanced => anchor_points(reference_track)
            .into_iter()
            .filter_map(|p| {
                let near = index.within(p, 1.0);
                if near.is_empty() {
                    return None;
                }
                let mut conditions: Vec<u8> = near.iter().map(|&i| index.condition(i)).collect();
                conditions.sort_unstable();
                conditions.dedup();
                let c = conditions[rng.random_range(0..conditions.len())];
                let of: Vec<u32> = near.into_iter().filter(|&i| index.condition(i) == c).collect();
                Some(of[rng.random_range(0..of.len())])
            })
            .collect(),
    };
    anchors.shuffle(&mut rng);
    anchors
}

/// The reference track of a store: train-split positions of the sequence tagged `reference` in
/// the manifest (or, failing that, of the train sequence with most images), in time order.
pub fn reference_track(store: &Store) -> Vec<[f64; 2]> {
    let m = store.manifest();
    let entries = store.entries();
    let tagged = m.sequences.iter().position(|s| s.conditions.iter().any(|c| c == "reference"));
    let seq = tagged.map(|s| s as u32).unwrap_or_else(|| {
        let mut counts = vec![0usize; m.sequences.len()];
        entries.iter().filter(|e| e.split == Split::Train as u8).for_each(|e| counts[e.sequence as usize] += 1);
        (0..counts.len()).max_by_key(|&i| counts[i]).unwrap_or(0) as u32
    });
    let mut pts: Vec<(i64, [f64; 2])> = entries
        .iter()
        .filter(|e| e.sequence == seq && e.split == Split::Train as u8)
        .map(|e| (e.timestamp_us, [e.easting, e.northing]))
        .collect();
    pts.sort_by_key(|p| p.0);
    pts.into_iter().map(|p| p.1).collect()
}

/// What a store's spacing allows an epoch under some radii, checked before a run starts (see
/// [`check_epoch`]).
#[derive(Clone, Debug, PartialEq)]
pub struct EpochCheck {
    /// Train images.
    pub train: usize,
    /// Positions of the reference track.
    pub track: usize,
    /// Median step between consecutive reference positions, metres.
    pub track_step_m: f64,
    /// Anchors of the first epoch.
    pub anchors: usize,
    /// Anchors whose positives were counted (all, or an even sample of 2,000).
    pub sampled: usize,
    /// Of those, anchors with at least one positive.
    pub with_positive: usize,
    /// Median positives per sampled anchor.
    pub median_positives: usize,
    /// The positive radius, metres.
    pub r1: f64,
    /// Anchors tried for room for their negatives (an even sample of at most 200), and of
    /// those, the ones with room.
    pub negatives_tried: usize,
    /// See `negatives_tried`.
    pub negatives_room: usize,
}

impl std::fmt::Display for EpochCheck {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{} train images; reference track of {} positions, {:.1} m apart (median); an epoch of {} anchors, \
             {:.0}% with a positive within r1 = {} m (median {} positives), {:.0}% with room for their negatives",
            self.train,
            self.track,
            self.track_step_m,
            self.anchors,
            100.0 * self.with_positive as f64 / self.sampled.max(1) as f64,
            self.r1,
            self.median_positives,
            100.0 * self.negatives_room as f64 / self.negatives_tried.max(1) as f64
        )
    }
}

/// Checks what `store`'s train split and reference track give an epoch under `cfg` (the
/// first epoch's anchors of `seed`, their positives, and room for `negatives` negatives beyond
/// r2, pairwise with `pn`), so that a store whose spacing cannot train is refused before any
/// process starts, with what to change.
pub fn check_epoch(
    store: &Store,
    cfg: &GeoConfig,
    seed: u64,
    negatives: usize,
    pn: bool,
) -> Result<EpochCheck, String> {
    let index = GeoIndex::from_store(store, Split::Train).map_err(|e| e.to_string())?;
    let track = reference_track(store);
    let mut steps: Vec<f64> =
        track.windows(2).map(|w| ((w[1][0] - w[0][0]).powi(2) + (w[1][1] - w[0][1]).powi(2)).sqrt()).collect();
    steps.sort_by(f64::total_cmp);
    let track_step_m = steps.get(steps.len() / 2).copied().unwrap_or(0.0);
    let anchors = epoch_anchors(&index, &track, EpochMode::ReferenceMetre, seed, 0);
    if anchors.is_empty() {
        return Err(format!(
            "the store has {} train images but no anchors: its reference track (the train images of the sequence \
             tagged `reference`, else of the largest train sequence) has {} positions and none has a train image \
             within 1 m; check the store's splits (`quarry store inspect`)",
            index.len(),
            track.len()
        ));
    }
    let stride = anchors.len().div_ceil(2000);
    let mut counts: Vec<usize> = anchors.iter().step_by(stride).map(|&a| index.positives(a, cfg).len()).collect();
    let with_positive = counts.iter().filter(|&&c| c > 0).count();
    counts.sort_unstable();
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let tried: Vec<u32> = anchors.iter().step_by(anchors.len().div_ceil(200)).copied().collect();
    let negatives_room = tried
        .iter()
        .filter(|&&a| index.random_negatives(a, &mut Vec::new(), negatives, pn, cfg.r2, &mut rng).is_ok())
        .count();
    let check = EpochCheck {
        train: index.len(),
        track: track.len(),
        track_step_m,
        anchors: anchors.len(),
        sampled: counts.len(),
        with_positive,
        median_positives: counts[counts.len() / 2],
        r1: cfg.r1,
        negatives_tried: tried.len(),
        negatives_room,
    };
    if with_positive == 0 {
        return Err(format!(
            "no anchor has a positive ({check}): a positive lies within r1 of its anchor, heading within {:.0}°{}; \
             raise [mining] r1 above the spacing of the places, or import a second traversal of them",
            cfg.max_yaw.to_degrees(),
            if cfg.other_traversal { ", of another traversal" } else { "" }
        ));
    }
    if negatives_room == 0 {
        return Err(format!(
            "no anchor has room for {negatives} negatives beyond r2 = {} m{} ({check}): the train region is too small \
             or too dense for these settings; lower [mining] negatives or r2",
            cfg.r2,
            if pn { " and of each other (pn)" } else { "" }
        ));
    }
    Ok(check)
}

/// For each point of `from`, the distance in metres to the nearest point of `to` (infinite when
/// `to` is empty): what a buffer between regions and a store's separation are measured with.
pub fn nearest_distances(from: &[[f64; 2]], to: &[[f64; 2]]) -> Vec<f64> {
    if to.is_empty() {
        return vec![f64::INFINITY; from.len()];
    }
    let tree: ImmutableKdTree<f64, 2> = ImmutableKdTree::new_from_slice(to);
    from.iter().map(|p| tree.nearest_one::<SquaredEuclidean>(p).distance.sqrt()).collect()
}

/// How far the images a network is trained on lie from those it is evaluated on.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Separation {
    /// The smallest distance from a train image to a test, query or reference image, metres.
    pub metres: f64,
    /// That train image's id.
    pub train_id: u64,
    /// The nearest held-out image to it.
    pub held_id: u64,
}

/// Splits a network never trains on and is evaluated on: test, query, reference.
pub fn held_out(split: u8) -> bool {
    [Split::Test, Split::Query, Split::Reference].iter().any(|&s| s as u8 == split)
}

/// The separation of `store`'s train split from its evaluation splits ([`held_out`]); None
/// when either is empty. Under 25 m (the paper's negative radius) an evaluation reports places
/// the network has seen.
pub fn separation(store: &Store) -> Option<Separation> {
    let entries = store.entries();
    let (mut train, mut held) = (Vec::new(), Vec::new());
    for e in entries {
        if e.split == Split::Train as u8 {
            train.push(e);
        } else if held_out(e.split) {
            held.push(e);
        }
    }
    if train.is_empty() || held.is_empty() {
        return None;
    }
    let pos =
        |v: &[&quarry_store::IndexEntry]| -> Vec<[f64; 2]> { v.iter().map(|e| [e.easting, e.northing]).collect() };
    let held_pos = pos(&held);
    let tree: ImmutableKdTree<f64, 2> = ImmutableKdTree::new_from_slice(&held_pos);
    train
        .iter()
        .map(|e| (e, tree.nearest_one::<SquaredEuclidean>(&[e.easting, e.northing])))
        .min_by(|a, b| a.1.distance.total_cmp(&b.1.distance))
        .map(|(e, n)| Separation {
            metres: n.distance.sqrt(),
            train_id: e.image_id,
            held_id: held[n.item as usize].image_id,
        })
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn grid(n: usize, spacing: f64) -> GeoIndex {
        let pos: Vec<[f64; 2]> = (0..n).map(|i| [(i % 50) as f64 * spacing, (i / 50) as f64 * spacing]).collect();
        let yaw = (0..n).map(|i| (i as f64 * 0.7) % 6.0 - 3.0).collect();
        GeoIndex::new((0..n as u64).collect(), pos, yaw).unwrap()
    }

    #[test]
    fn yaw_difference_wraps_around() {
        let (a, b) = (179f64.to_radians(), (-179f64).to_radians());
        assert!((yaw_diff(a, b, true).to_degrees() - 2.0).abs() < 1e-9);
        assert!((yaw_diff(a, b, false).to_degrees() - 358.0).abs() < 1e-9);
    }

    proptest! {
        #[test]
        fn positives_match_brute_force(n in 2usize..600, spacing in 0.5f64..6.0, a in 0usize..600) {
            let g = grid(n, spacing);
            let a = (a % n) as u32;
            let cfg = GeoConfig::default();
            let mut got = g.positives(a, &cfg);
            got.sort_unstable();
            let want: Vec<u32> = (0..n as u32)
                .filter(|&i| i != a && g.dist2(a, i) <= cfg.r1 * cfg.r1 && yaw_diff(g.yaw(i), g.yaw(a), true) < cfg.max_yaw)
                .collect();
            prop_assert_eq!(got, want);
        }

        #[test]
        fn other_traversal_positives_skip_the_anchors_traversal(n in 2usize..600, lanes in 1u32..5, a in 0usize..600) {
            let g = grid(n, 1.0).with_traversals((0..n as u32).map(|i| i % lanes).collect());
            let a = (a % n) as u32;
            let any = GeoConfig::default();
            let other = GeoConfig { other_traversal: true, ..any };
            let got = g.positives(a, &other);
            let want: Vec<u32> = g.positives(a, &any).into_iter().filter(|&i| i % lanes != a % lanes).collect();
            prop_assert_eq!(&got, &want);
            prop_assert!(got.iter().all(|&i| g.is_positive(a, i, &other)));
            let mut rng = ChaCha8Rng::seed_from_u64(a as u64);
            if let Some(drawn) = g.sample_positives(a, &other, got.len().min(3), &[], &mut rng) {
                prop_assert!(drawn.iter().all(|i| got.contains(i)));
            }
        }

        #[test]
        fn random_negatives_obey_radii(n in 50usize..2000, seed in 0u64..500, pn in any::<bool>()) {
            let g = grid(n, 4.0);
            let cfg = GeoConfig::default();
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            let a = (seed as usize % n) as u32;
            let mut chosen = Vec::new();
            match g.random_negatives(a, &mut chosen, 6, pn, cfg.r2, &mut rng) {
                Ok(()) => {
                    prop_assert_eq!(chosen.len(), 6);
                    for (i, &c) in chosen.iter().enumerate() {
                        prop_assert!(g.dist2(a, c) > cfg.r2 * cfg.r2);
                        prop_assert!(!chosen[..i].contains(&c));
                        if pn {
                            for &o in &chosen[..i] {
                                prop_assert!(g.dist2(o, c) > cfg.r2 * cfg.r2);
                            }
                        }
                    }
                }
                Err(GeoError::NoNegative { .. }) => {
                    // Only acceptable when the grid is genuinely too small: its extent is below
                    // what 6 mutually distant negatives need.
                    prop_assert!(n <= 400, "gave up on a {} image grid", n);
                }
                Err(e) => prop_assert!(false, "{}", e),
            }
        }
    }

    proptest! {
        #[test]
        fn sampled_positives_are_distinct_positives(n in 2usize..800, spacing in 0.3f64..4.0, a in 0usize..800, seed in 0u64..100) {
            let g = grid(n, spacing);
            let a = (a % n) as u32;
            let cfg = GeoConfig::default();
            let all = g.positives(a, &cfg);
            let exclude: Vec<u32> = all.iter().copied().take(2).collect();
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            match g.sample_positives(a, &cfg, 6, &exclude, &mut rng) {
                Some(v) => {
                    prop_assert_eq!(v.len(), 6);
                    for (k, p) in v.iter().enumerate() {
                        prop_assert!(all.contains(p) && !exclude.contains(p) && !v[..k].contains(p));
                    }
                }
                // Giving up is only allowed when there are few positives to find.
                None => prop_assert!(all.len() < 6 + 2 + 24, "gave up with {} positives", all.len()),
            }
            let members: Vec<u32> = (0..n as u32).filter(|i| i % 3 == 0).collect();
            let set = g.subset(&members);
            let mut want: Vec<u32> = all.iter().copied().filter(|i| i % 3 == 0).collect();
            want.sort_unstable();
            prop_assert_eq!(set.positives(&g, a, &cfg), want);
        }
    }

    #[test]
    fn impossible_negatives_are_an_error_not_a_hang() {
        let g = grid(30, 0.5); // all within 25 m of each other
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let err = g.random_negatives(0, &mut Vec::new(), 3, true, 25.0, &mut rng).unwrap_err();
        assert!(err.to_string().contains("too small or too dense"), "{err}");
        assert!(GeoConfig { r1: 30.0, ..GeoConfig::default() }.validate().is_err());
    }

    #[test]
    fn epoch_has_one_anchor_per_metre_and_is_deterministic() {
        let pos: Vec<[f64; 2]> = (0..400).map(|i| [i as f64 * 0.5, 0.0]).collect();
        let g = GeoIndex::new((0..400).collect(), pos.clone(), vec![0.0; 400]).unwrap();
        let track: Vec<[f64; 2]> = (0..100).map(|i| [i as f64 * 2.0, 0.0]).collect();
        let a = epoch_anchors(&g, &track, EpochMode::ReferenceMetre, 5, 0);
        assert_eq!(a.len(), 198);
        assert_eq!(a, epoch_anchors(&g, &track, EpochMode::ReferenceMetre, 5, 0));
        assert_ne!(a, epoch_anchors(&g, &track, EpochMode::ReferenceMetre, 5, 1));
        for &i in &a {
            assert!(g.pos(i)[0] <= 198.0 + 1.0);
        }
        assert_eq!(epoch_anchors(&g, &track, EpochMode::AllTrain, 5, 0).len(), 400);
        // Gaps longer than 20 m are not bridged, and their ends are covered already.
        let gap = [[0.0, 0.0], [10.0, 0.0], [150.0, 0.0], [160.0, 0.0]];
        assert_eq!(resample_track(&gap, 1.0, 20.0).len(), 20);
        assert_eq!(anchor_points(&gap).len(), 20);
        assert_eq!(anchor_points(&track).len(), 198, "a dense track: one point per metre, nothing more");
    }

    #[test]
    fn condition_balanced_anchors_give_each_condition_its_share_however_many_traversals_it_has() {
        // Along 300 m, condition 0 passed five times (lanes 0.1 m apart), condition 1 once.
        let lanes = [(0u8, 0.0), (0, 0.1), (0, 0.2), (0, 0.3), (0, 0.4), (1, 0.5)];
        let (mut pos, mut cond) = (Vec::new(), Vec::new());
        for &(c, y) in &lanes {
            for x in 0..600 {
                pos.push([x as f64 * 0.5, y]);
                cond.push(c);
            }
        }
        let n = pos.len();
        let g = GeoIndex::new((0..n as u64).collect(), pos, vec![0.0; n]).unwrap().with_conditions(cond);
        let track: Vec<[f64; 2]> = (0..300).map(|i| [i as f64, 0.0]).collect();
        let share = |mode| {
            let a = epoch_anchors(&g, &track, mode, 7, 0);
            (a.len(), a.iter().filter(|&&i| g.condition(i) == 1).count() as f64 / a.len() as f64)
        };
        let (plain, plain_share) = share(EpochMode::ReferenceMetre);
        let (balanced, balanced_share) = share(EpochMode::ConditionBalanced);
        assert_eq!(plain, balanced, "one anchor per metre either way");
        assert!((plain_share - 1.0 / 6.0).abs() < 0.06, "by traversal: {plain_share}");
        assert!((balanced_share - 0.5).abs() < 0.08, "by condition: {balanced_share}");
        let a = epoch_anchors(&g, &track, EpochMode::ConditionBalanced, 7, 0);
        assert_eq!(a, epoch_anchors(&g, &track, EpochMode::ConditionBalanced, 7, 0), "deterministic");
        assert_eq!(EpochMode::parse("condition-balanced"), Some(EpochMode::ConditionBalanced));
        assert_eq!(EpochMode::parse(EpochMode::ReferenceMetre.name()), Some(EpochMode::ReferenceMetre));
        assert_eq!(EpochMode::parse("all"), None);
    }

    #[test]
    fn a_track_of_places_100_m_apart_gives_one_anchor_per_place() {
        // Two traversals of 30 places 100 m apart, the second 2 m beside the first.
        let pos: Vec<[f64; 2]> = (0..60).map(|i| [100.0 * (i % 30) as f64, 2.0 * (i / 30) as f64]).collect();
        let g = GeoIndex::new((0..60).collect(), pos.clone(), vec![0.0; 60]).unwrap();
        let track = &pos[..30];
        assert!(resample_track(track, 1.0, MAX_TRACK_GAP_M).is_empty(), "per metre: none");
        let a = epoch_anchors(&g, track, EpochMode::ReferenceMetre, 3, 0);
        assert_eq!(a.len(), 30);
        let mut places: Vec<u32> = a.iter().map(|&i| i % 30).collect();
        places.sort_unstable();
        assert_eq!(places, (0..30).collect::<Vec<_>>(), "every place once");
    }
}

#[cfg(test)]
mod extent_tests {
    use super::*;

    #[test]
    fn a_store_spanning_1000_km_with_an_outlier_at_the_origin_mines_normally() {
        // Two dense clusters 1,000 km apart in UTM-like coordinates, and one bad fix at (0, 0).
        let mut pos = vec![[0.0, 0.0]];
        for k in 0..4000 {
            // Each a 2.8 km street: 4 lanes 1.5 m apart, a fix every 2.8 m in each.
            let (x, y) = ((k / 4) as f64 * 2.8, (k % 4) as f64 * 1.5);
            pos.push([600_000.0 + x, 5_700_000.0 + y]);
            pos.push([1_600_000.0 + x, 5_700_000.0 + y]);
        }
        let n = pos.len();
        let g = GeoIndex::new((0..n as u64).collect(), pos, vec![0.0; n]).unwrap();
        assert!(g.grid.cells.len() <= n, "the grid holds {} cells for {n} points", g.grid.cells.len());
        let cfg = GeoConfig::default();
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let a = 1 + 2 * 2100;
        let got = g.sample_positives(a, &cfg, 12, &[], &mut rng).expect("positives around a dense anchor");
        assert!(got.iter().all(|&p| g.is_positive(a, p, &cfg)));
        let mut negs = Vec::new();
        g.random_negatives(a, &mut negs, 12, true, cfg.r2, &mut rng).unwrap();
        assert_eq!(negs.len(), 12);
        // The outlier has no positives, and nothing breaks.
        assert_eq!(g.sample_positives(0, &cfg, 3, &[], &mut rng), None);
        assert!(g.positives(0, &cfg).is_empty());
    }
}
