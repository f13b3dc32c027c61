//! A store written by format version 1, committed under `tests/fixtures/v1`, must keep opening
//! and decoding to the same pixels and metadata in every later version.

use std::path::PathBuf;

use quarry_store::{
    codec, BuildOptions, Codec, EncodeOptions, Frame, ImageMeta, ManifestParts, RgbImage, SequenceInfo, Split, Store,
    StoreBuilder,
};

fn fixture() -> PathBuf {
    // The run-time variable: cargo hashes path packages relative to the workspace, so a clone
    // moved to another path can reuse a test binary whose compile-time value names the old one.
    std::env::var_os("CARGO_MANIFEST_DIR")
        .map_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")), PathBuf::from)
        .join("tests/fixtures/v1")
}

fn image(i: u64) -> RgbImage {
    let mut img = RgbImage::new(8, 6);
    for (k, p) in img.pixels.iter_mut().enumerate() {
        *p = ((k as u64 * 11 + i * 37) % 256) as u8;
    }
    img
}

fn meta(i: u64) -> ImageMeta {
    ImageMeta {
        easting: 100.0 + i as f64,
        northing: -50.0 * i as f64,
        yaw: 0.25 * i as f64,
        timestamp_us: 1_000 * i as i64,
        sequence: i as u32 % 2,
        condition: (i % 2) as u8,
        split: [Split::Train, Split::Query, Split::Reference][i as usize % 3],
        width: 8,
        height: 6,
    }
}

#[test]
fn version_1_fixture_still_opens() {
    // SAFETY: the committed fixture is never modified.
    let s = unsafe { Store::open(&fixture()) }.unwrap_or_else(|e| panic!("the v1 fixture must open: {e}"));
    assert_eq!(s.len(), 4);
    assert_eq!(s.manifest().format_version, 1);
    for i in 0..4 {
        assert_eq!(s.decode(i).unwrap(), image(i), "pixels of image {i}");
        let e = s.entry(i).unwrap();
        let m = meta(i);
        assert_eq!((e.easting, e.northing, e.yaw, e.timestamp_us), (m.easting, m.northing, m.yaw, m.timestamp_us));
        assert_eq!((e.sequence, e.condition, e.split), (m.sequence, m.condition, m.split as u8));
    }
    assert!(s.verify(true, &|_| {}).corrupt.is_empty());
}

/// Regenerates the fixture (only when the format version is bumped, then add a v2 directory).
#[test]
#[ignore]
fn write_version_1_fixture() {
    let opts = BuildOptions {
        encode: EncodeOptions { codec: Codec::RawZstd, ..Default::default() },
        metadata_only: false,
        source: "format_v1 fixture".into(),
    };
    let mut b = StoreBuilder::create(&fixture(), opts).unwrap();
    for i in 0..4 {
        let bytes = codec::encode(&image(i), &b.options().encode).unwrap();
        b.push(&meta(i), Some(&bytes)).unwrap();
    }
    b.finish(ManifestParts {
        frame: Frame { kind: "local".into(), zone: String::new() },
        conditions: vec!["overcast".into(), "night".into()],
        sequences: (0..2)
            .map(|k| SequenceInfo { name: format!("seq{k}"), conditions: vec![], date: String::new() })
            .collect(),
        mining: None,
    })
    .unwrap();
}
