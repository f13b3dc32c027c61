//! The `quarry` command: every user-facing job behind one CLI.
//!
//! # Layout
//! - [`cli`]: argument syntax (clap derive).
//! - [`synth`]: `quarry synth`.
//! - [`store_cmd`]: `quarry store inspect|verify|import`.
//! - [`bench_store`], [`bench_mining`], [`bench_pipeline`]: `quarry bench store|mining|pipeline`.
//! - [`launch`]: `quarry launch` and `quarry serve <role>` (the processes it starts).
//! - [`progress`]: progress bars shared by long jobs.

pub mod bench_mining;
pub mod bench_pipeline;
pub mod bench_store;
pub mod cli;
pub mod import_cmd;
pub mod launch;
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
        .with_writer(std::io::stderr)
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
        Command::Launch(args) => launch::run(&args),
        Command::Serve(_) => anyhow::bail!("`quarry serve` is handled before argument parsing"),
    }
}

/// `quarry demo`: synth (unless the same world is already built), then inspect.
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
    store_cmd::inspect(&cli::InspectArgs {
        store,
        sheet: None,
        no_baseline: false,
        json: Some(args.dir.join(format!("{name}-inspect.json"))),
    })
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
