//! `Store::open`, `verify` and decoding over an arbitrary `index.bin` beside the v1 fixture's
//! manifest and records, with the manifest's length and checksum made to match the input so
//! the fuzzer reaches the per-entry checks: an error naming the file, never a panic.
#![no_main]

use std::path::PathBuf;
use std::sync::OnceLock;

use libfuzzer_sys::fuzz_target;
use quarry_store::format::{FILE_HEADER_LEN, INDEX_ENTRY_LEN};
use quarry_store::{Manifest, Store};

fn dir() -> &'static (tempfile::TempDir, Manifest) {
    static D: OnceLock<(tempfile::TempDir, Manifest)> = OnceLock::new();
    D.get_or_init(|| {
        let fixture = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../tests/fixtures/v1");
        let tmp = tempfile::tempdir().unwrap();
        for f in ["index.bin", "images.bin", "manifest.toml"] {
            std::fs::copy(fixture.join(f), tmp.path().join(f)).unwrap();
        }
        let m: Manifest = toml::from_str(&std::fs::read_to_string(tmp.path().join("manifest.toml")).unwrap()).unwrap();
        (tmp, m)
    })
}

fuzz_target!(|data: &[u8]| {
    let (tmp, base) = dir();
    let original = std::fs::read(tmp.path().join("index.bin")).unwrap();
    let mut index = original[..FILE_HEADER_LEN as usize].to_vec();
    index.extend_from_slice(data);
    let mut m = base.clone();
    m.image_count = data.len() as u64 / INDEX_ENTRY_LEN;
    m.index_len = FILE_HEADER_LEN + m.image_count * INDEX_ENTRY_LEN;
    m.index_crc32c = crc32c::crc32c(&index[FILE_HEADER_LEN as usize..m.index_len as usize]);
    std::fs::write(tmp.path().join("index.bin"), &index).unwrap();
    std::fs::write(tmp.path().join("manifest.toml"), toml::to_string(&m).unwrap()).unwrap();
    // SAFETY: the target's own copy, rewritten only between iterations.
    if let Ok(s) = unsafe { Store::open(tmp.path()) } {
        let _ = s.verify(true, &|_| {});
        for i in 0..s.len() as u64 {
            let _ = s.decode(i);
        }
    }
    std::fs::write(tmp.path().join("index.bin"), &original).unwrap();
});
