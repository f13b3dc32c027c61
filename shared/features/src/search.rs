//! Exact k-nearest / k-farthest search of a batch of queries against cached rows.
//!
//! Two passes. The first processes rows in fixed blocks of [`BLOCK`]: a [`Scorer`] multiplies
//! each block against all queries (by default [`F32Gemm`]: the block converted from f16 to f32
//! once, one single-threaded GEMM), and squared distances `|q|² + |r|² − 2 q·r` feed one bounded
//! heap per query plus every candidate whose error interval reaches that heap's threshold.
//! Threads take disjoint ranges of blocks; heaps and candidates are merged. The second pass
//! re-scores the candidates with [`exact_dist`], so the result is exact and the same
//! for any scorer (f32, or bf16 on matrix units) and any number of threads (ties by row index).

use std::cmp::Ordering;
use std::collections::BinaryHeap;

use half::f16;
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
    /// An upper bound on every row's squared norm (bounds the first pass's rounding error).
    fn max_norm(&self) -> f32;
    /// [`exact_dist`] of `query` to row `i` as it is now (`None`: absent, or changing under the
    /// read); `buf` holds the copy where the storage may change.
    fn dist(&self, i: usize, query: &[f32], buf: &mut [f16]) -> Option<f32> {
        self.read(i, buf).map(|_| exact_dist(query, buf))
    }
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
        FeatureCache::max_norm(self)
    }

    fn dist(&self, i: usize, query: &[f32], _: &mut [f16]) -> Option<f32> {
        // Immutable while borrowed: scored in place, no copy.
        (self.versions()[i] != NEVER).then(|| exact_dist(query, self.row(i)))
    }
}

/// The distance every search ranks by: Σ (q − r)² over the f16 row's values, summed in f32 in
/// 16 lanes (element i into lane i mod 16, in index order) and then over the lanes in order.
/// Deterministic, so every scoring route ([`Scorer`]) returns the same neighbours; the lanes let
/// the compiler vectorise it (the re-scoring of candidates runs it hundreds of times a query).
#[inline]
pub fn exact_dist(query: &[f32], row: &[f16]) -> f32 {
    arch().dispatch(ExactDist { query, row })
}

/// [`exact_dist`]'s body as a [`pulp::WithSimd`] op, so that it is compiled inside the
/// dispatch's AVX-512 / AVX2 function: rustc 1.95 does not honour `#[inline(always)]` on a
/// closure, and LLVM left closures this size as baseline x86-64 calls (SSE, 4 lanes).
struct ExactDist<'a> {
    query: &'a [f32],
    row: &'a [f16],
}

impl pulp::WithSimd for ExactDist<'_> {
    type Output = f32;

    #[inline(always)]
    fn with_simd<S: pulp::Simd>(self, _: S) -> f32 {
        let (query, row) = (self.query, self.row);
        let mut acc = [0f32; LANES];
        let (rows, rows_tail) = row.split_at(row.len() / LANES * LANES);
        let (qs, qs_tail) = query.split_at(rows.len().min(query.len()));
        for (r, q) in rows.chunks_exact(LANES).zip(qs.chunks_exact(LANES)) {
            for l in 0..LANES {
                let t = widen(r[l]) - q[l];
                acc[l] += t * t;
            }
        }
        for (l, (r, x)) in rows_tail.iter().zip(qs_tail).enumerate() {
            let t = widen(*r) - x;
            acc[l] += t * t;
        }
        acc.iter().sum()
    }
}

/// The CPU's vector instruction set, detected once (detecting it per call cost as much as a
/// short distance).
pub fn arch() -> pulp::Arch {
    static ARCH: std::sync::OnceLock<pulp::Arch> = std::sync::OnceLock::new();
    *ARCH.get_or_init(pulp::Arch::new)
}

/// f16 to f32, exactly (as `f16::to_f32`), in integer and float operations the compiler
/// vectorises inside [`arch`]'s dispatch (the `half` crate's slice conversion runs 8 lanes per
/// call through F16C and was a tenth of a bf16 search).
#[inline(always)]
pub fn widen(h: f16) -> f32 {
    let h = h.to_bits() as u32;
    let sign = (h & 0x8000) << 16;
    let mag = (h & 0x7FFF) << 13;
    // Finite values (normal and subnormal): the bits as an f32 scaled by 2^(127 − 15), exact.
    let finite = (f32::from_bits(mag) * f32::from_bits(0x7780_0000)).to_bits();
    // Infinity and NaN keep their payload with the f32 exponent all ones.
    let bits = if mag >= 0x0F80_0000 { mag | 0x7F80_0000 } else { finite };
    f32::from_bits(bits | sign)
}

/// Width of the scan's vectorised test.
const LANES: usize = 16;

/// One query's error bound on the keys of a block, scaled for the key (see [`ErrorTerms`]).
struct Bound<'a> {
    qa: f32,
    qc: f32,
    rel: f32,
    fixed: f32,
    rb: &'a [f32],
    re: &'a [f32],
}

impl Bound<'_> {
    /// The bound on the key of row `j` whose score is `s`.
    #[inline(always)]
    fn at(&self, j: usize, s: f32) -> f32 {
        self.qa * self.rb[j] + self.qc * self.re[j] + self.rel * s.abs() + self.fixed
    }
}

/// The start of the first whole chunk of [`LANES`] scores at or after `from` (a multiple of
/// LANES) holding a lower bound `sign·(qn + rnorm − 2·score) − bound` ≤ `limit`, or the start of
/// the last partial chunk, or `nb`. Compiled for AVX-512 / AVX2 and chosen at run time (`arch`):
/// without it the baseline x86-64 build tests 4 lanes at a time and the scan cost more than the
/// GEMM. It computes exactly what the caller does (no fused multiply-add), so it skips only
/// what the caller would skip.
#[allow(clippy::too_many_arguments)]
#[inline]
fn first_hit(
    arch: pulp::Arch,
    srow: &[f32],
    rnorm: &[f32],
    qn: f32,
    sign: f32,
    bound: &Bound<'_>,
    limit: f32,
    from: usize,
) -> usize {
    arch.dispatch(
        #[inline(always)]
        || {
            let nb = srow.len().min(rnorm.len()).min(bound.rb.len()).min(bound.re.len());
            let mut a = from;
            while a + LANES <= nb {
                let rn: &[f32; LANES] = rnorm[a..a + LANES].try_into().expect("LANES wide");
                let sr: &[f32; LANES] = srow[a..a + LANES].try_into().expect("LANES wide");
                let rb: &[f32; LANES] = bound.rb[a..a + LANES].try_into().expect("LANES wide");
                let re: &[f32; LANES] = bound.re[a..a + LANES].try_into().expect("LANES wide");
                let mut hit = 0u32;
                for l in 0..LANES {
                    let key = sign * (qn + rn[l] - 2.0 * sr[l]);
                    let e = bound.qa * rb[l] + bound.qc * re[l] + bound.rel * sr[l].abs() + bound.fixed;
                    hit |= (key - e <= limit) as u32;
                }
                if hit != 0 {
                    return a;
                }
                a += LANES;
            }
            a.min(nb)
        },
    )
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
/// approximate within the bound of its [`ErrorTerms`]: each score's key gets its own interval,
/// candidates whose interval reaches the k-th best upper bound are kept and re-scored with
/// [`exact_dist`], so every route returns the same neighbours.
pub trait Scorer: Sync {
    /// What runs, for reports (e.g. "f32 gemm (AVX2)").
    fn name(&self) -> String;
    /// Per-thread state for one batch of `queries` (row-major, `d` wide).
    fn prepare<'q>(&self, queries: &'q [f32], d: usize) -> Box<dyn BlockScorer + 'q>;
}

/// The error bound of a prepared batch: |score_ij − q_i·r_j| ≤ qa[i]·rb[j] + qc[i]·re[j] +
/// rel·|score_ij|, with the per-row rb, re filled by [`BlockScorer::score`]. Per query and per
/// row, not one worst case, because the margin decides how many candidates are re-scored and
/// how often the scan leaves its vectorised test (the bf16 route ran at a third of its GEMM
/// rate with a worst-case margin).
#[derive(Clone, Debug, Default)]
pub struct ErrorTerms {
    /// Per query: the factor of the row's rb term.
    pub qa: Vec<f32>,
    /// Per query: the factor of the row's re term.
    pub qc: Vec<f32>,
    /// Relative error of a score on its own magnitude (an output rounded to a short format).
    pub rel: f32,
}

/// A [`Scorer`] prepared for one batch of queries.
pub trait BlockScorer {
    /// The batch's error terms.
    fn terms(&self) -> &ErrorTerms;
    /// Scores `[i · nb + j]` ≈ q_i · r_j for the `nb` rows of `block` (row-major f16, squared
    /// norms `rnorm`), in the scorer's own buffer, and the rows' terms of the bound (`rb[j]`,
    /// `re[j]`, see [`ErrorTerms`]).
    fn score(&mut self, block: &[f16], rnorm: &[f32], rb: &mut [f32], re: &mut [f32]) -> Scores<'_>;
}

/// A block's scores, query-major, in the format the scorer produced: bf16 scores are widened
/// one query's row at a time by the scan, where the row stays in L1 (widening the whole block
/// first wrote 2 MB a block and cost a tenth of a bf16 search).
#[derive(Clone, Copy, Debug)]
pub enum Scores<'a> {
    /// f32 values.
    F32(&'a [f32]),
    /// bf16 bits (the upper half of an f32).
    Bf16(&'a [u16]),
}

/// Euclidean norm, in f32 (the bound's slack covers its rounding).
fn norm(v: impl Iterator<Item = f32>) -> f32 {
    v.map(|x| x * x).sum::<f32>().sqrt()
}

/// Unit roundoff of bf16 (8 significant bits).
pub const BF16_U: f32 = 1.0 / 256.0;

/// Rounds f32 to bf16 bits, to nearest, ties to even (finite values: features are finite).
#[inline(always)]
pub fn bf16_bits(x: f32) -> u16 {
    let b = x.to_bits();
    ((b + 0x7FFF + ((b >> 16) & 1)) >> 16) as u16
}

/// Queries rounded to bf16 for a matrix unit that sums exact bf16 products in f32 and rounds the
/// sum to bf16, with that unit's [`ErrorTerms`]: |q̃ − q|·|r̃| + |q|·|r̃ − r| for the inputs'
/// rounding, d·u₃₂·|q̃||r̃| for the f32 sums, u/(1 − u)·|score| for the output's rounding.
pub fn bf16_queries(queries: &[f32], d: usize) -> (Vec<u16>, ErrorTerms) {
    let bits: Vec<u16> = queries.iter().map(|&x| bf16_bits(x)).collect();
    let back = |b: u16| f32::from_bits((b as u32) << 16);
    let (mut qa, mut qc) = (Vec::new(), Vec::new());
    for (q, b) in queries.chunks_exact(d).zip(bits.chunks_exact(d)) {
        let rounded = norm(b.iter().map(|&x| back(x)));
        let residual = norm(q.iter().zip(b).map(|(&x, &y)| back(y) - x));
        qa.push(residual + d as f32 * F32_U * rounded);
        qc.push(norm(q.iter().copied()));
    }
    (bits, ErrorTerms { qa, qc, rel: BF16_U / (1.0 - BF16_U) })
}

/// Blocks of rows rounded to bf16, with their terms of the bound (rb = |r̃|, re = |r̃ − r|);
/// holds its buffers, so converting a block allocates nothing (fresh megabyte buffers per block
/// cost page faults on every block).
#[derive(Debug, Default)]
pub struct Bf16Rows {
    /// The last block's rows as bf16 bits, row-major.
    pub bits: Vec<u16>,
}

impl Bf16Rows {
    /// Converts `block` (`d` wide, squared norms `rnorm`) into [`Self::bits`] and fills `rb`,
    /// `re` for its rows (rb = (1 + u)·|r| ≥ |r̃|, from the norms: each value rounds by at most u).
    pub fn convert(
        &mut self,
        arch: pulp::Arch,
        block: &[f16],
        rnorm: &[f32],
        d: usize,
        rb: &mut [f32],
        re: &mut [f32],
    ) {
        let n = block.len() / d;
        self.bits.resize(n * d, 0);
        let bits = &mut self.bits[..n * d];
        // One pass per row: widen, round, and the residual's squared norm in LANES partial sums
        // (four passes through f32 buffers cost as much as the block's product).
        arch.dispatch(RoundRows { block, bits, re, d });
        rb[..n].iter_mut().zip(rnorm).for_each(|(b, &x)| *b = (1.0 + BF16_U) * x.sqrt());
    }
}

/// `bits` = `block` rounded to bf16, `re[j]` = |r̃_j − r_j| (see [`Bf16Rows::convert`]), as a
/// [`pulp::WithSimd`] op for the reason given at [`ExactDist`].
struct RoundRows<'a> {
    block: &'a [f16],
    bits: &'a mut [u16],
    re: &'a mut [f32],
    d: usize,
}

impl pulp::WithSimd for RoundRows<'_> {
    type Output = ();

    #[inline(always)]
    fn with_simd<S: pulp::Simd>(self, _: S) {
        let d = self.d;
        for ((src, dst), e) in self.block.chunks_exact(d).zip(self.bits.chunks_exact_mut(d)).zip(self.re.iter_mut()) {
            let mut acc = [0f32; LANES];
            let (body, tail) = src.split_at(d / LANES * LANES);
            let (out, out_tail) = dst.split_at_mut(body.len());
            for (c, o) in body.chunks_exact(LANES).zip(out.chunks_exact_mut(LANES)) {
                for l in 0..LANES {
                    let x = widen(c[l]);
                    o[l] = bf16_bits(x);
                    let t = f32::from_bits((o[l] as u32) << 16) - x;
                    acc[l] += t * t;
                }
            }
            let mut sum: f32 = acc.iter().sum();
            for (c, o) in tail.iter().zip(out_tail.iter_mut()) {
                let x = widen(*c);
                *o = bf16_bits(x);
                let t = f32::from_bits((*o as u32) << 16) - x;
                sum += t * t;
            }
            *e = sum.sqrt();
        }
    }
}

/// `dst` = `src` widened to f32 ([`widen`]), as a [`pulp::WithSimd`] op for the reason given at
/// [`ExactDist`]: the f32 route's conversion of each block, vectorised like the bf16 route's.
struct Widen<'a> {
    src: &'a [f16],
    dst: &'a mut [f32],
}

impl pulp::WithSimd for Widen<'_> {
    type Output = ();

    #[inline(always)]
    fn with_simd<S: pulp::Simd>(self, _: S) {
        self.dst.iter_mut().zip(self.src).for_each(|(o, &h)| *o = widen(h));
    }
}

/// bf16 bits to f32 (exact).
pub fn bf16_to_f32(arch: pulp::Arch, bits: &[u16], out: &mut [f32]) {
    arch.dispatch(
        #[inline(always)]
        || out.iter_mut().zip(bits).for_each(|(o, &b)| *o = f32::from_bits((b as u32) << 16)),
    )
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
    scores: Vec<f32>,
    terms: ErrorTerms,
}

impl Scorer for F32Gemm {
    fn name(&self) -> String {
        "f32 gemm".into()
    }

    fn prepare<'q>(&self, queries: &'q [f32], d: usize) -> Box<dyn BlockScorer + 'q> {
        // Blocked f32 accumulation of exact f16 × f32 products: at most (d + 2)·u of
        // Σ|q_i r_i| ≤ |q||r|; the rows are exact, so re = 0.
        let qa = queries.chunks_exact(d).map(|q| (d as f32 + 2.0) * F32_U * norm(q.iter().copied())).collect();
        let terms = ErrorTerms { qc: vec![0.0; queries.len() / d], qa, rel: 0.0 };
        let m = queries.len() / d;
        Box::new(F32Block { queries, d, rows: vec![0f32; BLOCK * d], scores: vec![0f32; m * BLOCK], terms })
    }
}

impl BlockScorer for F32Block<'_> {
    fn terms(&self) -> &ErrorTerms {
        &self.terms
    }

    fn score(&mut self, block: &[f16], rnorm: &[f32], rb: &mut [f32], re: &mut [f32]) -> Scores<'_> {
        let (d, nb) = (self.d, rnorm.len());
        let m = self.queries.len() / d;
        arch().dispatch(Widen { src: &block[..nb * d], dst: &mut self.rows[..nb * d] });
        // The rows' norms from the cache: a pass over the block to recompute them doubled the
        // cost of the paper window's searches, whose GEMM has only a batch's few anchors.
        rb[..nb].iter_mut().zip(rnorm).for_each(|(b, &n)| *b = n.sqrt());
        re[..nb].fill(0.0);
        gemm_nt(m, nb, d, self.queries, &self.rows[..nb * d], &mut self.scores[..m * nb]);
        Scores::F32(&self.scores[..m * nb])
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
    /// The same for the [`Lists`].
    list_heaps: Vec<TopK>,
    list_cands: Vec<Vec<Entry>>,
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
    let exact = |q: &[f32], r: u32, buf: &mut Vec<f16>| cache.dist(r as usize, q, buf);
    let finish = |hs: Vec<TopK>, sign: f32| -> Vec<Vec<Neighbour>> {
        hs.into_iter()
            .map(|h| h.into_sorted().into_iter().map(|e| Neighbour { row: e.row, dist: sign * e.key }).collect())
            .collect()
    };
    // The lists are scored exactly here only when the main search does not run (k = 0);
    // otherwise from the main search's blocks, like the main results (an exact pass over each
    // anchor's thousands of positives, at random rows, cost a third of a bf16 search).
    let listed = match lists {
        Some(l) if l.k > 0 && k == 0 => {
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
    // Each list sorted, so a block's entries are a run that a cursor per query walks.
    let sorted: Option<(Vec<Vec<u32>>, usize, f32)> = lists.filter(|l| l.k > 0).map(|l| {
        let ls = l
            .lists
            .iter()
            .map(|v| {
                let mut v = v.clone();
                v.sort_unstable();
                v.dedup();
                v
            })
            .collect();
        (ls, l.k, sign_of(l.order))
    });
    let list_k = sorted.as_ref().map_or(0, |s| s.1);
    let qnorm: Vec<f32> = queries.chunks_exact(d).map(|v| v.iter().map(|x| x * x).sum()).collect();
    let n_rows = match rows {
        Rows::All => cache.len(),
        Rows::Subset(s) => s.len(),
    };
    // Each approximate key k̂ = sign·(|q|² + |r|² − 2·score) is within e of the exact one:
    // twice the scorer's bound on the score ([`ErrorTerms`]) plus the norms' and exact_dist's
    // own f32 rounding (3·d·u·(|q|² + |r|²)), with a quarter of slack. The heaps keep the k
    // smallest upper bounds k̂ + e of valid rows, so the exact k-th key is at most the heap's
    // threshold, and every row whose lower bound k̂ − e reaches it is a candidate.
    let rmax = cache.max_norm();
    let fixed: Vec<f32> = qnorm.iter().map(|qn| 1.25 * 3.0 * d as f32 * F32_U * (qn + rmax)).collect();
    let sign = sign_of(order);
    let n_blocks = n_rows.div_ceil(BLOCK);
    let threads = rayon::current_num_threads().clamp(1, n_blocks.max(1));
    let per = n_blocks.div_ceil(threads).max(1);
    let pass = (0..threads)
        .into_par_iter()
        .map(|t| {
            let mut pass = Pass {
                heaps: (0..q).map(|_| TopK::new(k)).collect(),
                cands: vec![Vec::new(); q],
                list_heaps: (0..q).map(|_| TopK::new(list_k)).collect(),
                list_cands: vec![Vec::new(); q],
            };
            let mut cursor: Option<Vec<usize>> = None;
            let mut prune_at = vec![4 * k + 64; q];
            let mut prepared = scorer.prepare(queries, d);
            // The batch's terms, fixed for the search (the scores borrow the scorer).
            let terms = prepared.terms().clone();
            let mut gathered = vec![f16::ZERO; BLOCK * d];
            let mut widened = vec![0f32; BLOCK];
            let mut ids = vec![0u32; BLOCK];
            let mut rnorm = vec![0f32; BLOCK];
            let mut present = vec![false; BLOCK];
            let (mut rb, mut re) = (vec![0f32; BLOCK], vec![0f32; BLOCK]);
            let arch = arch();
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
                let scores = prepared.score(block, &rnorm[..nb], &mut rb[..nb], &mut re[..nb]);
                for i in 0..q {
                    let (heap, cands) = (&mut pass.heaps[i], &mut pass.cands[i]);
                    let srow = match scores {
                        Scores::F32(s) => &s[i * nb..(i + 1) * nb],
                        Scores::Bf16(s) => {
                            bf16_to_f32(arch, &s[i * nb..(i + 1) * nb], &mut widened[..nb]);
                            &widened[..nb]
                        }
                    };
                    let qn = qnorm[i];
                    let bound = Bound {
                        qa: 2.5 * terms.qa[i],
                        qc: 2.5 * terms.qc[i],
                        rel: 2.5 * terms.rel,
                        fixed: fixed[i],
                        rb: &rb[..nb],
                        re: &re[..nb],
                    };
                    let mut limit = heap.threshold();
                    // Whole chunks whose keys all exceed the limit are skipped by a vectorised
                    // test ([`first_hit`]); only chunks holding a candidate are walked one by one.
                    let mut a = 0;
                    loop {
                        a = first_hit(arch, srow, &rnorm[..nb], qn, sign, &bound, limit, a);
                        if a >= nb {
                            break;
                        }
                        let z = (a + LANES).min(nb);
                        for j in a..z {
                            let key = sign * (qn + rnorm[j] - 2.0 * srow[j]);
                            let e = bound.at(j, srow[j]);
                            if key - e > limit {
                                continue;
                            }
                            let r = ids[j];
                            if !present[j] || !accept(i, r) {
                                continue;
                            }
                            // Candidates carry their lower bound, the heap their upper bound.
                            cands.push(Entry { key: key - e, row: r });
                            if heap.would_take(key + e, r) {
                                heap.push(key + e, r);
                                limit = heap.threshold();
                            }
                            if cands.len() > prune_at[i] {
                                cands.retain(|e| e.key <= limit);
                                prune_at[i] = (2 * cands.len()).max(4 * k + 64);
                            }
                        }
                        a = z;
                    }
                    // This query's list rows in the block, bounded like the main keys; no
                    // `accept` (the lists are the caller's choice of rows).
                    let Some((ls, _, lsign)) = &sorted else { continue };
                    let (list, first, last) = (&ls[i], ids[0], ids[nb - 1]);
                    let at =
                        cursor.get_or_insert_with(|| ls.iter().map(|l| l.partition_point(|&r| r < first)).collect());
                    let (heap, cands) = (&mut pass.list_heaps[i], &mut pass.list_cands[i]);
                    let mut p = at[i];
                    while p < list.len() && list[p] <= last {
                        let r = list[p];
                        p += 1;
                        let j = match rows {
                            Rows::All => (r - first) as usize,
                            Rows::Subset(_) => match ids[..nb].binary_search(&r) {
                                Ok(j) => j,
                                Err(_) => continue,
                            },
                        };
                        let key = lsign * (qn + rnorm[j] - 2.0 * srow[j]);
                        let e = bound.at(j, srow[j]);
                        if !present[j] || key - e > heap.threshold() {
                            continue;
                        }
                        cands.push(Entry { key: key - e, row: r });
                        if heap.would_take(key + e, r) {
                            heap.push(key + e, r);
                        }
                    }
                    at[i] = p;
                }
            }
            pass
        })
        .reduce_with(|mut a, b| {
            for (x, y) in a.heaps.iter_mut().zip(b.heaps).chain(a.list_heaps.iter_mut().zip(b.list_heaps)) {
                x.merge(y);
            }
            for (x, y) in a.cands.iter_mut().zip(b.cands).chain(a.list_cands.iter_mut().zip(b.list_cands)) {
                x.extend(y);
            }
            a
        })
        .expect("at least one thread");
    // Second pass: the candidates whose interval reaches the k-th upper bound, re-scored exactly.
    let rescore = |heaps: Vec<TopK>, cands: Vec<Vec<Entry>>, k: usize, sign: f32| -> Vec<Vec<Neighbour>> {
        let rescored: usize = cands
            .iter()
            .zip(&heaps)
            .map(|(c, h)| {
                let limit = h.threshold();
                c.iter().filter(|e| e.key <= limit).count()
            })
            .sum();
        RESCORED.fetch_add(rescored as u64, std::sync::atomic::Ordering::Relaxed);
        let tops: Vec<TopK> = heaps
            .into_par_iter()
            .zip(cands)
            .enumerate()
            .map(|(i, (heap, cands))| {
                let limit = heap.threshold();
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
        finish(tops, sign)
    };
    let listed = match &sorted {
        Some((_, lk, lsign)) => rescore(pass.list_heaps, pass.list_cands, *lk, *lsign),
        None => listed,
    };
    (rescore(pass.heaps, pass.cands, k, sign), listed)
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
        // Unsorted lists (the search walks them sorted, block by block).
        let lists: Vec<Vec<u32>> = (0..3u32).map(|i| (0..5000).rev().filter(|r| r % (7 + i) == 0).collect()).collect();
        let subset: Vec<u32> = (0..5000u32).filter(|r| r % 2 == 0).collect();
        for (rows, scorer) in [
            (Rows::All, &F32Gemm as &dyn Scorer),
            (Rows::Subset(&subset), &F32Gemm),
            (Rows::All, &SoftBf16),
            (Rows::Subset(&subset), &SoftBf16),
        ] {
            let (main, extra) = search_with_lists(
                scorer,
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
    /// rounded to bf16 (what a bf16 matrix unit with a bf16 output does), with the bf16 route's
    /// error terms ([`bf16_queries`], [`Bf16Rows`]), as a test scorer.
    struct SoftBf16;

    struct SoftBlock {
        q: Vec<u16>,
        d: usize,
        terms: ErrorTerms,
        rows: Bf16Rows,
        out: Vec<u16>,
    }

    fn back(b: u16) -> f32 {
        f32::from_bits((b as u32) << 16)
    }

    impl Scorer for SoftBf16 {
        fn name(&self) -> String {
            "soft bf16".into()
        }
        fn prepare<'q>(&self, queries: &'q [f32], d: usize) -> Box<dyn BlockScorer + 'q> {
            let (q, terms) = bf16_queries(queries, d);
            Box::new(SoftBlock { q, d, terms, rows: Bf16Rows::default(), out: Vec::new() })
        }
    }

    impl BlockScorer for SoftBlock {
        fn terms(&self) -> &ErrorTerms {
            &self.terms
        }
        fn score(&mut self, block: &[f16], rnorm: &[f32], rb: &mut [f32], re: &mut [f32]) -> Scores<'_> {
            let (d, nb) = (self.d, rnorm.len());
            self.rows.convert(arch(), &block[..nb * d], rnorm, d, rb, re);
            self.out.resize(self.q.len() / d * nb, 0);
            for (i, q) in self.q.chunks_exact(d).enumerate() {
                for j in 0..nb {
                    let r = &self.rows.bits[j * d..(j + 1) * d];
                    let s: f32 = q.iter().zip(r).map(|(&a, &b)| back(a) * back(b)).sum();
                    self.out[i * nb + j] = bf16_bits(s);
                }
            }
            Scores::Bf16(&self.out)
        }
    }

    #[test]
    fn widening_matches_the_half_crates_on_every_f16() {
        for h in 0..=u16::MAX {
            let (a, b) = (widen(f16::from_bits(h)), f16::from_bits(h).to_f32());
            assert!(a.to_bits() == b.to_bits() || (a.is_nan() && b.is_nan()), "{h:#06x}: {a} vs {b}");
        }
    }

    #[test]
    fn bf16_rounding_matches_the_half_crates() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        // Ties of bf16 rounding (1 + 2⁻⁸ rounds to even, 1 + 3·2⁻⁸ up), the f16 range, tiny values.
        let edge = [0.0f32, -0.0, 1.0, -1.0, 1.0 + 1.0 / 256.0, 1.0 + 3.0 / 256.0, 65504.0, 1e-30, f32::MIN_POSITIVE];
        let random = (0..100_000).map(|_| rng.random_range(-4.0f32..4.0) * 10f32.powi(rng.random_range(-8..8)));
        for x in edge.into_iter().chain(random) {
            assert_eq!(bf16_bits(x), half::bf16::from_f32(x).to_bits(), "{x:e}");
        }
    }

    #[test]
    fn the_bf16_error_terms_bound_every_score() {
        // The bound of [`ErrorTerms`] against the f64 dot product of the unrounded values, on
        // random values and on values exact in bf16 (k/128), where only the f32 sums and the
        // output's rounding remain: a bound without its output term fails there.
        let (d, n) = (48, 300);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
        for exact_inputs in [false, true] {
            let mut value = || {
                if exact_inputs {
                    rng.random_range(-128i32..=128) as f32 / 128.0
                } else {
                    rng.random_range(-1.0f32..1.0)
                }
            };
            let q: Vec<f32> = (0..3 * d).map(|_| value()).collect();
            let block: Vec<f16> = (0..n * d).map(|_| f16::from_f32(value())).collect();
            let mut p = SoftBf16.prepare(&q, d);
            let (mut rb, mut re) = (vec![0f32; n], vec![0f32; n]);
            let rnorm: Vec<f32> =
                block.chunks_exact(d).map(|r| r.iter().map(|x| x.to_f32() * x.to_f32()).sum()).collect();
            let scores: Vec<f32> = match p.score(&block, &rnorm, &mut rb, &mut re) {
                Scores::F32(s) => s.to_vec(),
                Scores::Bf16(s) => s.iter().map(|&b| back(b)).collect(),
            };
            let t = p.terms();
            for i in 0..3 {
                for j in 0..n {
                    let exact: f64 = (0..d).map(|k| q[i * d + k] as f64 * block[j * d + k].to_f64()).sum();
                    let s = scores[i * n + j];
                    let bound = t.qa[i] * rb[j] + t.qc[i] * re[j] + t.rel * s.abs();
                    assert!(
                        (s as f64 - exact).abs() <= bound as f64,
                        "exact inputs {exact_inputs}, q {i} row {j}: {s} vs {exact}, bound {bound}"
                    );
                    assert!(bound < 0.05 * (d as f32).sqrt(), "a bound this loose would re-score everything: {bound}");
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
