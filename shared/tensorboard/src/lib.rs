//! TensorBoard scalars beside `metrics.jsonl`: event files that `tensorboard --logdir runs/`
//! reads. The record framing and the protobuf messages come from the `tfrecord` crate; this
//! crate names the file the way TensorBoard expects and maps quarry's metrics records to tags.
//!
//! # Layout
//! - [`ScalarWriter`]: one event file, scalars by tag and step.
//! - [`METRICS_TAGS`]: which field of a launcher metrics record becomes which tag.

use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

/// An event file could not be created or written.
#[derive(Debug, thiserror::Error)]
pub enum TensorBoardError {
    /// Creating the directory or the file failed.
    #[error("creating the TensorBoard event file {path}: {source}")]
    Create {
        /// The file.
        path: PathBuf,
        /// Why.
        source: std::io::Error,
    },
    /// Writing or flushing an event failed (a full disk, a removed directory).
    #[error("writing the TensorBoard event file {path}: {detail}")]
    Write {
        /// The file.
        path: PathBuf,
        /// Why.
        detail: String,
    },
}

/// Launcher metrics fields and the TensorBoard tags they are written under. The prefix before
/// the `/` is the section TensorBoard groups the charts by.
pub const METRICS_TAGS: &[(&str, &str)] = &[
    ("loss", "train/loss"),
    ("lr", "train/lr"),
    ("tuples_per_s", "pipeline/tuples_per_s"),
    ("input_stall", "pipeline/input_stall"),
    ("restarts", "pipeline/restarts"),
    ("hard_fallback", "mining/hard_fallback"),
    ("trained_row_age_p50", "mining/trained_row_age_p50_steps"),
    ("trained_row_age_p99", "mining/trained_row_age_p99_steps"),
    ("trained_row_age_max", "mining/trained_row_age_max_steps"),
    ("miner_lead_steps", "mining/lead_steps"),
    ("cache_rows", "cache/rows"),
    ("cache_fresh_rows", "cache/fresh_rows"),
    ("cache_age_mean", "cache/age_mean_steps"),
    ("cache_age_p50", "cache/age_p50_steps"),
    ("cache_age_p99", "cache/age_p99_steps"),
    ("cache_age_max", "cache/age_max_steps"),
    ("refresh_rows_per_s", "cache/refresh_rows_per_s"),
];

/// Writes scalars to one TensorBoard event file.
pub struct ScalarWriter {
    events: tfrecord::EventWriter<BufWriter<File>>,
    path: PathBuf,
}

impl ScalarWriter {
    /// Creates `dir/events.out.tfevents.<unix seconds>.<host>.<pid>.quarry` (TensorBoard's
    /// naming; a new file per writer, so a resumed run's events go beside the earlier ones and
    /// nothing already written is touched).
    pub fn create(dir: &Path) -> Result<Self, TensorBoardError> {
        let secs = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_secs());
        let host = std::fs::read_to_string("/proc/sys/kernel/hostname").unwrap_or_default();
        let name = format!("events.out.tfevents.{secs}.{}.{}.quarry", host.trim(), std::process::id());
        let path = dir.join(name);
        let create = |source| TensorBoardError::Create { path: path.clone(), source };
        std::fs::create_dir_all(dir).map_err(create)?;
        let file = File::create(&path).map_err(create)?;
        let config = tfrecord::EventWriterConfig { auto_flush: false };
        let events = tfrecord::EventWriter::from_writer(BufWriter::new(file), config)
            .map_err(|e| TensorBoardError::Write { path: path.clone(), detail: e.to_string() })?;
        Ok(Self { events, path })
    }

    /// Like [`ScalarWriter::create`], after removing the event files already in `dir` (an
    /// earlier run's or an earlier evaluation's), so TensorBoard shows this one's steps alone.
    pub fn create_fresh(dir: &Path) -> Result<Self, TensorBoardError> {
        for entry in std::fs::read_dir(dir).into_iter().flatten().flatten() {
            if entry.file_name().to_string_lossy().starts_with("events.out.tfevents.") {
                std::fs::remove_file(entry.path())
                    .map_err(|source| TensorBoardError::Create { path: entry.path(), source })?;
            }
        }
        Self::create(dir)
    }

    /// The event file.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Adds `value` under `tag` at `step` (buffered until [`ScalarWriter::flush`]).
    pub fn scalar(&mut self, tag: &str, step: u64, value: f64) -> Result<(), TensorBoardError> {
        self.events
            .write_scalar(tag, step as i64, value as f32)
            .map_err(|e| TensorBoardError::Write { path: self.path.clone(), detail: e.to_string() })
    }

    /// Writes the [`METRICS_TAGS`] fields of one launcher metrics record (numbers only: a
    /// field that is null, such as the loss before the first step, is left out), then flushes.
    pub fn metrics_record(&mut self, record: &serde_json::Value) -> Result<(), TensorBoardError> {
        let step = record["step"].as_u64().unwrap_or(0);
        for &(field, tag) in METRICS_TAGS {
            if let Some(v) = record[field].as_f64() {
                self.scalar(tag, step, v)?;
            }
        }
        self.flush()
    }

    /// Writes what is buffered to the file.
    pub fn flush(&mut self) -> Result<(), TensorBoardError> {
        self.events.flush().map_err(|e| TensorBoardError::Write { path: self.path.clone(), detail: e.to_string() })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Reads back a TFRecord file's records: u64 length, masked CRC of the length, data,
    /// masked CRC of the data (TensorFlow's framing), checking both CRCs.
    fn records(path: &Path) -> Vec<Vec<u8>> {
        let bytes = std::fs::read(path).unwrap();
        let mask = |c: u32| c.rotate_right(15).wrapping_add(0xa282_ead8);
        let mut out = Vec::new();
        let mut at = 0;
        while at < bytes.len() {
            let len = u64::from_le_bytes(bytes[at..at + 8].try_into().unwrap()) as usize;
            let len_crc = u32::from_le_bytes(bytes[at + 8..at + 12].try_into().unwrap());
            assert_eq!(len_crc, mask(crc32c(&bytes[at..at + 8])));
            let data = &bytes[at + 12..at + 12 + len];
            let data_crc = u32::from_le_bytes(bytes[at + 12 + len..at + 16 + len].try_into().unwrap());
            assert_eq!(data_crc, mask(crc32c(data)));
            out.push(data.to_vec());
            at += 16 + len;
        }
        out
    }

    fn crc32c(data: &[u8]) -> u32 {
        let mut crc = !0u32;
        for &b in data {
            crc ^= b as u32;
            for _ in 0..8 {
                crc = if crc & 1 != 0 { (crc >> 1) ^ 0x82f6_3b78 } else { crc >> 1 };
            }
        }
        !crc
    }

    #[test]
    fn a_metrics_record_becomes_framed_scalar_events_and_nulls_are_left_out() {
        let dir = tempfile::tempdir().unwrap();
        let mut w = ScalarWriter::create(&dir.path().join("run")).unwrap();
        let name = w.path().file_name().unwrap().to_string_lossy().to_string();
        assert!(name.starts_with("events.out.tfevents."), "{name}");
        let record = serde_json::json!({ "step": 7, "loss": 0.25, "lr": null, "tuples_per_s": 3.5, "cache_rows": 100 });
        w.metrics_record(&record).unwrap();
        let recs = records(w.path());
        assert_eq!(recs.len(), 3, "loss, tuples/s and cache rows; lr is null");
        let text: Vec<String> = recs.iter().map(|r| String::from_utf8_lossy(r).to_string()).collect();
        assert!(text[0].contains("train/loss") && text[1].contains("pipeline/tuples_per_s"));
        assert!(text[2].contains("cache/rows"));
        // The float 0.25 is in the first event's bytes (protobuf fixed32, little-endian).
        assert!(recs[0].windows(4).any(|b| b == 0.25f32.to_le_bytes()));
    }

    #[test]
    fn a_fresh_writer_replaces_the_earlier_event_files_and_a_plain_one_keeps_them() {
        let dir = tempfile::tempdir().unwrap();
        let count = || std::fs::read_dir(dir.path()).unwrap().count();
        std::fs::write(dir.path().join("events.out.tfevents.1.old"), b"").unwrap();
        std::fs::write(dir.path().join("metrics.jsonl"), b"{}").unwrap();
        let a = ScalarWriter::create(dir.path()).unwrap();
        drop(a);
        assert_eq!(count(), 3);
        std::thread::sleep(std::time::Duration::from_millis(5));
        let b = ScalarWriter::create_fresh(dir.path()).unwrap();
        let left: Vec<_> = std::fs::read_dir(dir.path()).unwrap().map(|e| e.unwrap().path()).collect();
        assert_eq!(left.len(), 2, "{left:?}");
        assert!(left.iter().any(|p| p == b.path()) && dir.path().join("metrics.jsonl").exists());
    }

    #[test]
    fn a_directory_that_cannot_be_made_is_named_in_the_error() {
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("a-file");
        std::fs::write(&file, b"x").unwrap();
        let e = ScalarWriter::create(&file.join("sub")).err().expect("cannot create under a file");
        assert!(e.to_string().contains("a-file"), "{e}");
    }
}
