//! `quarry localize` on a tiny world: queries at known places (a store's test-region images,
//! and the same pixels as plain image files) are localized by their top-1 database image; the
//! database's descriptors are computed once per store and weights, and a file that does not
//! decode is named, not answered.

#[path = "common/checkpoint.rs"]
mod checkpoint;
mod common;

use std::path::Path;
use std::process::{Command, Output};

use quarry_store::{Split, Store};
use quarry_trainer::Arch;

fn localize(args: &[&str]) -> (Output, String) {
    let o = Command::new(env!("CARGO_BIN_EXE_quarry"))
        .arg("localize")
        .args(["--device", "cpu", "--threads", "1", "--pca-images", "300"])
        .args(args)
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&o.stdout).to_string() + &String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "quarry localize {args:?} failed:\n{text}");
    (o, text)
}

fn answers(path: &Path) -> Vec<serde_json::Value> {
    serde_json::from_str::<serde_json::Value>(&std::fs::read_to_string(path).unwrap())
        .unwrap()
        .as_array()
        .unwrap()
        .clone()
}

#[test]
fn queries_at_known_places_are_localized_and_the_database_is_described_once() {
    let tmp = tempfile::tempdir().unwrap();
    let (store_dir, ckpt) = (tmp.path().join("store"), tmp.path().join("ckpt"));
    common::tiny_store(&store_dir);
    // A randomly initialised small CNN: what is tested is the way from images to positions,
    // which a trained network only makes more accurate.
    checkpoint::random(&ckpt, Arch::Small, 1);
    // SAFETY: a store this test built and nothing modifies.
    let store = unsafe { Store::open(&store_dir) }.unwrap();
    let e = store.entries();
    let reference = e.iter().find(|x| x.split == Split::Reference as u8).unwrap().condition;
    // Same-condition queries of the test region: other traversals (lane offsets, GPS drift,
    // cars) of the reference's condition, matched against the reference traversal.
    let same: Vec<u64> =
        e.iter().filter(|x| x.split == Split::Test as u8 && x.condition == reference).map(|x| x.image_id).collect();
    assert!(same.len() >= 10, "the tiny world has same-condition test images ({})", same.len());
    let s = store_dir.to_str().unwrap();
    let c = ckpt.to_str().unwrap();
    let json = tmp.path().join("out/answers.json");
    // The store's test-region images as queries, into `out`.
    let by_store = |out: &Path| {
        localize(&[
            "--database",
            s,
            "--checkpoint",
            c,
            "--queries",
            s,
            "--query-images",
            "test",
            "--out",
            out.to_str().unwrap(),
        ])
        .1
    };
    let first = by_store(&json);
    assert!(first.contains("descriptors computed"), "{first}");
    let got = answers(&json);
    // The reference traversal's median spacing: how far apart its images were taken.
    let refs: Vec<_> = e.iter().filter(|x| x.split == Split::Reference as u8).collect();
    let mut gaps: Vec<f64> =
        refs.windows(2).map(|w| (w[1].easting - w[0].easting).hypot(w[1].northing - w[0].northing)).collect();
    gaps.sort_by(f64::total_cmp);
    let spacing = gaps[gaps.len() / 2];
    let same_errors: Vec<f64> = got
        .iter()
        .filter(|a| same.contains(&a["query"].as_str().unwrap().parse::<u64>().unwrap()))
        .map(|a| a["error_m"].as_f64().unwrap())
        .collect();
    assert_eq!(same_errors.len(), same.len(), "every same-condition query answered");
    let mut sorted = same_errors.clone();
    sorted.sort_by(f64::total_cmp);
    assert!(
        sorted[sorted.len() / 2] <= 2.0 * spacing,
        "median error within 2 x the spacing ({spacing:.1} m): {sorted:?}"
    );
    for a in &got {
        let top = a["top"].as_array().unwrap();
        assert_eq!(top.len(), 5, "{a}");
        let d: Vec<f64> = top.iter().map(|n| n["distance"].as_f64().unwrap()).collect();
        assert!(d.windows(2).all(|w| w[0] <= w[1]), "nearest first: {d:?}");
        assert_eq!(a["estimate"][0], top[0]["easting"], "the estimate is the top-1's position");
        let id = top[0]["id"].as_u64().unwrap() as usize;
        assert_eq!(e[id].split, Split::Reference as u8, "the database is the reference traversal");
    }
    // Again: the database's descriptors come from the cache beside the checkpoint.
    let csv = tmp.path().join("answers.csv");
    let again = by_store(&csv);
    assert!(again.contains("descriptors reused"), "{again}");
    let rows = std::fs::read_to_string(&csv).unwrap();
    assert!(rows
        .starts_with("query,rank,db_id,db_easting,db_northing,db_yaw,distance,query_easting,query_northing,error_m\n"));
    assert_eq!(rows.lines().count(), 1 + 5 * got.len(), "one row per query and neighbour");
    // Plain image files without positions. Views rendered halfway between two reference images
    // of the test region (places the database does not hold) are localized within the spacing.
    let folder = tmp.path().join("photos");
    std::fs::create_dir(&folder).unwrap();
    let world = quarry_world::World::generate(quarry_world::WorldConfig::new(3, 700));
    let ref_poses: Vec<_> =
        world.poses.iter().filter(|p| e[p.image_id as usize].split == Split::Reference as u8).collect();
    let mut rendered = Vec::new();
    for pair in ref_poses.windows(2).step_by(ref_poses.len() / 8).take(8) {
        let (a, b) = (pair[0], pair[1]);
        let mut mid = *a;
        mid.route_s = (a.route_s + b.route_s) / 2.0;
        mid.true_x = (a.true_x + b.true_x) / 2.0;
        mid.true_y = (a.true_y + b.true_y) / 2.0;
        mid.true_yaw = a.true_yaw + quarry_world::wrap(b.true_yaw - a.true_yaw) / 2.0;
        mid.t_us = (a.t_us + b.t_us) / 2;
        let img = world.render(&mid);
        let name = format!("rendered{:02}.png", rendered.len());
        image::RgbImage::from_raw(img.width, img.height, img.pixels).unwrap().save(folder.join(&name)).unwrap();
        rendered.push((name, [(a.x + b.x) / 2.0, (a.y + b.y) / 2.0]));
    }
    // The same pixels as three store queries give the same answers; a file that does not
    // decode is named and left out.
    for &id in &same[..3] {
        let img = store.decode(id).unwrap();
        image::RgbImage::from_raw(img.width, img.height, img.pixels)
            .unwrap()
            .save(folder.join(format!("q{id:05}.png")))
            .unwrap();
    }
    std::fs::write(folder.join("broken.jpg"), b"not a jpeg").unwrap();
    let from_files = tmp.path().join("files.json");
    let (_, said) = localize(&[
        "--database",
        s,
        "--checkpoint",
        c,
        "--images",
        folder.to_str().unwrap(),
        "--out",
        from_files.to_str().unwrap(),
    ]);
    assert!(said.contains("broken.jpg could not be decoded"), "{said}");
    let files = answers(&from_files);
    assert_eq!(files.len(), 3 + rendered.len(), "an answer for each image but the broken file");
    let mut off = Vec::new();
    for (name, truth) in &rendered {
        let f = files.iter().find(|f| f["query"] == name.as_str()).unwrap();
        let est = [f["estimate"][0].as_f64().unwrap(), f["estimate"][1].as_f64().unwrap()];
        let err = (est[0] - truth[0]).hypot(est[1] - truth[1]);
        if err > spacing {
            off.push(format!("{name}: rendered at {truth:?}, localized at {est:?}, {err:.1} m"));
        }
    }
    // Even an untrained network tells these places apart (it found 7 of the 8 when this was
    // written); a wrong id, position or ordering anywhere on the way would lose most of them.
    assert!(
        off.len() <= 2,
        "{} of {} rendered views farther than the spacing ({spacing:.1} m):\n{}",
        off.len(),
        rendered.len(),
        off.join("\n")
    );
    for (f, &id) in files.iter().filter(|f| f["query"].as_str().unwrap().starts_with('q')).zip(&same[..3]) {
        let from_store = got.iter().find(|a| a["query"].as_str() == Some(id.to_string().as_str())).unwrap();
        assert_eq!(f["query"], format!("q{id:05}.png"));
        assert_eq!(f["top"][0]["id"], from_store["top"][0]["id"], "the same pixels, the same answer");
        assert!(f["truth"].is_null() && f["error_m"].is_null(), "no position known: {f}");
    }
    // A folder of images with positions as the database (the reference traversal's images as
    // files, listed in a CSV): imported once into a store beside the checkpoint, then the same
    // rendered views are localized against it.
    let map = tmp.path().join("map");
    std::fs::create_dir(&map).unwrap();
    let mut csv = String::from("name,easting,northing,yaw,timestamp,sequence,condition\n");
    for r in &refs {
        let img = store.decode(r.image_id).unwrap();
        let name = format!("ref{:05}.png", r.image_id);
        image::RgbImage::from_raw(img.width, img.height, img.pixels).unwrap().save(map.join(&name)).unwrap();
        csv += &format!("{name},{},{},{},{},reference,overcast\n", r.easting, r.northing, r.yaw, r.timestamp_us);
    }
    std::fs::write(tmp.path().join("map.csv"), csv).unwrap();
    let from_map = tmp.path().join("map.json");
    let by_map = || {
        localize(&[
            "--database-csv",
            tmp.path().join("map.csv").to_str().unwrap(),
            "--database-root",
            map.to_str().unwrap(),
            "--checkpoint",
            c,
            "--images",
            folder.to_str().unwrap(),
            "--out",
            from_map.to_str().unwrap(),
        ])
        .1
    };
    let imported = by_map();
    assert!(imported.contains("imported into") && imported.contains("descriptors computed"), "{imported}");
    let mapped = answers(&from_map);
    let misses = rendered
        .iter()
        .filter(|(name, truth)| {
            let f = mapped.iter().find(|f| f["query"] == name.as_str()).unwrap();
            (f["estimate"][0].as_f64().unwrap() - truth[0]).hypot(f["estimate"][1].as_f64().unwrap() - truth[1])
                > spacing
        })
        .count();
    assert!(
        misses <= 2,
        "{misses} of {} rendered views farther than the spacing against the imported map",
        rendered.len()
    );
    let again = by_map();
    assert!(again.contains("imported before") && again.contains("descriptors reused"), "{again}");
    // Other weights: the cached descriptors no longer match and are computed again.
    checkpoint::random(&ckpt, Arch::Small, 2);
    let (_, other) = localize(&["--database", s, "--checkpoint", c, "--queries", s, "--out", json.to_str().unwrap()]);
    assert!(other.contains("descriptors computed with checkpoint step 2"), "{other}");
}
