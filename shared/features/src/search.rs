//! Exact k-nearest / k-farthest search of a batch of queries against cached rows.
//!
//! Two passes. The first processes rows in fixed blocks of [`BLOCK`]: a [`Scorer`] multiplies
//! each block against all queries (by default [`F32Gemm`]: the block converted from f16 to f32
//! once, one single-threaded GEMM), and squared distances `|q|² + |r|² − 2 q·r` feed one bounded
//! heap per query plus every candidate within the scorer's error margin of that heap's
//! threshold. Threads take disjoint ranges of blocks; heaps and candidates are merged. The
//! second pass re-scores the candidates with [`exact_dist`], so the result is exact and the same
//! for any scorer (f32, or bf16 on matrix units) and any number of threads (ties by row index).

use std::cmp::Ordering;
use std::collections::BinaryHeap;

use half::f16;
use half::slice::HalfFloatSliceExt;
use rayon::prelude::*;

use crate::shared::RowRead;
use crate::store::{FeatureCache, NEVER};

/// Rows per block.
pub const BLOCK: usize = 1024;

/// Which end of the distance ranking to return.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SearchOrder {
    /// The k smallest distances.
    Nearest,
    /// The k largest distances.
    Farthest,
}

/// One search result: a row and its squared Euclidean distance to the query.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Neighbour {
    /// Row index in the cache.
    pub row: u32,
    /// Squared Euclidean distance ([`exact_dist`]).
    pub dist: f32,
}

/// Heap entry ordered so that the heap's top is the entry to evict first.
#[derive(Clone, Copy, Debug)]
struct Entry {
    key: f32, // dist for Nearest, -dist for Farthest: the heap keeps the k smallest keys
    row: u32,
}

impl PartialEq for Entry {
    fn eq(&self, o: &Self) -> bool {
        self.cmp(o) == Ordering::Equal
    }
}
impl Eq for Entry {}
impl PartialOrd for Entry {
    fn partial_cmp(&self, o: &Self) -> Option<Ordering> {
        Some(self.cmp(o))
    }
}
impl Ord for Entry {
    fn cmp(&self, o: &Self) -> Ordering {
        self.key.total_cmp(&o.key).then(self.row.cmp(&o.row))
    }
}

struct TopK {
    k: usize,
    heap: BinaryHeap<Entry>,
}

impl TopK {
    fn new(k: usize) -> Self {
        Self { k, heap: BinaryHeap::with_capacity(k + 1) }
    }

    /// The k-th smallest key so far (infinite until k keys were seen).
    #[inline]
    fn threshold(&self) -> f32 {
        if self.heap.len() < self.k {
            f32::INFINITY
        } else {
            self.heap.peek().expect("full").key
        }
    }

    #[inline]
    fn would_take(&self, key: f32, row: u32) -> bool {
        if self.k == 0 {
            return false;
        }
        self.heap.len() < self.k || Entry { key, row } < *self.heap.peek().expect("non-empty when full")
    }

    #[inline]
    fn push(&mut self, key: f32, row: u32) {
        if self.heap.len() < self.k {
            self.heap.push(Entry { key, row });
        } else if let Some(mut top) = self.heap.peek_mut() {
            *top = Entry { key, row };
        }
    }

    fn merge(&mut self, other: TopK) {
        for e in other.heap {
            if self.would_take(e.key, e.row) {
                self.push(e.key, e.row);
            }
        }
    }

    fn into_sorted(self) -> Vec<Entry> {
        let mut v = self.heap.into_vec();
        v.sort();
        v
    }
}

/// The rows a search covers.
#[derive(Clone, Copy, Debug)]
pub enum Rows<'a> {
    /// Every computed row.
    All,
    /// Only these rows (computed ones among them), sorted ascending.
    Subset(&'a [u32]),
}

/// The rows a search reads: an in-memory or mapped [`FeatureCache`], or the run's shared cache
/// under a staleness bound ([`crate::Fresh`]), whose rows may change while they are read.
pub trait RowSource: Sync {
    /// Number of rows.
    fn len(&self) -> usize;
    /// True when there are no rows.
    fn is_empty(&self) -> bool {
        self.len() == 0
    }
    /// Descriptor dimension.
    fn dim(&self) -> usize;
    /// The step row `i` was computed at, [`NEVER`] when it is absent for this search (never
    /// computed, or too old).
    fn step(&self, i: usize) -> i64;
    /// Copies row `i` into `out` (`dim` values); `None` when absent or changing under the read.
    fn read(&self, i: usize, out: &mut [f16]) -> Option<RowRead>;
    /// Rows `lo..hi` and their squared norms in place, where the storage is immutable (no copy).
    fn block(&self, _lo: usize, _hi: usize) -> Option<(&[f16], &[f32])> {
        None
    }
    /// Largest squared norm of any row (bounds the first pass's rounding error).
    fn max_norm(&self) -> f32;
    /// Row `i` as f32, when present.
    fn row_f32(&self, i: usize) -> Option<Vec<f32>> {
        let mut h = vec![f16::ZERO; self.dim()];
        self.read(i, &mut h).map(|_| h.iter().map(|v| v.to_f32()).collect())
    }
}

impl RowSource for FeatureCache {
    fn len(&self) -> usize {
        FeatureCache::len(self)
    }

    fn dim(&self) -> usize {
        FeatureCache::dim(self)
    }

    fn step(&self, i: usize) -> i64 {
        self.versions()[i]
    }

    fn read(&self, i: usize, out: &mut [f16]) -> Option<RowRead> {
        let step = self.versions()[i];
        if step == NEVER {
            return None;
        }
        out.copy_from_slice(self.row(i));
        Some(RowRead { step, norm: self.norms()[i] })
    }

    fn block(&self, lo: usize, hi: usize) -> Option<(&[f16], &[f32])> {
        let d = FeatureCache::dim(self);
        Some((&self.rows()[lo * d..hi * d], &self.norms()[lo..hi]))
    }

    fn max_norm(&self) -> f32 {
        self.norms().iter().copied().fold(0f32, f32::max)
    }
}

/// The distance every search ranks by: Σ (q − r)² over the f16 row's values, summed in f32 in
/// index order. Deterministic, so every scoring route ([`Scorer`]) returns the same neighbours.
#[inline]
pub fn exact_dist(query: &[f32], row: &[f16]) -> f32 {
    row.iter().zip(query).map(|(r, x)| (r.to_f32() - x) * (r.to_f32() - x)).sum()
}

/// `dst (m×n, row-major) = lhs (m×k, row-major) · rhsᵀ` where `rhs` is n×k row-major; one thread.
pub fn gemm_nt(m: usize, n: usize, k: usize, lhs: &[f32], rhs: &[f32], dst: &mut [f32]) {
    assert!(
        lhs.len() >= m * k && rhs.len() >= n * k && dst.len() >= m * n,
        "gemm_nt: buffers too small for {m}x{n}x{k}"
    );
    if m == 0 || n == 0 {
        return;
    }
    // SAFETY: the asserts above bound every index gemm touches: dst (i, j) at i*n + j, lhs (i, l)
    // at i*k + l, rhsᵀ (l, j) at j*k + l; read_dst = false so dst may hold anything.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.as_mut_ptr(),
            1,
            n as isize,
            false,
            lhs.as_ptr(),
            1,
            k as isize,
            rhs.as_ptr(),
            k as isize,
            1,
            0.0,
            1.0,
            false,
            false,
            false,
            gemm::Parallelism::None,
        )
    }
}

/// How the first pass of a search scores blocks of rows against every query. It may be
/// approximate within [`Scorer::dot_error`]: candidates are kept with a margin that covers the
/// error and re-scored with [`exact_dist`], so every route returns the same neighbours.
pub trait Scorer: Sync {
    /// What runs, for reports (e.g. "f32 gemm (AVX2)").
    fn name(&self) -> String;
    /// c such that |scored q·r − q·r| ≤ c·|q|·|r| for `d`-dimensional rows.
    fn dot_error(&self, d: usize) -> f32;
    /// Per-thread state for one batch of `queries` (row-major, `d` wide).
    fn prepare<'q>(&self, queries: &'q [f32], d: usize) -> Box<dyn BlockScorer + 'q>;
}

/// A [`Scorer`] prepared for one batch of queries.
pub trait BlockScorer {
    /// `scores[i · nb + j]` ≈ q_i · r_j for the `nb` rows of `block` (row-major f16).
    fn score(&mut self, block: &[f16], nb: usize, scores: &mut [f32]);
}

/// Unit roundoff of f32.
const F32_U: f32 = f32::EPSILON / 2.0;

/// The default route: each block converted from f16 to f32 once and multiplied against every
/// query with one single-threaded f32 GEMM (the `gemm` crate picks AVX-512 or AVX2 at run time).
#[derive(Clone, Copy, Debug, Default)]
pub struct F32Gemm;

struct F32Block<'q> {
    queries: &'q [f32],
    d: usize,
    rows: Vec<f32>,
}

impl Scorer for F32Gemm {
    fn name(&self) -> String {
        "f32 gemm".into()
    }

    fn dot_error(&self, d: usize) -> f32 {
        // Blocked f32 accumulation of exact f16 × f32 products: at most d·u of Σ|q_i r_i|.
        (d as f32 + 2.0) * F32_U
    }

    fn prepare<'q>(&self, queries: &'q [f32], d: usize) -> Box<dyn BlockScorer + 'q> {
        Box::new(F32Block { queries, d, rows: vec![0f32; BLOCK * d] })
    }
}

impl BlockScorer for F32Block<'_> {
    fn score(&mut self, block: &[f16], nb: usize, scores: &mut [f32]) {
        let d = self.d;
        block[..nb * d].convert_to_f32_slice(&mut self.rows[..nb * d]);
        gemm_nt(self.queries.len() / d, nb, d, self.queries, &self.rows[..nb * d], scores);
    }
}

/// True when this CPU has AMX with bf16 tiles (Intel Sapphire Rapids and later), where the bf16
/// route through oneDNN beats f32 GEMM; elsewhere bf16 matrix products are emulated and slow.
pub fn cpu_has_amx_bf16() -> bool {
    std::fs::read_to_string("/proc/cpuinfo")
        .map(|s| {
            s.lines().find(|l| l.starts_with("flags")).is_some_and(|l| l.split_whitespace().any(|f| f == "amx_bf16"))
        })
        .unwrap_or(false)
}

/// Which scoring route a process runs.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Route {
    /// bf16 where the CPU has AMX-BF16 and the route is registered, f32 elsewhere.
    Auto,
    /// Always f32 ([`F32Gemm`]).
    F32,
    /// Always bf16 (emulated and slow without AMX).
    Bf16,
}

impl std::str::FromStr for Route {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "auto" => Ok(Route::Auto),
            "f32" => Ok(Route::F32),
            "bf16" => Ok(Route::Bf16),
            other => Err(format!("search route `{other}`: use auto, f32 or bf16")),
        }
    }
}

/// The bf16 route's constructor, registered by binaries that link libtorch.
static BF16: std::sync::OnceLock<fn() -> Box<dyn Scorer>> = std::sync::OnceLock::new();

/// Registers the bf16 route (`quarry_bf16_search::register`); this crate stays free of libtorch.
pub fn register_bf16(make: fn() -> Box<dyn Scorer>) {
    let _ = BF16.set(make);
}

/// The scorer of `route`: an error when bf16 is asked for and this binary has none.
pub fn scorer_for(route: Route) -> Result<Box<dyn Scorer>, String> {
    match (route, BF16.get()) {
        (Route::F32, _) => Ok(Box::new(F32Gemm)),
        (Route::Bf16, Some(make)) => Ok(make()),
        (Route::Bf16, None) => Err("this binary has no bf16 search route (it does not link libtorch); use f32".into()),
        (Route::Auto, Some(make)) if cpu_has_amx_bf16() => Ok(make()),
        (Route::Auto, _) => Ok(Box::new(F32Gemm)),
    }
}

/// Per-query candidate lists searched alongside the main search: for query i, the k nearest
/// or farthest rows of `lists[i]` by [`exact_dist`]. Miners use it for hard positives (the
/// farthest of each anchor's cached positives); the lists are short, so they are scored exactly.
#[derive(Clone, Copy, Debug)]
pub struct Lists<'a> {
    /// One list of rows per query (rows outside the search's [`Rows`] are ignored).
    pub lists: &'a [Vec<u32>],
    /// Results per query.
    pub k: usize,
    /// Which end.
    pub order: SearchOrder,
}

/// For each query (rows of `queries`, `cache.dim()` wide), the k nearest or farthest rows in
/// `rows` that hold a computed feature and that `accept(query, row)` allows, sorted best first
/// by [`exact_dist`] (ties by row). `accept` runs only for candidates near the top k.
pub fn search(
    cache: &dyn RowSource,
    queries: &[f32],
    k: usize,
    order: SearchOrder,
    rows: Rows<'_>,
    accept: &(dyn Fn(usize, u32) -> bool + Sync),
) -> Vec<Vec<Neighbour>> {
    search_with_lists(&F32Gemm, cache, queries, k, order, rows, accept, None).0
}

static RESCORED: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);

/// Candidates re-scored exactly by the second pass, summed over every search of this process
/// (what the scorer's error margin costs; benchmarks report it per query).
pub fn rescored_total() -> u64 {
    RESCORED.load(std::sync::atomic::Ordering::Relaxed)
}

/// Per-thread state of a search: the approximate top k (for the threshold) and every
/// candidate within the error margin of it.
struct Pass {
    heaps: Vec<TopK>,
    cands: Vec<Vec<Entry>>,
}

/// [`search`] through `scorer`, plus [`Lists`]: returns (main results, per-list results).
#[allow(clippy::too_many_arguments)]
pub fn search_with_lists(
    scorer: &dyn Scorer,
    cache: &dyn RowSource,
    queries: &[f32],
    k: usize,
    order: SearchOrder,
    rows: Rows<'_>,
    accept: &(dyn Fn(usize, u32) -> bool + Sync),
    lists: Option<Lists<'_>>,
) -> (Vec<Vec<Neighbour>>, Vec<Vec<Neighbour>>) {
    let d = cache.dim();
    assert_eq!(queries.len() % d, 0, "query buffer is not a multiple of the dimension {d}");
    let q = queries.len() / d;
    if let Some(l) = &lists {
        assert_eq!(l.lists.len(), q, "one candidate list per query");
    }
    let query = |i: usize| &queries[i * d..(i + 1) * d];
    let sign_of = |o: SearchOrder| if o == SearchOrder::Nearest { 1.0f32 } else { -1.0 };
    // The exact distance of a row as it is now (None: absent, or changing under the read).
    let exact = |q: &[f32], r: u32, buf: &mut Vec<f16>| cache.read(r as usize, buf).map(|_| exact_dist(q, buf));
    let finish = |hs: Vec<TopK>, sign: f32| -> Vec<Vec<Neighbour>> {
        hs.into_iter()
            .map(|h| h.into_sorted().into_iter().map(|e| Neighbour { row: e.row, dist: sign * e.key }).collect())
            .collect()
    };
    // The lists, exactly: a few rows per query.
    let listed = match lists {
        Some(l) if l.k > 0 => {
            let sign = sign_of(l.order);
            let heaps: Vec<TopK> = (0..q)
                .into_par_iter()
                .map(|i| {
                    let mut h = TopK::new(l.k);
                    let mut buf = vec![f16::ZERO; d];
                    for &r in &l.lists[i] {
                        let covered = match rows {
                            Rows::All => true,
                            Rows::Subset(s) => s.binary_search(&r).is_ok(),
                        };
                        if let Some(dist) = covered.then(|| exact(query(i), r, &mut buf)).flatten() {
                            let key = sign * dist;
                            if h.would_take(key, r) {
                                h.push(key, r);
                            }
                        }
                    }
                    h
                })
                .collect();
            finish(heaps, sign)
        }
        _ => vec![Vec::new(); q],
    };
    if q == 0 || k == 0 {
        return (vec![Vec::new(); q], listed);
    }
    let qnorm: Vec<f32> = queries.chunks_exact(d).map(|v| v.iter().map(|x| x * x).sum()).collect();
    let n_rows = match rows {
        Rows::All => cache.len(),
        Rows::Subset(s) => s.len(),
    };
    // |approximate key − exact key| ≤ (c + 3·d·u)(|q|² + |r|²) (the dot product's error, twice,
    // bounded by Cauchy–Schwarz; the norms' and exact_dist's own f32 rounding), so keeping every
    // candidate within twice that of the approximate k-th key keeps the exact top k.
    let rmax = cache.max_norm();
    let c = scorer.dot_error(d) + 3.0 * d as f32 * F32_U;
    let margin: Vec<f32> = qnorm.iter().map(|qn| 2.5 * c * (qn + rmax)).collect();
    let sign = sign_of(order);
    let n_blocks = n_rows.div_ceil(BLOCK);
    let threads = rayon::current_num_threads().clamp(1, n_blocks.max(1));
    let per = n_blocks.div_ceil(threads).max(1);
    let pass = (0..threads)
        .into_par_iter()
        .map(|t| {
            let mut pass = Pass { heaps: (0..q).map(|_| TopK::new(k)).collect(), cands: vec![Vec::new(); q] };
            let mut prune_at = vec![4 * k + 64; q];
            let mut prepared = scorer.prepare(queries, d);
            let mut gathered = vec![f16::ZERO; BLOCK * d];
            let mut scores = vec![0f32; q * BLOCK];
            let mut ids = vec![0u32; BLOCK];
            let mut rnorm = vec![0f32; BLOCK];
            let mut present = vec![false; BLOCK];
            for b in (t * per)..((t + 1) * per).min(n_blocks) {
                let lo = b * BLOCK;
                let hi = (lo + BLOCK).min(n_rows);
                let nb = hi - lo;
                match rows {
                    Rows::All => ids[..nb].iter_mut().enumerate().for_each(|(j, id)| *id = (lo + j) as u32),
                    Rows::Subset(s) => ids[..nb].copy_from_slice(&s[lo..hi]),
                }
                let in_place = match rows {
                    Rows::All => cache.block(lo, hi),
                    Rows::Subset(_) => None,
                };
                let block: &[f16] = match in_place {
                    Some((rows, norms)) => {
                        rnorm[..nb].copy_from_slice(norms);
                        for j in 0..nb {
                            present[j] = cache.step(ids[j] as usize) != NEVER;
                        }
                        rows
                    }
                    None => {
                        // A consistent copy of every row (absent ones zeroed and skipped below).
                        for j in 0..nb {
                            let out = &mut gathered[j * d..(j + 1) * d];
                            match cache.read(ids[j] as usize, out) {
                                Some(r) => (present[j], rnorm[j]) = (true, r.norm),
                                None => {
                                    out.fill(f16::ZERO);
                                    (present[j], rnorm[j]) = (false, 0.0);
                                }
                            }
                        }
                        &gathered[..nb * d]
                    }
                };
                prepared.score(block, nb, &mut scores[..q * nb]);
                for i in 0..q {
                    let (heap, cands) = (&mut pass.heaps[i], &mut pass.cands[i]);
                    let srow = &scores[i * nb..(i + 1) * nb];
                    let (qn, m) = (qnorm[i], margin[i]);
                    let mut limit = heap.threshold() + m;
                    // Lanes of 16: a branch-free lane-wise test (vectorised) rules out whole
                    // chunks; only chunks holding a candidate are walked one by one.
                    const LANES: usize = 16;
                    for a in (0..nb).step_by(LANES) {
                        let z = (a + LANES).min(nb);
                        if z - a == LANES {
                            let mut over = true;
                            for l in a..z {
                                over &= sign * (qn + rnorm[l] - 2.0 * srow[l]) > limit;
                            }
                            if over {
                                continue;
                            }
                        }
                        for j in a..z {
                            let key = sign * (qn + rnorm[j] - 2.0 * srow[j]);
                            if key > limit {
                                continue;
                            }
                            let r = ids[j];
                            if !present[j] || !accept(i, r) {
                                continue;
                            }
                            cands.push(Entry { key, row: r });
                            if heap.would_take(key, r) {
                                heap.push(key, r);
                                limit = heap.threshold() + m;
                            }
                            if cands.len() > prune_at[i] {
                                cands.retain(|e| e.key <= limit);
                                prune_at[i] = (2 * cands.len()).max(4 * k + 64);
                            }
                        }
                    }
                }
            }
            pass
        })
        .reduce_with(|mut a, b| {
            for (x, y) in a.heaps.iter_mut().zip(b.heaps) {
                x.merge(y);
            }
            for (x, y) in a.cands.iter_mut().zip(b.cands) {
                x.extend(y);
            }
            a
        })
        .expect("at least one thread");
    // Second pass: the candidates near the approximate top k, re-scored exactly.
    let rescored: usize = pass
        .cands
        .iter()
        .zip(&pass.heaps)
        .enumerate()
        .map(|(i, (c, h))| {
            let limit = h.threshold() + margin[i];
            c.iter().filter(|e| e.key <= limit).count()
        })
        .sum();
    RESCORED.fetch_add(rescored as u64, std::sync::atomic::Ordering::Relaxed);
    let main: Vec<TopK> = pass
        .heaps
        .into_par_iter()
        .zip(pass.cands)
        .enumerate()
        .map(|(i, (heap, cands))| {
            let limit = heap.threshold() + margin[i];
            let mut top = TopK::new(k);
            let mut buf = vec![f16::ZERO; d];
            for e in cands.into_iter().filter(|e| e.key <= limit) {
                // A row rewritten since the first pass is scored as it is now; one gone is dropped.
                let Some(dist) = exact(query(i), e.row, &mut buf) else { continue };
                let key = sign * dist;
                if top.would_take(key, e.row) {
                    top.push(key, e.row);
                }
            }
            top
        })
        .collect();
    (finish(main, sign), listed)
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;
    use rand::{Rng, SeedableRng};

    fn random_cache(n: usize, d: usize, seed: u64, missing_every: usize) -> FeatureCache {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let mut c = FeatureCache::new(n, d).unwrap();
        for i in 0..n {
            if missing_every > 0 && i % missing_every == 0 {
                continue;
            }
            let v: Vec<f32> = (0..d).map(|_| rng.random_range(-1.0..1.0)).collect();
            c.set_row(i, &v, i as i64).unwrap();
        }
        c
    }

    /// Brute force on the same f16-rounded rows, with the same (distance, row) order.
    fn brute(c: &FeatureCache, q: &[f32], k: usize, order: SearchOrder, accept: impl Fn(u32) -> bool) -> Vec<u32> {
        let mut all: Vec<(f64, u32)> = (0..c.len())
            .filter(|&r| c.has(r) && accept(r as u32))
            .map(|r| {
                let row = c.row_f32(r);
                let d: f64 = row.iter().zip(q).map(|(a, b)| ((a - b) as f64).powi(2)).sum();
                (if order == SearchOrder::Nearest { d } else { -d }, r as u32)
            })
            .collect();
        all.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
        all.into_iter().take(k).map(|x| x.1).collect()
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(24))]
        #[test]
        fn matches_brute_force(n in 1usize..9000, d in 1usize..40, k in 1usize..20, seed in 0u64..1000, far in any::<bool>()) {
            let c = random_cache(n, d, seed, 7);
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed + 1);
            let queries: Vec<f32> = (0..3 * d).map(|_| rng.random_range(-1.0..1.0)).collect();
            let order = if far { SearchOrder::Farthest } else { SearchOrder::Nearest };
            let got = search(&c, &queries, k, order, Rows::All, &|_, r| r % 5 != 1);
            for (qi, res) in got.iter().enumerate() {
                let want = brute(&c, &queries[qi * d..(qi + 1) * d], k, order, |r| r % 5 != 1);
                let got_rows: Vec<u32> = res.iter().map(|x| x.row).collect();
                // f32 GEMM and the f64 reference may order near-ties differently: compare distances.
                prop_assert_eq!(got_rows.len(), want.len());
                for (g, w) in got_rows.iter().zip(&want) {
                    let dg: f32 = c.row_f32(*g as usize).iter().zip(&queries[qi*d..]).map(|(a, b)| (a - b) * (a - b)).sum();
                    let dw: f32 = c.row_f32(*w as usize).iter().zip(&queries[qi*d..]).map(|(a, b)| (a - b) * (a - b)).sum();
                    prop_assert!((dg - dw).abs() <= 1e-3 * (1.0 + dw.abs()), "query {} got {} ({}) want {} ({})", qi, g, dg, w, dw);
                }
            }
        }
    }

    #[test]
    fn per_query_lists_match_brute_force() {
        let c = random_cache(5000, 12, 9, 11);
        let q: Vec<f32> = (0..36).map(|i| (i as f32 * 0.91).cos()).collect();
        let lists: Vec<Vec<u32>> = (0..3u32).map(|i| (0..5000).filter(|r| r % (7 + i) == 0).collect()).collect();
        for rows in [Rows::All, Rows::Subset(&(0..5000u32).filter(|r| r % 2 == 0).collect::<Vec<_>>())] {
            let (main, extra) = search_with_lists(
                &F32Gemm,
                &c,
                &q,
                3,
                SearchOrder::Nearest,
                rows,
                &|_, _| true,
                Some(Lists { lists: &lists, k: 5, order: SearchOrder::Farthest }),
            );
            assert_eq!(main.len(), 3);
            for i in 0..3 {
                let in_rows = |r: u32| match rows {
                    Rows::All => true,
                    Rows::Subset(s) => s.binary_search(&r).is_ok(),
                };
                let want = brute(&c, &q[i * 12..(i + 1) * 12], 5, SearchOrder::Farthest, |r| {
                    lists[i].contains(&r) && in_rows(r)
                });
                assert_eq!(extra[i].iter().map(|n| n.row).collect::<Vec<_>>(), want, "query {i}");
            }
        }
    }

    /// bf16 arithmetic in software: inputs rounded to bf16, products summed in f32, the sum
    /// rounded to bf16 (what a bf16 matrix unit with a bf16 output does), as a test scorer.
    struct SoftBf16;

    struct SoftBlock<'q> {
        q: Vec<f32>,
        d: usize,
        _queries: &'q [f32],
    }

    fn bf(x: f32) -> f32 {
        half::bf16::from_f32(x).to_f32()
    }

    impl Scorer for SoftBf16 {
        fn name(&self) -> String {
            "soft bf16".into()
        }
        fn dot_error(&self, d: usize) -> f32 {
            4.0 / 256.0 + d as f32 * F32_U
        }
        fn prepare<'q>(&self, queries: &'q [f32], d: usize) -> Box<dyn BlockScorer + 'q> {
            Box::new(SoftBlock { q: queries.iter().map(|&x| bf(x)).collect(), d, _queries: queries })
        }
    }

    impl BlockScorer for SoftBlock<'_> {
        fn score(&mut self, block: &[f16], nb: usize, scores: &mut [f32]) {
            let d = self.d;
            for (i, q) in self.q.chunks_exact(d).enumerate() {
                for j in 0..nb {
                    let r = &block[j * d..(j + 1) * d];
                    scores[i * nb + j] = bf(q.iter().zip(r).map(|(a, b)| a * bf(b.to_f32())).sum());
                }
            }
        }
    }

    /// The exact top k by (exact_dist, row), by brute force.
    fn exact_brute(c: &FeatureCache, q: &[f32], k: usize, order: SearchOrder) -> Vec<Neighbour> {
        let sign = if order == SearchOrder::Nearest { 1.0 } else { -1.0 };
        let mut all: Vec<Entry> = (0..c.len())
            .filter(|&r| c.has(r))
            .map(|r| Entry { key: sign * exact_dist(q, c.row(r)), row: r as u32 })
            .collect();
        all.sort();
        all.into_iter().take(k).map(|e| Neighbour { row: e.row, dist: sign * e.key }).collect()
    }

    #[test]
    fn every_scorer_returns_the_exact_top_k_even_on_near_ties() {
        let d = 32;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        // Random rows, and adversarial ones: many near-copies of one vector, whose distances
        // differ far below bf16's resolution.
        let mut near = FeatureCache::new(3000, d).unwrap();
        let base: Vec<f32> = (0..d).map(|_| rng.random_range(-1.0..1.0)).collect();
        for i in 0..3000 {
            let v: Vec<f32> = base.iter().map(|x| x + rng.random_range(-1e-3f32..1e-3)).collect();
            near.set_row(i, &v, 0).unwrap();
        }
        for (c, queries) in [
            (random_cache(6000, d, 8, 9), (0..5 * d).map(|_| rng.random_range(-1.0f32..1.0)).collect::<Vec<f32>>()),
            (near, base.iter().chain(&base).map(|x| x + 2e-3).collect()),
        ] {
            for order in [SearchOrder::Nearest, SearchOrder::Farthest] {
                let f32_route = search_with_lists(&F32Gemm, &c, &queries, 25, order, Rows::All, &|_, _| true, None).0;
                let bf16_route = search_with_lists(&SoftBf16, &c, &queries, 25, order, Rows::All, &|_, _| true, None).0;
                assert_eq!(f32_route, bf16_route, "{order:?}");
                for (i, got) in f32_route.iter().enumerate() {
                    assert_eq!(got, &exact_brute(&c, &queries[i * d..(i + 1) * d], 25, order), "{order:?} query {i}");
                }
            }
        }
    }

    #[test]
    fn subset_search_and_thread_independence() {
        let c = random_cache(10_000, 16, 3, 0);
        let q: Vec<f32> = (0..32).map(|i| (i as f32 * 0.37).sin()).collect();
        let subset: Vec<u32> = (0..10_000).step_by(3).collect();
        let one = rayon::ThreadPoolBuilder::new().num_threads(1).build().unwrap();
        let two = rayon::ThreadPoolBuilder::new().num_threads(2).build().unwrap();
        let a = one.install(|| search(&c, &q, 10, SearchOrder::Farthest, Rows::Subset(&subset), &|_, _| true));
        let b = two.install(|| search(&c, &q, 10, SearchOrder::Farthest, Rows::Subset(&subset), &|_, _| true));
        assert_eq!(a, b);
        assert!(a[0].iter().all(|x| x.row % 3 == 0));
        assert!(a[0].windows(2).all(|w| w[0].dist >= w[1].dist));
    }
}
