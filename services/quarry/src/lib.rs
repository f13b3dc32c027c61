//! The `quarry` command: every user-facing job behind one CLI.
//!
//! # Layout
//! - [`cli`]: argument syntax (clap derive).
//! - [`synth`]: `quarry synth`.
//! - [`store_cmd`]: `quarry store inspect|verify|import`.
//! - [`bench_store`], [`bench_mining`], [`bench_pipeline`], [`bench_cache`]: `quarry bench
//!   store|mining|pipeline|cache`.
//! - [`eval_cmd`]: `quarry eval` (the paper's table; PCA-whitening).
//! - [`launch`]: `quarry launch` and `quarry serve <role>` (the processes it starts).
//! - [`progress`]: progress bars shared by long jobs.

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

use std::path::Path;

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
    let name = format!("{:?}", args.preset).to_lowercase();
    let store = args.dir.join(&name);
    let synth_args = cli::SynthArgs {
        out: store.clone(),
        preset: args.preset,
        images: None,
        seed: args.seed,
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
        std::fs::create_dir_all(&args.dir).with_context(|| format!("creating {}", args.dir.display()))?;
        synth::run(&synth_args)?;
    }
    let mut launch = quarry_launcher::Launch::from_file(&args.spec, Some("demo"))?;
    launch.spec.run.store = store.clone();
    if let Some(m) = args.minutes {
        launch.spec.trainer.max_minutes = Some(m);
    }
    let arch = launch.spec.trainer.arch.clone();
    let eval_args =
        |untrained: Option<String>, checkpoint: Vec<std::path::PathBuf>, names: Vec<String>| cli::EvalArgs {
            store: store.clone(),
            checkpoint,
            names,
            untrained,
            seed: launch.spec.run.seed,
            no_raw_pixels: false,
            dim: 256,
            pca_images: args.pca_images,
            max_queries: 1500,
            split: cli::EvalSplit::Test,
            thresholds: None,
            spacing: 0.0,
            recall_m: None,
            batch: 32,
            device: launch.spec.trainer.device.clone(),
            threads: 2,
            out: args.dir.join("eval"),
        };
    println!("\n== before training: raw pixels and the untrained {arch} network (PCA-whitened to 256-d)");
    let before = eval_cmd::evaluate(&eval_args(Some(arch.clone()), vec![], vec![]))?;
    println!("{before}");

    let log_dir = args.dir.join("launch");
    // A new demo trains from scratch: the previous run's checkpoints would be resumed otherwise.
    let _ = std::fs::remove_dir_all(log_dir.join("checkpoints"));
    let minutes = launch.spec.trainer.max_minutes.map_or("its step budget".to_string(), |m| format!("{m} minutes"));
    println!(
        "== training: {} miner(s), {} decoder(s), feature cache, {} trainer ({arch}, {} loss), for {minutes}; logs in {}",
        launch.spec.miners.count,
        launch.spec.decoders.count,
        launch.spec.trainer.kind,
        launch.spec.trainer.loss,
        log_dir.display()
    );
    let opts = quarry_launcher::Options {
        exe: std::env::current_exe().context("locating the quarry executable")?,
        log_dir: log_dir.clone(),
        progress: crate::progress::live(),
        resume: false,
        // Each demo trains afresh: the previous demo's checkpoints are replaced.
        force: true,
    };
    quarry_ipc::quiet_logs();
    let summary = quarry_launcher::run(&launch, &opts, quarry_ipc::stop_flag())?;
    println!("{summary}");

    let mining = if launch.spec.mining.hp && launch.spec.mining.pn { ", HP+PN" } else { "" };
    let trained_name = format!("trained {arch} ({}{mining})", launch.spec.trainer.loss);
    let mut ev = eval_args(None, vec![log_dir.join("checkpoints")], vec![trained_name]);
    ev.no_raw_pixels = true;
    let after = eval_cmd::evaluate(&ev)?;
    let mut table = before.clone();
    let upper = table.rows.pop();
    table.rows.extend(after.rows.into_iter().filter(|r| r.name != "upper bound"));
    table.rows.extend(upper);
    println!("\n== after {} training steps ({} tuples)", summary.steps, summary.tuples);
    println!("{table}");
    let (json, png) = eval_cmd::write_outputs(&table, &args.dir.join("eval"))?;
    println!("{}", eval_cmd::verdict(&table, 10.0, 5.0));
    println!("wrote {} and {}", json.display(), png.display());
    Ok(())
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
