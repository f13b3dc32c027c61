//! Storage of the feature matrix: rows of f16, a version (training step) per row, and row norms.
//!
//! File layout (little-endian): a 64-byte header (magic, format version, n, d), then n i64
//! versions, then n f32 squared norms, then n × d f16 rows, each section 64-byte aligned. The
//! file is written atomically and can be memory-mapped read-only by any number of processes.

use std::fs::File;
use std::io::Write;
use std::path::{Path, PathBuf};

use half::f16;
use half::slice::HalfFloatSliceExt;
use memmap2::Mmap;

/// Version of a row that was never computed.
pub const NEVER: i64 = -1;
const MAGIC: [u8; 8] = *b"QRYFEAT\0";
const FORMAT: u32 = 1;
const HEADER: usize = 64;

/// Why a cache could not be built, saved or opened.
#[derive(Debug, thiserror::Error)]
pub enum FeatureError {
    /// Bad dimensions or row index.
    #[error("feature cache: {0}")]
    Shape(String),
    /// A file operation failed.
    #[error("{op} {path}: {source}")]
    Io {
        /// What was being done.
        op: &'static str,
        /// File.
        path: PathBuf,
        /// OS error.
        source: std::io::Error,
    },
    /// The file is not a feature cache of this version, or is truncated.
    #[error("{path}: {detail} (rebuild the cache file)")]
    Format {
        /// File.
        path: PathBuf,
        /// What is wrong.
        detail: String,
    },
}

enum Rows {
    Owned { rows: Vec<f16>, versions: Vec<i64>, norms: Vec<f32> },
    Mapped(Mmap),
}

/// N × d f16 features with a version per row.
pub struct FeatureCache {
    n: usize,
    d: usize,
    rows: Rows,
    /// An upper bound on every row's squared norm, kept as rows are written (a search over a
    /// 1,250-row window scanned all N norms for it).
    max_norm: f32,
}

fn align(x: usize) -> usize {
    x.div_ceil(64) * 64
}

fn layout(n: usize, d: usize) -> (usize, usize, usize, usize) {
    checked_layout(n, d).expect("a cache that fits in memory")
}

/// The sections' offsets, or None when `n` × `d` cannot be a file (a damaged header).
fn checked_layout(n: usize, d: usize) -> Option<(usize, usize, usize, usize)> {
    let versions = HEADER;
    let norms = align(versions.checked_add(n.checked_mul(8)?)?);
    let rows = align(norms.checked_add(n.checked_mul(4)?)?);
    let end = rows.checked_add(n.checked_mul(d)?.checked_mul(2)?)?;
    Some((versions, norms, rows, end))
}

impl FeatureCache {
    /// Largest supported descriptor size.
    pub const MAX_DIM: usize = 65_536;

    /// An empty cache of `n` rows of dimension `d` (every row version [`NEVER`]).
    pub fn new(n: usize, d: usize) -> Result<Self, FeatureError> {
        if d == 0 || d > Self::MAX_DIM {
            return Err(FeatureError::Shape(format!("dimension {d} outside 1..={}", Self::MAX_DIM)));
        }
        if checked_layout(n, d).is_none() {
            return Err(FeatureError::Shape(format!("{n} rows of dimension {d} do not fit in memory")));
        }
        Ok(Self {
            n,
            d,
            rows: Rows::Owned { rows: vec![f16::ZERO; n * d], versions: vec![NEVER; n], norms: vec![0.0; n] },
            max_norm: 0.0,
        })
    }

    /// Number of rows.
    pub fn len(&self) -> usize {
        self.n
    }

    /// True when the cache has no rows.
    pub fn is_empty(&self) -> bool {
        self.n == 0
    }

    /// Descriptor dimension.
    pub fn dim(&self) -> usize {
        self.d
    }

    fn parts(&self) -> (&[f16], &[i64], &[f32]) {
        match &self.rows {
            Rows::Owned { rows, versions, norms } => (rows, versions, norms),
            Rows::Mapped(m) => {
                let (v, nn, r, end) = layout(self.n, self.d);
                let bytes = &m[..end];
                (
                    bytemuck::cast_slice(&bytes[r..end]),
                    bytemuck::cast_slice(&bytes[v..v + 8 * self.n]),
                    bytemuck::cast_slice(&bytes[nn..nn + 4 * self.n]),
                )
            }
        }
    }

    /// All rows, row-major f16.
    pub fn rows(&self) -> &[f16] {
        self.parts().0
    }

    /// Row `i`.
    pub fn row(&self, i: usize) -> &[f16] {
        &self.rows()[i * self.d..(i + 1) * self.d]
    }

    /// Row `i` as f32.
    pub fn row_f32(&self, i: usize) -> Vec<f32> {
        let mut v = vec![0f32; self.d];
        self.row(i).convert_to_f32_slice(&mut v);
        v
    }

    /// Versions (training step per row; [`NEVER`] for rows not computed yet).
    pub fn versions(&self) -> &[i64] {
        self.parts().1
    }

    /// An upper bound on the squared norm of every stored row (a rewritten row may leave it
    /// above the largest one now stored).
    pub fn max_norm(&self) -> f32 {
        self.max_norm
    }

    /// Squared norms of the stored (f16-rounded) rows.
    pub fn norms(&self) -> &[f32] {
        self.parts().2
    }

    /// True when row `i` holds a computed feature.
    pub fn has(&self, i: usize) -> bool {
        self.versions()[i] != NEVER
    }

    /// Stores a feature (rounded to f16) computed at `step`.
    pub fn set_row(&mut self, i: usize, feature: &[f32], step: i64) -> Result<(), FeatureError> {
        let (n, d) = (self.n, self.d);
        if i >= n || feature.len() != d {
            return Err(FeatureError::Shape(format!("row {i} of {n}, feature of {} for dimension {d}", feature.len())));
        }
        let Rows::Owned { rows, versions, norms } = &mut self.rows else {
            return Err(FeatureError::Shape("a memory-mapped cache is read-only".into()));
        };
        let row = &mut rows[i * d..(i + 1) * d];
        row.convert_from_f32_slice(feature);
        norms[i] = row.iter().map(|v| v.to_f32() * v.to_f32()).sum();
        versions[i] = step;
        self.max_norm = self.max_norm.max(norms[i]);
        Ok(())
    }

    /// (rows computed, min age, mean age, max age) in steps at `current_step`.
    pub fn age_stats(&self, current_step: i64) -> (usize, i64, f64, i64) {
        let computed: Vec<i64> = self.versions().iter().copied().filter(|&v| v != NEVER).collect();
        if computed.is_empty() {
            return (0, 0, 0.0, 0);
        }
        let ages = computed.iter().map(|v| current_step - v);
        let (min, max) = (ages.clone().min().unwrap(), ages.clone().max().unwrap());
        let mean = ages.sum::<i64>() as f64 / computed.len() as f64;
        (computed.len(), min, mean, max)
    }

    /// Writes the cache to `path` atomically (temporary file, fsync, rename).
    pub fn save(&self, path: &Path) -> Result<(), FeatureError> {
        let io = |op: &'static str, p: &Path| {
            let p = p.to_path_buf();
            move |source| FeatureError::Io { op, path: p, source }
        };
        let (v, nn, r, end) = layout(self.n, self.d);
        let (rows, versions, norms) = self.parts();
        let mut buf = vec![0u8; end];
        buf[..8].copy_from_slice(&MAGIC);
        buf[8..12].copy_from_slice(&FORMAT.to_le_bytes());
        buf[16..24].copy_from_slice(&(self.n as u64).to_le_bytes());
        buf[24..32].copy_from_slice(&(self.d as u64).to_le_bytes());
        buf[v..v + 8 * self.n].copy_from_slice(bytemuck::cast_slice(versions));
        buf[nn..nn + 4 * self.n].copy_from_slice(bytemuck::cast_slice(norms));
        buf[r..end].copy_from_slice(bytemuck::cast_slice(rows));
        let tmp = path.with_extension("tmp");
        let mut f = File::create(&tmp).map_err(io("create", &tmp))?;
        f.write_all(&buf).map_err(io("write", &tmp))?;
        f.sync_all().map_err(io("fsync", &tmp))?;
        std::fs::rename(&tmp, path).map_err(io("rename", path))?;
        Ok(())
    }

    /// Opens a saved cache read-only by memory-mapping it.
    ///
    /// # Safety
    /// The file must not be truncated or modified while the cache is open (quarry replaces
    /// cache files by rename, which leaves open maps intact).
    pub unsafe fn open(path: &Path) -> Result<Self, FeatureError> {
        let file =
            File::open(path).map_err(|source| FeatureError::Io { op: "open", path: path.to_path_buf(), source })?;
        // SAFETY: forwarded to the caller by this function's contract.
        let map = unsafe { Mmap::map(&file) }.map_err(|source| FeatureError::Io {
            op: "map",
            path: path.to_path_buf(),
            source,
        })?;
        let bad = |detail: String| FeatureError::Format { path: path.to_path_buf(), detail };
        if map.len() < HEADER || map[..8] != MAGIC {
            return Err(bad("not a quarry feature cache (bad magic)".into()));
        }
        let format = u32::from_le_bytes(map[8..12].try_into().expect("4 bytes"));
        if format != FORMAT {
            return Err(bad(format!("format version {format}, this quarry reads {FORMAT}")));
        }
        let n = u64::from_le_bytes(map[16..24].try_into().expect("8 bytes")) as usize;
        let d = u64::from_le_bytes(map[24..32].try_into().expect("8 bytes")) as usize;
        if d == 0 || d > Self::MAX_DIM {
            return Err(bad(format!("dimension {d} is invalid")));
        }
        let Some((_, _, _, end)) = checked_layout(n, d) else {
            return Err(bad(format!("{n} rows of dimension {d} cannot be a file")));
        };
        if map.len() < end {
            return Err(bad(format!("truncated: {} bytes, {n}×{d} needs {end}", map.len())));
        }
        let mut cache = Self { n, d, rows: Rows::Mapped(map), max_norm: 0.0 };
        cache.max_norm = cache.norms().iter().copied().fold(0f32, f32::max);
        Ok(cache)
    }
}

/// Flips bytes of the file at `path` (each `(at, mask)`, `at` taken modulo its length) and then
/// truncates it to `cut` modulo its length + 1: the damage the snapshot property tests do.
#[cfg(test)]
pub(crate) fn damage(path: &Path, flips: &[(usize, u8)], cut: Option<usize>) {
    let mut b = std::fs::read(path).unwrap();
    for &(i, v) in flips {
        let i = i % b.len();
        b[i] ^= v.max(1);
    }
    if let Some(k) = cut {
        b.truncate(k % (b.len() + 1));
    }
    std::fs::write(path, &b).unwrap();
}

#[cfg(test)]
mod tests {
    use super::*;

    proptest::proptest! {
        #![proptest_config(proptest::prelude::ProptestConfig::with_cases(200))]
        /// A damaged snapshot (flipped bytes in its header or body, a truncation) opens as a cache
        /// whose every row can be read, or fails with a format error: never a panic.
        #[test]
        fn damaged_snapshots_open_or_fail_cleanly(
            flips in proptest::collection::vec((0usize..400, proptest::prelude::any::<u8>()), 1..6),
            cut in proptest::option::of(0usize..400),
        ) {
            let mut c = FeatureCache::new(7, 5).unwrap();
            c.set_row(2, &[1.0, -0.5, 0.25, 2.0, 0.0], 7).unwrap();
            let tmp = tempfile::tempdir().unwrap();
            let p = tmp.path().join("f.bin");
            c.save(&p).unwrap();
            damage(&p, &flips, cut);
            // SAFETY: private test file.
            if let Ok(m) = unsafe { FeatureCache::open(&p) } {
                for i in 0..m.len().min(64) {
                    let _ = (m.row_f32(i), m.versions()[i], m.norms()[i]);
                }
            }
            // SAFETY: as above; the shared format refuses a snapshot file.
            let shared = unsafe { crate::SharedCache::open(&p, false) };
            proptest::prop_assert!(shared.is_err(), "a snapshot is not a shared matrix");
        }
    }

    #[test]
    fn rows_round_trip_through_a_mapped_file() {
        let mut c = FeatureCache::new(5, 3).unwrap();
        c.set_row(2, &[1.0, -0.5, 0.25], 7).unwrap();
        assert!(c.set_row(5, &[0.0; 3], 1).is_err());
        assert!(c.set_row(0, &[0.0; 2], 1).is_err());
        let tmp = tempfile::tempdir().unwrap();
        let p = tmp.path().join("f.bin");
        c.save(&p).unwrap();
        // SAFETY: private test file.
        let m = unsafe { FeatureCache::open(&p) }.unwrap();
        assert_eq!((m.len(), m.dim()), (5, 3));
        assert_eq!(m.row_f32(2), vec![1.0, -0.5, 0.25]);
        assert_eq!(m.versions(), &[NEVER, NEVER, 7, NEVER, NEVER]);
        assert!((m.norms()[2] - 1.3125).abs() < 1e-6);
        assert_eq!(m.age_stats(10), (1, 3, 3.0, 3));
        let bytes = std::fs::read(&p).unwrap();
        std::fs::write(&p, &bytes[..bytes.len() - 2]).unwrap();
        // SAFETY: private test file.
        assert!(matches!(unsafe { FeatureCache::open(&p) }, Err(FeatureError::Format { .. })));
    }
}
