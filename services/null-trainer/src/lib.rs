//! The null trainer: consumes decoded batches in step order exactly as the real trainer will,
//! checks what arrived (step, ids, roles, pixel checksum), optionally sleeps a simulated step
//! time, and measures input stall, so the whole pipeline runs and is tested without libtorch.
//!
//! # Layout
//! - [`TrainerConfig`], [`run`]: step s is read from decoder s mod J's batch service.
//! - [`TrainerReport`]: steps, images, stall, and a digest of every step's ids (equal digests =
//!   the same tuple stream, whatever the number of miners and decoders).

pub mod cli;

use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use quarry_ipc::{features_qos, Heartbeat, SliceSender, StepInput, StepReader};
use quarry_proto::{
    control, features_service, pixel_checksum, process, role, BatchHeader, FeatureUpdateHeader, MAX_UPDATE_ROWS,
    NO_IMAGE, NO_REQUEST, NO_WINDOW,
};
use quarry_store::Store;

/// Settings of the null trainer.
#[derive(Clone, Debug)]
pub struct TrainerConfig {
    /// Store, run, decoders, steps (in total, counting those before a resume), prefetch, timeout.
    pub input: StepInput,
    /// Simulated compute time per step.
    pub step_time: Duration,
    /// Publish random feature updates of this dimension for every image of every step (None:
    /// none), so the feature cache and the miners' re-mapping run without a network.
    pub feature_dim: Option<usize>,
}

/// Why the trainer stopped with an error.
#[derive(Debug, thiserror::Error)]
pub enum TrainerError {
    /// The store did not open.
    #[error(transparent)]
    Store(#[from] quarry_store::StoreOpenError),
    /// The channel failed.
    #[error(transparent)]
    Ipc(#[from] quarry_ipc::IpcError),
    /// A batch is not what it should be.
    #[error("step {step}: {detail}")]
    BadBatch {
        /// Step.
        step: u64,
        /// What is wrong.
        detail: String,
    },
    /// Reading a step failed (channel, layout, starvation).
    #[error(transparent)]
    Step(#[from] quarry_ipc::StepError),
}

/// What the trainer saw.
#[derive(Debug, Default, Clone, PartialEq)]
pub struct TrainerReport {
    /// Steps consumed.
    pub steps: u64,
    /// Images consumed.
    pub images: u64,
    /// Images flagged missing (corrupt records).
    pub missing: u64,
    /// Seconds spent waiting for the first batch (start-up).
    pub startup_s: f64,
    /// Seconds spent waiting for input after the first batch.
    pub stall_s: f64,
    /// Seconds from the first batch to the end.
    pub total_s: f64,
    /// The steps trained, in order (this rank's: s mod ranks = rank).
    pub trained: Vec<u64>,
    /// Per step: a digest of its image ids and roles.
    pub digests: Vec<u64>,
    /// Per step: its mining batch, that batch's first step and its tuples' anchors (what a
    /// restart realigns on, kept for the step log).
    pub layout: Vec<(u64, u64, Vec<u64>)>,
    /// Per step: the stamp of its oldest hard row and its miners' bound on the step that
    /// trains it ([`quarry_proto::NO_STEP`]: none), for the step log.
    pub rows: Vec<(u64, u64)>,
    /// The hard rows trained on ([`quarry_ipc::TrainedRows`]): ages, fallback, late steps.
    pub trained_rows: quarry_ipc::TrainedRows,
    /// Batches received twice (re-sent by a restarted decoder) and dropped.
    pub duplicates: u64,
    /// Feature rows published to the cache.
    pub feature_rows: u64,
    /// Malformed batches refused.
    pub rejected: u64,
}

impl TrainerReport {
    /// Fraction of the run (after start-up) spent waiting for input.
    pub fn stall_fraction(&self) -> f64 {
        if self.total_s > 0.0 {
            self.stall_s / self.total_s
        } else {
            0.0
        }
    }
}

fn check(h: &BatchHeader, px: &[u8], step: u64, n_images: usize) -> Result<u64, String> {
    if h.step != step {
        return Err(format!("received step {} in its place: steps were skipped", h.step));
    }
    let len = h.n_images as usize * h.width as usize * h.height as usize * 3;
    if px.len() != len {
        return Err(format!("payload of {} bytes for {} images of {}x{}", px.len(), h.n_images, h.width, h.height));
    }
    if pixel_checksum(px) != h.pixel_checksum {
        return Err("pixel checksum mismatch: the batch was changed in flight".into());
    }
    let n = h.n_images as usize;
    if h.ids[..n].iter().any(|&id| id == NO_IMAGE || id as usize >= n_images)
        || h.ids[n..].iter().any(|&id| id != NO_IMAGE)
    {
        return Err("image ids out of range".into());
    }
    let per = h.images_per_tuple as usize;
    if per == 0 || !n.is_multiple_of(per) || (0..n / per).any(|t| h.roles[t * per] & !role::MISSING != role::ANCHOR) {
        return Err("every tuple must start with its anchor".into());
    }
    // A digest of ids and roles: the tuple stream's fingerprint.
    let mut bytes = Vec::with_capacity(n * 9);
    for k in 0..n {
        bytes.extend_from_slice(&h.ids[k].to_le_bytes());
        bytes.push(h.roles[k]);
    }
    Ok(pixel_checksum(&bytes))
}

/// What the trainer keeps of a received batch.
struct Received {
    digest: u64,
    ids: Vec<u64>,
    anchors: Vec<u64>,
    missing: u64,
    /// Images its decoder zero-filled (corrupt records).
    zero_filled: Vec<u64>,
    batch: u64,
    batch_first_step: u64,
    oldest_row_step: u64,
    train_step_bound: u64,
}

/// Consumes this rank's batches of the run's `steps` in order; fails on the first bad batch or a starved step. A batch
/// for a step it already has (re-sent after a data-plane restart) is dropped.
pub fn run(cfg: &TrainerConfig, stop: &AtomicBool) -> Result<TrainerReport, TrainerError> {
    // SAFETY: quarry never modifies a committed store in place.
    let store = unsafe { Store::open(&cfg.input.store) }?;
    let node = quarry_ipc::node("null-trainer")?;
    let mut input = StepReader::open(&node, &cfg.input, store.len() as u64)?;
    let updates = match cfg.feature_dim {
        Some(d) => Some((
            d,
            SliceSender::<FeatureUpdateHeader>::open_slice(
                &node,
                &features_service(&cfg.input.run_id),
                features_qos(),
                MAX_UPDATE_ROWS * d * 2,
            )?,
        )),
        None => None,
    };
    let mut beat = Heartbeat::open(&node, &cfg.input.run_id, process::TRAINER, cfg.input.rank)?;
    let mut report = TrainerReport::default();
    // This rank's steps: s mod ranks = rank.
    let routing = cfg.input.routing();
    let mut step = routing.first_of(cfg.input.rank, 0);
    while step < cfg.input.steps {
        if stop.load(Ordering::Relaxed) {
            break;
        }
        let r = input.next(step, |h, px| {
            let digest = check(h, px, step, store.len()).map_err(|detail| TrainerError::BadBatch { step, detail })?;
            let n = h.n_images as usize;
            Ok::<_, TrainerError>(Received {
                digest,
                ids: h.ids[..n].to_vec(),
                anchors: h.ids[..n].iter().step_by((h.images_per_tuple as usize).max(1)).copied().collect(),
                missing: h.roles[..n].iter().filter(|&&r| r & role::MISSING != 0).count() as u64,
                zero_filled: h.ids[..n]
                    .iter()
                    .zip(&h.roles[..n])
                    .filter(|(_, &r)| r & role::MISSING != 0)
                    .map(|(&id, _)| id)
                    .collect(),
                batch: h.batch,
                batch_first_step: h.batch_first_step,
                oldest_row_step: h.oldest_row_step,
                train_step_bound: h.train_step_bound,
            })
        })??;
        report.trained.push(step);
        report.digests.push(r.digest);
        report.layout.push((r.batch, r.batch_first_step, r.anchors.clone()));
        report.rows.push((r.oldest_row_step, r.train_step_bound));
        report.images += r.ids.len() as u64;
        report.missing += r.missing;
        report.steps += 1;
        if !cfg.step_time.is_zero() {
            // A long simulated step beats like a real one (the launcher watches trainers too).
            quarry_ipc::while_beating(|| std::thread::sleep(cfg.step_time));
        }
        if let Some((d, tx)) = &updates {
            report.feature_rows += publish_random_features(tx, *d, step, &r.ids, &r.zero_filled)?;
        }
        step += routing.ranks as u64;
        let (batch, first) = (r.batch, r.batch_first_step);
        let elapsed = input.elapsed_s().max(1e-9);
        let beat_fill = |c: &mut quarry_proto::Control| {
            c.step = step;
            c.count = report.images;
            c.batch = batch;
            c.batch_first_step = first;
            input.trained.fill(c);
            c.figures[0] = input.stall_fraction() as f32;
            c.figures[4] = (step as f64 / elapsed) as f32;
        };
        if step >= cfg.input.steps {
            beat.now(control::DONE, beat_fill);
        } else {
            beat.maybe(beat_fill);
        }
    }
    report.total_s = input.elapsed_s();
    report.rejected = input.rejected;
    report.startup_s = input.startup_s;
    report.stall_s = input.stall_s;
    report.duplicates = input.duplicates;
    report.trained_rows = input.trained.clone();
    Ok(report)
}

/// Publishes a random unit-norm f16 embedding (seeded by step and id) for every image of a
/// step but the zero-filled ones (sent as failed), as the real trainer publishes the
/// embeddings it has just computed.
fn publish_random_features(
    tx: &SliceSender<FeatureUpdateHeader>,
    d: usize,
    step: u64,
    ids: &[u64],
    zero_filled: &[u64],
) -> Result<u64, TrainerError> {
    use rand::{Rng, SeedableRng};
    let ids: Vec<u64> = ids.iter().filter(|id| !zero_filled.contains(id)).copied().collect();
    let mut rows = Vec::with_capacity(ids.len() * d);
    for &id in &ids {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(step.wrapping_mul(0x9E37_79B9) ^ id);
        let v: Vec<f32> = (0..d).map(|_| rng.random::<f32>() - 0.5).collect();
        let norm = v.iter().map(|x| x * x).sum::<f32>().sqrt().max(1e-12);
        rows.extend(v.iter().map(|x| x / norm));
    }
    Ok(quarry_ipc::publish_rows(tx, step, &ids, d, &rows, zero_filled, NO_REQUEST, NO_WINDOW)?)
}
