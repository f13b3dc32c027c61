//! `quarry`: the one command-line entry point (synthetic worlds, stores, benchmarks, training).
//! Parses arguments, sets up logging and hands over to [`quarry::run`].

use std::process::ExitCode;

use clap::Parser;

fn main() -> ExitCode {
    // A closed stdout (`quarry store inspect DIR | head`) ends the command quietly, as it does
    // for other Unix tools (status 141), instead of a panic in `println!` with a backtrace.
    // SAFETY: restoring the default disposition of SIGPIPE before any thread is started.
    unsafe { libc::signal(libc::SIGPIPE, libc::SIG_DFL) };
    // The bf16 feature-search route (libtorch) for miners and benchmarks of this binary.
    quarry_bf16_search::register();
    // `quarry serve <role> ...` runs one process of a launch with that service's own flags.
    let args: Vec<std::ffi::OsString> = std::env::args_os().collect();
    if args.get(1).is_some_and(|a| a == "serve") {
        return quarry::launch::serve(&args[2..]);
    }
    let cli = quarry::cli::Cli::parse();
    quarry::init_logging(cli.verbose);
    match quarry::run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(err) => {
            eprintln!("error: {err}");
            for cause in err.chain().skip(1) {
                eprintln!("  caused by: {cause}");
            }
            // Ctrl-C (or SIGTERM) ends a run with the shell's convention, 128 + SIGINT.
            if err.chain().any(|c| matches!(c.downcast_ref(), Some(quarry_launcher::LaunchError::Interrupted))) {
                return ExitCode::from(130);
            }
            ExitCode::FAILURE
        }
    }
}
