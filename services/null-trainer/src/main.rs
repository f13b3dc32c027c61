//! `quarry-null-trainer`: the pipeline's consumer without libtorch (see the library docs).

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

use clap::Parser;

/// Consumes and checks decoded batches in step order; prints throughput and input stall.
#[derive(Debug, Parser)]
#[command(name = "quarry-null-trainer", version)]
struct Args {
    /// Store directory.
    #[arg(long)]
    store: PathBuf,
    /// Run id shared by every process of the run.
    #[arg(long)]
    run_id: String,
    /// Number of decoders.
    #[arg(long, default_value_t = 1)]
    decoders: usize,
    /// Steps to run.
    #[arg(long)]
    steps: u64,
    /// Batches queued ahead per decoder.
    #[arg(long, default_value_t = 4)]
    prefetch: usize,
    /// Simulated step time, milliseconds.
    #[arg(long, default_value_t = 0)]
    step_ms: u64,
    /// Give up when a batch does not arrive within this many seconds.
    #[arg(long, default_value_t = 60)]
    timeout_s: u64,
    /// Write one JSON line per step (step, digest) here.
    #[arg(long)]
    log: Option<PathBuf>,
}

fn main() -> ExitCode {
    let a = Args::parse();
    tracing_subscriber::fmt().with_writer(std::io::stderr).with_ansi(false).init();
    quarry_ipc::quiet_logs();
    let cfg = quarry_null_trainer::TrainerConfig {
        store: a.store,
        run_id: a.run_id,
        decoders: a.decoders,
        steps: a.steps,
        prefetch: a.prefetch,
        step_time: Duration::from_millis(a.step_ms),
        timeout: Duration::from_secs(a.timeout_s),
    };
    match quarry_null_trainer::run(&cfg, quarry_ipc::stop_flag()) {
        Ok(r) => {
            if let Some(path) = &a.log {
                let lines: String = r
                    .digests
                    .iter()
                    .enumerate()
                    .map(|(s, d)| serde_json::json!({ "step": s, "digest": format!("{d:016x}") }).to_string() + "\n")
                    .collect();
                if let Err(e) = std::fs::write(path, lines) {
                    eprintln!("error: writing {}: {e}", path.display());
                    return ExitCode::FAILURE;
                }
            }
            println!(
                "null trainer: {} steps, {} images ({} missing), {:.1} steps/s, input stall {:.1}% (after {:.2}s start-up)",
                r.steps,
                r.images,
                r.missing,
                r.steps as f64 / r.total_s.max(1e-9),
                100.0 * r.stall_fraction(),
                r.startup_s
            );
            ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("error: null trainer: {e}");
            ExitCode::FAILURE
        }
    }
}
