//! `quarry`: the one command-line entry point (synthetic worlds, stores, benchmarks, training).
//! Parses arguments, sets up logging and hands over to [`quarry::run`].

use std::process::ExitCode;

use clap::Parser;

fn main() -> ExitCode {
    let cli = quarry::cli::Cli::parse();
    quarry::init_logging(cli.verbose);
    match quarry::run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(err) => {
            eprintln!("error: {err}");
            for cause in err.chain().skip(1) {
                eprintln!("  caused by: {cause}");
            }
            ExitCode::FAILURE
        }
    }
}
