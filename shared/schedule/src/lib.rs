//! Learning-rate schedules, in training steps (or, for the released code's form, in mining
//! epochs). A schedule that decays per epoch without a floor stops learning on a world whose
//! epoch is a few hundred steps (1/64 of the rate by the sixth epoch), so the step forms below
//! decay on the run's own clock and never go below `min`.

/// How the learning rate changes over a run; `lr` is the rate at step 0.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum LrSchedule {
    /// `lr · decay^epoch`, floored at `min`: the released code's per-epoch decay.
    Epoch {
        /// Factor per mining epoch.
        decay: f64,
        /// Lowest rate.
        min: f64,
    },
    /// `lr · decay^⌊step / every⌋`, floored at `min`: the paper's step decay on the step clock.
    Step {
        /// Factor per `every` steps.
        decay: f64,
        /// Steps between two decays.
        every: u64,
        /// Lowest rate.
        min: f64,
    },
    /// `min + (lr − min) · (1 + cos(π · step / steps)) / 2`, then `min` past `steps`.
    Cosine {
        /// Steps over which the rate falls from `lr` to `min` (the run's budget).
        steps: u64,
        /// Rate at the end.
        min: f64,
    },
    /// `lr` throughout.
    Constant,
}

impl LrSchedule {
    /// Names accepted by [`LrSchedule::parse`] (for error messages).
    pub const NAMES: &'static str = "epoch, step, cosine, constant";

    /// The schedule named `name` with its settings: `decay` per epoch or per `every` steps,
    /// cosine over `steps`, never below `min`.
    pub fn parse(name: &str, decay: f64, every: u64, steps: u64, min: f64) -> Result<Self, String> {
        let check_decay = || {
            if decay > 0.0 && decay <= 1.0 {
                Ok(())
            } else {
                Err(format!("lr decay {decay}: use 0 < decay <= 1"))
            }
        };
        if !(min >= 0.0 && min.is_finite()) {
            return Err(format!("lr min {min}: use a finite rate >= 0"));
        }
        match name {
            "epoch" => check_decay().map(|_| LrSchedule::Epoch { decay, min }),
            "step" => {
                check_decay()?;
                if every == 0 {
                    return Err("the step schedule needs lr_decay_steps >= 1 (steps between two decays)".into());
                }
                Ok(LrSchedule::Step { decay, every, min })
            }
            "cosine" => {
                if steps == 0 {
                    return Err("the cosine schedule needs lr_steps >= 1 (steps of the fall)".into());
                }
                Ok(LrSchedule::Cosine { steps, min })
            }
            "constant" => Ok(LrSchedule::Constant),
            other => Err(format!("lr schedule `{other}`: use {}", Self::NAMES)),
        }
    }

    /// The rate for `step` (in mining epoch `epoch`) when the run starts at `lr`; a floor above
    /// `lr` is clamped to `lr` (the schedule never raises the rate).
    pub fn rate(&self, lr: f64, step: u64, epoch: u64) -> f64 {
        match *self {
            LrSchedule::Epoch { decay, min } => (lr * decay.powi(epoch.min(10_000) as i32)).max(min.min(lr)),
            LrSchedule::Step { decay, every, min } => {
                let k = (step / every.max(1)).min(100_000);
                (lr * decay.powf(k as f64)).max(min.min(lr))
            }
            LrSchedule::Cosine { steps, min } => {
                let min = min.min(lr);
                let t = (step as f64 / steps.max(1) as f64).min(1.0);
                min + (lr - min) * 0.5 * (1.0 + (std::f64::consts::PI * t).cos())
            }
            LrSchedule::Constant => lr,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_schedule_falls_monotonically_to_its_floor_and_no_lower() {
        let lr = 1e-3;
        let step = LrSchedule::parse("step", 0.5, 1000, 0, 1e-5).unwrap();
        assert_eq!(step.rate(lr, 0, 0), lr);
        assert_eq!(step.rate(lr, 999, 7), lr, "the step form ignores epochs");
        assert_eq!(step.rate(lr, 1000, 0), lr / 2.0);
        assert_eq!(step.rate(lr, 2500, 0), lr / 4.0);
        assert_eq!(step.rate(lr, 1_000_000, 0), 1e-5, "floored");
        let cos = LrSchedule::parse("cosine", 0.5, 0, 4000, 1e-5).unwrap();
        assert_eq!(cos.rate(lr, 0, 0), lr);
        assert!((cos.rate(lr, 2000, 0) - (1e-5 + (lr - 1e-5) / 2.0)).abs() < 1e-15);
        assert!((cos.rate(lr, 4000, 0) - 1e-5).abs() < 1e-15);
        assert!((cos.rate(lr, 9000, 0) - 1e-5).abs() < 1e-15, "past its steps: the floor");
        let epoch = LrSchedule::parse("epoch", 0.5, 0, 0, 0.0).unwrap();
        assert_eq!(epoch.rate(lr, 123, 3), lr / 8.0);
        assert_eq!(LrSchedule::parse("epoch", 0.5, 0, 0, lr / 4.0).unwrap().rate(lr, 0, 9), lr / 4.0);
        assert_eq!(LrSchedule::Constant.rate(lr, 10_000, 10), lr);
        for s in [step, cos, epoch] {
            let rates: Vec<f64> = (0..6000).step_by(50).map(|k| s.rate(lr, k, k / 600)).collect();
            assert!(rates.windows(2).all(|w| w[1] <= w[0]), "{s:?} rises somewhere");
        }
        // A floor above the starting rate never raises it.
        assert_eq!(LrSchedule::parse("cosine", 0.5, 0, 10, 1.0).unwrap().rate(lr, 5, 0), lr);
    }

    #[test]
    fn bad_settings_are_named() {
        let e = |r: Result<LrSchedule, String>| r.unwrap_err();
        assert!(e(LrSchedule::parse("step", 0.5, 0, 0, 0.0)).contains("lr_decay_steps"));
        assert!(e(LrSchedule::parse("cosine", 0.5, 0, 0, 0.0)).contains("lr_steps"));
        assert!(e(LrSchedule::parse("step", 1.5, 10, 0, 0.0)).contains("decay 1.5"));
        assert!(e(LrSchedule::parse("epoch", 0.5, 0, 0, -1.0)).contains("min -1"));
        assert!(e(LrSchedule::parse("linear", 0.5, 0, 0, 0.0)).contains("epoch, step, cosine, constant"));
    }
}
