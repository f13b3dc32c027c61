//! Every importer draws its splits by place: a test region, and a buffer around it, so that no
//! train image lies within 25 m (COLD: its 4 m negative radius) of an image the evaluation
//! uses. Each importer's layout is built here as tiny files along one 600 m route and imported
//! through the real `quarry` binary; `quarry store inspect` shows the separation, and a split
//! by traversal only (asked for) is named as such.

use std::path::Path;

use quarry_import::{bayer, mat};
use quarry_store::{RgbImage, Split, Store};

mod common;

use common::{ok, run};

/// A small picture that differs per `k`.
fn picture(w: u32, h: u32, k: u32) -> RgbImage {
    let mut img = RgbImage::new(w, h);
    for (i, p) in img.pixels.chunks_exact_mut(3).enumerate() {
        let (x, y) = (i as u32 % w, i as u32 / w);
        p.copy_from_slice(&[(x * 7 + k * 13) as u8, (y * 5 + k * 3) as u8, (k * 30) as u8]);
    }
    img
}

fn save(img: &RgbImage, path: &Path) {
    std::fs::create_dir_all(path.parent().unwrap()).unwrap();
    image::RgbImage::from_raw(img.width, img.height, img.pixels.clone()).unwrap().save(path).unwrap();
}

/// Places along the route: 31 of them, 20 m apart, easting 0..600.
const PLACES: u32 = 31;

fn easting(k: u32) -> f64 {
    20.0 * k as f64
}

/// Imports, then checks the store: every split a place-separated import needs, and no train
/// image within `buffer` metres of a test, query or reference image (brute force).
fn check(out: &Path, buffer: f64, report: &str) {
    assert!(report.contains("test region share:0.25") && report.contains(&format!("buffer {buffer} m")), "{report}");
    // SAFETY: the test's own store.
    let store = unsafe { Store::open(out) }.unwrap();
    let at = |split: Split| -> Vec<[f64; 2]> {
        store.entries().iter().filter(|e| e.split == split as u8).map(|e| [e.easting, e.northing]).collect()
    };
    let (train, held): (Vec<[f64; 2]>, Vec<[f64; 2]>) =
        (at(Split::Train), [Split::Test, Split::Query, Split::Reference].into_iter().flat_map(at).collect());
    assert!(!train.is_empty() && !at(Split::Query).is_empty() && !at(Split::Reference).is_empty(), "{report}");
    let nearest = train
        .iter()
        .flat_map(|p| held.iter().map(move |q| ((p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2)).sqrt()))
        .fold(f64::INFINITY, f64::min);
    assert!(nearest >= buffer, "{}: a train image {nearest:.1} m from an evaluated one\n{report}", out.display());
    let inspect = ok(&["store", "inspect", out.to_str().unwrap(), "--no-baseline"]);
    let line = inspect.lines().find(|l| l.contains("separation:")).expect("inspect prints the separation");
    assert!(line.contains(&format!("{nearest:.1} m")) && !line.contains("under"), "{line}");
}

#[test]
fn csv_without_a_split_column_is_split_by_place_and_none_is_named_when_asked_for() {
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("img");
    let mut csv = String::from("name,easting,northing,yaw,timestamp,sequence,condition\n");
    for (s, cond) in ["overcast", "night", "rain"].iter().enumerate() {
        for k in 0..PLACES {
            let name = format!("{cond}/{k}.png");
            save(&picture(32, 24, k + 40 * s as u32), &root.join(&name));
            csv += &format!("{name},{},{},0,{},{cond},{cond}\n", easting(k) + s as f64, s, k as u64 * 1_000_000);
        }
    }
    let list = tmp.path().join("list.csv");
    std::fs::write(&list, csv).unwrap();
    let out = tmp.path().join("csv");
    let (l, r, o) = (list.to_str().unwrap(), root.to_str().unwrap(), out.to_str().unwrap());
    let report = ok(&["store", "import", "csv", l, "--images", r, "--out", o, "--queries", "night"]);
    check(&out, 25.0, &report);
    // SAFETY: the test's own store.
    let store = unsafe { Store::open(&out) }.unwrap();
    assert!(store.entries().iter().any(|e| e.split == Split::Test as u8), "rain, neither reference nor query, tests");
    // Asked for explicitly: splits by traversal, and the output says what that means.
    let leaky = tmp.path().join("leaky");
    let lk = leaky.to_str().unwrap();
    let report =
        ok(&["store", "import", "csv", l, "--images", r, "--out", lk, "--queries", "night", "--test-region", "none"]);
    assert!(
        report.contains("no test region (--test-region none)") && report.contains("reports places trained on"),
        "{report}"
    );
    let inspect = ok(&["store", "inspect", lk, "--no-baseline"]);
    assert!(inspect.contains("under 25 m: evaluation reports places the network was trained on"), "{inspect}");
    // A region that cannot hold queries is refused before anything is written.
    let o2 = run(&["store", "import", "csv", l, "--images", r, "--out", o, "--test-region", "box:1000,0,2000,10"]);
    let err = String::from_utf8_lossy(&o2.stderr);
    assert!(!o2.status.success() && err.contains("0 reference and 0 query images"), "{err}");
}

#[test]
fn robotcar_pittsburgh_and_cold_are_split_by_place() {
    let tmp = tempfile::tempdir().unwrap();
    // RobotCar: the paper's reference date, one of its query dates and one more traversal.
    let rc = tmp.path().join("robotcar");
    for (s, date) in ["2014-12-02-15-30-08", "2014-12-17-18-18-43", "2014-06-26-09-24-58"].iter().enumerate() {
        let dir = rc.join(date);
        let mut ts = String::new();
        let mut ins = String::from("timestamp,ins_status,latitude,longitude,altitude,northing,easting,down,utm_zone,velocity_north,velocity_east,velocity_down,roll,pitch,yaw\n");
        for k in 0..PLACES {
            let t = 1_000_000 * (k as i64 + 1);
            ts += &format!("{t} 1\n");
            let raw = bayer::mosaic_gbrg(&picture(64, 48, k + 40 * s as u32));
            let p = dir.join("stereo/centre").join(format!("{t}.png"));
            std::fs::create_dir_all(p.parent().unwrap()).unwrap();
            image::GrayImage::from_raw(64, 48, raw).unwrap().save(&p).unwrap();
        }
        for k in 0..=PLACES + 1 {
            let t = 1_000_000 * k as i64;
            let e = easting(k) - 20.0 + s as f64;
            ins += &format!("{t},INS_SOLUTION_GOOD,51.7,-1.2,100,{},{e},0,30U,0,0,0,0,0,0\n", 5000.0 + s as f64);
        }
        std::fs::write(dir.join("stereo.timestamps"), ts).unwrap();
        std::fs::create_dir_all(dir.join("gps")).unwrap();
        std::fs::write(dir.join("gps/ins.csv"), ins).unwrap();
    }
    let out = tmp.path().join("rc-store");
    let report = ok(&["store", "import", "robotcar", rc.to_str().unwrap(), "--out", out.to_str().unwrap()]);
    check(&out, 25.0, &report);

    // Pittsburgh: database and queries of one .mat, 2×N UTM columns.
    use mat::write::*;
    let pitts = tmp.path().join("pitts");
    let (mut db, mut q, mut utm_db, mut utm_q) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    for k in 0..PLACES {
        db.push(format!("db/{k:06}_pitch1_yaw1.jpg"));
        q.push(format!("queries/{k:06}_pitch1_yaw1.jpg"));
        utm_db.extend([easting(k), 4_000_000.0]);
        utm_q.extend([easting(k) + 4.0, 4_000_002.0]);
    }
    for (k, n) in db.iter().chain(&q).enumerate() {
        save(&picture(64, 48, k as u32), &pitts.join(n));
    }
    let names = |v: &[String]| cellstr(&v.iter().map(|s| s.as_str()).collect::<Vec<_>>());
    let vars = [
        ("dbImageFns", names(&db)),
        ("qImageFns", names(&q)),
        ("utmDb", matrix(2, PLACES as usize, utm_db)),
        ("utmQ", matrix(2, PLACES as usize, utm_q)),
    ];
    let mat_path = tmp.path().join("pitts.mat");
    std::fs::write(&mat_path, to_bytes(&vars, false, "MATLAB 5.0 MAT-file")).unwrap();
    let out = tmp.path().join("pitts-store");
    let (m, p, o) = (mat_path.to_str().unwrap(), pitts.to_str().unwrap(), out.to_str().unwrap());
    let report = ok(&["store", "import", "pittsburgh", m, "--images", p, "--out", o]);
    check(&out, 25.0, &report);

    // COLD: poses in the file names, a lab 60 m long (places 2 m apart), buffered by its 4 m.
    let cold = tmp.path().join("cold");
    for (s, folder) in ["seq3_cloudy1", "seq3_cloudy2", "seq3_sunny1", "seq2_cloudy1"].iter().enumerate() {
        for k in 0..PLACES {
            let p = quarry_import::cold::image_path(
                &cold,
                folder,
                100.0 + k as f64,
                easting(k) / 10.0,
                0.1 * s as f64,
                0.0,
            );
            save(&picture(64, 48, k + 40 * s as u32), &p);
        }
    }
    let out = tmp.path().join("cold-store");
    let report = ok(&["store", "import", "cold", cold.to_str().unwrap(), "--out", out.to_str().unwrap()]);
    check(&out, 4.0, &report);
}

/// A file name of the field's layout: `@east@north@zone@letter@lat@lon@pano@tile@heading@pitch@roll@height@time@note@.jpg`.
fn vpr_name(e: f64, n: f64, zone: &str, heading: &str, time: &str, note: &str) -> String {
    format!("@{e}@{n}@{zone}@T@40.4@-79.9@pano@0@{heading}@0@0@2@{time}@{note}@.jpg")
}

#[test]
fn the_vpr_layout_is_read_from_its_file_names_with_clear_skips_and_one_zone() {
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("pitts30k");
    let img = |split: &str, set: &str, name: &str, k: u32| {
        save(&picture(32, 24, k), &root.join("images").join(split).join(set).join(name));
    };
    let (e0, n0) = (585_000.0, 4_477_000.0);
    let mut k = 0;
    for (split, offset, places) in [("train", 0.0, 20u32), ("val", 2000.0, 6), ("test", 4000.0, 8)] {
        for p in 0..places {
            let e = e0 + offset + 20.0 * p as f64;
            k += 1;
            img(split, "database", &vpr_name(e, n0, "17", "90", &format!("{}", 1000 + p), ""), k);
            k += 1;
            // Query names with empty fields: no heading on the test queries, a note per set.
            let heading = if split == "test" { "" } else { "180" };
            img(split, "queries", &vpr_name(e + 3.0, n0 + 2.0, "17", heading, "", "night"), k);
        }
    }
    // One train image right beside the test map (buffered to val), a malformed name, not an image.
    img("train", "database", &vpr_name(e0 + 4000.0, n0 + 5.0, "17", "90", "", ""), 99);
    img("train", "queries", "@abc@4477000@17@T@@@@@@@@@@@.jpg", 98);
    std::fs::write(root.join("images/train/queries/README.txt"), "not an image").unwrap();
    let out = tmp.path().join("vpr-store");
    let (r, o) = (root.to_str().unwrap(), out.to_str().unwrap());
    let report = ok(&["store", "import", "vpr", r, "--out", o]);
    assert!(report.contains("read 71, kept 69, skipped 2"), "{report}");
    assert!(
        report.contains("malformed file name") && report.contains("UTM easting \"abc\" is not a number"),
        "{report}"
    );
    assert!(report.contains("8 images without a heading: positives are not filtered by heading"), "{report}");
    assert!(report.contains("as the data set's folders give it") && report.contains("(1 images to val)"), "{report}");
    // SAFETY: the test's own store.
    let store = unsafe { Store::open(&out) }.unwrap();
    let m = store.manifest();
    assert_eq!((m.frame.kind.as_str(), m.frame.zone.as_str()), ("utm", "17T"));
    assert_eq!(m.mining.map(|r| r.max_yaw_deg), Some(180.0), "no heading filter");
    let count = |s: Split| store.entries().iter().filter(|e| e.split == s as u8).count();
    assert_eq!((count(Split::Train), count(Split::Reference), count(Split::Query)), (40, 8, 8));
    assert_eq!(count(Split::Val), 12 + 1, "val/* and the buffered train image");
    let first = &store.entries()[0];
    assert_eq!((first.easting, first.northing, first.timestamp_us), (e0, n0, 1000));
    assert!(first.yaw.abs() < 1e-9, "heading 90° (east) is yaw 0");
    assert!(m.conditions.contains(&"night".to_string()) && m.conditions.contains(&"database".to_string()));
    // The val folders are the validation set: raw pixels of val/queries against val/database.
    let ev = tmp.path().join("ev");
    let table = ok(&["eval", "--store", o, "--split", "val", "--out", ev.to_str().unwrap(), "--device", "cpu"]);
    assert!(table.contains("night (n=6)") && table.contains("raw pixels"), "{table}");
    // A file of another UTM zone is an error naming it.
    img("test", "queries", &vpr_name(e0, n0, "18", "0", "", ""), 97);
    let o2 = run(&["store", "import", "vpr", r, "--out", tmp.path().join("x").to_str().unwrap()]);
    let err = String::from_utf8_lossy(&o2.stderr);
    assert!(
        !o2.status.success() && err.contains("@18@T@") && err.contains("UTM zone 18T, but this store's zone is 17T"),
        "{err}"
    );
}

#[test]
fn nordland_is_cut_into_train_validation_and_test_stretches_along_the_line() {
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("nordland");
    // 40 frames a season (images-00010 … images-00400), one frame in summer only, two frames of
    // low texture (one in the test stretch).
    for (s, season) in ["summer", "winter"].iter().enumerate() {
        for f in 1..=40u32 {
            save(&picture(64, 32, f + 50 * s as u32), &root.join(season).join(format!("images-{:05}.png", f * 10)));
        }
    }
    save(&picture(64, 32, 99), &root.join("summer/images-00410.png"));
    std::fs::write(root.join("low_texture.txt"), "images-00010.png\nimages-00390.png\n").unwrap();
    let out = tmp.path().join("store");
    let (r, o) = (root.to_str().unwrap(), out.to_str().unwrap());
    let report = ok(&["store", "import", "nordland", r, "--out", o]);
    assert!(report.contains("frame in one season only") && report.contains("40 frames in both seasons"), "{report}");
    // SAFETY: the test's own store.
    let store = unsafe { Store::open(&out) }.unwrap();
    let frames = |split: Split, season: u8| -> Vec<u32> {
        let cond = |c: u8| if season == 1 { c >= 1 } else { c == 0 };
        let mut v: Vec<u32> = store
            .entries()
            .iter()
            .filter(|e| e.split == split as u8 && cond(e.condition))
            .map(|e| (e.easting / 100.0) as u32)
            .collect();
        v.sort_unstable();
        v
    };
    // Train the first half (frames 1-20), 2 left out, validation 23-30, 2 left out, test 33-40.
    assert_eq!(frames(Split::Train, 0), (1..=20).collect::<Vec<_>>());
    assert_eq!(frames(Split::Train, 1), (1..=20).collect::<Vec<_>>());
    assert_eq!(frames(Split::Val, 0), (23..=30).collect::<Vec<_>>());
    assert_eq!(frames(Split::Reference, 0), (33..=40).collect::<Vec<_>>());
    assert_eq!(frames(Split::Query, 1), (33..=40).collect::<Vec<_>>());
    let low = store.entries().iter().filter(|e| e.condition == 2).count();
    assert_eq!(low, 1, "the test stretch's low-texture winter query has its own condition");
    assert_eq!(store.manifest().mining.map(|m| (m.r1_m, m.r2_m)), Some((10.0, 150.0)));
    // Evaluated at the same frame (50 m) and ±1 frame (150 m), the validation stretch apart.
    let ev = tmp.path().join("ev");
    let test = ok(&["eval", "--store", o, "--out", ev.to_str().unwrap(), "--device", "cpu"]);
    assert!(test.contains("winter (n=7)") && test.contains("50m  150m") && test.contains("Recall@N (50 m)"), "{test}");
    let val = ok(&["eval", "--store", o, "--split", "val", "--out", ev.to_str().unwrap(), "--device", "cpu"]);
    assert!(val.contains("winter (n=8)"), "{val}");
}
