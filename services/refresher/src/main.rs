//! `quarry-refresher`: a refresher process of a run (see the library docs).

fn main() -> std::process::ExitCode {
    quarry_refresher::cli::main_from(std::env::args_os())
}
