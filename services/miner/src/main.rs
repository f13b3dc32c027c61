//! `quarry-miner`: one miner process of a run (see the library docs for the protocol).

use std::path::PathBuf;
use std::process::ExitCode;

use clap::Parser;

/// Mines tuple plans for one shard of every epoch and publishes them over shared memory.
#[derive(Debug, Parser)]
#[command(name = "quarry-miner", version)]
struct Args {
    /// Store directory.
    #[arg(long)]
    store: PathBuf,
    /// Run id shared by every process of the run.
    #[arg(long)]
    run_id: String,
    /// This miner's index.
    #[arg(long, default_value_t = 0)]
    worker: usize,
    /// Number of miners.
    #[arg(long, default_value_t = 1)]
    workers: usize,
    /// Number of decoders consuming the plans.
    #[arg(long, default_value_t = 1)]
    decoders: usize,
    /// Seed.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Stop after this many epochs (default: until stopped).
    #[arg(long)]
    epochs: Option<u64>,
    /// Positives per tuple.
    #[arg(long, default_value_t = 12)]
    positives: usize,
    /// Negatives per tuple.
    #[arg(long, default_value_t = 12)]
    negatives: usize,
    /// Pairwise negatives off.
    #[arg(long)]
    no_pn: bool,
    /// Feature cache file for hard examples (default: none yet, random positives and negatives).
    #[arg(long)]
    features: Option<PathBuf>,
}

fn main() -> ExitCode {
    let a = Args::parse();
    tracing_subscriber::fmt().with_writer(std::io::stderr).with_ansi(false).init();
    quarry_ipc::quiet_logs();
    let mut mining = quarry_mining::MiningConfig::triplet();
    mining.positives = a.positives;
    mining.hard_positives = mining.hard_positives.min(a.positives);
    mining.negatives = a.negatives;
    mining.hard_negatives = mining.hard_negatives.min(a.negatives);
    mining.pn = !a.no_pn;
    let cfg = quarry_miner::MinerConfig {
        store: a.store,
        run_id: a.run_id,
        worker: a.worker,
        workers: a.workers,
        decoders: a.decoders,
        seed: a.seed,
        epochs: a.epochs,
        mining,
        features: a.features,
    };
    match quarry_miner::run(&cfg, quarry_ipc::stop_flag()) {
        Ok(r) => {
            println!("miner {}: {} tuples, {} skipped anchors, {} batches", cfg.worker, r.tuples, r.skipped, r.batches);
            ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("error: miner {}: {e}", cfg.worker);
            ExitCode::FAILURE
        }
    }
}
