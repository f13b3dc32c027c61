//! Every importer against a small fixture written here in the dataset's exact layout.

use std::path::Path;

use quarry_import::{bayer, cold, csv_import, mat, pipeline, pittsburgh, robotcar, ImportOptions};
use quarry_store::{Codec, EncodeOptions, RgbImage, Split, Store};

fn picture(w: u32, h: u32, k: u32) -> RgbImage {
    let mut img = RgbImage::new(w, h);
    for (i, p) in img.pixels.chunks_exact_mut(3).enumerate() {
        let (x, y) = (i as u32 % w, i as u32 / w);
        p.copy_from_slice(&[((x + k * 40) % 256) as u8, ((y * 2) % 256) as u8, (k * 30 % 256) as u8]);
    }
    img
}

fn save(img: &RgbImage, path: &Path) {
    std::fs::create_dir_all(path.parent().unwrap()).unwrap();
    image::RgbImage::from_raw(img.width, img.height, img.pixels.clone()).unwrap().save(path).unwrap();
}

fn options(out: &Path) -> ImportOptions {
    ImportOptions {
        out: out.to_path_buf(),
        encode: EncodeOptions { codec: Codec::Png, ..Default::default() },
        longer_side: 240,
        resume: false,
        source: "test".into(),
    }
}

fn open(dir: &Path) -> Store {
    // SAFETY: private test directory, not modified while open.
    unsafe { Store::open(dir) }.unwrap()
}

#[test]
fn csv_import_reads_keeps_and_skips_with_reasons() {
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("imgs");
    for k in 0..3 {
        save(&picture(320, 240, k), &root.join(format!("{k}.png")));
    }
    let csv = tmp.path().join("list.csv");
    std::fs::write(
        &csv,
        "name,easting,northing,yaw,timestamp,sequence,condition,split\n\
         0.png,1.0,2.0,0.5,100,runA,day,reference\n\
         1.png,3.0,4.0,7.0,200,runA,day,\n\
         2.png,5.0,6.0,0.1,300,runB,night,query\n\
         missing.png,1,1,0,1,runB,night,\n\
         0.png,abc,1,0,1,runB,night,\n",
    )
    .unwrap();
    let (items, parts, report) = csv_import::read(&csv, &root, Some(Split::Train)).unwrap();
    assert_eq!(report.read, 5);
    assert_eq!(report.skipped_total(), 2);
    assert!(report.to_string().contains("image file missing"), "{report}");
    let out = tmp.path().join("store");
    let report = pipeline::write_store(&items, parts, &options(&out), report, &pipeline::load_rgb, &|_, _| {}).unwrap();
    assert_eq!(report.kept, 3);
    let s = open(&out);
    assert_eq!(s.len(), 3);
    assert_eq!((s.entries()[0].width, s.entries()[0].height), (240, 180));
    assert_eq!(s.entries()[0].split, Split::Reference as u8);
    assert_eq!(s.entries()[1].split, Split::Train as u8);
    assert!((s.entries()[1].yaw - (7.0 - std::f64::consts::TAU)).abs() < 1e-9, "yaw wrapped");
    assert_eq!(s.manifest().conditions, vec!["day", "night"]);
    assert_eq!(s.manifest().sequences.len(), 2);

    std::fs::write(&csv, "name,easting,northing,timestamp\n0.png,1,2,3\n").unwrap();
    let err = csv_import::read(&csv, &root, Some(Split::Train)).unwrap_err().to_string();
    assert!(err.contains("missing column(s) yaw, sequence, condition") && err.contains("list.csv"), "{err}");
}

#[test]
fn robotcar_layout_with_bayer_images_and_ins_interpolation() {
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("robotcar");
    let date = "2014-12-02-15-30-08";
    let dir = root.join(date);
    let stamps = [1_000_000i64, 1_050_000, 1_100_000, 1_400_000, 2_000_000];
    let mut ts = String::new();
    for (k, t) in stamps.iter().enumerate() {
        ts.push_str(&format!("{t} 1\n"));
        if k == 4 {
            continue; // listed but missing on disk
        }
        let raw = bayer::mosaic_gbrg(&picture(1280, 960, k as u32));
        let p = dir.join("stereo/centre").join(format!("{t}.png"));
        std::fs::create_dir_all(p.parent().unwrap()).unwrap();
        image::GrayImage::from_raw(1280, 960, raw).unwrap().save(&p).unwrap();
    }
    std::fs::write(dir.join("stereo.timestamps"), ts).unwrap();
    std::fs::create_dir_all(dir.join("gps")).unwrap();
    let pi = std::f64::consts::PI;
    // Columns in RobotCar's order, including ones the importer ignores.
    let mut ins = String::from("timestamp,ins_status,latitude,longitude,altitude,northing,easting,down,utm_zone,velocity_north,velocity_east,velocity_down,roll,pitch,yaw\n");
    for (t, status, n, e, yaw) in [
        (900_000i64, "INS_SOLUTION_GOOD", 100.0, 200.0, pi - 0.05),
        (1_100_000, "INS_SOLUTION_GOOD", 102.0, 204.0, -pi + 0.05),
        (1_300_000, "INS_SOLUTION_GOOD", 104.0, 208.0, 0.0),
        (1_500_000, "INS_ALIGNING", 106.0, 212.0, 0.0),
        (2_100_000, "INS_SOLUTION_GOOD", 106.0, 212.0, 0.0),
    ] {
        ins.push_str(&format!("{t},{status},51.7,-1.2,100,{n},{e},0,30U,0,0,0,0,0,{yaw}\n"));
    }
    std::fs::write(dir.join("gps/ins.csv"), ins).unwrap();
    let opts = robotcar::RobotcarOptions {
        root: root.clone(),
        sequences: vec![],
        reference: date.into(),
        queries: vec![],
        every: 1,
    };
    let (items, parts, report) = robotcar::read(&opts).unwrap();
    assert_eq!(report.read, 5);
    assert_eq!(report.skipped.get("image file missing"), Some(&1));
    assert_eq!(report.skipped.get("INS status is not INS_SOLUTION_GOOD"), Some(&1), "{report}");
    assert_eq!(items.len(), 3);
    // t = 1.0 s lies halfway between the first two INS rows: position halfway, yaw through ±π.
    assert!((items[0].meta.northing - 101.0).abs() < 1e-9 && (items[0].meta.easting - 202.0).abs() < 1e-9);
    let ins_yaw = pi; // halfway between π−0.05 and −π+0.05 across the wrap
    let want = pipeline::wrap_angle(std::f64::consts::FRAC_PI_2 - ins_yaw);
    assert!((pipeline::wrap_angle(items[0].meta.yaw - want)).abs() < 1e-9, "yaw {} want {want}", items[0].meta.yaw);
    assert_eq!(parts.frame.zone, "30U");
    assert_eq!(parts.conditions, vec!["overcast"]);
    let out = tmp.path().join("store");
    let report = pipeline::write_store(&items, parts, &options(&out), report, &robotcar::load, &|_, _| {}).unwrap();
    assert_eq!(report.kept, 3);
    let s = open(&out);
    assert_eq!((s.entries()[0].width, s.entries()[0].height), (240, 180));
    assert_eq!(s.entries()[0].split, Split::Reference as u8);
    let img = s.decode(1).unwrap();
    // Demosaiced colours follow the source picture (blue channel is constant k*30 for k = 1).
    let mean_b: f64 = img.pixels.chunks_exact(3).map(|p| p[2] as f64).sum::<f64>() / (240.0 * 180.0);
    assert!((mean_b - 30.0).abs() < 2.0, "{mean_b}");

    std::fs::remove_file(dir.join("gps/ins.csv")).unwrap();
    let err = robotcar::read(&opts).unwrap_err().to_string();
    assert!(err.contains("ins.csv") && err.contains("missing"), "{err}");
}

#[test]
fn pittsburgh_dbstruct_and_plain_variants() {
    use mat::write::*;
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("pitts");
    let db = [
        "000/000000_pitch1_yaw1.jpg",
        "000/000000_pitch2_yaw1.jpg",
        "000/000001_pitch1_yaw4.jpg",
        "000/000002_pitch1_yaw2.jpg",
    ];
    let q = ["queries/000000_pitch1_yaw1.jpg"];
    for (k, n) in db.iter().chain(q.iter()).enumerate() {
        save(&picture(640, 480, k as u32), &root.join(n));
    }
    // utm is 2×N column-major: (easting, northing) per column. The last reference is 500 m away.
    let utm_db = matrix(2, 4, vec![500.0, 600.0, 500.0, 600.0, 520.0, 610.0, 1000.0, 600.0]);
    let utm_q = matrix(2, 1, vec![505.0, 605.0]);
    let db_struct = mat::Value::Struct {
        dims: vec![1, 1],
        fields: vec![
            "whichSet".into(),
            "dbImageFns".into(),
            "utmDb".into(),
            "qImageFns".into(),
            "utmQ".into(),
            "numImages".into(),
        ],
        elems: vec![vec![
            string("test"),
            cellstr(&db),
            utm_db.clone(),
            cellstr(&q),
            utm_q.clone(),
            matrix(1, 1, vec![4.0]),
        ]],
    };
    let variants = [
        (
            "struct.mat",
            to_bytes(&[("dbStruct", db_struct)], true, "MATLAB 5.0 MAT-file Platform: posix, Created by: scipy"),
        ),
        (
            "plain.mat",
            to_bytes(
                &[("dbImageFns", cellstr(&db)), ("qImageFns", cellstr(&q)), ("utmDb", utm_db), ("utmQ", utm_q)],
                false,
                "MATLAB 5.0 MAT-file, Platform: GLNXA64",
            ),
        ),
    ];
    for (name, bytes) in variants {
        let mat_path = tmp.path().join(name);
        std::fs::write(&mat_path, bytes).unwrap();
        let opts = pittsburgh::PittsburghOptions {
            mat: mat_path,
            images: root.clone(),
            queries_root: None,
            keep_pitch2: false,
            max_ref_dist: 100.0,
        };
        let (items, parts, report) = pittsburgh::read(&opts).unwrap();
        assert_eq!(report.read, 5, "{name}");
        assert_eq!(report.skipped.get("pitch-2 view"), Some(&1), "{name}: {report}");
        assert_eq!(report.skipped.get("reference farther than --max-ref-dist from every query"), Some(&1));
        assert_eq!(items.len(), 3);
        assert_eq!(items.iter().filter(|i| i.meta.split == Split::Query).count(), 1);
        assert_eq!((items[1].meta.easting, items[1].meta.northing), (520.0, 610.0));
        let out = tmp.path().join(format!("store-{name}"));
        pipeline::write_store(&items, parts, &options(&out), report, &pipeline::load_rgb, &|_, _| {}).unwrap();
        assert_eq!(open(&out).len(), 3);
        let keep_all = pittsburgh::PittsburghOptions { keep_pitch2: true, max_ref_dist: 0.0, ..opts };
        assert_eq!(pittsburgh::read(&keep_all).unwrap().0.len(), 5);
    }
    std::fs::write(tmp.path().join("bad.mat"), to_bytes(&[("x", matrix(1, 1, vec![1.0]))], false, "MATLAB 5.0"))
        .unwrap();
    let bad = pittsburgh::PittsburghOptions {
        mat: tmp.path().join("bad.mat"),
        images: root,
        queries_root: None,
        keep_pitch2: false,
        max_ref_dist: 100.0,
    };
    let err = pittsburgh::read(&bad).unwrap_err().to_string();
    assert!(err.contains("dbImageFns") && err.contains("bad.mat"), "{err}");
}

#[test]
fn cold_file_names_give_poses_and_folders_give_conditions() {
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("cold");
    let mut k = 0;
    for folder in ["seq3_cloudy1", "seq3_sunny1", "seq3_cloudy2"] {
        for i in 0..3 {
            let p = cold::image_path(&root, folder, 1000.0 + i as f64, i as f64 * 0.5, -0.25, 0.1 * i as f64);
            save(&picture(640, 480, k), &p);
            k += 1;
        }
    }
    std::fs::write(root.join("seq3_sunny1/std_cam/notes.txt"), "x").unwrap();
    let opts = cold::ColdOptions {
        root: root.clone(),
        reference: "seq3_cloudy1".into(),
        queries: vec!["seq3_cloudy2".into(), "seq3_sunny1".into()],
    };
    let (items, parts, report) = cold::read(&opts).unwrap();
    assert_eq!(report.read, 10);
    assert_eq!(report.skipped_total(), 1);
    assert_eq!(items.len(), 9);
    assert_eq!(parts.conditions, vec!["cloudy", "sunny"]);
    let first = &items[0]; // folders sorted: seq3_cloudy1 first
    assert_eq!(first.meta.split, Split::Reference);
    assert_eq!((first.meta.easting, first.meta.northing), (0.0, -0.25));
    assert_eq!(items[3].meta.split, Split::Query);
    let out = tmp.path().join("store");
    let report = pipeline::write_store(&items, parts, &options(&out), report, &pipeline::load_rgb, &|_, _| {}).unwrap();
    assert_eq!(report.kept, 9);
    assert_eq!(open(&out).len(), 9);
}

#[test]
fn unreadable_images_are_skipped_and_import_resumes() {
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("imgs");
    let mut rows = String::from("name,easting,northing,yaw,timestamp,sequence,condition\n");
    for k in 0..6 {
        save(&picture(64, 48, k), &root.join(format!("{k}.png")));
        rows.push_str(&format!("{k}.png,{k},0,0,{k},s,day\n"));
    }
    std::fs::write(root.join("2.png"), b"this is not a png").unwrap();
    let csv = tmp.path().join("l.csv");
    std::fs::write(&csv, rows).unwrap();
    let (items, parts, report) = csv_import::read(&csv, &root, Some(Split::Train)).unwrap();
    let out = tmp.path().join("store");
    let report =
        pipeline::write_store(&items, parts.clone(), &options(&out), report, &pipeline::load_rgb, &|_, _| {}).unwrap();
    assert_eq!((report.kept, report.skipped_total()), (5, 1));
    assert!(report.to_string().contains("2.png"), "{report}");
    // Resuming a finished import is a fresh build: same result.
    let mut o = options(&out);
    o.resume = true;
    let report2 =
        pipeline::write_store(&items, parts, &o, Default::default(), &pipeline::load_rgb, &|_, _| {}).unwrap();
    assert_eq!(report2.kept, 5);
    assert_eq!(open(&out).len(), 5);
}
