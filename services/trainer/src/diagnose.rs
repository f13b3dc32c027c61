//! Per-condition diagnostics of training: which conditions the mined tuples hold and how far
//! their positives and negatives sit from the anchor in feature space, by the anchor's
//! condition. A network that learns to fail on one condition (the synthetic world's rain) shows
//! it here long before an evaluation does: its loss, its positives drifting away, or its tuples
//! holding only some conditions.
//!
//! Every `every` steps one JSON line goes to `conditions.jsonl` and the headline figures to
//! TensorBoard (`condition/<anchor condition>/...`), both in the run's `conditions/` directory.

use std::io::Write;
use std::path::{Path, PathBuf};

use quarry_tensorboard::ScalarWriter;

/// Sums over the tuples of one anchor condition in the current window.
#[derive(Clone, Debug, Default)]
struct Acc {
    tuples: u64,
    loss: f64,
    /// Mean squared feature distance anchor–positive, summed per tuple; and the closest.
    d_ap: f64,
    d_ap_min: f64,
    /// The same for the negatives; and the closest.
    d_an: f64,
    d_an_min: f64,
    /// Per condition of the positive (negative): count and summed squared distance.
    pos: Vec<(u64, f64)>,
    neg: Vec<(u64, f64)>,
}

impl Acc {
    /// An empty window for `k` conditions.
    fn new(k: usize) -> Self {
        Self { pos: vec![(0, 0.0); k], neg: vec![(0, 0.0); k], ..Self::default() }
    }
}

/// One step's tuples as the diagnostics see them.
pub struct StepTuples<'a> {
    /// Image ids of the batch in the decoder's layout (per tuple: anchor, positives, negatives,
    /// then the other negative when there is one).
    pub ids: &'a [u64],
    /// Images per tuple.
    pub per_tuple: usize,
    /// Each tuple's loss.
    pub loss: &'a [f64],
    /// Squared feature distances, row-major: positives (tuples × `positives`).
    pub d_ap: &'a [f32],
    /// Negatives (tuples × `negatives`).
    pub d_an: &'a [f32],
    /// Positives per tuple.
    pub positives: usize,
    /// Negatives per tuple.
    pub negatives: usize,
}

/// Accumulates [`StepTuples`] by the anchor's condition and writes a record every `every` steps.
pub struct ConditionLog {
    names: Vec<String>,
    /// Condition of each store image.
    cond_of: Vec<u8>,
    every: u64,
    acc: Vec<Acc>,
    jsonl: std::io::BufWriter<std::fs::File>,
    path: PathBuf,
    /// None once a write failed: the event file is a view, the run goes on.
    tensorboard: Option<ScalarWriter>,
}

/// Why the diagnostics could not be written.
#[derive(Debug, thiserror::Error)]
#[error("{path}: {source} (the diagnostics need a writable run directory; free space or fix its permissions)")]
pub struct DiagnoseError {
    path: String,
    source: std::io::Error,
}

impl ConditionLog {
    /// Opens `dir/conditions.jsonl` (afresh, or appended to on a resume) and an event file
    /// beside it; `cond_of` maps store image ids to indices of `names`.
    pub fn open(
        dir: &Path,
        names: Vec<String>,
        cond_of: Vec<u8>,
        every: u64,
        resume: bool,
    ) -> Result<Self, DiagnoseError> {
        let err = |p: &Path| {
            let path = p.display().to_string();
            move |source| DiagnoseError { path, source }
        };
        std::fs::create_dir_all(dir).map_err(err(dir))?;
        let path = dir.join("conditions.jsonl");
        let file = std::fs::OpenOptions::new()
            .create(true)
            .append(resume)
            .write(true)
            .truncate(!resume)
            .open(&path)
            .map_err(err(&path))?;
        let tb = if resume { ScalarWriter::create(dir) } else { ScalarWriter::create_fresh(dir) };
        let tensorboard = tb.map_err(|e| tracing::warn!("{e}; per-condition TensorBoard scalars are off")).ok();
        let k = names.len();
        let acc = vec![Acc::new(k); k];
        Ok(Self { names, cond_of, every: every.max(1), acc, jsonl: std::io::BufWriter::new(file), path, tensorboard })
    }

    fn cond(&self, id: u64) -> usize {
        self.cond_of.get(id as usize).map_or(0, |&c| (c as usize).min(self.names.len().saturating_sub(1)))
    }

    /// Adds step `step`'s tuples (the step just taken, counted from 1) and writes the window's
    /// record when `step` is a multiple of `every`.
    pub fn record(&mut self, step: u64, t: &StepTuples<'_>) -> Result<(), DiagnoseError> {
        let n_tuples = t.loss.len();
        for k in 0..n_tuples {
            let base = k * t.per_tuple;
            let Some(&anchor) = t.ids.get(base) else { break };
            let c = self.cond(anchor);
            let pos_c: Vec<usize> = (0..t.positives).map(|j| self.cond(t.ids[base + 1 + j])).collect();
            let neg_c: Vec<usize> = (0..t.negatives).map(|j| self.cond(t.ids[base + 1 + t.positives + j])).collect();
            let dp = &t.d_ap[k * t.positives..(k + 1) * t.positives];
            let dn = &t.d_an[k * t.negatives..(k + 1) * t.negatives];
            let a = &mut self.acc[c];
            a.tuples += 1;
            a.loss += t.loss[k];
            a.d_ap += mean(dp);
            a.d_ap_min += dp.iter().copied().fold(f32::INFINITY, f32::min) as f64;
            a.d_an += mean(dn);
            a.d_an_min += dn.iter().copied().fold(f32::INFINITY, f32::min) as f64;
            for (&pc, &d) in pos_c.iter().zip(dp) {
                a.pos[pc].0 += 1;
                a.pos[pc].1 += d as f64;
            }
            for (&nc, &d) in neg_c.iter().zip(dn) {
                a.neg[nc].0 += 1;
                a.neg[nc].1 += d as f64;
            }
        }
        if step.is_multiple_of(self.every) {
            self.flush_window(step)?;
        }
        Ok(())
    }

    /// The window's record: per anchor condition its tuples, mean loss and distances, and the
    /// share and mean distance of its positives and negatives by their condition.
    fn window_json(&self, step: u64) -> serde_json::Value {
        let mut conds = serde_json::Map::new();
        for (name, a) in self.names.iter().zip(&self.acc) {
            if a.tuples == 0 {
                continue;
            }
            let n = a.tuples as f64;
            let by = |v: &[(u64, f64)]| {
                let total: u64 = v.iter().map(|x| x.0).sum();
                let mut m = serde_json::Map::new();
                for (name, &(count, sum)) in self.names.iter().zip(v) {
                    if count > 0 {
                        m.insert(
                            name.clone(),
                            serde_json::json!({"share": count as f64 / total.max(1) as f64, "d": sum / count as f64}),
                        );
                    }
                }
                serde_json::Value::Object(m)
            };
            conds.insert(
                name.clone(),
                serde_json::json!({
                    "tuples": a.tuples,
                    "loss": a.loss / n,
                    "d_ap": a.d_ap / n,
                    "d_ap_min": a.d_ap_min / n,
                    "d_an": a.d_an / n,
                    "d_an_min": a.d_an_min / n,
                    "positives": by(&a.pos),
                    "negatives": by(&a.neg),
                }),
            );
        }
        serde_json::json!({"step": step, "window_steps": self.every, "anchors": conds})
    }

    fn flush_window(&mut self, step: u64) -> Result<(), DiagnoseError> {
        let json = self.window_json(step);
        let err = |source| DiagnoseError { path: self.path.display().to_string(), source };
        writeln!(self.jsonl, "{json}").and_then(|_| self.jsonl.flush()).map_err(err)?;
        if let Some(tb) = self.tensorboard.as_mut() {
            let mut write = || -> Result<(), quarry_tensorboard::TensorBoardError> {
                for (name, v) in json["anchors"].as_object().into_iter().flatten() {
                    for key in ["loss", "d_ap", "d_ap_min", "d_an", "d_an_min"] {
                        tb.scalar(&format!("condition/{name}/{key}"), step, v[key].as_f64().unwrap_or(f64::NAN))?;
                    }
                }
                tb.flush()
            };
            if let Err(e) = write() {
                tracing::warn!("{e}; per-condition TensorBoard scalars stop here, conditions.jsonl goes on");
                self.tensorboard = None;
            }
        }
        let k = self.names.len();
        self.acc.iter_mut().for_each(|a| *a = Acc::new(k));
        Ok(())
    }
}

fn mean(v: &[f32]) -> f64 {
    v.iter().map(|&x| x as f64).sum::<f64>() / v.len().max(1) as f64
}

#[cfg(test)]
mod tests {
    use super::*;

    fn read(dir: &Path) -> Vec<serde_json::Value> {
        std::fs::read_to_string(dir.join("conditions.jsonl"))
            .unwrap()
            .lines()
            .map(|l| serde_json::from_str(l).unwrap())
            .collect()
    }

    #[test]
    fn tuples_are_summed_by_the_anchors_condition_and_written_per_window() {
        let dir = tempfile::tempdir().unwrap();
        // Images 0..6: conditions sun, sun, rain, rain, night, night.
        let cond_of = vec![0, 0, 1, 1, 2, 2];
        let names: Vec<String> = ["sun", "rain", "night"].map(String::from).into();
        let mut log = ConditionLog::open(dir.path(), names, cond_of, 2, false).unwrap();
        // Two tuples of anchor, 2 positives, 1 negative: a rain anchor (2) with positives
        // sun (0) and night (4), a sun anchor (1) with positives rain (3) and sun (0).
        let ids = [2, 0, 4, 5, 1, 3, 0, 2];
        let t = StepTuples {
            ids: &ids,
            per_tuple: 4,
            loss: &[1.0, 3.0],
            d_ap: &[0.2, 0.4, 0.6, 0.8],
            d_an: &[1.0, 1.4],
            positives: 2,
            negatives: 1,
        };
        log.record(1, &t).unwrap();
        assert!(read(dir.path()).is_empty(), "nothing before the window ends");
        log.record(2, &t).unwrap();
        let recs = read(dir.path());
        assert_eq!(recs.len(), 1);
        let rain = &recs[0]["anchors"]["rain"];
        assert_eq!(rain["tuples"], 2);
        assert!((rain["loss"].as_f64().unwrap() - 1.0).abs() < 1e-9);
        assert!((rain["d_ap"].as_f64().unwrap() - 0.3).abs() < 1e-6);
        assert!((rain["d_ap_min"].as_f64().unwrap() - 0.2).abs() < 1e-6);
        assert!((rain["positives"]["night"]["d"].as_f64().unwrap() - 0.4).abs() < 1e-6);
        assert!((rain["positives"]["sun"]["share"].as_f64().unwrap() - 0.5).abs() < 1e-9);
        assert!((rain["negatives"]["night"]["share"].as_f64().unwrap() - 1.0).abs() < 1e-9);
        let sun = &recs[0]["anchors"]["sun"];
        assert!((sun["loss"].as_f64().unwrap() - 3.0).abs() < 1e-9);
        assert!((sun["positives"]["rain"]["d"].as_f64().unwrap() - 0.6).abs() < 1e-6);
        assert!(recs[0]["anchors"].get("night").is_none(), "no night anchor, no entry");
        // The next window starts from zero.
        log.record(3, &t).unwrap();
        log.record(4, &t).unwrap();
        assert_eq!(read(dir.path())[1]["anchors"]["rain"]["tuples"], 2);
        // A resume appends; a fresh start replaces.
        drop(log);
        let mut log = ConditionLog::open(dir.path(), vec!["a".into()], vec![0; 6], 1, true).unwrap();
        log.record(5, &t).unwrap();
        assert_eq!(read(dir.path()).len(), 3);
        drop(log);
        ConditionLog::open(dir.path(), vec!["a".into()], vec![0; 6], 1, false).unwrap();
        assert!(read(dir.path()).is_empty());
    }
}
