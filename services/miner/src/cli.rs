//! Command line of the process: parses its flags and calls [`crate::run`]; the binary and
//! `quarry serve miner` both enter here.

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
    /// How each epoch's anchors are chosen: reference-metre (the paper's: a random train image
    /// within 1 m of each metre of the reference traversal) or condition-balanced (a condition
    /// first, uniformly among those there, then an image of it).
    #[arg(long, default_value = "reference-metre", value_parser = quarry_geo::parse_epoch_mode)]
    anchors: quarry_geo::EpochMode,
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
    /// Of the positives, hard ones (farthest in feature space).
    #[arg(long, default_value_t = 6)]
    hard_positives: usize,
    /// Of the negatives, hard ones (nearest in feature space).
    #[arg(long, default_value_t = 6)]
    hard_negatives: usize,
    /// Hard positives off (all positives random).
    #[arg(long)]
    no_hp: bool,
    /// Positives only from other traversals than the anchor's (default: any image within r1,
    /// as the paper; the anchor's own neighbours are same-condition near-duplicates).
    #[arg(long)]
    other_traversal: bool,
    /// Positive radius r1, metres (default: the store's, else the paper's 10).
    #[arg(long)]
    r1: Option<f64>,
    /// Negative radius r2, metres (default: the store's, else the paper's 25).
    #[arg(long)]
    r2: Option<f64>,
    /// Heading limit of positives, degrees (default: the store's, else the paper's 30).
    #[arg(long)]
    max_yaw_deg: Option<f64>,
    /// Scoring route of the feature search: auto (bf16 where the CPU has AMX-BF16, else f32),
    /// f32 or bf16; the tuples are the same, only the speed differs.
    #[arg(long, default_value = "auto")]
    search: quarry_features::search::Route,
    /// Mine the quadruplet's other negative too.
    #[arg(long)]
    quadruplet: bool,
    /// Reproduce the released code's mining (see `quarry bench mining --help`).
    #[arg(long)]
    compat: bool,
    /// The run's shared feature matrix for hard examples (default: none, random positives and
    /// negatives).
    #[arg(long)]
    features: Option<PathBuf>,
    /// Staleness bound: rows more than this many steps older than the step that will train a
    /// tuple (the miner's bound on it) count as absent for it.
    #[arg(long)]
    max_age_steps: Option<u64>,
    /// Mine at most this many steps ahead of the trainer (plans of the mining batch right after
    /// the trainer's are never held back).
    #[arg(long, default_value_t = 128)]
    max_lead_steps: u64,
    /// Tuples per training step.
    #[arg(long, default_value_t = 2)]
    tuples_per_step: usize,
    /// Mine each anchor against its paper window (the `paper` cache policy).
    #[arg(long)]
    paper: bool,
    /// First mining batch to publish (resume after a restart).
    #[arg(long, default_value_t = 0)]
    start_batch: u64,
}

/// Runs the process with command-line `args` (program name first), as its binary does.
pub fn main_from(args: impl IntoIterator<Item = std::ffi::OsString>) -> ExitCode {
    let a = Args::parse_from(args);
    let _ = tracing_subscriber::fmt().with_writer(std::io::stderr).with_ansi(false).try_init();
    quarry_ipc::quiet_logs();
    let mut mining = quarry_mining::MiningConfig::triplet();
    mining.positives = a.positives;
    mining.hard_positives = a.hard_positives.min(a.positives);
    mining.negatives = a.negatives;
    mining.hard_negatives = a.hard_negatives.min(a.negatives);
    mining.other_negative = a.quadruplet;
    mining.hp = !a.no_hp;
    mining.pn = !a.no_pn;
    mining.geo.other_traversal = a.other_traversal;
    if a.compat {
        mining = mining.compat();
    }
    let cfg = crate::MinerConfig {
        store: a.store,
        run_id: a.run_id,
        worker: a.worker,
        workers: a.workers,
        decoders: a.decoders,
        seed: a.seed,
        anchors: a.anchors,
        epochs: a.epochs,
        mining,
        radii: quarry_geo::Radii { r1: a.r1, r2: a.r2, max_yaw_deg: a.max_yaw_deg },
        search: a.search,
        features: a.features,
        max_age: a.max_age_steps,
        max_lead_steps: a.max_lead_steps,
        tuples_per_step: a.tuples_per_step,
        paper: a.paper,
        start_batch: a.start_batch,
    };
    match crate::run(&cfg, quarry_ipc::stop_flag()) {
        Ok(r) => {
            println!(
                "miner {}: {} tuples, {} anchors skipped (no positive), {} skipped (no room for the negatives), {} batches",
                cfg.worker, r.tuples, r.skipped, r.no_room, r.batches
            );
            ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("error: miner {}: {e}", cfg.worker);
            if e.is_configuration() {
                return ExitCode::from(quarry_ipc::EXIT_FATAL);
            }
            ExitCode::FAILURE
        }
    }
}
