//! Oxford RobotCar: `<date>/stereo/centre/<µs>.png` (single-channel Bayer GBRG, 1280×960),
//! `<date>/stereo.timestamps` (`<µs> <chunk>` per line) and `<date>/gps/ins.csv` (columns found by
//! header name). Poses are interpolated at each image timestamp between two
//! `INS_SOLUTION_GOOD` rows, yaw with wrap-around.
//!
//! RobotCar's INS yaw is clockwise from north (NED); the store's yaw is counter-clockwise from
//! east, so `yaw_store = π/2 − yaw_ins`.

use std::path::{Path, PathBuf};

use quarry_store::{Frame, ManifestParts, RgbImage, SequenceInfo, Split};

use crate::pipeline::{wrap_angle, ImportError, ImportItem, ImportReport, Names};
use quarry_store::ImageMeta;

/// Condition tags of the traversals the paper uses (others are `unlabelled`).
pub const KNOWN_DATES: [(&str, &str); 5] = [
    ("2014-12-02-15-30-08", "overcast"),
    ("2014-11-18-13-20-12", "sun"),
    ("2014-12-17-18-18-43", "night"),
    ("2015-02-03-08-45-10", "snow"),
    ("2015-08-14-14-54-57", "roadworks"),
];

/// The INS status that is trusted.
pub const INS_GOOD: &str = "INS_SOLUTION_GOOD";

/// What to import.
#[derive(Clone, Debug)]
pub struct RobotcarOptions {
    /// Dataset root with one folder per traversal.
    pub root: PathBuf,
    /// Traversal folders; empty = every folder with a `stereo.timestamps`.
    pub sequences: Vec<String>,
    /// Reference traversal (split `reference`).
    pub reference: String,
    /// Query traversals (split `query`).
    pub queries: Vec<String>,
    /// Keep every n-th image.
    pub every: usize,
}

/// One INS row.
#[derive(Clone, Copy, Debug)]
struct Ins {
    t: i64,
    good: bool,
    northing: f64,
    easting: f64,
    yaw: f64,
}

/// Reads `gps/ins.csv`; returns rows sorted by time and the UTM zone when present.
fn read_ins(path: &Path) -> Result<(Vec<Ins>, String), ImportError> {
    let mut rdr = csv::ReaderBuilder::new()
        .trim(csv::Trim::All)
        .from_path(path)
        .map_err(|e| ImportError::format(path, format!("cannot open INS file: {e}")))?;
    let headers = rdr.headers().map_err(|e| ImportError::format(path, format!("cannot read the header: {e}")))?.clone();
    let col = |name: &str| headers.iter().position(|h| h.eq_ignore_ascii_case(name));
    let need = ["timestamp", "ins_status", "northing", "easting", "yaw"];
    let missing: Vec<&str> = need.iter().copied().filter(|c| col(c).is_none()).collect();
    if !missing.is_empty() {
        return Err(ImportError::format(
            path,
            format!("missing INS column(s) {}; expected the RobotCar ins.csv header", missing.join(", ")),
        ));
    }
    let [ct, cs, cn, ce, cy] = need.map(|c| col(c).expect("checked"));
    let cz = col("utm_zone");
    let mut rows = Vec::new();
    let mut zone = String::new();
    for (i, rec) in rdr.records().enumerate() {
        let rec = rec.map_err(|e| ImportError::format(path, format!("line {}: {e}", i + 2)))?;
        let num = |c: usize| rec.get(c).and_then(|v| v.parse::<f64>().ok()).filter(|v| v.is_finite());
        let (Some(t), Some(n), Some(e), Some(y)) =
            (rec.get(ct).and_then(|v| v.parse::<i64>().ok()), num(cn), num(ce), num(cy))
        else {
            return Err(ImportError::format(
                path,
                format!("line {}: non-numeric or non-finite timestamp/northing/easting/yaw", i + 2),
            ));
        };
        if zone.is_empty() {
            if let Some(z) = cz.and_then(|c| rec.get(c)) {
                zone = z.to_string();
            }
        }
        rows.push(Ins { t, good: rec.get(cs) == Some(INS_GOOD), northing: n, easting: e, yaw: y });
    }
    rows.sort_by_key(|r| r.t);
    Ok((rows, zone))
}

/// Pose at time `t` between two good INS rows: (easting, northing, yaw_ins) or a skip reason.
fn interpolate(rows: &[Ins], t: i64) -> Result<(f64, f64, f64), &'static str> {
    let i = rows.partition_point(|r| r.t <= t);
    if i == 0 || i == rows.len() {
        return Err("outside the INS time range");
    }
    let (a, b) = (&rows[i - 1], &rows[i]);
    if !a.good || !b.good {
        return Err("INS status is not INS_SOLUTION_GOOD");
    }
    // In f64: hostile timestamps far apart must not overflow an i64 difference.
    let alpha = if b.t == a.t { 0.0 } else { (t as f64 - a.t as f64) / (b.t as f64 - a.t as f64) };
    let yaw = wrap_angle(a.yaw + alpha * wrap_angle(b.yaw - a.yaw));
    Ok((a.easting + alpha * (b.easting - a.easting), a.northing + alpha * (b.northing - a.northing), yaw))
}

/// Reads every traversal's timestamps and INS, returning items in (traversal, time) order.
pub fn read(opts: &RobotcarOptions) -> Result<(Vec<ImportItem>, ManifestParts, ImportReport), ImportError> {
    let root = &opts.root;
    let mut dates = opts.sequences.clone();
    if dates.is_empty() {
        let rd = std::fs::read_dir(root).map_err(|source| ImportError::Io { path: root.clone(), source })?;
        for e in rd.flatten() {
            if e.path().join("stereo.timestamps").is_file() {
                dates.push(e.file_name().to_string_lossy().into_owned());
            }
        }
        dates.sort();
    }
    if dates.is_empty() {
        return Err(ImportError::format(
            root,
            "no traversal folder with a stereo.timestamps file; expected <root>/<date>/stereo.timestamps",
        ));
    }
    let mut conds = Names::default();
    let mut report = ImportReport::default();
    let mut items = Vec::new();
    let mut sequences = Vec::new();
    let mut zone = String::new();
    for (si, date) in dates.iter().enumerate() {
        let dir = root.join(date);
        let ts_path = dir.join("stereo.timestamps");
        let ins_path = dir.join("gps").join("ins.csv");
        let ts_text =
            std::fs::read_to_string(&ts_path).map_err(|source| ImportError::Io { path: ts_path.clone(), source })?;
        if !ins_path.is_file() {
            return Err(ImportError::format(
                &ins_path,
                format!("missing; traversal {date} needs gps/ins.csv (download the GPS/INS archive of that date)"),
            ));
        }
        let (ins, z) = read_ins(&ins_path)?;
        if zone.is_empty() {
            zone = z;
        }
        let condition = KNOWN_DATES.iter().find(|d| d.0 == date).map(|d| d.1).unwrap_or("unlabelled");
        let cond = conds.id(condition) as u8;
        let split = if *date == opts.reference {
            Split::Reference
        } else if opts.queries.contains(date) {
            Split::Query
        } else {
            Split::Train
        };
        for (k, line) in ts_text.lines().enumerate().filter(|(_, l)| !l.trim().is_empty()) {
            report.read += 1;
            let Some(t) = line.split_whitespace().next().and_then(|v| v.parse::<i64>().ok()) else {
                report
                    .skip("malformed stereo.timestamps line", || format!("{}:{}: {line:?}", ts_path.display(), k + 1));
                continue;
            };
            if k % opts.every.max(1) != 0 {
                report.skip("subsampled (--every)", || format!("{date}/{t}"));
                continue;
            }
            let path = dir.join("stereo").join("centre").join(format!("{t}.png"));
            if !path.is_file() {
                report.skip("image file missing", || path.display().to_string());
                continue;
            }
            match interpolate(&ins, t) {
                Ok((e, n, yaw_ins)) => items.push(ImportItem {
                    path,
                    meta: ImageMeta {
                        easting: e,
                        northing: n,
                        yaw: wrap_angle(std::f64::consts::FRAC_PI_2 - yaw_ins),
                        timestamp_us: t,
                        sequence: si as u32,
                        condition: cond,
                        split,
                        width: 0,
                        height: 0,
                    },
                }),
                Err(why) => report.skip(why, || format!("{date}/{t}")),
            }
        }
        sequences.push(SequenceInfo {
            name: date.clone(),
            conditions: vec![condition.to_string()],
            date: iso_date(date),
        });
    }
    let parts =
        ManifestParts { frame: Frame { kind: "utm".into(), zone }, conditions: conds.names, sequences, mining: None };
    Ok((items, parts, report))
}

fn iso_date(folder: &str) -> String {
    let p: Vec<&str> = folder.split('-').collect();
    if p.len() == 6 {
        format!("{}-{}-{}T{}:{}:{}", p[0], p[1], p[2], p[3], p[4], p[5])
    } else {
        String::new()
    }
}

/// Loads a raw stereo image (8-bit single channel, Bayer GBRG) as RGB at half resolution.
pub fn load(path: &Path) -> Result<RgbImage, String> {
    let img = image::open(path).map_err(|e| e.to_string())?;
    let gray = match img {
        image::DynamicImage::ImageLuma8(g) => g,
        other => return Err(format!("expected a single-channel Bayer image, found {:?}", other.color())),
    };
    let (w, h) = gray.dimensions();
    crate::bayer::gbrg_superpixel(gray.as_raw(), w, h)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn row(t: i64, good: bool, n: f64, e: f64, yaw: f64) -> Ins {
        Ins { t, good, northing: n, easting: e, yaw }
    }

    #[test]
    fn interpolation_wraps_yaw_and_needs_good_rows() {
        let pi = std::f64::consts::PI;
        let rows =
            [row(0, true, 0.0, 0.0, pi - 0.1), row(100, true, 10.0, 20.0, -pi + 0.1), row(200, false, 0.0, 0.0, 0.0)];
        let (e, n, y) = interpolate(&rows, 50).unwrap();
        assert!((e - 10.0).abs() < 1e-9 && (n - 5.0).abs() < 1e-9);
        assert!((y.abs() - pi).abs() < 1e-9, "yaw {y} should pass through ±π, not 0");
        assert_eq!(interpolate(&rows, 150), Err("INS status is not INS_SOLUTION_GOOD"));
        assert_eq!(interpolate(&rows, -5), Err("outside the INS time range"));
    }
}
