//! Building a store: append records into a staging directory, then commit it atomically.
//!
//! The build writes into `<target>.partial/`. Committing fsyncs the data, writes the manifest
//! last, and swaps the staging directory with the target in one `renameat2(RENAME_EXCHANGE)`, so a
//! reader always sees either the previous complete store or the new one. A killed build leaves its
//! staging directory behind; [`StoreBuilder::resume`] continues it from the last whole record.

use std::fs::{self, File, OpenOptions};
use std::io::{BufWriter, Read, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::codec::EncodeOptions;
use crate::format::*;
use crate::manifest::*;

/// Options fixed for the whole build (checked again on resume).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BuildOptions {
    /// Encoder for records.
    pub encode: EncodeOptions,
    /// Positions only, no pixel records.
    pub metadata_only: bool,
    /// Provenance string stored in the manifest (tool, preset, seed, ...).
    pub source: String,
}

/// Per-image metadata handed to [`StoreBuilder::push`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ImageMeta {
    /// Easting, metres.
    pub easting: f64,
    /// Northing, metres.
    pub northing: f64,
    /// Heading, radians.
    pub yaw: f64,
    /// Capture time, µs.
    pub timestamp_us: i64,
    /// Sequence id.
    pub sequence: u32,
    /// Condition id.
    pub condition: u8,
    /// Split.
    pub split: Split,
    /// Decoded width.
    pub width: u16,
    /// Decoded height.
    pub height: u16,
}

/// The parts of the manifest only the caller knows.
#[derive(Clone, Debug)]
pub struct ManifestParts {
    /// Coordinate frame.
    pub frame: Frame,
    /// Condition names by id.
    pub conditions: Vec<String>,
    /// Sequences by id.
    pub sequences: Vec<SequenceInfo>,
    /// The dataset's default mining radii (None: the paper's outdoor ones).
    pub mining: Option<crate::manifest::MiningRadii>,
}

/// Why a build step failed.
#[derive(Debug, thiserror::Error)]
pub enum StoreBuildError {
    /// A file operation failed (disk full, permissions, ...).
    #[error("{op} {path}: {source} (the previous store, if any, is untouched; free space or fix permissions and rerun with --resume)")]
    Io {
        /// What was being done.
        op: &'static str,
        /// File involved.
        path: PathBuf,
        /// OS error.
        source: std::io::Error,
    },
    /// The target exists but is not a store; quarry will not replace it.
    #[error("{path} exists and is not a quarry store (no {MANIFEST_FILE}); choose another output directory")]
    NotAStore {
        /// Target directory.
        path: PathBuf,
    },
    /// The interrupted build used other options.
    #[error("cannot resume {path}: {detail}; rerun without --resume to start over")]
    ResumeMismatch {
        /// Staging directory.
        path: PathBuf,
        /// What differs.
        detail: String,
    },
    /// An entry is invalid (e.g. pixels given to a metadata-only build or a reference out of range).
    #[error("image {id}: {detail}")]
    BadImage {
        /// Image id being pushed.
        id: u64,
        /// What is wrong.
        detail: String,
    },
}

const JOURNAL_FILE: &str = "build.toml";

fn io<'a>(op: &'static str, path: &'a Path) -> impl FnOnce(std::io::Error) -> StoreBuildError + 'a {
    move |source| StoreBuildError::Io { op, path: path.to_path_buf(), source }
}

/// The staging directory for a target: `<target>.partial` beside it.
pub fn staging_dir(target: &Path) -> PathBuf {
    let mut name = target.file_name().map(|n| n.to_os_string()).unwrap_or_else(|| "store".into());
    name.push(".partial");
    target.with_file_name(name)
}

/// Appends images to a staging directory and commits it as a store.
pub struct StoreBuilder {
    target: PathBuf,
    staging: PathBuf,
    images: BufWriter<File>,
    index: BufWriter<File>,
    /// Bytes of `images.bin` written so far (header included); the next record goes here.
    images_len: u64,
    /// Entries written so far; equals the next image id.
    count: u64,
    /// Running CRC32C of the index entries, so committing needs no re-read.
    index_crc: u32,
    opts: BuildOptions,
}

impl StoreBuilder {
    /// Starts a fresh build of `target` (a previous interrupted build of it is discarded).
    pub fn create(target: &Path, opts: BuildOptions) -> Result<Self, StoreBuildError> {
        check_target(target)?;
        let staging = staging_dir(target);
        if staging.exists() {
            fs::remove_dir_all(&staging).map_err(io("remove stale staging directory", &staging))?;
        }
        fs::create_dir_all(&staging).map_err(io("create staging directory", &staging))?;
        let journal = staging.join(JOURNAL_FILE);
        let text = toml::to_string(&opts).expect("BuildOptions serialises");
        fs::write(&journal, text).map_err(io("write", &journal))?;
        let mut images = BufWriter::with_capacity(1 << 20, create_file(&staging.join(IMAGES_FILE))?);
        let mut index = BufWriter::with_capacity(1 << 20, create_file(&staging.join(INDEX_FILE))?);
        let path = staging.join(IMAGES_FILE);
        images
            .write_all(bytemuck::bytes_of(&FileHeader::new(IMAGES_MAGIC, RECORD_ALIGN as u32)))
            .map_err(io("write", &path))?;
        let path = staging.join(INDEX_FILE);
        index
            .write_all(bytemuck::bytes_of(&FileHeader::new(INDEX_MAGIC, INDEX_ENTRY_LEN as u32)))
            .map_err(io("write", &path))?;
        Ok(Self {
            target: target.to_path_buf(),
            staging,
            images,
            index,
            images_len: FILE_HEADER_LEN,
            count: 0,
            index_crc: 0,
            opts,
        })
    }

    /// Continues an interrupted build of `target` from its last whole record, or starts a fresh
    /// one when there is nothing to resume. [`StoreBuilder::len`] says how many images are kept.
    pub fn resume(target: &Path, opts: BuildOptions) -> Result<Self, StoreBuildError> {
        let staging = staging_dir(target);
        let journal = staging.join(JOURNAL_FILE);
        let Ok(text) = fs::read_to_string(&journal) else {
            return Self::create(target, opts);
        };
        check_target(target)?;
        let old: BuildOptions = toml::from_str(&text).map_err(|e| StoreBuildError::ResumeMismatch {
            path: staging.clone(),
            detail: format!("{JOURNAL_FILE} is unreadable ({e})"),
        })?;
        if old != opts {
            return Err(StoreBuildError::ResumeMismatch {
                path: staging,
                detail: format!("it was started with {old:?}, now {opts:?}"),
            });
        }
        let images_path = staging.join(IMAGES_FILE);
        let index_path = staging.join(INDEX_FILE);
        let mut images_file = open_rw(&images_path)?;
        let mut index_file = open_rw(&index_path)?;
        let mut index_bytes = Vec::new();
        index_file.read_to_end(&mut index_bytes).map_err(io("read", &index_path))?;
        let images_size = images_file.metadata().map_err(io("stat", &images_path))?.len();
        if index_bytes.len() < FILE_HEADER_LEN as usize || images_size < FILE_HEADER_LEN {
            return Self::create(target, opts);
        }
        let whole = (index_bytes.len() - FILE_HEADER_LEN as usize) / INDEX_ENTRY_LEN as usize;
        let entries: Vec<IndexEntry> = index_bytes[FILE_HEADER_LEN as usize..][..whole * INDEX_ENTRY_LEN as usize]
            .chunks_exact(INDEX_ENTRY_LEN as usize)
            .map(bytemuck::pod_read_unaligned)
            .collect();
        // Keep the longest prefix whose records are complete and intact. Index and record writes are
        // buffered separately, so a kill can leave entries whose record never reached the file.
        let mut keep = 0usize;
        let mut end = FILE_HEADER_LEN;
        for (i, e) in entries.iter().enumerate() {
            if e.image_id != i as u64 {
                break;
            }
            if e.flags & FLAG_NO_PIXELS == 0 {
                let rec_end = e.offset + RECORD_HEADER_LEN + e.len as u64;
                if e.offset != end || rec_end > images_size || !record_ok(&mut images_file, e) {
                    break;
                }
                end = align_up(rec_end);
            }
            keep = i + 1;
        }
        let index_len = FILE_HEADER_LEN + keep as u64 * INDEX_ENTRY_LEN;
        index_file.set_len(index_len).map_err(io("truncate", &index_path))?;
        images_file.set_len(end).map_err(io("truncate", &images_path))?;
        index_file.seek(SeekFrom::End(0)).map_err(io("seek", &index_path))?;
        images_file.seek(SeekFrom::End(0)).map_err(io("seek", &images_path))?;
        let crc = crc32c::crc32c(bytemuck::cast_slice(&entries[..keep]));
        tracing::info!(kept = keep, dropped = entries.len() - keep, staging = %staging.display(), "resuming build");
        Ok(Self {
            target: target.to_path_buf(),
            staging,
            images: BufWriter::with_capacity(1 << 20, images_file),
            index: BufWriter::with_capacity(1 << 20, index_file),
            images_len: end,
            count: keep as u64,
            index_crc: crc,
            opts,
        })
    }

    /// Number of images written so far (the id the next push gets).
    pub fn len(&self) -> u64 {
        self.count
    }

    /// True when no image has been written.
    pub fn is_empty(&self) -> bool {
        self.count == 0
    }

    /// The options of this build.
    pub fn options(&self) -> &BuildOptions {
        &self.opts
    }

    /// Appends one image: its encoded payload (None for metadata-only builds) and metadata.
    pub fn push(&mut self, meta: &ImageMeta, payload: Option<&[u8]>) -> Result<u64, StoreBuildError> {
        let id = self.count;
        let (offset, len, codec, flags) = match (payload, self.opts.metadata_only) {
            (None, true) => (0, 0, Codec::None, FLAG_NO_PIXELS),
            (Some(p), false) => {
                let len = u32::try_from(p.len())
                    .map_err(|_| StoreBuildError::BadImage { id, detail: format!("payload of {} bytes", p.len()) })?;
                let header = RecordHeader {
                    magic: RECORD_MAGIC,
                    len,
                    crc32c: crc32c::crc32c(p),
                    codec: self.opts.encode.codec as u8,
                    reserved: [0; 3],
                    image_id: id,
                };
                let path = self.staging.join(IMAGES_FILE);
                let offset = self.images_len;
                let end = offset + RECORD_HEADER_LEN + p.len() as u64;
                let pad = (align_up(end) - end) as usize;
                self.images.write_all(bytemuck::bytes_of(&header)).map_err(io("write", &path))?;
                self.images.write_all(p).map_err(io("write", &path))?;
                self.images.write_all(&[0u8; RECORD_ALIGN as usize][..pad]).map_err(io("write", &path))?;
                self.images_len = align_up(end);
                (offset, len, self.opts.encode.codec, 0)
            }
            (Some(_), true) => {
                return Err(StoreBuildError::BadImage { id, detail: "pixels given to a metadata-only build".into() })
            }
            (None, false) => return Err(StoreBuildError::BadImage { id, detail: "no pixels given".into() }),
        };
        let entry = IndexEntry {
            easting: meta.easting,
            northing: meta.northing,
            yaw: meta.yaw,
            timestamp_us: meta.timestamp_us,
            image_id: id,
            offset,
            len,
            sequence: meta.sequence,
            width: meta.width,
            height: meta.height,
            condition: meta.condition,
            codec: codec as u8,
            split: meta.split as u8,
            flags,
        };
        let path = self.staging.join(INDEX_FILE);
        self.index.write_all(bytemuck::bytes_of(&entry)).map_err(io("write", &path))?;
        self.index_crc = crc32c::crc32c_append(self.index_crc, bytemuck::bytes_of(&entry));
        self.count += 1;
        Ok(id)
    }

    /// Flushes buffered records to the OS, so a killed build can resume from here.
    pub fn checkpoint(&mut self) -> Result<(), StoreBuildError> {
        let p = self.staging.join(IMAGES_FILE);
        self.images.flush().map_err(io("write", &p))?;
        let p = self.staging.join(INDEX_FILE);
        self.index.flush().map_err(io("write", &p))
    }

    /// Makes the build durable and replaces the target with it atomically; returns the manifest.
    pub fn finish(mut self, parts: ManifestParts) -> Result<Manifest, StoreBuildError> {
        self.checkpoint()?;
        let images_path = self.staging.join(IMAGES_FILE);
        let index_path = self.staging.join(INDEX_FILE);
        self.images.get_ref().sync_all().map_err(io("fsync", &images_path))?;
        self.index.get_ref().sync_all().map_err(io("fsync", &index_path))?;
        let manifest = Manifest {
            format_version: FORMAT_VERSION,
            image_count: self.count,
            images_len: self.images_len,
            index_len: FILE_HEADER_LEN + self.count * INDEX_ENTRY_LEN,
            index_crc32c: self.index_crc,
            metadata_only: self.opts.metadata_only,
            pixel_layout: PIXEL_LAYOUT.to_string(),
            codec: if self.opts.metadata_only { Codec::None } else { self.opts.encode.codec },
            frame: parts.frame,
            conditions: parts.conditions,
            sequences: parts.sequences,
            source: self.opts.source.clone(),
            mining: parts.mining,
        };
        let text = toml::to_string(&manifest).expect("Manifest serialises");
        write_atomic(&self.staging.join(MANIFEST_FILE), text.as_bytes())?;
        let journal = self.staging.join(JOURNAL_FILE);
        fs::remove_file(&journal).map_err(io("remove", &journal))?;
        sync_dir(&self.staging)?;
        drop(self.images);
        drop(self.index);
        commit_dir(&self.staging, &self.target)?;
        Ok(manifest)
    }
}

fn check_target(target: &Path) -> Result<(), StoreBuildError> {
    if target.exists() {
        let empty = fs::read_dir(target).map_err(io("read directory", target))?.next().is_none();
        if !empty && !target.join(MANIFEST_FILE).exists() {
            return Err(StoreBuildError::NotAStore { path: target.to_path_buf() });
        }
    }
    Ok(())
}

fn create_file(path: &Path) -> Result<File, StoreBuildError> {
    File::create(path).map_err(io("create", path))
}

fn open_rw(path: &Path) -> Result<File, StoreBuildError> {
    OpenOptions::new().read(true).write(true).open(path).map_err(io("open", path))
}

fn record_ok(file: &mut File, e: &IndexEntry) -> bool {
    let mut buf = vec![0u8; RECORD_HEADER_LEN as usize + e.len as usize];
    if file.seek(SeekFrom::Start(e.offset)).is_err() || file.read_exact(&mut buf).is_err() {
        return false;
    }
    let h: RecordHeader = bytemuck::pod_read_unaligned(&buf[..RECORD_HEADER_LEN as usize]);
    h.magic == RECORD_MAGIC
        && h.len == e.len
        && h.image_id == e.image_id
        && h.crc32c == crc32c::crc32c(&buf[RECORD_HEADER_LEN as usize..])
}

/// Writes `bytes` to `path` via a temporary file, fsync and rename, so `path` is never half-written.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), StoreBuildError> {
    let mut tmp_name = path.file_name().expect("a file path").to_os_string();
    tmp_name.push(".tmp");
    let tmp = path.with_file_name(tmp_name);
    let mut f = File::create(&tmp).map_err(io("create", &tmp))?;
    f.write_all(bytes).map_err(io("write", &tmp))?;
    f.sync_all().map_err(io("fsync", &tmp))?;
    fs::rename(&tmp, path).map_err(io("rename into place", path))?;
    if let Some(dir) = path.parent() {
        sync_dir(dir)?;
    }
    Ok(())
}

fn sync_dir(dir: &Path) -> Result<(), StoreBuildError> {
    let dir = if dir.as_os_str().is_empty() { Path::new(".") } else { dir };
    File::open(dir).and_then(|d| d.sync_all()).map_err(io("fsync directory", dir))
}

/// Puts `staging` in place of `target` atomically, then deletes what was there before.
fn commit_dir(staging: &Path, target: &Path) -> Result<(), StoreBuildError> {
    if target.exists() {
        exchange(staging, target).map_err(io("swap the new store into place", target))?;
        // `staging` now holds the previous store, no longer referenced by anyone opening `target`.
        fs::remove_dir_all(staging).map_err(io("remove the previous store", staging))?;
    } else {
        fs::rename(staging, target).map_err(io("rename the new store into place", target))?;
    }
    sync_dir(target.parent().unwrap_or(Path::new(".")))
}

#[cfg(target_os = "linux")]
fn exchange(a: &Path, b: &Path) -> std::io::Result<()> {
    use std::ffi::CString;
    use std::os::unix::ffi::OsStrExt;
    let ca = CString::new(a.as_os_str().as_bytes())?;
    let cb = CString::new(b.as_os_str().as_bytes())?;
    // SAFETY: both pointers are valid NUL-terminated paths for the duration of the call.
    let rc =
        unsafe { libc::renameat2(libc::AT_FDCWD, ca.as_ptr(), libc::AT_FDCWD, cb.as_ptr(), libc::RENAME_EXCHANGE) };
    if rc == 0 {
        Ok(())
    } else {
        Err(std::io::Error::last_os_error())
    }
}

#[cfg(not(target_os = "linux"))]
fn exchange(a: &Path, b: &Path) -> std::io::Result<()> {
    // Without an atomic exchange: move the old store aside first; a crash in between leaves it
    // beside the target as `<target>.old`.
    let old = b.with_extension("old");
    fs::rename(b, &old)?;
    fs::rename(a, b)?;
    fs::rename(&old, a)
}
