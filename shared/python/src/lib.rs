//! `quarry._native`: the Rust half of the Python client. A rank of a python trainer attaches to
//! its run, reads its training steps in order from the decoders' shared-memory batches (the
//! same [`StepReader`] as the tch trainer, so there is one implementation of the wire
//! protocol), hands the pixels to Python without a copy (the buffer protocol over the
//! shared-memory sample), publishes embeddings to the feature cache and reports progress to the
//! launcher by heartbeat. The Python package `quarry` (beside this crate) wraps it in the API
//! PyTorch users expect.
//!
//! # Layout
//! - [`Client`]: attach from the launcher's environment, `next_step`, `publish`, `report`,
//!   `state_dict` / `load_state_dict` (the data position, for exact resume).
//! - [`Step`]: one training step, its pixels borrowed from shared memory until it is released.

use std::cell::Cell;
use std::collections::HashMap;
use std::ffi::{c_int, c_void};
use std::path::PathBuf;
use std::rc::Rc;

use pyo3::exceptions::{PyBufferError, PyRuntimeError, PyValueError};
use pyo3::ffi;
use pyo3::prelude::*;
use pyo3::types::{PyBytes, PyDict};

use quarry_ipc::{features_qos, Heartbeat, HeldBatch, Routing, SliceSender, StepInput, StepReader};
use quarry_proto::{
    control, features_service, process, role, FeatureUpdateHeader, MAX_UPDATE_ROWS, NO_REQUEST, NO_WINDOW,
};
use quarry_store::Store;

/// The error a Python caller sees for a failure of the run (channel, store, starvation).
fn run_error(e: impl std::fmt::Display) -> PyErr {
    PyRuntimeError::new_err(e.to_string())
}

/// Moves a value into [`Python::detach`]'s closure, which runs on this same thread while the
/// interpreter lock is released (iceoryx2's ports are single-threaded, hence not `Send`).
struct SameThread<T>(T);

// SAFETY: `detach` runs its closure synchronously on the calling thread; the wrapped value never
// reaches another thread.
unsafe impl<T> Send for SameThread<T> {}

/// One rank's connection to its run.
#[pyclass(unsendable, module = "quarry._native")]
pub struct Client {
    store: Store,
    reader: StepReader,
    routing: Routing,
    rank: usize,
    steps: u64,
    /// The next step this rank will read.
    next: u64,
    /// The last step this rank finished (reported, or left for the next one), with its mining
    /// batch and that batch's first step: the position the launcher and checkpoints resume at.
    done: Option<(u64, u64, u64)>,
    /// Where the launcher started the data plane: (mining batch, its first step, next step).
    start: (u64, u64, u64),
    /// Batch and first step of each step read and not finished yet.
    open: HashMap<u64, (u64, u64)>,
    features: SliceSender<FeatureUpdateHeader>,
    cache_dim: usize,
    seed: u64,
    beat: Heartbeat,
    loss: f32,
    images: u64,
    /// Images its decoders zero-filled (corrupt records): published as failed, never as rows.
    corrupt: std::collections::HashSet<u64>,
    // Declared last: the node outlives every port above.
    _node: quarry_ipc::IpcNode,
}

fn var(env: &HashMap<String, String>, key: &str) -> PyResult<String> {
    env.get(key).cloned().ok_or_else(|| {
        PyValueError::new_err(format!(
            "{key} is not set: quarry.attach() reads the environment a `quarry launch` of a [trainer] kind = \"python\" sets for each rank"
        ))
    })
}

fn number<T: std::str::FromStr>(env: &HashMap<String, String>, key: &str) -> PyResult<T> {
    let v = var(env, key)?;
    v.trim().parse().map_err(|_| PyValueError::new_err(format!("{key} = {v:?}: not a number")))
}

#[pymethods]
impl Client {
    /// Attaches to the run the environment `env` names (`QUARRY_*`, `RANK`, `WORLD_SIZE`): opens
    /// the store read-only, this rank's batch services, the feature service and the heartbeat.
    #[new]
    fn new(env: HashMap<String, String>) -> PyResult<Self> {
        quarry_ipc::quiet_logs();
        // The package and the launcher's binary must speak one message layout: a package built
        // from another checkout would misread every batch.
        if let Some(theirs) = env.get("QUARRY_LAYOUT_VERSION") {
            if theirs.parse::<u32>().ok() != Some(quarry_proto::LAYOUT_VERSION) {
                return Err(PyRuntimeError::new_err(format!(
                    "this quarry Python package (version {}) speaks message layout {}, the run's quarry binary \
                     layout {theirs}: install the package from the same checkout as the binary (`pip install \
                     ./shared/python`, or `bash .ci/setup` for the project's venv)",
                    env!("CARGO_PKG_VERSION"),
                    quarry_proto::LAYOUT_VERSION
                )));
            }
        }
        let rank: usize = number(&env, "RANK")?;
        let ranks: usize = number(&env, "WORLD_SIZE")?;
        let input = StepInput {
            store: PathBuf::from(var(&env, "QUARRY_STORE")?),
            run_id: var(&env, "QUARRY_RUN_ID")?,
            decoders: number(&env, "QUARRY_DECODERS")?,
            steps: number(&env, "QUARRY_STEPS")?,
            prefetch: number(&env, "QUARRY_PREFETCH")?,
            timeout_s: number(&env, "QUARRY_TIMEOUT_S")?,
            rank,
            ranks,
            // One host unless the launcher says more.
            nodes: env.get("QUARRY_NODES").map_or(Ok(1), |_| number(&env, "QUARRY_NODES"))?,
        };
        let start = {
            let v = var(&env, "QUARRY_START")?;
            let parts: Vec<u64> = v.split(',').filter_map(|p| p.trim().parse().ok()).collect();
            match parts[..] {
                [b, f, n] => (b, f, n),
                _ => {
                    return Err(PyValueError::new_err(format!(
                        "QUARRY_START = {v:?}: expected batch,first_step,next_step"
                    )))
                }
            }
        };
        let cache_dim: usize = number(&env, "QUARRY_CACHE_DIM")?;
        let seed: u64 = number(&env, "QUARRY_SEED")?;
        // SAFETY: quarry never modifies a committed store in place.
        let store = unsafe { Store::open(&input.store) }.map_err(run_error)?;
        let node = quarry_ipc::node(&format!("python-rank-{rank}")).map_err(run_error)?;
        let reader = StepReader::open(&node, &input, store.len() as u64).map_err(run_error)?;
        let features = SliceSender::open_slice(
            &node,
            &features_service(&input.run_id),
            features_qos(),
            MAX_UPDATE_ROWS * cache_dim * 2,
        )
        .map_err(run_error)?;
        // The rank's training step runs in Python, where nothing beats: the pulse does, so the
        // launcher tells a busy rank from a stopped one.
        let beat = Heartbeat::open_pulsed(&node, &input.run_id, process::TRAINER, rank).map_err(run_error)?;
        let routing = input.routing();
        Ok(Self {
            store,
            reader,
            routing,
            rank,
            steps: input.steps,
            next: routing.first_of(rank, start.2),
            done: None,
            start,
            open: HashMap::new(),
            features,
            cache_dim,
            seed,
            beat,
            // 0 reads as "no loss reported" in the progress line, as for the null trainer.
            loss: 0.0,
            images: 0,
            corrupt: Default::default(),
            _node: node,
        })
    }

    /// This rank.
    #[getter]
    fn rank(&self) -> usize {
        self.rank
    }

    /// Ranks of the run.
    #[getter]
    fn world_size(&self) -> usize {
        self.routing.ranks
    }

    /// Steps of the run (all ranks together, counting those before a resume).
    #[getter]
    fn steps(&self) -> u64 {
        self.steps
    }

    /// The step this rank read last (its weights stamp the rows it publishes), or before any,
    /// the step the run starts at.
    #[getter]
    fn current_step(&self) -> u64 {
        self.clock().0
    }

    /// The step this rank reads next.
    #[getter]
    fn next_step_number(&self) -> u64 {
        self.next
    }

    /// The feature cache's dimension (embeddings are projected to it before they are sent).
    #[getter]
    fn cache_dim(&self) -> usize {
        self.cache_dim
    }

    /// Images in the store.
    #[getter]
    fn store_len(&self) -> usize {
        self.store.len()
    }

    /// Input stall: the fraction of the time since the first batch spent waiting for one.
    #[getter]
    fn stall_fraction(&self) -> f64 {
        self.reader.stall_fraction()
    }

    /// Seconds spent waiting for the first batch (processes starting, indexes building).
    #[getter]
    fn startup_s(&self) -> f64 {
        self.reader.startup_s
    }

    /// Re-sent batches dropped and malformed batches refused.
    #[getter]
    fn dropped(&self) -> (u64, u64) {
        (self.reader.duplicates, self.reader.rejected)
    }

    /// The next step of this rank, waiting for its batch (the interpreter lock is released
    /// meanwhile); None when the run has no more steps for this rank. Reading a step finishes
    /// the previous one (for the launcher's position) if it was not reported.
    fn next_step(&mut self, py: Python<'_>) -> PyResult<Option<Step>> {
        if let Some(prev) = self.next.checked_sub(self.routing.ranks as u64) {
            self.finish(prev);
        }
        if self.next >= self.steps {
            self.send_beat(true);
            return Ok(None);
        }
        let step = self.next;
        let reader = SameThread(&mut self.reader);
        let got = py.detach(move || {
            let reader = reader;
            SameThread(reader.0.next_held(step))
        });
        let batch = match got.0 {
            Ok(b) => b,
            Err(e) => {
                // A signal (Ctrl-C) interrupts the wait: raise Python's exception, not ours.
                py.check_signals()?;
                return Err(run_error(e));
            }
        };
        let h = *batch.header();
        if h.step != step {
            return Err(run_error(format!("step {step}: received step {} in its place: steps were skipped", h.step)));
        }
        let n = h.n_images as usize;
        let entries: Vec<((f64, f64, f64), u8)> = h.ids[..n]
            .iter()
            .map(|&id| self.store.entry(id).map(|e| ((e.easting, e.northing, e.yaw), e.condition)))
            .collect::<Result<_, _>>()
            .map_err(run_error)?;
        self.open.insert(step, (h.batch, h.batch_first_step));
        self.images += n as u64;
        for (&id, _) in h.ids[..n].iter().zip(&h.roles[..n]).filter(|(_, &r)| r & role::MISSING != 0) {
            self.corrupt.insert(id);
        }
        self.next = step + self.routing.ranks as u64;
        self.send_beat(false);
        Ok(Some(Step {
            step,
            epoch: h.epoch,
            batch: h.batch,
            batch_first_step: h.batch_first_step,
            n_tuples: h.n_tuples as usize,
            images_per_tuple: h.images_per_tuple as usize,
            height: h.height as usize,
            width: h.width as usize,
            ids: h.ids[..n].to_vec(),
            roles: h.roles[..n].iter().map(|r| r & !role::MISSING).collect(),
            missing: h.roles[..n].iter().map(|r| r & role::MISSING != 0).collect(),
            dist_m: h.dist_m[..n].to_vec(),
            positions: entries.iter().map(|e| e.0).collect(),
            conditions: entries.iter().map(|e| e.1).collect(),
            held: Some(batch),
            leases: Rc::new(Cell::new(0)),
        }))
    }

    /// The run's random orthogonal projection from `dim`-d descriptors to the cache's d, as
    /// row-major f32 bytes (`dim` × `cache_dim`): the same matrix the tch trainer uses.
    fn projection<'py>(&self, py: Python<'py>, dim: usize) -> PyResult<Bound<'py, PyBytes>> {
        let p = quarry_features::projection::Projection::random(dim, self.cache_dim, self.seed ^ 0x5EED)
            .map_err(|e| PyValueError::new_err(format!("{e}: the cache holds {}-d rows", self.cache_dim)))?;
        let bytes: Vec<u8> = p.matrix().iter().flat_map(|v| v.to_le_bytes()).collect();
        Ok(PyBytes::new(py, &bytes))
    }

    /// Publishes embeddings (`rows`: little-endian f32 bytes, len(ids) × cache_dim, already
    /// projected and L2-normalised) of `ids`, computed with the weights of `step` (default: the
    /// step this rank read last), to the feature cache. The stamp is the run's clock: a step
    /// this round of ranks has not reached yet is refused, since a row stamped in the future
    /// would pass for fresher than it is.
    #[pyo3(signature = (ids, rows, step = None))]
    fn publish_rows(&self, py: Python<'_>, ids: Vec<u64>, rows: &[u8], step: Option<u64>) -> PyResult<u64> {
        let ranks = self.routing.ranks as u64;
        let (current, newest) = self.clock();
        let step = step.unwrap_or(current);
        if step > newest {
            return Err(PyValueError::new_err(format!(
                "step {step}: rows are stamped with the step whose weights computed them, and this run is at step {current} (rank {} of {ranks}): pass step.number, or leave the step out",
                self.rank
            )));
        }
        let d = self.cache_dim;
        if rows.len() != ids.len() * d * 4 {
            return Err(PyValueError::new_err(format!(
                "{} bytes of embeddings for {} ids of dimension {d} (f32: {} bytes expected)",
                rows.len(),
                ids.len(),
                ids.len() * d * 4
            )));
        }
        if let Some(&bad) = ids.iter().find(|&&id| id as usize >= self.store.len()) {
            return Err(PyValueError::new_err(format!(
                "image id {bad} is not in the store ({} images)",
                self.store.len()
            )));
        }
        let values: Vec<f32> = rows.chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect();
        if values.iter().any(|v| !v.is_finite()) {
            return Err(PyValueError::new_err(format!("step {step}: embeddings hold NaN or infinity; not sent")));
        }
        // A zero-filled image's embedding is no row of it: sent as failed (its row absent).
        let (mut kept, mut kept_values, mut failed) = (Vec::new(), Vec::new(), Vec::new());
        for (k, &id) in ids.iter().enumerate() {
            if self.corrupt.contains(&id) {
                failed.push(id);
            } else {
                kept.push(id);
                kept_values.extend_from_slice(&values[k * d..(k + 1) * d]);
            }
        }
        let tx = SameThread(&self.features);
        let sent = py.detach(move || {
            let tx = tx;
            SameThread(quarry_ipc::publish_rows(tx.0, step, &kept, d, &kept_values, &failed, NO_REQUEST, NO_WINDOW))
        });
        sent.0.map_err(run_error)
    }

    /// Reports `step` finished with `loss`: it feeds the launcher's progress line and metrics
    /// (and becomes the position a restarted data plane resumes at).
    #[pyo3(signature = (step, loss = None))]
    fn report(&mut self, step: u64, loss: Option<f64>) -> PyResult<()> {
        if self.routing.rank(step) != self.rank {
            return Err(PyValueError::new_err(format!(
                "step {step} belongs to rank {} of {}, not to rank {}",
                self.routing.rank(step),
                self.routing.ranks,
                self.rank
            )));
        }
        if let Some(l) = loss {
            self.loss = l as f32;
        }
        self.finish(step);
        self.send_beat(false);
        Ok(())
    }

    /// The data position, for a checkpoint: every step before `step` is trained once the ranks
    /// are in lockstep (as DDP keeps them); `batch` and `batch_first_step` say where the data
    /// plane restarts. The launcher reads the same keys from a checkpoint's `state.json`.
    fn state_dict<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let (batch, first, step) = match self.done {
            Some((s, b, f)) => (b, f, s + self.routing.ranks as u64 - self.rank as u64),
            None => self.start,
        };
        let d = PyDict::new(py);
        d.set_item("step", step)?;
        d.set_item("batch", batch)?;
        d.set_item("batch_first_step", first)?;
        d.set_item("world_size", self.routing.ranks)?;
        Ok(d)
    }

    /// Restores a position saved by [`Client::state_dict`], before the first step is read. The
    /// launcher started the data plane at its checkpoint's position: another one is refused.
    fn load_state_dict(&mut self, state: HashMap<String, u64>) -> PyResult<()> {
        let step = *state.get("step").ok_or_else(|| PyValueError::new_err("state_dict without `step`"))?;
        if self.done.is_some() || !self.open.is_empty() {
            return Err(PyValueError::new_err("load_state_dict() must come before the first step is read"));
        }
        if step != self.start.2 {
            return Err(PyValueError::new_err(format!(
                "the checkpoint resumes at step {step}, but the launcher started the data at step {} (from the latest checkpoint of its checkpoint directory): load that one",
                self.start.2
            )));
        }
        self.next = self.routing.first_of(self.rank, step);
        Ok(())
    }
}

impl Client {
    /// (This rank's current step, the newest step of its round of ranks): the last step read
    /// and the last step of the ranks' lockstep round it belongs to (DDP keeps them in
    /// lockstep), or before any step, the step the run starts at.
    fn clock(&self) -> (u64, u64) {
        let ranks = self.routing.ranks as u64;
        match self.next.checked_sub(ranks).filter(|&s| s >= self.start.2) {
            Some(last) => (last, last - last % ranks + ranks - 1),
            None => (self.start.2, self.start.2),
        }
    }

    /// Marks `step` (read earlier) finished.
    fn finish(&mut self, step: u64) {
        if let Some((batch, first)) = self.open.remove(&step) {
            if self.done.is_none_or(|(s, _, _)| step > s) {
                self.done = Some((step, batch, first));
            }
        }
    }

    fn send_beat(&mut self, finished: bool) {
        let next =
            self.done.map_or(self.routing.first_of(self.rank, self.start.2), |(s, _, _)| s + self.routing.ranks as u64);
        let (batch, first) = self.done.map_or((self.start.0, self.start.1), |(_, b, f)| (b, f));
        // Steps/s on the trainer's clock, from the first batch on (as the Rust trainers count).
        let elapsed = self.reader.elapsed_s().max(1e-9);
        let trained = self.done.map_or(0, |(s, _, _)| (s.saturating_sub(self.start.2)) / self.routing.ranks as u64 + 1);
        let (stall, loss, images) = (self.reader.stall_fraction() as f32, self.loss, self.images);
        let rows = &self.reader.trained;
        let fill = |c: &mut quarry_proto::Control| {
            c.step = next;
            c.count = images;
            c.batch = batch;
            c.batch_first_step = first;
            c.figures[0] = stall;
            c.figures[1] = loss;
            c.figures[4] = (trained as f64 / elapsed) as f32;
            // The age of the rows trained on and the hard fallback, over the last steps.
            rows.fill(c);
        };
        if finished {
            self.beat.now(control::DONE, fill);
        } else {
            self.beat.maybe(fill);
        }
    }
}

/// One training step: its images (read-only views of the shared-memory sample, see
/// [`Pixels`]), ids, roles and positions. The sample stays borrowed (its decoder cannot reuse
/// it) until `release()` or until the step and every view of its pixels are gone.
#[pyclass(unsendable, module = "quarry._native")]
pub struct Step {
    /// The step's number in the run.
    #[pyo3(get)]
    step: u64,
    /// Epoch of its tuples.
    #[pyo3(get)]
    epoch: u64,
    /// Mining batch of its tuples.
    #[pyo3(get)]
    batch: u64,
    /// First step of that mining batch.
    #[pyo3(get)]
    batch_first_step: u64,
    /// Tuples in the step.
    #[pyo3(get)]
    n_tuples: usize,
    /// Images per tuple (anchor, positives, negatives, the quadruplet's other negative).
    #[pyo3(get)]
    images_per_tuple: usize,
    /// Image height.
    #[pyo3(get)]
    height: usize,
    /// Image width.
    #[pyo3(get)]
    width: usize,
    /// Image ids, in batch order.
    #[pyo3(get)]
    ids: Vec<u64>,
    /// Per image: 0 anchor, 1 positive, 2 negative, 3 other negative.
    #[pyo3(get)]
    roles: Vec<u8>,
    /// Per image: its record was corrupt and its pixels are zero.
    #[pyo3(get)]
    missing: Vec<bool>,
    /// Per image: a positive's distance to its anchor, metres (0 for the others).
    #[pyo3(get)]
    dist_m: Vec<f32>,
    /// Per image: easting, northing (m) and yaw (rad) from the store.
    #[pyo3(get)]
    positions: Vec<(f64, f64, f64)>,
    /// Per image: the store's condition index.
    #[pyo3(get)]
    conditions: Vec<u8>,
    held: Option<HeldBatch>,
    /// Live [`Pixels`] leases of this step's sample (each one alive while a tensor views it).
    leases: Rc<Cell<usize>>,
}

#[pymethods]
impl Step {
    /// Address of the first pixel in shared memory (a zero-copy view has the same data pointer).
    #[getter]
    fn address(&self) -> PyResult<usize> {
        Ok(self.pixels()?.as_ptr() as usize)
    }

    /// Bytes of pixels: n_images × height × width × 3.
    #[getter]
    fn nbytes(&self) -> PyResult<usize> {
        Ok(self.pixels()?.len())
    }

    /// Whether the sample is still held (not released).
    #[getter]
    fn held(&self) -> bool {
        self.held.is_some()
    }

    /// Gives the sample back to its decoder now. Refused while a view of the pixels (a tensor
    /// made from a [`Pixels`] lease, or anything viewing one) is alive: it would point at
    /// memory the decoder refills.
    fn release(&mut self) -> PyResult<()> {
        let live = self.leases.get();
        if live > 0 {
            return Err(PyBufferError::new_err(format!(
                "step {}: {live} view(s) of its pixels are alive; copy what you need (`.float()`, `.to(device)`) and drop the views before release()",
                self.step
            )));
        }
        self.held = None;
        Ok(())
    }

    /// A lease on the pixels: a read-only one-dimensional u8 buffer over the shared-memory
    /// sample, alive as long as whatever views it (`torch.frombuffer` keeps the object it
    /// was given until the tensor's storage dies, but lets go of the buffer view at once, so
    /// counting views of the step itself would miss every tensor).
    fn lease(slf: Bound<'_, Self>) -> PyResult<Pixels> {
        let me = slf.borrow();
        let px = me.pixels()?;
        let (ptr, len) = (px.as_ptr() as usize, px.len());
        me.leases.set(me.leases.get() + 1);
        let leases = Rc::clone(&me.leases);
        drop(me);
        Ok(Pixels { _step: slf.unbind(), leases, ptr, len })
    }
}

/// One lease on a step's pixels ([`Step::lease`]): holds the step (so its sample stays mapped
/// and borrowed) and counts as a live view until it is gone; exports the pixels read-only
/// through the buffer protocol.
#[pyclass(unsendable, module = "quarry._native")]
pub struct Pixels {
    _step: Py<Step>,
    leases: Rc<Cell<usize>>,
    ptr: usize,
    len: usize,
}

impl Drop for Pixels {
    fn drop(&mut self) {
        self.leases.set(self.leases.get().saturating_sub(1));
    }
}

#[pymethods]
impl Pixels {
    /// Bytes of pixels.
    fn __len__(&self) -> usize {
        self.len
    }

    /// The pixels as a read-only, one-dimensional u8 buffer.
    ///
    /// # Safety
    /// Called by the interpreter with a valid `view`.
    unsafe fn __getbuffer__(slf: Bound<'_, Self>, view: *mut ffi::Py_buffer, flags: c_int) -> PyResult<()> {
        if view.is_null() {
            return Err(PyBufferError::new_err("no buffer view to fill"));
        }
        if flags & ffi::PyBUF_WRITABLE == ffi::PyBUF_WRITABLE {
            return Err(PyBufferError::new_err("the pixels are read-only shared memory: copy them to write"));
        }
        let (ptr, len) = {
            let me = slf.borrow();
            (me.ptr, me.len)
        };
        // SAFETY: `view` is valid (checked non-null, owned by the caller). The pixels stay
        // mapped while this lease lives (it holds the step, whose release() refuses while a
        // lease is alive), and the view holds the lease through `obj`. Shape and strides point
        // into the view itself.
        unsafe {
            (*view).obj = slf.into_any().into_ptr();
            (*view).buf = ptr as *mut c_void;
            (*view).len = len as isize;
            (*view).readonly = 1;
            (*view).itemsize = 1;
            (*view).format = if flags & ffi::PyBUF_FORMAT == ffi::PyBUF_FORMAT {
                c"B".as_ptr() as *mut _
            } else {
                std::ptr::null_mut()
            };
            (*view).ndim = 1;
            (*view).shape =
                if flags & ffi::PyBUF_ND == ffi::PyBUF_ND { &mut (*view).len } else { std::ptr::null_mut() };
            (*view).strides = if flags & ffi::PyBUF_STRIDES == ffi::PyBUF_STRIDES {
                &mut (*view).itemsize
            } else {
                std::ptr::null_mut()
            };
            (*view).suboffsets = std::ptr::null_mut();
            (*view).internal = std::ptr::null_mut();
        }
        Ok(())
    }

    /// A view of the pixels is gone (the lease itself counts until it is dropped).
    ///
    /// # Safety
    /// Called by the interpreter for a view this lease filled.
    unsafe fn __releasebuffer__(&self, _view: *mut ffi::Py_buffer) {}
}

impl Step {
    fn pixels(&self) -> PyResult<&[u8]> {
        self.held
            .as_ref()
            .map(HeldBatch::pixels)
            .ok_or_else(|| PyBufferError::new_err(format!("step {}: released; its pixels are gone", self.step)))
    }
}

/// The extension module.
#[pymodule(name = "_native")]
mod native {
    #[pymodule_export]
    use super::{Client, Pixels, Step};

    /// The wire layout version this build speaks (the run's processes must speak the same).
    #[pymodule_export]
    const LAYOUT_VERSION: u32 = quarry_proto::LAYOUT_VERSION;

    /// Exit status of a rank that found another host lost (the launcher reads it).
    #[pymodule_export]
    const EXIT_HOST_LOST: u8 = quarry_ipc::EXIT_HOST_LOST;
}
