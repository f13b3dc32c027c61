//! `quarry-miner`: one miner process of a run (see the library docs for the protocol).

fn main() -> std::process::ExitCode {
    quarry_miner::cli::main_from(std::env::args_os())
}
