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
pub fn read(
    csv_path: &Path,
    image_root: &Path,
    default_split: Split,
) -> Result<(Vec<ImportItem>, ManifestParts, ImportReport), ImportError> {
    let mut rdr = csv::ReaderBuilder::new()
        .trim(csv::Trim::All)
        .flexible(true)
        .from_path(csv_path)
        .map_err(|e| ImportError::format(csv_path, format!("cannot open CSV: {e}")))?;
    let headers =
        rdr.headers().map_err(|e| ImportError::format(csv_path, format!("cannot read the header row: {e}")))?.clone();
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
            _ => default_split,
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
