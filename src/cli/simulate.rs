//! `atlasmorph simulate DIR [--threads N]`: run CalculiX (`ccx`, from `ATLASMORPH_CCX` or the `PATH`)
//! on a model folder written by `atlasmorph fe-model`, and write `result.vtu` (nodal displacement,
//! per-element von Mises strain) and `summary.json` there ([`crate::fe::folder`]).

use std::path::PathBuf;

use clap::Args;

use super::{print_json, CliError};
use crate::fe::folder::simulate_folder;
use crate::fe::run::find_ccx;

/// Arguments of `atlasmorph simulate`.
#[derive(Debug, Args)]
pub struct SimulateArgs {
    /// The model folder.
    pub dir: PathBuf,
    /// Threads of CalculiX's equation solver.
    #[arg(long, default_value_t = 1)]
    pub threads: usize,
    /// Print the summary as one JSON object.
    #[arg(long)]
    pub json: bool,
}

/// Run the command.
pub fn run(args: SimulateArgs) -> Result<(), CliError> {
    let ccx = find_ccx().ok_or_else(|| {
        CliError::input(
            "CalculiX 'ccx' is not installed (apt-get install calculix-ccx, or set ATLASMORPH_CCX)",
        )
    })?;
    let s = simulate_folder(&args.dir, &ccx, args.threads).map_err(CliError::input)?;
    if args.json {
        print_json(&serde_json::to_value(&s).map_err(CliError::internal)?)?;
    } else {
        let d = s.displacement.as_ref();
        println!(
            "{}: {} after {} increments ({:.1} s); max displacement {:.3} mm at node {} {:?}; results in result.vtu, summary.json",
            args.dir.display(),
            if s.converged { "converged" } else { "NOT converged" },
            s.increments,
            s.solve_seconds,
            d.map_or(0.0, |d| d.max_displacement_mm),
            d.map_or(0, |d| d.max_node),
            d.map_or([0.0; 3], |d| d.max_at_mm),
        );
    }
    if s.converged {
        Ok(())
    } else {
        Err(CliError::internal(format!("{}: CalculiX did not converge (see ccx.log)", args.dir.display())))
    }
}
