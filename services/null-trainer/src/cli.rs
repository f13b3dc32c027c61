//! Command line of the process: parses its flags and calls [`crate::run`]; the binary and
//! `quarry serve null-trainer` both enter here.

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

use clap::Parser;

/// Consumes and checks decoded batches in step order; prints throughput and input stall.
#[derive(Debug, Parser)]
#[command(name = "quarry-null-trainer", version)]
struct Args {
    #[command(flatten)]
    input: quarry_ipc::StepInput,
    /// Simulated step time, milliseconds.
    #[arg(long, default_value_t = 0)]
    step_ms: u64,
    /// Write one JSON line per step (step, digest) here at the end.
    #[arg(long)]
    log: Option<PathBuf>,
    /// Publish random feature updates of this dimension to the feature cache.
    #[arg(long)]
    feature_dim: Option<usize>,
}

/// Runs the process with command-line `args` (program name first), as its binary does.
pub fn main_from(args: impl IntoIterator<Item = std::ffi::OsString>) -> ExitCode {
    let a = Args::parse_from(args);
    let _ = tracing_subscriber::fmt().with_writer(std::io::stderr).with_ansi(false).try_init();
    quarry_ipc::quiet_logs();
    let cfg = crate::TrainerConfig {
        input: a.input,
        step_time: Duration::from_millis(a.step_ms),
        feature_dim: a.feature_dim,
    };
    match crate::run(&cfg, quarry_ipc::stop_flag()) {
        Ok(r) => {
            if let Some(path) = &a.log {
                let lines: String = r
                    .digests
                    .iter()
                    .zip(&r.layout)
                    .zip(&r.trained)
                    .zip(&r.rows)
                    .map(|(((d, (batch, first, anchors)), s), (oldest, bound))| {
                        let step_or_null = |x: u64| (x != quarry_proto::NO_STEP).then_some(x);
                        serde_json::json!({
                            "step": s,
                            "digest": format!("{d:016x}"),
                            "batch": batch,
                            "batch_first_step": first,
                            "anchors": anchors,
                            "oldest_row_step": step_or_null(*oldest),
                            "train_step_bound": step_or_null(*bound),
                        })
                        .to_string()
                            + "\n"
                    })
                    .collect();
                let tmp = path.with_extension("tmp");
                if let Err(e) = std::fs::write(&tmp, lines).and_then(|()| std::fs::rename(&tmp, path)) {
                    eprintln!("error: writing {}: {e}", path.display());
                    return ExitCode::FAILURE;
                }
            }
            println!(
                "null trainer: {} steps, {} images ({} missing, {} duplicate batches dropped), {:.1} steps/s, input stall {:.1}% (after {:.2}s start-up)",
                r.steps,
                r.images,
                r.missing,
                r.duplicates,
                r.steps as f64 / r.total_s.max(1e-9),
                100.0 * r.stall_fraction(),
                r.startup_s
            );
            if let Some((p50, p99, max)) = r.trained_rows.percentiles() {
                println!(
                    "null trainer: hard rows trained on were {p50} / {p99} / {max} steps old (p50 / p99 / max, last steps; max over the run {}), {} steps after their bound",
                    r.trained_rows.max_age.unwrap_or(-1),
                    r.trained_rows.late
                );
            }
            ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("error: null trainer: {e}");
            ExitCode::FAILURE
        }
    }
}
