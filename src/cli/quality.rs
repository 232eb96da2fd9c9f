//! `atlasmorph quality`. TODO: filled by its issue.

use clap::Args;

use super::CliError;

/// Arguments of `atlasmorph quality`.
#[derive(Debug, Args)]
pub struct QualityArgs {
    /// Inputs.
    pub inputs: Vec<std::path::PathBuf>,
}

/// Run the command.
pub fn run(_args: QualityArgs) -> Result<(), CliError> {
    Err(CliError::internal("'quality' is not implemented yet"))
}
