//! Links an rpath to libtorch's directory into everything that links this crate, so the
//! binaries find libtorch_cpu.so without LD_LIBRARY_PATH (tch adds none itself).

fn main() {
    if let Ok(dir) = std::env::var("DEP_TCH_LIBTORCH_LIB") {
        println!("cargo:rustc-link-arg=-Wl,-rpath,{dir}");
        println!("cargo:rustc-env=QUARRY_LIBTORCH_LIB={dir}");
    }
    println!("cargo:rerun-if-env-changed=DEP_TCH_LIBTORCH_LIB");
}
