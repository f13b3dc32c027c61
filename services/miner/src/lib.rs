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
//! - The run's clock ([`quarry_features::Clock`], in the shared matrix): a batch is mined and
//!   published in chunks of [`CHUNK`] anchors, each once the trainer is within
//!   [`MinerConfig::max_lead_steps`] of the chunk's [`TrainedBound`] (or a decoder waits for
//!   it); the staleness bound is applied at that bound, and every plan carries it.

pub mod cli;

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use quarry_features::{Clock, FeatureCache, RowSource, SharedCache};
use quarry_geo::{epoch_anchors, reference_track, EpochMode, GeoConfig, GeoError, GeoIndex, Radii};
use quarry_ipc::{plans_qos, Heartbeat, Sender};
use quarry_mining::{CacheView, Miner, MiningConfig, MiningError, PaperWindows, BATCH};
use quarry_proto::{plan_service, process, TuplePlan, NO_STEP, PLAN_LAST_IN_BATCH, PLAN_LAST_IN_WINDOW};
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
    /// How each epoch's anchors are chosen.
    pub anchors: EpochMode,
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
    /// Rows more than this many steps older than the step that will train a tuple count as
    /// absent for it: their hard slots fall back to random examples (None: no bound). The step
    /// is the miner's upper bound on it ([`TrainedBound`]), so the bound holds when trained.
    pub max_age: Option<u64>,
    /// How far ahead of the trainer a miner may mine, in steps: plans whose trained-step bound
    /// lies more than this ahead of the trainer's step wait (plans of the mining batch right
    /// after the trainer's are never held back, so the run cannot stall on it).
    pub max_lead_steps: u64,
    /// Tuples per training step (turns anchors into steps for the bound).
    pub tuples_per_step: usize,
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

impl MinerError {
    /// True when a restart would only repeat the failure (the store, the settings or the
    /// geometry they give): the launcher then ends the run with this miner's message instead
    /// of restarting it until its budget runs out.
    pub fn is_configuration(&self) -> bool {
        matches!(self, MinerError::Store(_) | MinerError::Mining(_) | MinerError::Geo(_) | MinerError::Config(_))
    }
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

/// Anchors mined and published together: the bound on the trained step (and the wait for the
/// trainer) is per chunk, so a chunk's first anchors are judged at most `CHUNK /
/// tuples_per_step` steps more strictly than they need to be, and a lead of a few chunks keeps
/// a short run's first steps from being mined against an empty cache.
pub const CHUNK: usize = 128;

/// The chunks of the batch of anchors `start..end`: [`CHUNK`] anchors each, cut also where a
/// paper window (of `window` anchors from the epoch's first) ends, so a window's last plans
/// are published before its successor's refresh is waited for (the trainer's weights at the
/// successor's first step are what that refresh embeds with).
fn chunks(start: usize, end: usize, window: Option<usize>) -> Vec<(usize, usize)> {
    let mut out = Vec::new();
    let mut c0 = start;
    while c0 < end {
        let mut c1 = (c0 + CHUNK).min(end);
        if let Some(w) = window.filter(|&w| w > 0) {
            c1 = c1.min((c0 / w + 1) * w);
        }
        out.push((c0, c1));
        c0 = c1;
    }
    out
}

/// The upper bound on the step that trains a plan, from the trainer's clock: the first step of
/// mining batch g is at most the first step of the trainer's batch plus the steps each batch
/// in between can make (its anchors / tuples per step: skipped anchors and replaced tuples only
/// make fewer), and the plan at position k of its batch is trained at most k / tuples_per_step
/// steps after that.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct TrainedBound {
    /// Tuples per step.
    pub tuples_per_step: u64,
}

impl TrainedBound {
    /// The bound for the plan at position `k` of mining batch `batch`, under `clock`;
    /// `anchors_of(h)` is an upper bound on the anchors of batch h.
    pub fn of(&self, clock: Clock, batch: u64, k: u64, anchors_of: impl Fn(u64) -> u64) -> u64 {
        let tps = self.tuples_per_step.max(1);
        if batch < clock.batch {
            // Already behind the trainer (a replay after a restart): every step it made lies
            // before the trainer's batch.
            return clock.batch_first_step.max(clock.step);
        }
        let before: u64 = (clock.batch..batch).map(|h| anchors_of(h) / tps).sum();
        clock.batch_first_step + before + k / tps
    }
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

/// Waits until the trainer (its clock in the shared matrix) is within the lead of the plan at
/// position `k` of mining batch `batch`, or a decoder waits for the chunk that starts at
/// position `first`; returns (the bound on the step that trains the plan, the trainer's step),
/// None when stopped.
#[allow(clippy::too_many_arguments)]
fn wait_for_trainer(
    m: &SharedCache,
    cfg: &MinerConfig,
    bound: &TrainedBound,
    batch: u64,
    first: u64,
    k: u64,
    anchors_of: &dyn Fn(u64) -> u64,
    stop: &AtomicBool,
) -> Option<(u64, u64)> {
    let mut said = std::time::Instant::now();
    loop {
        // The cache sets the clock when it creates the matrix, so it is there from the start.
        let clock = m.clock().unwrap_or_default();
        let u = bound.of(clock, batch, k, anchors_of);
        // A chunk a decoder waits for is mined whatever the lead: the trainer cannot move
        // until it is (skipped anchors make fewer steps than the bound counts).
        let wanted = (batch, first) <= clock.wanted;
        if u.saturating_sub(clock.step) <= cfg.max_lead_steps || wanted {
            return Some((u, clock.step));
        }
        if stop.load(Ordering::Relaxed) {
            return None;
        }
        if said.elapsed() > Duration::from_secs(60) {
            tracing::info!(batch, first, bound = u, ?clock, "waiting for the trainer (max_lead_steps)");
            said = std::time::Instant::now();
        }
        quarry_ipc::keepalive();
        std::thread::sleep(Duration::from_millis(2));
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
    tracing::info!(train = geo.len(), mib = geo.byte_len() >> 20, sharing = %geo.sharing(), "geo index");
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
    let windows = cfg
        .paper
        .then(|| PaperWindows::new(&geo, &track, cfg.seed, cfg.anchors, quarry_features::policy::CachePolicy::PAPER));
    tx.wait_for_subscribers(cfg.decoders, Duration::from_secs(60))?;
    let mut report = MinerReport::default();
    let mut global_batch = 0u64;
    let mut epoch = 0u64;
    let bound = TrainedBound { tuples_per_step: cfg.tuples_per_step.max(1) as u64 };
    // (first global batch, anchors) of this epoch and the one before: the anchors of the
    // batches between the trainer's and the one being mined.
    let mut epochs_seen: [(u64, u64); 2] = [(0, 0); 2];
    let mut lead = -1.0f32;
    while cfg.epochs.is_none_or(|e| epoch < e) {
        let anchors = epoch_anchors(&geo, &track, cfg.anchors, cfg.seed, epoch);
        if anchors.is_empty() {
            return Err(MinerError::Config(
                "the epoch has no anchors (no reference traversal in the train split?)".into(),
            ));
        }
        epochs_seen = [epochs_seen[1], (global_batch, anchors.len() as u64)];
        let anchors_of = |h: u64| {
            for &(first, n) in epochs_seen.iter().rev() {
                if h >= first && n > 0 {
                    let i = h - first;
                    return n.saturating_sub(i * BATCH as u64).min(BATCH as u64);
                }
            }
            BATCH as u64
        };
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
            for (c0, c1) in chunks(start, end, windows.as_ref().map(|w| w.lookahead())) {
                // The trained-step bound of the chunk's last plan, once the trainer is close
                // enough; None without a trainer clock (no features: nothing to age).
                let trained = match &shared {
                    Some(m) => match wait_for_trainer(
                        m,
                        cfg,
                        &bound,
                        batch,
                        (c0 - start) as u64,
                        (c1 - 1 - start) as u64,
                        &anchors_of,
                        stop,
                    ) {
                        Some(t) => Some(t),
                        None => return Ok(report),
                    },
                    None => None,
                };
                if let Some((u, t)) = trained {
                    lead = u as f32 - t as f32;
                }
                let trained = trained.map(|(u, _)| u);
                let fresh = shared.as_ref().map(|m| {
                    let at = trained.unwrap_or_else(|| m.newest_step().max(0) as u64);
                    m.fresh(cfg.max_age, at)
                });
                let source: &dyn RowSource = match &fresh {
                    Some(f) => f,
                    None => &empty,
                };
                let mined = match &windows {
                    Some(w) => {
                        let items: Vec<(u64, u32)> = (c0..c1).map(|i| (i as u64, anchors[i])).collect();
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
                        // Each tuple depends on its (seed, epoch, index) and the exact search
                        // only, so chunks give the tuples a whole batch would.
                        let items: Vec<(u64, u32)> = (c0..c1).map(|i| (i as u64, anchors[i])).collect();
                        // Beating meanwhile: at a large cache a chunk can outlast hang_s.
                        quarry_ipc::while_beating(|| miner.mine_batch(&view, cfg.seed, epoch, &items))
                    }
                };
                // Published chunk by chunk: the decoders' need for the next chunk is what
                // lets a miner past its lead.
                let trained = trained.unwrap_or(NO_STEP);
                for (k, r) in mined.into_iter().enumerate() {
                    let index = (c0 + k) as u64;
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
                    plan.train_step_bound = trained;
                    if c0 + k + 1 == end {
                        plan.flags |= PLAN_LAST_IN_BATCH;
                    }
                    if let Some(w) = &windows {
                        let i = c0 + k;
                        plan.window = w.window_of(epoch, i as u64);
                        if (i + 1) % w.lookahead() == 0 || i + 1 == anchors.len() {
                            plan.flags |= PLAN_LAST_IN_WINDOW;
                        }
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
                        c.figures[2] = lead;
                    });
                }
            }
            report.batches += 1;
        }
        epoch += 1;
    }
    tx.linger(stop);
    Ok(report)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn chunks_cover_the_batch_and_end_where_a_paper_window_ends() {
        assert_eq!(chunks(512, 1000, None), vec![(512, 640), (640, 768), (768, 896), (896, 1000)]);
        let c = chunks(512, 1024, Some(250));
        assert_eq!(c, vec![(512, 640), (640, 750), (750, 878), (878, 1000), (1000, 1024)]);
        assert!(c.windows(2).all(|p| p[0].1 == p[1].0));
        assert!(c.iter().all(|&(a, b)| b > a && b - a <= CHUNK && a / 250 == (b - 1) / 250));
    }

    #[test]
    fn the_trained_step_bound_counts_every_batch_between_at_its_most_steps() {
        let b = TrainedBound { tuples_per_step: 2 };
        let full = |_: u64| BATCH as u64;
        let clock = Clock { step: 300, batch: 1, batch_first_step: 250, wanted: (1, 100) };
        // Batch 1 starts at 250; its plan 0 is trained at most then, plan 511 at 250 + 255.
        assert_eq!(b.of(clock, 1, 0, full), 250);
        assert_eq!(b.of(clock, 1, 511, full), 505);
        // Batch 3: two batches of at most 256 steps each in between.
        assert_eq!(b.of(clock, 3, 10, full), 250 + 512 + 5);
        // A short batch in between (an epoch's last) makes fewer steps.
        assert_eq!(b.of(clock, 3, 10, |h| if h == 2 { 100 } else { 512 }), 250 + 256 + 50 + 5);
        // A batch behind the trainer's: every step it made is behind the trainer.
        assert_eq!(b.of(clock, 0, 511, full), 300);
    }

    #[test]
    fn the_bound_holds_for_every_plan_whatever_is_skipped() {
        // Simulate the decoders' rule (steps never span batches; skipped plans make no tuple)
        // over random skip patterns, with the clock taken at every batch start.
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        for tps in 1..=3u64 {
            let b = TrainedBound { tuples_per_step: tps };
            let sizes: Vec<u64> = (0..8).map(|h| if h % 3 == 2 { rng.random_range(1..=512) } else { 512 }).collect();
            let mut first = vec![0u64; sizes.len() + 1];
            let mut trained_at: Vec<Vec<Option<u64>>> = Vec::new();
            for (h, &n) in sizes.iter().enumerate() {
                let mut tuples = 0u64;
                let mut steps = Vec::new();
                for _ in 0..n {
                    let skip = rng.random_bool(0.2);
                    steps.push((!skip).then(|| first[h] + tuples / tps));
                    tuples += u64::from(!skip);
                }
                first[h + 1] = first[h] + tuples / tps;
                trained_at.push(steps);
            }
            for trainer in 0..sizes.len() {
                let clock = Clock {
                    step: first[trainer] + 1,
                    batch: trainer as u64,
                    batch_first_step: first[trainer],
                    wanted: (0, 0),
                };
                for g in trainer..sizes.len() {
                    for (k, s) in trained_at[g].iter().enumerate() {
                        if let Some(s) = s.filter(|&s| s < first[g + 1]) {
                            let u = b.of(clock, g as u64, k as u64, |h| sizes[h as usize]);
                            assert!(s <= u, "tps {tps}: batch {g} plan {k} trained at {s} > bound {u}");
                        }
                    }
                }
            }
        }
    }
}
