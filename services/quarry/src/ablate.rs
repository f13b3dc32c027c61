//! `quarry ablate`: recipes (launch specs) each trained R times per synthetic world with
//! different training seeds, as `quarry demo` trains one, and the table of every figure as
//! mean ± sd over the runs, each recipe against the first, and the demo's bar per world.
//!
//! Every run keeps its directory (`<dir>/world-<w>/<recipe>/seed-<s>`: the launch's logs, the
//! eval tables) and a `run.json` written last: a second call with the same recipes reuses the
//! finished runs, so an interrupted ablation goes on where it stopped and `--report-only`
//! prints the table of what is done; `--seeds` trains chosen seeds alone, as the same recipe, so
//! that runs trained on two machines make one ablation. `--split val` reports the same runs on
//! each world's validation split instead, each checkpoint evaluated there once (`<run>/eval-val`).

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use quarry_eval::repeats::Ablation;

use crate::cli::{AblateArgs, EvalSplit};

/// A recipe: a spec, parsed once.
struct Recipe {
    /// The spec's file name.
    name: String,
    spec: PathBuf,
    launch: quarry_launcher::Launch,
    /// What a finished run records of it ([`identity`]): a changed recipe is not reused.
    identity: String,
}

/// One run of the plan.
struct Planned {
    /// Index into the recipes.
    recipe: usize,
    world: World,
    seed: u64,
    dir: PathBuf,
}

/// A world of the ablation.
#[derive(Clone, Copy, Debug, PartialEq)]
enum World {
    /// The synthetic world of this seed.
    Synthetic(u64),
    /// Nordland's real images.
    Nordland,
}

impl World {
    fn parse(s: &str) -> Result<Self> {
        match s.trim() {
            "nordland" => Ok(Self::Nordland),
            t => t
                .parse()
                .map(Self::Synthetic)
                .map_err(|_| anyhow::anyhow!("--worlds: `{t}` is neither a world's seed (a number) nor `nordland`")),
        }
    }
}

impl std::fmt::Display for World {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::Synthetic(s) => write!(f, "{s}"),
            Self::Nordland => write!(f, "nordland"),
        }
    }
}

/// What `run.json` records of a finished run.
#[derive(Debug, serde::Serialize, serde::Deserialize)]
struct Finished {
    /// What was trained: the spec's text and the budget (a changed recipe is not reused).
    recipe: String,
    wall_s: f64,
    steps: u64,
    tuples: u64,
}

/// The recipe's identity: the parsed spec (its defaults filled in, comments and layout left out)
/// and the settings that change what is trained.
fn identity(launch: &quarry_launcher::Launch, args: &AblateArgs) -> String {
    format!(
        "preset: {:?}\nminutes: {:?}\npca_images: {}\n---\n{:#?}",
        args.preset, args.minutes, args.pca_images, launch.spec
    )
}

/// The recipes of `--spec`, each parsed once; refuses two of one name.
fn recipes(args: &AblateArgs) -> Result<Vec<Recipe>> {
    let mut out: Vec<Recipe> = Vec::new();
    for spec in &args.specs {
        let name = spec
            .file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .with_context(|| format!("{}: not a spec file", spec.display()))?;
        if out.iter().any(|r| r.name == name) {
            bail!("two recipes are named `{name}` (the spec's file name): rename one");
        }
        let launch = quarry_launcher::Launch::from_file(spec, Some("ablate"))?;
        let identity = identity(&launch, args);
        out.push(Recipe { name, spec: spec.clone(), launch, identity });
    }
    Ok(out)
}

/// A recipe's training seeds: `--seeds`, or `--repeats` of them from the spec's own.
fn seeds(args: &AblateArgs, recipe: &Recipe) -> Vec<u64> {
    match args.seeds.is_empty() {
        true => (0..args.repeats as u64).map(|i| recipe.launch.spec.run.seed + i).collect(),
        false => args.seeds.clone(),
    }
}

/// The runs, recipe-major then world then seed.
fn plan(args: &AblateArgs, recipes: &[Recipe]) -> Result<Vec<Planned>> {
    anyhow::ensure!(args.repeats >= 1, "--repeats must be at least 1");
    anyhow::ensure!(!args.worlds.is_empty(), "--worlds names no world");
    if let Some(s) = args.seeds.iter().enumerate().find_map(|(i, s)| args.seeds[..i].contains(s).then_some(s)) {
        bail!("--seeds names seed {s} twice");
    }
    let worlds: Vec<World> = args.worlds.iter().map(|w| World::parse(w)).collect::<Result<_>>()?;
    let mut out = Vec::new();
    for (k, r) in recipes.iter().enumerate() {
        for &world in &worlds {
            for seed in seeds(args, r) {
                let dir = args.dir.join(format!("world-{world}")).join(&r.name).join(format!("seed-{seed}"));
                out.push(Planned { recipe: k, world, seed, dir });
            }
        }
    }
    Ok(out)
}

/// A finished run's record, if `dir` holds one; an error when it was trained with another recipe
/// (its results are not overwritten).
fn finished(p: &Planned, recipe: &Recipe) -> Result<Option<Finished>> {
    let path = p.dir.join("run.json");
    let Ok(text) = std::fs::read_to_string(&path) else { return Ok(None) };
    let f: Finished = serde_json::from_str(&text)
        .with_context(|| format!("{}: not a run record (remove it to run again)", path.display()))?;
    if f.recipe != recipe.identity {
        bail!(
            "{} holds a finished run of another recipe than {} now is (or another --preset / --minutes / --pca-images): \
             remove that directory, or give another --dir",
            p.dir.display(),
            recipe.spec.display()
        );
    }
    Ok(Some(f))
}

/// `quarry ablate`.
pub fn run(args: &AblateArgs) -> Result<()> {
    let recipes = recipes(args)?;
    let plan = plan(args, &recipes)?;
    let mut todo = Vec::new();
    let mut done: Vec<(usize, Finished)> = Vec::new();
    for (i, p) in plan.iter().enumerate() {
        match finished(p, &recipes[p.recipe])? {
            Some(f) => done.push((i, f)),
            None => todo.push(i),
        }
    }
    let budget = |r: &Recipe| match args.minutes.or(r.launch.spec.trainer.max_minutes) {
        Some(m) => format!("{} steps or {m} min, whichever comes first", r.launch.spec.run.steps),
        None => format!("{} steps", r.launch.spec.run.steps),
    };
    println!(
        "ablation: {} recipe(s) × {} world(s) × {} run(s) = {} runs, {} finished, {} to run \
         (each: training for {}, plus ~3 min of evaluation)",
        args.specs.len(),
        args.worlds.len(),
        recipes.first().map_or(0, |r| seeds(args, r).len()),
        plan.len(),
        done.len(),
        todo.len(),
        recipes.first().map(budget).unwrap_or_default()
    );
    if !args.report_only {
        let started = Instant::now();
        for (k, &i) in todo.iter().enumerate() {
            let p = &plan[i];
            let recipe = &recipes[p.recipe];
            let eta = match k {
                0 => String::new(),
                _ => format!(
                    ", ~{:.0} min left",
                    started.elapsed().as_secs_f64() / k as f64 * (todo.len() - k) as f64 / 60.0
                ),
            };
            println!(
                "\n=== ablate run {}/{}: recipe {}, world {}, training seed {} ({}){eta}",
                k + 1,
                todo.len(),
                recipe.name,
                p.world,
                p.seed,
                p.dir.display()
            );
            let store = store(args, p.world)?;
            // Tables of an earlier, unfinished try are not this run's.
            let _ = std::fs::remove_file(crate::split_dir(&p.dir, EvalSplit::Test).join("eval.json"));
            let _ = std::fs::remove_dir_all(crate::split_dir(&p.dir, EvalSplit::Val));
            std::fs::create_dir_all(&p.dir).with_context(|| format!("creating {}", p.dir.display()))?;
            let t = Instant::now();
            let trained = crate::train_and_evaluate(&crate::TrainEval {
                store: store.clone(),
                spec: recipe.spec.clone(),
                dir: p.dir.clone(),
                // Its own id: an ablation runs beside a demo or another ablation.
                run_id: format!("ablate-{}", std::process::id()),
                minutes: args.minutes,
                seed: Some(p.seed),
                pca_images: args.pca_images,
            })?;
            println!("{}", crate::demo_verdict(&trained.table, &store)?);
            // A run cut short by Ctrl-C or SIGTERM trained less than its recipe: not a finished run.
            if quarry_ipc::stop_flag().load(std::sync::atomic::Ordering::Relaxed) {
                bail!(
                    "stopped: run {} of {} ({}) was cut short and is not recorded; the same command runs it again",
                    k + 1,
                    todo.len(),
                    p.dir.display()
                );
            }
            let f = Finished {
                recipe: recipe.identity.clone(),
                wall_s: t.elapsed().as_secs_f64(),
                steps: trained.summary.steps,
                tuples: trained.summary.tuples,
            };
            quarry_store::writer::write_atomic(&p.dir.join("run.json"), serde_json::to_string_pretty(&f)?.as_bytes())?;
            done.push((i, f));
        }
    }
    report(args, &recipes, &plan, &mut done)
}

/// The store of `world` in the ablation's directory (built on first use, reused after).
fn store(args: &AblateArgs, world: World) -> Result<PathBuf> {
    let home = args.dir.join(format!("world-{world}"));
    match world {
        World::Synthetic(seed) => crate::synthetic_store(&home, args.preset, seed),
        World::Nordland => crate::nordland_store(&home, &args.nordland),
    }
}

/// A finished run's table on `--split`: the one written after training (test), or its
/// validation table, evaluated the first time it is asked for.
fn table_of(args: &AblateArgs, recipe: &Recipe, p: &Planned) -> Result<quarry_eval::AccuracyTable> {
    let dir = crate::split_dir(&p.dir, args.split);
    if args.split == EvalSplit::Test || dir.join("eval.json").is_file() {
        return crate::eval_cmd::read_table(&dir);
    }
    let checkpoints = crate::run_checkpoints(&p.dir);
    anyhow::ensure!(
        checkpoints.is_dir(),
        "{}: no checkpoints to evaluate on the validation split (remove the run's directory and run it again)",
        checkpoints.display()
    );
    println!("evaluating {} on its world's validation split into {}", p.dir.display(), dir.display());
    crate::evaluate_split(&store(args, p.world)?, &recipe.launch, p.seed, &p.dir, args.pca_images, args.split)
}

/// Prints (and writes to `<dir>/ablate.json`, `ablate-val.json` for `--split val`) the table,
/// the comparisons and the bars of the finished runs: one report for the synthetic worlds and
/// one for Nordland, each at its own threshold and margin (their tables have different columns).
fn report(args: &AblateArgs, recipes: &[Recipe], plan: &[Planned], done: &mut [(usize, Finished)]) -> Result<()> {
    done.sort_by_key(|(i, _)| *i);
    if done.is_empty() {
        println!("no run of this ablation has finished yet");
        return Ok(());
    }
    if args.split == EvalSplit::Val {
        println!("\non each world's validation split (Nordland: its validation stretch): figures to choose by");
    }
    let mut reports = Vec::new();
    for nordland in [false, true] {
        let mut runs = Vec::new();
        for (i, _) in done.iter().filter(|(i, _)| (plan[*i].world == World::Nordland) == nordland) {
            let p = &plan[*i];
            let recipe = &recipes[p.recipe];
            runs.push((recipe.name.clone(), p.world.to_string(), p.seed, table_of(args, recipe, p)?));
        }
        let Some((.., first)) = runs.first() else { continue };
        let (at, margin) = match nordland {
            // Nordland's tables hold the strict (same frame) and the lenient threshold: the smaller.
            true => {
                let strict = first.thresholds.iter().copied().reduce(f64::min);
                let at = args.at.or(strict).context("Nordland's eval table has no thresholds: run it again")?;
                (at, args.margin.unwrap_or(crate::NORDLAND_MARGIN))
            }
            false => (args.at.unwrap_or(crate::SYNTHETIC_AT_M), args.margin.unwrap_or(crate::SYNTHETIC_MARGIN)),
        };
        reports.push(section(&runs, at, margin)?);
    }
    let wall: f64 = done.iter().map(|(_, f)| f.wall_s).sum();
    println!(
        "cost: {} finished runs, {} of wall time in all ({:.1} min a run), steps a run {}",
        done.len(),
        if wall >= 5400.0 { format!("{:.1} h", wall / 3600.0) } else { format!("{:.1} min", wall / 60.0) },
        wall / 60.0 / done.len() as f64,
        steps_range(done)
    );
    let json = serde_json::json!({
        "split": format!("{:?}", args.split).to_lowercase(),
        "reports": reports,
        "runs": done.iter().map(|(i, f)| {
            let p = &plan[*i];
            serde_json::json!({
                "recipe": recipes[p.recipe].name, "world": p.world.to_string(), "seed": p.seed, "dir": p.dir,
                "wall_s": f.wall_s, "steps": f.steps, "tuples": f.tuples,
            })
        }).collect::<Vec<_>>(),
    });
    std::fs::create_dir_all(&args.dir).with_context(|| format!("creating {}", args.dir.display()))?;
    let out = args.dir.join(match args.split {
        EvalSplit::Test => "ablate.json",
        EvalSplit::Val => "ablate-val.json",
    });
    quarry_store::writer::write_atomic(&out, serde_json::to_string_pretty(&json)?.as_bytes())?;
    println!("wrote {}", out.display());
    Ok(())
}

/// Prints one report (runs of worlds whose tables share their columns) and returns it as JSON.
fn section(runs: &[quarry_eval::repeats::Run], at: f64, margin: f64) -> Result<serde_json::Value> {
    let ablation = Ablation::new(runs, at).map_err(anyhow::Error::msg)?;
    println!("\n{ablation}");
    let comparisons = ablation.comparisons();
    if !comparisons.is_empty() {
        println!("trained cross mean, each recipe against the first (a difference only beyond the sum of the sds):");
        for c in &comparisons {
            println!("  {c}");
        }
    }
    let bars = ablation.bars(margin);
    if !bars.is_empty() {
        println!(
            "bar on the means over runs: trained cross mean >= {margin} points above raw pixels and untrained at {at} m, \
             no condition below untrained"
        );
        for b in &bars {
            println!(
                "  {:<24} world {:<8} {} ({} of {} runs met it alone)",
                b.recipe, b.on_means.world, b.on_means, b.runs_met, b.runs
            );
        }
    }
    Ok(
        serde_json::json!({ "at": at, "margin": margin, "ablation": ablation, "comparisons": comparisons, "bars": bars }),
    )
}

/// "min-max" of the runs' steps (one number when equal).
fn steps_range(done: &[(usize, Finished)]) -> String {
    let lo = done.iter().map(|(_, f)| f.steps).min().unwrap_or(0);
    let hi = done.iter().map(|(_, f)| f.steps).max().unwrap_or(0);
    if lo == hi {
        lo.to_string()
    } else {
        format!("{lo}-{hi}")
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    fn args(extra: &[&str]) -> AblateArgs {
        let mut v = vec!["quarry", "ablate"];
        v.extend_from_slice(extra);
        match crate::cli::Cli::parse_from(v).command {
            crate::cli::Command::Ablate(a) => a,
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn the_plan_gives_each_recipe_the_same_seeds_on_every_world_and_refuses_twins() {
        let tmp = tempfile::tempdir().unwrap();
        let spec = |name: &str, seed: u64| {
            let p = tmp.path().join(format!("{name}.toml"));
            std::fs::write(
                &p,
                format!("[run]\nstore = \"x\"\nsteps = 10\nseed = {seed}\n[trainer]\nkind = \"null\"\n"),
            )
            .unwrap();
            p
        };
        let (a, b) = (spec("a", 1), spec("b", 1));
        let dir = tmp.path().join("abl");
        let d = dir.to_str().unwrap();
        let x = args(&[
            "--spec",
            a.to_str().unwrap(),
            "--spec",
            b.to_str().unwrap(),
            "--worlds",
            "2,5",
            "--repeats",
            "2",
            "--dir",
            d,
        ]);
        let r = recipes(&x).unwrap();
        let p = plan(&x, &r).unwrap();
        let got: Vec<(String, World, u64)> = p.iter().map(|p| (r[p.recipe].name.clone(), p.world, p.seed)).collect();
        let want = |r: &str| {
            [(r, 2, 1), (r, 2, 2), (r, 5, 1), (r, 5, 2)].map(|(r, w, s)| (r.to_string(), World::Synthetic(w), s))
        };
        assert_eq!(got, [want("a"), want("b")].concat());
        assert_eq!(p[3].dir, dir.join("world-5").join("a").join("seed-2"));

        // A finished run is reused only for the recipe it trained.
        let f = Finished { recipe: r[0].identity.clone(), wall_s: 1.0, steps: 5, tuples: 10 };
        std::fs::create_dir_all(&p[0].dir).unwrap();
        std::fs::write(p[0].dir.join("run.json"), serde_json::to_string(&f).unwrap()).unwrap();
        assert_eq!(finished(&p[0], &r[0]).unwrap().map(|f| f.steps), Some(5));
        assert!(finished(&p[1], &r[0]).unwrap().is_none(), "not run yet");
        let longer = recipes(&args(&["--spec", a.to_str().unwrap(), "--minutes", "30", "--dir", d])).unwrap();
        let e = finished(&p[0], &longer[0]).unwrap_err().to_string();
        assert!(e.contains("another recipe") && e.contains("seed-1"), "{e}");
        // A comment is not a change of recipe.
        std::fs::write(&a, format!("# a comment\n{}", std::fs::read_to_string(&a).unwrap())).unwrap();
        assert!(finished(&p[0], &recipes(&x).unwrap()[0]).unwrap().is_some());
        std::fs::write(p[0].dir.join("run.json"), "{").unwrap();
        let e = format!("{:#}", finished(&p[0], &r[0]).unwrap_err());
        assert!(e.contains("run.json: not a run record"), "{e}");

        // `--seeds` plans only the seeds it names, as the same recipe: a later `--repeats` reuses them.
        let x3 = args(&["--spec", a.to_str().unwrap(), "--worlds", "5", "--seeds", "3", "--dir", d]);
        let r3 = recipes(&x3).unwrap();
        let p3 = plan(&x3, &r3).unwrap();
        assert_eq!(p3.iter().map(|p| (p.seed, p.dir.clone())).collect::<Vec<_>>(), [(3, dir.join("world-5/a/seed-3"))]);
        assert_eq!(r3[0].identity, r[0].identity);
        let Err(e) = plan(&args(&["--spec", a.to_str().unwrap(), "--seeds", "3,4,3", "--dir", d]), &r3) else {
            panic!("a seed named twice is refused")
        };
        assert!(e.to_string().contains("seed 3 twice"), "{e}");
        let both = ["quarry", "ablate", "--spec", "a.toml", "--seeds", "3", "--repeats", "2"];
        assert!(crate::cli::Cli::try_parse_from(both).is_err(), "--seeds and --repeats conflict");

        let twin = tmp.path().join("sub");
        std::fs::create_dir(&twin).unwrap();
        std::fs::copy(&a, twin.join("a.toml")).unwrap();
        let t = twin.join("a.toml");
        let e =
            recipes(&args(&["--spec", a.to_str().unwrap(), "--spec", t.to_str().unwrap()])).err().unwrap().to_string();
        assert!(e.contains("two recipes are named `a`"), "{e}");
        let planned = |extra: &[&str]| {
            let a = args(&[&["--spec", a.to_str().unwrap()], extra].concat());
            plan(&a, &recipes(&a).unwrap())
        };
        assert!(planned(&["--repeats", "0"]).is_err());
        let nordland = planned(&["--worlds", "nordland", "--dir", d]).unwrap();
        assert_eq!(
            (nordland[0].world, nordland[0].dir.parent().unwrap()),
            (World::Nordland, &*dir.join("world-nordland").join("a"))
        );
        let e = planned(&["--worlds", "2,five"]).err().unwrap().to_string();
        assert!(e.contains("`five` is neither"), "{e}");
    }

    /// `a.toml` in `dir`: a recipe of the null trainer.
    fn null_spec(dir: &std::path::Path) -> PathBuf {
        let spec = dir.join("a.toml");
        std::fs::write(&spec, "[run]\nstore = \"x\"\nsteps = 10\n[trainer]\nkind = \"null\"\n").unwrap();
        spec
    }

    /// The first `n` runs of the plan, finished with `recipe`.
    fn all_finished(recipe: &Recipe, n: usize) -> Vec<(usize, Finished)> {
        (0..n).map(|i| (i, Finished { recipe: recipe.identity.clone(), wall_s: 60.0, steps: 10, tuples: 10 })).collect()
    }

    /// An eval.json in `dir`'s `eval` with one condition and the three rows the bar needs.
    fn write_table(dir: &std::path::Path, thresholds: [f64; 2], condition: &str, acc: [f64; 3]) {
        write_split_table(&crate::split_dir(dir, EvalSplit::Test), thresholds, condition, acc)
    }

    /// The same in the table directory `out` (`eval`, `eval-val`).
    fn write_split_table(out: &std::path::Path, thresholds: [f64; 2], condition: &str, acc: [f64; 3]) {
        let rows: Vec<_> = ["raw pixels", "untrained small", "trained small (volume, HP+PN)"]
            .iter()
            .zip(acc)
            .map(|(name, a)| serde_json::json!({ "name": name, "acc": [[a, a]] }))
            .collect();
        let table = serde_json::json!({
            "thresholds": thresholds, "conditions": [condition], "counts": [100], "in_mean": [true], "rows": rows,
        });
        std::fs::create_dir_all(out).unwrap();
        std::fs::write(out.join("eval.json"), serde_json::json!({ "table": table }).to_string()).unwrap();
    }

    #[test]
    fn synthetic_worlds_and_nordland_are_reported_apart_each_at_its_own_bar() {
        let tmp = tempfile::tempdir().unwrap();
        let spec = null_spec(tmp.path());
        let dir = tmp.path().join("abl");
        let report_of = |extra: &[&str]| {
            let x = args(
                &[
                    &["--spec", spec.to_str().unwrap(), "--worlds", "2,nordland", "--repeats", "1"],
                    &["--dir", dir.to_str().unwrap()][..],
                    extra,
                ]
                .concat(),
            );
            let r = recipes(&x).unwrap();
            let p = plan(&x, &r).unwrap();
            // 10 m on the synthetic world; Nordland's same frame is 50 m, its lenient 150 m.
            write_table(&p[0].dir, [10.0, 15.0], "sun", [0.3, 0.3, 0.5]);
            write_table(&p[1].dir, [50.0, 150.0], "winter", [0.2, 0.1, 0.28]);
            let mut done = all_finished(&r[0], 2);
            report(&x, &r, &p, &mut done).map(|()| {
                serde_json::from_str::<serde_json::Value>(&std::fs::read_to_string(dir.join("ablate.json")).unwrap())
                    .unwrap()
            })
        };
        let v = report_of(&[]).unwrap();
        let reports = v["reports"].as_array().unwrap();
        let bar = |k: usize| (reports[k]["at"].as_f64().unwrap(), reports[k]["margin"].as_f64().unwrap());
        assert_eq!((reports.len(), bar(0), bar(1)), (2, (10.0, 5.0), (50.0, 10.0)));
        let met = |k: usize| reports[k]["bars"][0]["on_means"]["mean_met"].as_bool();
        // +20 points meets the synthetic bar; +8 on Nordland misses its 10.
        assert_eq!((met(0), met(1)), (Some(true), Some(false)), "{v:#}");
        assert_eq!(reports[1]["bars"][0]["on_means"]["world"], "nordland");
        // A threshold one of them lacks is named, not guessed.
        let e = report_of(&["--at", "10"]).unwrap_err().to_string();
        assert!(e.contains("no 10 m column"), "{e}");
    }

    #[test]
    fn the_validation_report_reads_each_runs_validation_table_and_names_a_run_without_checkpoints() {
        let tmp = tempfile::tempdir().unwrap();
        let spec = null_spec(tmp.path());
        let dir = tmp.path().join("abl");
        let x = args(&[
            "--spec",
            spec.to_str().unwrap(),
            "--worlds",
            "nordland",
            "--repeats",
            "2",
            "--dir",
            dir.to_str().unwrap(),
            "--split",
            "val",
        ]);
        let r = recipes(&x).unwrap();
        let p = plan(&x, &r).unwrap();
        for q in &p {
            // +15 points on the test stretch meets Nordland's bar of 10; +5 on validation does not.
            write_table(&q.dir, [50.0, 150.0], "winter", [0.2, 0.1, 0.35]);
            write_split_table(&crate::split_dir(&q.dir, EvalSplit::Val), [50.0, 150.0], "winter", [0.2, 0.1, 0.25]);
        }
        let mut done = all_finished(&r[0], 2);
        report(&x, &r, &p, &mut done).unwrap();
        let v: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(dir.join("ablate-val.json")).unwrap()).unwrap();
        assert_eq!(v["split"], "val");
        assert_eq!(v["reports"][0]["bars"][0]["on_means"]["mean_met"].as_bool(), Some(false), "{v:#}");
        assert!(!dir.join("ablate.json").exists(), "the test report is not overwritten");
        // The test report of the same runs still reads the tables written after training.
        let test = AblateArgs { split: EvalSplit::Test, ..x };
        report(&test, &r, &p, &mut done).unwrap();
        let v: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(dir.join("ablate.json")).unwrap()).unwrap();
        assert_eq!(v["reports"][0]["bars"][0]["on_means"]["mean_met"].as_bool(), Some(true), "{v:#}");
        // A run with neither a validation table nor checkpoints to make one is named.
        std::fs::remove_dir_all(crate::split_dir(&p[1].dir, EvalSplit::Val)).unwrap();
        let x = AblateArgs { split: EvalSplit::Val, ..test };
        let e = report(&x, &r, &p, &mut done).unwrap_err().to_string();
        assert!(e.contains("seed-2") && e.contains("no checkpoints"), "{e}");
    }
}
