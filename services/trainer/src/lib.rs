//! The trainer process (tch / libtorch): consumes decoded batches in step order from the
//! decoders' shared memory, computes the paper's losses on the network's descriptors, takes
//! Adam steps, publishes the embeddings it has just computed to the feature cache (no extra
//! forward pass), reports loss and throughput to the launcher, and checkpoints.
//!
//! # Layout
//! - [`model`]: VGG16 + NetVLAD, flattened VGG16, small CNN + NetVLAD (torchvision names).
//! - [`loss`]: every loss of the paper.
//! - [`adam`]: Adam with exportable moments; [`checkpoint`]: atomic checkpoints and resume.
//! - [`Trainer`]: one gradient step on a batch (used by the service loop, the tests and eval).
//! - [`run`]: the service loop, like the null trainer's (step s from decoder s mod J).
//! - [`extract`]: descriptors of store images for evaluation.
//! - [`embed`]: cache embeddings without training (refreshers), published weights.
//! - [`device`]: CPU or CUDA (libtorch_cuda is loaded explicitly, see there).
//! - [`diagnose`]: loss and feature distances by the anchor's condition, over steps.

pub mod adam;
pub mod checkpoint;
pub mod cli;
pub mod device;
pub mod diagnose;
pub mod embed;
pub mod extract;
pub mod loss;
pub mod model;

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use tch::{Device, Kind, Tensor};

use quarry_ipc::{features_qos, Heartbeat, SliceSender, StepInput, StepReader};
use quarry_proto::{
    control, features_service, process, role, BatchHeader, FeatureUpdateHeader, MAX_UPDATE_ROWS, NO_REQUEST, NO_STEP,
    NO_WINDOW,
};

pub use adam::Adam;
pub use checkpoint::{CheckpointError, TrainState};
pub use loss::{LossConfig, LossKind, Tuples, VolumeForm};
pub use model::{Arch, Network};
pub use quarry_schedule::LrSchedule;

/// How long the trainer waits for its next batch before it publishes the weights of the step
/// it waits at: long enough that a pipeline keeping up never pays a save, short against a
/// paper window's refresh, which waits for those weights.
const PUBLISH_AFTER_WAITING: std::time::Duration = std::time::Duration::from_millis(20);

/// Says at once, in the last heartbeat sent, that the weights of `step` are published (the
/// trainer at `step`, its last step from mining batch `position.1` of first step `position.2`).
fn announce(beat: &mut Heartbeat, step: u64, position: (u64, u64, u64)) {
    beat.amend(|c| {
        (c.step, c.batch, c.batch_first_step) = (step, position.1, position.2);
        c.window_step = step;
    });
}

/// What the network is trained with.
#[derive(Clone, Debug)]
pub struct TrainSetup {
    /// Network.
    pub arch: Arch,
    /// Loss.
    pub loss: LossKind,
    /// Loss constants.
    pub loss_cfg: LossConfig,
    /// Learning rate at step 0.
    pub lr: f64,
    /// How the rate falls over the run ([`LrSchedule`]).
    pub lr_schedule: LrSchedule,
    /// Seed of the initialisation and the projection.
    pub seed: u64,
    /// Dimension of the embeddings published to the cache.
    pub cache_dim: usize,
    /// ImageNet weights (torchvision naming, safetensors) to start from.
    pub weights: Option<PathBuf>,
    /// Where the parameters live.
    pub device: Device,
}

/// How a batch's images form tuples (from the decoder's roles).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Layout {
    /// Tuples.
    pub tuples: i64,
    /// Positives per tuple.
    pub positives: i64,
    /// Negatives per tuple.
    pub negatives: i64,
    /// Whether each tuple ends with the other negative.
    pub other: bool,
}

impl Layout {
    /// Reads the layout from a batch header; errors when tuples are not uniform.
    pub fn of(h: &BatchHeader) -> Result<Self, String> {
        let per = h.images_per_tuple as usize;
        let n = h.n_images as usize;
        if per == 0 || !n.is_multiple_of(per) {
            return Err(format!("{n} images do not split into tuples of {per}"));
        }
        let roles: Vec<u8> = h.roles[..per].iter().map(|r| r & !role::MISSING).collect();
        let count = |r: u8| roles.iter().filter(|&&x| x == r).count() as i64;
        let l = Self {
            tuples: (n / per) as i64,
            positives: count(role::POSITIVE),
            negatives: count(role::NEGATIVE),
            other: count(role::OTHER) == 1,
        };
        if roles[0] != role::ANCHOR || l.positives == 0 || l.negatives == 0 {
            return Err("a tuple needs an anchor first, positives and negatives".into());
        }
        Ok(l)
    }
}

/// What one step produced.
pub struct StepOut {
    /// Loss value.
    pub loss: f64,
    /// Projected, L2-normalised embeddings of the batch's images (n × cache_dim), on the CPU.
    pub embeddings: Tensor,
    /// For the diagnostics, left on the device until they are read: each tuple's loss (T), and
    /// the squared feature distances of its positives (T, P) and negatives (T, N) to its anchor.
    /// None when the loss is not finite.
    pub details: Option<[Tensor; 3]>,
}

/// The network, its optimizer and what a step needs.
pub struct Trainer {
    /// Network.
    pub net: Network,
    /// Optimizer state.
    pub adam: Adam,
    /// Setup.
    pub setup: TrainSetup,
    projection: Tensor,
}

/// Why the trainer could not start or stopped with an error.
#[derive(Debug, thiserror::Error)]
pub enum TrainerError {
    /// Settings are unusable.
    #[error("trainer: {0}")]
    Config(String),
    /// A checkpoint failed.
    #[error(transparent)]
    Checkpoint(#[from] CheckpointError),
    /// libtorch failed.
    #[error("libtorch: {0}")]
    Torch(#[from] tch::TchError),
    /// The store did not open.
    #[error(transparent)]
    Store(#[from] quarry_store::StoreOpenError),
    /// A channel failed.
    #[error(transparent)]
    Ipc(#[from] quarry_ipc::IpcError),
    /// Reading a step failed (channel, layout, starvation).
    #[error(transparent)]
    Step(#[from] quarry_ipc::StepError),
    /// A batch is unusable.
    #[error("step {step}: {detail}")]
    BadBatch {
        /// Step.
        step: u64,
        /// Why.
        detail: String,
    },
}

impl Trainer {
    /// A fresh network (seeded) with optional ImageNet weights, and fresh Adam moments.
    pub fn new(setup: TrainSetup) -> Result<Self, TrainerError> {
        tch::manual_seed(setup.seed as i64);
        let mut net = Network::new(setup.arch, setup.device);
        if let Some(w) = &setup.weights {
            let missing =
                net.load_weights(w).map_err(|e| TrainerError::Config(format!("weights {}: {e}", w.display())))?;
            let convs_missing = missing.iter().filter(|m| m.starts_with("features.")).count();
            if convs_missing > 0 {
                return Err(TrainerError::Config(format!(
                    "weights {} lack {convs_missing} conv parameters of {} (e.g. {}): export torchvision's VGG16 state dict",
                    w.display(),
                    setup.arch.name(),
                    missing[0]
                )));
            }
        }
        let projection = embed::projection(net.dim() as usize, setup.cache_dim, setup.seed, setup.device)?;
        let adam = Adam::new(&net.vs);
        Ok(Self { net, adam, setup, projection })
    }

    /// Learning rate of `step` (in mining epoch `epoch`) under the setup's schedule.
    pub fn lr_at(&self, step: u64, epoch: u64) -> f64 {
        self.setup.lr_schedule.rate(self.setup.lr, step, epoch)
    }

    /// Projects descriptors to the cache's embeddings (L2-normalised, CPU f32).
    pub fn embed(&self, desc: &Tensor) -> Tensor {
        embed::project(desc, &self.projection)
    }

    /// One Adam step on a batch of training step `step` (in mining epoch `epoch`): `x`
    /// preprocessed images (n, 3, H, W) laid out as `layout`, `dist_m` (tuples, positives)
    /// anchor–positive distances in metres, `distinct_p` the distinct positives per tuple
    /// ([`distinct_positives`]; None: all distinct).
    pub fn step(
        &mut self,
        x: &Tensor,
        layout: Layout,
        dist_m: &Tensor,
        distinct_p: Option<&Tensor>,
        step: u64,
        epoch: u64,
    ) -> StepOut {
        let desc = self.net.forward_preprocessed(x);
        // A diverged network gives non-finite descriptors, on which the volume loss's SVD would
        // abort; report it as a non-finite loss (the caller's clear error) without a step.
        if desc.isfinite().all().int64_value(&[]) == 0 {
            let embeddings = tch::no_grad(|| self.embed(&desc.detach()));
            return StepOut { loss: f64::NAN, embeddings, details: None };
        }
        let (a, p, n, o) = loss::split_tuples(&desc, layout.tuples, layout.positives, layout.negatives, layout.other);
        let dist = dist_m.to_device(desc.device()).to_kind(desc.kind());
        let t = Tuples { a: &a, p: &p, n: &n, o: o.as_ref(), dist_m: &dist, distinct_p };
        let per = loss::per_tuple(self.setup.loss, &t, &self.setup.loss_cfg);
        let l = per.mean(None::<Kind>);
        l.backward();
        let lr = self.lr_at(step, epoch);
        self.adam.step(&self.net.vs, lr);
        let (dp, dn) = tch::no_grad(|| loss::distances(&t));
        let embeddings = tch::no_grad(|| self.embed(&desc.detach()));
        StepOut { loss: l.double_value(&[]), embeddings, details: Some([per.detach(), dp, dn]) }
    }
}

/// Settings of the trainer process.
#[derive(Clone, Debug)]
pub struct TrainerConfig {
    /// Store, run, decoders, steps (in total, counting those before a resume), prefetch, timeout.
    pub input: StepInput,
    /// Network, loss, optimiser.
    pub setup: TrainSetup,
    /// Checkpoint directory.
    pub checkpoint_dir: PathBuf,
    /// Checkpoint every this many steps (and at the end).
    pub checkpoint_every: u64,
    /// Continue from the latest checkpoint in `checkpoint_dir`, or from this one.
    pub resume: Option<Option<PathBuf>>,
    /// Publish embeddings to the feature cache.
    pub publish_features: bool,
    /// Extra train images forwarded (no gradient) and published each step, round-robin over
    /// the train split, so cache rows of images not in recent tuples stay fresh (the paper's
    /// cache re-embeds 1250 rows every 125 training batches: 10 a step).
    pub refresh_per_step: usize,
    /// Stop (cleanly, with a checkpoint) after this long.
    pub max_time: Option<Duration>,
    /// Publish the weights here every `weights_every` steps (and at the start) for the
    /// refreshers (None: never).
    pub weights_dir: Option<PathBuf>,
    /// Steps between two published weights.
    pub weights_every: u64,
    /// Write the per-condition diagnostics ([`diagnose`]) here (None: off).
    pub diagnostics_dir: Option<PathBuf>,
    /// Steps per diagnostics record.
    pub diagnostics_every: u64,
}

/// What the trainer did.
#[derive(Debug, Default, Clone)]
pub struct TrainerReport {
    /// First step of this process (> 0 after a resume).
    pub first_step: u64,
    /// Steps done in total.
    pub steps: u64,
    /// Loss of the last step.
    pub last_loss: f64,
    /// Mean loss of the last 50 steps.
    pub recent_loss: f64,
    /// Seconds waiting for input after the first batch.
    pub stall_s: f64,
    /// Seconds from the first batch on.
    pub total_s: f64,
    /// Seconds of the forward/backward/update work.
    pub compute_s: f64,
    /// Duplicate batches dropped.
    pub duplicates: u64,
    /// Checkpoints written.
    pub checkpoints: u64,
    /// Images of its `refresh_per_step` extras that failed to decode (not published as rows).
    pub undecodable: u64,
}

/// A received batch, converted on the device.
struct Received {
    x: Tensor,
    layout: Layout,
    dist: Tensor,
    ids: Vec<u64>,
    /// Whether each image was zero-filled by its decoder (its record failed to decode).
    missing: Vec<bool>,
    epoch: u64,
    batch: u64,
    batch_first_step: u64,
    /// Images per tuple.
    per_tuple: usize,
    /// Distinct positives per tuple (tuples, int64).
    distinct_p: Tensor,
    /// The images' size `[width, height]`, as the decoders made them.
    size: [u32; 2],
}

/// The number of distinct positive ids of each tuple of `ids` (tuples of `per` images: the
/// anchor, then `positives` positives), as a (tuples) int64 tensor: a miner repeats positives
/// where a place has fewer true matches than the tuple has slots.
pub fn distinct_positives(ids: &[u64], per: usize, positives: usize) -> Tensor {
    let counts: Vec<i64> = ids
        .chunks(per.max(1))
        .map(|t| {
            let p = &t[1..(1 + positives).min(t.len())];
            p.iter().enumerate().filter(|(i, id)| !p[..*i].contains(id)).count() as i64
        })
        .collect();
    Tensor::from_slice(&counts)
}

fn receive(net: &Network, h: &BatchHeader, px: &[u8], step: u64, n_store: usize) -> Result<Received, TrainerError> {
    let bad = |detail: String| TrainerError::BadBatch { step, detail };
    if h.step != step {
        return Err(bad(format!("received step {} in its place: steps were skipped", h.step)));
    }
    let layout = Layout::of(h).map_err(bad)?;
    let (n, hh, ww) = (h.n_images as i64, h.height as i64, h.width as i64);
    if px.len() as i64 != n * hh * ww * 3 {
        return Err(bad(format!("payload of {} bytes for {n} images of {ww}x{hh}", px.len())));
    }
    let ids = h.ids[..n as usize].to_vec();
    let missing = h.roles[..n as usize].iter().map(|r| r & role::MISSING != 0).collect();
    if ids.iter().any(|&id| id as usize >= n_store) {
        return Err(bad("image ids out of range".into()));
    }
    // SAFETY: `px` lives until this function returns; the tensor is only used to compute the
    // preprocessed copy below (the u8 → f32 conversion on the device), then dropped.
    let raw = unsafe { Tensor::from_blob(px.as_ptr(), &[n, hh, ww, 3], &[], Kind::Uint8, Device::Cpu) };
    let x = net.preprocess(&raw);
    drop(raw);
    let per = h.images_per_tuple as usize;
    let mut dist = Vec::with_capacity((layout.tuples * layout.positives) as usize);
    for t in 0..layout.tuples as usize {
        dist.extend_from_slice(&h.dist_m[t * per + 1..t * per + 1 + layout.positives as usize]);
    }
    let dist = Tensor::from_slice(&dist).view([layout.tuples, layout.positives]);
    let distinct_p = distinct_positives(&ids, per, layout.positives as usize);
    Ok(Received {
        size: [h.width, h.height],
        x,
        layout,
        dist,
        ids,
        missing,
        epoch: h.epoch,
        batch: h.batch,
        batch_first_step: h.batch_first_step,
        per_tuple: per,
        distinct_p,
    })
}

/// Trains until `cfg.input.steps` are done or `stop`; checkpoints every `checkpoint_every` and at the end.
pub fn run(cfg: &TrainerConfig, stop: &AtomicBool) -> Result<TrainerReport, TrainerError> {
    // SAFETY: quarry never modifies a committed store in place.
    let store = unsafe { quarry_store::Store::open(&cfg.input.store) }?;
    let mut trainer = Trainer::new(cfg.setup.clone())?;
    let mut report = TrainerReport::default();
    let mut position = (0u64, 0u64, 0u64); // (epoch, batch, batch_first_step)
                                           // The size of the images trained on, recorded in every checkpoint so that evaluation,
                                           // localization and export use the same scale (known once a batch has arrived).
    let mut input_size: Option<[u32; 2]> = None;
    if let Some(from) = &cfg.resume {
        let ckpt = match from {
            Some(p) => p.clone(),
            None => checkpoint::latest(&cfg.checkpoint_dir)?,
        };
        let s = checkpoint::load(&ckpt, &mut trainer.net, &mut trainer.adam)?;
        tracing::info!(step = s.step, ckpt = %ckpt.display(), "resumed");
        report.first_step = s.step;
        report.last_loss = s.last_loss;
        position = (s.epoch, s.batch, s.batch_first_step);
        input_size = s.input_size;
    }
    let node = quarry_ipc::node("trainer")?;
    let mut input = StepReader::open(&node, &cfg.input, store.len() as u64)?;
    let updates = if cfg.publish_features {
        Some(SliceSender::<FeatureUpdateHeader>::open_slice(
            &node,
            &features_service(&cfg.input.run_id),
            features_qos(),
            MAX_UPDATE_ROWS * cfg.setup.cache_dim * 2,
        )?)
    } else {
        None
    };
    // Pulsed: a large network's step on a CPU, or a checkpoint's fsync, can outlast hang_s.
    let mut beat = Heartbeat::open_pulsed(&node, &cfg.input.run_id, process::TRAINER, 0)?;
    let save = |trainer: &Trainer, step: u64, loss: f64, pos: (u64, u64, u64), input_size: Option<[u32; 2]>| {
        let state = TrainState {
            format: 1,
            step,
            epoch: pos.0,
            batch: pos.1,
            batch_first_step: pos.2,
            adam_t: trainer.adam.t,
            lr: trainer.lr_at(step, pos.0),
            seed: trainer.setup.seed,
            arch: trainer.setup.arch,
            loss: trainer.setup.loss.name().to_string(),
            last_loss: loss,
            input_size,
        };
        checkpoint::save(&cfg.checkpoint_dir, &trainer.net, &trainer.adam, &state)
    };
    let mut recent: std::collections::VecDeque<f64> = std::collections::VecDeque::new();
    let mut step = report.first_step;
    let started = Instant::now();
    let train_ids: Vec<u64> =
        store.entries().iter().filter(|e| e.split == quarry_store::Split::Train as u8).map(|e| e.image_id).collect();
    let mut refresh_img = quarry_store::RgbImage::new(1, 1);
    // The step of the newest weights published (in every heartbeat: the cache pins a paper
    // window's refresh to weights from close enough to the steps that train it).
    // Every new one is announced at once (a window's refresh may wait for it): `announced` is
    // the step of the newest a heartbeat has carried.
    let (mut published, mut announced) = (None, None);
    if let Some(dir) = &cfg.weights_dir {
        embed::publish_weights(dir, &trainer.net, step)?;
        published = Some(step);
        // The first paper window is embedded with these, before the first step can be made.
        announce(&mut beat, step, position);
        announced = published;
    }
    // The diagnostics are a view of the run: when they cannot be written the run goes on.
    let mut diagnostics = cfg.diagnostics_dir.as_ref().and_then(|dir| {
        let names = store.manifest().conditions.clone();
        let cond_of: Vec<u8> = store.entries().iter().map(|e| e.condition).collect();
        diagnose::ConditionLog::open(dir, names, cond_of, cfg.diagnostics_every, cfg.resume.is_some())
            .map_err(|e| tracing::warn!("{e}; training goes on without per-condition diagnostics"))
            .ok()
    });
    while step < cfg.input.steps && !stop.load(Ordering::Relaxed) {
        if cfg.max_time.is_some_and(|m| started.elapsed() >= m) {
            tracing::info!(step, "time budget reached; stopping with a checkpoint");
            break;
        }
        // Waiting for input (under the paper policy, at every window's start, for the window's
        // refresh): the weights of this step are published, so the refresh can use them.
        if let Some(dir) = cfg.weights_dir.as_ref().filter(|_| announced != Some(step)) {
            if !input.arrived(step, PUBLISH_AFTER_WAITING)? {
                if published != Some(step) {
                    embed::publish_weights(dir, &trainer.net, step)?;
                    published = Some(step);
                }
                announce(&mut beat, step, position);
                announced = published;
            }
        }
        let r = input.next(step, |h, px| receive(&trainer.net, h, px, step, store.len()))??;
        input_size = Some(r.size);
        let tc = Instant::now();
        let out = trainer.step(&r.x, r.layout, &r.dist, Some(&r.distinct_p), step, r.epoch);
        report.compute_s += tc.elapsed().as_secs_f64();
        if !out.loss.is_finite() {
            return Err(TrainerError::BadBatch {
                step,
                detail: format!("loss is {} (lower the learning rate?)", out.loss),
            });
        }
        if let Some(tx) = &updates {
            // A zero-filled image (its record failed to decode) has no row: listed as failed.
            let keep: Vec<i64> = (0..r.ids.len() as i64).filter(|&i| !r.missing[i as usize]).collect();
            let failed: Vec<u64> = r.ids.iter().zip(&r.missing).filter(|m| *m.1).map(|m| *m.0).collect();
            let ids: Vec<u64> = keep.iter().map(|&i| r.ids[i as usize]).collect();
            let emb = out.embeddings.index_select(0, &Tensor::from_slice(&keep));
            embed::publish_rows(tx, step, &ids, &emb, &failed, NO_REQUEST, NO_WINDOW)?;
            if cfg.refresh_per_step > 0 && !train_ids.is_empty() {
                let ids: Vec<u64> = (0..cfg.refresh_per_step)
                    .map(|k| train_ids[(step as usize * cfg.refresh_per_step + k) % train_ids.len()])
                    .collect();
                let size = Some((r.size[0], r.size[1]));
                let e =
                    embed::embed_store_images(&trainer.net, &trainer.projection, &store, &ids, size, &mut refresh_img)?;
                report.undecodable += e.failed.len() as u64;
                if let Some((id, why)) = e.failed.first() {
                    tracing::warn!(id, total = report.undecodable, "image not embedded: {why}");
                }
                embed::publish_rows(tx, step, &e.ids, &e.emb, &e.failed_ids(), NO_REQUEST, NO_WINDOW)?;
            }
        }
        step += 1;
        if let (Some(d), Some(details)) = (diagnostics.as_mut(), &out.details) {
            let [per, dp, dn] = details.each_ref().map(|x| {
                Vec::<f32>::try_from(x.to_device(Device::Cpu).to_kind(Kind::Float).flatten(0, -1)).unwrap_or_default()
            });
            let loss: Vec<f64> = per.into_iter().map(f64::from).collect();
            let t = diagnose::StepTuples {
                ids: &r.ids,
                per_tuple: r.per_tuple,
                loss: &loss,
                d_ap: &dp,
                d_an: &dn,
                positives: r.layout.positives as usize,
                negatives: r.layout.negatives as usize,
            };
            // The diagnostics are a view: a failed write turns them off, training goes on.
            if let Err(e) = d.record(step, &t) {
                tracing::warn!("{e}; per-condition diagnostics stop here");
                diagnostics = None;
            }
        }
        if let Some(dir) = cfg.weights_dir.as_ref().filter(|_| cfg.weights_every > 0 && step % cfg.weights_every == 0) {
            embed::publish_weights(dir, &trainer.net, step)?;
            published = Some(step);
        }
        position = (r.epoch, r.batch, r.batch_first_step);
        report.last_loss = out.loss;
        recent.push_back(out.loss);
        if recent.len() > 50 {
            recent.pop_front();
        }
        if cfg.checkpoint_every > 0 && step % cfg.checkpoint_every == 0 && step < cfg.input.steps {
            match save(&trainer, step, out.loss, position, input_size) {
                Ok(_) => report.checkpoints += 1,
                // A full disk: the previous checkpoint is intact; training goes on and the
                // next checkpoint tries again.
                Err(e) => tracing::error!(step, "checkpoint failed ({e}); the previous checkpoint stays loadable"),
            }
        }
        let elapsed = input.elapsed_s().max(1e-9);
        let lr = trainer.lr_at(step - 1, r.epoch);
        let fill = |c: &mut quarry_proto::Control| {
            c.step = step;
            c.count = (step - report.first_step) * r.layout.tuples as u64;
            c.batch = position.1;
            c.batch_first_step = position.2;
            c.figures[0] = input.stall_fraction() as f32;
            c.figures[1] = out.loss as f32;
            c.figures[2] = lr as f32;
            c.figures[4] = ((step - report.first_step) as f64 / elapsed) as f32;
            c.window_step = published.unwrap_or(NO_STEP);
            // The age of the rows trained on, at the step that trained them, and the hard
            // slots that fell back, over the last steps (what the miners find now).
            input.trained.fill(c);
        };
        if step == cfg.input.steps {
            beat.now(control::DONE, fill);
        } else if announced != published {
            // New weights (every weights_every steps): said now, not at the next period.
            beat.now(control::HEARTBEAT, fill);
            announced = published;
        } else {
            beat.maybe(fill);
        }
    }
    report.steps = step;
    report.recent_loss = recent.iter().sum::<f64>() / recent.len().max(1) as f64;
    report.total_s = input.elapsed_s();
    report.stall_s = input.stall_s;
    report.duplicates = input.duplicates;
    if step > report.first_step {
        save(&trainer, step, report.last_loss, position, input_size).map_err(|e| {
            let kept = checkpoint::latest(&cfg.checkpoint_dir).map_or("no earlier checkpoint".to_string(), |p| {
                format!("the previous checkpoint {} stays loadable", p.display())
            });
            TrainerError::Config(format!("the final checkpoint at step {step} failed ({e}); {kept}"))
        })?;
        report.checkpoints += 1;
    }
    Ok(report)
}
