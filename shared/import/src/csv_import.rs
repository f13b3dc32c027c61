//! Generic CSV: `name,easting,northing,yaw,timestamp,sequence,condition[,split]` plus an image root.
//! Columns are found by header name (any order, extra columns ignored); yaw in radians
//! counter-clockwise from east, timestamp in µs.

use std::path::Path;

use quarry_store::{Frame, ManifestParts, SequenceInfo, Split};

use crate::pipeline::{ImportError, ImportItem, ImportReport, Names};
use quarry_store::ImageMeta;

/// Columns the CSV must have.
pub const REQUIRED: [&str; 7] = ["name", "easting", "northing", "yaw", "timestamp", "sequence", "condition"];

/// Parses a split name.
pub fn parse_split(s: &str) -> Option<Split> {
    Split::ALL.into_iter().find(|x| x.name() == s.trim().to_ascii_lowercase())
}

/// Reads the CSV into items (in file order) and manifest parts; bad rows are skipped and counted.
/// A row's split comes from its `split` column, else `fallback`; a row with neither is
/// refused. Without a `split` column and without `fallback` every image is given split
/// `train` as a placeholder, for [`traversal_roles`] and [`crate::regions::separate`] to replace.
pub fn read(
    csv_path: &Path,
    image_root: &Path,
    fallback: Option<Split>,
) -> Result<(Vec<ImportItem>, ManifestParts, ImportReport), ImportError> {
    let (mut rdr, headers) = open(csv_path)?;
    let col = |name: &str| headers.iter().position(|h| h.eq_ignore_ascii_case(name));
    let missing: Vec<&str> = REQUIRED.iter().copied().filter(|c| col(c).is_none()).collect();
    if !missing.is_empty() {
        return Err(ImportError::format(
            csv_path,
            format!(
                "missing column(s) {} in the header row (found: {}); the CSV needs a header `{}`",
                missing.join(", "),
                headers.iter().collect::<Vec<_>>().join(","),
                REQUIRED.join(",")
            ),
        ));
    }
    let idx: Vec<usize> = REQUIRED.iter().map(|c| col(c).expect("checked")).collect();
    let split_col = col("split");
    let default_split = match (split_col, fallback) {
        (_, Some(s)) => Some(s),
        (None, None) => Some(Split::Train),
        (Some(_), None) => None,
    };
    let mut seqs = Names::default();
    let mut conds = Names::default();
    let mut report = ImportReport::default();
    let mut items = Vec::new();
    for (row, rec) in rdr.records().enumerate() {
        let line = row + 2;
        report.read += 1;
        let rec = match rec {
            Ok(r) => r,
            Err(e) => {
                report.skip("malformed row", || format!("line {line}: {e}"));
                continue;
            }
        };
        let field = |k: usize| rec.get(idx[k]).unwrap_or("");
        let num = |k: usize| field(k).parse::<f64>().ok().filter(|v| v.is_finite());
        let (Some(e), Some(n), Some(y)) = (num(1), num(2), num(3)) else {
            report.skip("non-numeric easting/northing/yaw", || format!("line {line}: {:?}", rec));
            continue;
        };
        let Ok(t) = field(4).parse::<i64>() else {
            report.skip("non-integer timestamp", || format!("line {line}: {:?}", field(4)));
            continue;
        };
        let split = match split_col.and_then(|c| rec.get(c)) {
            Some(s) if !s.is_empty() => match parse_split(s) {
                Some(s) => s,
                None => {
                    report.skip("unknown split", || format!("line {line}: {s:?}"));
                    continue;
                }
            },
            _ => match default_split {
                Some(s) => s,
                None => {
                    report.skip("empty split (fill the `split` column, or give --split S for such rows)", || {
                        format!("line {line}")
                    });
                    continue;
                }
            },
        };
        let Some(path) = crate::pipeline::inside_root(image_root, field(0)) else {
            report
                .skip("image name leaves the image root (absolute or `..`)", || format!("line {line}: {:?}", field(0)));
            continue;
        };
        if !path.is_file() {
            report.skip("image file missing", || format!("line {line}: {}", path.display()));
            continue;
        }
        let cond = conds.id(field(6));
        if cond > u8::MAX as usize {
            return Err(ImportError::format(csv_path, "more than 256 distinct conditions"));
        }
        items.push(ImportItem {
            path,
            meta: ImageMeta {
                easting: e,
                northing: n,
                yaw: crate::pipeline::wrap_angle(y),
                timestamp_us: t,
                sequence: seqs.id(field(5)) as u32,
                condition: cond as u8,
                split,
                width: 0,
                height: 0,
            },
        });
    }
    let parts = ManifestParts {
        frame: Frame { kind: "local".into(), zone: String::new() },
        conditions: conds.names,
        sequences: seqs
            .names
            .into_iter()
            .map(|name| SequenceInfo { name, conditions: vec![], date: String::new() })
            .collect(),
        mining: None,
    };
    Ok((items, parts, report))
}

/// Gives the traversals their roles for a place-separated split: the images of sequence
/// `reference` (default: the CSV's first) get split `reference`, those of `queries` (default:
/// every other sequence) `query`, the rest `train`. Fails naming a sequence the CSV lacks.
pub fn traversal_roles(
    items: &mut [ImportItem],
    parts: &ManifestParts,
    reference: Option<&str>,
    queries: &[String],
    csv_path: &Path,
) -> Result<(), ImportError> {
    let names: Vec<&str> = parts.sequences.iter().map(|s| s.name.as_str()).collect();
    let find = |name: &str| {
        names.iter().position(|n| *n == name).ok_or_else(|| {
            ImportError::format(csv_path, format!("no sequence {name:?} in the CSV (it has: {})", names.join(", ")))
        })
    };
    let reference = match reference {
        Some(r) => find(r)?,
        None => 0,
    };
    let queries: Vec<usize> = if queries.is_empty() {
        (0..names.len()).filter(|&s| s != reference).collect()
    } else {
        queries.iter().map(|q| find(q)).collect::<Result<_, _>>()?
    };
    for it in items {
        let s = it.meta.sequence as usize;
        it.meta.split = if s == reference {
            Split::Reference
        } else if queries.contains(&s) {
            Split::Query
        } else {
            Split::Train
        };
    }
    Ok(())
}

/// Whether the CSV's header row names a `split` column.
pub fn has_split_column(csv_path: &Path) -> Result<bool, ImportError> {
    Ok(open(csv_path)?.1.iter().any(|h| h.eq_ignore_ascii_case("split")))
}

/// The CSV's reader (fields trimmed, rows of any length) and its header row.
fn open(csv_path: &Path) -> Result<(csv::Reader<std::fs::File>, csv::StringRecord), ImportError> {
    let mut rdr = csv::ReaderBuilder::new()
        .trim(csv::Trim::All)
        .flexible(true)
        .from_path(csv_path)
        .map_err(|e| ImportError::format(csv_path, format!("cannot open CSV: {e}")))?;
    let headers =
        rdr.headers().map_err(|e| ImportError::format(csv_path, format!("cannot read the header row: {e}")))?.clone();
    Ok((rdr, headers))
}
