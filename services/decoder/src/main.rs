//! `quarry-decoder`: one decoder process of a run (see the library docs for the protocol).

use std::path::PathBuf;
use std::process::ExitCode;

use clap::Parser;

/// Decodes this decoder's share of the training steps into shared-memory batches.
#[derive(Debug, Parser)]
#[command(name = "quarry-decoder", version)]
struct Args {
    /// Store directory.
    #[arg(long)]
    store: PathBuf,
    /// Run id shared by every process of the run.
    #[arg(long)]
    run_id: String,
    /// This decoder's index.
    #[arg(long, default_value_t = 0)]
    worker: usize,
    /// Number of decoders.
    #[arg(long, default_value_t = 1)]
    workers: usize,
    /// Number of miners.
    #[arg(long, default_value_t = 1)]
    miners: usize,
    /// Tuples per training step.
    #[arg(long, default_value_t = 2)]
    tuples_per_step: usize,
    /// Steps of the run.
    #[arg(long)]
    steps: u64,
    /// Batches queued ahead of the trainer.
    #[arg(long, default_value_t = 4)]
    prefetch: usize,
}

fn main() -> ExitCode {
    let a = Args::parse();
    tracing_subscriber::fmt().with_writer(std::io::stderr).with_ansi(false).init();
    quarry_ipc::quiet_logs();
    let cfg = quarry_decoder::DecoderConfig {
        store: a.store,
        run_id: a.run_id,
        worker: a.worker,
        workers: a.workers,
        miners: a.miners,
        tuples_per_step: a.tuples_per_step,
        steps: a.steps,
        prefetch: a.prefetch,
        size: None,
    };
    match quarry_decoder::run(&cfg, quarry_ipc::stop_flag()) {
        Ok(r) => {
            println!(
                "decoder {}: {} batches, {} images, {} corrupt records",
                cfg.worker, r.batches, r.images, r.corrupt
            );
            ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("error: decoder {}: {e}", cfg.worker);
            ExitCode::FAILURE
        }
    }
}
