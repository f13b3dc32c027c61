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

use quarry_features::{FeatureCache, RowSource, SharedCache};
use quarry_geo::{epoch_anchors, reference_track, EpochMode, GeoConfig, GeoError, GeoIndex, Radii};
use quarry_ipc::{plans_qos, Heartbeat, Sender};
use quarry_mining::{CacheView, Miner, MiningConfig, MiningError, PaperWindows, BATCH};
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
    /// The run's shared feature matrix for hard positives/negatives (None: random positives and
    /// negatives). The feature-cache service writes it in place; the miner maps it once.
    pub features: Option<PathBuf>,
    /// Rows older than this many steps (behind the newest step in the cache) count as absent:
    /// their hard slots fall back to random examples (None: no bound).
    pub max_age: Option<u64>,
    /// Mine each anchor against its paper window only, waiting for the window's refresh
    /// (the `paper` cache policy); otherwise against every fresh row.
    pub paper: bool,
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

/// Waits (at most a minute, heartbeats going) for the feature cache to create its shared matrix.
fn open_shared(path: &Path, rows: usize, stop: &AtomicBool) -> Result<Option<SharedCache>, MinerError> {
    let t = std::time::Instant::now();
    loop {
        // SAFETY: the shared matrix is only ever replaced by rename, never truncated.
        match unsafe { SharedCache::open(path, false) } {
            Ok(m) if m.len() == rows => return Ok(Some(m)),
            Ok(m) => {
                return Err(MinerError::Config(format!(
                    "feature matrix {} has {} rows, the train split {rows}: it belongs to another store",
                    path.display(),
                    m.len()
                )))
            }
            Err(e) if t.elapsed() > Duration::from_secs(60) => return Err(e.into()),
            Err(_) if stop.load(Ordering::Relaxed) => return Ok(None),
            Err(_) => {
                quarry_ipc::keepalive();
                std::thread::sleep(Duration::from_millis(20));
            }
        }
    }
}

/// Mines and publishes until `epochs` are done, `stop` is raised, or the consumers are gone.
pub fn run(cfg: &MinerConfig, stop: &AtomicBool) -> Result<MinerReport, MinerError> {
    if cfg.workers == 0 || cfg.worker >= cfg.workers {
        return Err(MinerError::Config(format!("worker {} of {}", cfg.worker, cfg.workers)));
    }
    // The producer first: decoders subscribe once it exists (so that they are connected to it
    // from its first plan), and must not wait for the index below.
    let node = quarry_ipc::node(&format!("miner-{}", cfg.worker))?;
    let tx: Sender<TuplePlan> = Sender::open(&node, &plan_service(&cfg.run_id, cfg.worker), plans_qos(cfg.decoders))?;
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
    let mut beat = Heartbeat::open(&node, &cfg.run_id, process::MINER, cfg.worker)?;
    let shared = match &cfg.features {
        Some(p) => match open_shared(p, geo.len(), stop)? {
            Some(m) => Some(m),
            None => return Ok(MinerReport::default()),
        },
        None => None,
    };
    // No features: an empty in-memory cache (every hard slot falls back to random).
    let empty = FeatureCache::new(geo.len(), 1)?;
    let windows =
        cfg.paper.then(|| PaperWindows::new(&geo, &track, cfg.seed, quarry_features::policy::CachePolicy::PAPER));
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
            let end = (start + BATCH).min(anchors.len());
            let fresh = shared.as_ref().map(|m| m.fresh(cfg.max_age));
            let source: &dyn RowSource = match &fresh {
                Some(f) => f,
                None => &empty,
            };
            let results = match &windows {
                Some(w) => {
                    let items: Vec<(u64, u32)> = (start..end).map(|i| (i as u64, anchors[i])).collect();
                    let m = shared.as_ref().expect("the paper policy mines against the shared matrix");
                    let mut waited = std::time::Instant::now();
                    let mut ready = |window: u64| loop {
                        if m.windows_done() > window {
                            return true;
                        }
                        if stop.load(Ordering::Relaxed) {
                            return false;
                        }
                        if waited.elapsed() > Duration::from_secs(30) {
                            tracing::warn!(
                                window,
                                done = m.windows_done(),
                                "still waiting for the paper window's refresh"
                            );
                            waited = std::time::Instant::now();
                        }
                        quarry_ipc::keepalive();
                        std::thread::sleep(Duration::from_millis(5));
                    };
                    match miner.mine_paper(w, source, cfg.seed, epoch, &items, &mut ready) {
                        Some(r) => r,
                        None => return Ok(report),
                    }
                }
                None => {
                    let version = shared.as_ref().map_or(0, |m| m.newest_step().max(0) as u64);
                    let view = CacheView::whole(source, version);
                    miner.mine_range(&view, cfg.seed, epoch, &anchors, start..end)
                }
            };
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
