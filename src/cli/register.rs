//! `atlasmorph register`. TODO: filled by its issue.

use clap::Args;

use super::CliError;

/// Arguments of `atlasmorph register`.
#[derive(Debug, Args)]
pub struct RegisterArgs {
    /// Inputs.
    pub inputs: Vec<std::path::PathBuf>,
}

/// Run the command.
pub fn run(_args: RegisterArgs) -> Result<(), CliError> {
    Err(CliError::internal("'register' is not implemented yet"))
}
