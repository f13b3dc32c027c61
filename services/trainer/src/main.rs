//! `quarry-trainer`: the trainer process of a run (see the library docs).

fn main() -> std::process::ExitCode {
    quarry_trainer::cli::main_from(std::env::args_os())
}
