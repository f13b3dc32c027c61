//! The refresher process: keeps the feature cache's rows fresh between the trainer's own
//! updates. It loads the trainer's newest published weights (the trainer's network in
//! inference mode, no gradients, CPU or CUDA), takes refresh requests from the feature cache
//! (`refresh/<k>`: which train images to embed, chosen by the cache policy), decodes those
//! images straight from the memory-mapped store, embeds them with the run's projection to the
//! cache's d and sends the rows back on `features`, stamped with the step of the weights used.
//!
//! # Layout
//! - [`RefresherConfig`], [`run`]: the loop. K refreshers split the work without overlap
//!   because the cache sends each request to one of them.
//! - Hostile input: a request is copied out of shared memory and bounded (id count, ids below
//!   the store's size) before use; a bad one is refused and counted, never a crash.

pub mod cli;

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use quarry_ipc::{features_qos, refresh_qos, Heartbeat, Receiver, SliceSender};
use quarry_proto::{
    check_version, control, features_service, process, refresh_service, FeatureUpdateHeader, RefreshRequest,
    MAX_UPDATE_ROWS, NO_STEP,
};
use quarry_store::{RgbImage, Store};
use quarry_trainer::embed::{publish_rows, Embedder};
use quarry_trainer::Arch;

/// Settings of one refresher.
#[derive(Clone, Debug)]
pub struct RefresherConfig {
    /// Store directory.
    pub store: PathBuf,
    /// Run id.
    pub run_id: String,
    /// This refresher's index k.
    pub worker: usize,
    /// The trainer's network.
    pub arch: Arch,
    /// The run's seed (the projection to the cache).
    pub seed: u64,
    /// Dimension of the cache's rows.
    pub cache_dim: usize,
    /// Where the trainer publishes its weights.
    pub weights_dir: PathBuf,
    /// Device of the network.
    pub device: tch::Device,
    /// Ask the kernel for each request's records when it arrives ([`quarry_store::Store::will_need`]).
    pub read_ahead: bool,
    /// The decoders' output size, which the network trains at (None: the store's): rows are
    /// embedded at the same scale.
    pub size: Option<(u32, u32)>,
}

/// Why a refresher stopped with an error.
#[derive(Debug, thiserror::Error)]
pub enum RefresherError {
    /// The store did not open.
    #[error(transparent)]
    Store(#[from] quarry_store::StoreOpenError),
    /// The network, its weights or libtorch failed.
    #[error(transparent)]
    Trainer(#[from] quarry_trainer::TrainerError),
    /// A channel failed.
    #[error(transparent)]
    Ipc(#[from] quarry_ipc::IpcError),
}

/// What a refresher did.
#[derive(Debug, Default, Clone, PartialEq, Eq)]
pub struct RefresherReport {
    /// Requests answered.
    pub requests: u64,
    /// Rows embedded and sent.
    pub rows: u64,
    /// Requests refused (malformed).
    pub refused: u64,
    /// Weights loaded.
    pub loads: u64,
    /// Images whose records failed to decode: sent as failed, without a row.
    pub undecodable: u64,
}

/// Checks a request copied out of shared memory; returns its ids.
fn ids_of(r: &RefreshRequest, n_store: usize) -> Result<Vec<u64>, String> {
    check_version("feature cache", r.layout_version).map_err(|e| e.to_string())?;
    let n = r.n_ids as usize;
    if n == 0 || n > MAX_UPDATE_ROWS {
        return Err(format!("{n} ids (1..={MAX_UPDATE_ROWS})"));
    }
    let ids = r.ids[..n].to_vec();
    if let Some(bad) = ids.iter().find(|&&id| id as usize >= n_store) {
        return Err(format!("image id {bad} outside the store's {n_store}"));
    }
    Ok(ids)
}

/// Refreshes rows until `stop` is raised.
pub fn run(cfg: &RefresherConfig, stop: &AtomicBool) -> Result<RefresherReport, RefresherError> {
    // SAFETY: quarry never modifies a committed store in place.
    let store = unsafe { Store::open(&cfg.store) }?;
    let mut embedder = Embedder::new(cfg.arch, cfg.cache_dim, cfg.seed, cfg.device)?;
    embedder.size = cfg.size;
    let node = quarry_ipc::node(&format!("refresher-{}", cfg.worker))?;
    let rx: Receiver<RefreshRequest> = Receiver::open(&node, &refresh_service(&cfg.run_id, cfg.worker), refresh_qos())?;
    let tx = SliceSender::<FeatureUpdateHeader>::open_slice(
        &node,
        &features_service(&cfg.run_id),
        features_qos(),
        MAX_UPDATE_ROWS * cfg.cache_dim * 2,
    )?;
    let mut beat = Heartbeat::open(&node, &cfg.run_id, process::REFRESHER, cfg.worker)?;
    let mut report = RefresherReport::default();
    let mut img = RgbImage::new(1, 1);
    // Whether the last request was pinned to a step (then no newest weights are loaded
    // between requests only to be swapped out again).
    let mut pinned = false;
    let (mut looked, mut rate) = (Instant::now() - Duration::from_secs(1), (Instant::now(), 0u64, 0.0f32));
    while !stop.load(Ordering::Relaxed) {
        // The newest weights now and then, for requests that pin none; a request pinned to a
        // step (a paper window) loads exactly those, so every row of the window comes from
        // one network whichever refresher embeds it.
        if embedder.step.is_none() || (!pinned && looked.elapsed() >= Duration::from_millis(500)) {
            if embedder.load_newest(&cfg.weights_dir)? {
                report.loads += 1;
                tracing::debug!(step = embedder.step, "weights loaded");
            }
            looked = Instant::now();
        }
        let Some(newest) = embedder.step else {
            // No weights published yet: nothing to embed with.
            quarry_ipc::keepalive();
            std::thread::sleep(Duration::from_millis(50));
            continue;
        };
        if let Some(req) = rx.recv_timeout(Duration::from_millis(100))? {
            match ids_of(&req, store.len()) {
                Ok(ids) => {
                    // The records' reads start now and overlap the weight loading and each
                    // other: from a cold page cache (a store larger than memory) a page fault
                    // at a time would hold the window, and the trainer, up (docs/scale.md).
                    if cfg.read_ahead {
                        store.will_need(ids.iter().copied());
                    }
                    let was_pinned = std::mem::replace(&mut pinned, req.weights_step != NO_STEP);
                    if pinned && embedder.step != Some(req.weights_step) {
                        if embedder.load_step(&cfg.weights_dir, req.weights_step)? {
                            report.loads += 1;
                        } else {
                            // Removed as older than the newest kept: newer weights make rows
                            // younger than the window asked for, never older.
                            tracing::warn!(
                                window = req.window,
                                pinned = req.weights_step,
                                newest,
                                "the weights this window is pinned to are gone; embedding with the newest"
                            );
                            embedder.step = None;
                            embedder.load_newest(&cfg.weights_dir)?;
                        }
                    } else if !pinned && was_pinned {
                        // Back from a pinned window's weights to the newest.
                        embedder.load_newest(&cfg.weights_dir)?;
                    }
                    let step = embedder.step.unwrap_or(newest);
                    let e = embedder.embed(&store, &ids, &mut img)?;
                    // A record that fails to decode is named to the cache as failed: its row is
                    // absent, never a zero image's embedding that mining would trust.
                    for (id, why) in &e.failed {
                        report.undecodable += 1;
                        if report.undecodable <= 10 || report.undecodable.is_multiple_of(1000) {
                            tracing::warn!(id, total = report.undecodable, "image not embedded: {why}");
                        }
                    }
                    publish_rows(&tx, step, &e.ids, &e.emb, &e.failed_ids(), req.request, req.window)?;
                    report.requests += 1;
                    report.rows += e.ids.len() as u64;
                }
                Err(e) => {
                    report.refused += 1;
                    if report.refused == 1 || report.refused.is_multiple_of(1000) {
                        tracing::warn!(refused = report.refused, "refresh request refused: {e}");
                    }
                }
            }
        }
        if rate.0.elapsed() >= Duration::from_secs(1) {
            let dt = rate.0.elapsed().as_secs_f64();
            rate = (Instant::now(), report.rows, ((report.rows - rate.1) as f64 / dt) as f32);
        }
        beat.maybe(|c| {
            c.step = embedder.step.unwrap_or(newest);
            c.count = report.rows;
            c.figures[0] = rate.2;
            c.figures[1] = report.refused as f32;
        });
    }
    beat.now(control::DONE, |c| c.count = report.rows);
    Ok(report)
}

#[cfg(test)]
mod tests {
    use super::*;
    use quarry_proto::NO_IMAGE;

    #[test]
    fn malformed_requests_are_refused() {
        let mut r = RefreshRequest { n_ids: 2, ..Default::default() };
        r.ids[..2].copy_from_slice(&[3, 7]);
        assert_eq!(ids_of(&r, 10).unwrap(), vec![3, 7]);
        assert!(ids_of(&r, 5).unwrap_err().contains("outside"));
        r.n_ids = u32::MAX;
        assert!(ids_of(&r, 10).is_err());
        r.n_ids = 0;
        assert!(ids_of(&r, 10).is_err());
        let mut old = RefreshRequest { n_ids: 1, ..Default::default() };
        old.ids[0] = 1;
        old.layout_version = 1;
        assert!(ids_of(&old, 10).unwrap_err().contains("layout version 1"));
        assert_eq!(RefreshRequest::default().ids[0], NO_IMAGE);
    }
}
