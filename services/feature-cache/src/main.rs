//! `quarry-feature-cache`: the feature-cache process of a run (see the library docs).

fn main() -> std::process::ExitCode {
    quarry_feature_cache::cli::main_from(std::env::args_os())
}
