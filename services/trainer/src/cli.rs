//! Command line of the trainer process: parses its flags and calls [`crate::run`]; the binary
//! and `quarry serve trainer` both enter here.

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

use clap::Parser;

use crate::{Arch, LossConfig, LossKind, TrainSetup, TrainerConfig, VolumeForm};

/// Trains the network on the decoders' batches and publishes embeddings to the feature cache.
#[derive(Debug, Parser)]
#[command(name = "quarry-trainer", version)]
struct Args {
    #[command(flatten)]
    input: quarry_ipc::StepInput,
    /// Network: small, small-relu, vgg16-netvlad, vgg16-flat.
    #[arg(long, default_value = "small")]
    arch: String,
    /// Loss: triplet, quadruplet, lazy-triplet, lazy-quadruplet, evil-triplet, evil-quadruplet,
    /// triplet-distance, triplet-huber, volume, volume-triplet, volume-ratio, multi-similarity.
    #[arg(long, default_value = "triplet")]
    loss: String,
    /// Volume loss form: plain (as released), log, hinged.
    #[arg(long, default_value = "plain")]
    volume_form: String,
    /// Weight of the triplet term of volume-triplet and volume-ratio.
    #[arg(long, default_value_t = 1.0)]
    triplet_weight: f64,
    /// Margin of the triplet terms, in squared feature distance (the paper's 0.1; volume-ratio:
    /// of log distances).
    #[arg(long, default_value_t = 0.1)]
    margin: f64,
    /// Learning rate at step 0.
    #[arg(long, default_value_t = 5e-6)]
    lr: f64,
    /// Learning-rate schedule: epoch (lr · decay^epoch, the released code's), step (lr ·
    /// decay^(step / --lr-decay-steps)), cosine (from lr to --lr-min over --lr-steps), constant.
    #[arg(long, default_value = "epoch")]
    lr_schedule: String,
    /// Learning-rate factor per epoch (epoch) or per --lr-decay-steps steps (step).
    #[arg(long, default_value_t = 0.5)]
    lr_decay: f64,
    /// Steps between two decays of the step schedule.
    #[arg(long, default_value_t = 0)]
    lr_decay_steps: u64,
    /// Steps over which the cosine schedule falls to --lr-min (default: the run's --steps).
    #[arg(long)]
    lr_steps: Option<u64>,
    /// The lowest learning rate any schedule reaches.
    #[arg(long, default_value_t = 0.0)]
    lr_min: f64,
    /// Seed of the initialisation.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Dimension of the embeddings published to the feature cache.
    #[arg(long, default_value_t = 256)]
    cache_dim: usize,
    /// Do not publish embeddings to the feature cache.
    #[arg(long)]
    no_publish: bool,
    /// ImageNet weights in torchvision naming (safetensors; see the README, "ImageNet weights").
    #[arg(long)]
    weights: Option<PathBuf>,
    /// cpu, cuda or auto.
    #[arg(long, default_value = "auto")]
    device: String,
    /// libtorch threads (CPU).
    #[arg(long, default_value_t = 1)]
    threads: i32,
    /// Checkpoint directory.
    #[arg(long)]
    checkpoint_dir: PathBuf,
    /// Checkpoint every this many steps (and at the end).
    #[arg(long, default_value_t = 200)]
    checkpoint_every: u64,
    /// Continue from the latest checkpoint in --checkpoint-dir.
    #[arg(long)]
    resume: bool,
    /// Continue from this checkpoint directory (`.../step-<N>`).
    #[arg(long)]
    resume_from: Option<PathBuf>,
    /// Extra train images embedded and published per step (cache refresh; the paper's rate is 10).
    #[arg(long, default_value_t = 10)]
    refresh_per_step: usize,
    /// Stop cleanly with a checkpoint after this many minutes.
    #[arg(long)]
    max_minutes: Option<f64>,
    /// Publish the weights into this directory for the refreshers (default: never).
    #[arg(long)]
    weights_dir: Option<PathBuf>,
    /// Steps between published weights.
    #[arg(long, default_value_t = 50)]
    weights_every: u64,
    /// Write loss and feature distances by the anchor's condition here (conditions.jsonl and
    /// TensorBoard scalars; default: off).
    #[arg(long)]
    diagnostics_dir: Option<PathBuf>,
    /// Steps per diagnostics record.
    #[arg(long, default_value_t = 100)]
    diagnostics_every: u64,
}

fn config(a: Args) -> Result<TrainerConfig, String> {
    let arch = Arch::parse(&a.arch).ok_or_else(|| format!("--arch {}: use {}", a.arch, Arch::NAMES))?;
    let loss = LossKind::parse(&a.loss).ok_or_else(|| {
        let names: Vec<&str> = LossKind::ALL.iter().map(|k| k.name()).collect();
        format!("--loss {}: use one of {}", a.loss, names.join(", "))
    })?;
    let volume_form = match a.volume_form.as_str() {
        "plain" => VolumeForm::Plain,
        "log" => VolumeForm::Log,
        "hinged" => VolumeForm::Hinged,
        other => return Err(format!("--volume-form {other}: use plain, log or hinged")),
    };
    if !(a.triplet_weight >= 0.0 && a.triplet_weight.is_finite()) {
        return Err(format!("--triplet-weight {}: use a finite weight >= 0", a.triplet_weight));
    }
    if !(a.margin >= 0.0 && a.margin.is_finite()) {
        return Err(format!("--margin {}: use a finite margin >= 0", a.margin));
    }
    if !(a.lr > 0.0 && a.lr.is_finite()) {
        return Err(format!("--lr {}: must be positive", a.lr));
    }
    let lr_schedule = crate::LrSchedule::parse(
        &a.lr_schedule,
        a.lr_decay,
        a.lr_decay_steps,
        a.lr_steps.unwrap_or(a.input.steps),
        a.lr_min,
    )
    .map_err(|e| format!("--lr-schedule {}: {e}", a.lr_schedule))?;
    tch::set_num_threads(a.threads.max(1));
    let device = crate::device::choose(&a.device)?;
    let resume = match (a.resume, a.resume_from) {
        (_, Some(p)) => Some(Some(p)),
        (true, None) => Some(None),
        (false, None) => None,
    };
    Ok(TrainerConfig {
        input: a.input,
        setup: TrainSetup {
            arch,
            loss,
            loss_cfg: LossConfig {
                volume_form,
                triplet_weight: a.triplet_weight,
                m1: a.margin,
                ..LossConfig::default()
            },
            lr: a.lr,
            lr_schedule,
            seed: a.seed,
            cache_dim: a.cache_dim,
            weights: a.weights,
            device,
        },
        checkpoint_dir: a.checkpoint_dir,
        checkpoint_every: a.checkpoint_every,
        resume,
        publish_features: !a.no_publish,
        refresh_per_step: a.refresh_per_step,
        // An infinite or absurd budget means no budget (never a panic in Duration).
        max_time: a.max_minutes.and_then(|m| Duration::try_from_secs_f64(m.max(0.0) * 60.0).ok()),
        weights_dir: a.weights_dir,
        weights_every: a.weights_every,
        diagnostics_dir: a.diagnostics_dir,
        diagnostics_every: a.diagnostics_every,
    })
}

/// Runs the process with command-line `args` (program name first), as its binary does.
pub fn main_from(args: impl IntoIterator<Item = std::ffi::OsString>) -> ExitCode {
    let a = Args::parse_from(args);
    let _ = tracing_subscriber::fmt().with_writer(std::io::stderr).with_ansi(false).try_init();
    quarry_ipc::quiet_logs();
    let cfg = match config(a) {
        Ok(c) => c,
        Err(e) => {
            eprintln!("error: trainer: {e}");
            return ExitCode::FAILURE;
        }
    };
    println!(
        "trainer: {} on {:?}, loss {}, lr {:e} ({:?}), checkpoints in {}",
        cfg.setup.arch.name(),
        cfg.setup.device,
        cfg.setup.loss.name(),
        cfg.setup.lr,
        cfg.setup.lr_schedule,
        cfg.checkpoint_dir.display()
    );
    match crate::run(&cfg, quarry_ipc::stop_flag()) {
        Ok(r) => {
            let n = (r.steps - r.first_step).max(1) as f64;
            println!(
                "trainer: steps {}..{}, loss {:.5} (last 50: {:.5}), {:.3} steps/s, compute {:.3} s/step, input stall {:.1}%, {} checkpoints, {} duplicate batches",
                r.first_step,
                r.steps,
                r.last_loss,
                r.recent_loss,
                n / r.total_s.max(1e-9),
                r.compute_s / n,
                100.0 * r.stall_s / r.total_s.max(1e-9),
                r.checkpoints,
                r.duplicates
            );
            ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("error: trainer: {e}");
            ExitCode::FAILURE
        }
    }
}
