//! Random orthogonal projection from high-dimensional descriptors (NetVLAD: 32,768-d) to the
//! cache's d, so a million rows fit in memory and search costs O(d) per pair.

use normal::standard_normal;
use rand::SeedableRng;

/// A D → d projection with orthonormal columns (seeded, so every process builds the same one).
#[derive(Clone, Debug)]
pub struct Projection {
    /// Input dimension D.
    pub input: usize,
    /// Output dimension d.
    pub output: usize,
    /// D × d, row-major.
    w: Vec<f32>,
}

/// Gaussian samples without an extra dependency (Box–Muller on the seeded generator).
mod normal {
    use rand::Rng;

    /// One standard normal sample.
    pub fn standard_normal(rng: &mut impl Rng) -> f32 {
        let u1: f64 = rng.random::<f64>().max(1e-300);
        let u2: f64 = rng.random();
        ((-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()) as f32
    }
}

impl Projection {
    /// A random orthogonal projection (Gaussian matrix, then modified Gram–Schmidt on columns).
    pub fn random(input: usize, output: usize, seed: u64) -> Result<Self, crate::FeatureError> {
        if output == 0 || output > input {
            return Err(crate::FeatureError::Shape(format!("cannot project {input}-d to {output}-d")));
        }
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        // Work on columns (d vectors of length D) for cache-friendly Gram–Schmidt.
        let mut cols: Vec<Vec<f32>> =
            (0..output).map(|_| (0..input).map(|_| standard_normal(&mut rng)).collect()).collect();
        for j in 0..output {
            let (done, rest) = cols.split_at_mut(j);
            let c = &mut rest[0];
            for prev in done.iter() {
                let dot: f64 = prev.iter().zip(c.iter()).map(|(a, b)| *a as f64 * *b as f64).sum();
                c.iter_mut().zip(prev).for_each(|(x, p)| *x -= (dot as f32) * p);
            }
            let norm = c.iter().map(|x| (*x as f64).powi(2)).sum::<f64>().sqrt() as f32;
            c.iter_mut().for_each(|x| *x /= norm);
        }
        let mut w = vec![0f32; input * output];
        for (j, c) in cols.iter().enumerate() {
            for (i, v) in c.iter().enumerate() {
                w[i * output + j] = *v;
            }
        }
        Ok(Self { input, output, w })
    }

    /// The D × d matrix, row-major (for applying it on a GPU).
    pub fn matrix(&self) -> &[f32] {
        &self.w
    }

    /// Projects a batch of descriptors (rows of `x`, `input` wide) to rows `output` wide.
    pub fn apply(&self, x: &[f32]) -> Vec<f32> {
        assert_eq!(x.len() % self.input, 0, "input is not a multiple of {}", self.input);
        let m = x.len() / self.input;
        let mut out = vec![0f32; m * self.output];
        // out (m×d) = x (m×D) · W (D×d): express W as (Wᵀ)ᵀ for gemm_nt with an explicit transpose.
        let mut wt = vec![0f32; self.input * self.output];
        for i in 0..self.input {
            for j in 0..self.output {
                wt[j * self.input + i] = self.w[i * self.output + j];
            }
        }
        crate::search::gemm_nt(m, self.output, self.input, x, &wt, &mut out);
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn columns_are_orthonormal_and_distances_are_contracted() {
        let p = Projection::random(300, 20, 1).unwrap();
        for a in 0..20 {
            for b in 0..20 {
                let dot: f32 = (0..300).map(|i| p.w[i * 20 + a] * p.w[i * 20 + b]).sum();
                assert!((dot - if a == b { 1.0 } else { 0.0 }).abs() < 1e-4, "({a},{b}) {dot}");
            }
        }
        let x: Vec<f32> = (0..600).map(|i| ((i * 7 % 13) as f32 - 6.0) / 6.0).collect();
        let y = p.apply(&x);
        assert_eq!(y.len(), 40);
        let nx: f32 = x[..300].iter().map(|v| v * v).sum();
        let ny: f32 = y[..20].iter().map(|v| v * v).sum();
        assert!(ny <= nx * 1.0001, "an orthogonal projection never lengthens a vector");
        assert!(Projection::random(10, 20, 1).is_err());
    }
}
