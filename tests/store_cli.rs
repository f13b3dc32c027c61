//! Cross-process tests of the store through the real `quarry` binary: builds, kills, resumes,
//! corruption and truncation reports, and several processes reading one store at once.

use std::path::{Path, PathBuf};
use std::process::Stdio;
use std::time::{Duration, Instant};

mod common;

use common::{ok, quarry, run};

fn synth(dir: &Path, images: u64, extra: &[&str]) -> String {
    let d = dir.to_str().unwrap();
    let n = images.to_string();
    let mut args = vec!["synth", "--images", &n, "--seed", "4", "--out", d];
    args.extend_from_slice(extra);
    ok(&args)
}

fn bytes(dir: &Path, f: &str) -> Vec<u8> {
    std::fs::read(dir.join(f)).unwrap()
}

#[test]
fn synth_inspect_verify_and_bench_store() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("w");
    let out = synth(&dir, 600, &[]);
    assert!(out.contains("images/s"), "{out}");
    let out = ok(&["store", "inspect", dir.to_str().unwrap()]);
    assert!(out.contains("per condition") && out.contains("raw pixels") && out.contains("upper bound"), "{out}");
    assert!(tmp.path().join("w-contact.png").is_file());
    // What the small CNN sees of each condition: the reference condition correlates perfectly
    // with itself at the same place, and the sheet has a row per condition.
    let (sheet, json) = (tmp.path().join("look.png"), tmp.path().join("look.json"));
    let out = ok(&[
        "look",
        "--store",
        dir.to_str().unwrap(),
        "--places",
        "20",
        "--threads",
        "1",
        "--counterfactual",
        "rain",
        "--out",
    ]
    .into_iter()
    .chain([sheet.to_str().unwrap(), "--json", json.to_str().unwrap()])
    .collect::<Vec<_>>());
    assert!(out.contains("standardised") && out.contains("first layer"), "{out}");
    let look: serde_json::Value = serde_json::from_slice(&std::fs::read(&json).unwrap()).unwrap();
    let conds = look["conditions"].as_array().unwrap();
    assert!(conds.len() >= 2, "{look}");
    assert!(conds[0]["same"].as_array().unwrap().iter().all(|v| (v.as_f64().unwrap() - 1.0).abs() < 1e-4), "{look}");
    // Another place looks less alike than the same one, at every stage and for every condition.
    for c in conds {
        for (same, other) in c["same"].as_array().unwrap().iter().zip(c["other"].as_array().unwrap()) {
            assert!(other.as_f64().unwrap() < same.as_f64().unwrap() + 0.05, "{c}");
        }
    }
    assert!(conds[0]["other"][0].as_f64().unwrap() < 0.99, "{look}");
    // Rain re-rendered with all of overcast's look is the overcast view of the same pose: nearer
    // the same place's reference view, in pixels, than rain as rendered; and each of rain's image
    // effects added to overcast views leaves them less alike than without.
    let cf = look["counterfactual"].as_array().unwrap();
    let row = |rows: &[serde_json::Value], name: &str| {
        rows.iter().find(|r| r["condition"] == name).unwrap_or_else(|| panic!("no row {name}: {look}")).clone()
    };
    assert_eq!(cf.len(), 9, "re-rendered, one row per part, all parts: {look}");
    let image_same = |r: &serde_json::Value| r["same"][0].as_f64().unwrap();
    assert!(image_same(&row(cf, "rain, all overcast's")) > image_same(&row(cf, "rain (re-rendered)")) + 0.05, "{look}");
    let perturbed = look["perturbed"].as_array().unwrap();
    let plain = image_same(&row(perturbed, "overcast (other traversals)"));
    for r in &perturbed[1..] {
        assert!(image_same(r) < plain, "{r} vs {plain}");
    }
    let png = image::open(&sheet).unwrap();
    assert_eq!(png.height(), 90 * conds.len() as u32, "one row of 2 x 45 px per condition");
    let out = ok(&["store", "verify", "--decode", dir.to_str().unwrap()]);
    assert!(out.contains("all records intact"), "{out}");
    let out = ok(&["bench", "store", dir.to_str().unwrap(), "--reads", "300"]);
    assert!(out.contains("decode-only") && out.contains("ratios"), "{out}");
}

#[test]
fn a_closed_stdout_ends_a_command_quietly() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("w");
    synth(&dir, 200, &[]);
    // The reader end is closed before quarry writes: its first line hits a broken pipe.
    let mut child = quarry()
        .args(["store", "inspect", dir.to_str().unwrap()])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    drop(child.stdout.take());
    let o = child.wait_with_output().unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    use std::os::unix::process::ExitStatusExt;
    assert!(o.status.success() || o.status.signal() == Some(libc::SIGPIPE), "{:?}: {err}", o.status);
    assert!(!err.contains("panicked") && !err.contains("Broken pipe"), "{err}");
}

#[test]
fn corrupt_and_truncated_stores_are_reported_by_file_and_record() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("w");
    synth(&dir, 300, &["--codec", "png"]);
    let images = dir.join("images.bin");
    let mut b = std::fs::read(&images).unwrap();
    // Flip a byte in the middle of the file: inside some record's payload.
    let mid = b.len() / 2;
    b[mid] ^= 0x55;
    std::fs::write(&images, &b).unwrap();
    let out = run(&["store", "verify", dir.to_str().unwrap()]);
    assert!(!out.status.success());
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(text.contains("corrupt:") && text.contains("CRC32C"), "{text}");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("1 of") && err.contains("corrupt"), "{err}");

    let index = dir.join("index.bin");
    let len = std::fs::metadata(&index).unwrap().len();
    std::fs::OpenOptions::new().write(true).open(&index).unwrap().set_len(len - 64).unwrap();
    let out = run(&["store", "inspect", dir.to_str().unwrap()]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("index.bin is truncated") && err.contains("rebuild the store"), "{err}");
}

#[test]
fn killed_build_leaves_previous_store_and_resume_matches_a_clean_build() {
    let tmp = tempfile::tempdir().unwrap();
    let clean = tmp.path().join("clean");
    synth(&clean, 2500, &[]);
    let dir = tmp.path().join("w");
    synth(&dir, 300, &[]);
    let before = bytes(&dir, "index.bin");
    // Start the big build over the small store and kill it once its staging directory has data.
    let mut child = quarry()
        .args(["synth", "--images", "2500", "--seed", "4", "--out", dir.to_str().unwrap()])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let staging: PathBuf = tmp.path().join("w.partial").join("index.bin");
    let t = Instant::now();
    while std::fs::metadata(&staging).map(|m| m.len() < 64 * 600).unwrap_or(true) {
        assert!(t.elapsed() < Duration::from_secs(120), "build never got going");
        std::thread::sleep(Duration::from_millis(20));
    }
    child.kill().unwrap();
    child.wait().unwrap();
    assert_eq!(bytes(&dir, "index.bin"), before, "the previous store must be intact");
    ok(&["store", "verify", dir.to_str().unwrap()]);
    let out = synth(&dir, 2500, &["--resume"]);
    assert!(out.contains("resumed after"), "{out}");
    for f in ["images.bin", "index.bin", "manifest.toml"] {
        assert!(bytes(&dir, f) == bytes(&clean, f), "{f} differs from an uninterrupted build");
    }
}

#[test]
fn many_processes_read_one_store_at_once() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("w");
    synth(&dir, 400, &["--codec", "raw-zstd"]);
    let children: Vec<_> = (0..4)
        .map(|_| {
            quarry()
                .args(["store", "verify", "--decode", dir.to_str().unwrap()])
                .stdout(Stdio::piped())
                .spawn()
                .unwrap()
        })
        .collect();
    for c in children {
        let out = c.wait_with_output().unwrap();
        assert!(out.status.success());
        assert!(String::from_utf8_lossy(&out.stdout).contains("all records intact"));
    }
}

#[test]
fn bad_inputs_give_clear_errors() {
    let tmp = tempfile::tempdir().unwrap();
    let out = run(&["store", "inspect", tmp.path().join("nope").to_str().unwrap()]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("manifest.toml"));
    let csv = tmp.path().join("x.csv");
    std::fs::write(&csv, "name,northing\na.png,1\n").unwrap();
    let out = run(&[
        "store",
        "import",
        "csv",
        csv.to_str().unwrap(),
        "--images",
        ".",
        "--out",
        tmp.path().join("s").to_str().unwrap(),
    ]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("x.csv") && err.contains("missing column(s) easting"), "{err}");
    std::fs::write(tmp.path().join("keep.txt"), "mine").unwrap();
    let out = run(&["synth", "--images", "100", "--out", tmp.path().to_str().unwrap()]);
    assert!(!out.status.success() && String::from_utf8_lossy(&out.stderr).contains("not a quarry store"));
    assert!(tmp.path().join("keep.txt").exists());
}

#[test]
#[cfg_attr(quarry_not_root, ignore = "mounting a small tmpfs needs root")]
fn a_full_disk_fails_the_build_keeps_the_old_store_and_resume_completes() {
    let tmp = tempfile::tempdir().unwrap();
    let disk = common::Tmpfs::mount(&tmp.path().join("disk"), "3m");
    let out = disk.path().join("w");
    let d = out.to_str().unwrap();
    ok(&["synth", "--images", "100", "--width", "96", "--seed", "4", "--out", d]);
    let filler = disk.fill(150_000);
    // A bigger rebuild does not fit: a clear error naming the file and the disk's state.
    let o = run(&["synth", "--images", "600", "--width", "96", "--seed", "4", "--out", d]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success(), "{err}");
    assert!(err.contains("No space left on device") && err.contains(d) && err.contains("--resume"), "{err}");
    assert!(!err.contains("panicked"), "{err}");
    let v = ok(&["store", "verify", d]);
    assert!(v.contains("100 records") || v.contains("all records intact"), "the previous store is intact: {v}");
    // Space freed: the interrupted build resumes and completes.
    std::fs::remove_file(filler).unwrap();
    ok(&["synth", "--images", "600", "--width", "96", "--seed", "4", "--out", d, "--resume"]);
    let clean = tmp.path().join("clean");
    ok(&["synth", "--images", "600", "--width", "96", "--seed", "4", "--out", clean.to_str().unwrap()]);
    for f in ["index.bin", "images.bin"] {
        assert!(bytes(&out, f) == bytes(&clean, f), "the resumed build's {f} equals a clean build's");
    }
}
