//! The `quarry` command: every user-facing job behind one CLI.
//!
//! # Layout
//! - [`cli`]: argument syntax (clap derive).
//! - [`synth`]: `quarry synth`.
//! - [`store_cmd`]: `quarry store inspect|verify|import`.
//! - [`bench_store`], [`bench_mining`], [`bench_pipeline`], [`bench_cache`]: `quarry bench
//!   store|mining|pipeline|cache`.
//! - [`eval_cmd`]: `quarry eval` (the paper's table; PCA-whitening).
//! - [`ablate`]: `quarry ablate` (recipes trained repeatedly per world: mean ± sd).
//! - [`launch`]: `quarry launch` and `quarry serve <role>` (the processes it starts).
//! - [`progress`]: progress bars shared by long jobs.

pub mod ablate;
pub mod bench_cache;
pub mod bench_mining;
pub mod bench_pipeline;
pub mod bench_store;
pub mod charts;
pub mod cli;
pub mod eval_cmd;
pub mod export;
pub mod import_cmd;
pub mod launch;
pub mod localize;
pub mod look;
pub mod progress;
pub mod store_cmd;
pub mod synth;

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};

use cli::{BenchCommand, CodecArg, Command, EncodeArgs, StoreCommand};
use quarry_store::{Codec, EncodeOptions, Store};

/// Sets up `tracing` output on stderr (RUST_LOG wins over -v).
pub fn init_logging(verbose: u8) {
    let default = match verbose {
        0 => "info",
        1 => "debug",
        _ => "trace",
    };
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new(default));
    // Colour codes only on a terminal, so logs captured in files and CI stay readable.
    let ansi = std::io::IsTerminal::is_terminal(&std::io::stderr());
    let _ = tracing_subscriber::fmt()
        .with_env_filter(filter)
        // Around the live progress bars, so a log line never lands inside a bar's line.
        .with_writer(quarry_launcher::TerminalLog)
        .with_target(false)
        .with_ansi(ansi)
        .try_init();
}

/// Runs one parsed command.
pub fn run(cli: cli::Cli) -> Result<()> {
    match cli.command {
        Command::Demo(args) => demo(&args),
        Command::Synth(args) => synth::run(&args),
        Command::Store(StoreCommand::Inspect(args)) => store_cmd::inspect(&args),
        Command::Store(StoreCommand::Verify(args)) => store_cmd::verify(&args),
        Command::Store(StoreCommand::Import(cmd)) => store_cmd::import(cmd),
        Command::Bench(BenchCommand::Store(args)) => bench_store::run(&args),
        Command::Bench(BenchCommand::Mining(args)) => bench_mining::run(&args),
        Command::Bench(BenchCommand::Pipeline(args)) => bench_pipeline::run(&args),
        Command::Bench(BenchCommand::Cache(args)) => bench_cache::run(&args),
        Command::Launch(args) => launch::run(&args),
        Command::Eval(args) => eval_cmd::run(&args),
        Command::EvalWorlds(args) => eval_cmd::worlds(&args),
        Command::Ablate(args) => ablate::run(&args),
        Command::Look(args) => look::run(&args),
        Command::Localize(args) => localize::run(&args),
        Command::Export(args) => export::run(&args),
        Command::Serve(_) => anyhow::bail!("`quarry serve` is handled before argument parsing"),
    }
}

/// `quarry demo`: the main job. Builds the synthetic world (reused when already built), prints
/// the retrieval table before training (raw pixels, the untrained network), runs a real
/// multi-process training launch for the spec's time budget, and prints the table again with
/// the trained network.
fn demo(args: &cli::DemoArgs) -> Result<()> {
    let nordland = args.data == cli::DemoData::Nordland;
    // Nordland's run goes beside the synthetic one's, not over it, and trains with its own spec.
    let dir =
        if nordland && args.dir == Path::new("runs/demo") { PathBuf::from("runs/nordland") } else { args.dir.clone() };
    let (store, spec) = if nordland {
        let spec = if args.spec == Path::new("deploy/demo.toml") {
            PathBuf::from("deploy/nordland.toml")
        } else {
            args.spec.clone()
        };
        (nordland_store(&dir, &args.nordland)?, spec)
    } else {
        (synthetic_store(&dir, args.preset, args.seed)?, args.spec.clone())
    };
    let run_id = "demo".to_string();
    let plan = TrainEval { store, spec, dir, run_id, minutes: args.minutes, seed: None, pca_images: args.pca_images };
    let done = train_and_evaluate(&plan)?;
    println!("{}", demo_verdict(&done.table, &plan.store)?);
    println!("wrote {} and {}", done.json.display(), done.png.display());
    Ok(())
}

/// The synthetic worlds' bar: its threshold, metres.
pub const SYNTHETIC_AT_M: f64 = 10.0;

/// The synthetic worlds' bar: points the trained cross mean must stand above both baselines.
pub const SYNTHETIC_MARGIN: f64 = 5.0;

/// Nordland's bar: points of strict top-1 (the same frame) above both baselines.
pub const NORDLAND_MARGIN: f64 = 10.0;

/// The demo's verdict for `table` of `store`: Nordland's strict top-1 bar (10 points above
/// both baselines at the same frame) with its low-texture line, else the synthetic world's
/// (5 points at 10 m).
pub fn demo_verdict(table: &quarry_eval::AccuracyTable, store: &Path) -> Result<String> {
    Ok(match eval_cmd::nordland_spacing(&open_store(store)?) {
        Some(s) => {
            format!("{}\n{}", eval_cmd::verdict(table, s / 2.0, NORDLAND_MARGIN), low_texture_line(table, s / 2.0))
        }
        None => eval_cmd::verdict(table, SYNTHETIC_AT_M, SYNTHETIC_MARGIN),
    })
}

/// One training run of a recipe on a store, evaluated before and after training: what
/// `quarry demo` runs once and `quarry ablate` runs per recipe, world and seed.
pub struct TrainEval {
    /// The store trained and evaluated on (replaces the spec's).
    pub store: PathBuf,
    /// The launch spec.
    pub spec: PathBuf,
    /// Working directory: the launch's logs in `<dir>/launch`, the tables in `<dir>/eval`.
    pub dir: PathBuf,
    /// The launch's run id (two runs at once need two).
    pub run_id: String,
    /// Training budget in minutes (default: the spec's `max_minutes`).
    pub minutes: Option<f64>,
    /// Training seed (default: the spec's `[run] seed`): the network's initialisation, the
    /// anchors' order and the mining's draws, and the untrained row's network.
    pub seed: Option<u64>,
    /// Train images the evaluation's PCA is fitted on.
    pub pca_images: usize,
}

/// What a [`TrainEval`] produced.
pub struct Trained {
    /// Raw pixels, the untrained and the trained network (and the upper bound).
    pub table: quarry_eval::AccuracyTable,
    /// The launch's summary.
    pub summary: quarry_launcher::Summary,
    /// The eval.json and the chart written.
    pub json: PathBuf,
    /// The chart.
    pub png: PathBuf,
}

/// Evaluates raw pixels and the untrained network, trains in a multi-process launch, evaluates
/// the trained network, and writes the combined table to `<dir>/eval`.
pub fn train_and_evaluate(p: &TrainEval) -> Result<Trained> {
    let (store, dir) = (&p.store, &p.dir);
    let mut launch = quarry_launcher::Launch::from_file(&p.spec, Some(&p.run_id))?;
    launch.spec.run.store = store.clone();
    if let Some(m) = p.minutes {
        launch.spec.trainer.max_minutes = Some(m);
    }
    if let Some(s) = p.seed {
        launch.spec.run.seed = s;
    }
    let arch = launch.spec.trainer.arch.clone();
    let out = split_dir(dir, cli::EvalSplit::Test);
    let eval_args = || run_eval_args(store, &launch, p.pca_images, cli::EvalSplit::Test, out.clone());
    println!("\n== before training: raw pixels and the untrained {arch} network (PCA-whitened to 256-d)");
    let before = eval_cmd::evaluate(&cli::EvalArgs { untrained: Some(arch.clone()), ..eval_args() })?;
    println!("{before}");

    let log_dir = dir.join("launch");
    // A new run trains from scratch: the previous run's checkpoints would be resumed otherwise.
    let _ = std::fs::remove_dir_all(run_checkpoints(dir));
    let steps = launch.spec.run.steps;
    let minutes =
        launch.spec.trainer.max_minutes.map_or(format!("{steps} steps"), |m| format!("{steps} steps or {m} minutes"));
    println!(
        "== training: {} miner(s), {} decoder(s), feature cache, {} trainer ({arch}, {} loss, seed {}), for {minutes}; logs in {}",
        launch.spec.miners.count,
        launch.spec.decoders.count,
        launch.spec.trainer.kind,
        launch.spec.trainer.loss,
        launch.spec.run.seed,
        log_dir.display()
    );
    let opts = quarry_launcher::Options {
        exe: quarry_launcher::own_exe().context("locating the quarry executable")?,
        log_dir: log_dir.clone(),
        progress: crate::progress::live(),
        resume: false,
        // Each run trains afresh: the previous run's checkpoints are replaced.
        force: true,
    };
    quarry_ipc::quiet_logs();
    let summary = quarry_launcher::run(&launch, &opts, quarry_ipc::stop_flag())?;
    println!("{summary}");

    let after = eval_cmd::evaluate(&cli::EvalArgs {
        checkpoint: vec![run_checkpoints(dir)],
        names: vec![trained_row_name(&launch)],
        no_raw_pixels: true,
        ..eval_args()
    })?;
    let mut table = before.clone();
    let upper = table.rows.pop();
    table.rows.extend(after.rows.into_iter().filter(|r| r.name != "upper bound"));
    table.rows.extend(upper);
    println!("\n== after {} training steps ({} tuples)", summary.steps, summary.tuples);
    println!("{table}");
    let (json, png) = eval_cmd::write_outputs(&table, &out)?;
    Ok(Trained { table, summary, json, png })
}

/// The evaluation of a run's rows (raw pixels, the untrained network of the run's seed, its
/// checkpoints), at the size the spec trains at: one definition for the table written after
/// training and for [`evaluate_split`]'s later one, so the two compare. The rows are the
/// caller's to add (`untrained`, `checkpoint`).
fn run_eval_args(
    store: &Path,
    launch: &quarry_launcher::Launch,
    pca_images: usize,
    split: cli::EvalSplit,
    out: PathBuf,
) -> cli::EvalArgs {
    cli::EvalArgs {
        store: store.to_path_buf(),
        checkpoint: Vec::new(),
        names: Vec::new(),
        untrained: None,
        seed: launch.spec.run.seed,
        no_raw_pixels: false,
        dim: 256,
        pca_images,
        max_queries: 1500,
        split,
        thresholds: None,
        spacing: 0.0,
        recall_m: None,
        batch: 32,
        device: launch.spec.trainer.device.clone(),
        threads: 2,
        // The untrained row at the size the trained one is evaluated at: the training size.
        size: launch.spec.decoders.size.map(|[w, h]| (w, h)),
        out,
    }
}

/// The trained row's name in a run's table, e.g. "trained small (volume, HP+PN)".
fn trained_row_name(launch: &quarry_launcher::Launch) -> String {
    let mining = if launch.spec.mining.hp && launch.spec.mining.pn { ", HP+PN" } else { "" };
    format!("trained {} ({}{mining})", launch.spec.trainer.arch, launch.spec.trainer.loss)
}

/// A run's checkpoints ([`TrainEval::dir`]`/launch/checkpoints`).
pub fn run_checkpoints(dir: &Path) -> PathBuf {
    dir.join("launch").join("checkpoints")
}

/// Where a run's table of `split` lives: `<dir>/eval` (the test queries, written after
/// training) or `<dir>/eval-val`.
pub fn split_dir(dir: &Path, split: cli::EvalSplit) -> PathBuf {
    dir.join(match split {
        cli::EvalSplit::Test => "eval",
        cli::EvalSplit::Val => "eval-val",
    })
}

/// A finished run's table on `split`, evaluated as after training (raw pixels, the untrained
/// network of `seed`, the run's checkpoint) and written into [`split_dir`]: the figures to choose
/// by on a world's validation data. `launch` is the run's spec; `dir` the run's directory
/// ([`TrainEval::dir`]).
pub fn evaluate_split(
    store: &Path,
    launch: &quarry_launcher::Launch,
    seed: u64,
    dir: &Path,
    pca_images: usize,
    split: cli::EvalSplit,
) -> Result<quarry_eval::AccuracyTable> {
    let out = split_dir(dir, split);
    let mut launch = launch.clone();
    launch.spec.run.seed = seed;
    let table = eval_cmd::evaluate(&cli::EvalArgs {
        untrained: Some(launch.spec.trainer.arch.clone()),
        checkpoint: vec![run_checkpoints(dir)],
        names: vec![trained_row_name(&launch)],
        ..run_eval_args(store, &launch, pca_images, split, out.clone())
    })?;
    eval_cmd::write_outputs(&table, &out)?;
    Ok(table)
}

/// The synthetic world `seed` at `preset` in `dir` (reused when built earlier with the same
/// settings).
pub fn synthetic_store(dir: &Path, preset: cli::PresetArg, seed: u64) -> Result<PathBuf> {
    let name = format!("{preset:?}").to_lowercase();
    let store = dir.join(&name);
    let synth_args = cli::SynthArgs {
        out: store.clone(),
        preset,
        images: None,
        seed,
        metadata_only: false,
        width: 240,
        encode: EncodeArgs { codec: CodecArg::Jpeg, quality: 90, zstd_level: 3, resume: true },
    };
    let expected = synth::source_of(&synth_args);
    // SAFETY: see open_store.
    let existing = unsafe { Store::open(&store) }.ok().map(|s| s.manifest().source.clone());
    if existing.as_deref() == Some(expected.as_str()) {
        println!("reusing {} (built earlier with the same settings)", store.display());
    } else {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        synth::run(&synth_args)?;
    }
    Ok(store)
}

/// The Nordland store in `dir`, imported from `root` (reused when imported from it before).
pub fn nordland_store(dir: &Path, root: &Path) -> Result<PathBuf> {
    anyhow::ensure!(
        root.join("summer").is_dir() && root.join("winter").is_dir(),
        "no Nordland images at {} (summer/, winter/): the demo reads them from the kit beside the clone; \
         give their folder with --nordland DIR",
        root.display()
    );
    let store = dir.join("nordland");
    let spacing_m = 100.0;
    let expected = format!("quarry store import nordland {} --spacing-m {spacing_m}", root.display());
    // SAFETY: see open_store.
    if unsafe { Store::open(&store) }.ok().is_some_and(|s| s.manifest().source == expected) {
        println!("reusing {} (imported earlier from {})", store.display(), root.display());
        return Ok(store);
    }
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    // The 64 × 32 thumbnails are upsampled to 240 × 120 on import (the networks' input scale).
    let common = cli::ImportCommon {
        out: store.clone(),
        longer_side: 240,
        encode: EncodeArgs { codec: CodecArg::Png, quality: 90, zstd_level: 3, resume: false },
        test_region: None,
        buffer_m: None,
        queries_outside: None,
    };
    import_cmd::run(cli::ImportCommand::Nordland { root: root.to_path_buf(), spacing_m, buffer_frames: 2, common })?;
    Ok(store)
}

/// Nordland's strict top-1 (within `at` metres: the same frame) per row over every winter
/// query, with the low-texture frames and without them.
fn low_texture_line(table: &quarry_eval::AccuracyTable, at: f64) -> String {
    let col = |name: &str| table.conditions.iter().position(|c| c == name);
    let (Some(w), low) = (col("winter"), col(quarry_import::nordland::LOW_TEXTURE)) else {
        return String::new();
    };
    let rows: Vec<String> = table
        .rows
        .iter()
        .filter(|r| r.name != "upper bound")
        .map(|r| {
            let (nw, nl) = (table.counts[w] as f64, low.map_or(0.0, |l| table.counts[l] as f64));
            let with = (r.within(w, at) * nw + low.map_or(0.0, |l| r.within(l, at) * nl)) / (nw + nl).max(1.0);
            format!("{} {:.1} / {:.1}", r.name, 100.0 * with, 100.0 * r.within(w, at))
        })
        .collect();
    format!(
        "strict top-1 (same frame), winter against summer, with / without the low-texture frames: {}",
        rows.join("; ")
    )
}

/// Resolves the encoding flags.
pub fn encode_options(a: &EncodeArgs) -> EncodeOptions {
    let codec = match a.codec {
        CodecArg::Jpeg => Codec::Jpeg,
        CodecArg::Png => Codec::Png,
        CodecArg::RawZstd => Codec::RawZstd,
    };
    EncodeOptions { codec, jpeg_quality: a.quality, zstd_level: a.zstd_level }
}

/// Opens a store for reading.
pub fn open_store(dir: &Path) -> Result<Store> {
    // SAFETY: quarry never modifies a committed store in place (rebuilds swap in a new
    // directory), so the maps stay valid unless another tool truncates the files.
    unsafe { Store::open(dir) }.with_context(|| format!("opening store {}", dir.display()))
}
