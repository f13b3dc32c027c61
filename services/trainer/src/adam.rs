//! Adam with its moments held here (not inside libtorch's optimizer), so a checkpoint can save
//! and restore them exactly and a resumed run continues bit for bit.

use std::collections::BTreeMap;

use tch::{nn::VarStore, Tensor};

/// Adam state: step count and first/second moments per parameter name.
pub struct Adam {
    /// Steps taken (bias correction uses it).
    pub t: i64,
    /// β1.
    pub beta1: f64,
    /// β2.
    pub beta2: f64,
    /// ε.
    pub eps: f64,
    m: BTreeMap<String, Tensor>,
    v: BTreeMap<String, Tensor>,
}

impl Adam {
    /// Fresh moments for every trainable parameter of `vs` (β = 0.9, 0.999; ε = 1e-8).
    pub fn new(vs: &VarStore) -> Self {
        let mut m = BTreeMap::new();
        let mut v = BTreeMap::new();
        for (name, var) in vs.variables() {
            if var.requires_grad() {
                m.insert(name.clone(), var.zeros_like());
                v.insert(name, var.zeros_like());
            }
        }
        Self { t: 0, beta1: 0.9, beta2: 0.999, eps: 1e-8, m, v }
    }

    /// One update with learning rate `lr` from the gradients in `vs`, which it then zeroes.
    pub fn step(&mut self, vs: &VarStore, lr: f64) {
        self.t += 1;
        let (b1, b2) = (self.beta1, self.beta2);
        let c1 = 1.0 - b1.powi(self.t as i32);
        let c2 = 1.0 - b2.powi(self.t as i32);
        tch::no_grad(|| {
            for (name, mut var) in vs.variables() {
                let mut g = var.grad();
                if !g.defined() {
                    continue;
                }
                let (Some(m), Some(v)) = (self.m.get_mut(&name), self.v.get_mut(&name)) else { continue };
                let _ = m.g_mul_scalar_(b1).g_add_(&(&g * (1.0 - b1)));
                let _ = v.g_mul_scalar_(b2).g_add_(&(g.square() * (1.0 - b2)));
                let update = (&*m / c1) / ((&*v / c2).sqrt() + self.eps) * lr;
                let _ = var.g_sub_(&update);
                let _ = g.zero_();
            }
        });
    }

    /// The moments as named tensors (`m.<param>`, `v.<param>`) for a checkpoint.
    pub fn named_moments(&self) -> Vec<(String, Tensor)> {
        let m = self.m.iter().map(|(k, t)| (format!("m.{k}"), t.shallow_clone()));
        let v = self.v.iter().map(|(k, t)| (format!("v.{k}"), t.shallow_clone()));
        m.chain(v).collect()
    }

    /// Restores moments saved by [`Adam::named_moments`]; errors name what is missing.
    pub fn load_moments(&mut self, t: i64, named: Vec<(String, Tensor)>) -> Result<(), String> {
        let mut got: BTreeMap<String, Tensor> = named.into_iter().collect();
        for (prefix, map) in [("m", &mut self.m), ("v", &mut self.v)] {
            for (k, dst) in map.iter_mut() {
                let src = got.remove(&format!("{prefix}.{k}")).ok_or_else(|| format!("no moment {prefix}.{k}"))?;
                if src.size() != dst.size() {
                    return Err(format!(
                        "moment {prefix}.{k} has shape {:?}, the parameter {:?}",
                        src.size(),
                        dst.size()
                    ));
                }
                tch::no_grad(|| dst.copy_(&src));
            }
        }
        self.t = t;
        Ok(())
    }
}
