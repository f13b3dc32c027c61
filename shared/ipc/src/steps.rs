//! The trainer side of the batch services: step s comes from decoder s mod J, in order; a
//! batch re-sent after a data-plane restart (an older step) is dropped; the wait for each batch
//! is accounted as start-up (the first) or input stall (the rest). Both trainers (null and
//! torch) read their input through [`StepReader`].

use std::path::PathBuf;
use std::time::{Duration, Instant};

use iceoryx2::prelude::*;
use quarry_proto::{batch_service, check_version, BatchHeader, VersionMismatch};

use crate::{batches_qos, Ipc, IpcError, SliceReceiver};

/// Why a step could not be read.
#[derive(Debug, thiserror::Error)]
pub enum StepError {
    /// The channel failed.
    #[error(transparent)]
    Ipc(#[from] IpcError),
    /// A decoder speaks another layout.
    #[error(transparent)]
    Version(#[from] VersionMismatch),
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
}

/// Reads the run's batches in step order.
pub struct StepReader {
    rxs: Vec<SliceReceiver<BatchHeader>>,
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
    /// Opens the batch services of the run's decoders; batches naming images at or above
    /// `n_store` are refused.
    pub fn open(node: &Node<Ipc>, input: &StepInput, n_store: u64) -> Result<Self, IpcError> {
        let rxs = (0..input.decoders.max(1))
            .map(|j| SliceReceiver::open_slice(node, &batch_service(&input.run_id, j), batches_qos(input.prefetch)))
            .collect::<Result<_, _>>()?;
        let timeout = Duration::from_secs(input.timeout_s);
        Ok(Self { rxs, timeout, first_at: None, startup_s: 0.0, stall_s: 0.0, duplicates: 0, rejected: 0, n_store })
    }

    /// Hands the batch of `step` (header, pixels, in shared memory) to `use_it` and returns
    /// what it returns. Batches of older steps are dropped; a newer step is handed over too
    /// (`use_it` decides it is an error). A malformed batch (its header copied out of shared
    /// memory and checked against its payload first) is refused and counted, and the wait for
    /// the step goes on: `use_it` only ever sees batches that passed [`BatchHeader::check`].
    pub fn next<R>(&mut self, step: u64, mut use_it: impl FnMut(&BatchHeader, &[u8]) -> R) -> Result<R, StepError> {
        let j = (step % self.rxs.len() as u64) as usize;
        let wait = Instant::now();
        let deadline = wait + self.timeout;
        loop {
            let left = deadline.saturating_duration_since(Instant::now());
            let mut arrived = None;
            let n_store = self.n_store;
            let got = self.rxs[j].recv_with(left, |h, px| {
                // Stall is the wait for the batch, not the time spent using it.
                arrived = Some(Instant::now());
                let h = *h;
                check_version(&format!("decoder {j}"), h.layout_version)?;
                if let Err(e) = h.check(px.len(), n_store) {
                    return Ok::<_, StepError>(Err(e));
                }
                Ok(Ok((h.step >= step).then(|| use_it(&h, px))))
            })?;
            match got {
                None => return Err(StepError::Starved { step, decoder: j, timeout: self.timeout }),
                Some(r) => {
                    let r = match r? {
                        Ok(r) => r,
                        Err(e) => {
                            self.rejected += 1;
                            if self.rejected == 1 || self.rejected.is_multiple_of(1000) {
                                tracing::warn!(
                                    step,
                                    decoder = j,
                                    rejected = self.rejected,
                                    "malformed batch refused: {e}"
                                );
                            }
                            continue;
                        }
                    };
                    let Some(r) = r else {
                        self.duplicates += 1;
                        continue;
                    };
                    let waited = arrived.unwrap_or_else(Instant::now).duration_since(wait).as_secs_f64();
                    match self.first_at {
                        None => {
                            self.startup_s += waited;
                            self.first_at = Some(Instant::now());
                        }
                        Some(_) => self.stall_s += waited,
                    }
                    return Ok(r);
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
