//! Opening a store read-only: both files are memory-mapped and used in place.

use std::fs::File;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

use memmap2::Mmap;
use rayon::prelude::*;

use crate::codec::{self, CodecError, RgbImage};
use crate::format::*;
use crate::manifest::*;

const FIX: &str = "rebuild the store, or restore it from a copy";

/// Why a store could not be opened.
#[derive(Debug, thiserror::Error)]
pub enum StoreOpenError {
    /// A file could not be opened or mapped.
    #[error("cannot open {path}: {source} (is this a quarry store directory? build one with `quarry synth` or `quarry store import`)")]
    Io {
        /// File.
        path: PathBuf,
        /// OS error.
        source: std::io::Error,
    },
    /// The manifest is not valid TOML or misses fields.
    #[error("{path} is not a valid manifest: {detail} ({FIX})")]
    Manifest {
        /// Manifest path.
        path: PathBuf,
        /// Parser message.
        detail: String,
    },
    /// Written by another version of quarry.
    #[error("{path} has format version {found}; this quarry reads version {FORMAT_VERSION} ({FIX} with this version)")]
    Version {
        /// File.
        path: PathBuf,
        /// Version found.
        found: u32,
    },
    /// A file header is wrong (not a store file, or another layout).
    #[error("{path}: {detail} ({FIX})")]
    BadHeader {
        /// File.
        path: PathBuf,
        /// What is wrong.
        detail: String,
    },
    /// A file is shorter than the manifest says.
    #[error("{path} is truncated: {actual} bytes, the manifest says {expected} ({FIX})")]
    Truncated {
        /// File.
        path: PathBuf,
        /// Bytes expected.
        expected: u64,
        /// Bytes present.
        actual: u64,
    },
    /// The index entries do not match the manifest's checksum.
    #[error("{path}: index checksum {actual:#010x} differs from the manifest's {expected:#010x}; the index is corrupt ({FIX})")]
    IndexChecksum {
        /// Index path.
        path: PathBuf,
        /// CRC from the manifest.
        expected: u32,
        /// CRC computed.
        actual: u32,
    },
    /// An index entry is inconsistent.
    #[error("{path}: entry {id}: {detail} ({FIX})")]
    BadEntry {
        /// Index path.
        path: PathBuf,
        /// Image id.
        id: u64,
        /// What is wrong.
        detail: String,
    },
}

/// Why one record could not be read.
#[derive(Debug, thiserror::Error)]
pub enum RecordError {
    /// The id is past the end of the store.
    #[error("image {id} does not exist (the store holds {count} images)")]
    OutOfRange {
        /// Requested id.
        id: u64,
        /// Images in the store.
        count: u64,
    },
    /// The record's bytes are damaged.
    #[error("{path}: record {id} is corrupt: {detail} (`quarry store verify` lists every corrupt record)")]
    Corrupt {
        /// images.bin path.
        path: PathBuf,
        /// Image id.
        id: u64,
        /// What is wrong.
        detail: String,
    },
    /// The payload did not decode.
    #[error("{path}: record {id} does not decode: {source}")]
    Decode {
        /// images.bin path.
        path: PathBuf,
        /// Image id.
        id: u64,
        /// Codec error (boxed: image errors are large and reads are a hot path).
        source: Box<CodecError>,
    },
}

/// A read-only store. Cheap to share between threads; every process may open its own.
pub struct Store {
    dir: PathBuf,
    manifest: Manifest,
    index: Mmap,
    images: Mmap,
    /// Records skipped by [`Store::decode_lenient`] because they were corrupt.
    skipped: AtomicU64,
}

/// Result of [`Store::verify`].
#[derive(Debug, Default)]
pub struct VerifyReport {
    /// Records checked.
    pub checked: u64,
    /// Corrupt records: (image id, reason).
    pub corrupt: Vec<(u64, String)>,
}

/// Most pixels an image record may declare (8192 × 8192): decoding allocates what the index
/// says, so a damaged index must not be able to ask for more.
pub const MAX_IMAGE_PIXELS: u64 = 1 << 26;

impl Store {
    /// Opens the store in `dir`, checking manifest, headers, lengths and the index checksum.
    ///
    /// # Safety
    /// The files are memory-mapped: no process may truncate or rewrite `images.bin` or `index.bin`
    /// while the store is open. quarry never does (builds commit a new directory atomically); the
    /// caller vouches for everyone else.
    pub unsafe fn open(dir: &Path) -> Result<Self, StoreOpenError> {
        let mpath = dir.join(MANIFEST_FILE);
        let text =
            std::fs::read_to_string(&mpath).map_err(|source| StoreOpenError::Io { path: mpath.clone(), source })?;
        let manifest: Manifest = toml::from_str(&text)
            .map_err(|e| StoreOpenError::Manifest { path: mpath.clone(), detail: e.to_string() })?;
        if manifest.format_version != FORMAT_VERSION {
            return Err(StoreOpenError::Version { path: mpath, found: manifest.format_version });
        }
        let index_path = dir.join(INDEX_FILE);
        let images_path = dir.join(IMAGES_FILE);
        // SAFETY: forwarded to the caller by this function's contract.
        let index = unsafe { map(&index_path)? };
        // SAFETY: as above.
        let images = unsafe { map(&images_path)? };
        check_header(&index_path, &index, INDEX_MAGIC, INDEX_ENTRY_LEN as u32)?;
        check_header(&images_path, &images, IMAGES_MAGIC, RECORD_ALIGN as u32)?;
        let expected_index =
            manifest.image_count.checked_mul(INDEX_ENTRY_LEN).and_then(|x| x.checked_add(FILE_HEADER_LEN)).ok_or_else(
                || StoreOpenError::Manifest {
                    path: mpath.clone(),
                    detail: format!("image_count {} is impossible", manifest.image_count),
                },
            )?;
        if let Some(m) = manifest.mining {
            if !(m.r1_m.is_finite() && m.r1_m > 0.0 && m.r2_m.is_finite() && m.r1_m < m.r2_m)
                || !(m.max_yaw_deg.is_finite() && m.max_yaw_deg > 0.0 && m.max_yaw_deg <= 180.0)
            {
                return Err(StoreOpenError::Manifest {
                    path: mpath.clone(),
                    detail: format!(
                        "[mining] r1_m = {}, r2_m = {}, max_yaw_deg = {}: need 0 < r1 < r2 and a yaw limit in (0, 180]",
                        m.r1_m, m.r2_m, m.max_yaw_deg
                    ),
                });
            }
        }
        if manifest.index_len != expected_index || (index.len() as u64) < expected_index {
            return Err(StoreOpenError::Truncated {
                path: index_path,
                expected: expected_index,
                actual: index.len() as u64,
            });
        }
        if (images.len() as u64) < manifest.images_len {
            return Err(StoreOpenError::Truncated {
                path: images_path,
                expected: manifest.images_len,
                actual: images.len() as u64,
            });
        }
        let store = Store { dir: dir.to_path_buf(), manifest, index, images, skipped: AtomicU64::new(0) };
        let crc = crc32c::crc32c(bytemuck::cast_slice(store.entries()));
        if crc != store.manifest.index_crc32c {
            return Err(StoreOpenError::IndexChecksum {
                path: index_path,
                expected: store.manifest.index_crc32c,
                actual: crc,
            });
        }
        store.check_entries(&index_path)?;
        Ok(store)
    }

    fn check_entries(&self, path: &Path) -> Result<(), StoreOpenError> {
        let bad = |id: u64, detail: String| StoreOpenError::BadEntry { path: path.to_path_buf(), id, detail };
        let (n_seq, n_cond) = (self.manifest.sequences.len() as u64, self.manifest.conditions.len() as u64);
        for (i, e) in self.entries().iter().enumerate() {
            let id = i as u64;
            if e.image_id != id {
                return Err(bad(id, format!("holds image id {}", e.image_id)));
            }
            if e.sequence as u64 >= n_seq || e.condition as u64 >= n_cond {
                return Err(bad(
                    id,
                    format!("sequence {} / condition {} not in the manifest", e.sequence, e.condition),
                ));
            }
            if Split::from_u8(e.split).is_none() || Codec::from_u8(e.codec).is_none() {
                return Err(bad(id, format!("unknown split {} or codec {}", e.split, e.codec)));
            }
            if !(e.easting.is_finite() && e.northing.is_finite() && e.yaw.is_finite()) {
                return Err(bad(
                    id,
                    format!("position ({}, {}) or yaw {} is not finite", e.easting, e.northing, e.yaw),
                ));
            }
            if e.flags & FLAG_NO_PIXELS == 0
                && (e.width == 0 || e.height == 0 || e.width as u64 * e.height as u64 > MAX_IMAGE_PIXELS)
            {
                return Err(bad(id, format!("image size {}x{} (1..={MAX_IMAGE_PIXELS} pixels)", e.width, e.height)));
            }
            let end = e.offset.checked_add(RECORD_HEADER_LEN).and_then(|x| x.checked_add(e.len as u64));
            if e.flags & FLAG_NO_PIXELS == 0 && end.is_none_or(|end| end > self.manifest.images_len) {
                return Err(bad(id, format!("record at {}+{} lies past the end of images.bin", e.offset, e.len)));
            }
        }
        Ok(())
    }

    /// The store directory.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// The manifest.
    pub fn manifest(&self) -> &Manifest {
        &self.manifest
    }

    /// All index entries, in id order, straight from the map.
    pub fn entries(&self) -> &[IndexEntry] {
        let n = self.manifest.image_count as usize;
        bytemuck::cast_slice(&self.index[FILE_HEADER_LEN as usize..][..n * INDEX_ENTRY_LEN as usize])
    }

    /// Number of images.
    pub fn len(&self) -> usize {
        self.manifest.image_count as usize
    }

    /// True when the store holds no image.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The entry of image `id`.
    pub fn entry(&self, id: u64) -> Result<&IndexEntry, RecordError> {
        self.entries().get(id as usize).ok_or(RecordError::OutOfRange { id, count: self.manifest.image_count })
    }

    /// The encoded payload of image `id`, checked (header and CRC32C), borrowed from the map.
    pub fn payload(&self, id: u64) -> Result<&[u8], RecordError> {
        let e = self.entry(id)?;
        let corrupt = |detail: String| RecordError::Corrupt { path: self.dir.join(IMAGES_FILE), id, detail };
        if e.flags & FLAG_NO_PIXELS != 0 {
            return Err(RecordError::Decode {
                path: self.dir.join(IMAGES_FILE),
                id,
                source: Box::new(CodecError::NoPixels),
            });
        }
        let start = e.offset as usize;
        let body = start + RECORD_HEADER_LEN as usize;
        let h: RecordHeader = bytemuck::pod_read_unaligned(&self.images[start..body]);
        if h.magic != RECORD_MAGIC {
            return Err(corrupt(format!("bad record magic {:#010x} at offset {start}", h.magic)));
        }
        if h.len != e.len || h.image_id != id || h.codec != e.codec {
            return Err(corrupt(format!(
                "record header (id {}, {} bytes, codec {}) disagrees with the index (id {id}, {} bytes, codec {})",
                h.image_id, h.len, h.codec, e.len, e.codec
            )));
        }
        let payload = &self.images[body..body + e.len as usize];
        let crc = crc32c::crc32c(payload);
        if crc != h.crc32c {
            return Err(corrupt(format!("payload CRC32C {crc:#010x}, header says {:#010x}", h.crc32c)));
        }
        Ok(payload)
    }

    /// Asks the kernel to start reading the records of `ids` now (madvise WILLNEED on each
    /// record's bytes), so a batch's reads from a cold page cache overlap instead of waiting one
    /// page fault at a time. Advice only: ids out of range and refusals are ignored.
    pub fn will_need(&self, ids: impl IntoIterator<Item = u64>) {
        let entries = self.entries();
        for id in ids {
            if let Some(e) = entries.get(id as usize).filter(|e| e.flags & FLAG_NO_PIXELS == 0) {
                let len = RECORD_HEADER_LEN as usize + e.len as usize;
                if (e.offset as usize).saturating_add(len) <= self.images.len() {
                    let _ = self.images.advise_range(memmap2::Advice::WillNeed, e.offset as usize, len);
                }
            }
        }
    }

    /// Drops the store's image pages from this process's map and, where no other process maps
    /// them, from the page cache (posix_fadvise DONTNEED): the next reads go to the disk, as
    /// on a store larger than memory. For benchmarks of cold reads.
    pub fn evict(&self) -> std::io::Result<()> {
        // SAFETY: a read-only shared file map: dropped pages are read again from the file on
        // the next access, so no reader sees other bytes.
        unsafe { self.images.unchecked_advise(memmap2::UncheckedAdvice::DontNeed) }?;
        let path = self.dir.join(IMAGES_FILE);
        let file = File::open(&path)?;
        // SAFETY: posix_fadvise has no memory preconditions; the descriptor is open.
        let rc =
            unsafe { libc::posix_fadvise(std::os::fd::AsRawFd::as_raw_fd(&file), 0, 0, libc::POSIX_FADV_DONTNEED) };
        if rc != 0 {
            return Err(std::io::Error::from_raw_os_error(rc));
        }
        Ok(())
    }

    /// Bytes of the store's image file resident in the page cache (mincore over this map).
    pub fn resident_bytes(&self) -> u64 {
        // SAFETY: sysconf has no preconditions.
        let page = unsafe { libc::sysconf(libc::_SC_PAGESIZE) }.max(1) as usize;
        let len = self.images.len();
        let mut vec = vec![0u8; len.div_ceil(page)];
        // SAFETY: the map is `len` bytes from a page-aligned address; `vec` holds one byte per page.
        let rc = unsafe { libc::mincore(self.images.as_ptr() as *mut libc::c_void, len, vec.as_mut_ptr()) };
        if rc != 0 {
            return 0;
        }
        vec.iter().filter(|&&b| b & 1 != 0).count() as u64 * page as u64
    }

    /// The payload bytes of image `id` without any check (benchmarks' memcpy baseline only).
    ///
    /// Panics when the store has no pixels or `id` is out of range.
    pub fn payload_unchecked(&self, id: u64) -> &[u8] {
        let e = &self.entries()[id as usize];
        assert!(e.flags & FLAG_NO_PIXELS == 0, "image {id} has no pixels");
        let body = e.offset as usize + RECORD_HEADER_LEN as usize;
        &self.images[body..body + e.len as usize]
    }

    /// Decodes image `id` into HWC RGB u8 at its stored size.
    pub fn decode(&self, id: u64) -> Result<RgbImage, RecordError> {
        let e = self.entry(id)?;
        let mut img = RgbImage::new(e.width as u32, e.height as u32);
        self.decode_into(id, &mut img)?;
        Ok(img)
    }

    /// Decodes image `id` into `out`, which must have the stored size (buffers can be reused).
    pub fn decode_into(&self, id: u64, out: &mut RgbImage) -> Result<(), RecordError> {
        let (w, h) = (out.width, out.height);
        self.decode_to_slice(id, w, h, &mut out.pixels)
    }

    /// Decodes image `id`, which must be `width`×`height`, straight into `out` (HWC RGB u8).
    pub fn decode_to_slice(&self, id: u64, width: u32, height: u32, out: &mut [u8]) -> Result<(), RecordError> {
        let payload = self.payload(id)?;
        let e = self.entry(id)?;
        let codec = Codec::from_u8(e.codec).expect("checked on open");
        codec::decode_to_slice(codec, payload, width, height, out).map_err(|source| RecordError::Decode {
            path: self.dir.join(IMAGES_FILE),
            id,
            source: Box::new(source),
        })
    }

    /// Decodes image `id`, or counts it as skipped and logs why when it is corrupt.
    pub fn decode_lenient(&self, id: u64) -> Option<RgbImage> {
        match self.decode(id) {
            Ok(img) => Some(img),
            Err(err) => {
                self.skipped.fetch_add(1, Ordering::Relaxed);
                tracing::warn!(id, %err, "skipping corrupt record");
                None
            }
        }
    }

    /// How many records [`Store::decode_lenient`] skipped so far.
    pub fn skipped(&self) -> u64 {
        self.skipped.load(Ordering::Relaxed)
    }

    /// Checks every record (header, CRC and, with `decode`, that it decodes); `progress` gets the
    /// number of records done so far, from worker threads.
    pub fn verify(&self, decode: bool, progress: &(dyn Fn(u64) + Sync)) -> VerifyReport {
        let done = AtomicU64::new(0);
        let mut corrupt: Vec<(u64, String)> = (0..self.len())
            .into_par_iter()
            .map(|id| id as u64)
            .with_min_len(256)
            .filter_map(|id| {
                let r = if self.manifest.metadata_only {
                    Ok(())
                } else if decode {
                    self.decode(id).map(|_| ())
                } else {
                    self.payload(id).map(|_| ())
                };
                let n = done.fetch_add(1, Ordering::Relaxed) + 1;
                if n.is_multiple_of(1024) {
                    progress(n);
                }
                r.err().map(|e| (id, e.to_string()))
            })
            .collect();
        corrupt.sort_by_key(|c| c.0);
        progress(self.len() as u64);
        VerifyReport { checked: self.len() as u64, corrupt }
    }

    /// Condition name of an id, or `"?"`.
    pub fn condition_name(&self, id: u8) -> &str {
        self.manifest.conditions.get(id as usize).map(String::as_str).unwrap_or("?")
    }
}

/// # Safety
/// The file must not be truncated or modified while the map lives.
unsafe fn map(path: &Path) -> Result<Mmap, StoreOpenError> {
    let file = File::open(path).map_err(|source| StoreOpenError::Io { path: path.to_path_buf(), source })?;
    // SAFETY: forwarded to the caller.
    unsafe { Mmap::map(&file) }.map_err(|source| StoreOpenError::Io { path: path.to_path_buf(), source })
}

fn check_header(path: &Path, map: &[u8], magic: [u8; 8], unit: u32) -> Result<(), StoreOpenError> {
    if map.len() < FILE_HEADER_LEN as usize {
        return Err(StoreOpenError::Truncated {
            path: path.to_path_buf(),
            expected: FILE_HEADER_LEN,
            actual: map.len() as u64,
        });
    }
    let h: FileHeader = bytemuck::pod_read_unaligned(&map[..FILE_HEADER_LEN as usize]);
    if h.magic != magic {
        return Err(StoreOpenError::BadHeader {
            path: path.to_path_buf(),
            detail: "not a quarry store file (bad magic)".into(),
        });
    }
    if h.version != FORMAT_VERSION {
        return Err(StoreOpenError::Version { path: path.to_path_buf(), found: h.version });
    }
    if h.unit_size != unit {
        return Err(StoreOpenError::BadHeader {
            path: path.to_path_buf(),
            detail: format!("unit size {} where this version uses {unit}", h.unit_size),
        });
    }
    Ok(())
}
