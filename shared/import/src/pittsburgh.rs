//! Pittsburgh 30k/250k as distributed with NetVLAD: a `.mat` file holding `dbStruct` (fields
//! `dbImageFns`, `utmDb`, `qImageFns`, `utmQ`, ...) or, in the plain variant, those four as
//! top-level variables. `utmDb`/`utmQ` are 2×N (easting; northing) in UTM zone 17T.
//!
//! As in the paper: pitch-2 views are dropped and references farther than 100 m from every query
//! are dropped (both optional). Headings come from the file name's `_yaw<k>` index (12 views in
//! 30° steps, taken as clockwise from north); the store's yaw is counter-clockwise from east.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use quarry_store::{Frame, ManifestParts, SequenceInfo, Split};

use crate::mat::{self, Value};
use crate::pipeline::{wrap_angle, ImportError, ImportItem, ImportReport};
use quarry_store::ImageMeta;

/// What to import.
#[derive(Clone, Debug)]
pub struct PittsburghOptions {
    /// The .mat file.
    pub mat: PathBuf,
    /// Root of database images (and of queries unless `queries_root` is set).
    pub images: PathBuf,
    /// Root of query images.
    pub queries_root: Option<PathBuf>,
    /// Keep pitch-2 views.
    pub keep_pitch2: bool,
    /// Drop references farther than this from every query, metres (0 keeps all).
    pub max_ref_dist: f64,
}

/// Heading from a `..._yaw<k>.jpg` file name (k = 1..12), if present.
pub fn yaw_from_name(name: &str) -> Option<f64> {
    let stem = name.rsplit('/').next()?.split('.').next()?;
    let k: u32 = stem.split('_').find_map(|p| p.strip_prefix("yaw"))?.parse().ok()?;
    let compass = (k.checked_sub(1)? as f64) * 30f64.to_radians();
    Some(wrap_angle(std::f64::consts::FRAC_PI_2 - compass))
}

fn positions(v: &Value, what: &str, path: &Path) -> Result<Vec<[f64; 2]>, ImportError> {
    let (dims, data) =
        v.numeric().ok_or_else(|| ImportError::format(path, format!("{what} is not a numeric matrix")))?;
    match dims {
        [2, n] => Ok((0..*n).map(|i| [data[2 * i], data[2 * i + 1]]).collect()),
        [n, 2] => Ok((0..*n).map(|i| [data[i], data[n + i]]).collect()),
        _ => Err(ImportError::format(path, format!("{what} has dims {dims:?}, expected 2×N"))),
    }
}

/// Reads the .mat file into items (database first, then queries) and manifest parts.
pub fn read(opts: &PittsburghOptions) -> Result<(Vec<ImportItem>, ManifestParts, ImportReport), ImportError> {
    let path = &opts.mat;
    let bytes = std::fs::read(path).map_err(|source| ImportError::Io { path: path.clone(), source })?;
    let vars = mat::parse(&bytes).map_err(|e| ImportError::format(path, e.to_string()))?;
    let top = |name: &str| vars.iter().find(|(n, _)| n == name).map(|(_, v)| v);
    let get = |name: &str| -> Result<&Value, ImportError> {
        top("dbStruct").and_then(|s| s.field(name)).or_else(|| top(name)).ok_or_else(|| {
            ImportError::format(
                path,
                format!("no `{name}` (neither in dbStruct nor as a variable); is this a NetVLAD Pittsburgh .mat file?"),
            )
        })
    };
    let strings = |name: &str| -> Result<Vec<String>, ImportError> {
        get(name)?.strings().ok_or_else(|| ImportError::format(path, format!("`{name}` is not a cell of strings")))
    };
    let db_names = strings("dbImageFns")?;
    let q_names = strings("qImageFns")?;
    let db_pos = positions(get("utmDb")?, "utmDb", path)?;
    let q_pos = positions(get("utmQ")?, "utmQ", path)?;
    if db_names.len() != db_pos.len() || q_names.len() != q_pos.len() {
        return Err(ImportError::format(
            path,
            format!(
                "{} database names for {} positions, {} query names for {} positions",
                db_names.len(),
                db_pos.len(),
                q_names.len(),
                q_pos.len()
            ),
        ));
    }
    let mut report = ImportReport::default();
    // Grid of query positions with cells of max_ref_dist: a reference only needs its 3×3 cells.
    let cell = opts.max_ref_dist.max(1.0);
    let key = |p: [f64; 2]| ((p[0] / cell).floor() as i64, (p[1] / cell).floor() as i64);
    let mut grid: HashMap<(i64, i64), Vec<[f64; 2]>> = HashMap::new();
    for &q in &q_pos {
        grid.entry(key(q)).or_default().push(q);
    }
    let near_query = |p: [f64; 2]| {
        let (cx, cy) = key(p);
        (-1..=1).any(|dx| {
            (-1..=1).any(|dy| {
                grid.get(&(cx + dx, cy + dy)).is_some_and(|v| {
                    v.iter()
                        .any(|q| (q[0] - p[0]).powi(2) + (q[1] - p[1]).powi(2) <= opts.max_ref_dist * opts.max_ref_dist)
                })
            })
        })
    };
    let q_root = opts.queries_root.clone().unwrap_or_else(|| opts.images.clone());
    let mut items = Vec::new();
    for (set, names, pos, root, split) in
        [(0u32, &db_names, &db_pos, &opts.images, Split::Reference), (1, &q_names, &q_pos, &q_root, Split::Query)]
    {
        for (i, (name, p)) in names.iter().zip(pos.iter()).enumerate() {
            report.read += 1;
            if !opts.keep_pitch2 && name.contains("pitch2") {
                report.skip("pitch-2 view", || name.clone());
                continue;
            }
            if split == Split::Reference && opts.max_ref_dist > 0.0 && !near_query(*p) {
                report.skip("reference farther than --max-ref-dist from every query", || name.clone());
                continue;
            }
            let Some(file) = crate::pipeline::inside_root(root, name) else {
                report.skip("image name leaves the image root (absolute or `..`)", || name.clone());
                continue;
            };
            if !p[0].is_finite() || !p[1].is_finite() {
                report.skip("non-finite position", || name.clone());
                continue;
            }
            if !file.is_file() {
                report.skip("image file missing", || file.display().to_string());
                continue;
            }
            // Without a `_yaw<k>` in the name the heading is unknown; 0 keeps the image usable
            // for position-only evaluation.
            let yaw = yaw_from_name(name).unwrap_or(0.0);
            items.push(ImportItem {
                path: file,
                meta: ImageMeta {
                    easting: p[0],
                    northing: p[1],
                    yaw,
                    timestamp_us: i as i64,
                    sequence: set,
                    condition: set as u8,
                    split,
                    width: 0,
                    height: 0,
                },
            });
        }
    }
    let parts = ManifestParts {
        frame: Frame { kind: "utm".into(), zone: "17T".into() },
        conditions: vec!["database".into(), "query".into()],
        sequences: vec![
            SequenceInfo { name: "database".into(), conditions: vec!["database".into()], date: String::new() },
            SequenceInfo { name: "queries".into(), conditions: vec!["query".into()], date: String::new() },
        ],
        mining: None,
    };
    Ok((items, parts, report))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn yaw_index_maps_to_heading() {
        let deg = |name| yaw_from_name(name).map(|y: f64| y.to_degrees().round());
        assert_eq!(deg("000/000000_pitch1_yaw1.jpg"), Some(90.0));
        assert_eq!(deg("000/000000_pitch1_yaw4.jpg"), Some(0.0));
        assert_eq!(deg("query/000123.jpg"), None);
    }
}
