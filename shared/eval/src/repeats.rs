//! Repeated runs: recipes each trained R times per world with different training seeds, every
//! figure as mean ± sd over the runs, and a difference between recipes called a difference only
//! when it exceeds the spread. One run's figure is an anecdote: two runs of one recipe can
//! differ by more than most recipe changes do.

use crate::worlds::{Bar, Worlds, MEAN};
use crate::AccuracyTable;

/// Mean and sample standard deviation of a figure over runs, percent.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct Spread {
    /// Mean, percent.
    pub mean: f64,
    /// Sample standard deviation (n − 1, or pooled within groups), percent; 0 with no repeats.
    pub sd: f64,
    /// Runs.
    pub n: usize,
    /// Degrees of freedom behind `sd`: 0 when no group had two runs, so there is no spread to
    /// judge a difference by (one run on each of two worlds is two runs, not a spread).
    pub dof: usize,
}

impl Spread {
    /// Of fractions `xs` (reported in percent).
    pub fn of(xs: &[f64]) -> Self {
        Self::pooled(&[xs])
    }

    /// Over several groups (worlds): the mean of the group means, and the pooled within-group
    /// standard deviation (each group's deviations from its own mean), so that differences
    /// between worlds do not count as run-to-run noise.
    pub fn pooled(groups: &[&[f64]]) -> Self {
        let groups: Vec<&[f64]> = groups.iter().copied().filter(|g| !g.is_empty()).collect();
        let means: Vec<f64> = groups.iter().map(|g| g.iter().sum::<f64>() / g.len() as f64).collect();
        let n: usize = groups.iter().map(|g| g.len()).sum();
        let dof = n.saturating_sub(groups.len());
        let ss: f64 = groups.iter().zip(&means).map(|(g, m)| g.iter().map(|x| (x - m).powi(2)).sum::<f64>()).sum();
        Self {
            mean: 100.0 * means.iter().sum::<f64>() / means.len().max(1) as f64,
            sd: if dof == 0 { 0.0 } else { 100.0 * (ss / dof as f64).sqrt() },
            n,
            dof,
        }
    }
}

impl std::fmt::Display for Spread {
    /// `mean ± sd`; without repeats there is no spread, and the figure shows alone (in the
    /// same width).
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self.dof {
            0 => write!(f, "{:5.1}       ", self.mean),
            _ => write!(f, "{:5.1} ± {:4.1}", self.mean, self.sd),
        }
    }
}

/// "1 run", "3 runs".
fn runs(n: usize) -> String {
    if n == 1 {
        "1 run".into()
    } else {
        format!("{n} runs")
    }
}

/// One recipe's runs on one world: `runs.acc[row][column][run]`.
#[derive(Clone, Debug, serde::Serialize)]
pub struct Group {
    /// The recipe (a spec's name).
    pub recipe: String,
    /// The world.
    pub world: String,
    /// Training seed of each run, in the order of `runs`' last index.
    pub seeds: Vec<u64>,
    /// The runs' tables combined (each run in the place of a world).
    pub runs: Worlds,
}

impl Group {
    /// Row `r`, column `c` over the runs.
    pub fn spread(&self, r: usize, c: usize) -> Spread {
        Spread::of(&self.runs.acc[r][c])
    }

    /// Row `r`'s cross-condition mean of each run (fractions).
    pub fn cross(&self, r: usize) -> &[f64] {
        &self.runs.acc[r][self.runs.columns.len() - 1]
    }

    /// The trained network's cross-condition mean of each run (fractions); None without a
    /// trained row.
    pub fn trained_cross(&self) -> Option<&[f64]> {
        let (t, _, _) = self.runs.bar_rows()?;
        Some(self.cross(t))
    }
}

/// A recipe against the first (the reference) on one world, or over all worlds.
#[derive(Clone, Debug, serde::Serialize)]
pub struct Comparison {
    /// The recipe compared.
    pub recipe: String,
    /// The reference recipe.
    pub against: String,
    /// A world, or "all worlds".
    pub world: String,
    /// Trained cross means: the recipe's, the reference's.
    pub spreads: [Spread; 2],
}

impl Comparison {
    /// Points the recipe stands above the reference.
    pub fn delta(&self) -> f64 {
        self.spreads[0].mean - self.spreads[1].mean
    }

    /// The difference exceeds the sum of the two standard deviations, and both sides had
    /// repeats: only then is it called a difference.
    pub fn beyond_spread(&self) -> bool {
        self.spreads.iter().all(|s| s.dof >= 1) && self.delta().abs() > self.spreads[0].sd + self.spreads[1].sd
    }
}

impl std::fmt::Display for Comparison {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let [a, b] = self.spreads;
        let word = if a.dof == 0 || b.dof == 0 {
            "no spread to judge it by (no repeats)"
        } else if self.beyond_spread() {
            "a difference: beyond the sum of the sds"
        } else {
            "within the spread: not a difference"
        };
        write!(
            f,
            "{} - {} on {}: {:+.1} points ({} vs {}, {}+{} runs): {word}",
            self.recipe,
            self.against,
            self.world,
            self.delta(),
            a,
            b,
            a.n,
            b.n
        )
    }
}

/// The demo's bar for one recipe on one world, on the means over runs, and how many runs met it
/// on their own.
#[derive(Clone, Debug, serde::Serialize)]
pub struct RepeatedBar {
    /// The recipe.
    pub recipe: String,
    /// The bar on the runs' mean table.
    pub on_means: Bar,
    /// Runs that met the bar themselves.
    pub runs_met: usize,
    /// Runs.
    pub runs: usize,
}

/// Every recipe's runs on every world.
#[derive(Clone, Debug, serde::Serialize)]
pub struct Ablation {
    /// The threshold, metres.
    pub at: f64,
    /// Recipes in input order (the first is the reference of the comparisons).
    pub recipes: Vec<String>,
    /// Worlds in input order.
    pub worlds: Vec<String>,
    /// One group per recipe and world that has runs, recipe-major.
    pub groups: Vec<Group>,
}

/// One run's evaluation: recipe, world, training seed and its table.
pub type Run = (String, String, u64, AccuracyTable);

impl Ablation {
    /// Groups `runs` by recipe and world (first-seen order) at threshold `at`.
    pub fn new(runs: &[Run], at: f64) -> Result<Self, String> {
        let mut recipes: Vec<String> = Vec::new();
        let mut worlds: Vec<String> = Vec::new();
        for (r, w, _, _) in runs {
            if !recipes.contains(r) {
                recipes.push(r.clone());
            }
            if !worlds.contains(w) {
                worlds.push(w.clone());
            }
        }
        let mut groups = Vec::new();
        for recipe in &recipes {
            for world in &worlds {
                let mine: Vec<&Run> = runs.iter().filter(|(r, w, _, _)| r == recipe && w == world).collect();
                if mine.is_empty() {
                    continue;
                }
                let tables: Vec<(String, AccuracyTable)> =
                    mine.iter().map(|(_, _, s, t)| (format!("seed {s}"), t.clone())).collect();
                let combined = Worlds::combine(&tables, at).map_err(|e| format!("{recipe} on world {world}: {e}"))?;
                groups.push(Group {
                    recipe: recipe.clone(),
                    world: world.clone(),
                    seeds: mine.iter().map(|(_, _, s, _)| *s).collect(),
                    runs: combined,
                });
            }
        }
        Ok(Self { at, recipes, worlds, groups })
    }

    /// The group of `recipe` on `world`.
    pub fn group(&self, recipe: &str, world: &str) -> Option<&Group> {
        self.groups.iter().find(|g| g.recipe == recipe && g.world == world)
    }

    /// A recipe's trained cross mean over every world it ran on (pooled sd).
    pub fn over_worlds(&self, recipe: &str) -> Option<Spread> {
        let per: Vec<&[f64]> =
            self.groups.iter().filter(|g| g.recipe == recipe).filter_map(|g| g.trained_cross()).collect();
        (!per.is_empty()).then(|| Spread::pooled(&per))
    }

    /// Every other recipe against the first, on each world both ran on and over all worlds
    /// (only when both ran on the same worlds).
    pub fn comparisons(&self) -> Vec<Comparison> {
        let Some(reference) = self.recipes.first() else { return vec![] };
        let mut out = Vec::new();
        for recipe in &self.recipes[1..] {
            let mut shared = Vec::new();
            for world in &self.worlds {
                let pair = (self.group(recipe, world), self.group(reference, world));
                if let (Some(a), Some(b)) = pair {
                    if let (Some(x), Some(y)) = (a.trained_cross(), b.trained_cross()) {
                        shared.push(world.clone());
                        out.push(Comparison {
                            recipe: recipe.clone(),
                            against: reference.clone(),
                            world: world.clone(),
                            spreads: [Spread::of(x), Spread::of(y)],
                        });
                    }
                }
            }
            let on = |r: &str| self.groups.iter().filter(|g| g.recipe == r).count();
            if shared.len() > 1 && shared.len() == on(recipe) && shared.len() == on(reference) {
                if let (Some(a), Some(b)) = (self.over_worlds(recipe), self.over_worlds(reference)) {
                    out.push(Comparison {
                        recipe: recipe.clone(),
                        against: reference.clone(),
                        world: "all worlds".into(),
                        spreads: [a, b],
                    });
                }
            }
        }
        out
    }

    /// The bar for every group with trained, untrained and raw-pixel rows.
    pub fn bars(&self, margin_points: f64) -> Vec<RepeatedBar> {
        let mut out = Vec::new();
        for g in &self.groups {
            let Some(per_run) = g.runs.bar(margin_points) else { continue };
            // The mean table as one "world": every row and column averaged over the runs.
            let mean = |v: &Vec<f64>| vec![v.iter().sum::<f64>() / v.len().max(1) as f64];
            let means = Worlds {
                worlds: vec![g.world.clone()],
                at: self.at,
                rows: g.runs.rows.clone(),
                columns: g.runs.columns.clone(),
                acc: g.runs.acc.iter().map(|row| row.iter().map(mean).collect()).collect(),
            };
            let Some(mut on_means) = means.bar(margin_points) else { continue };
            out.push(RepeatedBar {
                recipe: g.recipe.clone(),
                on_means: on_means.remove(0),
                runs_met: per_run.iter().filter(|b| b.met()).count(),
                runs: per_run.len(),
            });
        }
        out
    }
}

impl std::fmt::Display for Ablation {
    /// Per world: the baselines (of the first recipe's runs), then each recipe's trained row,
    /// every cell mean ± sd over its runs; then each recipe over all worlds.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        writeln!(f, "% top-1 within {} m, mean ± sd over runs (training seeds)", self.at)?;
        for world in &self.worlds {
            let groups: Vec<&Group> = self.groups.iter().filter(|g| &g.world == world).collect();
            let Some(first) = groups.first() else { continue };
            let columns = &first.runs.columns;
            let mut lines: Vec<(String, Vec<String>)> = Vec::new();
            let cells = |g: &Group, r: usize| -> Vec<String> {
                columns
                    .iter()
                    .map(|c| match g.runs.columns.iter().position(|x| x == c) {
                        Some(k) => g.spread(r, k).to_string(),
                        None => "-".into(),
                    })
                    .collect()
            };
            let trained = |g: &Group| g.runs.bar_rows().map(|(t, _, _)| t);
            for (r, name) in first.runs.rows.iter().enumerate() {
                if Some(r) != trained(first) && name != "upper bound" {
                    lines.push((format!("{name} ({})", runs(first.seeds.len())), cells(first, r)));
                }
            }
            for g in &groups {
                if let Some(t) = trained(g) {
                    lines.push((format!("{}: {} ({})", g.recipe, g.runs.rows[t], runs(g.seeds.len())), cells(g, t)));
                }
            }
            let w = lines.iter().map(|l| l.0.chars().count()).max().unwrap_or(0);
            writeln!(f, "\nworld {world}")?;
            write!(f, "{:<w$}", "")?;
            for c in columns {
                write!(f, " | {c:^13}")?;
            }
            writeln!(f)?;
            for (name, cells) in lines {
                write!(f, "{name:<w$}")?;
                for c in cells {
                    write!(f, " | {c:^13}")?;
                }
                writeln!(f)?;
            }
            // Each run's figure beside the mean: a spread of three can hide one run far off.
            let mut per_run: Vec<(String, &Group, usize)> = Vec::new();
            if let Some((_, u, _)) = first.runs.bar_rows() {
                per_run.push((first.runs.rows[u].clone(), first, u));
            }
            for g in &groups {
                if let Some(t) = trained(g) {
                    per_run.push((g.recipe.clone(), g, t));
                }
            }
            if per_run.iter().any(|(_, g, _)| g.seeds.len() > 1) {
                writeln!(f, "{MEAN} of each run, by training seed:")?;
                for (name, g, r) in per_run {
                    let each: Vec<String> =
                        g.seeds.iter().zip(g.cross(r)).map(|(s, x)| format!("seed {s} {:.1}", 100.0 * x)).collect();
                    writeln!(f, "  {name:<w$} {}", each.join(" · "))?;
                }
            }
        }
        if self.worlds.len() > 1 {
            writeln!(f, "\ntrained {MEAN} over worlds (mean of the world means ± pooled within-world sd):")?;
            for recipe in &self.recipes {
                if let Some(s) = self.over_worlds(recipe) {
                    writeln!(f, "  {recipe:<24} {s}  ({})", runs(s.n))?;
                }
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A table of raw pixels, untrained and trained rows; `acc` per row: [same, night, rain].
    fn table(trained: &str, acc: [[f64; 3]; 3]) -> AccuracyTable {
        crate::worlds::tests::table(&[("raw pixels", acc[0]), ("untrained small", acc[1]), (trained, acc[2])])
    }

    #[test]
    fn spreads_are_sample_sds_and_pooling_leaves_out_the_differences_between_worlds() {
        let s = Spread::of(&[0.5, 0.6, 0.7]);
        assert!((s.mean - 60.0).abs() < 1e-9 && (s.sd - 10.0).abs() < 1e-9 && s.n == 3, "{s:?}");
        assert_eq!(Spread::of(&[0.4]), Spread { mean: 40.0, sd: 0.0, n: 1, dof: 0 });
        // Two worlds 40 points apart, each with the same ±10 spread: the pooled sd is 10, not 25.
        let p = Spread::pooled(&[&[0.5, 0.6, 0.7], &[0.1, 0.2, 0.3]]);
        assert!((p.mean - 40.0).abs() < 1e-9 && (p.sd - 10.0).abs() < 1e-9 && p.n == 6, "{p:?}");
        assert_eq!(s.to_string(), " 60.0 ± 10.0");
        assert_eq!(Spread::of(&[0.4]).to_string(), " 40.0       ", "one run: no spread shown");
        // One run on each of two worlds: two runs, but no spread.
        let single = Spread::pooled(&[&[0.4], &[0.6]]);
        assert_eq!((single.n, single.dof, single.to_string()), (2, 0, " 50.0       ".to_string()));
    }

    #[test]
    fn one_run_a_world_is_no_spread_to_call_a_difference_by() {
        let base = [0.2, 0.1, 0.3];
        let mut runs = Vec::new();
        // "a" with one run on each world, "b" with repeats: 20 points apart, yet not a difference.
        for (w, x) in [("2", 0.4), ("5", 0.6)] {
            runs.push(("a".to_string(), w.to_string(), 1, table("trained a", [base, base, [0.9, x, x]])));
        }
        for (w, s, x) in [("2", 1, 0.6), ("2", 2, 0.62), ("5", 1, 0.8), ("5", 2, 0.82)] {
            runs.push(("b".to_string(), w.to_string(), s, table("trained b", [base, base, [0.9, x, x]])));
        }
        let c = Ablation::new(&runs, 10.0).unwrap().comparisons();
        let all = c.iter().find(|c| c.world == "all worlds").unwrap();
        assert!(all.delta() > 15.0 && !all.beyond_spread(), "{all}");
        assert!(all.to_string().contains("no spread to judge it by"), "{all}");
    }

    #[test]
    fn a_difference_inside_the_spread_is_not_called_one_and_the_bar_counts_runs() {
        let base = [0.2, 0.1, 0.3];
        let untrained = [0.2, 0.1, 0.2];
        let mut runs = Vec::new();
        // Recipe "a": cross means 0.40, 0.50, 0.60 on world 2; "b": 0.45, 0.55, 0.65 (+5, sd 10
        // each: within the spread); on world 5 "b" is 29.7 points ahead with sds of 5: beyond it.
        for (s, x) in [(1, 0.4), (2, 0.5), (3, 0.6)] {
            runs.push(("a".to_string(), "2".to_string(), s, table("trained a", [base, untrained, [0.9, x, x]])));
        }
        for (s, x) in [(1, 0.45), (2, 0.55), (3, 0.65)] {
            runs.push(("b".to_string(), "2".to_string(), s, table("trained b", [base, untrained, [0.9, x, x]])));
        }
        for (s, x) in [(1, 0.2), (2, 0.26), (3, 0.3)] {
            runs.push(("a".to_string(), "5".to_string(), s, table("trained a", [base, untrained, [0.9, x, x]])));
        }
        for (s, x) in [(1, 0.5), (2, 0.55), (3, 0.6)] {
            runs.push(("b".to_string(), "5".to_string(), s, table("trained b", [base, untrained, [0.9, x, x]])));
        }
        let a = Ablation::new(&runs, 10.0).unwrap();
        assert_eq!((a.recipes.len(), a.worlds.len(), a.groups.len()), (2, 2, 4));
        let c = a.comparisons();
        assert_eq!(c.len(), 3, "per world and over both: {c:?}");
        assert!((c[0].delta() - 5.0).abs() < 1e-9 && !c[0].beyond_spread(), "{}", c[0]);
        assert!(c[0].to_string().contains("within the spread"), "{}", c[0]);
        assert!((c[1].delta() - (55.0 - 76.0 / 3.0)).abs() < 1e-9 && c[1].beyond_spread(), "{}", c[1]);
        assert_eq!(c[2].world, "all worlds");
        // Over worlds: a = (50 + 25.3) / 2 against b = (55 + 55) / 2, sds pooled within worlds.
        assert!((c[2].delta() - (55.0 - (50.0 + 76.0 / 3.0) / 2.0)).abs() < 1e-9, "{}", c[2]);
        let pooled = Spread::pooled(&[&[0.4, 0.5, 0.6], &[0.2, 0.26, 0.3]]);
        assert!((c[2].spreads[1].sd - pooled.sd).abs() < 1e-9, "{:?}", c[2].spreads);
        // The bar needs 5 points over untrained (15) and raw pixels (20): on world 2 every run
        // of "a" and its mean meet it.
        let bars = a.bars(5.0);
        assert_eq!(bars.len(), 4);
        assert!(bars[0].on_means.met() && bars[0].runs_met == 3, "{:?}", bars[0]);
        // "a" on world 5: the run at 20 misses 25, those at 26 and 30 and the mean 25.3 meet it.
        let a5 = bars.iter().find(|b| b.recipe == "a" && b.on_means.world == "5").unwrap();
        assert_eq!((a5.runs_met, a5.runs), (2, 3), "{a5:?}");
        assert!(a5.on_means.mean_met);
        let text = a.to_string();
        assert!(text.contains("world 5") && text.contains("b: trained b (3 runs)"), "{text}");
        assert!(text.contains(" 55.0 ±  5.0"), "{text}");
        assert!(text.contains("raw pixels (3 runs)") && !text.contains("a: raw"), "{text}");
        // Each run's cross mean by its seed, under the world's table.
        assert!(text.contains("seed 1 20.0 · seed 2 26.0 · seed 3 30.0"), "{text}");
        assert!(text.contains("seed 1 15.0 · seed 2 15.0 · seed 3 15.0"), "the untrained row's: {text}");
    }

    #[test]
    fn one_run_has_no_spread_to_judge_by() {
        let t = |x: f64| table("trained", [[0.1; 3], [0.1; 3], [0.9, x, x]]);
        let runs = vec![("a".into(), "1".into(), 1, t(0.3)), ("b".into(), "1".into(), 1, t(0.9))];
        let c = Ablation::new(&runs, 10.0).unwrap().comparisons();
        assert_eq!(c.len(), 1);
        assert!(!c[0].beyond_spread() && c[0].to_string().contains("no repeats"), "{}", c[0]);
        assert!(Ablation::new(&runs, 15.0).unwrap_err().contains("a on world 1"));
    }
}
