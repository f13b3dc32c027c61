//! `quarry store import ...`: dataset importers behind the CLI.

use anyhow::{bail, Result};

use crate::cli::ImportCommand;

/// Runs the chosen importer.
pub fn run(cmd: ImportCommand) -> Result<()> {
    let _ = cmd;
    bail!("importers are not built yet")
}
