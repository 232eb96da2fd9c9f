//! `atlasmorph overlap`. TODO: filled by its issue.

use clap::Args;

use super::CliError;

/// Arguments of `atlasmorph overlap`.
#[derive(Debug, Args)]
pub struct OverlapArgs {
    /// Inputs.
    pub inputs: Vec<std::path::PathBuf>,
}

/// Run the command.
pub fn run(_args: OverlapArgs) -> Result<(), CliError> {
    Err(CliError::internal("'overlap' is not implemented yet"))
}
