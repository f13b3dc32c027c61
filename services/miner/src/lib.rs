//! The miner process: mines its deterministic shard of every epoch's anchors with
//! `quarry-mining` and publishes one tuple plan per anchor on its own plan service.
//!
//! # Layout
//! - [`MinerConfig`]: store, run id, worker k of K, seed, mining options, optional feature file.
//! - [`run`]: the loop. Mining batches (of [`quarry_mining::BATCH`] anchors, numbered globally
//!   across epochs) go round-robin to the K miners: miner k owns batches g with g mod K = k and
//!   publishes them in order on `plans/<k>`, each batch's last plan flagged. Consumers read the
//!   miners' services in the same round-robin order, so the tuple stream is the same for any K,
//!   bounded by the channel depth (back-pressure), with no reorder buffer.

pub mod cli;

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use quarry_features::{FeatureCache, NEVER};
use quarry_geo::{epoch_anchors, reference_track, EpochMode, GeoConfig, GeoError, GeoIndex, Radii};
use quarry_ipc::{plans_qos, Heartbeat, Sender};
use quarry_mining::{CacheView, Miner, MiningConfig, MiningError, BATCH};
use quarry_proto::{plan_service, process, TuplePlan, PLAN_LAST_IN_BATCH};
use quarry_store::{Split, Store};

/// Settings of one miner.
#[derive(Clone, Debug)]
pub struct MinerConfig {
    /// Store directory.
    pub store: PathBuf,
    /// Run id (namespaces the services).
    pub run_id: String,
    /// This miner's index k.
    pub worker: usize,
    /// Number of miners K.
    pub workers: usize,
    /// Number of decoders that consume the plans.
    pub decoders: usize,
    /// Seed of the epochs and tuples.
    pub seed: u64,
    /// Stop after this many epochs (None: until stopped).
    pub epochs: Option<u64>,
    /// Mining options (its radii are replaced by the store's defaults and `radii`).
    pub mining: MiningConfig,
    /// Radii set for this run; the rest come from the store's manifest, then the paper.
    pub radii: Radii,
    /// Scoring route of the feature search (auto: bf16 on AMX where present, else f32; the
    /// tuples are the same either way).
    pub search: quarry_features::search::Route,
    /// Feature cache file for hard positives/negatives (None: random positives and negatives).
    /// The feature-cache service replaces it by rename; the miner re-maps it when it changed.
    pub features: Option<PathBuf>,
    /// First mining batch to publish (a restarted pipeline resumes here; batches are numbered
    /// across epochs).
    pub start_batch: u64,
}

/// Why the miner stopped with an error.
#[derive(Debug, thiserror::Error)]
pub enum MinerError {
    /// The store did not open.
    #[error(transparent)]
    Store(#[from] quarry_store::StoreOpenError),
    /// Geometry or mining settings are unusable.
    #[error(transparent)]
    Mining(#[from] MiningError),
    /// Geometry setup failed.
    #[error(transparent)]
    Geo(#[from] GeoError),
    /// The feature file is unusable.
    #[error(transparent)]
    Features(#[from] quarry_features::FeatureError),
    /// The channel failed.
    #[error(transparent)]
    Ipc(#[from] quarry_ipc::IpcError),
    /// Settings are inconsistent.
    #[error("bad miner settings: {0}")]
    Config(String),
}

/// What a miner did.
#[derive(Debug, Default, Clone, PartialEq, Eq)]
pub struct MinerReport {
    /// Tuples published.
    pub tuples: u64,
    /// Anchors published as skips because they have no positive.
    pub skipped: u64,
    /// Anchors published as skips because no set of negatives far enough apart was found
    /// (the world is too small or dense for the negative count, r2 and PN).
    pub no_room: u64,
    /// Mining batches published.
    pub batches: u64,
}

/// The feature file as last mapped, and how to tell it was replaced.
struct MappedFeatures {
    cache: FeatureCache,
    version: u64,
    stamp: Option<(u64, std::time::SystemTime)>,
}

/// (inode, mtime) of a file: changes when the cache service renames a new snapshot into place.
fn file_stamp(path: &Path) -> Option<(u64, std::time::SystemTime)> {
    use std::os::unix::fs::MetadataExt;
    let m = std::fs::metadata(path).ok()?;
    Some((m.ino(), m.modified().ok()?))
}

impl MappedFeatures {
    fn empty(n: usize) -> Result<Self, MinerError> {
        Ok(Self { cache: FeatureCache::new(n, 1)?, version: 0, stamp: None })
    }

    /// Re-maps `path` when it was replaced since the last look; returns whether it did.
    fn refresh(&mut self, path: &Path, rows: usize) -> Result<bool, MinerError> {
        let stamp = file_stamp(path);
        if stamp.is_none() || stamp == self.stamp {
            return Ok(false);
        }
        // SAFETY: feature files are replaced by rename, never rewritten in place.
        let cache = unsafe { FeatureCache::open(path) }?;
        if cache.len() != rows {
            return Err(MinerError::Config(format!(
                "feature file {} has {} rows, the train split {rows}: it belongs to another store",
                path.display(),
                cache.len()
            )));
        }
        self.version = cache.versions().iter().copied().max().unwrap_or(NEVER).max(0) as u64;
        self.cache = cache;
        self.stamp = stamp;
        Ok(true)
    }
}

/// Mines and publishes until `epochs` are done, `stop` is raised, or the consumers are gone.
pub fn run(cfg: &MinerConfig, stop: &AtomicBool) -> Result<MinerReport, MinerError> {
    if cfg.workers == 0 || cfg.worker >= cfg.workers {
        return Err(MinerError::Config(format!("worker {} of {}", cfg.worker, cfg.workers)));
    }
    // SAFETY: quarry never modifies a committed store in place.
    let store = unsafe { Store::open(&cfg.store) }?;
    let geo = GeoIndex::from_store(&store, Split::Train)?;
    let track = reference_track(&store);
    let mut mining = cfg.mining;
    let base = GeoConfig {
        wrap_yaw: mining.geo.wrap_yaw,
        other_traversal: mining.geo.other_traversal,
        ..GeoConfig::of_store(&store)
    };
    mining.geo = base.with(cfg.radii);
    tracing::info!(
        r1 = mining.geo.r1,
        r2 = mining.geo.r2,
        max_yaw_deg = mining.geo.max_yaw.to_degrees(),
        "mining radii"
    );
    let scorer = quarry_features::search::scorer_for(cfg.search).map_err(MinerError::Config)?;
    tracing::info!(route = scorer.name(), "feature search route");
    let miner = Miner::new(&geo, mining)?.with_scorer(scorer.as_ref());
    let mut features = MappedFeatures::empty(geo.len())?;
    if let Some(p) = &cfg.features {
        features.refresh(p, geo.len())?;
    }
    let node = quarry_ipc::node(&format!("miner-{}", cfg.worker))?;
    let tx: Sender<TuplePlan> = Sender::open(&node, &plan_service(&cfg.run_id, cfg.worker), plans_qos(cfg.decoders))?;
    let mut beat = Heartbeat::open(&node, &cfg.run_id, process::MINER, cfg.worker)?;
    tx.wait_for_subscribers(cfg.decoders, Duration::from_secs(60))?;
    let mut report = MinerReport::default();
    let mut global_batch = 0u64;
    let mut epoch = 0u64;
    while cfg.epochs.is_none_or(|e| epoch < e) {
        let anchors = epoch_anchors(&geo, &track, EpochMode::ReferenceMetre, cfg.seed, epoch);
        if anchors.is_empty() {
            return Err(MinerError::Config(
                "the epoch has no anchors (no reference traversal in the train split?)".into(),
            ));
        }
        for start in (0..anchors.len()).step_by(BATCH) {
            let batch = global_batch;
            global_batch += 1;
            if batch < cfg.start_batch || batch % cfg.workers as u64 != cfg.worker as u64 {
                continue;
            }
            if stop.load(Ordering::Relaxed) {
                return Ok(report);
            }
            if let Some(p) = &cfg.features {
                if features.refresh(p, geo.len())? {
                    tracing::debug!(version = features.version, "feature snapshot re-mapped");
                }
            }
            let view = CacheView::whole(&features.cache, features.version);
            let end = (start + BATCH).min(anchors.len());
            let results = miner.mine_range(&view, cfg.seed, epoch, &anchors, start..end);
            for (k, r) in results.into_iter().enumerate() {
                let index = (start + k) as u64;
                let tuple = match r {
                    Ok(None) => {
                        report.skipped += 1;
                        None
                    }
                    Ok(t) => t,
                    Err(MiningError::Geo(e @ GeoError::NoNegative { .. })) => {
                        report.no_room += 1;
                        // Said once, then every 1000th: a world too small for the settings
                        // otherwise only shows as a trainer starved of steps.
                        if report.no_room == 1 || report.no_room.is_multiple_of(1000) {
                            tracing::warn!(skipped = report.no_room, "anchor skipped: {e}");
                        }
                        None
                    }
                    Err(e) => return Err(e.into()),
                };
                let mut plan = match &tuple {
                    Some(t) => t.to_plan(&geo, batch)?,
                    None => TuplePlan::skip(epoch, index, batch),
                };
                if start + k + 1 == end {
                    plan.flags |= PLAN_LAST_IN_BATCH;
                }
                if tx.send(plan)? == 0 {
                    // Every consumer is gone: the run is over downstream.
                    return Ok(report);
                }
                if tuple.is_some() {
                    report.tuples += 1;
                }
                beat.maybe(|c| {
                    c.step = report.batches;
                    c.count = report.tuples;
                    c.figures[0] = report.skipped as f32;
                    c.figures[1] = report.no_room as f32;
                });
            }
            report.batches += 1;
        }
        epoch += 1;
    }
    tx.linger(stop);
    Ok(report)
}
