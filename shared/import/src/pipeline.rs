//! The part every importer shares: items in a fixed order are loaded, resized and encoded in
//! parallel, appended to a store builder in order, and counted as kept or skipped with a reason.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use rayon::prelude::*;

use quarry_store::{codec, BuildOptions, EncodeOptions, ImageMeta, ManifestParts, RgbImage, StoreBuilder};

/// Images loaded between two checkpoints.
const CHUNK: usize = 256;

/// Why an import failed as a whole (per-image problems are skipped and reported instead).
#[derive(Debug, thiserror::Error)]
pub enum ImportError {
    /// A dataset file could not be read.
    #[error("cannot read {path}: {source}")]
    Io {
        /// File.
        path: PathBuf,
        /// OS error.
        source: std::io::Error,
    },
    /// The dataset's layout or content is not what the importer expects.
    #[error("{path}: {detail}")]
    Format {
        /// File or directory.
        path: PathBuf,
        /// What is wrong and what to do.
        detail: String,
    },
    /// Writing the store failed.
    #[error(transparent)]
    Build(#[from] quarry_store::StoreBuildError),
    /// Nothing could be imported.
    #[error("no image could be imported from {path}: {report}")]
    Empty {
        /// Dataset root.
        path: PathBuf,
        /// What was read and skipped.
        report: ImportReport,
    },
}

impl ImportError {
    /// A format error about `path`.
    pub fn format(path: &Path, detail: impl Into<String>) -> Self {
        ImportError::Format { path: path.to_path_buf(), detail: detail.into() }
    }
}

/// One image to import, in store order.
#[derive(Clone, Debug)]
pub struct ImportItem {
    /// Image file.
    pub path: PathBuf,
    /// Its metadata; width and height are filled in once the image is loaded and resized.
    pub meta: ImageMeta,
}

/// Settings of an import.
#[derive(Clone, Debug)]
pub struct ImportOptions {
    /// Output store.
    pub out: PathBuf,
    /// Encoder.
    pub encode: EncodeOptions,
    /// Longer side after resizing, pixels.
    pub longer_side: u32,
    /// Continue an interrupted import.
    pub resume: bool,
    /// Provenance string for the manifest.
    pub source: String,
}

/// What an importer read, kept and skipped.
#[derive(Clone, Debug, Default, serde::Serialize)]
pub struct ImportReport {
    /// Records (rows, files, entries) read from the dataset.
    pub read: u64,
    /// Images written to the store.
    pub kept: u64,
    /// Skipped records by reason.
    pub skipped: BTreeMap<String, u64>,
    /// One example (record and detail) per skip reason.
    pub examples: BTreeMap<String, String>,
    /// What the importer decided that a user should know (a filter turned off, ...).
    pub notes: Vec<String>,
}

impl ImportReport {
    /// Counts one skipped record.
    pub fn skip(&mut self, reason: &str, example: impl FnOnce() -> String) {
        *self.skipped.entry(reason.to_string()).or_insert(0) += 1;
        self.examples.entry(reason.to_string()).or_insert_with(example);
    }

    /// Total skipped.
    pub fn skipped_total(&self) -> u64 {
        self.skipped.values().sum()
    }
}

impl std::fmt::Display for ImportReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "read {}, kept {}, skipped {}", self.read, self.kept, self.skipped_total())?;
        for (reason, n) in &self.skipped {
            write!(f, "\n  skipped {n}: {reason} (e.g. {})", self.examples[reason])?;
        }
        for note in &self.notes {
            write!(f, "\n  note: {note}")?;
        }
        Ok(())
    }
}

/// Loads every item with `load`, resizes to the longer side, encodes and writes the store.
/// Items whose image fails to load are skipped and reported; `report` already holds what the
/// importer skipped while reading metadata.
pub fn write_store(
    items: &[ImportItem],
    parts: ManifestParts,
    opts: &ImportOptions,
    mut report: ImportReport,
    load: &(dyn Fn(&Path) -> Result<RgbImage, String> + Sync),
    progress: &(dyn Fn(u64, u64) + Sync),
) -> Result<ImportReport, ImportError> {
    let build = BuildOptions { encode: opts.encode, metadata_only: false, source: opts.source.clone() };
    let mut b =
        if opts.resume { StoreBuilder::resume(&opts.out, build)? } else { StoreBuilder::create(&opts.out, build)? };
    // On resume the builder holds the images kept so far; kept images are a prefix of `items`
    // minus the skipped ones, so walk items until that many are kept again.
    let already = b.len();
    let total = items.len() as u64;
    let mut kept = 0u64;
    let mut next = 0usize;
    while next < items.len() && kept < already {
        // A resumed import re-loads the skipped prefix only to count it; kept ones are not re-encoded.
        match load(&items[next].path) {
            Ok(_) => kept += 1,
            Err(e) => report.skip("image unreadable", || format!("{}: {e}", items[next].path.display())),
        }
        next += 1;
    }
    report.kept = kept;
    progress(next as u64, total);
    for chunk in items[next..].chunks(CHUNK) {
        let encoded: Vec<Result<(RgbImage, Vec<u8>), String>> = chunk
            .par_iter()
            .map(|it| {
                let img = load(&it.path)?;
                let (w, h) = codec::fit_longer_side(img.width, img.height, opts.longer_side);
                let img = codec::resize(&img, w, h);
                let bytes = codec::encode(&img, &opts.encode).map_err(|e| e.to_string())?;
                Ok((img, bytes))
            })
            .collect();
        for (it, r) in chunk.iter().zip(encoded) {
            match r {
                Ok((img, bytes)) => {
                    let meta = ImageMeta { width: img.width as u16, height: img.height as u16, ..it.meta };
                    b.push(&meta, Some(&bytes))?;
                    report.kept += 1;
                }
                Err(e) => report.skip("image unreadable", || format!("{}: {e}", it.path.display())),
            }
        }
        b.checkpoint()?;
        next += chunk.len();
        progress(next as u64, total);
    }
    if b.is_empty() {
        return Err(ImportError::Empty { path: opts.out.clone(), report });
    }
    b.finish(parts)?;
    Ok(report)
}

/// Loads any image file the `image` crate reads (JPEG, PNG) as RGB.
pub fn load_rgb(path: &Path) -> Result<RgbImage, String> {
    let img = image::open(path).map_err(|e| e.to_string())?.to_rgb8();
    Ok(RgbImage { width: img.width(), height: img.height(), pixels: img.into_raw() })
}

/// `root/name` when `name` is a relative path that stays below `root` (no root, prefix or `..`
/// component); `None` for a name that would leave the image root (a hostile list could
/// otherwise make an import read any file the user can).
pub fn inside_root(root: &Path, name: &str) -> Option<PathBuf> {
    let p = Path::new(name);
    let normal = !name.is_empty()
        && p.components().all(|c| matches!(c, std::path::Component::Normal(_) | std::path::Component::CurDir));
    normal.then(|| root.join(p))
}

/// Wraps an angle to (-π, π].
pub fn wrap_angle(a: f64) -> f64 {
    let t = std::f64::consts::TAU;
    let mut x = a.rem_euclid(t);
    if x > std::f64::consts::PI {
        x -= t;
    }
    x
}

/// Interns names to dense ids in order of first appearance.
#[derive(Default, Debug)]
pub struct Names {
    /// Names by id.
    pub names: Vec<String>,
}

impl Names {
    /// The id of `name`, adding it when new.
    pub fn id(&mut self, name: &str) -> usize {
        match self.names.iter().position(|n| n == name) {
            Some(i) => i,
            None => {
                self.names.push(name.to_string());
                self.names.len() - 1
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_that_leave_the_image_root_are_refused() {
        let root = Path::new("/data/imgs");
        assert_eq!(inside_root(root, "a/b.jpg"), Some(PathBuf::from("/data/imgs/a/b.jpg")));
        assert_eq!(inside_root(root, "./a.jpg"), Some(PathBuf::from("/data/imgs/./a.jpg")));
        for bad in ["/etc/passwd", "../x.jpg", "a/../../x.jpg", "", "a/.."] {
            assert_eq!(inside_root(root, bad), None, "{bad}");
        }
    }
}
