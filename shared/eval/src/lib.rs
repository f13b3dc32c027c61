//! Retrieval evaluation as in the paper's Table 2: for each query, is its top-1 reference within
//! d metres? Reported per query condition, with the mean over conditions and the ground-truth
//! upper bound (is any reference within d at all).
//!
//! # Layout
//! - [`raw_pixel_descriptor`]: the no-learning baseline (downsampled, normalised pixels).
//! - [`top1`]: exact nearest-neighbour retrieval by inner product of unit descriptors.
//! - [`AccuracyTable`]: accuracy per condition and threshold, printable as the paper's table.
//! - [`worlds`]: one recipe's tables on several worlds, with mean, range and the demo's bar.

pub mod worlds;

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use quarry_store::{codec, RgbImage};

/// Width and height of the raw-pixel descriptor grid (32×24 RGB = 2304-d).
pub const RAW_GRID: (u32, u32) = (32, 24);

/// A downsampled image as a zero-mean, unit-norm vector: the paper's "raw pixels" baseline.
pub fn raw_pixel_descriptor(img: &RgbImage) -> Vec<f32> {
    let small = codec::resize(img, RAW_GRID.0, RAW_GRID.1);
    let mut v: Vec<f32> = small.pixels.iter().map(|&p| p as f32).collect();
    normalize(&mut v);
    v
}

/// Makes `v` zero-mean and unit-norm (left at zero when constant).
pub fn normalize(v: &mut [f32]) {
    let mean = v.iter().sum::<f32>() / v.len().max(1) as f32;
    v.iter_mut().for_each(|x| *x -= mean);
    let norm = v.iter().map(|x| x * x).sum::<f32>().sqrt();
    if norm > 0.0 {
        v.iter_mut().for_each(|x| *x /= norm);
    }
}

/// For each query (rows of `queries`, `dim` wide), the index of the reference with the largest
/// inner product (exact search).
pub fn top1(refs: &[f32], queries: &[f32], dim: usize) -> Vec<usize> {
    assert!(
        dim > 0 && refs.len().is_multiple_of(dim) && queries.len().is_multiple_of(dim),
        "descriptor sizes do not match dim {dim}"
    );
    queries
        .par_chunks(dim)
        .map(|q| {
            let mut best = (f32::NEG_INFINITY, 0usize);
            for (i, r) in refs.chunks_exact(dim).enumerate() {
                let s: f32 = q.iter().zip(r).map(|(a, b)| a * b).sum();
                if s > best.0 {
                    best = (s, i);
                }
            }
            best.1
        })
        .collect()
}

/// One row of results: accuracy (fraction) per condition and threshold.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct AccuracyRow {
    /// What produced the row (e.g. "raw pixels", "trained", "upper bound").
    pub name: String,
    /// `acc[c][k]`: fraction of condition `c`'s queries correct within `thresholds[k]`.
    pub acc: Vec<Vec<f64>>,
    /// `dist_m[c]`: the distance in metres from each of condition `c`'s queries to its top-1
    /// reference (for the upper bound: to its nearest reference), ascending. The raw data behind
    /// every threshold, so curves can be drawn at any resolution.
    #[serde(default)]
    pub dist_m: Vec<Vec<f64>>,
    /// The training step of the network behind the row (0 for baselines and untrained ones).
    #[serde(default)]
    pub step: u64,
}

impl AccuracyRow {
    /// Fraction of condition `c`'s queries whose top-1 reference lies within `t` metres.
    pub fn within(&self, c: usize, t: f64) -> f64 {
        let d = &self.dist_m[c];
        if d.is_empty() {
            return 0.0;
        }
        d.partition_point(|&x| x <= t) as f64 / d.len() as f64
    }
}

/// The paper-style table: rows of methods, column groups of query conditions.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct AccuracyTable {
    /// Distance thresholds, metres.
    pub thresholds: Vec<f64>,
    /// Condition names of the column groups.
    pub conditions: Vec<String>,
    /// Query counts per condition.
    pub counts: Vec<usize>,
    /// Whether each condition counts towards the mean (false for e.g. a same-condition control).
    pub in_mean: Vec<bool>,
    /// Result rows.
    pub rows: Vec<AccuracyRow>,
}

/// Positions and condition of queries, positions of references.
pub struct EvalSet<'a> {
    /// Reference positions (easting, northing).
    pub refs: &'a [[f64; 2]],
    /// Query positions.
    pub queries: &'a [[f64; 2]],
    /// Condition column of each query (index into the table's conditions).
    pub query_condition: &'a [usize],
    /// Condition names.
    pub conditions: Vec<String>,
    /// Thresholds, metres.
    pub thresholds: Vec<f64>,
}

fn dist(a: [f64; 2], b: [f64; 2]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt()
}

impl EvalSet<'_> {
    fn row(&self, name: &str, dist_of: impl Fn(usize) -> f64) -> AccuracyRow {
        let mut dist_m = vec![Vec::new(); self.conditions.len()];
        for (q, &c) in self.query_condition.iter().enumerate() {
            dist_m[c].push(dist_of(q));
        }
        dist_m.iter_mut().for_each(|d| d.sort_by(f64::total_cmp));
        let mut row = AccuracyRow { name: name.to_string(), acc: vec![], dist_m, step: 0 };
        row.acc =
            (0..self.conditions.len()).map(|c| self.thresholds.iter().map(|&t| row.within(c, t)).collect()).collect();
        row
    }

    /// The row for a retrieval result (`top1[q]` = reference index retrieved for query q).
    pub fn retrieval_row(&self, name: &str, top1: &[usize]) -> AccuracyRow {
        self.row(name, |q| dist(self.queries[q], self.refs[top1[q]]))
    }

    /// The ground-truth upper bound: some reference lies within the threshold.
    pub fn upper_bound_row(&self) -> AccuracyRow {
        let nearest: Vec<f64> = self
            .queries
            .par_iter()
            .map(|&q| self.refs.iter().map(|&r| dist(q, r)).fold(f64::INFINITY, f64::min))
            .collect();
        self.row("upper bound", |q| nearest[q])
    }

    /// An empty table with this set's columns.
    pub fn table(&self) -> AccuracyTable {
        let mut counts = vec![0; self.conditions.len()];
        self.query_condition.iter().for_each(|&c| counts[c] += 1);
        let in_mean = vec![true; self.conditions.len()];
        AccuracyTable {
            thresholds: self.thresholds.clone(),
            conditions: self.conditions.clone(),
            counts,
            in_mean,
            rows: vec![],
        }
    }
}

impl AccuracyTable {
    /// The conditions that count towards the mean: those with queries, controls left out.
    pub fn mean_conditions(&self) -> Vec<usize> {
        (0..self.conditions.len()).filter(|&c| self.counts[c] > 0 && self.in_mean[c]).collect()
    }

    /// Mean accuracy over conditions with queries, per threshold.
    pub fn mean(&self, row: &AccuracyRow) -> Vec<f64> {
        let used = self.mean_conditions();
        (0..self.thresholds.len())
            .map(|k| used.iter().map(|&c| row.acc[c][k]).sum::<f64>() / used.len().max(1) as f64)
            .collect()
    }

    /// Mean over conditions of the fraction within `t` metres, at any `t` (for curves).
    pub fn mean_within(&self, row: &AccuracyRow, t: f64) -> f64 {
        let used = self.mean_conditions();
        used.iter().map(|&c| row.within(c, t)).sum::<f64>() / used.len().max(1) as f64
    }

    /// Where to sample accuracy-versus-distance curves: 51 points from 0 to 5/3 of the largest
    /// threshold, so the default 5/10/15 m gives every 0.5 m up to 25 m.
    pub fn curve_thresholds(&self) -> Vec<f64> {
        let top = self.thresholds.iter().copied().fold(0.0, f64::max) * 5.0 / 3.0;
        (0..=50).map(|i| top * i as f64 / 50.0).collect()
    }
}

impl std::fmt::Display for AccuracyTable {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let th: Vec<String> = self.thresholds.iter().map(|t| format!("{t}m")).collect();
        let cols: Vec<usize> = (0..self.conditions.len()).filter(|&c| self.counts[c] > 0).collect();
        let nw = self.rows.iter().map(|r| r.name.chars().count() + 1).max().unwrap_or(0).max(22);
        write!(f, "{:<nw$}", "% top-1 within")?;
        for &c in &cols {
            write!(f, "| {:^w$} ", format!("{} (n={})", self.conditions[c], self.counts[c]), w = 6 * th.len())?;
        }
        writeln!(f, "| {:^w$}", "mean (cross)", w = 6 * th.len())?;
        write!(f, "{:<nw$}", "")?;
        for _ in 0..=cols.len() {
            write!(f, "| ")?;
            for t in &th {
                write!(f, "{t:>5} ")?;
            }
        }
        writeln!(f)?;
        for row in &self.rows {
            write!(f, "{:<nw$}", row.name)?;
            for &c in &cols {
                write!(f, "| ")?;
                for k in 0..th.len() {
                    write!(f, "{:>5.1} ", 100.0 * row.acc[c][k])?;
                }
            }
            write!(f, "| ")?;
            for m in self.mean(row) {
                write!(f, "{:>5.1} ", 100.0 * m)?;
            }
            writeln!(f)?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn top1_finds_the_best_inner_product() {
        let refs = [1.0, 0.0, 0.0, 1.0, -1.0, 0.0];
        let queries = [0.1, 0.9, -0.9, 0.1];
        assert_eq!(top1(&refs, &queries, 2), vec![1, 2]);
    }

    #[test]
    fn accuracy_counts_per_condition_and_threshold() {
        let refs = [[0.0, 0.0], [100.0, 0.0]];
        let queries = [[3.0, 0.0], [12.0, 0.0], [96.0, 0.0]];
        let set = EvalSet {
            refs: &refs,
            queries: &queries,
            query_condition: &[0, 0, 1],
            conditions: vec!["a".into(), "b".into()],
            thresholds: vec![5.0, 15.0],
        };
        let row = set.retrieval_row("x", &[0, 0, 0]);
        assert_eq!(row.acc, vec![vec![0.5, 1.0], vec![0.0, 0.0]]);
        assert_eq!(row.dist_m, vec![vec![3.0, 12.0], vec![96.0]]);
        assert_eq!(
            (row.within(0, 2.9), row.within(0, 3.0), row.within(0, 11.0), row.within(1, 96.0)),
            (0.0, 0.5, 0.5, 1.0)
        );
        let ub = set.upper_bound_row();
        assert_eq!(ub.acc, vec![vec![0.5, 1.0], vec![1.0, 1.0]]);
        let mut table = set.table();
        table.rows.push(row);
        assert_eq!(table.mean(&table.rows[0]), vec![0.25, 0.5]);
        assert_eq!(table.mean_within(&table.rows[0], 100.0), 1.0);
        let ts = table.curve_thresholds();
        assert_eq!((ts.len(), ts[0], ts[1], ts[50]), (51, 0.0, 0.5, 25.0));
        assert!(table.to_string().contains("a (n=2)"));
    }

    #[test]
    fn raw_descriptor_is_unit_and_exposure_invariant() {
        let mut img = RgbImage::new(64, 48);
        for (i, p) in img.pixels.iter_mut().enumerate() {
            *p = (i % 200) as u8;
        }
        let mut brighter = img.clone();
        brighter.pixels.iter_mut().for_each(|p| *p = p.saturating_add(20));
        let (a, b) = (raw_pixel_descriptor(&img), raw_pixel_descriptor(&brighter));
        let dot: f32 = a.iter().zip(&b).map(|(x, y)| x * y).sum();
        assert!((a.iter().map(|x| x * x).sum::<f32>() - 1.0).abs() < 1e-4);
        assert!(dot > 0.99, "{dot}");
    }
}
