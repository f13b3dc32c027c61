//! Hostile importer inputs end with an error naming the file (and the line or field) or with
//! rows skipped and counted, never a panic: random and mutated CSVs, RobotCar `ins.csv` files
//! with random and non-finite fields, and image names that try to leave the image root.

use std::path::Path;

use proptest::prelude::*;
use quarry_import::{csv_import, robotcar};
use quarry_store::Split;

const GOOD_CSV: &str = "name,easting,northing,yaw,timestamp,sequence,condition,split\n\
    a.jpg,1.5,2.5,0.1,1000,s0,overcast,train\n\
    b.jpg,3.5,-2.5,-3.1,2000,s1,night,query\n";

fn write(p: &Path, bytes: &[u8]) {
    std::fs::create_dir_all(p.parent().unwrap()).unwrap();
    std::fs::write(p, bytes).unwrap();
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(200))]

    #[test]
    fn random_and_mutated_csvs_never_panic(
        flips in proptest::collection::vec((any::<usize>(), any::<u8>()), 0..10),
        random in proptest::collection::vec(any::<u8>(), 0..400),
    ) {
        let tmp = tempfile::tempdir().unwrap();
        let imgs = tmp.path().join("imgs");
        write(&imgs.join("a.jpg"), b"not really a jpeg");
        write(&imgs.join("b.jpg"), b"not really a jpeg");
        let mut b = GOOD_CSV.as_bytes().to_vec();
        for (i, v) in flips {
            let i = i % b.len();
            b[i] ^= v;
        }
        for bytes in [b, random] {
            let p = tmp.path().join("list.csv");
            write(&p, &bytes);
            match csv_import::read(&p, &imgs, Some(Split::Train)) {
                Ok((items, _, report)) => {
                    prop_assert!(items.len() as u64 + report.skipped_total() <= report.read);
                    for it in &items {
                        prop_assert!(it.path.starts_with(&imgs), "{} left the root", it.path.display());
                        prop_assert!(it.meta.easting.is_finite() && it.meta.northing.is_finite() && it.meta.yaw.is_finite());
                    }
                }
                Err(e) => prop_assert!(e.to_string().contains("list.csv"), "{}", e),
            }
        }
    }

    #[test]
    fn random_ins_files_never_panic(
        rows in proptest::collection::vec(
            (any::<i64>(), prop_oneof![Just("INS_SOLUTION_GOOD".to_string()), "[A-Z_]{0,8}"], any::<f64>(), any::<f64>(), any::<f64>()),
            0..8,
        ),
        stamps in proptest::collection::vec(any::<i64>(), 0..6),
    ) {
        let tmp = tempfile::tempdir().unwrap();
        let dir = tmp.path().join("2014-12-02-15-30-08");
        let mut ins = String::from("timestamp,ins_status,latitude,longitude,altitude,northing,easting,down,utm_zone,velocity_north,velocity_east,velocity_down,roll,pitch,yaw\n");
        for (t, s, n, e, y) in &rows {
            ins.push_str(&format!("{t},{s},0,0,0,{n},{e},0,30U,0,0,0,0,0,{y}\n"));
        }
        write(&dir.join("gps/ins.csv"), ins.as_bytes());
        let ts: String = stamps.iter().map(|t| format!("{t} 1\n")).collect();
        write(&dir.join("stereo.timestamps"), ts.as_bytes());
        let opts = robotcar::RobotcarOptions {
            root: tmp.path().to_path_buf(),
            sequences: vec![],
            reference: "2014-12-02-15-30-08".into(),
            queries: vec![],
            every: 1,
        };
        match robotcar::read(&opts) {
            Ok((items, _, _)) => {
                for it in &items {
                    prop_assert!(it.meta.easting.is_finite() && it.meta.northing.is_finite() && it.meta.yaw.is_finite());
                }
            }
            Err(e) => {
                let m = e.to_string();
                prop_assert!(m.contains("ins.csv") || m.contains("stereo.timestamps") || m.contains("2014"), "{}", m);
            }
        }
    }
}

#[test]
fn csv_names_outside_the_image_root_are_skipped_with_their_reason() {
    let tmp = tempfile::tempdir().unwrap();
    let imgs = tmp.path().join("imgs");
    write(&imgs.join("ok.jpg"), b"x");
    write(&tmp.path().join("secret.jpg"), b"x");
    let csv = format!(
        "name,easting,northing,yaw,timestamp,sequence,condition\n\
         ok.jpg,1,2,0,1,s,c\n../secret.jpg,1,2,0,1,s,c\n{},1,2,0,1,s,c\nnan.jpg,NaN,2,0,1,s,c\n",
        tmp.path().join("secret.jpg").display()
    );
    let p = tmp.path().join("list.csv");
    write(&p, csv.as_bytes());
    let (items, _, report) = csv_import::read(&p, &imgs, Some(Split::Train)).unwrap();
    assert_eq!(items.len(), 1);
    assert_eq!(report.skipped_total(), 3);
    let why = format!("{report:?}");
    assert!(why.contains("leaves the image root") && why.contains("non-numeric"), "{why}");
}
