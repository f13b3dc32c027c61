//! Command line of the process: parses its flags and calls [`crate::run`]; the binary and
//! `quarry serve feature-cache` both enter here.

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

use clap::Parser;

/// Holds the run's feature matrix in shared memory, writes the trainer's and the refreshers'
/// rows into it in place, and sends the refreshers their work by the cache policy.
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
    /// The shared matrix (default: `features.shm` in the run's shared-memory directory).
    #[arg(long)]
    shared: Option<PathBuf>,
    /// Snapshot file, reloaded by a restarted cache when the shared matrix is gone (default: none).
    #[arg(long)]
    snapshot: Option<PathBuf>,
    /// Seconds between snapshots.
    #[arg(long, default_value_t = 10.0)]
    snapshot_s: f64,
    /// Cache policy: trainer, whole or paper.
    #[arg(long, default_value = "trainer")]
    policy: crate::Policy,
    /// Refresher processes (`refresh/<k>` services) to send work to.
    #[arg(long, default_value_t = 0)]
    refreshers: usize,
    /// The miners' staleness bound in steps (for the rows-within-bound figure).
    #[arg(long)]
    max_age_steps: Option<u64>,
    /// Seed of the run's epochs (paper windows).
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// How the epochs' anchors are chosen (as the miners do): reference-metre or
    /// condition-balanced.
    #[arg(long, default_value = "reference-metre", value_parser = quarry_geo::parse_epoch_mode)]
    anchors: quarry_geo::EpochMode,
    /// Tuples per training step.
    #[arg(long, default_value_t = 2)]
    tuples_per_step: usize,
    /// Paper policy: a window's rows are embedded with weights at most this many steps older
    /// than the steps that train its tuples (at least a window's steps).
    #[arg(long, default_value_t = 125)]
    paper_refresh_steps: u64,
    /// Mining batch the run (re)starts at.
    #[arg(long, default_value_t = 0)]
    start_batch: u64,
    /// First step of that mining batch.
    #[arg(long, default_value_t = 0)]
    start_first_step: u64,
    /// The trainer's next step when the run (re)starts: the clock until the trainer reports;
    /// rows a reloaded snapshot holds from after it (a discarded trajectory) are dropped.
    #[arg(long, default_value_t = 0)]
    start_step: u64,
    /// The miners' lead: rows stamped more than this many steps ahead of the trainer's clock
    /// (plus a slack for the clock's lag) are refused.
    #[arg(long, default_value_t = 128)]
    max_lead_steps: u64,
    /// Whole policy with a bound: refresh at this many times the rate the bound needs (0: flat out).
    #[arg(long, default_value_t = 2.0)]
    refresh_margin: f64,
}

/// Runs the process with command-line `args` (program name first), as its binary does.
pub fn main_from(args: impl IntoIterator<Item = std::ffi::OsString>) -> ExitCode {
    let a = Args::parse_from(args);
    let _ = tracing_subscriber::fmt().with_writer(std::io::stderr).with_ansi(false).try_init();
    quarry_ipc::quiet_logs();
    let shared = match a.shared {
        Some(p) => p,
        None => match quarry_ipc::create_run_dir(&a.run_id) {
            Ok(d) => d.join(crate::SHARED),
            Err(e) => {
                eprintln!("error: feature cache: creating the run directory: {e}");
                return ExitCode::FAILURE;
            }
        },
    };
    let Ok(snapshot_every) = Duration::try_from_secs_f64(a.snapshot_s.max(0.1)) else {
        eprintln!("error: feature cache: --snapshot-s {} is not a duration", a.snapshot_s);
        return ExitCode::FAILURE;
    };
    let cfg = crate::CacheConfig {
        store: a.store,
        run_id: a.run_id,
        dim: a.dim,
        shared,
        snapshot: a.snapshot,
        snapshot_every,
        policy: a.policy,
        refreshers: a.refreshers,
        max_age: a.max_age_steps,
        seed: a.seed,
        anchors: a.anchors,
        tuples_per_step: a.tuples_per_step,
        paper_refresh_steps: a.paper_refresh_steps,
        start: quarry_features::Clock {
            step: a.start_step,
            batch: a.start_batch,
            batch_first_step: a.start_first_step,
            wanted: (a.start_batch, 0),
        },
        max_lead_steps: a.max_lead_steps,
        refresh_margin: a.refresh_margin,
    };
    match crate::run(&cfg, quarry_ipc::stop_flag()) {
        Ok(r) => {
            println!(
                "feature cache: {} updates ({} refused, {} of them stamped ahead of the trainer's clock), {} rows written ({} by refreshers, {} outside the train split), \
                 {} reloaded at start ({} dropped: stamped after the start), {} snapshots, version {}",
                r.updates, r.refused, r.future, r.rows, r.refreshed, r.ignored, r.reloaded, r.dropped, r.snapshots, r.version
            );
            if cfg.policy == crate::Policy::Paper {
                println!(
                    "paper windows: {} refreshed late (with weights older than paper_refresh_steps = {} allows)",
                    r.late_windows, cfg.paper_refresh_steps
                );
            }
            ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("error: feature cache: {e}");
            // A matrix that cannot be allocated will not fit after a restart either.
            if matches!(&e, crate::CacheError::Features(quarry_features::FeatureError::Io { op, .. }) if op.starts_with("allocate"))
            {
                return ExitCode::from(quarry_ipc::EXIT_FATAL);
            }
            ExitCode::FAILURE
        }
    }
}
