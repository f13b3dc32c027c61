//! Links an rpath to libtorch's directory into everything that links this crate, so the
//! binaries find libtorch_cpu.so without LD_LIBRARY_PATH (tch adds none itself), and tells
//! tests whether they were built by root.

fn main() {
    if let Ok(dir) = std::env::var("DEP_TCH_LIBTORCH_LIB") {
        println!("cargo:rustc-link-arg=-Wl,-rpath,{dir}");
        println!("cargo:rustc-env=QUARRY_LIBTORCH_LIB={dir}");
    }
    println!("cargo:rerun-if-env-changed=DEP_TCH_LIBTORCH_LIB");
    // Tests that switch to another user need root: built by anyone else, they are ignored
    // (reported as such) rather than passed.
    println!("cargo::rustc-check-cfg=cfg(quarry_not_root)");
    let root = std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| s.lines().find(|l| l.starts_with("Uid:")).map(|l| l.split_whitespace().nth(1) == Some("0")))
        .unwrap_or(false);
    if !root {
        println!("cargo:rustc-cfg=quarry_not_root");
    }
}
