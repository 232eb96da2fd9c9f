//! `atlasmorph repair IN OUT [--json]`: the post-morph repair step on its own, for a mesh that came
//! from elsewhere (another registration tool, a hand edit): irregular elements (any corner detJ ≤ 0,
//! tetra Q = 0) and Table 2 corner-angle errors (> 179.9°; with `--atlas`, only those the atlas did
//! not have) are mended by moving as few nodes as little as possible.

use std::path::PathBuf;

use clap::Args;

use super::{print_json, CliError};
use crate::io::mesh_formats::{read_mesh, write_mesh, ReadOptions};
use crate::mesh::repair::{repair, repair_morphed, RepairParams, RepairReport};

/// Arguments of `atlasmorph repair`.
#[derive(Debug, Args)]
pub struct RepairArgs {
    /// The mesh to repair (format by extension); nodes in mm.
    pub mesh: PathBuf,
    /// Where to write the repaired mesh (format by extension).
    pub out: PathBuf,
    /// The atlas the mesh was morphed from (same cells): its own Table 2 errors are left alone.
    #[arg(long)]
    pub atlas: Option<PathBuf>,
    /// Print the repair report as one JSON object.
    #[arg(long)]
    pub json: bool,
}

/// Run the command.
pub fn run(args: RepairArgs) -> Result<(), CliError> {
    let mut mesh = read_mesh(&args.mesh, &ReadOptions::default()).map_err(CliError::input)?;
    let params = RepairParams::default();
    let report = match &args.atlas {
        Some(path) => {
            let atlas = read_mesh(path, &ReadOptions::default()).map_err(CliError::input)?;
            repair_morphed(&mut mesh, &atlas, &params)
        }
        None => repair(&mut mesh, &params),
    }
    .map_err(|e| CliError::input(format!("{}: {e}", args.mesh.display())))?;
    write_mesh(&args.out, &mesh).map_err(CliError::input)?;
    if args.json {
        print_json(&serde_json::to_value(report).map_err(CliError::internal)?)
    } else {
        println!("{}: {}", args.mesh.display(), describe(&report));
        Ok(())
    }
}

/// One line on what a repair did.
pub fn describe(r: &RepairReport) -> String {
    format!(
        "{} irregular before, {} after; corner-angle errors {} before, {} after (aspect ratio {} / {}, {} exempt as in the atlas); \
         {} nodes moved ({} on the surface), max {:.3} mm (surface {:.3} mm), mean {:.3} mm",
        r.irregular_before,
        r.irregular_after,
        r.corner_angle_errors_before,
        r.corner_angle_errors_after,
        r.aspect_ratio_errors_before,
        r.aspect_ratio_errors_after,
        r.exempt,
        r.nodes_moved,
        r.surface_nodes_moved,
        r.max_move_mm,
        r.max_surface_move_mm,
        r.mean_move_mm
    )
}
