//! `atlasmorph repair IN OUT [--json]`: the post-morph repair step on its own, for a mesh that came
//! from elsewhere (another registration tool, a hand edit): irregular elements (any corner detJ ≤ 0,
//! tetra Q = 0) are mended by moving as few nodes as little as possible.

use std::path::PathBuf;

use clap::Args;

use super::{print_json, CliError};
use crate::io::mesh_formats::{read_mesh, write_mesh, ReadOptions};
use crate::mesh::repair::{repair, RepairParams};

/// Arguments of `atlasmorph repair`.
#[derive(Debug, Args)]
pub struct RepairArgs {
    /// The mesh to repair (format by extension); nodes in mm.
    pub mesh: PathBuf,
    /// Where to write the repaired mesh (format by extension).
    pub out: PathBuf,
    /// Print the repair report as one JSON object.
    #[arg(long)]
    pub json: bool,
}

/// Run the command.
pub fn run(args: RepairArgs) -> Result<(), CliError> {
    let mut mesh = read_mesh(&args.mesh, &ReadOptions::default()).map_err(CliError::input)?;
    let report = repair(&mut mesh, &RepairParams::default())
        .map_err(|e| CliError::input(format!("{}: {e}", args.mesh.display())))?;
    write_mesh(&args.out, &mesh).map_err(CliError::input)?;
    if args.json {
        print_json(&serde_json::to_value(report).map_err(CliError::internal)?)
    } else {
        println!(
            "{}: {} irregular before, {} after; {} nodes moved (max {:.3} mm, mean {:.3} mm)",
            args.mesh.display(),
            report.irregular_before,
            report.irregular_after,
            report.nodes_moved,
            report.max_move_mm,
            report.mean_move_mm
        );
        Ok(())
    }
}
