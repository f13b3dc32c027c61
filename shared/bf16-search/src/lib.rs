//! The bf16 scoring route of the feature search: each block of f16 rows is multiplied against
//! the queries as bf16 by libtorch (oneDNN), which runs on the CPU's AMX tiles where it has
//! them (Intel Sapphire Rapids and later: several times the f32 GEMM rate). The result stays
//! exact: the search keeps every candidate within this route's error bound of the top k and
//! re-scores them in f32 ([`quarry_features::search`]).
//!
//! # Layout
//! - [`TorchBf16`]: the [`Scorer`]; [`register`] hands it to `quarry_features::search::scorer_for`,
//!   which picks it where AMX-BF16 exists (route `auto`) and f32 elsewhere.
//!
//! libtorch's intra-op threads are set to 1: the search already runs one block per rayon
//! thread, as the f32 route does.

use half::f16;
use quarry_features::search::{cpu_has_amx_bf16, BlockScorer, Scorer};
use tch::{Device, Kind, Tensor};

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

/// Unit roundoff of bf16 (8 significant bits).
const BF16_U: f32 = 1.0 / 256.0;

struct Prepared {
    q: Tensor,
    d: usize,
}

impl Scorer for TorchBf16 {
    fn name(&self) -> String {
        format!("bf16 libtorch{}", if cpu_has_amx_bf16() { " (AMX)" } else { " (no AMX: emulated, slow)" })
    }

    fn dot_error(&self, d: usize) -> f32 {
        // Queries and rows rounded to bf16 (u each), products summed in f32 (d·u32), the sum
        // rounded to bf16 (u): 3u + O(u²) of Σ|q_i r_i| ≤ |q||r|; 4u leaves room for the rest.
        4.0 * BF16_U + d as f32 * f32::EPSILON
    }

    fn prepare<'q>(&self, queries: &'q [f32], d: usize) -> Box<dyn BlockScorer + 'q> {
        let m = (queries.len() / d) as i64;
        let q = Tensor::from_slice(queries).view([m, d as i64]).to_kind(Kind::BFloat16);
        Box::new(Prepared { q, d })
    }
}

impl BlockScorer for Prepared {
    fn score(&mut self, block: &[f16], nb: usize, scores: &mut [f32]) {
        let d = self.d as i64;
        // SAFETY: `block` holds nb·d f16 values and outlives `rows`, which is only read by the
        // conversion on the next line (a copy) and dropped with this call.
        let rows =
            unsafe { Tensor::from_blob(block.as_ptr() as *const u8, &[nb as i64, d], &[], Kind::Half, Device::Cpu) };
        let rows = rows.to_kind(Kind::BFloat16);
        let s = self.q.mm(&rows.tr()).to_kind(Kind::Float).contiguous();
        let n = scores.len().min(s.numel());
        s.copy_data(&mut scores[..n], n);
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
