//! `atlasmorph convert IN OUT [--ansys-scale F] [--muscles JSON]`: convert a mesh between formats,
//! each chosen by its file extension (`.vtk`, `.vtu`, `.node`/`.elem`, `.json`, `.msh`, `.inp`, and
//! `.feb` for output only). Coordinates stay in LPS mm; on failure one line says what is wrong.

use std::path::PathBuf;

use clap::Args;

use super::CliError;
use crate::io::mesh_formats::{ansys, muscles, read_mesh, write_mesh, MeshFormat, ReadOptions};
use crate::mesh::Mesh;

/// Arguments of `atlasmorph convert`.
#[derive(Debug, Args)]
pub struct ConvertArgs {
    /// Input mesh (format from the extension; an ANSYS mesh is named by its `.node` or `.elem` file).
    pub input: PathBuf,
    /// Output mesh (format from the extension).
    pub output: PathBuf,
    /// For ANSYS files, on either side: millimetres per file unit (1000 for a file in metres). Default 1:
    /// ANSYS coordinates are taken as (and written in) mm.
    #[arg(long, default_value_t = 1.0)]
    pub ansys_scale: f64,
    /// Attach the muscle element sets, attachment node sets and fibres of this JSON file
    /// (`tongue_muscles.json` layout) before writing.
    #[arg(long)]
    pub muscles: Option<PathBuf>,
    /// With --muscles: map the muscle cells through this per-cell parent array (e.g. `parent_hex`).
    #[arg(long, requires = "muscles")]
    pub muscles_via: Option<String>,
    /// Drop cells of unsupported types (logged) instead of failing.
    #[arg(long)]
    pub skip_unsupported_cells: bool,
}

/// Run the command.
pub fn run(args: ConvertArgs) -> Result<(), CliError> {
    if !(args.ansys_scale.is_finite() && args.ansys_scale > 0.0) {
        return Err(CliError::input(format!("--ansys-scale {} must be a positive number", args.ansys_scale)));
    }
    let opts = ReadOptions {
        ansys_scale: args.ansys_scale,
        skip_unsupported_cells: args.skip_unsupported_cells,
        ..ReadOptions::default()
    };
    let out_format = MeshFormat::from_path(&args.output).map_err(CliError::input)?;
    let mut mesh = read_mesh(&args.input, &opts).map_err(CliError::input)?;
    if let Some(m) = &args.muscles {
        match &args.muscles_via {
            Some(parent) => muscles::attach_muscles_via(&mut mesh, m, parent),
            None => muscles::attach_muscles(&mut mesh, m),
        }
        .map_err(CliError::input)?;
    }
    match out_format {
        MeshFormat::Ansys => ansys::write_ansys_scaled(&args.output, &mesh, args.ansys_scale),
        _ => write_mesh(&args.output, &mesh),
    }
    .map_err(CliError::input)?;
    println!("{}", summary(&args.output, &mesh));
    Ok(())
}

/// One line describing what was written.
fn summary(path: &std::path::Path, m: &Mesh) -> String {
    let kinds: Vec<String> = m.count_by_kind().iter().map(|(k, n)| format!("{n} {k:?}")).collect();
    let mut s = format!(
        "wrote {}: {} nodes, {} cells ({})",
        path.display(),
        m.points.len(),
        m.cells.len(),
        kinds.join(", ")
    );
    if !m.element_sets.is_empty() || !m.node_sets.is_empty() {
        s.push_str(&format!(", {} element sets, {} node sets", m.element_sets.len(), m.node_sets.len()));
    }
    if let Some(p) = &m.polylines {
        s.push_str(&format!(", {} polylines", p.lines.len()));
    }
    s
}
