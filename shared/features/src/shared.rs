//! The run's feature cache in shared memory, written in place by one writer (the feature-cache
//! service) and searched in place by any number of readers (miners, refreshers): one copy of
//! the N × d matrix whatever the number of readers, no snapshots, no re-mapping.
//!
//! # Layout (little-endian, one file on tmpfs in the run's private directory)
//! A 128-byte header (magic, format, n, d, then four atomic counters: the newest training step
//! seen, the number of paper windows refreshed in order, rows written, and the largest squared
//! row norm written, as f32 bits; then the trainer's clock under a seqlock of its own: its next
//! step, the mining batch of its last step and that batch's first step, and the decoders' need,
//! see [`Clock`]), then
//! per row: a sequence counter (u64), the training step the row was
//! computed at (i64, [`NEVER`] when absent) and its squared norm (f32 bits), then the rows,
//! each `d` f16 values padded to whole 8-byte words. Every section is 64-byte aligned.
//!
//! # No torn rows (a seqlock per row)
//! The writer makes a row's counter odd, writes the row, its step and norm, then makes the
//! counter even again. A reader copies a row between two reads of its counter and keeps the
//! copy only when both reads are equal and even; otherwise it retries a few times and then
//! treats the row as absent for this batch. All shared words are accessed as atomics, so a
//! reader racing the writer never sees a mix of two versions of a row.

use std::fs::File;
use std::path::{Path, PathBuf};
use std::sync::atomic::{fence, AtomicI64, AtomicU32, AtomicU64, Ordering};

use half::f16;

use crate::search::RowSource;
use crate::store::{FeatureCache, FeatureError, NEVER};

const MAGIC: [u8; 8] = *b"QRYSHM1\0";
/// First bytes of a snapshot file: the magic, then n, d and the rows present (u64 each), then
/// one record per present row in ascending row order: row (u64), step (i64), `d` f16 values.
pub const SNAPSHOT_MAGIC: [u8; 8] = *b"QSNAP01\0";
const SNAPSHOT_HEADER: usize = 32;

fn snapshot_header(n: usize, d: usize, present: usize) -> [u8; SNAPSHOT_HEADER] {
    let mut h = [0u8; SNAPSHOT_HEADER];
    h[..8].copy_from_slice(&SNAPSHOT_MAGIC);
    for (k, v) in [n, d, present].into_iter().enumerate() {
        h[8 * (k + 1)..8 * (k + 2)].copy_from_slice(&(v as u64).to_le_bytes());
    }
    h
}
const FORMAT: u32 = 2;
const HEADER: usize = 128;
/// Byte offset of the clock's seqlock word; its five words follow.
const CLOCK: usize = 64;
/// Attempts to read a row that keeps changing before it counts as absent for this batch.
const RETRIES: usize = 8;

fn align(x: usize) -> usize {
    x.div_ceil(64) * 64
}

/// Byte offsets of the sections: (seq, step, norm, rows, end), and u64 words per row.
fn layout(n: usize, d: usize) -> Option<(usize, usize, usize, usize, usize, usize)> {
    let words = d.div_ceil(4);
    let seq = HEADER;
    let step = align(seq.checked_add(n.checked_mul(8)?)?);
    let norm = align(step.checked_add(n.checked_mul(8)?)?);
    let rows = align(norm.checked_add(n.checked_mul(4)?)?);
    let end = rows.checked_add(n.checked_mul(words)?.checked_mul(8)?)?;
    Some((seq, step, norm, rows, end, words))
}

/// The trainer's position as the feature cache last heard it (from the trainer's heartbeats):
/// the run's own clock, against which miners bound the step that will train what they mine and
/// the cache refuses rows stamped in the future; and the furthest plan the decoders wait for.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Clock {
    /// The trainer's next step (steps done).
    pub step: u64,
    /// Mining batch of its last step.
    pub batch: u64,
    /// First step of that mining batch.
    pub batch_first_step: u64,
    /// The decoders' need: (mining batch, plans of it received), the furthest over decoders.
    /// Miners mine what a decoder waits for whatever their lead, so the run cannot stall.
    pub wanted: (u64, u64),
}

/// What a reader got for a row: its step and squared norm (the f16 values are in the caller's
/// buffer).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RowRead {
    /// Training step the row was computed at.
    pub step: i64,
    /// Squared norm of the stored f16 values.
    pub norm: f32,
}

enum Map {
    Read(memmap2::Mmap),
    Write(memmap2::MmapMut),
}

/// The shared, in-place feature matrix.
pub struct SharedCache {
    n: usize,
    d: usize,
    words: usize,
    offsets: (usize, usize, usize, usize),
    map: Map,
    path: PathBuf,
}

// SAFETY: every access to the mapped memory goes through atomics (see the module doc).
unsafe impl Sync for SharedCache {}
// SAFETY: as above; the map itself may move between threads.
unsafe impl Send for SharedCache {}

impl SharedCache {
    /// Creates the file at `path` (written to a temporary name, then renamed into place, so a
    /// reader never maps a half-initialised file) with every row absent, and maps it for writing.
    pub fn create(path: &Path, n: usize, d: usize) -> Result<Self, FeatureError> {
        if d == 0 || d > FeatureCache::MAX_DIM {
            return Err(FeatureError::Shape(format!("dimension {d} outside 1..={}", FeatureCache::MAX_DIM)));
        }
        let (_, _, _, _, end, _) =
            layout(n, d).ok_or_else(|| FeatureError::Shape(format!("{n} rows of {d} do not fit in memory")))?;
        let io = |op: &'static str, p: &Path| {
            let p = p.to_path_buf();
            move |source| FeatureError::Io { op, path: p, source }
        };
        let tmp = path.with_extension("creating");
        let file = std::fs::OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(true)
            .open(&tmp)
            .map_err(io("create", &tmp))?;
        // Allocated up front: a full tmpfs is then a clear error here, not a SIGBUS at the
        // first write into a page that cannot be backed.
        // SAFETY: posix_fallocate on a descriptor this function owns.
        let rc = unsafe { libc::posix_fallocate(std::os::fd::AsRawFd::as_raw_fd(&file), 0, end as libc::off_t) };
        if rc != 0 {
            let _ = std::fs::remove_file(&tmp);
            return Err(FeatureError::Io {
                op: "allocate (the shared-memory directory is full: free space or lower [cache] dim)",
                path: tmp,
                source: std::io::Error::from_raw_os_error(rc),
            });
        }
        // SAFETY: a new private file of the run, sized above; only this process writes it.
        let mut map = unsafe { memmap2::MmapMut::map_mut(&file) }.map_err(io("map", &tmp))?;
        map[..8].copy_from_slice(&MAGIC);
        map[8..12].copy_from_slice(&FORMAT.to_le_bytes());
        map[16..24].copy_from_slice(&(n as u64).to_le_bytes());
        map[24..32].copy_from_slice(&(d as u64).to_le_bytes());
        let me = Self::from_map(Map::Write(map), n, d, path);
        for i in 0..n {
            me.step_word(i).store(NEVER, Ordering::Relaxed);
        }
        std::fs::rename(&tmp, path).map_err(io("rename", path))?;
        Ok(me)
    }

    /// Maps an existing cache file: read-only for readers (`write` false), or for writing by a
    /// restarted writer, which then repairs rows a killed writer left half-written.
    ///
    /// # Safety
    /// The file must not be truncated while mapped (quarry only ever replaces it by rename).
    pub unsafe fn open(path: &Path, write: bool) -> Result<Self, FeatureError> {
        let io = |op: &'static str| move |source| FeatureError::Io { op, path: path.to_path_buf(), source };
        let file: File = std::fs::OpenOptions::new().read(true).write(write).open(path).map_err(io("open"))?;
        // SAFETY: forwarded to the caller by this function's contract.
        let map = unsafe {
            if write {
                Map::Write(memmap2::MmapMut::map_mut(&file).map_err(io("map"))?)
            } else {
                Map::Read(memmap2::Mmap::map(&file).map_err(io("map"))?)
            }
        };
        let bytes: &[u8] = match &map {
            Map::Read(m) => m,
            Map::Write(m) => m,
        };
        let bad = |detail: String| FeatureError::Format { path: path.to_path_buf(), detail };
        if bytes.len() < HEADER || bytes[..8] != MAGIC {
            return Err(bad("not a quarry shared feature cache (bad magic)".into()));
        }
        let format = u32::from_le_bytes(bytes[8..12].try_into().expect("4 bytes"));
        if format != FORMAT {
            return Err(bad(format!("format version {format}, this quarry reads {FORMAT}")));
        }
        let n = u64::from_le_bytes(bytes[16..24].try_into().expect("8 bytes"));
        let d = u64::from_le_bytes(bytes[24..32].try_into().expect("8 bytes"));
        if d == 0 || d > FeatureCache::MAX_DIM as u64 || n > (1 << 40) {
            return Err(bad(format!("{n} rows of dimension {d} is invalid")));
        }
        let (n, d) = (n as usize, d as usize);
        let end = layout(n, d).map(|l| l.4).ok_or_else(|| bad(format!("{n} rows of {d} overflow")))?;
        if bytes.len() < end {
            return Err(bad(format!("truncated: {} bytes, {n}×{d} needs {end}", bytes.len())));
        }
        let me = Self::from_map(map, n, d, path);
        if write {
            // A writer killed mid-row left that row's counter odd: the row is torn, drop it.
            for i in 0..n {
                let s = me.seq_word(i).load(Ordering::Relaxed);
                if s % 2 == 1 {
                    me.step_word(i).store(NEVER, Ordering::Relaxed);
                    me.seq_word(i).store(s + 1, Ordering::Release);
                }
            }
        }
        Ok(me)
    }

    fn from_map(map: Map, n: usize, d: usize, path: &Path) -> Self {
        let (seq, step, norm, rows, _, words) = layout(n, d).expect("checked by the caller");
        Self { n, d, words, offsets: (seq, step, norm, rows), map, path: path.to_path_buf() }
    }

    fn base(&self) -> *const u8 {
        match &self.map {
            Map::Read(m) => m.as_ptr(),
            Map::Write(m) => m.as_ptr(),
        }
    }

    /// Header counter k (0: newest step, 1: paper windows refreshed, 2: rows written, 3: the
    /// largest squared norm written, f32 bits: positive floats order like their bits).
    fn header(&self, k: usize) -> &AtomicU64 {
        self.word(32 + 8 * k)
    }

    /// The 8-byte header word at byte `offset` (below [`HEADER`]).
    fn word(&self, offset: usize) -> &AtomicU64 {
        assert!(offset + 8 <= HEADER && offset.is_multiple_of(8));
        // SAFETY: in bounds of the mapped header, 8-byte aligned (the map is page aligned), and
        // only ever accessed as an atomic.
        unsafe { &*(self.base().add(offset) as *const AtomicU64) }
    }

    fn seq_word(&self, i: usize) -> &AtomicU64 {
        assert!(i < self.n);
        // SAFETY: in bounds of the seq section (checked against the file length at open).
        unsafe { &*(self.base().add(self.offsets.0 + 8 * i) as *const AtomicU64) }
    }

    fn step_word(&self, i: usize) -> &AtomicI64 {
        assert!(i < self.n);
        // SAFETY: in bounds of the step section.
        unsafe { &*(self.base().add(self.offsets.1 + 8 * i) as *const AtomicI64) }
    }

    fn norm_word(&self, i: usize) -> &AtomicU32 {
        assert!(i < self.n);
        // SAFETY: in bounds of the norm section.
        unsafe { &*(self.base().add(self.offsets.2 + 4 * i) as *const AtomicU32) }
    }

    fn row_words(&self, i: usize) -> &[AtomicU64] {
        assert!(i < self.n);
        // SAFETY: row i's `words` u64 words lie in bounds of the rows section.
        unsafe {
            std::slice::from_raw_parts(
                self.base().add(self.offsets.3 + 8 * self.words * i) as *const AtomicU64,
                self.words,
            )
        }
    }

    /// Number of rows.
    pub fn len(&self) -> usize {
        self.n
    }

    /// True when there are no rows.
    pub fn is_empty(&self) -> bool {
        self.n == 0
    }

    /// Descriptor dimension.
    pub fn dim(&self) -> usize {
        self.d
    }

    /// The file.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Bytes of shared memory the cache occupies.
    pub fn bytes(&self) -> usize {
        layout(self.n, self.d).map_or(0, |l| l.4)
    }

    /// Newest training step any row was written with (the trainer's progress, as the cache
    /// sees it); rows are aged against it.
    pub fn newest_step(&self) -> i64 {
        self.header(0).load(Ordering::Acquire) as i64
    }

    /// The trainer's clock ([`Clock`]), None before the cache set one; a consistent copy of its
    /// three words (read under their seqlock).
    pub fn clock(&self) -> Option<Clock> {
        let seq = self.word(CLOCK);
        for _ in 0..64 {
            let s1 = seq.load(Ordering::Acquire);
            if s1 % 2 == 1 {
                std::hint::spin_loop();
                continue;
            }
            let c = Clock {
                step: self.word(CLOCK + 8).load(Ordering::Relaxed),
                batch: self.word(CLOCK + 16).load(Ordering::Relaxed),
                batch_first_step: self.word(CLOCK + 24).load(Ordering::Relaxed),
                wanted: (self.word(CLOCK + 32).load(Ordering::Relaxed), self.word(CLOCK + 40).load(Ordering::Relaxed)),
            };
            fence(Ordering::Acquire);
            if seq.load(Ordering::Relaxed) == s1 {
                return (s1 > 0).then_some(c);
            }
        }
        None
    }

    /// Sets the trainer's clock. Only the one writer may call this.
    pub fn set_clock(&self, c: Clock) {
        let seq = self.word(CLOCK);
        let s = seq.load(Ordering::Relaxed);
        seq.store(s | 1, Ordering::Relaxed);
        fence(Ordering::Release);
        self.word(CLOCK + 8).store(c.step, Ordering::Relaxed);
        self.word(CLOCK + 16).store(c.batch, Ordering::Relaxed);
        self.word(CLOCK + 24).store(c.batch_first_step, Ordering::Relaxed);
        self.word(CLOCK + 32).store(c.wanted.0, Ordering::Relaxed);
        self.word(CLOCK + 40).store(c.wanted.1, Ordering::Relaxed);
        seq.store((s | 1) + 1, Ordering::Release);
    }

    /// Drops every row stamped after `step` (a resumed run's discarded trajectory); returns how
    /// many. Only the one writer may call this.
    pub fn drop_after(&self, step: i64) -> usize {
        (0..self.n).filter(|&i| self.step(i) > step && self.clear_row(i)).count()
    }

    /// Makes row `i` absent (an image that can no longer be embedded); returns whether it was
    /// present. Only the one writer may call this.
    pub fn clear_row(&self, i: usize) -> bool {
        if self.step(i) == NEVER {
            return false;
        }
        let seq = self.seq_word(i);
        let q = seq.load(Ordering::Relaxed);
        seq.store(q | 1, Ordering::Relaxed);
        fence(Ordering::Release);
        self.step_word(i).store(NEVER, Ordering::Relaxed);
        seq.store((q | 1) + 1, Ordering::Release);
        true
    }

    /// Paper windows whose refresh is complete, counted in order.
    pub fn windows_done(&self) -> u64 {
        self.header(1).load(Ordering::Acquire)
    }

    /// Rows written since the file was created.
    pub fn rows_written(&self) -> u64 {
        self.header(2).load(Ordering::Relaxed)
    }

    /// The step row `i` was computed at ([`NEVER`] when absent); no copy of the row.
    pub fn step(&self, i: usize) -> i64 {
        self.step_word(i).load(Ordering::Acquire)
    }

    /// Copies row `i` into `out` (`d` values) when it holds a feature and did not change
    /// during the copy; `None` when absent or still being rewritten after a few tries.
    pub fn read_row(&self, i: usize, out: &mut [f16]) -> Option<RowRead> {
        let (seq, words) = (self.seq_word(i), self.row_words(i));
        for _ in 0..RETRIES {
            let s1 = seq.load(Ordering::Acquire);
            if s1 % 2 == 1 {
                std::hint::spin_loop();
                continue;
            }
            let step = self.step_word(i).load(Ordering::Relaxed);
            if step == NEVER {
                return None;
            }
            let norm = f32::from_bits(self.norm_word(i).load(Ordering::Relaxed));
            for (k, w) in words.iter().enumerate() {
                let v = w.load(Ordering::Relaxed).to_le_bytes();
                for (j, pair) in v.chunks_exact(2).enumerate() {
                    if let Some(o) = out.get_mut(4 * k + j) {
                        *o = f16::from_le_bytes([pair[0], pair[1]]);
                    }
                }
            }
            fence(Ordering::Acquire);
            if seq.load(Ordering::Relaxed) == s1 {
                return Some(RowRead { step, norm });
            }
        }
        None
    }

    /// Writes row `i` (rounded to f16) computed at `step`. Only the one writer may call this.
    pub fn write_row(&self, i: usize, feature: &[f32], step: i64) -> Result<(), FeatureError> {
        if i >= self.n || feature.len() != self.d {
            return Err(FeatureError::Shape(format!(
                "row {i} of {}, feature of {} for dimension {}",
                self.n,
                feature.len(),
                self.d
            )));
        }
        if matches!(self.map, Map::Read(_)) {
            return Err(FeatureError::Shape(format!("{} is mapped read-only", self.path.display())));
        }
        let vals: Vec<f16> = feature.iter().map(|&x| f16::from_f32(x)).collect();
        let norm: f32 = vals.iter().map(|v| v.to_f32() * v.to_f32()).sum();
        let seq = self.seq_word(i);
        let s = seq.load(Ordering::Relaxed);
        seq.store(s | 1, Ordering::Relaxed);
        fence(Ordering::Release);
        for (k, w) in self.row_words(i).iter().enumerate() {
            let mut b = [0u8; 8];
            for j in 0..4 {
                if let Some(v) = vals.get(4 * k + j) {
                    b[2 * j..2 * j + 2].copy_from_slice(&v.to_le_bytes());
                }
            }
            w.store(u64::from_le_bytes(b), Ordering::Relaxed);
        }
        self.norm_word(i).store(norm.to_bits(), Ordering::Relaxed);
        self.step_word(i).store(step, Ordering::Relaxed);
        seq.store((s | 1) + 1, Ordering::Release);
        self.header(0).fetch_max(step.max(0) as u64, Ordering::AcqRel);
        self.header(2).fetch_add(1, Ordering::Relaxed);
        self.header(3).fetch_max(norm.to_bits() as u64, Ordering::AcqRel);
        Ok(())
    }

    /// Largest squared norm of any row written (bounds the search's rounding margin).
    pub fn max_norm(&self) -> f32 {
        f32::from_bits(self.header(3).load(Ordering::Acquire) as u32)
    }

    /// This cache as a search sees it for tuples trained no later than step `trained`: rows
    /// more than `max_age` steps older than that count as absent (None: every computed row
    /// counts).
    pub fn fresh(&self, max_age: Option<u64>, trained: u64) -> Fresh<'_> {
        let min_step = match max_age {
            Some(a) => (trained.min(i64::MAX as u64) as i64).saturating_sub(a.min(i64::MAX as u64) as i64),
            None => i64::MIN,
        };
        Fresh { cache: self, min_step }
    }

    /// Records that the paper windows before `count` are all refreshed (monotone).
    pub fn set_windows_done(&self, count: u64) {
        self.header(1).fetch_max(count, Ordering::AcqRel);
    }

    /// Writes a snapshot of every present row (each copied consistently) to `path`,
    /// atomically (temporary file, fsync, rename); returns the rows written. Only present rows
    /// go into the file, one record each in row order ([`SNAPSHOT_MAGIC`]): a paper-policy run
    /// at a million images, whose windows hold a few thousand rows scattered over the matrix,
    /// writes those in one sequential stream, not a matrix-sized file.
    pub fn save_snapshot(&self, path: &Path) -> Result<usize, FeatureError> {
        use std::io::{Seek, SeekFrom, Write};
        let io = |op: &'static str, p: &Path| {
            let p = p.to_path_buf();
            move |source| FeatureError::Io { op, path: p, source }
        };
        let tmp = path.with_extension("tmp");
        let file = File::create(&tmp).map_err(io("create", &tmp))?;
        let mut w = std::io::BufWriter::with_capacity(1 << 20, file);
        w.write_all(&snapshot_header(self.n, self.d, 0)).map_err(io("write", &tmp))?;
        let mut row = vec![f16::ZERO; self.d];
        let mut present = 0usize;
        for i in 0..self.n {
            if let Some(r) = self.read_row(i, &mut row) {
                w.write_all(&(i as u64).to_le_bytes()).map_err(io("write (is the disk full?)", &tmp))?;
                w.write_all(&r.step.to_le_bytes()).map_err(io("write (is the disk full?)", &tmp))?;
                w.write_all(bytemuck::cast_slice(&row)).map_err(io("write (is the disk full?)", &tmp))?;
                present += 1;
            }
        }
        w.seek(SeekFrom::Start(0)).map_err(io("seek", &tmp))?;
        w.write_all(&snapshot_header(self.n, self.d, present)).map_err(io("write", &tmp))?;
        let f =
            w.into_inner().map_err(|e| FeatureError::Io { op: "write", path: tmp.clone(), source: e.into_error() })?;
        f.sync_all().map_err(io("fsync", &tmp))?;
        std::fs::rename(&tmp, path).map_err(io("rename", path))?;
        Ok(present)
    }

    /// Writes every row of the snapshot at `path` into this cache where this cache has none (a
    /// restarted cache reloading its last snapshot); returns the rows loaded. A snapshot of
    /// another shape, a truncated or damaged one, is an error naming the file and what is wrong
    /// (rows read before the damage stay).
    pub fn load_snapshot(&self, path: &Path) -> Result<usize, FeatureError> {
        let mut loaded = 0;
        read_snapshot(path, Some((self.n, self.d)), |i, step, row| {
            if self.step(i) == NEVER {
                self.write_row(i, row, step)?;
                loaded += 1;
            }
            Ok(())
        })?;
        Ok(loaded)
    }

    /// A consistent copy of every row into an in-memory cache (tests).
    pub fn to_cache(&self) -> Result<FeatureCache, FeatureError> {
        let mut c = FeatureCache::new(self.n, self.d)?;
        let mut row = vec![f16::ZERO; self.d];
        let mut f = vec![0f32; self.d];
        for i in 0..self.n {
            if let Some(r) = self.read_row(i, &mut row) {
                row.iter().zip(f.iter_mut()).for_each(|(h, x)| *x = h.to_f32());
                c.set_row(i, &f, r.step)?;
            }
        }
        Ok(c)
    }
}

/// A [`SharedCache`] under a staleness bound ([`SharedCache::fresh`]): what miners search.
pub struct Fresh<'a> {
    cache: &'a SharedCache,
    /// Rows computed before this step are absent.
    pub min_step: i64,
}

impl Fresh<'_> {
    /// The cache.
    pub fn cache(&self) -> &SharedCache {
        self.cache
    }
}

impl RowSource for Fresh<'_> {
    fn len(&self) -> usize {
        self.cache.n
    }

    fn dim(&self) -> usize {
        self.cache.d
    }

    fn step(&self, i: usize) -> i64 {
        let s = self.cache.step(i);
        if s == NEVER || s < self.min_step {
            NEVER
        } else {
            s
        }
    }

    fn read(&self, i: usize, out: &mut [f16]) -> Option<RowRead> {
        self.cache.read_row(i, out).filter(|r| r.step >= self.min_step)
    }

    fn max_norm(&self) -> f32 {
        self.cache.max_norm()
    }
}

/// Reads the snapshot at `path` ([`SharedCache::save_snapshot`]'s format, or the dense
/// [`FeatureCache`] file snapshots were before), calling `each(row, step, values)` for every
/// present row in ascending row order; returns its rows and dimension. With `shape`, a
/// snapshot of another one is refused before any row is read. A truncated or damaged file is an
/// error naming it and what is wrong.
pub fn read_snapshot(
    path: &Path,
    shape: Option<(usize, usize)>,
    mut each: impl FnMut(usize, i64, &[f32]) -> Result<(), FeatureError>,
) -> Result<(usize, usize), FeatureError> {
    use std::io::Read;
    let bad = |detail: String| FeatureError::Format { path: path.to_path_buf(), detail };
    let io = |source| FeatureError::Io { op: "read", path: path.to_path_buf(), source };
    let refuse = |n: usize, d: usize| match shape {
        Some((sn, sd)) if (n, d) != (sn, sd) => {
            Err(FeatureError::Shape(format!("snapshot of {n}×{d} for a cache of {sn}×{sd}")))
        }
        _ => Ok(()),
    };
    let file = File::open(path).map_err(io)?;
    let len = file.metadata().map_err(io)?.len();
    if len < SNAPSHOT_HEADER as u64 {
        return Err(bad(format!("{len} bytes, shorter than a snapshot header")));
    }
    let mut r = std::io::BufReader::with_capacity(1 << 20, file);
    let mut header = [0u8; SNAPSHOT_HEADER];
    r.read_exact(&mut header).map_err(io)?;
    if header[..8] != SNAPSHOT_MAGIC {
        drop(r);
        // SAFETY: snapshots are written by rename and never modified in place.
        let snap = unsafe { FeatureCache::open(path) }?;
        refuse(snap.len(), snap.dim())?;
        for i in (0..snap.len()).filter(|&i| snap.has(i)) {
            each(i, snap.versions()[i], &snap.row_f32(i))?;
        }
        return Ok((snap.len(), snap.dim()));
    }
    let word = |k: usize| u64::from_le_bytes(header[8 * k..8 * k + 8].try_into().expect("8 bytes"));
    let (n, d, present) = (word(1), word(2), word(3));
    let (Ok(n), Ok(d)) = (usize::try_from(n), usize::try_from(d)) else {
        return Err(bad(format!("a header of {n} rows × {d} (damaged)")));
    };
    refuse(n, d)?;
    let record = d.checked_mul(2).and_then(|b| b.checked_add(16)).ok_or_else(|| bad(format!("dimension {d}")))?;
    let want = present.checked_mul(record as u64).and_then(|b| b.checked_add(SNAPSHOT_HEADER as u64));
    if want != Some(len) || present > n as u64 {
        return Err(bad(format!("{len} bytes where its {present} rows need {want:?} (truncated?)")));
    }
    if present == 0 {
        return Ok((n, d));
    }
    // `record` ≤ the file's length here: no allocation larger than the file.
    let mut rec = vec![0u8; record];
    let mut row = vec![0f32; d];
    let mut last = None;
    for k in 0..present {
        r.read_exact(&mut rec).map_err(io)?;
        let i = u64::from_le_bytes(rec[..8].try_into().expect("8 bytes"));
        let step = i64::from_le_bytes(rec[8..16].try_into().expect("8 bytes"));
        if i >= n as u64 || last.is_some_and(|l| i <= l) || step == NEVER {
            return Err(bad(format!("record {k}: row {i} at step {step} (rows ascend, below {n}; damaged)")));
        }
        last = Some(i);
        for (x, h) in row.iter_mut().zip(rec[16..].chunks_exact(2)) {
            *x = f16::from_le_bytes([h[0], h[1]]).to_f32();
        }
        if !row.iter().all(|x| x.is_finite()) {
            return Err(bad(format!("record {k}: row {i} holds NaN or infinity (damaged)")));
        }
        each(i as usize, step, &row)?;
    }
    Ok((n, d))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rows_round_trip_and_readers_see_the_writers_rows() {
        let tmp = tempfile::tempdir().unwrap();
        let p = tmp.path().join("cache.bin");
        let w = SharedCache::create(&p, 10, 5).unwrap();
        w.write_row(3, &[1.0, 2.0, -0.5, 0.25, 3.0], 7).unwrap();
        assert!(w.write_row(10, &[0.0; 5], 1).is_err());
        // SAFETY: private test file.
        let r = unsafe { SharedCache::open(&p, false) }.unwrap();
        let mut out = vec![f16::ZERO; 5];
        assert_eq!(r.read_row(3, &mut out), Some(RowRead { step: 7, norm: 14.3125 }));
        assert_eq!(out.iter().map(|h| h.to_f32()).collect::<Vec<_>>(), vec![1.0, 2.0, -0.5, 0.25, 3.0]);
        assert_eq!(r.read_row(2, &mut out), None);
        assert_eq!((r.newest_step(), r.rows_written()), (7, 1));
        assert!(r.write_row(1, &[0.0; 5], 1).is_err(), "a reader cannot write");
        let snap = r.to_cache().unwrap();
        assert_eq!(snap.versions()[3], 7);
        assert_eq!(r.save_snapshot(&tmp.path().join("snap.bin")).unwrap(), 1);
        let saved = SharedCache::create(&tmp.path().join("c.bin"), 10, 5).unwrap();
        assert_eq!(saved.load_snapshot(&tmp.path().join("snap.bin")).unwrap(), 1);
        assert_eq!(saved.read_row(3, &mut out), Some(RowRead { step: 7, norm: 14.3125 }));
        assert_eq!(out.iter().map(|h| h.to_f32()).collect::<Vec<_>>(), vec![1.0, 2.0, -0.5, 0.25, 3.0]);
        assert_eq!(saved.read_row(2, &mut out), None);
        let again = SharedCache::create(&tmp.path().join("b.bin"), 10, 5).unwrap();
        snap.save(&tmp.path().join("dense.bin")).unwrap();
        assert_eq!(again.load_snapshot(&tmp.path().join("dense.bin")).unwrap(), 1);
        let bytes = std::fs::read(&p).unwrap();
        std::fs::write(tmp.path().join("t.bin"), &bytes[..bytes.len() - 8]).unwrap();
        // SAFETY: private test file.
        assert!(unsafe { SharedCache::open(&tmp.path().join("t.bin"), false) }.is_err());
    }

    #[test]
    fn the_clock_and_the_bound_on_the_trained_step() {
        let tmp = tempfile::tempdir().unwrap();
        let p = tmp.path().join("clock.bin");
        let w = SharedCache::create(&p, 4, 2).unwrap();
        // SAFETY: private test file.
        let r = unsafe { SharedCache::open(&p, false) }.unwrap();
        assert_eq!(r.clock(), None, "no clock before the cache sets one");
        let c = Clock { step: 700, batch: 2, batch_first_step: 512, wanted: (3, 17) };
        w.set_clock(c);
        assert_eq!(r.clock(), Some(c));
        for (i, s) in [(0, 100), (1, 299), (2, 300), (3, 900)] {
            w.write_row(i, &[1.0, 0.0], s).unwrap();
        }
        // Rows are aged against the step that will train the tuples, not the newest row (a
        // far-future stamp makes no other row stale).
        let f = r.fresh(Some(200), 500);
        assert_eq!((0..4).map(|i| f.step(i) != NEVER).collect::<Vec<_>>(), [false, false, true, true]);
        assert_eq!(r.fresh(None, 500).min_step, i64::MIN);
        assert_eq!(r.fresh(Some(u64::MAX), u64::MAX).min_step, 0);
        assert_eq!(w.drop_after(300), 1);
        assert_eq!((r.step(2), r.step(3)), (300, NEVER), "rows after the checkpoint are gone");
    }

    #[test]
    fn a_reader_racing_the_writer_never_accepts_a_torn_row() {
        let tmp = tempfile::tempdir().unwrap();
        let p = tmp.path().join("race.bin");
        let (n, d) = (64, 96);
        let w = SharedCache::create(&p, n, d).unwrap();
        let stop = std::sync::atomic::AtomicBool::new(false);
        std::thread::scope(|s| {
            // The writer fills each row with one constant per version: a row mixing two
            // versions has two different values. It writes until the readers are done (rounds
            // of reads, not seconds).
            s.spawn(|| {
                let mut v = 0i64;
                while !stop.load(Ordering::Acquire) {
                    let i = (v as usize * 7) % n;
                    w.write_row(i, &vec![(v % 1000) as f32; d], v).unwrap();
                    v += 1;
                }
            });
            let readers: Vec<_> = (0..2)
                .map(|_| {
                    s.spawn(|| {
                        // SAFETY: private test file.
                        let r = unsafe { SharedCache::open(&p, false) }.unwrap();
                        let mut out = vec![f16::ZERO; d];
                        let mut accepted = 0u64;
                        for _ in 0..500 {
                            for i in 0..n {
                                if let Some(meta) = r.read_row(i, &mut out) {
                                    assert!(out.iter().all(|&x| x == out[0]), "torn row {i}: {out:?}");
                                    assert_eq!(out[0].to_f32(), (meta.step % 1000) as f32, "row and step disagree");
                                    accepted += 1;
                                }
                            }
                        }
                        // Not a rate: only that the checks above ran on rows at all.
                        assert!(accepted > 0, "the reader accepted no row in {} reads", 500 * n);
                    })
                })
                .collect();
            join_then_stop(readers, &stop);
        });
    }

    /// Joins the reader threads, then stops the writer; a reader's panic fails the test.
    fn join_then_stop(readers: Vec<std::thread::ScopedJoinHandle<'_, ()>>, stop: &std::sync::atomic::AtomicBool) {
        let done: Vec<_> = readers.into_iter().map(|h| h.join()).collect();
        stop.store(true, Ordering::Release);
        for r in done {
            if let Err(e) = r {
                std::panic::resume_unwind(e);
            }
        }
    }

    /// Searches racing a writer use only whole rows: each row alternates between all 1.0 and
    /// all 2.0, so its exact distance to the origin is `d` or `4d`, and a search that kept a
    /// row mixing two versions would return a distance strictly between. Without the re-check
    /// after the copy (`read_row`) this fails within a few rounds.
    #[test]
    fn searches_racing_a_writer_use_only_whole_rows() {
        use crate::search::{search, Rows, SearchOrder};
        let tmp = tempfile::tempdir().unwrap();
        let p = tmp.path().join("search-race.bin");
        let (n, d) = (32, 1024);
        let w = SharedCache::create(&p, n, d).unwrap();
        for i in 0..n {
            w.write_row(i, &vec![1.0; d], 0).unwrap();
        }
        let stop = std::sync::atomic::AtomicBool::new(false);
        let searched = AtomicU64::new(0);
        std::thread::scope(|s| {
            s.spawn(|| {
                let mut v = 1i64;
                // Rounds of searches, not seconds: the writer stops when the readers are done.
                while !stop.load(Ordering::Acquire) {
                    // Each round of n writes rewrites every row once (7 is prime to n), so a
                    // row's value flips at each of its writes.
                    let i = (v as usize * 7) % n;
                    let round = v as usize / n;
                    w.write_row(i, &vec![if round.is_multiple_of(2) { 2.0 } else { 1.0 }; d], v).unwrap();
                    v += 1;
                }
            });
            let readers: Vec<_> = (0..2)
                .map(|_| {
                    s.spawn(|| {
                        // SAFETY: private test file.
                        let r = unsafe { SharedCache::open(&p, false) }.unwrap();
                        let f = r.fresh(None, 0);
                        let origin = vec![0f32; d];
                        for _ in 0..2000 {
                            let found = search(&f, &origin, n, SearchOrder::Nearest, Rows::All, &|_, _| true);
                            for nb in &found[0] {
                                assert!(
                                    nb.dist == d as f32 || nb.dist == 4.0 * d as f32,
                                    "row {} was used as a mix of two versions (distance {})",
                                    nb.row,
                                    nb.dist
                                );
                            }
                            searched.fetch_add(found[0].len() as u64, Ordering::Relaxed);
                        }
                    })
                })
                .collect();
            join_then_stop(readers, &stop);
        });
        assert!(searched.load(Ordering::Relaxed) > 0, "the searches found rows");
    }

    #[test]
    fn a_snapshot_holds_only_its_present_rows_and_refuses_a_damaged_file() {
        let tmp = tempfile::tempdir().unwrap();
        let (n, d) = (1000, 6);
        let src = SharedCache::create(&tmp.path().join("a.bin"), n, d).unwrap();
        // Scattered rows, as a paper window's members lie in the matrix.
        let rows: Vec<usize> = (0..n).filter(|i| (i * 7919) % 13 == 0).collect();
        for &i in &rows {
            src.write_row(i, &[i as f32, -1.0, 0.5, 0.0, 2.0, 0.25], i as i64 + 1).unwrap();
        }
        let snap = tmp.path().join("snap.bin");
        assert_eq!(src.save_snapshot(&snap).unwrap(), rows.len());
        let len = std::fs::metadata(&snap).unwrap().len();
        assert_eq!(len, 32 + rows.len() as u64 * (16 + 2 * d as u64), "only the present rows are in the file");
        let dst = SharedCache::create(&tmp.path().join("b.bin"), n, d).unwrap();
        dst.write_row(rows[1], &[9.0; 6], 500).unwrap();
        assert_eq!(dst.load_snapshot(&snap).unwrap(), rows.len() - 1, "a row already there is kept");
        assert_eq!(dst.to_cache().unwrap().versions()[rows[1]], 500);
        let (a, b) = (src.to_cache().unwrap(), dst.to_cache().unwrap());
        assert!(rows.iter().skip(2).all(|&i| a.row_f32(i) == b.row_f32(i) && a.versions()[i] == b.versions()[i]));
        assert!((0..n).filter(|i| !rows.contains(i)).all(|i| !b.has(i)));

        // The dense file snapshots were before still loads.
        let old = tmp.path().join("old.bin");
        a.save(&old).unwrap();
        let c = SharedCache::create(&tmp.path().join("c.bin"), n, d).unwrap();
        assert_eq!(c.load_snapshot(&old).unwrap(), rows.len());

        // Another shape, a truncated file, a damaged record: errors that say so.
        let other = SharedCache::create(&tmp.path().join("d.bin"), n, d + 1).unwrap();
        assert!(other.load_snapshot(&snap).unwrap_err().to_string().contains("snapshot of 1000×6"));
        let bytes = std::fs::read(&snap).unwrap();
        let cut = tmp.path().join("cut.bin");
        std::fs::write(&cut, &bytes[..bytes.len() - 5]).unwrap();
        let e = c.load_snapshot(&cut).unwrap_err().to_string();
        assert!(e.contains("cut.bin") && e.contains("truncated"), "{e}");
        let mut bad = bytes.clone();
        bad[32..40].copy_from_slice(&(5000u64).to_le_bytes());
        std::fs::write(&cut, &bad).unwrap();
        assert!(c.load_snapshot(&cut).unwrap_err().to_string().contains("record 0: row 5000"));
        std::fs::write(&cut, &bytes[..10]).unwrap();
        assert!(c.load_snapshot(&cut).unwrap_err().to_string().contains("shorter than a snapshot header"));
    }

    proptest::proptest! {
        #![proptest_config(proptest::prelude::ProptestConfig::with_cases(200))]
        /// A damaged snapshot (flipped bytes in its header or records, a truncation) loads rows
        /// that are whole and finite, or fails with an error: never a panic, never a huge
        /// allocation from a damaged header.
        #[test]
        fn damaged_snapshots_load_or_fail_cleanly(
            flips in proptest::collection::vec((0usize..200, proptest::prelude::any::<u8>()), 1..6),
            cut in proptest::option::of(0usize..200),
        ) {
            let tmp = tempfile::tempdir().unwrap();
            let src = SharedCache::create(&tmp.path().join("a.bin"), 9, 5).unwrap();
            for i in [1usize, 4, 8] {
                src.write_row(i, &[1.0, -0.5, 0.25, 2.0, i as f32], 7).unwrap();
            }
            let p = tmp.path().join("snap.bin");
            src.save_snapshot(&p).unwrap();
            crate::store::damage(&p, &flips, cut);
            let mut rows = Vec::new();
            if let Ok((n, _)) = read_snapshot(&p, None, |i, _, row| {
                rows.push((i, row.iter().all(|x| x.is_finite())));
                Ok(())
            }) {
                proptest::prop_assert!(rows.iter().all(|&(i, finite)| i < n && finite), "{rows:?}");
            }
            let dst = SharedCache::create(&tmp.path().join("b.bin"), 9, 5).unwrap();
            if let Ok(n) = dst.load_snapshot(&p) {
                proptest::prop_assert!(n <= 9);
            }
        }
    }
}
