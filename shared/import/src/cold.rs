//! COLD Freiburg: `<root>/seq<k>_<condition><n>/std_cam/t<sec>_x<m>_y<m>_a<rad>.jpeg`.
//! The pose is in the file name (metres and radians in the lab's frame); the condition is the
//! folder name's word (cloudy, sunny, night).

use std::path::{Path, PathBuf};

use quarry_store::{Frame, ManifestParts, SequenceInfo, Split};

use crate::pipeline::{wrap_angle, ImportError, ImportItem, ImportReport, Names};
use quarry_store::ImageMeta;

/// What to import.
#[derive(Clone, Debug)]
pub struct ColdOptions {
    /// Root holding the sequence folders.
    pub root: PathBuf,
    /// Reference sequence folder.
    pub reference: String,
    /// Query sequence folders.
    pub queries: Vec<String>,
}

/// Parsed pose of a COLD file name: (seconds, x, y, angle).
pub fn parse_name(name: &str) -> Option<(f64, f64, f64, f64)> {
    let stem = name.strip_suffix(".jpeg").or_else(|| name.strip_suffix(".jpg"))?;
    let mut t = None;
    let (mut x, mut y, mut a) = (None, None, None);
    for part in stem.split('_') {
        let (k, v) = part.split_at(part.char_indices().nth(1)?.0);
        let v: f64 = v.parse().ok()?;
        match k {
            "t" => t = Some(v),
            "x" => x = Some(v),
            "y" => y = Some(v),
            "a" => a = Some(v),
            _ => return None,
        }
    }
    Some((t?, x?, y?, a?))
}

/// The condition word of a `seq<k>_<condition><n>` folder name.
pub fn condition_of(folder: &str) -> Option<String> {
    let rest = folder.split_once('_')?.1;
    let word: String = rest.chars().take_while(|c| c.is_ascii_alphabetic()).collect();
    (!word.is_empty()).then_some(word)
}

/// Reads every sequence folder's file names into items (folders sorted, files by time).
pub fn read(opts: &ColdOptions) -> Result<(Vec<ImportItem>, ManifestParts, ImportReport), ImportError> {
    let root = &opts.root;
    let rd = std::fs::read_dir(root).map_err(|source| ImportError::Io { path: root.clone(), source })?;
    let mut folders: Vec<String> = rd
        .flatten()
        .filter(|e| e.path().join("std_cam").is_dir())
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .collect();
    folders.sort();
    if folders.is_empty() {
        return Err(ImportError::format(root, "no seq<k>_<condition><n>/std_cam folder found"));
    }
    let mut conds = Names::default();
    let mut report = ImportReport::default();
    let mut items = Vec::new();
    let mut sequences = Vec::new();
    for (si, folder) in folders.iter().enumerate() {
        let Some(condition) = condition_of(folder) else {
            return Err(ImportError::format(&root.join(folder), "folder name is not seq<k>_<condition><n>"));
        };
        let cond = conds.id(&condition) as u8;
        let split = if *folder == opts.reference {
            Split::Reference
        } else if opts.queries.contains(folder) {
            Split::Query
        } else {
            Split::Train
        };
        let cam = root.join(folder).join("std_cam");
        let mut files: Vec<(f64, PathBuf, (f64, f64, f64))> = Vec::new();
        for e in std::fs::read_dir(&cam).map_err(|source| ImportError::Io { path: cam.clone(), source })?.flatten() {
            let name = e.file_name().to_string_lossy().into_owned();
            report.read += 1;
            match parse_name(&name) {
                Some((t, x, y, a)) => files.push((t, e.path(), (x, y, a))),
                None => report
                    .skip("file name is not t<sec>_x<m>_y<m>_a<rad>.jpeg", || cam.join(&name).display().to_string()),
            }
        }
        files.sort_by(|a, b| a.0.total_cmp(&b.0).then_with(|| a.1.cmp(&b.1)));
        for (t, path, (x, y, a)) in files {
            items.push(ImportItem {
                path,
                meta: ImageMeta {
                    easting: x,
                    northing: y,
                    yaw: wrap_angle(a),
                    timestamp_us: (t * 1e6).round() as i64,
                    sequence: si as u32,
                    condition: cond,
                    split,
                    width: 0,
                    height: 0,
                },
            });
        }
        sequences.push(SequenceInfo { name: folder.clone(), conditions: vec![condition], date: String::new() });
    }
    let parts = ManifestParts {
        frame: Frame { kind: "local".into(), zone: String::new() },
        conditions: conds.names,
        sequences,
        mining: Some(quarry_store::manifest::MiningRadii { r1_m: 1.0, r2_m: 4.0, max_yaw_deg: 30.0 }),
    };
    Ok((items, parts, report))
}

/// The path of an image inside a COLD root (used by fixtures).
pub fn image_path(root: &Path, folder: &str, t: f64, x: f64, y: f64, a: f64) -> PathBuf {
    root.join(folder).join("std_cam").join(format!("t{t:.6}_x{x:.6}_y{y:.6}_a{a:.6}.jpeg"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_file_and_folder_names() {
        assert_eq!(
            parse_name("t1159284435.943758_x-0.002568_y0.001038_a-0.001313.jpeg"),
            Some((1159284435.943758, -0.002568, 0.001038, -0.001313))
        );
        assert_eq!(parse_name("thumbs.db"), None);
        assert_eq!(condition_of("seq3_cloudy1").as_deref(), Some("cloudy"));
        assert_eq!(condition_of("seq2_night3").as_deref(), Some("night"));
    }
}
