//! One recipe's evaluations on several worlds (seeds) side by side: per row and condition the
//! mean and the range over worlds at one threshold, and the demo's bar checked on each world.
//! A recipe is judged on worlds it was not tuned on; one world's table can flatter it.

use crate::AccuracyTable;

/// Accuracy of each row, condition and world at one threshold.
#[derive(Clone, Debug, serde::Serialize)]
pub struct Worlds {
    /// Labels of the worlds, in input order.
    pub worlds: Vec<String>,
    /// The threshold, metres.
    pub at: f64,
    /// Row names found in every world, in the first world's order.
    pub rows: Vec<String>,
    /// Condition columns found in every world (the same-condition control included), then
    /// "mean (cross)".
    pub columns: Vec<String>,
    /// `acc[row][column][world]`, fractions.
    pub acc: Vec<Vec<Vec<f64>>>,
}

/// The column name of the cross-condition mean.
pub const MEAN: &str = "mean (cross)";

/// The demo's bar on one world: the trained network's cross-condition mean at least `margin`
/// points above raw pixels and above the untrained network, and no condition below the
/// untrained network.
#[derive(Clone, Debug, serde::Serialize)]
pub struct Bar {
    /// The world.
    pub world: String,
    /// Cross-condition means, percent: trained, untrained, raw pixels.
    pub means: [f64; 3],
    /// The mean part holds.
    pub mean_met: bool,
    /// Conditions where the trained network ends below the untrained one: (name, trained, untrained).
    pub below_untrained: Vec<(String, f64, f64)>,
}

impl Bar {
    /// Both parts hold.
    pub fn met(&self) -> bool {
        self.mean_met && self.below_untrained.is_empty()
    }
}

impl std::fmt::Display for Bar {
    /// `met` or `MISSED`, the three means, the margin over the better baseline, and the
    /// conditions below the untrained network.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let [t, u, r] = self.means;
        write!(
            f,
            "{} (trained cross mean {t:.1} vs untrained {u:.1} and raw pixels {r:.1}: {:+.1} points",
            if self.met() { "met" } else { "MISSED" },
            t - u.max(r)
        )?;
        let below: Vec<String> = self.below_untrained.iter().map(|(c, t, u)| format!("{c} {t:.1} < {u:.1}")).collect();
        match below.is_empty() {
            true => write!(f, "; no condition below untrained)"),
            false => write!(f, "; below untrained: {})", below.join(", ")),
        }
    }
}

impl Worlds {
    /// Combines `tables` (label, table) at threshold `at`. Rows and conditions missing from a
    /// world are left out (the caller can compare the names with its inputs).
    pub fn combine(tables: &[(String, AccuracyTable)], at: f64) -> Result<Self, String> {
        let (_, first) = tables.first().ok_or("no tables to combine")?;
        let k_of = |t: &AccuracyTable| t.thresholds.iter().position(|&x| (x - at).abs() < 1e-9);
        for (name, t) in tables {
            k_of(t).ok_or_else(|| format!("{name} has no {at} m column (thresholds {:?})", t.thresholds))?;
        }
        let rows: Vec<String> = first
            .rows
            .iter()
            .map(|r| r.name.clone())
            .filter(|n| tables.iter().all(|(_, t)| t.rows.iter().any(|r| &r.name == n)))
            .collect();
        let conditions: Vec<String> = (0..first.conditions.len())
            .filter(|&c| first.counts[c] > 0)
            .map(|c| first.conditions[c].clone())
            .filter(|n| {
                tables.iter().all(|(_, t)| t.conditions.iter().position(|x| x == n).is_some_and(|c| t.counts[c] > 0))
            })
            .collect();
        let mut acc = Vec::new();
        for row in &rows {
            let mut per_column = Vec::new();
            for cond in &conditions {
                per_column.push(
                    tables
                        .iter()
                        .map(|(_, t)| {
                            let r = t.rows.iter().find(|r| &r.name == row).expect("filtered above");
                            let c = t.conditions.iter().position(|x| x == cond).expect("filtered above");
                            r.acc[c][k_of(t).expect("checked above")]
                        })
                        .collect(),
                );
            }
            per_column.push(
                tables
                    .iter()
                    .map(|(_, t)| {
                        t.mean(t.rows.iter().find(|r| &r.name == row).expect("filtered above"))
                            [k_of(t).expect("checked")]
                    })
                    .collect(),
            );
            acc.push(per_column);
        }
        let mut columns = conditions;
        columns.push(MEAN.to_string());
        Ok(Self { worlds: tables.iter().map(|t| t.0.clone()).collect(), at, rows, columns, acc })
    }

    /// The rows the bar compares: the last `trained*` row, the first `untrained*` row and raw
    /// pixels (None when one is missing).
    pub fn bar_rows(&self) -> Option<(usize, usize, usize)> {
        let first = |p: &str| self.rows.iter().position(|n| n.starts_with(p));
        Some((self.rows.iter().rposition(|n| n.starts_with("trained"))?, first("untrained")?, first("raw pixels")?))
    }

    /// The bar on every world, for the [`Worlds::bar_rows`]; None when one of them is missing.
    /// Same-condition controls (names starting with "same:") are not conditions of the bar.
    pub fn bar(&self, margin_points: f64) -> Option<Vec<Bar>> {
        let (t, u, r) = self.bar_rows()?;
        let m = self.columns.len() - 1;
        Some(
            self.worlds
                .iter()
                .enumerate()
                .map(|(w, world)| {
                    let means = [100.0 * self.acc[t][m][w], 100.0 * self.acc[u][m][w], 100.0 * self.acc[r][m][w]];
                    let below_untrained = (0..m)
                        .filter(|&c| !self.columns[c].starts_with("same:"))
                        .filter(|&c| self.acc[t][c][w] < self.acc[u][c][w])
                        .map(|c| (self.columns[c].clone(), 100.0 * self.acc[t][c][w], 100.0 * self.acc[u][c][w]))
                        .collect();
                    Bar {
                        world: world.clone(),
                        means,
                        mean_met: means[0] >= means[1].max(means[2]) + margin_points,
                        below_untrained,
                    }
                })
                .collect(),
        )
    }
}

impl std::fmt::Display for Worlds {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        writeln!(
            f,
            "% top-1 within {} m over {} worlds ({}): mean, and min-max over the worlds",
            self.at,
            self.worlds.len(),
            self.worlds.join(", ")
        )?;
        let w = self.rows.iter().map(|r| r.len()).max().unwrap_or(0).max(12);
        write!(f, "{:<w$}", "")?;
        for c in &self.columns {
            write!(f, " | {c:^19}")?;
        }
        writeln!(f)?;
        for (i, row) in self.rows.iter().enumerate() {
            write!(f, "{row:<w$}")?;
            for v in &self.acc[i] {
                let mean = 100.0 * v.iter().sum::<f64>() / v.len().max(1) as f64;
                let lo = 100.0 * v.iter().copied().fold(f64::INFINITY, f64::min);
                let hi = 100.0 * v.iter().copied().fold(f64::NEG_INFINITY, f64::max);
                write!(f, " | {mean:5.1} ({lo:5.1}-{hi:5.1})")?;
            }
            writeln!(f)?;
        }
        Ok(())
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::AccuracyRow;

    /// A table at 5 and 10 m (all 0 at 5 m) of conditions same:overcast, night, rain; `acc`
    /// per row: the 10 m accuracies.
    pub(crate) fn table(acc: &[(&str, [f64; 3])]) -> AccuracyTable {
        AccuracyTable {
            thresholds: vec![5.0, 10.0],
            conditions: vec!["same:overcast".into(), "night".into(), "rain".into()],
            counts: vec![10, 10, 10],
            in_mean: vec![false, true, true],
            rows: acc
                .iter()
                .map(|(name, a)| AccuracyRow {
                    name: name.to_string(),
                    acc: a.iter().map(|&x| vec![0.0, x]).collect(),
                    dist_m: vec![],
                    step: 0,
                    recall: vec![],
                })
                .collect(),
            recall_n: vec![],
            recall_m: 25.0,
        }
    }

    #[test]
    fn worlds_combine_by_name_and_the_bar_is_checked_per_world() {
        let a = table(&[
            ("raw pixels", [0.9, 0.1, 0.4]),
            ("untrained small", [0.9, 0.1, 0.6]),
            ("trained small", [0.9, 0.5, 0.5]),
        ]);
        let b = table(&[
            ("raw pixels", [0.9, 0.2, 0.4]),
            ("untrained small", [0.9, 0.1, 0.2]),
            ("trained small", [0.9, 0.6, 0.7]),
        ]);
        let w = Worlds::combine(&[("a".into(), a), ("b".into(), b)], 10.0).unwrap();
        assert_eq!(w.columns, vec!["same:overcast", "night", "rain", MEAN]);
        assert_eq!(w.acc[2][1], vec![0.5, 0.6]);
        assert!((w.acc[2][3][0] - 0.5).abs() < 1e-12, "the mean leaves out the same-condition control");
        let bar = w.bar(5.0).unwrap();
        // World a: trained mean 50 vs untrained 35 and raw 25, but rain 50 < untrained 60.
        assert!(bar[0].mean_met && !bar[0].met());
        assert_eq!(bar[0].below_untrained, vec![("rain".to_string(), 50.0, 60.0)]);
        assert_eq!(
            bar[0].to_string(),
            "MISSED (trained cross mean 50.0 vs untrained 35.0 and raw pixels 25.0: +15.0 points; below untrained: rain 50.0 < 60.0)"
        );
        // World b: 65 vs 15 and 30, every condition at or above untrained.
        assert!(bar[1].met());
        let text = w.to_string();
        assert!(text.contains("over 2 worlds (a, b)") && text.contains(" 55.0 ( 50.0- 60.0)"), "{text}");
    }

    #[test]
    fn a_missing_threshold_or_row_is_named() {
        let a = table(&[("raw pixels", [0.9, 0.1, 0.4])]);
        let e = Worlds::combine(&[("a".into(), a.clone())], 15.0).unwrap_err();
        assert!(e.contains("no 15 m column"), "{e}");
        let w = Worlds::combine(&[("a".into(), a)], 10.0).unwrap();
        assert!(w.bar(5.0).is_none(), "no trained or untrained row");
    }
}
