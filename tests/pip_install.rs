//! The Python package as a user installs it: `pip install ./shared/python` (maturin builds the
//! Rust extension) into a fresh venv, then a one-rank launch trains through it. The project's
//! venv lends its torch and maturin (a .pth file), so nothing is downloaded. Its own test
//! binary: the build rewrites the extension in the shared target directory, which the other
//! Python tests load.

mod common;

use std::path::{Path, PathBuf};
use std::process::Command;

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..").canonicalize().unwrap()
}

/// The target directory this test was built in (target/release/deps/<test> is its binary).
fn target_dir() -> PathBuf {
    std::env::current_exe().unwrap().ancestors().nth(3).unwrap().to_path_buf()
}

fn purelib(python: &Path) -> PathBuf {
    let o = Command::new(python)
        .args(["-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    PathBuf::from(String::from_utf8_lossy(&o.stdout).trim())
}

fn ok(o: std::process::Output, what: &str) -> String {
    let text = String::from_utf8_lossy(&o.stdout).to_string() + &String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{what} failed:\n{text}");
    text
}

#[test]
fn pip_installs_the_package_into_a_fresh_venv_and_a_rank_trains_through_it() {
    let project = common::python();
    let tmp = tempfile::tempdir().unwrap();
    let venv = tmp.path().join("venv");
    ok(Command::new(&project).args(["-m", "venv"]).arg(&venv).output().unwrap(), "python -m venv");
    let python = venv.join("bin/python");
    // torch, numpy and maturin from the project's venv, not from the network.
    std::fs::write(purelib(&python).join("project-venv.pth"), format!("{}\n", purelib(&project).display())).unwrap();
    let path = format!("{}:{}", project.parent().unwrap().display(), std::env::var("PATH").unwrap_or_default());
    ok(
        Command::new(&python)
            .args(["-m", "pip", "install", "-q", "--disable-pip-version-check", "--no-build-isolation", "--no-deps"])
            .arg(repo().join("shared/python"))
            .env("PATH", path)
            .env("CARGO_TARGET_DIR", target_dir())
            .output()
            .unwrap(),
        "pip install ./shared/python",
    );
    let where_ = ok(
        Command::new(&python)
            .args(["-c", "import quarry, quarry._native as n; print(quarry.__file__); print(n.__file__); print(n.LAYOUT_VERSION)"])
            .output()
            .unwrap(),
        "import quarry",
    );
    let site = purelib(&python);
    let lines: Vec<&str> = where_.lines().collect();
    assert!(
        lines[0].starts_with(site.to_str().unwrap()),
        "the installed package is imported, not the checkout's: {where_}"
    );
    assert!(lines[1].starts_with(site.to_str().unwrap()), "with its own extension: {where_}");
    assert_eq!(lines[2], quarry_proto::LAYOUT_VERSION.to_string());
    // A package of another layout than the run's binary is a clear error, not misread batches.
    let o = Command::new(&python)
        .args(["-c", "import quarry; quarry.Client({'QUARRY_LAYOUT_VERSION': '999'})"])
        .output()
        .unwrap();
    let said = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && said.contains("speaks message layout") && said.contains("999"), "{said}");
    // One rank of a launch trains through the installed package.
    let store = tmp.path().join("store");
    common::tiny_store(&store);
    let spec = tmp.path().join("pip.toml");
    std::fs::write(
        &spec,
        format!(
            "[run]\nstore = \"{}\"\nsteps = 4\nseed = 1\n\n[mining]\nnegatives = 4\nhard_negatives = 2\nuse_cache = false\n\n\
             [miners]\ncount = 1\n\n[decoders]\ncount = 1\nprefetch = 2\n\n[cache]\ndim = 16\n\n\
             [trainer]\nkind = \"python\"\ncommand = [\"python\", \"{}\"]\nranks = 1\nthreads = 1\ncheckpoint_every = 10\n\n\
             [supervise]\nbackoff_ms = 50\n",
            store.display(),
            repo().join("tests/py/client_checks.py").display()
        ),
    )
    .unwrap();
    let logs = tmp.path().join("logs");
    ok(
        Command::new(env!("CARGO_BIN_EXE_quarry"))
            .env("QUARRY_PYTHON", &python)
            .args(["launch"])
            .arg(&spec)
            .args(["--run-id", &format!("t{}-pip", std::process::id()), "--no-progress", "--log-dir"])
            .arg(&logs)
            .output()
            .unwrap(),
        "a launch through the installed package",
    );
    let checks: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(logs.join("checks-0.json")).unwrap()).unwrap();
    assert_eq!(checks["steps"], serde_json::json!([0, 1, 2, 3]), "{checks}");
    assert_eq!(checks["zero_copy"], true, "{checks}");
}
