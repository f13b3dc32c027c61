//! Exact k-nearest / k-farthest search of a batch of queries against cached rows.
//!
//! Rows are processed in fixed blocks of [`BLOCK`]: each block is converted from f16 to f32
//! once and multiplied against all queries with one single-threaded GEMM; squared distances
//! `|q|² + |r|² − 2 q·r` then feed one bounded heap per query. Threads take disjoint ranges of
//! blocks and their heaps are merged. Because blocks and GEMM shapes do not depend on the thread
//! count, and ties are broken by row index, the result is the same for any number of threads.

use std::cmp::Ordering;
use std::collections::BinaryHeap;

use half::slice::HalfFloatSliceExt;
use rayon::prelude::*;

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
    /// Squared Euclidean distance.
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

    /// Keys above this never enter (ties are settled by [`TopK::would_take`]).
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
}

/// The rows a search covers.
#[derive(Clone, Copy, Debug)]
pub enum Rows<'a> {
    /// Every computed row.
    All,
    /// Only these rows (computed ones among them).
    Subset(&'a [u32]),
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

/// Per-query candidate lists searched alongside the main search at no extra GEMM cost: for query
/// i, the k nearest or farthest rows of `lists[i]` (sorted ascending), read from the same score
/// blocks. Miners use it for hard positives (the farthest of each anchor's cached positives).
#[derive(Clone, Copy, Debug)]
pub struct Lists<'a> {
    /// One sorted row list per query.
    pub lists: &'a [Vec<u32>],
    /// Results per query.
    pub k: usize,
    /// Which end.
    pub order: SearchOrder,
}

/// For each query (rows of `queries`, `cache.dim()` wide), the k nearest or farthest rows in
/// `rows` that hold a computed feature and that `accept(query, row)` allows, sorted best first.
/// `accept` runs only for candidates that would enter the top k, so it may be moderately costly.
pub fn search(
    cache: &FeatureCache,
    queries: &[f32],
    k: usize,
    order: SearchOrder,
    rows: Rows<'_>,
    accept: &(dyn Fn(usize, u32) -> bool + Sync),
) -> Vec<Vec<Neighbour>> {
    search_with_lists(cache, queries, k, order, rows, accept, None).0
}

/// [`search`] plus [`Lists`]: returns (main results, per-list results).
pub fn search_with_lists(
    cache: &FeatureCache,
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
    let kl = lists.map(|l| l.k).unwrap_or(0);
    if q == 0 || (k == 0 && kl == 0) {
        return (vec![Vec::new(); q], vec![Vec::new(); q]);
    }
    let qnorm: Vec<f32> = queries.chunks_exact(d).map(|v| v.iter().map(|x| x * x).sum()).collect();
    let n_rows = match rows {
        Rows::All => cache.len(),
        Rows::Subset(s) => s.len(),
    };
    let n_blocks = n_rows.div_ceil(BLOCK);
    let threads = rayon::current_num_threads().clamp(1, n_blocks.max(1));
    let per = n_blocks.div_ceil(threads).max(1);
    let sign_of = |o: SearchOrder| if o == SearchOrder::Nearest { 1.0f32 } else { -1.0 };
    let sign = sign_of(order);
    let lsign = lists.map(|l| sign_of(l.order)).unwrap_or(1.0);
    let versions = cache.versions();
    let norms = cache.norms();
    let all = cache.rows();
    let heaps = (0..threads)
        .into_par_iter()
        .map(|t| {
            let mut heaps: Vec<TopK> = (0..q).map(|_| TopK::new(k)).collect();
            let mut lheaps: Vec<TopK> = (0..q).map(|_| TopK::new(kl)).collect();
            let mut block = vec![0f32; BLOCK * d];
            let mut scores = vec![0f32; q * BLOCK];
            let mut ids = vec![0u32; BLOCK];
            let mut rnorm = vec![0f32; BLOCK];
            for b in (t * per)..((t + 1) * per).min(n_blocks) {
                let lo = b * BLOCK;
                let hi = (lo + BLOCK).min(n_rows);
                let nb = hi - lo;
                match rows {
                    Rows::All => {
                        all[lo * d..hi * d].convert_to_f32_slice(&mut block[..nb * d]);
                        ids[..nb].iter_mut().enumerate().for_each(|(j, id)| *id = (lo + j) as u32);
                        rnorm[..nb].copy_from_slice(&norms[lo..hi]);
                    }
                    Rows::Subset(s) => {
                        for (j, &r) in s[lo..hi].iter().enumerate() {
                            ids[j] = r;
                            rnorm[j] = norms[r as usize];
                            let r = r as usize;
                            all[r * d..(r + 1) * d].convert_to_f32_slice(&mut block[j * d..(j + 1) * d]);
                        }
                    }
                }
                gemm_nt(q, nb, d, queries, &block[..nb * d], &mut scores[..q * nb]);
                for (i, heap) in heaps.iter_mut().enumerate() {
                    let srow = &scores[i * nb..(i + 1) * nb];
                    let qn = qnorm[i];
                    if k > 0 {
                        let mut thr = heap.threshold();
                        // Lanes of 16: a branch-free lane-wise minimum (vectorised) rules out
                        // whole chunks; only chunks holding a candidate are walked one by one.
                        const LANES: usize = 16;
                        let chunks = nb / LANES;
                        for c in 0..=chunks {
                            let (a, z) = (c * LANES, ((c + 1) * LANES).min(nb));
                            if a == z {
                                break;
                            }
                            if z - a == LANES {
                                let mut m = [f32::INFINITY; LANES];
                                for (l, mv) in m.iter_mut().enumerate() {
                                    *mv = sign * (qn + rnorm[a + l] - 2.0 * srow[a + l]);
                                }
                                if m.iter().all(|&v| v > thr) {
                                    continue;
                                }
                            }
                            for j in a..z {
                                let key = sign * (qn + rnorm[j] - 2.0 * srow[j]);
                                if key <= thr {
                                    let r = ids[j];
                                    if heap.would_take(key, r) && versions[r as usize] != NEVER && accept(i, r) {
                                        heap.push(key, r);
                                        thr = heap.threshold();
                                    }
                                }
                            }
                        }
                    }
                    if let Some(l) = &lists {
                        // The list rows that fall in this block, located by binary search.
                        let list = &l.lists[i];
                        let (first, last) = (ids[0], ids[nb - 1]);
                        let p0 = list.partition_point(|&r| r < first);
                        let p1 = list.partition_point(|&r| r <= last);
                        for &r in &list[p0..p1] {
                            let j = match rows {
                                Rows::All => Some(r as usize - lo),
                                Rows::Subset(_) => ids[..nb].binary_search(&r).ok(),
                            };
                            if let Some(j) = j {
                                let key = lsign * (qn + rnorm[j] - 2.0 * srow[j]);
                                if versions[r as usize] != NEVER && lheaps[i].would_take(key, r) {
                                    lheaps[i].push(key, r);
                                }
                            }
                        }
                    }
                }
            }
            (heaps, lheaps)
        })
        .reduce_with(|(mut a, mut la), (b, lb)| {
            for (x, y) in a.iter_mut().zip(b) {
                x.merge(y);
            }
            for (x, y) in la.iter_mut().zip(lb) {
                x.merge(y);
            }
            (a, la)
        })
        .expect("at least one thread");
    let finish = |hs: Vec<TopK>, sign: f32| -> Vec<Vec<Neighbour>> {
        hs.into_iter()
            .map(|h| {
                let mut v: Vec<Entry> = h.heap.into_vec();
                v.sort();
                v.into_iter().map(|e| Neighbour { row: e.row, dist: sign * e.key }).collect()
            })
            .collect()
    };
    (finish(heaps.0, sign), finish(heaps.1, lsign))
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
