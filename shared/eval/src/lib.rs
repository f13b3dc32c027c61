//! Retrieval evaluation as in the paper's Table 2: for each query, is its top-1 reference within
//! d metres? Reported per query condition, with the mean over conditions and the ground-truth
//! upper bound (is any reference within d at all). Beside it the field's Recall@N: is any of
//! the top N references within a radius (25 m by default)?
//!
//! # Layout
//! - [`raw_pixel_descriptor`]: the no-learning baseline (downsampled, normalised pixels).
//! - [`topk`]: exact nearest-neighbour retrieval by inner product of unit descriptors.
//! - [`AccuracyTable`]: accuracy per condition and threshold, and Recall@N, printable as the
//!   paper's table.
//! - [`worlds`]: one recipe's tables on several worlds, with mean, range and the demo's bar.
//! - [`repeats`]: recipes trained several times per world: mean ± sd, and differences judged
//!   against the spread.

pub mod repeats;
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

/// The N of Recall@N reported beside top-1 accuracy (the field's usual 1, 5, 10, 20).
pub const RECALL_N: [usize; 4] = [1, 5, 10, 20];

/// The default radius of Recall@N, metres: a query counts when any of its top N references
/// lies this close (the field's 25 m).
pub const RECALL_M: f64 = 25.0;

/// For each query (rows of `queries`, `dim` wide), the indices of the `k` references with the
/// largest inner product, best first (exact search; ties go to the lower index).
pub fn topk(refs: &[f32], queries: &[f32], dim: usize, k: usize) -> Vec<Vec<usize>> {
    assert!(
        dim > 0 && refs.len().is_multiple_of(dim) && queries.len().is_multiple_of(dim),
        "descriptor sizes do not match dim {dim}"
    );
    let k = k.min(refs.len() / dim);
    queries
        .par_chunks(dim)
        .map(|q| {
            // The best k so far, best first: k is small (≤ 20), so an insertion beats a heap.
            let mut best: Vec<(f32, usize)> = Vec::with_capacity(k + 1);
            for (i, r) in refs.chunks_exact(dim).enumerate() {
                let s: f32 = q.iter().zip(r).map(|(a, b)| a * b).sum();
                if best.len() < k || s > best[best.len() - 1].0 {
                    let at = best.partition_point(|&(b, _)| b >= s);
                    best.insert(at, (s, i));
                    best.truncate(k);
                }
            }
            best.into_iter().map(|(_, i)| i).collect()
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
    /// `recall[c][i]`: fraction of condition `c`'s queries with one of their top
    /// `recall_n[i]` references within the table's `recall_m` (for the upper bound: with any
    /// reference that close). Empty in tables written before Recall@N.
    #[serde(default)]
    pub recall: Vec<Vec<f64>>,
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
    /// The N of the rows' Recall@N.
    #[serde(default)]
    pub recall_n: Vec<usize>,
    /// The radius of Recall@N, metres.
    #[serde(default)]
    pub recall_m: f64,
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
    /// Radius of Recall@N, metres ([`RECALL_M`] by default).
    pub recall_m: f64,
}

fn dist(a: [f64; 2], b: [f64; 2]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt()
}

impl EvalSet<'_> {
    /// A row from each query's top-1 distance and, per query, the rank of its first reference
    /// within the recall radius (None: none among those retrieved).
    fn row(
        &self,
        name: &str,
        dist_of: impl Fn(usize) -> f64,
        first_hit: impl Fn(usize) -> Option<usize>,
    ) -> AccuracyRow {
        let n = self.conditions.len();
        let mut dist_m = vec![Vec::new(); n];
        let mut hits = vec![vec![0usize; RECALL_N.len()]; n];
        let mut counts = vec![0usize; n];
        for (q, &c) in self.query_condition.iter().enumerate() {
            dist_m[c].push(dist_of(q));
            counts[c] += 1;
            if let Some(rank) = first_hit(q) {
                for (i, &top) in RECALL_N.iter().enumerate() {
                    hits[c][i] += usize::from(rank < top);
                }
            }
        }
        dist_m.iter_mut().for_each(|d| d.sort_by(f64::total_cmp));
        let recall = (0..n)
            .map(|c| hits[c].iter().map(|&h| if counts[c] > 0 { h as f64 / counts[c] as f64 } else { 0.0 }).collect())
            .collect();
        let mut row = AccuracyRow { name: name.to_string(), acc: vec![], dist_m, step: 0, recall };
        row.acc = (0..n).map(|c| self.thresholds.iter().map(|&t| row.within(c, t)).collect()).collect();
        row
    }

    /// The row for a retrieval result: `ranked[q]`, the references retrieved for query q, best
    /// first (at least [`RECALL_N`]'s largest N of them for a full Recall@N).
    pub fn retrieval_row(&self, name: &str, ranked: &[Vec<usize>]) -> AccuracyRow {
        self.row(
            name,
            |q| ranked[q].first().map_or(f64::INFINITY, |&r| dist(self.queries[q], self.refs[r])),
            |q| ranked[q].iter().position(|&r| dist(self.queries[q], self.refs[r]) <= self.recall_m),
        )
    }

    /// The ground-truth upper bound: some reference lies within the threshold (and, for
    /// Recall@N, within the recall radius).
    pub fn upper_bound_row(&self) -> AccuracyRow {
        let nearest: Vec<f64> = self
            .queries
            .par_iter()
            .map(|&q| self.refs.iter().map(|&r| dist(q, r)).fold(f64::INFINITY, f64::min))
            .collect();
        self.row("upper bound", |q| nearest[q], |q| (nearest[q] <= self.recall_m).then_some(0))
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
            recall_n: RECALL_N.to_vec(),
            recall_m: self.recall_m,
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

    /// Mean Recall@N over conditions with queries, per N (empty for a row without Recall@N).
    pub fn recall_mean(&self, row: &AccuracyRow) -> Vec<f64> {
        if row.recall.is_empty() {
            return vec![];
        }
        let used = self.mean_conditions();
        (0..self.recall_n.len())
            .map(|i| used.iter().map(|&c| row.recall[c][i]).sum::<f64>() / used.len().max(1) as f64)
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

impl AccuracyTable {
    /// One block of the printed table: `title`, sub-column labels, and per row the values
    /// (fractions) of a condition and of the mean; rows without values are left out.
    fn block(
        &self,
        f: &mut std::fmt::Formatter<'_>,
        title: &str,
        labels: &[String],
        values: impl Fn(&AccuracyRow, usize) -> Option<f64>,
        mean: impl Fn(&AccuracyRow) -> Vec<f64>,
    ) -> std::fmt::Result {
        let cols: Vec<usize> = (0..self.conditions.len()).filter(|&c| self.counts[c] > 0).collect();
        let nw = self.rows.iter().map(|r| r.name.chars().count() + 1).max().unwrap_or(0).max(22);
        let w = 6 * labels.len();
        write!(f, "{title:<nw$}")?;
        for &c in &cols {
            write!(f, "| {:^w$} ", format!("{} (n={})", self.conditions[c], self.counts[c]))?;
        }
        writeln!(f, "| {:^w$}", "mean (cross)")?;
        write!(f, "{:<nw$}", "")?;
        for _ in 0..=cols.len() {
            write!(f, "| ")?;
            for l in labels {
                write!(f, "{l:>5} ")?;
            }
        }
        writeln!(f)?;
        for row in &self.rows {
            let m = mean(row);
            if m.is_empty() {
                continue;
            }
            write!(f, "{:<nw$}", row.name)?;
            for &c in &cols {
                write!(f, "| ")?;
                for k in 0..labels.len() {
                    write!(f, "{:>5.1} ", 100.0 * values(row, c * labels.len() + k).unwrap_or(f64::NAN))?;
                }
            }
            write!(f, "| ")?;
            for v in m {
                write!(f, "{:>5.1} ", 100.0 * v)?;
            }
            writeln!(f)?;
        }
        Ok(())
    }
}

impl std::fmt::Display for AccuracyTable {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let th: Vec<String> = self.thresholds.iter().map(|t| format!("{t}m")).collect();
        let k = th.len();
        self.block(f, "% top-1 within", &th, |r, i| r.acc.get(i / k)?.get(i % k).copied(), |r| self.mean(r))?;
        if self.rows.iter().any(|r| !r.recall.is_empty()) && !self.recall_n.is_empty() {
            let ns: Vec<String> = self.recall_n.iter().map(|n| format!("R@{n}")).collect();
            let n = ns.len();
            writeln!(f)?;
            self.block(
                f,
                &format!("% Recall@N ({} m)", self.recall_m),
                &ns,
                |r, i| r.recall.get(i / n)?.get(i % n).copied(),
                |r| self.recall_mean(r),
            )?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn topk_ranks_by_inner_product_best_first() {
        let refs = [1.0, 0.0, 0.0, 1.0, -1.0, 0.0, 0.7, 0.7];
        let queries = [0.1, 0.9, -0.9, 0.1];
        assert_eq!(topk(&refs, &queries, 2, 1), vec![vec![1], vec![2]]);
        assert_eq!(topk(&refs, &queries, 2, 3), vec![vec![1, 3, 0], vec![2, 1, 3]]);
        assert_eq!(topk(&refs, &queries, 2, 9)[0].len(), 4, "k is capped at the references");
    }

    #[test]
    fn recall_at_n_equals_a_brute_force_count() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        let (nr, nq, dim) = (300, 120, 8);
        let refs: Vec<[f64; 2]> = (0..nr).map(|i| [i as f64 * 4.0, rng.random_range(-3.0..3.0)]).collect();
        let queries: Vec<[f64; 2]> = (0..nq).map(|_| [rng.random_range(-50.0..1250.0), 0.0]).collect();
        let cond: Vec<usize> = (0..nq).map(|q| q % 3).collect();
        let rd: Vec<f32> = (0..nr * dim).map(|_| rng.random_range(-1.0..1.0)).collect();
        // Queries near their place's descriptor, with noise: some right at 1, more by 20.
        let qd: Vec<f32> = (0..nq)
            .flat_map(|q| {
                let near = ((queries[q][0] / 4.0).round().clamp(0.0, nr as f64 - 1.0)) as usize;
                (0..dim).map(|k| rd[near * dim + k] + rng.random_range(-1.5..1.5)).collect::<Vec<f32>>()
            })
            .collect();
        let set = EvalSet {
            refs: &refs,
            queries: &queries,
            query_condition: &cond,
            conditions: vec!["a".into(), "b".into(), "c".into()],
            thresholds: vec![5.0],
            recall_m: 25.0,
        };
        let ranked = topk(&rd, &qd, dim, 20);
        let row = set.retrieval_row("x", &ranked);
        for c in 0..3 {
            for (i, &n) in RECALL_N.iter().enumerate() {
                // Brute force: sort every reference by score, take the top n, look for one within 25 m.
                let qs: Vec<usize> = (0..nq).filter(|&q| cond[q] == c).collect();
                let hit = qs
                    .iter()
                    .filter(|&&q| {
                        let mut order: Vec<(f32, usize)> =
                            (0..nr).map(|r| ((0..dim).map(|k| rd[r * dim + k] * qd[q * dim + k]).sum(), r)).collect();
                        order.sort_by(|a, b| b.0.total_cmp(&a.0).then(a.1.cmp(&b.1)));
                        order[..n].iter().any(|&(_, r)| dist(queries[q], refs[r]) <= 25.0)
                    })
                    .count();
                assert_eq!(row.recall[c][i], hit as f64 / qs.len() as f64, "condition {c}, R@{n}");
            }
            assert!(row.recall[c].windows(2).all(|w| w[0] <= w[1]), "recall grows with N");
        }
        let ub = set.upper_bound_row();
        assert!(row.recall[0][3] > row.recall[0][0] && ub.recall[0][0] >= row.recall[0][3]);
        let mut table = set.table();
        table.rows = vec![row, ub];
        assert!(table.to_string().contains("% Recall@N (25 m)") && table.to_string().contains("R@20"));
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
            recall_m: 25.0,
        };
        let row = set.retrieval_row("x", &[vec![0], vec![0], vec![0]]);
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
