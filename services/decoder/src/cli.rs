//! Command line of the process: parses its flags and calls [`crate::run`]; the binary and
//! `quarry serve decoder` both enter here.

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
    /// Data-parallel trainer ranks of the run, all hosts (step s goes to rank s mod ranks).
    #[arg(long, default_value_t = 1)]
    ranks: usize,
    /// Hosts of the run.
    #[arg(long, default_value_t = 1)]
    nodes: usize,
    /// This decoder's host (it builds the steps of this host's ranks only).
    #[arg(long, default_value_t = 0)]
    node_rank: usize,
    /// Ranks that have finished (comma-separated): not waited for, sent nothing.
    #[arg(long, value_delimiter = ',')]
    done_ranks: Vec<usize>,
    /// Tuples per training step.
    #[arg(long, default_value_t = 2)]
    tuples_per_step: usize,
    /// Steps of the run.
    #[arg(long)]
    steps: u64,
    /// Batches queued ahead of the trainer.
    #[arg(long, default_value_t = 4)]
    prefetch: usize,
    /// Mining batch to start at (resume after a restart).
    #[arg(long, default_value_t = 0)]
    start_batch: u64,
    /// Step number of the first step of `--start-batch`.
    #[arg(long, default_value_t = 0)]
    start_step: u64,
    /// Do not publish steps below this one (the trainer has them).
    #[arg(long, default_value_t = 0)]
    publish_from: u64,
    /// Photometric augmentation strength (brightness/contrast jitter fraction; 0: off).
    #[arg(long, default_value_t = 0.0)]
    augment: f32,
    /// Share of images with weather clutter (light streaks and sensor noise; 0: off).
    #[arg(long, default_value_t = 0.0)]
    clutter: f32,
    /// Share of images with fog (a grey blend densest around the vanishing point; 0: off).
    #[arg(long, default_value_t = 0.0)]
    fog: f32,
    /// The fog's optical depth as a multiple of the default fog's (1: the default).
    #[arg(long, default_value_t = 1.0)]
    fog_density: f32,
    /// Do not ask the kernel for a planned tuple's records ahead of reading them.
    #[arg(long)]
    no_read_ahead: bool,
    /// Output image size WxH (default: the store's).
    #[arg(long, value_parser = quarry_store::codec::parse_size)]
    size: Option<(u32, u32)>,
}

/// Runs the process with command-line `args` (program name first), as its binary does.
pub fn main_from(args: impl IntoIterator<Item = std::ffi::OsString>) -> ExitCode {
    let a = Args::parse_from(args);
    let _ = tracing_subscriber::fmt().with_writer(std::io::stderr).with_ansi(false).try_init();
    quarry_ipc::quiet_logs();
    let cfg = crate::DecoderConfig {
        store: a.store,
        run_id: a.run_id,
        worker: a.worker,
        workers: a.workers,
        ranks: a.ranks,
        nodes: a.nodes,
        node: a.node_rank,
        done_ranks: a.done_ranks,
        miners: a.miners,
        tuples_per_step: a.tuples_per_step,
        steps: a.steps,
        prefetch: a.prefetch,
        size: a.size,
        start: (a.start_batch, a.start_step),
        publish_from: a.publish_from,
        augment: a.augment,
        clutter: a.clutter,
        fog: a.fog,
        fog_density: a.fog_density,
        read_ahead: !a.no_read_ahead,
    };
    match crate::run(&cfg, quarry_ipc::stop_flag()) {
        Ok(r) => {
            println!(
                "decoder {}: {} batches, {} images, {} records zero-filled, {} tuples replaced for a corrupt record",
                cfg.worker, r.batches, r.images, r.corrupt, r.replaced
            );
            ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("error: decoder {}: {e}", cfg.worker);
            ExitCode::FAILURE
        }
    }
}
