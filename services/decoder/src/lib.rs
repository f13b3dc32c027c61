//! The decoder process: reads every miner's plans in the miners' round-robin order, groups the
//! tuples into training steps, and for its own steps (step mod J = j) decodes the images from the
//! memory-mapped store straight into a loaned shared-memory batch.
//!
//! # Layout
//! - [`DecoderConfig`], [`run`].
//! - Every decoder sees every plan (so all agree on which tuples form step s, skips included);
//!   only the owner of a step decodes it, and publishes it on `batches/<j>`.
//! - Steps never span two mining batches (the few tuples left at a batch's end are dropped), so
//!   a restarted pipeline can resume at a batch boundary with a known step number.
//! - A tuple with a corrupt record (its store check fails) is dropped and the next plan takes
//!   its place: every decoder checks every tuple, so all agree. A record that passes the check
//!   but fails to decode is zero-filled and flagged [`role::MISSING`]. Never a crash.

pub mod cli;

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use quarry_ipc::{batches_qos, plans_qos, Heartbeat, Receiver, SliceSender};
use quarry_proto::{
    batch_service, control, pixel_checksum, plan_service, process, role, BatchHeader, TuplePlan, MAX_BATCH_IMAGES,
    NO_STEP, NO_WINDOW, PLANS_PER_BATCH, PLAN_LAST_IN_BATCH, PLAN_LAST_IN_WINDOW, PLAN_SKIP,
};
use quarry_store::{codec, RgbImage, Store};

/// How long a starting decoder waits for each miner's plan channel to have its producer.
const MINER_WAIT: Duration = Duration::from_secs(60);

/// Settings of one decoder.
#[derive(Clone, Debug)]
pub struct DecoderConfig {
    /// Store directory.
    pub store: PathBuf,
    /// Run id.
    pub run_id: String,
    /// This decoder's index j.
    pub worker: usize,
    /// Number of decoders J.
    pub workers: usize,
    /// Data-parallel trainer ranks R of the run (all hosts): step s goes to rank s mod R on
    /// `batches/<j>/<r>`.
    pub ranks: usize,
    /// Hosts of the run, and this decoder's: it builds only the steps of this host's ranks.
    pub nodes: usize,
    /// This decoder's host.
    pub node: usize,
    /// Ranks that have finished (a restarted decoder neither waits for nor sends to them).
    pub done_ranks: Vec<usize>,
    /// Number of miners K.
    pub miners: usize,
    /// Tuples per training step.
    pub tuples_per_step: usize,
    /// Steps of the run.
    pub steps: u64,
    /// Batches queued ahead of the trainer per decoder.
    pub prefetch: usize,
    /// Output image size (default: the store's first image).
    pub size: Option<(u32, u32)>,
    /// Where to start: mining batch, and the step number its first step gets (a restarted
    /// pipeline resumes at the trainer's last batch).
    pub start: (u64, u64),
    /// Steps below this are built (to keep the step numbering) but not published: the trainer
    /// has them already.
    pub publish_from: u64,
    /// Photometric augmentation: each image's brightness and contrast jittered by up to this
    /// fraction (0: off), seeded by (step, slot) so a re-sent batch is the same.
    pub augment: f32,
    /// Weather clutter: this share of the images (0: off) gets light streaks and sensor noise
    /// (as albumentations' `RandomRain`), seeded like `augment`, so the network learns to look
    /// past high-frequency clutter that carries no place.
    pub clutter: f32,
    /// Fog: this share of the images (0: off) is blended toward a grey that is densest around the
    /// vanishing point, where a street camera sees farthest (as albumentations' `RandomFog`),
    /// so the network learns to place an image from what is near when the distance is hidden.
    pub fog: f32,
    /// The fog's optical depth as a multiple of the default fog's (1: the default; the light
    /// getting through, 1 − blend, is raised to this power): 3 brings its peak near the
    /// renderer's rain fog, whose 55 m visibility leaves little beyond the nearest facades.
    pub fog_density: f32,
    /// Ask the kernel for each planned tuple's records when its plan arrives
    /// ([`quarry_store::Store::will_need`]): from a cold page cache its reads then overlap
    /// instead of waiting one page fault at a time.
    pub read_ahead: bool,
}

/// Why a decoder stopped with an error.
#[derive(Debug, thiserror::Error)]
pub enum DecoderError {
    /// The store did not open.
    #[error(transparent)]
    Store(#[from] quarry_store::StoreOpenError),
    /// The channel failed.
    #[error(transparent)]
    Ipc(#[from] quarry_ipc::IpcError),
    /// A peer speaks another layout.
    #[error(transparent)]
    Version(#[from] quarry_proto::VersionMismatch),
    /// Settings or plans are inconsistent.
    #[error("decoder: {0}")]
    Bad(String),
}

/// What a decoder did.
#[derive(Debug, Default, Clone, PartialEq, Eq)]
pub struct DecoderReport {
    /// Batches decoded and published.
    pub batches: u64,
    /// Images decoded.
    pub images: u64,
    /// Records that failed to decode and were zero-filled.
    pub corrupt: u64,
    /// Tuples dropped for a corrupt record and replaced by the next plan.
    pub replaced: u64,
    /// Malformed plans refused (counts outside their arrays, ids outside the store, ...).
    pub rejected: u64,
}

fn tuple_images(p: &TuplePlan) -> impl Iterator<Item = (u64, u8, f32)> + '_ {
    let pos = (0..p.n_positives as usize).map(|k| (p.positives[k], role::POSITIVE, p.pos_dist_m[k]));
    let neg = (0..p.n_negatives as usize).map(|k| (p.negatives[k], role::NEGATIVE, 0.0));
    let other = (p.has_other != 0).then_some((p.other_negative, role::OTHER, 0.0));
    std::iter::once((p.anchor, role::ANCHOR, 0.0)).chain(pos).chain(neg).chain(other)
}

/// Decodes until `steps` are published, `stop` is raised, or a peer fails.
pub fn run(cfg: &DecoderConfig, stop: &AtomicBool) -> Result<DecoderReport, DecoderError> {
    if cfg.workers == 0 || cfg.worker >= cfg.workers || cfg.miners == 0 || cfg.tuples_per_step == 0 || cfg.ranks == 0 {
        return Err(DecoderError::Bad(format!(
            "worker {} of {}, {} miners, {} tuples per step, {} ranks",
            cfg.worker, cfg.workers, cfg.miners, cfg.tuples_per_step, cfg.ranks
        )));
    }
    if cfg.nodes == 0 || cfg.node >= cfg.nodes || !cfg.ranks.is_multiple_of(cfg.nodes) {
        return Err(DecoderError::Bad(format!(
            "host {} of {} with {} ranks: every host needs as many ranks",
            cfg.node, cfg.nodes, cfg.ranks
        )));
    }
    let routing = quarry_ipc::Routing { decoders: cfg.workers, ranks: cfg.ranks, nodes: cfg.nodes, node: cfg.node };
    // SAFETY: quarry never modifies a committed store in place.
    let store = unsafe { Store::open(&cfg.store) }?;
    let (w, h) = match cfg.size {
        Some(s) => s,
        None => {
            let e = store.entry(0).map_err(|e| DecoderError::Bad(e.to_string()))?;
            (e.width as u32, e.height as u32)
        }
    };
    let image_len = w as usize * h as usize * 3;
    let node = quarry_ipc::node(&format!("decoder-{}", cfg.worker))?;
    let plans: Vec<Receiver<TuplePlan>> = (0..cfg.miners)
        .map(|k| {
            // After the miner's producer: this decoder then takes every plan, however long it
            // waits for its trainer below while the miner is already sending.
            Receiver::open_after_producer(&node, &plan_service(&cfg.run_id, k), plans_qos(cfg.workers), MINER_WAIT)
        })
        .collect::<Result<_, _>>()?;
    // One service per rank this decoder's steps go to (None for the others).
    let mut txs: Vec<Option<SliceSender<BatchHeader>>> = (0..cfg.ranks).map(|_| None).collect();
    for r in routing.ranks_of(cfg.worker).into_iter().filter(|r| !cfg.done_ranks.contains(r)) {
        let tx = SliceSender::open_slice(
            &node,
            &batch_service(&cfg.run_id, cfg.worker, r),
            batches_qos(cfg.prefetch),
            MAX_BATCH_IMAGES * image_len,
        )?;
        tx.wait_for_subscribers(1, Duration::from_secs(60))?;
        txs[r] = Some(tx);
    }
    let mut beat = Heartbeat::open(&node, &cfg.run_id, process::DECODER, cfg.worker)?;
    // Ranks whose trainer has gone (its batch service has no consumer any more).
    let mut gone: Vec<bool> = (0..cfg.ranks).map(|r| cfg.done_ranks.contains(&r)).collect();
    if routing.ranks_of(cfg.worker).iter().all(|&r| gone[r]) {
        return Ok(DecoderReport::default());
    }
    let mut report = DecoderReport::default();
    let mut pending: Vec<TuplePlan> = Vec::new();
    let (mut batch, mut step) = cfg.start;
    let mut batch_first_step = step;
    let mut published = 0u64;
    let mut scratch = RgbImage::new(1, 1);
    let mut waited = Instant::now();
    // (epoch, index) of the previous plan of the current batch.
    let mut prev: Option<(u64, u64)> = None;
    // The paper window whose plans come next and the step its first tuples make, once every
    // plan of the one before is here (NO_WINDOW: none yet).
    let (mut reached, mut reached_news) = ((NO_WINDOW, NO_STEP), false);
    tracing::info!(batch, step, publish_from = cfg.publish_from, "decoder {} starts", cfg.worker);
    while step < cfg.steps {
        if stop.load(Ordering::Relaxed) {
            break;
        }
        // The plans this decoder has of its current mining batch: miners always mine what a
        // decoder waits for, whatever their lead (the cache passes this on in its clock).
        let have = prev.map_or(0, |(_, i)| i % PLANS_PER_BATCH + 1);
        let fill = |c: &mut quarry_proto::Control| {
            c.step = published;
            c.count = report.images;
            c.batch = batch;
            c.batch_first_step = have;
            (c.window, c.window_step) = reached;
            c.figures[0] = report.corrupt as f32;
            c.figures[1] = report.replaced as f32;
            c.figures[2] = report.rejected as f32;
        };
        // A window's end at once: the cache refreshes the next window when it knows where
        // that window's steps begin and the trainer has weights from close enough to there.
        if std::mem::take(&mut reached_news) {
            beat.now(control::HEARTBEAT, fill);
        } else {
            beat.maybe(fill);
        }
        let k = (batch % cfg.miners as u64) as usize;
        let Some(plan) = plans[k].recv_timeout(Duration::from_millis(200))? else {
            if plans[k].publishers() == 0 && waited.elapsed() > Duration::from_secs(30) {
                return Err(DecoderError::Bad(format!(
                    "miner {k} published nothing for 30 s and is not connected: is it running?"
                )));
            }
            continue;
        };
        waited = Instant::now();
        // A plan of another layout is refused with the malformed ones below (plan.check), not
        // fatal: every decoder refuses the same plans, so all still agree on the steps.
        if plan.batch < batch {
            continue; // left over from before a restart
        }
        // Every decoder sees the same plans and refuses the same ones, so all still agree on
        // which tuples form each step; a refused plan is ignored whole, its flags included.
        let refused = match plan.check(store.len() as u64) {
            Err(e) => Some(e),
            Ok(()) if plan.flags & PLAN_SKIP == 0 && plan.images() * cfg.tuples_per_step > MAX_BATCH_IMAGES => Some(
                format!("{} images a tuple: a step of {} does not fit a batch", plan.images(), cfg.tuples_per_step),
            ),
            Ok(()) => None,
        };
        if let Some(e) = &refused {
            report.rejected += 1;
            if report.rejected == 1 || report.rejected.is_multiple_of(1000) {
                tracing::warn!(miner = k, rejected = report.rejected, "malformed plan refused: {e}");
            }
            continue;
        }
        if plan.batch > batch {
            // Miners and decoders out of step: a restart of the data plane realigns them.
            return Err(DecoderError::Bad(format!(
                "miner {k} sent mining batch {} while batch {batch} was due: miners and decoders disagree on the run's layout",
                plan.batch
            )));
        }
        // Every plan of a batch arrives, in order: a gap means one was lost on the way, and a
        // stream with a gap would put other tuples into this decoder's steps than into the
        // others'. A restart of the data plane regenerates the batch.
        let expected = match prev {
            Some((e, i)) if e == plan.epoch => i + 1,
            _ => plan.index.next_multiple_of(PLANS_PER_BATCH),
        };
        if plan.index != expected || prev.is_some_and(|(e, _)| e != plan.epoch) {
            return Err(DecoderError::Bad(format!(
                "miner {k}'s plans of batch {batch} have a gap: (epoch {}, index {}) arrived where index {expected} was due",
                plan.epoch, plan.index
            )));
        }
        prev = Some((plan.epoch, plan.index));
        let last_in_batch = plan.flags & PLAN_LAST_IN_BATCH != 0;
        let last_in_window = plan.flags & PLAN_LAST_IN_WINDOW != 0 && plan.window != NO_WINDOW;
        if plan.flags & PLAN_SKIP == 0 {
            if cfg.read_ahead {
                store.will_need(tuple_images(&plan).map(|(id, _, _)| id));
            }
            match tuple_images(&plan).find_map(|(id, _, _)| store.payload(id).err().map(|e| (id, e))) {
                None => pending.push(plan),
                Some((id, err)) => {
                    tracing::warn!(id, %err, epoch = plan.epoch, index = plan.index, "tuple with a corrupt record replaced by the next plan");
                    report.replaced += 1;
                }
            }
        }
        while pending.len() >= cfg.tuples_per_step && step < cfg.steps {
            let tuples: Vec<TuplePlan> = pending.drain(..cfg.tuples_per_step).collect();
            let rank = routing.rank(step);
            if routing.builds(cfg.worker, step) && step >= cfg.publish_from && !gone[rank] {
                let images: Vec<(u64, u8, f32)> = tuples.iter().flat_map(tuple_images).collect();
                if images.len() > MAX_BATCH_IMAGES {
                    return Err(DecoderError::Bad(format!(
                        "step {step} needs {} images, a batch holds {MAX_BATCH_IMAGES}",
                        images.len()
                    )));
                }
                let mut corrupt = 0u64;
                let tx = txs[rank].as_ref().expect("open for every rank of this decoder's steps");
                let sent = tx.send_with(images.len() * image_len, |hdr, px| {
                    corrupt = 0;
                    for (slot, &(id, r, dist)) in images.iter().enumerate() {
                        let out = &mut px[slot * image_len..(slot + 1) * image_len];
                        let mut r = r;
                        if !decode_into(&store, id, w, h, &mut scratch, out) {
                            corrupt += 1;
                            r |= role::MISSING;
                        } else {
                            if cfg.augment > 0.0 {
                                jitter(out, cfg.augment, step, slot as u64);
                            }
                            if cfg.fog > 0.0 {
                                fog(out, w as usize, h as usize, cfg.fog, cfg.fog_density, step, slot as u64);
                            }
                            if cfg.clutter > 0.0 {
                                clutter(out, w as usize, h as usize, cfg.clutter, step, slot as u64);
                            }
                        }
                        hdr.ids[slot] = id;
                        hdr.roles[slot] = r;
                        hdr.dist_m[slot] = dist;
                    }
                    hdr.n_images = images.len() as u32;
                    hdr.n_tuples = tuples.len() as u32;
                    hdr.images_per_tuple = (images.len() / tuples.len()) as u32;
                    hdr.width = w;
                    hdr.height = h;
                    hdr.step = step;
                    hdr.epoch = tuples[0].epoch;
                    hdr.batch = batch;
                    hdr.batch_first_step = batch_first_step;
                    hdr.cache_version = tuples.iter().map(|t| t.cache_version).max().unwrap_or(0);
                    hdr.oldest_row_step = tuples.iter().map(|t| t.oldest_row_step).min().unwrap_or(NO_STEP);
                    hdr.train_step_bound = tuples.iter().map(|t| t.train_step_bound).min().unwrap_or(NO_STEP);
                    hdr.hard_wanted = tuples.iter().map(|t| t.hard_wanted as u32).sum();
                    hdr.hard_found = tuples.iter().map(|t| t.hard_found as u32).sum();
                    hdr.pixel_checksum = pixel_checksum(px);
                })?;
                if sent == 0 {
                    // This rank has gone: it finished (what is left for it are steps it already
                    // trained, re-sent after a restart), or it failed and the run is over. The
                    // other ranks still need their steps; once none is left, so is the run.
                    gone[rank] = true;
                    if routing.ranks_of(cfg.worker).iter().all(|&r| gone[r]) {
                        return Ok(report);
                    }
                    step += 1;
                    continue;
                }
                report.batches += 1;
                report.images += images.len() as u64;
                report.corrupt += corrupt;
                published = step + 1;
            }
            step += 1;
        }
        if last_in_window {
            // Nor do they span paper windows: a window's rows then train only its own steps,
            // and its successor's first step is where the next weights are wanted.
            pending.clear();
            (reached, reached_news) = ((plan.window.saturating_add(1), step), true);
        }
        if last_in_batch {
            // Steps never span batches: the remainder (< one step) is dropped.
            pending.clear();
            prev = None;
            batch += 1;
            batch_first_step = step;
        }
    }
    beat.now(control::DONE, |c| {
        c.step = published;
        c.count = report.images;
    });
    for tx in txs.iter().flatten() {
        tx.linger(stop);
    }
    Ok(report)
}

/// Brightness and contrast jitter in place: v ← (v − 128)·c + 128 + b with c ∈ [1 − a, 1 + a] and
/// b ∈ [−128a, 128a], drawn from a hash of (step, slot) (deterministic, no shared state).
fn jitter(px: &mut [u8], a: f32, step: u64, slot: u64) {
    let mut u = uniforms(step, slot, b"jitter!!");
    let mut unit = || u() * 2.0 - 1.0;
    let (c, b) = (1.0 + a * unit(), 128.0 * a * unit());
    let lut: Vec<u8> = (0..256).map(|v| ((v as f32 - 128.0) * c + 128.0 + b).clamp(0.0, 255.0) as u8).collect();
    px.iter_mut().for_each(|v| *v = lut[*v as usize]);
}

/// A seeded generator of uniforms in [0, 1) for the augmentations of (step, slot).
fn uniforms(step: u64, slot: u64, salt: &[u8; 8]) -> impl FnMut() -> f32 {
    let mut s = quarry_proto::pixel_checksum(&[step.to_le_bytes(), slot.to_le_bytes(), *salt].concat());
    move || {
        s = s.wrapping_mul(0x9E37_79B9_7F4A_7C15).rotate_left(17) ^ 0xD6E8_FEB8_6659_FD93;
        (s >> 40) as f32 / (1u64 << 24) as f32
    }
}

/// Fog on an RGB image of `w` × `h`: with probability `share` (per image, seeded by (step,
/// slot)), a blend toward a grey of 45–75 % whose strength (30–80 % at its peak) falls off as
/// a Gaussian around the vanishing point (centre, 45 % down), plus up to 15 % everywhere; at
/// `density` d the light getting through, 1 − blend, is raised to the power d (d times the
/// optical depth). Public for `quarry look`, which applies the same fog to reference views.
pub fn fog(px: &mut [u8], w: usize, h: usize, share: f32, density: f32, step: u64, slot: u64) {
    let mut unit = uniforms(step, slot, b"fog.fog.");
    if w == 0 || h == 0 || unit() >= share {
        return;
    }
    let grey = 255.0 * (0.45 + 0.3 * unit());
    let (peak, base) = (0.3 + 0.5 * unit(), 0.15 * unit());
    let (cx, cy) = (0.5 * w as f32 + (unit() - 0.5) * 0.1 * w as f32, 0.45 * h as f32);
    let (sx, sy) = (0.3 * w as f32, 0.25 * h as f32);
    for y in 0..h {
        for x in 0..w {
            let (dx, dy) = ((x as f32 - cx) / sx, (y as f32 - cy) / sy);
            let a = (base + peak * (-0.5 * (dx * dx + dy * dy)).exp()).min(1.0);
            // The default density skips the power: the same pixels as before the knob, and no
            // powf per pixel on the decoders' path.
            let a = if density == 1.0 { a } else { 1.0 - (1.0 - a).powf(density) };
            for c in &mut px[(y * w + x) * 3..(y * w + x) * 3 + 3] {
                *c = (*c as f32 + (grey - *c as f32) * a) as u8;
            }
        }
    }
}

/// Weather clutter on an RGB image of `w` × `h`: with probability `share` (per image, seeded by
/// (step, slot)), 50–250 light streaks (4–16 px, within 20° of vertical, blended 20–40 % toward
/// light grey) and Gaussian-like sensor noise of up to 8 levels.
fn clutter(px: &mut [u8], w: usize, h: usize, share: f32, step: u64, slot: u64) {
    let mut unit = uniforms(step, slot, b"clutter!");
    if w == 0 || h == 0 || unit() >= share {
        return;
    }
    let streaks = 50 + (unit() * 200.0) as usize;
    let blend = 0.2 + 0.2 * unit();
    let slant = (unit() * 2.0 - 1.0) * 20f32.to_radians().tan();
    for _ in 0..streaks {
        let (x0, y0) = (unit() * w as f32, unit() * h as f32);
        let len = 4 + (unit() * 12.0) as usize;
        for t in 0..len {
            let (x, y) = ((x0 + slant * t as f32) as usize, y0 as usize + t);
            if x < w && y < h {
                for c in &mut px[(y * w + x) * 3..(y * w + x) * 3 + 3] {
                    *c = (*c as f32 + (210.0 - *c as f32) * blend) as u8;
                }
            }
        }
    }
    let sigma = 8.0 * unit();
    for c in px.iter_mut() {
        // The sum of three uniforms: close enough to a Gaussian for noise.
        let n = (unit() + unit() + unit() - 1.5) * 2.0 * sigma;
        *c = (*c as f32 + n).clamp(0.0, 255.0) as u8;
    }
}

/// Decodes image `id` at `w`×`h` into `out` (resizing when the record has another size);
/// returns false, leaving zeros, when the record is corrupt.
fn decode_into(store: &Store, id: u64, w: u32, h: u32, scratch: &mut RgbImage, out: &mut [u8]) -> bool {
    let Ok(e) = store.entry(id) else {
        tracing::warn!(id, "plan names an image the store does not have");
        out.fill(0);
        return false;
    };
    let result = if (e.width as u32, e.height as u32) == (w, h) {
        store.decode_to_slice(id, w, h, out)
    } else {
        if (scratch.width, scratch.height) != (e.width as u32, e.height as u32) {
            *scratch = RgbImage::new(e.width as u32, e.height as u32);
        }
        store.decode_into(id, scratch).map(|()| out.copy_from_slice(&codec::resize(scratch, w, h).pixels))
    };
    if let Err(err) = result {
        tracing::warn!(id, %err, "corrupt record zero-filled");
        out.fill(0);
        return false;
    }
    true
}

#[cfg(test)]
mod tests {
    #[test]
    fn clutter_is_deterministic_hits_about_its_share_and_lightens_streaks() {
        let (w, h) = (60, 45);
        let base = vec![40u8; w * h * 3];
        let run = |step: u64, slot: u64| {
            let mut px = base.clone();
            super::clutter(&mut px, w, h, 0.5, step, slot);
            px
        };
        assert_eq!(run(3, 1), run(3, 1), "the same (step, slot), the same clutter");
        let hit: Vec<Vec<u8>> = (0..200).map(|k| run(k, 0)).filter(|p| *p != base).collect();
        assert!((70..130).contains(&hit.len()), "about half the images: {}", hit.len());
        // Streaks lighten: some pixels well above the base and its noise.
        assert!(hit.iter().all(|p| p.iter().filter(|&&v| v > 70).count() > 50));
        let mut px = base.clone();
        super::clutter(&mut px, w, h, 0.0, 1, 1);
        assert_eq!(px, base, "share 0 is off");
    }

    #[test]
    fn fog_is_deterministic_and_densest_around_the_vanishing_point() {
        let (w, h) = (60, 45);
        let base = vec![0u8; w * h * 3];
        let fogged: Vec<Vec<u8>> = (0..100)
            .map(|k| {
                let mut px = base.clone();
                super::fog(&mut px, w, h, 0.5, 1.0, k, 2);
                px
            })
            .filter(|p| *p != base)
            .collect();
        assert!((30..70).contains(&fogged.len()), "about half the images: {}", fogged.len());
        let at = |p: &Vec<u8>, x: usize, y: usize| p[(y * w + x) * 3];
        for p in &fogged {
            // Black turns grey, most at the vanishing point, least in the bottom corners.
            assert!(
                at(p, w / 2, 20) > at(p, 0, h - 1) && at(p, w / 2, 20) > 40,
                "{} vs {}",
                at(p, w / 2, 20),
                at(p, 0, h - 1)
            );
        }
        let (mut a, mut b) = (base.clone(), base.clone());
        super::fog(&mut a, w, h, 1.0, 1.0, 9, 9);
        super::fog(&mut b, w, h, 1.0, 1.0, 9, 9);
        assert_eq!(a, b, "seeded by (step, slot)");
    }

    #[test]
    fn a_denser_fog_lets_through_the_light_to_the_power_of_its_density() {
        let (w, h) = (60, 45);
        let black = vec![0u8; w * h * 3];
        let (mut one, mut three) = (black.clone(), black.clone());
        super::fog(&mut one, w, h, 1.0, 1.0, 4, 1);
        super::fog(&mut three, w, h, 1.0, 3.0, 4, 1);
        // The same draw (grey level, peak, centre) at both densities: on black the blend shows as
        // grey · a, and 1 − a₃ = (1 − a₁)³.
        let grey = (0..w * h * 3).map(|i| three[i].max(one[i])).max().unwrap() as f32 / 0.999;
        for i in (0..w * h * 3).step_by(37) {
            let (a1, a3) = (one[i] as f32 / grey, three[i] as f32 / grey);
            assert!(a3 >= a1, "denser fog is never thinner: {a3} < {a1} at {i}");
            assert!(((1.0 - a1).powi(3) - (1.0 - a3)).abs() < 0.03, "at {i}: a1 {a1}, a3 {a3}");
        }
    }

    #[test]
    fn jitter_is_deterministic_bounded_and_changes_pixels() {
        let base: Vec<u8> = (0..=255u8).collect();
        let (mut a, mut b) = (base.clone(), base.clone());
        super::jitter(&mut a, 0.2, 7, 3);
        super::jitter(&mut b, 0.2, 7, 3);
        assert_eq!(a, b, "the same (step, slot) gives the same jitter");
        assert_ne!(a, base);
        let mut c = base.clone();
        super::jitter(&mut c, 0.2, 8, 3);
        assert_ne!(a, c, "another step, another jitter");
        // Monotone: the order of intensities is kept (an affine map with positive contrast).
        assert!(a.windows(2).all(|w| w[0] <= w[1]));
    }
}
