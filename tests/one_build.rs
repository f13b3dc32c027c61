//! The README's two commands, `cargo run --release -p quarry -- demo` and `cargo test --release
//! --workspace`, and the build of `.ci/setup` (`-p quarry -p quarry-python`) must share one build: if a crate used by both is resolved with different
//! features, the second command recompiles it and everything above it (about 40 crates and
//! three minutes on 2 cores). This compares `cargo tree`'s feature resolution of the two.

use std::collections::{BTreeMap, BTreeSet};
use std::process::Command;

/// `package version -> features` as `cargo tree` resolves them for `args`.
fn resolved(args: &[&str]) -> BTreeMap<String, BTreeSet<String>> {
    let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
    let root = concat!(env!("CARGO_MANIFEST_DIR"), "/../..");
    let out = Command::new(&cargo)
        .current_dir(root)
        .args(["tree", "--locked", "--prefix", "none", "-f", "{p}|{f}"])
        .args(args)
        .output()
        .unwrap_or_else(|e| panic!("running {cargo} tree: {e}"));
    assert!(out.status.success(), "cargo tree {args:?} failed: {}", String::from_utf8_lossy(&out.stderr));
    let mut map: BTreeMap<String, BTreeSet<String>> = BTreeMap::new();
    for line in String::from_utf8_lossy(&out.stdout).lines() {
        let Some((pkg, features)) = line.trim_end_matches(" (*)").split_once('|') else { continue };
        // "name vX.Y.Z (path)" -> "name vX.Y.Z": path crates are keyed like registry ones.
        let key = pkg.split(' ').take(2).collect::<Vec<_>>().join(" ");
        map.entry(key).or_default().extend(features.split(',').filter(|f| !f.is_empty()).map(String::from));
    }
    map
}

#[test]
fn the_demo_binary_and_the_test_suite_resolve_the_same_features() {
    // `.ci/setup` builds the binary together with the Python client.
    let run = resolved(&["-p", "quarry", "-p", "quarry-python", "-e", "normal,build"]);
    let test = resolved(&["--workspace", "-e", "normal,build,dev"]);
    assert!(run.len() > 100, "cargo tree listed only {} packages for -p quarry", run.len());
    let differ: Vec<String> = run
        .iter()
        .filter_map(|(pkg, f)| {
            let t = test.get(pkg)?;
            (t != f).then(|| {
                let extra: Vec<_> = t.difference(f).collect();
                let missing: Vec<_> = f.difference(t).collect();
                format!("{pkg}: the tests add {extra:?}, the binary alone adds {missing:?}")
            })
        })
        .collect();
    assert!(
        differ.is_empty(),
        "these crates would be compiled twice; pin the features in services/quarry/Cargo.toml:\n{}",
        differ.join("\n")
    );
}
