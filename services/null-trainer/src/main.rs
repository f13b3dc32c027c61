//! `quarry-null-trainer`: the pipeline's consumer without libtorch (see the library docs).

fn main() -> std::process::ExitCode {
    quarry_null_trainer::cli::main_from(std::env::args_os())
}
