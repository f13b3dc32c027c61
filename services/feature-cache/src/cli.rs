//! Command line of the process: parses its flags and calls [`crate::run`]; the binary and
//! `quarry serve feature-cache` both enter here.

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

use clap::Parser;

/// Holds the run's feature matrix, applies the trainer's updates and publishes snapshots the
/// miners map in place.
#[derive(Debug, Parser)]
#[command(name = "quarry-feature-cache", version)]
struct Args {
    /// Store directory.
    #[arg(long)]
    store: PathBuf,
    /// Run id shared by every process of the run.
    #[arg(long)]
    run_id: String,
    /// Descriptor dimension.
    #[arg(long, default_value_t = 256)]
    dim: usize,
    /// Snapshot file (default: `features.bin` in the run's shared-memory directory).
    #[arg(long)]
    snapshot: Option<PathBuf>,
    /// Publish a changed matrix at most this often, milliseconds.
    #[arg(long, default_value_t = 1000)]
    publish_ms: u64,
}

/// Runs the process with command-line `args` (program name first), as its binary does.
pub fn main_from(args: impl IntoIterator<Item = std::ffi::OsString>) -> ExitCode {
    let a = Args::parse_from(args);
    let _ = tracing_subscriber::fmt().with_writer(std::io::stderr).with_ansi(false).try_init();
    quarry_ipc::quiet_logs();
    let snapshot = match a.snapshot {
        Some(p) => p,
        None => match quarry_ipc::create_run_dir(&a.run_id) {
            Ok(d) => d.join(crate::SNAPSHOT),
            Err(e) => {
                eprintln!("error: feature cache: creating the run directory: {e}");
                return ExitCode::FAILURE;
            }
        },
    };
    let cfg = crate::CacheConfig {
        store: a.store,
        run_id: a.run_id,
        dim: a.dim,
        snapshot,
        publish_every: Duration::from_millis(a.publish_ms),
    };
    match crate::run(&cfg, quarry_ipc::stop_flag()) {
        Ok(r) => {
            println!(
                "feature cache: {} updates, {} rows written ({} outside the train split), {} snapshots, version {}",
                r.updates, r.rows, r.ignored, r.snapshots, r.version
            );
            ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("error: feature cache: {e}");
            ExitCode::FAILURE
        }
    }
}
