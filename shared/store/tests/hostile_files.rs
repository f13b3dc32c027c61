//! Mutated and random store files never crash a reader: `Store::open`, `verify` and decoding
//! end with a value or an error naming the file (and the record or field), never a panic or an
//! abort. The committed v1 fixture is the starting point; each case copies it and damages one
//! file — flipped bytes, a truncation, or index entries rewritten with a matching checksum so
//! the deeper checks (ids, positions, offsets) are reached.

use std::path::{Path, PathBuf};

use proptest::prelude::*;
use quarry_store::format::{FILE_HEADER_LEN, INDEX_ENTRY_LEN};
use quarry_store::{Manifest, Store};

const FILES: [&str; 3] = ["index.bin", "images.bin", "manifest.toml"];

fn fixture() -> PathBuf {
    std::env::var_os("CARGO_MANIFEST_DIR")
        .map_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")), PathBuf::from)
        .join("tests/fixtures/v1")
}

fn copy(to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for f in FILES {
        std::fs::copy(fixture().join(f), to.join(f)).unwrap();
    }
}

/// Opens, verifies and decodes everything; an error must name one of the store's files.
fn exercise(dir: &Path) -> Result<(), TestCaseError> {
    // SAFETY: the test's own copy, not modified while open.
    match unsafe { Store::open(dir) } {
        Ok(s) => {
            let r = s.verify(true, &|_| {});
            prop_assert!(r.checked <= s.len() as u64);
            for i in 0..s.len() as u64 + 2 {
                let _ = s.decode(i);
                let _ = s.entry(i);
            }
        }
        Err(e) => {
            let msg = e.to_string();
            prop_assert!(FILES.iter().any(|f| msg.contains(f)), "the error names no file: {}", msg);
        }
    }
    Ok(())
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(200))]

    #[test]
    fn flipped_and_truncated_files_open_or_fail_cleanly(
        file in 0usize..3,
        flips in proptest::collection::vec((any::<usize>(), any::<u8>()), 1..6),
        cut in proptest::option::of(any::<usize>()),
    ) {
        let tmp = tempfile::tempdir().unwrap();
        let dir = tmp.path().join("s");
        copy(&dir);
        let p = dir.join(FILES[file]);
        let mut b = std::fs::read(&p).unwrap();
        for (i, v) in flips {
            let i = i % b.len();
            b[i] ^= v.max(1);
        }
        if let Some(c) = cut {
            b.truncate(c % (b.len() + 1));
        }
        std::fs::write(&p, &b).unwrap();
        exercise(&dir)?;
    }

    /// Index entries rewritten field by field (ids, positions, yaws, offsets, lengths, codes)
    /// with the manifest's checksum updated to match, so only the semantic checks stand between
    /// the damage and a reader.
    #[test]
    fn rewritten_index_entries_with_a_valid_checksum_are_refused_or_read(
        writes in proptest::collection::vec((0usize..4, 0usize..64, any::<u64>()), 1..6),
        special in proptest::option::of(0usize..4),
    ) {
        let tmp = tempfile::tempdir().unwrap();
        let dir = tmp.path().join("s");
        copy(&dir);
        let mut index = std::fs::read(dir.join("index.bin")).unwrap();
        let (h, e) = (FILE_HEADER_LEN as usize, INDEX_ENTRY_LEN as usize);
        for (entry, at, v) in writes {
            let at = h + entry * e + (at / 8) * 8 % e;
            if at + 8 <= index.len() {
                index[at..at + 8].copy_from_slice(&v.to_le_bytes());
            }
        }
        if let Some(k) = special {
            // A non-finite easting, northing or yaw (f64 fields), or an offset near u64::MAX.
            let v = [f64::NAN.to_bits(), f64::INFINITY.to_bits(), f64::NEG_INFINITY.to_bits(), u64::MAX - 3][k];
            for off in [8usize, 16, 24, 32, 40, 48] {
                index[h + off..h + off + 8].copy_from_slice(&v.to_le_bytes());
            }
        }
        std::fs::write(dir.join("index.bin"), &index).unwrap();
        let mpath = dir.join("manifest.toml");
        let mut m: Manifest = toml::from_str(&std::fs::read_to_string(&mpath).unwrap()).unwrap();
        m.index_crc32c = crc32c::crc32c(&index[h..h + m.image_count as usize * e]);
        std::fs::write(&mpath, toml::to_string(&m).unwrap()).unwrap();
        exercise(&dir)?;
    }
}

#[test]
fn a_non_finite_position_is_refused_at_open_naming_the_record() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("s");
    copy(&dir);
    // SAFETY: the test's own copy.
    let s = unsafe { Store::open(&dir) }.unwrap();
    let e = *s.entry(2).unwrap();
    drop(s);
    let mut index = std::fs::read(dir.join("index.bin")).unwrap();
    let (h, el) = (FILE_HEADER_LEN as usize, INDEX_ENTRY_LEN as usize);
    let entry = &mut index[h + 2 * el..h + 3 * el];
    let pos = entry.windows(8).position(|w| w == e.easting.to_le_bytes()).unwrap();
    entry[pos..pos + 8].copy_from_slice(&f64::NAN.to_le_bytes());
    std::fs::write(dir.join("index.bin"), &index).unwrap();
    let mpath = dir.join("manifest.toml");
    let mut m: Manifest = toml::from_str(&std::fs::read_to_string(&mpath).unwrap()).unwrap();
    m.index_crc32c = crc32c::crc32c(&index[h..h + m.image_count as usize * el]);
    std::fs::write(&mpath, toml::to_string(&m).unwrap()).unwrap();
    // SAFETY: as above.
    let err = unsafe { Store::open(&dir) }.err().expect("refused").to_string();
    assert!(err.contains("index.bin") && err.contains("not finite") && err.contains('2'), "{err}");
}
