//! The image store every quarry process reads: a directory that any number of processes open
//! read-only at once, with no parsing on open beyond a checksum of the index.
//!
//! # Layout
//! - `manifest.toml` ([`Manifest`]): format version, counts, frame, sequences, conditions, the
//!   index checksum. Written last: it is the commit point.
//! - `index.bin`: a header then fixed-size [`IndexEntry`]s (64 bytes), used in place from the map.
//! - `images.bin`: a header then append-only records ([`RecordHeader`] + payload, 64-byte aligned)
//!   handed out as `&[u8]` straight from the map.
//!
//! Modules: [`format`] (binary layout), [`manifest`], [`codec`] (JPEG / PNG / raw+zstd, decoded
//! pixels are HWC RGB u8), [`writer`] (atomic, resumable builds), [`reader`] (open, read, verify).

pub mod codec;
pub mod format;
pub mod manifest;
pub mod reader;
pub mod writer;

pub use codec::{CodecError, EncodeOptions, RgbImage};
pub use format::{Codec, IndexEntry, Split};
pub use manifest::{Frame, Manifest, SequenceInfo};
pub use reader::{RecordError, Store, StoreOpenError, VerifyReport};
pub use writer::{BuildOptions, ImageMeta, ManifestParts, StoreBuildError, StoreBuilder};

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::Path;

    fn image(i: u64) -> RgbImage {
        let mut img = RgbImage::new(20, 10);
        for (k, p) in img.pixels.iter_mut().enumerate() {
            *p = ((k as u64 * 7 + i * 13) % 251) as u8;
        }
        img
    }

    fn meta(i: u64) -> ImageMeta {
        ImageMeta {
            easting: i as f64 * 1.5,
            northing: -(i as f64),
            yaw: 0.1 * i as f64,
            timestamp_us: i as i64 * 1000,
            sequence: (i % 2) as u32,
            condition: (i % 3) as u8,
            split: Split::ALL[(i % 5) as usize],
            width: 20,
            height: 10,
        }
    }

    fn parts() -> ManifestParts {
        ManifestParts {
            frame: Frame { kind: "local".into(), zone: String::new() },
            conditions: vec!["overcast".into(), "night".into(), "snow".into()],
            sequences: (0..2)
                .map(|k| SequenceInfo { name: format!("seq{k}"), conditions: vec![], date: String::new() })
                .collect(),
            mining: None,
        }
    }

    fn opts(codec: Codec) -> BuildOptions {
        BuildOptions {
            encode: EncodeOptions { codec, ..Default::default() },
            metadata_only: false,
            source: "test".into(),
        }
    }

    fn build(dir: &Path, n: u64, codec: Codec) {
        let mut b = StoreBuilder::create(dir, opts(codec)).unwrap();
        for i in 0..n {
            let bytes = codec::encode(&image(i), &b.options().encode).unwrap();
            b.push(&meta(i), Some(&bytes)).unwrap();
        }
        b.finish(parts()).unwrap();
    }

    fn open(dir: &Path) -> Result<Store, StoreOpenError> {
        // SAFETY: test directories are private to the test and never modified while open.
        unsafe { Store::open(dir) }
    }

    #[test]
    fn round_trip_lossless_codecs() {
        for codec in [Codec::Png, Codec::RawZstd] {
            let tmp = tempfile::tempdir().unwrap();
            let dir = tmp.path().join("s");
            build(&dir, 17, codec);
            let s = open(&dir).unwrap();
            assert_eq!(s.len(), 17);
            for i in 0..17 {
                assert_eq!(s.decode(i).unwrap(), image(i));
                let e = s.entry(i).unwrap();
                let m = meta(i);
                assert_eq!(
                    (e.easting, e.northing, e.yaw, e.timestamp_us),
                    (m.easting, m.northing, m.yaw, m.timestamp_us)
                );
                assert_eq!((e.sequence, e.condition, e.split), (m.sequence, m.condition, m.split as u8));
                assert_eq!(e.offset % format::RECORD_ALIGN, 0);
            }
            assert!(s.verify(true, &|_| {}).corrupt.is_empty());
        }
    }

    #[test]
    fn metadata_only_store_has_positions_and_no_pixels() {
        let tmp = tempfile::tempdir().unwrap();
        let dir = tmp.path().join("m");
        let mut b = StoreBuilder::create(&dir, BuildOptions { metadata_only: true, ..opts(Codec::Jpeg) }).unwrap();
        for i in 0..100 {
            b.push(&meta(i), None).unwrap();
        }
        assert!(b.push(&meta(100), Some(&[1, 2])).is_err());
        b.finish(parts()).unwrap();
        let s = open(&dir).unwrap();
        assert!(s.manifest().metadata_only);
        assert_eq!(s.entries()[42].easting, 63.0);
        assert!(
            matches!(s.decode(3), Err(RecordError::Decode { source, .. }) if matches!(*source, CodecError::NoPixels))
        );
    }

    #[test]
    fn corrupt_payload_is_reported_by_id_and_skipped() {
        let tmp = tempfile::tempdir().unwrap();
        let dir = tmp.path().join("s");
        build(&dir, 10, Codec::Png);
        let path = dir.join(manifest::IMAGES_FILE);
        let mut bytes = std::fs::read(&path).unwrap();
        let e = open(&dir).unwrap().entries()[4];
        bytes[e.offset as usize + 30] ^= 0xff;
        std::fs::write(&path, &bytes).unwrap();
        let s = open(&dir).unwrap();
        let err = s.decode(4).unwrap_err().to_string();
        assert!(err.contains("record 4") && err.contains("CRC32C"), "{err}");
        let report = s.verify(true, &|_| {});
        assert_eq!(report.corrupt.iter().map(|c| c.0).collect::<Vec<_>>(), vec![4]);
        assert!(s.decode_lenient(4).is_none());
        assert!(s.decode_lenient(5).is_some());
        assert_eq!(s.skipped(), 1);
    }

    #[test]
    fn truncation_and_bad_manifest_are_clear_errors() {
        let tmp = tempfile::tempdir().unwrap();
        let dir = tmp.path().join("s");
        build(&dir, 10, Codec::RawZstd);
        let images = dir.join(manifest::IMAGES_FILE);
        let full = std::fs::read(&images).unwrap();
        std::fs::write(&images, &full[..full.len() - 100]).unwrap();
        let err = open(&dir).err().unwrap().to_string();
        assert!(err.contains("images.bin is truncated"), "{err}");
        std::fs::write(&images, &full).unwrap();

        let index = dir.join(manifest::INDEX_FILE);
        let full = std::fs::read(&index).unwrap();
        std::fs::write(&index, &full[..full.len() - 64]).unwrap();
        let err = open(&dir).err().unwrap().to_string();
        assert!(err.contains("index.bin is truncated"), "{err}");
        let mut flipped = full.clone();
        flipped[64 + 3] ^= 1;
        std::fs::write(&index, &flipped).unwrap();
        assert!(matches!(open(&dir), Err(StoreOpenError::IndexChecksum { .. })));
        std::fs::write(&index, &full).unwrap();

        let m = dir.join(manifest::MANIFEST_FILE);
        let text = std::fs::read_to_string(&m).unwrap();
        std::fs::write(&m, text.replace("image_count", "image_cnt")).unwrap();
        let err = open(&dir).err().unwrap().to_string();
        assert!(err.contains("manifest.toml is not a valid manifest"), "{err}");
        std::fs::write(&m, text).unwrap();
        assert!(open(&dir).is_ok());
    }

    #[test]
    fn killed_build_keeps_previous_store_and_resumes() {
        let tmp = tempfile::tempdir().unwrap();
        let dir = tmp.path().join("s");
        build(&dir, 5, Codec::Png);
        // A second build, killed after 7 images (dropped without finish, the last entry half-written).
        let mut b = StoreBuilder::create(&dir, opts(Codec::Png)).unwrap();
        for i in 0..7 {
            b.push(&meta(i), Some(&codec::encode(&image(i), &b.options().encode).unwrap())).unwrap();
        }
        b.checkpoint().unwrap();
        drop(b);
        let idx = writer::staging_dir(&dir).join(manifest::INDEX_FILE);
        let len = std::fs::metadata(&idx).unwrap().len();
        std::fs::OpenOptions::new().write(true).open(&idx).unwrap().set_len(len - 10).unwrap();
        assert_eq!(open(&dir).unwrap().len(), 5, "previous store intact");

        let mut b = StoreBuilder::resume(&dir, opts(Codec::Png)).unwrap();
        assert_eq!(b.len(), 6, "the torn 7th entry is dropped");
        assert!(StoreBuilder::resume(&dir, opts(Codec::Jpeg)).is_err(), "other options are refused");
        for i in b.len()..12 {
            b.push(&meta(i), Some(&codec::encode(&image(i), &b.options().encode).unwrap())).unwrap();
        }
        b.finish(parts()).unwrap();
        let s = open(&dir).unwrap();
        assert_eq!(s.len(), 12);
        assert!(s.verify(true, &|_| {}).corrupt.is_empty());
        assert_eq!(s.decode(11).unwrap(), image(11));
        assert!(!writer::staging_dir(&dir).exists());
    }

    #[test]
    fn refuses_to_replace_a_foreign_directory() {
        let tmp = tempfile::tempdir().unwrap();
        std::fs::write(tmp.path().join("precious.txt"), "x").unwrap();
        let err = StoreBuilder::create(tmp.path(), opts(Codec::Png)).err().unwrap();
        assert!(matches!(err, StoreBuildError::NotAStore { .. }));
        assert!(tmp.path().join("precious.txt").exists());
    }

    #[test]
    fn concurrent_readers_see_the_same_bytes() {
        let tmp = tempfile::tempdir().unwrap();
        let dir = tmp.path().join("s");
        build(&dir, 40, Codec::RawZstd);
        std::thread::scope(|scope| {
            for t in 0..4u64 {
                let dir = dir.clone();
                scope.spawn(move || {
                    let s = open(&dir).unwrap();
                    for k in 0..200 {
                        let id = (k * 7 + t) % 40;
                        assert_eq!(s.decode(id).unwrap(), image(id));
                    }
                });
            }
        });
    }
}
