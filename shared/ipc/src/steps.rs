//! The trainer side of the batch services: step s comes from decoder s mod J, in order; a
//! batch re-sent after a data-plane restart (an older step) is dropped; the wait for each batch
//! is accounted as start-up (the first) or input stall (the rest). Both trainers (null and
//! torch) read their input through [`StepReader`].

use std::path::PathBuf;
use std::time::{Duration, Instant};

use iceoryx2::prelude::*;
use quarry_proto::{batch_service, check_version, BatchHeader, VersionMismatch};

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
    /// Data-parallel ranks of the run.
    #[arg(long, default_value_t = 1)]
    pub ranks: usize,
}

impl StepInput {
    /// How this run's steps travel from decoders to ranks.
    pub fn routing(&self) -> Routing {
        Routing { decoders: self.decoders.max(1), ranks: self.ranks.max(1) }
    }
}

/// Which decoder builds step s (s mod decoders) and which data-parallel rank trains it
/// (s mod ranks): every step is trained exactly once, and the tuple stream does not depend on
/// either count. Decoder j and rank r share the batch service `batches/<j>/<r>` when some step
/// goes from one to the other, that is when j and r agree modulo gcd(decoders, ranks).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Routing {
    /// Decoders of the run.
    pub decoders: usize,
    /// Data-parallel ranks of the run.
    pub ranks: usize,
}

impl Routing {
    /// The decoder that builds `step`.
    pub fn decoder(&self, step: u64) -> usize {
        (step % self.decoders as u64) as usize
    }

    /// The rank that trains `step`.
    pub fn rank(&self, step: u64) -> usize {
        (step % self.ranks as u64) as usize
    }

    fn gcd(&self) -> usize {
        let (mut a, mut b) = (self.decoders, self.ranks);
        while b != 0 {
            (a, b) = (b, a % b);
        }
        a.max(1)
    }

    /// The ranks decoder `decoder` sends steps to.
    pub fn ranks_of(&self, decoder: usize) -> Vec<usize> {
        (0..self.ranks).filter(|r| r % self.gcd() == decoder % self.gcd()).collect()
    }

    /// The decoders rank `rank` receives steps from.
    pub fn decoders_of(&self, rank: usize) -> Vec<usize> {
        (0..self.decoders).filter(|j| j % self.gcd() == rank % self.gcd()).collect()
    }

    /// The first step at or after `from` that `rank` trains.
    pub fn first_of(&self, rank: usize, from: u64) -> u64 {
        let r = self.ranks as u64;
        from + (rank as u64 + r - from % r) % r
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
    /// steps are dropped; a newer step is returned too (the caller decides it is an error). A
    /// malformed batch (its header copied out of shared memory and checked against its payload
    /// first) is refused and counted, and the wait for the step goes on: only batches that
    /// passed [`BatchHeader::check`] are returned.
    pub fn next_held(&mut self, step: u64) -> Result<HeldBatch, StepError> {
        let j = self.routing.decoder(step);
        if self.routing.rank(step) != self.rank {
            return Err(StepError::NotMine { step, rank: self.rank, ranks: self.routing.ranks });
        }
        let rx = self.rxs[j].as_ref().expect("every decoder of this rank's steps is open");
        let wait = Instant::now();
        let deadline = wait + self.timeout;
        loop {
            let left = deadline.saturating_duration_since(Instant::now());
            let Some(sample) = rx.recv_held(left)? else {
                return Err(StepError::Starved { step, decoder: j, timeout: self.timeout });
            };
            // Stall is the wait for the batch, not the time spent using it.
            let arrived = Instant::now();
            let header = *sample.user_header();
            check_version(&format!("decoder {j}"), header.layout_version)?;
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
            let waited = arrived.duration_since(wait).as_secs_f64();
            match self.first_at {
                None => {
                    self.startup_s += waited;
                    self.first_at = Some(Instant::now());
                }
                Some(_) => self.stall_s += waited,
            }
            return Ok(HeldBatch { header, sample });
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
    use super::Routing;

    #[test]
    fn every_step_goes_from_one_open_decoder_to_one_rank() {
        for decoders in 1..=6 {
            for ranks in 1..=6 {
                let r = Routing { decoders, ranks };
                let mut trained = vec![0u32; 600];
                for rank in 0..ranks {
                    let mut s = r.first_of(rank, 0);
                    while s < 600 {
                        assert_eq!(r.rank(s), rank);
                        let j = r.decoder(s);
                        assert!(r.decoders_of(rank).contains(&j) && r.ranks_of(j).contains(&rank), "{r:?} step {s}");
                        trained[s as usize] += 1;
                        s += ranks as u64;
                    }
                }
                assert!(trained.iter().all(|&n| n == 1), "{r:?}: every step exactly once");
                for from in 0..20 {
                    let f = r.first_of(2 % ranks, from);
                    assert!(f >= from && f < from + ranks as u64 && r.rank(f) == 2 % ranks);
                }
                // Every open pair carries some step: no service waits for a peer that never comes.
                for j in 0..decoders {
                    for rank in r.ranks_of(j) {
                        assert!((0..(decoders * ranks) as u64).any(|s| r.decoder(s) == j && r.rank(s) == rank));
                    }
                }
            }
        }
    }
}
