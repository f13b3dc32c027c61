//! Command line of the process: parses its flags and calls [`crate::run`]; the binary and
//! `quarry serve refresher` both enter here.

use std::path::PathBuf;
use std::process::ExitCode;

use clap::Parser;

/// Re-embeds the train images the feature cache asks for with the trainer's newest weights.
#[derive(Debug, Parser)]
#[command(name = "quarry-refresher", version)]
struct Args {
    /// Store directory.
    #[arg(long)]
    store: PathBuf,
    /// Run id shared by every process of the run.
    #[arg(long)]
    run_id: String,
    /// This refresher's index.
    #[arg(long, default_value_t = 0)]
    worker: usize,
    /// The trainer's network: small, small-relu, vgg16-netvlad, vgg16-flat.
    #[arg(long, default_value = "small")]
    arch: String,
    /// The run's seed (the projection to the cache).
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Dimension of the cache's rows.
    #[arg(long, default_value_t = 256)]
    cache_dim: usize,
    /// Directory the trainer publishes its weights in.
    #[arg(long)]
    weights_dir: PathBuf,
    /// cpu, cuda or auto.
    #[arg(long, default_value = "auto")]
    device: String,
    /// libtorch threads (CPU).
    #[arg(long, default_value_t = 1)]
    threads: i32,
    /// Do not ask the kernel for a request's records ahead of reading them.
    #[arg(long)]
    no_read_ahead: bool,
    /// Size WxH the images are resized to before embedding: the decoders' (default: the store's).
    #[arg(long, value_parser = quarry_store::codec::parse_size)]
    size: Option<(u32, u32)>,
}

/// Runs the process with command-line `args` (program name first), as its binary does.
pub fn main_from(args: impl IntoIterator<Item = std::ffi::OsString>) -> ExitCode {
    let a = Args::parse_from(args);
    let _ = tracing_subscriber::fmt().with_writer(std::io::stderr).with_ansi(false).try_init();
    quarry_ipc::quiet_logs();
    let Some(arch) = quarry_trainer::Arch::parse(&a.arch) else {
        eprintln!("error: refresher: --arch {}: use {}", a.arch, quarry_trainer::Arch::NAMES);
        return ExitCode::FAILURE;
    };
    tch::set_num_threads(a.threads.max(1));
    let device = match quarry_trainer::device::choose(&a.device) {
        Ok(d) => d,
        Err(e) => {
            eprintln!("error: refresher: {e}");
            return ExitCode::FAILURE;
        }
    };
    let cfg = crate::RefresherConfig {
        store: a.store,
        run_id: a.run_id,
        worker: a.worker,
        arch,
        seed: a.seed,
        cache_dim: a.cache_dim,
        weights_dir: a.weights_dir,
        device,
        read_ahead: !a.no_read_ahead,
        size: a.size,
    };
    match crate::run(&cfg, quarry_ipc::stop_flag()) {
        Ok(r) => {
            println!(
                "refresher {}: {} requests, {} rows, {} refused, {} weights loaded",
                cfg.worker, r.requests, r.rows, r.refused, r.loads
            );
            ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("error: refresher {}: {e}", cfg.worker);
            ExitCode::FAILURE
        }
    }
}
