//! The trainer side of the batch services: step s comes from decoder s mod J, in order; a
//! batch re-sent after a data-plane restart (an older step) is dropped; the wait for each batch
//! is accounted as start-up (the first) or input stall (the rest). Both trainers (null and
//! torch) read their input through [`StepReader`].

use std::path::PathBuf;
use std::time::{Duration, Instant};

use iceoryx2::prelude::*;
use quarry_proto::{batch_service, BatchHeader, Control, VersionMismatch, NO_STEP, TRAINED_AGE_WINDOW};

use crate::{batches_qos, HeldSample, Ipc, IpcError, SliceReceiver};

/// Why a step could not be read.
#[derive(Debug, thiserror::Error)]
pub enum StepError {
    /// The channel failed.
    #[error(transparent)]
    Ipc(#[from] IpcError),
    /// A decoder speaks another layout.
    #[error(transparent)]
    Version(#[from] VersionMismatch),
    /// The step belongs to another rank.
    #[error("step {step} is trained by rank {} of {ranks}, not by rank {rank}", step % *ranks as u64)]
    NotMine {
        /// Step.
        step: u64,
        /// This reader's rank.
        rank: usize,
        /// Ranks of the run.
        ranks: usize,
    },
    /// No batch arrived in time.
    #[error("no batch for step {step} from decoder {decoder} within {timeout:?}: is the decoder running?")]
    Starved {
        /// Step.
        step: u64,
        /// Decoder expected to deliver it.
        decoder: usize,
        /// Timeout.
        timeout: Duration,
    },
}

/// What both trainers read and how long they wait: their shared command-line flags and settings.
#[derive(Clone, Debug, clap::Args)]
pub struct StepInput {
    /// Store directory (batch ids are checked against it).
    #[arg(long)]
    pub store: PathBuf,
    /// Run id shared by every process of the run.
    #[arg(long)]
    pub run_id: String,
    /// Number of decoders.
    #[arg(long, default_value_t = 1)]
    pub decoders: usize,
    /// Steps of the run (in total, counting those before a resume).
    #[arg(long)]
    pub steps: u64,
    /// Batches queued ahead per decoder.
    #[arg(long, default_value_t = 4)]
    pub prefetch: usize,
    /// Give up when a batch does not arrive within this many seconds.
    #[arg(long, default_value_t = 60)]
    pub timeout_s: u64,
    /// This trainer's rank (data-parallel ranks train steps s with s mod ranks = rank).
    #[arg(long, default_value_t = 0)]
    pub rank: usize,
    /// Data-parallel ranks of the run, all hosts together.
    #[arg(long, default_value_t = 1)]
    pub ranks: usize,
    /// Hosts of the run (each runs its own data plane for its ranks: ranks / nodes each).
    #[arg(long, default_value_t = 1)]
    pub nodes: usize,
}

impl StepInput {
    /// How this run's steps travel from this host's decoders to this rank.
    pub fn routing(&self) -> Routing {
        let nodes = self.nodes.max(1);
        let per_node = (self.ranks.max(1) / nodes).max(1);
        Routing { decoders: self.decoders.max(1), ranks: self.ranks.max(1), nodes, node: self.rank / per_node }
    }
}

/// Which data-parallel rank trains step s (s mod ranks) and which decoder of that rank's host
/// builds it: every step is trained exactly once, and the tuple stream depends on none of the
/// counts. With several hosts (`nodes`, ranks / nodes on each), host h's decoders build only the
/// steps of its ranks: a step's index among them, i = (s div ranks) · per_node + (s mod
/// per_node), picks decoder i mod decoders. Decoder j and rank r share the batch service
/// `batches/<j>/<r>` when some step goes from one to the other, that is when j and r's place on
/// its host agree modulo gcd(decoders, per_node).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Routing {
    /// Decoders on this host.
    pub decoders: usize,
    /// Data-parallel ranks of the run, all hosts together.
    pub ranks: usize,
    /// Hosts of the run.
    pub nodes: usize,
    /// This host.
    pub node: usize,
}

impl Routing {
    /// One host: `decoders` decoders and `ranks` ranks.
    pub fn local(decoders: usize, ranks: usize) -> Self {
        Self { decoders: decoders.max(1), ranks: ranks.max(1), nodes: 1, node: 0 }
    }

    fn per_node(&self) -> usize {
        (self.ranks / self.nodes).max(1)
    }

    /// The rank that trains `step`.
    pub fn rank(&self, step: u64) -> usize {
        (step % self.ranks as u64) as usize
    }

    /// Whether `step` is trained on this host.
    pub fn is_local(&self, step: u64) -> bool {
        self.rank(step) / self.per_node() == self.node
    }

    /// The decoder of this host that builds `step` (a step of this host's ranks).
    pub fn decoder(&self, step: u64) -> usize {
        let per = self.per_node() as u64;
        let index = step / self.ranks as u64 * per + step % per;
        (index % self.decoders as u64) as usize
    }

    /// Whether this host's decoder `j` builds `step`.
    pub fn builds(&self, j: usize, step: u64) -> bool {
        self.is_local(step) && self.decoder(step) == j
    }

    fn gcd(&self) -> usize {
        let (mut a, mut b) = (self.decoders, self.per_node());
        while b != 0 {
            (a, b) = (b, a % b);
        }
        a.max(1)
    }

    /// The ranks (global numbers, all on this host) decoder `decoder` sends steps to.
    pub fn ranks_of(&self, decoder: usize) -> Vec<usize> {
        let per = self.per_node();
        (self.node * per..(self.node + 1) * per).filter(|r| (r % per) % self.gcd() == decoder % self.gcd()).collect()
    }

    /// The decoders (of its host) rank `rank` receives steps from.
    pub fn decoders_of(&self, rank: usize) -> Vec<usize> {
        let g = self.gcd();
        (0..self.decoders).filter(|j| j % g == (rank % self.per_node()) % g).collect()
    }

    /// The first step at or after `from` that `rank` trains.
    pub fn first_of(&self, rank: usize, from: u64) -> u64 {
        let r = self.ranks as u64;
        from + (rank as u64 + r - from % r) % r
    }
}

/// The hard examples of the steps a trainer read, at the step that trained them: per step the
/// age of its oldest hard row (the trained step minus that row's stamp) and the hard slots
/// filled, over the last [`TRAINED_AGE_WINDOW`] steps; and over the whole run, the largest age
/// and the steps trained after the bound their miners promised (a bug if ever non-zero).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct TrainedRows {
    ages: std::collections::VecDeque<i64>,
    hard: std::collections::VecDeque<(u32, u32)>,
    wanted: u64,
    found: u64,
    /// Largest age of any step's oldest hard row, over the run (None: no hard row yet).
    pub max_age: Option<i64>,
    /// Steps trained later than their [`BatchHeader::train_step_bound`].
    pub late: u64,
}

impl TrainedRows {
    /// Records the batch of `step`.
    pub fn record(&mut self, step: u64, h: &BatchHeader) {
        if h.oldest_row_step != NO_STEP {
            let age = step as i64 - h.oldest_row_step.min(i64::MAX as u64) as i64;
            self.ages.push_back(age);
            self.max_age = Some(self.max_age.map_or(age, |m| m.max(age)));
            if self.ages.len() > TRAINED_AGE_WINDOW {
                self.ages.pop_front();
            }
        }
        if h.train_step_bound != NO_STEP && step > h.train_step_bound {
            self.late += 1;
            if self.late == 1 || self.late.is_multiple_of(1000) {
                tracing::warn!(
                    step,
                    bound = h.train_step_bound,
                    late = self.late,
                    "step trained after its miners' bound"
                );
            }
        }
        let slots = (h.hard_wanted, h.hard_found.min(h.hard_wanted));
        self.hard.push_back(slots);
        (self.wanted, self.found) = (self.wanted + slots.0 as u64, self.found + slots.1 as u64);
        if self.hard.len() > TRAINED_AGE_WINDOW {
            let (w, f) = self.hard.pop_front().expect("non-empty");
            (self.wanted, self.found) = (self.wanted - w as u64, self.found - f as u64);
        }
    }

    /// Median, 99th percentile and largest age over the window (None: no hard row in it).
    pub fn percentiles(&self) -> Option<(i64, i64, i64)> {
        if self.ages.is_empty() {
            return None;
        }
        let mut a: Vec<i64> = self.ages.iter().copied().collect();
        a.sort_unstable();
        let at = |q: f64| a[((a.len() - 1) as f64 * q).round() as usize];
        Some((at(0.5), at(0.99), at(1.0)))
    }

    /// Share of the window's hard slots that fell back to random examples.
    pub fn fallback(&self) -> f32 {
        if self.wanted > 0 {
            1.0 - self.found as f32 / self.wanted as f32
        } else {
            0.0
        }
    }

    /// Writes the trainer's heartbeat figures of these rows: [3] largest, [6] median, [7] 99th
    /// percentile age over the window (−1: none), [5] the fallback share.
    pub fn fill(&self, c: &mut Control) {
        let (p50, p99, max) = self.percentiles().unwrap_or((-1, -1, -1));
        c.figures[3] = max as f32;
        c.figures[5] = self.fallback();
        c.figures[6] = p50 as f32;
        c.figures[7] = p99 as f32;
    }
}

/// A decoded batch still in shared memory: its header (copied out and checked) and its pixels,
/// borrowed until this is dropped.
pub struct HeldBatch {
    header: BatchHeader,
    sample: HeldSample<BatchHeader>,
}

impl HeldBatch {
    /// The batch's header, as checked against its payload.
    pub fn header(&self) -> &BatchHeader {
        &self.header
    }

    /// The pixels, `n_images` × height × width × 3 u8 (HWC RGB), in shared memory.
    pub fn pixels(&self) -> &[u8] {
        self.sample.payload()
    }
}

/// How long a rank waits on one decoder before it clears its other decoders' queues of the
/// steps it already has ([`StepReader::drain_others`]).
const DRAIN_PERIOD: Duration = Duration::from_millis(25);

/// Reads the run's batches in step order (one rank's steps: s mod ranks = rank).
pub struct StepReader {
    /// Per decoder j: the service `batches/<j>/<rank>` (None where no step of this rank comes
    /// from j).
    rxs: Vec<Option<SliceReceiver<BatchHeader>>>,
    routing: Routing,
    rank: usize,
    timeout: Duration,
    first_at: Option<Instant>,
    /// Seconds waiting for the first batch (processes starting, indexes building).
    pub startup_s: f64,
    /// Seconds waiting for later batches.
    pub stall_s: f64,
    /// Re-sent batches dropped.
    pub duplicates: u64,
    /// Malformed batches refused ([`BatchHeader::check`]); the wait for the step goes on.
    pub rejected: u64,
    /// Steps found missing (a later one came first: lost in transit), each asked for again.
    pub gaps: u64,
    /// The hard rows of the steps read, at the step that trains them.
    pub trained: TrainedRows,
    /// The step asked for again, until it comes.
    resyncing: Option<u64>,
    /// Per decoder: a batch of a later step taken off its queue while waiting on another
    /// decoder (see [`StepReader::drain_others`]), read first when its decoder's turn comes.
    pending: Vec<Option<HeldSample<BatchHeader>>>,
    /// Images in the store (ids at or above it are refused).
    n_store: u64,
}

impl StepReader {
    /// Opens the batch services from the run's decoders to this rank; batches naming images at
    /// or above `n_store` are refused.
    pub fn open(node: &Node<Ipc>, input: &StepInput, n_store: u64) -> Result<Self, IpcError> {
        let routing = input.routing();
        if input.rank >= routing.ranks {
            return Err(IpcError {
                op: "open",
                service: batch_service(&input.run_id, 0, input.rank),
                detail: format!("rank {} of {} ranks", input.rank, routing.ranks),
            });
        }
        let mine = routing.decoders_of(input.rank);
        let rxs = (0..routing.decoders)
            .map(|j| {
                mine.contains(&j)
                    .then(|| {
                        SliceReceiver::open_slice(
                            node,
                            &batch_service(&input.run_id, j, input.rank),
                            batches_qos(input.prefetch),
                        )
                    })
                    .transpose()
            })
            .collect::<Result<_, _>>()?;
        let timeout = Duration::from_secs(input.timeout_s);
        Ok(Self {
            rxs,
            routing,
            rank: input.rank,
            timeout,
            first_at: None,
            startup_s: 0.0,
            stall_s: 0.0,
            duplicates: 0,
            rejected: 0,
            gaps: 0,
            trained: TrainedRows::default(),
            resyncing: None,
            pending: (0..routing.decoders).map(|_| None).collect(),
            n_store,
        })
    }

    /// Hands the batch of `step` (header, pixels, in shared memory) to `use_it` and returns
    /// what it returns, as [`StepReader::next_held`] finds it.
    pub fn next<R>(&mut self, step: u64, use_it: impl FnOnce(&BatchHeader, &[u8]) -> R) -> Result<R, StepError> {
        let b = self.next_held(step)?;
        Ok(use_it(b.header(), b.pixels()))
    }

    /// The batch of `step`, left in shared memory until the result is dropped. Batches of older
    /// steps are dropped (re-sent after a restart). A newer step means this one was lost in
    /// transit: it is dropped, the launcher is asked once to restart the data plane at this step
    /// ([`crate::request_resync`]), and the wait goes on until the step comes. A
    /// malformed batch (its header copied out of shared memory and checked against its payload
    /// first) is refused and counted, and the wait for the step goes on: only batches that
    /// passed [`BatchHeader::check`] are returned.
    pub fn next_held(&mut self, step: u64) -> Result<HeldBatch, StepError> {
        let j = self.routing.decoder(step);
        if self.routing.rank(step) != self.rank {
            return Err(StepError::NotMine { step, rank: self.rank, ranks: self.routing.ranks });
        }
        let wait = Instant::now();
        let deadline = wait + self.timeout;
        loop {
            let sample = match self.pending[j].take() {
                Some(s) => s,
                None => {
                    let rx = self.rxs[j].as_ref().expect("every decoder of this rank's steps is open");
                    let left = deadline.saturating_duration_since(Instant::now());
                    match rx.recv_held(left.min(DRAIN_PERIOD))? {
                        Some(s) => s,
                        None if Instant::now() >= deadline => {
                            return Err(StepError::Starved { step, decoder: j, timeout: self.timeout });
                        }
                        None => {
                            self.drain_others(j, step);
                            continue;
                        }
                    }
                }
            };
            // Stall is the wait for the batch, not the time spent using it.
            let arrived = Instant::now();
            let header = *sample.user_header();
            // Another layout is refused by header.check (counted), and the wait goes on.
            if let Err(e) = header.check(sample.payload().len(), self.n_store) {
                self.rejected += 1;
                if self.rejected == 1 || self.rejected.is_multiple_of(1000) {
                    tracing::warn!(step, decoder = j, rejected = self.rejected, "malformed batch refused: {e}");
                }
                continue;
            }
            if header.step < step {
                self.duplicates += 1;
                continue;
            }
            if header.step > step {
                if self.resyncing != Some(step) {
                    self.resyncing = Some(step);
                    self.gaps += 1;
                    tracing::warn!(
                        step,
                        received = header.step,
                        decoder = j,
                        "step {step} never came (a later one did: lost in transit); asking for a restart of the data plane"
                    );
                    crate::request_resync(step);
                }
                continue;
            }
            self.resyncing = None;
            let waited = arrived.duration_since(wait).as_secs_f64();
            match self.first_at {
                None => {
                    self.startup_s += waited;
                    self.first_at = Some(Instant::now());
                }
                Some(_) => self.stall_s += waited,
            }
            self.trained.record(step, &header);
            return Ok(HeldBatch { header, sample });
        }
    }

    /// Whether a batch from the decoder of `step` is here within `wait` (kept for
    /// [`StepReader::next_held`], which checks it): a trainer can use a wait for its input,
    /// say to publish the weights a refresher waits for, instead of only sitting in it. The
    /// wait counts as input stall.
    pub fn arrived(&mut self, step: u64, wait: Duration) -> Result<bool, StepError> {
        let j = self.routing.decoder(step);
        let Some(rx) = self.rxs[j].as_ref().filter(|_| self.pending[j].is_none()) else {
            // Here already, or not this rank's step (next_held says so).
            return Ok(true);
        };
        let t = Instant::now();
        let got = rx.recv_held(wait)?;
        let waited = t.elapsed().as_secs_f64();
        match self.first_at {
            None => self.startup_s += waited,
            Some(_) => self.stall_s += waited,
        }
        self.pending[j] = got;
        Ok(self.pending[j].is_some())
    }

    /// While this rank waits on decoder `j` for `step`, drops the batches of steps it already
    /// has (below `step`) from its other decoders' queues and keeps the first later one aside.
    /// After a data-plane restart at the slowest rank's position, every decoder re-sends the
    /// steps since then: left queued, a rank's duplicates fill its queue of a decoder it is
    /// not reading, that decoder blocks before the step another rank waits for, and with two
    /// ranks the wait can close into a cycle (rank 0 on decoder 0, held by rank 1's full
    /// queue; rank 1 on decoder 1, held by rank 0's).
    fn drain_others(&mut self, j: usize, step: u64) {
        for e in (0..self.rxs.len()).filter(|&e| e != j) {
            let Some(rx) = self.rxs[e].as_ref() else { continue };
            while self.pending[e].is_none() {
                // An error here (say, a consumer holding every batch it may) is left for the
                // read of this decoder's own step to report.
                let Ok(Some(s)) = rx.recv_held(Duration::ZERO) else { break };
                let header = *s.user_header();
                if let Err(why) = header.check(s.payload().len(), self.n_store) {
                    self.rejected += 1;
                    if self.rejected == 1 || self.rejected.is_multiple_of(1000) {
                        tracing::warn!(step, decoder = e, rejected = self.rejected, "malformed batch refused: {why}");
                    }
                } else if header.step < step {
                    self.duplicates += 1;
                } else {
                    self.pending[e] = Some(s);
                }
            }
        }
    }

    /// Seconds since the first batch arrived.
    pub fn elapsed_s(&self) -> f64 {
        self.first_at.map_or(0.0, |t| t.elapsed().as_secs_f64())
    }

    /// Fraction of the time since the first batch spent waiting for input.
    pub fn stall_fraction(&self) -> f64 {
        self.stall_s / self.elapsed_s().max(1e-9)
    }
}

#[cfg(test)]
mod tests {
    use super::{Routing, TrainedRows};
    use quarry_proto::{BatchHeader, NO_STEP};

    #[test]
    fn trained_row_ages_are_taken_at_the_trained_step_over_a_window() {
        let mut t = TrainedRows::default();
        assert_eq!((t.percentiles(), t.fallback()), (None, 0.0));
        for s in 0..300u64 {
            let h = BatchHeader {
                oldest_row_step: if s % 10 == 0 { NO_STEP } else { s.saturating_sub(s % 7) },
                train_step_bound: if s == 250 { 249 } else { s + 5 },
                hard_wanted: 12,
                hard_found: if s < 100 { 0 } else { 6 },
                ..Default::default()
            };
            t.record(s, &h);
        }
        let (p50, p99, max) = t.percentiles().unwrap();
        assert_eq!((max, t.max_age), (6, Some(6)));
        assert!(p50 <= p99 && p99 <= max && p50 >= 2, "{p50} {p99} {max}");
        assert_eq!(t.late, 1, "step 250 came after its bound of 249");
        // The last 200 steps: 100..300, each with half its hard slots filled.
        assert!((t.fallback() - 0.5).abs() < 1e-6, "{}", t.fallback());
        let mut c = quarry_proto::Control::default();
        t.fill(&mut c);
        assert_eq!((c.figures[3], c.figures[7]), (6.0, p99 as f32));
    }

    #[test]
    fn every_step_goes_from_one_open_decoder_of_its_host_to_one_rank() {
        for decoders in 1..=5 {
            for per_node in 1..=4 {
                for nodes in 1..=3 {
                    let ranks = per_node * nodes;
                    let mut trained = vec![0u32; 240];
                    for node in 0..nodes {
                        let r = Routing { decoders, ranks, nodes, node };
                        for rank in node * per_node..(node + 1) * per_node {
                            let mut s = r.first_of(rank, 0);
                            while s < 240 {
                                assert_eq!(r.rank(s), rank);
                                assert!(r.is_local(s), "{r:?} step {s}");
                                let j = r.decoder(s);
                                assert!(r.builds(j, s) && (0..decoders).filter(|&k| r.builds(k, s)).count() == 1);
                                assert!(
                                    r.decoders_of(rank).contains(&j) && r.ranks_of(j).contains(&rank),
                                    "{r:?} step {s}"
                                );
                                trained[s as usize] += 1;
                                s += ranks as u64;
                            }
                        }
                        // Every open pair carries some step: no service waits for a peer that never comes.
                        for j in 0..decoders {
                            for rank in r.ranks_of(j) {
                                assert!((0..240).any(|s| r.builds(j, s) && r.rank(s) == rank), "{r:?} {j} {rank}");
                            }
                        }
                        // Each decoder's share of this host's steps is even.
                        let mine: Vec<usize> =
                            (0..decoders).map(|j| (0..240).filter(|&s| r.builds(j, s)).count()).collect();
                        assert!(mine.iter().max().unwrap() - mine.iter().min().unwrap() <= 1, "{r:?}: {mine:?}");
                    }
                    assert!(trained.iter().all(|&n| n == 1), "{decoders} decoders, {ranks} ranks on {nodes} hosts");
                }
            }
        }
        let one = Routing::local(3, 2);
        assert_eq!((0..6).map(|s| one.decoder(s)).collect::<Vec<_>>(), [0, 1, 2, 0, 1, 2], "s mod J on one host");
    }
}
