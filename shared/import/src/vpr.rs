//! The field's common layout (Pitts30k/250k, MSLS, Tokyo 24/7, St Lucia, Nordland, SF-XL as
//! distributed or converted by the standard VPR downloader): `ROOT/images/{train,val,test}/
//! {database,queries}/` with the labels in each file name,
//! `@UTM_east@UTM_north@UTM_zone_number@UTM_zone_letter@lat@lon@pano_id@tile_num@heading@pitch@roll@height@timestamp@note@.jpg`.
//! Only the UTM pair is required; any other field may be empty.
//!
//! - Splits come from the folders: `train/*` trains, `test/database` is the reference map and
//!   `test/queries*` the queries, `val/*` is held out (its database tagged `val-reference`, the
//!   map of `quarry eval --split val`). Any folder whose name starts with `queries` is a query
//!   set (SF-XL's `queries_night`, ...).
//! - Heading: degrees clockwise from north (the compass bearing), stored as yaw counter-clockwise
//!   from east, `π/2 − heading`. When any image has none, the store turns the heading filter of
//!   positives off (said in the report).
//! - Condition: the `note` field when present, else the set folder's name (`database`,
//!   `queries`, `queries_night`).
//! - One UTM zone per store: a file of another zone is an error naming it.

use std::path::{Path, PathBuf};

use quarry_store::manifest::MiningRadii;
use quarry_store::{Frame, ImageMeta, ManifestParts, SequenceInfo, Split};

use crate::pipeline::{wrap_angle, ImportError, ImportItem, ImportReport, Names};

/// The labels of one file name.
#[derive(Clone, Debug, PartialEq)]
pub struct VprName {
    /// UTM easting, metres.
    pub easting: f64,
    /// UTM northing, metres.
    pub northing: f64,
    /// UTM zone, number and letter (`32V`); empty when both fields are.
    pub zone: String,
    /// Heading, degrees clockwise from north.
    pub heading: Option<f64>,
    /// The timestamp field as an integer.
    pub timestamp: Option<i64>,
    /// The note field.
    pub note: String,
}

/// Parses a `@east@north@zone@letter@lat@lon@pano@tile@heading@pitch@roll@height@time@note@.jpg`
/// name; the error names the field that is wrong.
pub fn parse_name(name: &str) -> Result<VprName, String> {
    let fields: Vec<&str> = name.split('@').collect();
    // "", 14 fields, then the extension (".jpg").
    if fields.len() != 16 || !fields[0].is_empty() {
        return Err(format!(
            "not a `@UTM_east@UTM_north@...@note@.jpg` name: {} `@`-separated fields, 14 expected",
            fields.len().saturating_sub(2)
        ));
    }
    let f = &fields[1..15];
    let number = |k: usize, what: &str| -> Result<Option<f64>, String> {
        if f[k].is_empty() {
            return Ok(None);
        }
        f[k].parse::<f64>()
            .ok()
            .filter(|v| v.is_finite())
            .map(Some)
            .ok_or_else(|| format!("{what} {:?} is not a number", f[k]))
    };
    let easting = number(0, "UTM easting")?.ok_or("the UTM easting is empty (it is required)")?;
    let northing = number(1, "UTM northing")?.ok_or("the UTM northing is empty (it is required)")?;
    let zone_number = f[2];
    if !zone_number.is_empty() && !zone_number.parse::<u8>().is_ok_and(|z| (1..=60).contains(&z)) {
        return Err(format!("UTM zone number {zone_number:?} is not 1..60"));
    }
    let timestamp = if f[12].is_empty() {
        None
    } else {
        Some(f[12].parse::<i64>().map_err(|_| format!("timestamp {:?} is not an integer", f[12]))?)
    };
    Ok(VprName {
        easting,
        northing,
        zone: format!("{zone_number}{}", f[3]),
        heading: number(8, "heading")?,
        timestamp,
        note: f[13].to_string(),
    })
}

/// The `images/` folder of `root` (or `root` itself when it holds the split folders).
fn images_dir(root: &Path) -> Result<PathBuf, ImportError> {
    for dir in [root.join("images"), root.to_path_buf()] {
        if ["train", "val", "test"].iter().any(|s| dir.join(s).is_dir()) {
            return Ok(dir);
        }
    }
    Err(ImportError::format(root, "no images/{train,val,test}/ folder (nor train/, val/, test/ in it)"))
}

/// Reads the layout into items (split folders train, val, test; sets sorted; files by name)
/// and manifest parts. Malformed names are skipped and reported with the field; a file of
/// another UTM zone than the first is an error.
pub fn read(root: &Path) -> Result<(Vec<ImportItem>, ManifestParts, ImportReport), ImportError> {
    let images = images_dir(root)?;
    let mut report = ImportReport::default();
    let mut items = Vec::new();
    let mut sequences = Vec::new();
    let mut conds = Names::default();
    let mut zone: Option<(String, PathBuf)> = None;
    let mut no_heading = 0u64;
    for split_dir in ["train", "val", "test"] {
        let dir = images.join(split_dir);
        if !dir.is_dir() {
            continue;
        }
        let rd = std::fs::read_dir(&dir).map_err(|source| ImportError::Io { path: dir.clone(), source })?;
        let mut sets: Vec<String> = rd
            .flatten()
            .filter(|e| e.path().is_dir())
            .map(|e| e.file_name().to_string_lossy().into_owned())
            .filter(|n| n == "database" || n.starts_with("queries"))
            .collect();
        sets.sort();
        for set in sets {
            let query = set.starts_with("queries");
            let split = match (split_dir, query) {
                ("train", _) => Split::Train,
                ("test", false) => Split::Reference,
                ("test", true) => Split::Query,
                _ => Split::Val,
            };
            let set_dir = dir.join(&set);
            let mut files: Vec<PathBuf> = std::fs::read_dir(&set_dir)
                .map_err(|source| ImportError::Io { path: set_dir.clone(), source })?
                .flatten()
                .map(|e| e.path())
                .filter(|p| p.is_file())
                .collect();
            files.sort();
            let seq = sequences.len() as u32;
            let mut set_conditions: Vec<String> = Vec::new();
            for (k, path) in files.into_iter().enumerate() {
                report.read += 1;
                let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
                let lower = name.to_ascii_lowercase();
                if ![".jpg", ".jpeg", ".png"].iter().any(|x| lower.ends_with(x)) {
                    report.skip("not a .jpg/.jpeg/.png file", || path.display().to_string());
                    continue;
                }
                let v = match parse_name(&name) {
                    Ok(v) => v,
                    Err(why) => {
                        report.skip("malformed file name", || format!("{}: {why}", path.display()));
                        continue;
                    }
                };
                if !v.zone.is_empty() {
                    match &zone {
                        None => zone = Some((v.zone.clone(), path.clone())),
                        Some((z, first)) if *z != v.zone => {
                            return Err(ImportError::format(
                                &path,
                                format!(
                                    "UTM zone {}, but this store's zone is {z} (from {}): import one zone per store \
                                     (move the other zone's files into a root of their own)",
                                    v.zone,
                                    first.display()
                                ),
                            ));
                        }
                        Some(_) => {}
                    }
                }
                let condition = if v.note.is_empty() { set.clone() } else { v.note.clone() };
                let cond = conds.id(&condition);
                if cond > u8::MAX as usize {
                    return Err(ImportError::format(&path, "more than 256 distinct conditions (note fields)"));
                }
                if !set_conditions.contains(&condition) {
                    set_conditions.push(condition);
                }
                let yaw = match v.heading {
                    Some(h) => wrap_angle(std::f64::consts::FRAC_PI_2 - h.to_radians()),
                    None => {
                        no_heading += 1;
                        0.0
                    }
                };
                items.push(ImportItem {
                    path,
                    meta: ImageMeta {
                        easting: v.easting,
                        northing: v.northing,
                        yaw,
                        timestamp_us: v.timestamp.unwrap_or(k as i64),
                        sequence: seq,
                        condition: cond as u8,
                        split,
                        width: 0,
                        height: 0,
                    },
                });
            }
            if split_dir == "val" && !query {
                set_conditions.push(quarry_store::manifest::VAL_REFERENCE.into());
            }
            sequences.push(SequenceInfo {
                name: format!("{split_dir}/{set}"),
                conditions: set_conditions,
                date: String::new(),
            });
        }
    }
    if no_heading > 0 {
        report.notes.push(format!(
            "{no_heading} images without a heading: positives are not filtered by heading in this store"
        ));
    }
    let parts = ManifestParts {
        frame: Frame { kind: "utm".into(), zone: zone.map(|z| z.0).unwrap_or_default() },
        conditions: conds.names,
        sequences,
        // Without a heading on every image the heading filter of positives is off.
        mining: Some(MiningRadii { r1_m: 10.0, r2_m: 25.0, max_yaw_deg: if no_heading > 0 { 180.0 } else { 30.0 } }),
    };
    Ok((items, parts, report))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_parse_with_empty_fields_and_bad_ones_name_their_field() {
        let v = parse_name("@500123.5@4400321.25@17@T@40.44@-79.99@pano@3@90@0@0@2.5@20130601@night@.jpg").unwrap();
        assert_eq!((v.easting, v.northing, v.zone.as_str(), v.heading), (500123.5, 4400321.25, "17T", Some(90.0)));
        assert_eq!((v.timestamp, v.note.as_str()), (Some(20130601), "night"));
        let v = parse_name("@1@2@@@@@@@@@@@@@.jpg").unwrap();
        assert_eq!((v.zone.as_str(), v.heading, v.timestamp, v.note.as_str()), ("", None, None, ""));
        assert!(parse_name("@x@2@@@@@@@@@@@@@.jpg").unwrap_err().contains("UTM easting \"x\""));
        assert!(parse_name("@1@@@@@@@@@@@@@@.jpg").unwrap_err().contains("northing is empty"));
        assert!(parse_name("@1@2@99@@@@@@@@@@@@.jpg").unwrap_err().contains("zone number"));
        assert!(parse_name("@1@2@@@@@@@@@@@t@@.jpg").unwrap_err().contains("timestamp"));
        assert!(parse_name("img_0001.jpg").unwrap_err().contains("14 expected"));
    }
}
