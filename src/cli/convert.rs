//! `atlasmorph convert`. TODO: filled by its issue.

use clap::Args;

use super::CliError;

/// Arguments of `atlasmorph convert`.
#[derive(Debug, Args)]
pub struct ConvertArgs {
    /// Inputs.
    pub inputs: Vec<std::path::PathBuf>,
}

/// Run the command.
pub fn run(_args: ConvertArgs) -> Result<(), CliError> {
    Err(CliError::internal("'convert' is not implemented yet"))
}
