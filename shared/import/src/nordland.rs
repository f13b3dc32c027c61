//! Nordland (railway line, NRK): `ROOT/{summer,winter}/images-NNNNN.png`, the same file name
//! in both folders the same place, plus `low_texture.txt` (frames where one season is nearly
//! uniform). There is no GPS: a frame's place is its index along the line, so positions are
//! `spacing` metres times the frame number (NNNNN / 10), both seasons at the same point, and
//! the same frame in the other season is an image's only true match (±1 frame the usual
//! lenient tolerance).
//!
//! The frames are cut into three stretches along the line: train (the first half), validation
//! (the third quarter) and test (the last quarter), with `buffer_frames` frames left out
//! between them so that no train image neighbours an evaluated one. In the test stretch summer is
//! the map (`reference`) and winter the queries; in the validation stretch the same, as `val`
//! images with summer tagged `val-reference` (`quarry eval --split val`). Winter queries of
//! low-texture frames get their own condition, so tables show them apart.

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

use quarry_store::manifest::{MiningRadii, VAL_REFERENCE};
use quarry_store::{Frame, ImageMeta, ManifestParts, SequenceInfo, Split};

use crate::pipeline::{ImportError, ImportItem, ImportReport};

/// What to import.
#[derive(Clone, Debug)]
pub struct NordlandOptions {
    /// Folder holding `summer/`, `winter/` and `low_texture.txt`.
    pub root: PathBuf,
    /// Metres between consecutive frames (the line's 10 s of travel: 100–300 m).
    pub spacing_m: f64,
    /// Frames left out between two stretches.
    pub buffer_frames: usize,
}

/// The condition of winter queries of low-texture frames (reported beside the mean, not in it).
pub const LOW_TEXTURE: &str = "winter, low texture";

/// The negative radius in frames: ±1 frame (the lenient tolerance) is neither positive nor negative.
const R2_FRAMES: f64 = 1.5;

/// The metres between frames of a Nordland store, from the radii [`read`] gave it.
pub fn spacing_m(radii: MiningRadii) -> f64 {
    radii.r2_m / R2_FRAMES
}

/// Condition names of a Nordland store, by id.
pub const CONDITIONS: [&str; 3] = ["summer", "winter", LOW_TEXTURE];

/// The frame number of an `images-NNNNN.png` name.
pub fn frame_of(name: &str) -> Option<u32> {
    name.strip_prefix("images-")?.strip_suffix(".png")?.parse().ok()
}

fn frames(dir: &Path, report: &mut ImportReport) -> Result<BTreeSet<u32>, ImportError> {
    let rd = std::fs::read_dir(dir).map_err(|source| ImportError::Io { path: dir.to_path_buf(), source })?;
    let mut out = BTreeSet::new();
    for e in rd.flatten() {
        let name = e.file_name().to_string_lossy().into_owned();
        report.read += 1;
        match frame_of(&name) {
            Some(f) => {
                out.insert(f);
            }
            None => report.skip("not an images-NNNNN.png file", || dir.join(&name).display().to_string()),
        }
    }
    Ok(out)
}

/// The stretch of the `k`-th of `n` frames: its split pair (summer, winter) and sequence
/// offset, or None in a buffer.
fn stretch(k: usize, n: usize, buffer: usize) -> Option<(Split, Split, u32)> {
    let (c1, c2) = (n / 2, n * 3 / 4);
    if k < c1 {
        Some((Split::Train, Split::Train, 0))
    } else if k < c1 + buffer {
        None
    } else if k < c2 {
        Some((Split::Val, Split::Val, 2))
    } else if k < c2 + buffer {
        None
    } else {
        Some((Split::Reference, Split::Query, 4))
    }
}

/// Reads both seasons into items (frames in line order, summer first) and manifest parts.
/// Frames present in one season only are skipped (they have no true match).
pub fn read(opts: &NordlandOptions) -> Result<(Vec<ImportItem>, ManifestParts, ImportReport), ImportError> {
    if !(opts.spacing_m.is_finite() && opts.spacing_m > 0.0) {
        return Err(ImportError::format(
            &opts.root,
            format!("--spacing-m {}: use a positive distance", opts.spacing_m),
        ));
    }
    let mut report = ImportReport::default();
    let (summer_dir, winter_dir) = (opts.root.join("summer"), opts.root.join("winter"));
    for d in [&summer_dir, &winter_dir] {
        if !d.is_dir() {
            return Err(ImportError::format(
                d,
                "missing: a Nordland root holds summer/ and winter/ (images-NNNNN.png)",
            ));
        }
    }
    let (summer, winter) = (frames(&summer_dir, &mut report)?, frames(&winter_dir, &mut report)?);
    for f in summer.symmetric_difference(&winter) {
        report.skip("frame in one season only (no true match)", || format!("images-{f:05}.png"));
    }
    let common: Vec<u32> = summer.intersection(&winter).copied().collect();
    if common.len() < 8 {
        return Err(ImportError::format(
            &opts.root,
            format!("{} frames in both seasons: too few to cut into stretches", common.len()),
        ));
    }
    let low_path = opts.root.join("low_texture.txt");
    let low: BTreeSet<u32> = match std::fs::read_to_string(&low_path) {
        Ok(t) => t.lines().filter_map(|l| frame_of(l.trim())).collect(),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => BTreeSet::new(),
        Err(source) => return Err(ImportError::Io { path: low_path, source }),
    };
    let mut items = Vec::new();
    let mut buffered = 0u64;
    for (k, &f) in common.iter().enumerate() {
        let Some((s_split, w_split, seq)) = stretch(k, common.len(), opts.buffer_frames) else {
            buffered += 2;
            continue;
        };
        let place = opts.spacing_m * (f / 10) as f64;
        for (season, split, dir) in [(0u8, s_split, &summer_dir), (1, w_split, &winter_dir)] {
            let condition = if season == 1 && split != Split::Train && low.contains(&f) { 2 } else { season };
            items.push(ImportItem {
                path: dir.join(format!("images-{f:05}.png")),
                meta: ImageMeta {
                    easting: place,
                    northing: 0.0,
                    yaw: 0.0,
                    timestamp_us: f as i64,
                    sequence: seq + season as u32,
                    condition,
                    split,
                    width: 0,
                    height: 0,
                },
            });
        }
    }
    // Items by sequence, then line order: the store's sequences are contiguous.
    items.sort_by_key(|it| (it.meta.sequence, it.meta.timestamp_us));
    report.notes.push(format!(
        "{} frames in both seasons: train the first half, validation the third quarter, test the last quarter, \
         {} frames left out between stretches ({buffered} images); positions {} m a frame",
        common.len(),
        opts.buffer_frames,
        opts.spacing_m
    ));
    let seq = |name: &str, tags: &[&str]| SequenceInfo {
        name: name.into(),
        conditions: tags.iter().map(|t| t.to_string()).collect(),
        date: String::new(),
    };
    let parts = ManifestParts {
        frame: Frame { kind: "local".into(), zone: String::new() },
        conditions: CONDITIONS.iter().map(|c| c.to_string()).collect(),
        sequences: vec![
            seq("summer/train", &["summer", "reference"]),
            seq("winter/train", &["winter"]),
            seq("summer/val", &["summer", VAL_REFERENCE]),
            seq("winter/val", &["winter"]),
            seq("summer/test", &["summer"]),
            seq("winter/test", &["winter"]),
        ],
        // The same frame is the only positive; ±1 frame is neither positive nor negative.
        mining: Some(MiningRadii { r1_m: opts.spacing_m / 10.0, r2_m: R2_FRAMES * opts.spacing_m, max_yaw_deg: 30.0 }),
    };
    Ok((items, parts, report))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stretches_are_cut_in_line_order_with_buffers_between() {
        assert_eq!(frame_of("images-00120.png"), Some(120));
        assert_eq!(frame_of("thumbs.db"), None);
        let kinds: Vec<Option<u32>> = (0..40).map(|k| stretch(k, 40, 2).map(|s| s.2)).collect();
        assert_eq!(kinds[..20], [Some(0); 20]);
        assert_eq!(kinds[20..22], [None, None]);
        assert_eq!(kinds[22..30], [Some(2); 8]);
        assert_eq!(kinds[30..32], [None, None]);
        assert_eq!(kinds[32..], [Some(4); 8]);
    }
}
