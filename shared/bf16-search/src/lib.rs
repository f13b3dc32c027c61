//! The bf16 scoring route of the feature search: each block of f16 rows is multiplied against
//! the queries as bf16 by libtorch (oneDNN), which runs on the CPU's AMX tiles where it has
//! them (Intel Sapphire Rapids and later: several times the f32 GEMM rate). The result stays
//! exact: the search keeps every candidate whose error interval (the bound of
//! [`quarry_features::search::bf16_queries`] and [`quarry_features::search::Bf16Rows`], per query
//! and per row) reaches the top k, and
//! re-scores them in f32 ([`quarry_features::search`]).
//!
//! # Layout
//! - [`TorchBf16`]: the [`Scorer`]; [`register`] hands it to `quarry_features::search::scorer_for`,
//!   which picks it where AMX-BF16 exists (route `auto`) and f32 elsewhere.
//!
//! libtorch's intra-op threads are set to 1 on every thread that multiplies: the search already
//! runs one block per rayon thread, as the f32 route does. OpenMP keeps that count per calling
//! thread, so setting it once in the process left each rayon worker's products on a team of all
//! cores: a "1-thread" search used both cores of this machine, and 2 search threads ran 4.

use half::f16;
use quarry_features::search::{
    bf16_queries, cpu_has_amx_bf16, Bf16Rows, BlockScorer, ErrorTerms, Scorer, Scores, BLOCK,
};
use tch::{Device, Kind, Tensor};

thread_local! {
    /// libtorch (OpenMP) limited to this thread for its products, once per thread.
    static ONE_THREAD: () = tch::set_num_threads(1);
}

/// bf16 matrix products through libtorch.
#[derive(Debug)]
pub struct TorchBf16 {
    _private: (),
}

impl TorchBf16 {
    /// The route (sets libtorch to one intra-op thread for this process).
    pub fn new() -> Self {
        tch::set_num_threads(1);
        Self { _private: () }
    }
}

impl Default for TorchBf16 {
    fn default() -> Self {
        Self::new()
    }
}

struct Prepared {
    q: Tensor,
    d: usize,
    m: usize,
    terms: ErrorTerms,
    /// The block's rows as bf16 bits, converted here (libtorch's f16 → bf16 copy is scalar and
    /// took as long as the product itself), with their error terms.
    rows: Bf16Rows,
    /// The product, m × nb bf16 bits, written by libtorch in place (no allocation per block).
    out: Vec<u16>,
    /// Kept alive for the query tensor, which borrows it.
    _bits: Vec<u16>,
    arch: pulp::Arch,
}

impl Scorer for TorchBf16 {
    fn name(&self) -> String {
        format!("bf16 libtorch{}", if cpu_has_amx_bf16() { " (AMX)" } else { " (no AMX: emulated, slow)" })
    }

    fn prepare<'q>(&self, queries: &'q [f32], d: usize) -> Box<dyn BlockScorer + 'q> {
        ONE_THREAD.with(|_| ());
        let m = queries.len() / d;
        // oneDNN sums the exact bf16 products in f32 and rounds the sum to bf16: the error terms
        // of `bf16_queries` (the queries rounded here, so their rounding error is known).
        let (bits, terms) = bf16_queries(queries, d);
        // SAFETY: `bits` holds m·d bf16 values and moves into `Prepared` with the tensor, which
        // only reads it; a Vec's heap buffer does not move when the Vec does.
        let q = unsafe {
            Tensor::from_blob(bits.as_ptr() as *const u8, &[m as i64, d as i64], &[], Kind::BFloat16, Device::Cpu)
        };
        Box::new(Prepared {
            q,
            d,
            m,
            terms,
            rows: Bf16Rows::default(),
            out: vec![0; m * BLOCK],
            _bits: bits,
            arch: quarry_features::search::arch(),
        })
    }
}

impl BlockScorer for Prepared {
    fn terms(&self) -> &ErrorTerms {
        &self.terms
    }

    fn score(&mut self, block: &[f16], rnorm: &[f32], rb: &mut [f32], re: &mut [f32]) -> Scores<'_> {
        let (d, m, nb) = (self.d, self.m, rnorm.len());
        self.rows.convert(self.arch, &block[..nb * d], rnorm, d, rb, re);
        // SAFETY: `rows.bits` holds nb·d and `out` m·nb bf16 values (both sized for BLOCK rows, nb ≤
        // BLOCK); both outlive the two tensors, which are dropped at the end of this block, and
        // nothing else touches the buffers meanwhile. mm_out writes exactly m × nb values.
        unsafe {
            let rows = Tensor::from_blob(
                self.rows.bits.as_ptr() as *const u8,
                &[nb as i64, d as i64],
                &[],
                Kind::BFloat16,
                Device::Cpu,
            );
            let out = Tensor::from_blob(
                self.out.as_mut_ptr() as *const u8,
                &[m as i64, nb as i64],
                &[],
                Kind::BFloat16,
                Device::Cpu,
            );
            let _ = self.q.mm_out(&out, &rows.tr());
        }
        Scores::Bf16(&self.out[..m * nb])
    }
}

/// Makes the bf16 route available to [`quarry_features::search::scorer_for`] in this process
/// (the `quarry` binary does this at start; binaries without libtorch fall back to f32).
pub fn register() {
    quarry_features::search::register_bf16(|| Box::new(TorchBf16::new()));
}

#[cfg(test)]
mod tests {
    use super::*;
    use quarry_features::search::{scorer_for, search_with_lists, F32Gemm, Route, Rows, SearchOrder};
    use quarry_features::FeatureCache;
    use rand::{Rng, SeedableRng};

    fn cache(n: usize, d: usize, seed: u64, near: bool) -> FeatureCache {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let base: Vec<f32> = (0..d).map(|_| rng.random_range(-1.0..1.0)).collect();
        let mut c = FeatureCache::new(n, d).unwrap();
        for i in 0..n {
            let v: Vec<f32> = if near {
                base.iter().map(|x| x + rng.random_range(-1e-3f32..1e-3)).collect()
            } else {
                (0..d).map(|_| rng.random_range(-1.0..1.0)).collect()
            };
            c.set_row(i, &v, 0).unwrap();
        }
        c
    }

    #[test]
    fn the_bf16_route_gives_the_f32_routes_neighbours_on_random_and_near_tie_data() {
        let d = 24;
        for near in [false, true] {
            let c = cache(2500, d, 3, near);
            let q: Vec<f32> = (0..3).flat_map(|i| c.row_f32(i * 7)).map(|x| x + 1e-3).collect();
            for order in [SearchOrder::Nearest, SearchOrder::Farthest] {
                let bf16 = TorchBf16::new();
                let a = search_with_lists(&F32Gemm, &c, &q, 20, order, Rows::All, &|_, r| r % 3 != 0, None).0;
                let b = search_with_lists(&bf16, &c, &q, 20, order, Rows::All, &|_, r| r % 3 != 0, None).0;
                assert_eq!(a, b, "near ties {near}, {order:?}");
                assert!(a.iter().all(|v| v.len() == 20));
            }
        }
        assert_eq!(scorer_for(Route::F32).unwrap().name(), "f32 gemm");
        register();
        assert!(scorer_for(Route::Bf16).unwrap().name().starts_with("bf16 libtorch"));
    }
}
