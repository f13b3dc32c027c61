//! The feature-cache process: owns the run's feature matrix in shared memory (one f16 row per
//! train image, stamped with the step it was computed at), writes the trainer's and the
//! refreshers' rows into it in place, and drives the refreshers by the run's cache policy.
//! Miners map the same memory read-only and search it in place: one copy, whatever the number
//! of miners, no snapshot copies, no re-mapping.
//!
//! # Layout
//! - [`CacheConfig`], [`run`]: receive updates on `features`, write them in place
//!   ([`quarry_features::SharedCache`]: a seqlock per row, so no reader takes a torn row), send
//!   refresh requests to the refreshers (`refresh/<k>`, at most [`IN_FLIGHT`] each), and every
//!   `snapshot_every` save a snapshot (temporary file, fsync, rename).
//! - [`Policy`]: `trainer` (only what the trainer embeds), `whole` (every train row re-embedded
//!   round-robin by the refreshers), `paper` (the paper's window of 1000 + 250 rows, re-embedded
//!   just before its anchors are mined; miners wait for it).
//! - Restarts: a restarted cache re-opens the shared matrix (rows a killed writer left
//!   half-written are dropped) or, when it is gone, reloads the last snapshot whose size matches.

pub mod cli;

use std::collections::{BTreeMap, HashMap, HashSet};
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use quarry_features::{Clock, SharedCache, NEVER};
use quarry_geo::{reference_track, GeoIndex};
use quarry_ipc::{control_qos, features_qos, refresh_qos, Heartbeat, Receiver, Sender, SliceReceiver};
use quarry_mining::PaperWindows;
use quarry_proto::{
    check_version, control, control_service, features_service, process, refresh_service, Control, FeatureUpdateHeader,
    RefreshRequest, MAX_UPDATE_ROWS, NO_REQUEST, NO_STEP, NO_WINDOW,
};
use quarry_store::{Split, Store};

/// File name of the shared matrix inside the run directory.
pub const SHARED: &str = "features.shm";
/// Refresh requests outstanding per refresher (so a send never waits on a busy refresher).
pub const IN_FLIGHT: usize = 2;
/// A request not answered this long is sent again (its refresher died or was restarted).
const REQUEST_TIMEOUT: Duration = Duration::from_secs(30);

/// Which rows the cache holds and who keeps them fresh.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Policy {
    /// What the trainer embeds anyway (its batches and its `refresh_per_step` extras).
    Trainer,
    /// Every train row, re-embedded round-robin by the refreshers.
    Whole,
    /// The paper's window: 1000 train images of a shuffled order plus the next 250 anchors,
    /// re-embedded by the refreshers with the current weights before its anchors are mined.
    Paper,
}

impl std::str::FromStr for Policy {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "trainer" => Ok(Policy::Trainer),
            "whole" => Ok(Policy::Whole),
            "paper" => Ok(Policy::Paper),
            other => Err(format!("cache policy `{other}`: use paper, whole or trainer")),
        }
    }
}

/// Settings of the feature cache.
#[derive(Clone, Debug)]
pub struct CacheConfig {
    /// Store directory (the train split defines the rows).
    pub store: PathBuf,
    /// Run id.
    pub run_id: String,
    /// Descriptor dimension of the rows.
    pub dim: usize,
    /// The shared matrix the miners map.
    pub shared: PathBuf,
    /// Snapshot file, outside shared memory (None: no snapshots).
    pub snapshot: Option<PathBuf>,
    /// How often a snapshot is written (and once at the end).
    pub snapshot_every: Duration,
    /// Cache policy.
    pub policy: Policy,
    /// Refresher processes to send work to.
    pub refreshers: usize,
    /// Staleness bound of the miners, steps (reported: rows within it).
    pub max_age: Option<u64>,
    /// Seed of the run's epochs (the paper windows follow them).
    pub seed: u64,
    /// How the epochs' anchors are chosen (the miners' choice: the windows follow it).
    pub anchors: quarry_geo::EpochMode,
    /// Tuples per training step (turns anchors into steps).
    pub tuples_per_step: usize,
    /// Paper policy: a window's rows are embedded with weights at most this many steps older
    /// than any step that trains its tuples (the paper's 125: each window re-embedded with the
    /// current weights before its 125 training batches). At least a window's steps (its 250
    /// anchors over the tuples per step); each further window's worth lets a window be embedded
    /// that much earlier, while the one before trains.
    pub paper_refresh_steps: u64,
    /// Whole policy with a bound: refresh at this many times the rate the bound needs (N rows
    /// every `max_age` steps at the trainer's pace) rather than flat out, so refreshers leave
    /// the rest of the CPU to the trainer (0: flat out).
    pub refresh_margin: f64,
    /// The trainer's position the run (re)starts at: the clock until the trainer reports (its
    /// mining batch: paper windows before it are not refreshed again; its step: rows a
    /// reloaded snapshot holds from after it are dropped).
    pub start: Clock,
    /// Rows stamped more than this many steps ahead of the trainer's clock are refused.
    pub max_lead_steps: u64,
}

/// Why the cache stopped with an error.
#[derive(Debug, thiserror::Error)]
pub enum CacheError {
    /// The store did not open.
    #[error(transparent)]
    Store(#[from] quarry_store::StoreOpenError),
    /// The train split is unusable.
    #[error(transparent)]
    Geo(#[from] quarry_geo::GeoError),
    /// Building or saving the matrix failed.
    #[error(transparent)]
    Features(#[from] quarry_features::FeatureError),
    /// The channel failed.
    #[error(transparent)]
    Ipc(#[from] quarry_ipc::IpcError),
    /// A peer speaks another layout.
    #[error(transparent)]
    Version(#[from] quarry_proto::VersionMismatch),
}

/// An update that does not fit the cache (refused and counted; the cache goes on).
#[derive(Debug, thiserror::Error, PartialEq)]
#[error("feature update of step {step}: {detail}")]
pub struct BadUpdate {
    /// Step of the update.
    pub step: u64,
    /// What is wrong.
    pub detail: String,
    /// Stamped ahead of the trainer's clock (the rest are malformed).
    pub ahead: bool,
}

/// What the cache did.
#[derive(Debug, Default, Clone, PartialEq, Eq)]
pub struct CacheReport {
    /// Updates applied.
    pub updates: u64,
    /// Updates refused (malformed, or stamped ahead of the trainer's clock).
    pub refused: u64,
    /// Of those, updates stamped more than the allowed lead ahead of the trainer's clock.
    pub future: u64,
    /// Rows of a reloaded snapshot stamped after the start step, dropped.
    pub dropped: u64,
    /// Whether a shared matrix that was there could not be re-opened (its rows lost).
    pub lost_matrix: bool,
    /// Whether an unusable snapshot was moved aside.
    pub snapshot_set_aside: bool,
    /// Rows that held NaN or infinity, not stored.
    pub non_finite: u64,
    /// Of those, paper-window rows left absent after their re-embeddings.
    pub given_up: u64,
    /// Images their senders could not decode: rows made absent.
    pub undecodable: u64,
    /// Rows written (an image can be written many times).
    pub rows: u64,
    /// Of which from refreshers.
    pub refreshed: u64,
    /// Rows for images outside the train split, ignored.
    pub ignored: u64,
    /// Rows present when it started (reloaded after a restart).
    pub reloaded: u64,
    /// Snapshots written.
    pub snapshots: u64,
    /// Newest step seen.
    pub version: u64,
    /// Paper windows refreshed without weights close enough to their steps, because the
    /// trainer waited for them with no weights of its step published (a trainer that never
    /// publishes at its waits, or a window's end the decoders never reported).
    pub late_windows: u64,
}

/// What [`Cache::open`] started with, and what it could not keep.
#[derive(Debug, Default, Clone, PartialEq, Eq)]
pub struct Opened {
    /// Rows present (re-opened or reloaded).
    pub present: usize,
    /// Rows of a reloaded snapshot stamped after the start step, dropped.
    pub dropped: usize,
    /// Why a shared matrix that was there could not be re-opened (its rows are lost).
    pub lost: Option<String>,
    /// A snapshot that could not be used: where it was moved, and why.
    pub set_aside: Option<(PathBuf, String)>,
}

/// Moves an unusable snapshot to `<name>.unreadable[.N]` beside it (never over an earlier one).
fn set_aside(p: &std::path::Path) -> std::io::Result<PathBuf> {
    let name = p.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    for n in 0..1000 {
        let suffix = if n == 0 { String::new() } else { format!(".{n}") };
        let to = p.with_file_name(format!("{name}.unreadable{suffix}"));
        if !to.exists() {
            std::fs::rename(p, &to)?;
            return Ok(to);
        }
    }
    Err(std::io::Error::other("1000 snapshots are set aside already"))
}

/// The shared matrix and the map from store image id to row.
pub struct Cache {
    matrix: SharedCache,
    /// The train split's rows (mapped, shared with the miners): row `r` is `geo.image_id(r)`.
    geo: GeoIndex,
    /// The newest stamp accepted: the trainer's clock plus the allowed lead (None: any).
    stamp_limit: Option<u64>,
    /// When the clock was first seen, at which step: the trainer's pace, which the allowed
    /// lead of a stamp covers (heartbeats lag the trainer by up to their period).
    clock_origin: Option<(Instant, u64)>,
    /// Whether rows that answer no refresh request (the trainer's own) are written: not under
    /// the paper policy, whose windows must each come from one network.
    pub own_rows: bool,
}

/// Steps a stamp may lie ahead of the trainer's clock beyond the miners' lead and the steps the
/// trainer makes in [`STAMP_LAG`] at its pace: a stamp further ahead is not the run's clock.
pub const STAMP_SLACK: u64 = 1024;
/// How long the clock may lag the trainer (a few heartbeat periods).
const STAMP_LAG: Duration = Duration::from_secs(2);

impl Cache {
    /// The train split's rows in `shared`: re-opened when it is there and matches (a restart),
    /// else created, and then filled from `snapshot` when that matches, without its rows
    /// stamped after `start_step` (a resumed run's discarded trajectory). Every loss is said: a
    /// shared matrix that cannot be re-opened (its rows are lost) and a snapshot that cannot be
    /// used (moved aside for inspection, so the next snapshot does not overwrite it).
    pub fn open(
        store: &Store,
        dim: usize,
        shared: &std::path::Path,
        snapshot: Option<&std::path::Path>,
        start_step: u64,
    ) -> Result<(Self, Opened), CacheError> {
        let geo = GeoIndex::from_store(store, Split::Train)?;
        tracing::info!(train = geo.len(), mib = geo.byte_len() >> 20, sharing = %geo.sharing(), "geo index");
        let mut opened = Opened::default();
        // SAFETY: the shared file belongs to this run's private directory and is only replaced
        // by rename, never truncated.
        let reopened = match unsafe { SharedCache::open(shared, true) } {
            Ok(m) if (m.len(), m.dim()) == (geo.len(), dim) => Some(m),
            Ok(m) => {
                opened.lost = Some(format!(
                    "{} holds {} rows of {} values, the run wants {} of {dim}",
                    shared.display(),
                    m.len(),
                    m.dim(),
                    geo.len()
                ));
                None
            }
            Err(_) if !shared.exists() => None, // the run's first start
            Err(e) => {
                opened.lost = Some(e.to_string());
                None
            }
        };
        if let Some(why) = &opened.lost {
            tracing::warn!(
                path = %shared.display(),
                "the shared feature matrix could not be re-opened ({why}): its rows are lost, a new one is \
                 made{}",
                if snapshot.is_some() { " and filled from the snapshot" } else { "" }
            );
        }
        let matrix = match reopened {
            Some(m) => m,
            None => {
                let m = SharedCache::create(shared, geo.len(), dim)?;
                if let Some(p) = snapshot.filter(|p| p.exists()) {
                    let loaded = m.load_snapshot(p);
                    match loaded {
                        Ok(n) => {
                            opened.dropped = m.drop_after(start_step.min(i64::MAX as u64) as i64);
                            tracing::info!(
                                rows = n - opened.dropped,
                                dropped = opened.dropped,
                                start_step,
                                "reloaded the last snapshot, without its rows stamped after the start step"
                            )
                        }
                        Err(e) => {
                            // Rows read before the damage stay, under the same rule as a whole one.
                            opened.dropped = m.drop_after(start_step.min(i64::MAX as u64) as i64);
                            let aside = set_aside(p);
                            tracing::warn!(
                                path = %p.display(),
                                "the snapshot cannot be used ({e}): the cache starts without its rows; {}",
                                match &aside {
                                    Ok(a) => format!("it is kept for inspection as {}", a.display()),
                                    Err(e) => format!("moving it aside failed ({e}), the next snapshot replaces it"),
                                }
                            );
                            opened.set_aside = Some((aside.unwrap_or_else(|_| p.to_path_buf()), e.to_string()));
                        }
                    }
                }
                m
            }
        };
        opened.present = (0..matrix.len()).filter(|&i| matrix.step(i) != NEVER).count();
        Ok((Self { matrix, geo, stamp_limit: None, clock_origin: None, own_rows: true }, opened))
    }

    /// The matrix.
    pub fn matrix(&self) -> &SharedCache {
        &self.matrix
    }

    /// Merges `c` into the clock in the shared matrix (where miners read it): the trainer's
    /// position when `c`'s is ahead of the one there, the decoders' need when `c`'s is
    /// further; from now on rows stamped more than `lead` + [`STAMP_SLACK`] steps (and what the
    /// trainer makes in the clock's lag at its pace) ahead of the trainer are refused. Returns
    /// the clock in force.
    pub fn advance_clock(&mut self, c: Clock, lead: u64) -> Clock {
        let old = self.matrix.clock();
        let mut now = old.unwrap_or(c);
        if (c.step, c.batch) > (now.step, now.batch) {
            (now.step, now.batch, now.batch_first_step) = (c.step, c.batch, c.batch_first_step);
        }
        now.wanted = now.wanted.max(c.wanted);
        if old != Some(now) {
            self.matrix.set_clock(now);
        }
        let (t0, s0) = *self.clock_origin.get_or_insert((Instant::now(), now.step));
        let pace = now.step.saturating_sub(s0) as f64 / t0.elapsed().as_secs_f64().max(1.0);
        let lag = (pace * STAMP_LAG.as_secs_f64()) as u64;
        self.stamp_limit = Some(now.step.saturating_add(lead).saturating_add(STAMP_SLACK).saturating_add(lag));
        now
    }

    /// Applies one update (header + little-endian f16 rows, then the images that failed to
    /// embed, whose rows become absent). Every count and length is checked against the
    /// header's bounds before anything is read.
    pub fn apply(&mut self, h: &FeatureUpdateHeader, payload: &[u8]) -> Result<Applied, BadUpdate> {
        let bad = |detail: String| BadUpdate { step: h.step, detail, ahead: false };
        let (n, d) = (h.n_rows as usize, h.dim as usize);
        if d != self.matrix.dim() {
            return Err(bad(format!("rows of dimension {d}, the cache holds {}", self.matrix.dim())));
        }
        if (n as u64 + h.n_failed as u64) > MAX_UPDATE_ROWS as u64 {
            return Err(bad(format!("{n} rows and {} failed images in one update", h.n_failed)));
        }
        if n > MAX_UPDATE_ROWS || Some(payload.len()) != n.checked_mul(d).and_then(|x| x.checked_mul(2)) {
            return Err(bad(format!("{} payload bytes for {n} rows of {d} f16", payload.len())));
        }
        if h.step > i64::MAX as u64 {
            return Err(bad("step out of range".into()));
        }
        if let Some(limit) = self.stamp_limit {
            if h.step > limit {
                return Err(BadUpdate {
                    ahead: true,
                    ..bad(format!(
                        "stamped ahead of the trainer's clock (rows may be stamped at most {limit}); refused"
                    ))
                });
            }
        }
        if h.request == NO_REQUEST && !self.own_rows {
            return Ok(Applied { ignored: n as u64, ..Applied::default() });
        }
        let mut a = Applied::default();
        let mut row = vec![0f32; d];
        for (k, &id) in h.ids[..n].iter().enumerate() {
            let Some(r) = self.geo.index_of(id).map(|r| r as usize) else {
                a.ignored += 1;
                continue;
            };
            for (x, b) in row.iter_mut().zip(payload[k * d * 2..(k + 1) * d * 2].chunks_exact(2)) {
                *x = half::f16::from_le_bytes([b[0], b[1]]).to_f32();
            }
            if row.iter().any(|x| !x.is_finite()) {
                a.non_finite.push(id);
                continue;
            }
            self.matrix.write_row(r, &row, h.step as i64).map_err(|e| bad(e.to_string()))?;
            a.written += 1;
        }
        // An image that failed to embed has no row: an older one would be trusted as its own.
        for id in &h.ids[n..n + h.n_failed as usize] {
            if let Some(r) = self.geo.index_of(*id).map(|r| r as usize) {
                a.failed.push(*id);
                self.matrix.clear_row(r);
            }
        }
        Ok(a)
    }
}

/// What one update did to the matrix.
#[derive(Debug, Default, Clone, PartialEq, Eq)]
pub struct Applied {
    /// Rows written.
    pub written: u64,
    /// Rows of images outside the train split (or the trainer's rows under the paper policy).
    pub ignored: u64,
    /// Images whose rows hold NaN or infinity: not stored.
    pub non_finite: Vec<u64>,
    /// Train images their sender could not embed (corrupt records): their rows made absent.
    pub failed: Vec<u64>,
}

/// One refresh request in flight.
struct Pending {
    refresher: usize,
    ids: Vec<u64>,
    window: u64,
    sent: Instant,
}

/// The refresh work: what to ask for next, what is in flight.
struct Refresh<'a> {
    policy: Policy,
    txs: Vec<Sender<RefreshRequest>>,
    pending: HashMap<u64, Pending>,
    next_request: u64,
    /// Whole policy: the next row of the round-robin.
    cursor: usize,
    /// Paper policy: the windows and, per window issued, the ids still to come back.
    windows: Option<PaperWindows<'a>>,
    next_window: u64,
    open_windows: BTreeMap<u64, HashSet<u64>>,
    /// Work queued to send: (window, ids).
    queue: std::collections::VecDeque<(u64, Vec<u64>)>,
    /// Paper policy: the weights step each open window is embedded with.
    pins: HashMap<u64, u64>,
    /// The first window of this cache's life: embedded with the trainer's newest weights
    /// whatever they are (where its steps start is not known).
    first_window: u64,
    /// The step of the trainer's newest published weights, from its heartbeats.
    weights: Option<u64>,
    /// Where each window's steps start, from the decoders' heartbeats (the furthest few).
    starts: BTreeMap<u64, u64>,
    /// Since when the trainer's clock has stood still (a window's refresh may be what it
    /// waits for).
    still: (u64, Instant),
    late_windows: u64,
    /// Paper policy: how often each id's row came back with NaN.
    retries: HashMap<u64, u32>,
    /// Whole policy: the pace of requests.
    pace: Pace,
}

/// The pace of whole-policy refresh requests: the rate the staleness bound needs, measured
/// from the trainer's progress, times a margin.
struct Pace {
    /// When the trainer's step was first seen, and that step.
    origin: Option<(Instant, i64)>,
    /// Rows that may be requested now.
    allowance: f64,
    at: Instant,
}

impl Pace {
    /// Rows/s to request (None: flat out, with no bound, no margin or no trainer pace yet).
    fn rate(&mut self, cache: &Cache, cfg: &CacheConfig) -> Option<f64> {
        let s = cfg.max_age.filter(|_| cfg.refresh_margin > 0.0)?;
        let step = cache.matrix.clock().map_or(cache.matrix.newest_step(), |c| c.step as i64);
        let (t0, s0) = *self.origin.get_or_insert((Instant::now(), step));
        let dt = t0.elapsed().as_secs_f64();
        // The trainer's pace over at least 20 s and 20 steps; flat out until then.
        if dt < 20.0 || step - s0 < 20 {
            return None;
        }
        let steps_per_s = (step - s0) as f64 / dt;
        Some(cfg.refresh_margin * cache.geo.len() as f64 * steps_per_s / s as f64)
    }
}

impl Refresh<'_> {
    /// Nothing asked for yet, sending to `txs`; the trainer's clock stands at `step`.
    fn new(policy: Policy, txs: Vec<Sender<RefreshRequest>>, step: u64) -> Self {
        Refresh {
            policy,
            txs,
            pending: HashMap::new(),
            retries: HashMap::new(),
            next_request: 0,
            cursor: 0,
            windows: None,
            next_window: 0,
            open_windows: BTreeMap::new(),
            queue: Default::default(),
            pace: Pace { origin: None, allowance: 0.0, at: Instant::now() },
            pins: HashMap::new(),
            first_window: 0,
            weights: None,
            starts: BTreeMap::new(),
            still: (step, Instant::now()),
            late_windows: 0,
        }
    }

    fn in_flight(&self, k: usize) -> usize {
        self.pending.values().filter(|p| p.refresher == k).count()
    }

    /// Queues more work when the queue runs dry, by the policy.
    fn plan(&mut self, cache: &Cache, cfg: &CacheConfig) {
        if !self.queue.is_empty() {
            return;
        }
        match self.policy {
            Policy::Trainer => {}
            Policy::Whole => {
                let n = cache.geo.len();
                // Paced: a request of 64 rows once the allowance has them.
                if let Some(rate) = self.pace.rate(cache, cfg) {
                    let now = Instant::now();
                    self.pace.allowance = (self.pace.allowance + rate * now.duration_since(self.pace.at).as_secs_f64())
                        .min(4.0 * MAX_UPDATE_ROWS as f64 * self.txs.len() as f64);
                    self.pace.at = now;
                    if self.pace.allowance < MAX_UPDATE_ROWS as f64 {
                        return;
                    }
                    self.pace.allowance -= MAX_UPDATE_ROWS as f64;
                    let ids: Vec<u64> = (0..MAX_UPDATE_ROWS.min(n))
                        .map(|k| cache.geo.image_id(((self.cursor + k) % n) as u32))
                        .collect();
                    self.cursor = (self.cursor + ids.len()) % n.max(1);
                    self.queue.push_back((NO_WINDOW, ids));
                    return;
                }
                for _ in 0..self.txs.len() * IN_FLIGHT {
                    let ids: Vec<u64> = (0..MAX_UPDATE_ROWS.min(n))
                        .map(|k| cache.geo.image_id(((self.cursor + k) % n) as u32))
                        .collect();
                    self.cursor = (self.cursor + ids.len()) % n.max(1);
                    self.queue.push_back((NO_WINDOW, ids));
                }
            }
            Policy::Paper => {
                let Some(windows) = &self.windows else { return };
                let Some(s) = self.weights else { return };
                let w = self.next_window;
                if self.open_windows.len() >= 2 {
                    return;
                }
                let clock = cache.matrix.clock().unwrap_or_default();
                if clock.step != self.still.0 {
                    self.still = (clock.step, Instant::now());
                }
                let last = window_last_step(windows, w, clock, self.starts.get(&w).copied(), cfg.tuples_per_step);
                let waited = self.still.1.elapsed();
                let fresh = last <= s.saturating_add(cfg.paper_refresh_steps);
                // The decoders have every plan before this window, the trainer still waits at
                // its step with its weights of that step published, and no decoder said where
                // the window starts (its last plan refused): refreshed anyway (counted), a run
                // never waits on its own freshness.
                let reached = clock.wanted >= window_first_plan(windows, w);
                let late = !fresh && reached && s >= clock.step && waited >= LATE_WINDOW;
                if !(fresh || w == self.first_window || late) {
                    return;
                }
                if late {
                    self.late_windows += 1;
                    tracing::warn!(
                        window = w,
                        weights = s,
                        last,
                        "paper window refreshed with weights older than paper_refresh_steps allows: the trainer waited {waited:?} for it"
                    );
                }
                let members: Vec<u64> = windows.members(w).iter().map(|&r| cache.geo.image_id(r)).collect();
                self.open_windows.insert(w, members.iter().copied().collect());
                self.pins.insert(w, s);
                for chunk in members.chunks(MAX_UPDATE_ROWS) {
                    self.queue.push_back((w, chunk.to_vec()));
                }
                self.next_window += 1;
            }
        }
    }

    /// Takes in what a heartbeat says of the paper windows: the trainer's newest weights, or
    /// where a decoder found a window's steps to start.
    fn heard(&mut self, c: &Control) {
        match c.process {
            // The latest, not the largest: a trainer resumed from a checkpoint publishes weights
            // older than those of its discarded steps (a stale resend only pins a window older).
            process::TRAINER if c.window_step != NO_STEP => self.weights = Some(c.window_step),
            process::DECODER if c.window != NO_WINDOW && c.window_step != NO_STEP => {
                self.starts.insert(c.window, c.window_step);
                while self.starts.len() > 8 {
                    self.starts.pop_first();
                }
            }
            _ => {}
        }
    }

    /// Sends queued work to refreshers with room; re-queues requests that timed out.
    fn send(&mut self) -> Result<(), CacheError> {
        let stale: Vec<u64> =
            self.pending.iter().filter(|(_, p)| p.sent.elapsed() > REQUEST_TIMEOUT).map(|(&r, _)| r).collect();
        for r in stale {
            let p = self.pending.remove(&r).expect("listed");
            tracing::warn!(request = r, refresher = p.refresher, "refresh request unanswered; sending it again");
            self.queue.push_front((p.window, p.ids));
        }
        // A refresher that is gone (killed; the launcher restarts it) answers nothing: its
        // requests go back to the queue at once.
        let gone: Vec<u64> =
            self.pending.iter().filter(|(_, p)| self.txs[p.refresher].consumers() == 0).map(|(&r, _)| r).collect();
        for r in gone {
            let p = self.pending.remove(&r).expect("listed");
            self.queue.push_front((p.window, p.ids));
        }
        for k in 0..self.txs.len() {
            while self.in_flight(k) < IN_FLIGHT {
                let Some((window, ids)) = self.queue.pop_front() else { return Ok(()) };
                let mut req = RefreshRequest {
                    n_ids: ids.len() as u32,
                    request: self.next_request,
                    window,
                    weights_step: self.pins.get(&window).copied().unwrap_or(NO_STEP),
                    ..Default::default()
                };
                req.ids[..ids.len()].copy_from_slice(&ids);
                // Lossy channel: never blocks; a refresher not connected yet just gets it again.
                if self.txs[k].publish(req)? == 0 {
                    self.queue.push_front((window, ids));
                    break;
                }
                self.pending.insert(self.next_request, Pending { refresher: k, ids, window, sent: Instant::now() });
                self.next_request += 1;
            }
        }
        Ok(())
    }

    /// Records what answered `request`: rows and failed images settle their ids, `retry` (rows
    /// that held NaN) go back to the queue up to [`NON_FINITE_RETRIES`] times and then settle
    /// as absent. Returns the number of paper windows now complete (None: no change) and how
    /// many ids were given up.
    fn answered(&mut self, request: u64, window: u64, ids: &[u64], retry: &[u64]) -> (Option<u64>, u64) {
        if self.pending.get(&request).is_some_and(|p| p.ids.iter().all(|i| ids.contains(i))) {
            self.pending.remove(&request);
        }
        if window == NO_WINDOW {
            return (None, 0); // the round-robin comes back to them
        }
        let mut again = Vec::new();
        let mut given_up = 0;
        for &id in retry {
            let n = self.retries.entry(id).or_insert(0);
            *n += 1;
            if *n <= NON_FINITE_RETRIES {
                again.push(id);
            } else {
                self.retries.remove(&id);
                given_up += 1;
            }
        }
        if let Some(left) = self.open_windows.get_mut(&window) {
            ids.iter().filter(|i| !again.contains(i)).for_each(|i| {
                left.remove(i);
            });
        }
        if !again.is_empty() {
            // Re-embedded with the newest weights: a window is complete only with every row.
            self.queue.push_back((window, again));
        }
        // Windows complete in order.
        let mut done = None;
        while let Some((&w, left)) = self.open_windows.iter().next() {
            if !left.is_empty() {
                break;
            }
            self.open_windows.remove(&w);
            self.pins.remove(&w);
            done = Some(w + 1);
        }
        (done, given_up)
    }
}

/// How long the trainer's clock stands still, with its weights of its step published, before
/// the next paper window is refreshed with them however far its steps may reach.
const LATE_WINDOW: Duration = Duration::from_secs(5);

/// An upper bound on the last step that trains paper window `w`'s tuples: from the step its
/// tuples start at when a decoder said so (`start`), else from the trainer's clock, as if
/// every anchor from the trainer's mining batch to the window's end made a tuple (steps never
/// span windows or batches, and skipped anchors make none, so there are never more).
fn window_last_step(windows: &PaperWindows, w: u64, clock: Clock, start: Option<u64>, tps: usize) -> u64 {
    let tps = tps.max(1) as u64;
    let end = windows.anchors_before(w + 1);
    if let Some(first) = start {
        return first + ((end - windows.anchors_before(w)) / tps).saturating_sub(1);
    }
    let per_epoch = windows.anchors_per_epoch();
    let batch = quarry_mining::BATCH as u64;
    let batches = per_epoch.div_ceil(batch).max(1);
    let before = (clock.batch / batches) * per_epoch + (clock.batch % batches) * batch;
    clock.batch_first_step + (end.saturating_sub(before) / tps).saturating_sub(1)
}

/// Where paper window `w`'s first plan lies: (mining batch, plans of it before).
fn window_first_plan(windows: &PaperWindows, w: u64) -> (u64, u64) {
    let (per_epoch, batch) = (windows.anchors_per_epoch(), quarry_mining::BATCH as u64);
    let first = windows.anchors_before(w);
    let (e, i) = (first / per_epoch.max(1), first % per_epoch.max(1));
    (e * per_epoch.div_ceil(batch).max(1) + i / batch, i % batch)
}

/// How often a paper window's row that came back with NaN is asked for again before it is
/// left absent (a diverged network stops the trainer itself).
const NON_FINITE_RETRIES: u32 = 3;

/// Age statistics of the rows at `now` under the bound `max_age`.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct AgeStats {
    /// Rows present.
    pub present: usize,
    /// Rows within the staleness bound (all present ones without a bound).
    pub fresh: usize,
    /// Median, 99th percentile and largest age, steps.
    pub p50: i64,
    /// 99th percentile.
    pub p99: i64,
    /// Largest.
    pub max: i64,
    /// Mean.
    pub mean: f64,
}

/// Ages of every present row of `m` on the trainer's clock (the newest row's step without
/// one): one pass, one partial selection per percentile.
pub fn age_stats(m: &SharedCache, max_age: Option<u64>, ages: &mut Vec<i64>) -> AgeStats {
    let now = m.clock().map_or(m.newest_step(), |c| c.step.min(i64::MAX as u64) as i64);
    ages.clear();
    ages.extend((0..m.len()).map(|i| m.step(i)).filter(|&s| s != NEVER).map(|s| now - s));
    if ages.is_empty() {
        return AgeStats::default();
    }
    let n = ages.len();
    let fresh = max_age.map_or(n, |a| ages.iter().filter(|&&x| x <= a as i64).count());
    let mean = ages.iter().sum::<i64>() as f64 / n as f64;
    let mut at = |q: f64| {
        let k = ((n - 1) as f64 * q).round() as usize;
        *ages.select_nth_unstable(k).1
    };
    let (p50, p99, max) = (at(0.5), at(0.99), at(1.0));
    AgeStats { present: n, fresh, p50, p99, max, mean }
}

/// Serves the cache until `stop` is raised.
pub fn run(cfg: &CacheConfig, stop: &AtomicBool) -> Result<CacheReport, CacheError> {
    // SAFETY: quarry never modifies a committed store in place.
    let store = unsafe { Store::open(&cfg.store) }?;
    let (mut cache, opened) = Cache::open(&store, cfg.dim, &cfg.shared, cfg.snapshot.as_deref(), cfg.start.step)?;
    let present = opened.present;
    // The run's clock from the start: miners bound the trained step with it, and rows stamped
    // ahead of it are refused.
    cache.advance_clock(cfg.start, cfg.max_lead_steps);
    // A paper window is embedded whole by the refreshers with one network: the trainer's rows
    // of other weights must not land among them.
    cache.own_rows = cfg.policy != Policy::Paper;
    tracing::info!(rows = cache.geo.len(), present, policy = ?cfg.policy, bytes = cache.matrix.bytes(), "feature cache ready");
    let node = quarry_ipc::node("feature-cache")?;
    let rx: SliceReceiver<FeatureUpdateHeader> =
        SliceReceiver::open_slice(&node, &features_service(&cfg.run_id), features_qos())?;
    // The trainers' heartbeats carry their position: the run's own clock.
    let clock_rx: Receiver<Control> = Receiver::open(&node, &control_service(&cfg.run_id), control_qos())?;
    let mut beat = Heartbeat::open(&node, &cfg.run_id, process::CACHE, 0)?;
    let geo = GeoIndex::from_store(&store, Split::Train)?;
    let track = reference_track(&store);
    let txs = (0..cfg.refreshers)
        .map(|k| Sender::open(&node, &refresh_service(&cfg.run_id, k), refresh_qos()))
        .collect::<Result<_, _>>()?;
    let mut refresh = Refresh::new(cfg.policy, txs, cfg.start.step);
    if cfg.policy == Policy::Paper {
        let w = PaperWindows::new(&geo, &track, cfg.seed, cfg.anchors, quarry_features::policy::CachePolicy::PAPER);
        // Resume at the window of the run's (re)start, or after the windows already done.
        let batches_per_epoch = w.anchors(0).len().div_ceil(quarry_mining::BATCH).max(1) as u64;
        let (e, b) = (cfg.start.batch / batches_per_epoch, cfg.start.batch % batches_per_epoch);
        let start = w.window_of(e, b * quarry_mining::BATCH as u64);
        refresh.next_window = start.max(cache.matrix.windows_done());
        refresh.first_window = refresh.next_window;
        cache.matrix.set_windows_done(refresh.next_window);
        refresh.windows = Some(w);
    }
    let mut report = CacheReport {
        reloaded: present as u64,
        dropped: opened.dropped as u64,
        lost_matrix: opened.lost.is_some(),
        snapshot_set_aside: opened.set_aside.is_some(),
        version: cache.matrix.newest_step().max(0) as u64,
        ..Default::default()
    };
    let (mut snapped, mut rate) = (Instant::now(), (Instant::now(), 0u64, 0.0f32));
    let mut ages = Vec::new();
    let mut stats = (Instant::now() - Duration::from_secs(5), AgeStats::default());
    while !stop.load(Ordering::Relaxed) {
        while let Some(c) = clock_rx.recv_timeout(Duration::ZERO)? {
            // Another layout's heartbeat is not this cache's to judge (the launcher names it).
            if c.layout_version != quarry_proto::LAYOUT_VERSION || c.kind == control::RESYNC {
                continue;
            }
            refresh.heard(&c);
            let seen = match c.process {
                process::TRAINER if c.batch_first_step <= c.step => {
                    Clock { step: c.step, batch: c.batch, batch_first_step: c.batch_first_step, wanted: (0, 0) }
                }
                process::DECODER => Clock { wanted: (c.batch, c.batch_first_step), ..Clock::default() },
                _ => continue,
            };
            cache.advance_clock(seen, cfg.max_lead_steps);
        }
        refresh.plan(&cache, cfg);
        refresh.send()?;
        let got = rx.recv_with(Duration::from_millis(20), |h, px| {
            // The header is copied out of shared memory before any field is trusted.
            let h = *h;
            // Another layout is refused and counted like any malformed update: a peer of
            // another build must not take the cache down (its restarts would repeat it).
            let applied = match check_version("a trainer or refresher (feature update)", h.layout_version) {
                Ok(()) => cache.apply(&h, px),
                Err(e) => Err(BadUpdate { step: h.step, detail: e.to_string(), ahead: false }),
            };
            (h, applied)
        })?;
        if let Some((h, applied)) = got {
            match applied {
                Ok(a) => {
                    report.updates += 1;
                    report.rows += a.written;
                    report.ignored += a.ignored;
                    report.non_finite += a.non_finite.len() as u64;
                    report.undecodable += a.failed.len() as u64;
                    report.version = report.version.max(h.step);
                    if !a.non_finite.is_empty() {
                        tracing::warn!(
                            step = h.step,
                            rows = a.non_finite.len(),
                            total = report.non_finite,
                            first = a.non_finite[0],
                            "rows holding NaN or infinity were not stored{}",
                            if h.window == NO_WINDOW { "" } else { "; their window waits for them again" }
                        );
                    }
                    if !a.failed.is_empty() {
                        tracing::warn!(
                            step = h.step,
                            images = a.failed.len(),
                            total = report.undecodable,
                            first = a.failed[0],
                            "images that failed to decode have no row (run `quarry store verify` on the store)"
                        );
                    }
                    if h.request != NO_REQUEST {
                        report.refreshed += a.written;
                        let n = (h.n_rows as usize + h.n_failed as usize).min(MAX_UPDATE_ROWS);
                        let (done, given_up) = refresh.answered(h.request, h.window, &h.ids[..n], &a.non_finite);
                        report.given_up += given_up;
                        if given_up > 0 {
                            tracing::warn!(
                                window = h.window,
                                given_up,
                                "rows still NaN after {NON_FINITE_RETRIES} re-embeddings are left absent"
                            );
                        }
                        if let Some(done) = done {
                            cache.matrix.set_windows_done(done);
                        }
                    }
                }
                Err(e) => {
                    report.refused += 1;
                    report.future += u64::from(e.ahead);
                    if report.refused == 1 || report.refused.is_multiple_of(1000) {
                        tracing::warn!(refused = report.refused, "{e}");
                    }
                }
            }
        }
        if let Some(p) = cfg.snapshot.as_ref().filter(|_| snapped.elapsed() >= cfg.snapshot_every) {
            // Written beside the loop, which keeps the heartbeat going: an fsync on a busy disk
            // can take seconds, and a silent cache would be taken for a hung one and killed.
            let saved = quarry_ipc::while_beating(|| cache.matrix.save_snapshot(p));
            match saved {
                Ok(_) => report.snapshots += 1,
                Err(e) => tracing::warn!(%e, "snapshot failed; the previous one is kept"),
            }
            snapped = Instant::now();
        }
        if stats.0.elapsed() >= Duration::from_secs(1) {
            stats = (Instant::now(), age_stats(&cache.matrix, cfg.max_age, &mut ages));
            let dt = rate.0.elapsed().as_secs_f64().max(1e-9);
            rate = (Instant::now(), report.refreshed, ((report.refreshed - rate.1) as f64 / dt) as f32);
        }
        let s = stats.1;
        let rows = cache.geo.len() as u64;
        beat.maybe(|c| {
            c.step = report.version;
            c.count = s.present as u64;
            c.batch = rows;
            c.batch_first_step = report.refused;
            c.figures = [
                s.mean as f32,
                s.max as f32,
                report.snapshots as f32,
                s.p50 as f32,
                s.p99 as f32,
                s.fresh as f32,
                rate.2,
                cache.matrix.windows_done() as f32,
            ];
        });
    }
    if let Some(p) = &cfg.snapshot {
        match cache.matrix.save_snapshot(p) {
            Ok(_) => report.snapshots += 1,
            Err(e) => tracing::warn!(%e, "final snapshot failed; the previous one is kept"),
        }
    }
    report.late_windows = refresh.late_windows;
    beat.now(control::DONE, |c| c.step = report.version);
    Ok(report)
}

#[cfg(test)]
mod tests {
    use super::*;
    use quarry_geo::EpochMode;
    use quarry_store::BuildOptions;
    use quarry_world::{World, WorldConfig};

    /// (rows written, ignored) of an update.
    fn wi(a: Applied) -> (u64, u64) {
        (a.written, a.ignored)
    }

    fn update(step: u64, ids: &[u64], d: usize, value: f32) -> (FeatureUpdateHeader, Vec<u8>) {
        let mut h = FeatureUpdateHeader { n_rows: ids.len() as u32, dim: d as u32, step, ..Default::default() };
        h.ids[..ids.len()].copy_from_slice(ids);
        let bytes = (0..ids.len() * d).flat_map(|_| half::f16::from_f32(value).to_le_bytes()).collect();
        (h, bytes)
    }

    /// A metadata-only store of a world of about `images` images in `dir`.
    fn metadata_store(dir: &std::path::Path, seed: u64, images: u64) -> Store {
        World::generate(WorldConfig::new(seed, images))
            .write_store(
                dir,
                BuildOptions { encode: Default::default(), metadata_only: true, source: "test".into() },
                false,
                &|_, _| {},
            )
            .unwrap();
        // SAFETY: private test store.
        unsafe { Store::open(dir) }.unwrap()
    }

    #[test]
    fn updates_land_in_their_rows_with_their_step_and_bad_ones_are_refused() {
        let tmp = tempfile::tempdir().unwrap();
        let dir = tmp.path().join("s");
        let store = metadata_store(&dir, 2, 300);
        let shared = tmp.path().join(SHARED);
        let (mut cache, Opened { present, .. }) = Cache::open(&store, 4, &shared, None, 0).unwrap();
        assert_eq!(present, 0);
        let geo = GeoIndex::from_store(&store, Split::Train).unwrap();
        let (a, b) = (geo.image_id(3), geo.image_id(10));
        let not_train = (0..store.len() as u64).find(|id| cache.geo.index_of(*id).is_none()).unwrap();
        let (h, px) = update(7, &[a, b, not_train], 4, 0.5);
        assert_eq!(wi(cache.apply(&h, &px).unwrap()), (2, 1));
        let mut row = vec![half::f16::ZERO; 4];
        assert_eq!(cache.matrix().read_row(3, &mut row).unwrap().step, 7);
        assert_eq!(row, vec![half::f16::from_f32(0.5); 4]);
        assert_eq!(cache.matrix().step(0), NEVER);
        let (h, px) = update(8, &[a], 3, 0.5);
        assert!(cache.apply(&h, &px).unwrap_err().to_string().contains("dimension 3"));
        let (h, px) = update(8, &[a], 4, 0.5);
        assert!(cache.apply(&h, &px[..6]).unwrap_err().to_string().contains("payload"));
        let (mut h, px) = update(8, &[a], 4, 0.5);
        h.n_rows = u32::MAX;
        assert!(cache.apply(&h, &px).is_err(), "a huge row count is refused, not read");
        let (h, px) = update(9, &[a], 4, f32::NAN);
        assert_eq!(cache.apply(&h, &px).unwrap().non_finite, vec![a], "non-finite rows are not stored");
        // An image its sender failed to decode: its row becomes absent (not a zero image's).
        let mut h = FeatureUpdateHeader { n_rows: 0, n_failed: 1, dim: 4, step: 9, ..Default::default() };
        h.ids[0] = a;
        assert_eq!(cache.matrix().step(3), 7);
        assert_eq!(cache.apply(&h, &[]).unwrap().failed, vec![a]);
        assert_eq!(cache.matrix().step(3), NEVER, "the failed image's old row is gone");
        h.n_failed = MAX_UPDATE_ROWS as u32;
        h.n_rows = 1;
        assert!(cache.apply(&h, &[0; 8]).is_err(), "rows and failed ids beyond one update are refused");
        // Once the trainer's clock is known, a stamp beyond it and the allowed lead is refused
        // (one far-future stamp would otherwise pass for the freshest row of the run), and the
        // clock never goes back.
        let c = Clock { step: 20, batch: 0, batch_first_step: 0, wanted: (0, 3) };
        assert_eq!(cache.advance_clock(c, 10), c);
        assert_eq!(cache.matrix().clock(), Some(c), "miners read the clock from the matrix");
        assert_eq!(cache.advance_clock(Clock { step: 5, ..c }, 10), c, "an older position is ignored");
        let need = Clock { wanted: (1, 7), ..Clock::default() };
        assert_eq!(cache.advance_clock(need, 10), Clock { wanted: (1, 7), ..c }, "a decoder's need, further");
        let (h, px) = update(i64::MAX as u64, &[b], 4, 0.25);
        let e = cache.apply(&h, &px).unwrap_err();
        assert!(e.ahead && e.to_string().contains("ahead of the trainer's clock"), "{e}");
        let (h, px) = update(31 + STAMP_SLACK, &[b], 4, 0.25);
        assert!(cache.apply(&h, &px).unwrap_err().ahead);
        let (h, px) = update(30, &[b], 4, 0.25);
        assert_eq!(wi(cache.apply(&h, &px).unwrap()), (1, 0), "within the lead");
        assert_eq!(cache.matrix().step(10), 30);
        // Under the paper policy only refreshers' rows land (a window is one network's).
        cache.own_rows = false;
        let (h, px) = update(31, &[a], 4, 0.75);
        assert_eq!(wi(cache.apply(&h, &px).unwrap()), (0, 1));
        let (h, px) = update(31, &[a], 4, 0.75);
        assert_eq!(wi(cache.apply(&FeatureUpdateHeader { request: 5, window: 0, ..h }, &px).unwrap()), (1, 0));
        assert_eq!(cache.matrix().step(3), 31);
        let (h, px) = update(7, &[a], 4, 0.5);
        cache.apply(&FeatureUpdateHeader { request: 6, window: 0, ..h }, &px).unwrap();
        cache.own_rows = true;
        // A restarted cache re-opens the shared matrix with its rows; without it, the snapshot,
        // less its rows stamped after the step the run restarts at.
        let snap = tmp.path().join("snap.bin");
        cache.matrix().save_snapshot(&snap).unwrap();
        drop(cache);
        let o = Cache::open(&store, 4, &shared, Some(&snap), 10).unwrap().1;
        assert_eq!((o.present, o.dropped), (2, 0), "a live matrix is the same trajectory: kept whole");
        std::fs::remove_file(&shared).unwrap();
        let o = Cache::open(&store, 4, &shared, Some(&snap), 40).unwrap().1;
        assert_eq!((o.present, o.dropped, o.lost.as_deref()), (2, 0, None), "reloaded from the snapshot");
        std::fs::remove_file(&shared).unwrap();
        let (reloaded, o) = Cache::open(&store, 4, &shared, Some(&snap), 10).unwrap();
        assert_eq!((o.present, o.dropped), (1, 1), "a resume at step 10 drops the row of step 30");
        assert_eq!((reloaded.matrix().step(3), reloaded.matrix().step(10)), (7, NEVER));
        drop(reloaded);
        // A snapshot of another dimension cannot be used: said, and kept aside (the next
        // snapshot would overwrite it) with its bytes.
        let bytes = std::fs::read(&snap).unwrap();
        let o = Cache::open(&store, 8, &tmp.path().join("other.shm"), Some(&snap), 40).unwrap().1;
        assert_eq!(o.present, 0);
        let (aside, why) = o.set_aside.expect("the snapshot was set aside");
        assert!(why.contains("snapshot of"), "{why}");
        assert_eq!(aside, tmp.path().join("snap.bin.unreadable"));
        assert_eq!(std::fs::read(&aside).unwrap(), bytes);
        assert!(!snap.exists());
        // A truncated snapshot: the same, beside the first one set aside.
        std::fs::write(&snap, &bytes[..bytes.len() / 3]).unwrap();
        std::fs::remove_file(&shared).unwrap();
        let o = Cache::open(&store, 4, &shared, Some(&snap), 40).unwrap().1;
        assert_eq!(o.present, 0);
        assert_eq!(o.set_aside.unwrap().0, tmp.path().join("snap.bin.unreadable.1"));
        // A shared matrix that is there but unreadable (or of another shape): its loss is said.
        std::fs::write(&shared, b"not a feature matrix").unwrap();
        let o = Cache::open(&store, 4, &shared, None, 0).unwrap().1;
        assert!(o.lost.is_some(), "{o:?}");
        let o = Cache::open(&store, 8, &shared, None, 0).unwrap().1;
        assert!(o.lost.as_deref().is_some_and(|w| w.contains("of 4 values, the run wants")), "{o:?}");
        let o = Cache::open(&store, 8, &shared, None, 0).unwrap().1;
        assert_eq!(o.lost, None, "re-opened the one it made");
    }

    #[test]
    fn a_paper_window_with_nan_rows_waits_for_them_and_a_failed_image_settles_its_row() {
        let mut r = Refresh::new(Policy::Paper, Vec::new(), 0);
        r.next_window = 2;
        r.open_windows = BTreeMap::from([(0, HashSet::from([1, 2, 3])), (1, HashSet::from([5]))]);
        // Row 2 came back NaN: window 0 stays open and asks for it again.
        assert_eq!(r.answered(0, 0, &[1, 2, 3], &[2]), (None, 0));
        assert_eq!(r.queue.pop_front(), Some((0, vec![2])));
        // Image 2 fails to decode this time: settled (absent), and window 0 is complete.
        assert_eq!(r.answered(1, 0, &[2], &[]), (Some(1), 0));
        // A row NaN every time is left absent after its retries; then its window completes.
        for _ in 0..NON_FINITE_RETRIES {
            assert_eq!(r.answered(2, 1, &[5], &[5]), (None, 0));
            assert_eq!(r.queue.pop_front(), Some((1, vec![5])));
        }
        assert_eq!(r.answered(3, 1, &[5], &[5]), (Some(2), 1));
        assert!(r.queue.is_empty() && r.open_windows.is_empty());
    }

    #[test]
    fn a_paper_window_is_embedded_only_with_weights_close_enough_to_every_step_it_trains() {
        let tmp = tempfile::tempdir().unwrap();
        let dir = tmp.path().join("s");
        let store = metadata_store(&dir, 3, 3000);
        let (cache, _) = Cache::open(&store, 4, &tmp.path().join(SHARED), None, 0).unwrap();
        let geo = GeoIndex::from_store(&store, Split::Train).unwrap();
        let track = reference_track(&store);
        let cfg = CacheConfig {
            store: dir.clone(),
            run_id: "t".into(),
            dim: 4,
            shared: tmp.path().join(SHARED),
            snapshot: None,
            snapshot_every: Duration::from_secs(60),
            policy: Policy::Paper,
            refreshers: 1,
            max_age: None,
            seed: 1,
            anchors: EpochMode::ReferenceMetre,
            tuples_per_step: 2,
            paper_refresh_steps: 125,
            start: Clock::default(),
            max_lead_steps: 512,
            refresh_margin: 2.0,
        };
        let w =
            PaperWindows::new(&geo, &track, 1, EpochMode::ReferenceMetre, quarry_features::policy::CachePolicy::PAPER);
        let ends: Vec<u64> = (1..4).map(|k| w.anchors_before(k)).collect();
        let mut r = Refresh::new(Policy::Paper, Vec::new(), 0);
        r.windows = Some(w);
        let trainer = |weights: u64| Control { process: process::TRAINER, window_step: weights, ..Control::default() };
        let decoder = |window: u64, first: u64| Control {
            process: process::DECODER,
            window,
            window_step: first,
            ..Control::default()
        };
        let opened = |r: &Refresh| (r.next_window, r.pins.clone());
        // No weights published yet: nothing to embed with.
        r.plan(&cache, &cfg);
        assert_eq!(r.next_window, 0);
        // The first window of the cache's life: the trainer's first weights.
        r.heard(&trainer(0));
        r.plan(&cache, &cfg);
        assert_eq!(opened(&r), (1, HashMap::from([(0, 0)])));
        // (Sent: more is planned only once the queue has run dry.)
        r.queue.clear();
        // Window 1 could reach step ends[1] / 2 - 1 by the clock's bound: weights of step 30
        // are too old for that with a bound of 125, and for where it starts (a decoder says
        // step 124, so its last step is at most 124 + (ends[1] - ends[0]) / 2 - 1).
        let last1 = 124 + (ends[1] - ends[0]) / 2 - 1;
        assert!(ends[1] / 2 - 1 > 30 + 125 && last1 > 30 + 125, "{ends:?}");
        cache.matrix.set_clock(Clock { step: 30, ..Clock::default() });
        r.heard(&trainer(30));
        r.plan(&cache, &cfg);
        r.heard(&decoder(1, 124));
        r.plan(&cache, &cfg);
        assert_eq!(r.next_window, 1, "window 1 waits for weights within 125 steps of its last step");
        // Nor does a trainer that has stood still long make it late while the decoders have
        // not every plan before it (the trainer waits for window 0's).
        r.still = (30, Instant::now() - LATE_WINDOW);
        r.plan(&cache, &cfg);
        assert_eq!((r.next_window, r.late_windows), (1, 0), "the trainer waits for window 0");
        // The trainer waits at step 124 for it and publishes that step's weights: refreshed.
        cache.matrix.set_clock(Clock { step: 124, ..Clock::default() });
        r.heard(&trainer(124));
        r.plan(&cache, &cfg);
        assert_eq!(opened(&r), (2, HashMap::from([(0, 0), (1, 124)])));
        assert!(r.queue.iter().all(|(win, ids)| *win <= 1 && !ids.is_empty()));
        // At most two windows open; once they are done, window 2 waits (no start heard, and the
        // clock's bound is beyond the weights' reach) until the trainer has stood at its step
        // with that step's weights published for LATE_WINDOW: refreshed then, and counted.
        r.queue.clear();
        r.plan(&cache, &cfg);
        assert_eq!(r.next_window, 2);
        r.open_windows.clear();
        r.heard(&trainer(150));
        assert!(ends[2] / 2 - 1 > 150 + 125, "{ends:?}");
        let first = window_first_plan(r.windows.as_ref().unwrap(), 2);
        assert_eq!((ends[1], first), (324, (1, 0)), "window 2 opens epoch 1 (324 anchors, one mining batch, an epoch)");
        let before = (0, 300);
        cache.matrix.set_clock(Clock { step: 150, wanted: before, ..Clock::default() });
        r.still = (150, Instant::now() - LATE_WINDOW);
        r.plan(&cache, &cfg);
        assert_eq!((r.next_window, r.late_windows), (2, 0), "a plan before window 2 is still to come");
        cache.matrix.set_clock(Clock { step: 150, wanted: first, ..Clock::default() });
        r.still = (150, Instant::now() - LATE_WINDOW);
        r.plan(&cache, &cfg);
        assert_eq!((r.next_window, r.late_windows, r.pins.get(&2)), (3, 1, Some(&150)));
    }

    #[test]
    fn age_percentiles_and_the_bound() {
        let tmp = tempfile::tempdir().unwrap();
        let m = SharedCache::create(&tmp.path().join("a.shm"), 200, 2).unwrap();
        for i in 0..100 {
            m.write_row(i, &[1.0, 0.0], i as i64 * 10).unwrap();
        }
        let s = age_stats(&m, Some(495), &mut Vec::new());
        assert_eq!((s.present, s.max, s.p50), (100, 990, 500));
        assert_eq!(s.fresh, 50);
        assert_eq!(s.p99, 980);
    }
}
