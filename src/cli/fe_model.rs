//! `atlasmorph fe-model MESH --solver calculix|febio --out DIR [--activate MUSCLE=LEVEL …]
//! [--passive MUSCLE[:left|right] …] [--gravity]`: write a simulation-ready model folder
//! ([`crate::fe::folder`]) for a tongue mesh — the atlas or a morphed one.
//!
//! The muscles come from `--muscles` (default: the embedded `assets/tongue/tongue_muscles.json`),
//! mapped through the cell array `parent_hex` when the mesh has one (the mixed-element atlas and its
//! morphs). The fixed node sets `mandible` and `base` are the mesh's own when it has them (carried from
//! its atlas through morphing), else derived here from its geometry ([`crate::fe::boundary`]).

use std::path::PathBuf;

use clap::Args;

use super::CliError;
use crate::demo::TONGUE_MUSCLES_JSON;
use crate::fe::boundary::{ensure_fixed_node_sets, BoundaryParams};
use crate::fe::folder::{write_model, Solver};
use crate::fe::{Activation, ElementOrder, FeSpec, HexElement, MuscleSelector};
use crate::io::mesh_formats::muscles::{attach_muscles_bytes, parse_muscle_file};
use crate::io::mesh_formats::{read_mesh, ReadOptions};

/// Arguments of `atlasmorph fe-model`.
#[derive(Debug, Args)]
pub struct FeModelArgs {
    /// The tongue mesh (format by extension), mm.
    pub mesh: PathBuf,
    /// The solver.
    #[arg(long, value_enum, default_value = "calculix")]
    pub solver: Solver,
    /// Output folder (created).
    #[arg(long)]
    pub out: PathBuf,
    /// Activate a muscle: NAME[:left|right]=LEVEL, LEVEL the contraction along the fibres (0.1 = 10 %).
    /// NAME is an element set (GGP_L) or a bilateral group (GGP). Repeatable.
    #[arg(long = "activate", value_name = "MUSCLE=LEVEL")]
    pub activate: Vec<String>,
    /// Keep a region passive whatever is activated: NAME[:left|right]. Repeatable.
    #[arg(long = "passive", value_name = "MUSCLE[:region]")]
    pub passive: Vec<String>,
    /// Apply gravity (9.81 m/s², downwards).
    #[arg(long)]
    pub gravity: bool,
    /// The element order (CalculiX): quadratic (C3D10/C3D15/C3D20R; no volumetric locking) or linear
    /// (the mesh's own elements; about 15× faster, but C3D8 locks).
    #[arg(long, value_enum, default_value = "quadratic")]
    pub element_order: ElementOrder,
    /// The element for hexahedra of a linear deck: c3d8 (converges at the paper's bulk modulus, locks)
    /// or c3d8i.
    #[arg(long, value_enum, default_value = "c3d8")]
    pub hex_element: HexElement,
    /// Muscle file (`tongue_muscles.json` layout); default: the embedded atlas muscles.
    #[arg(long)]
    pub muscles: Option<PathBuf>,
}

/// Run the command.
pub fn run(args: FeModelArgs) -> Result<(), CliError> {
    let spec = FeSpec {
        activations: args
            .activate
            .iter()
            .map(|a| Activation::parse(a))
            .collect::<Result<_, _>>()
            .map_err(CliError::input)?,
        passive: args
            .passive
            .iter()
            .map(|p| MuscleSelector::parse(p))
            .collect::<Result<_, _>>()
            .map_err(CliError::input)?,
        gravity: args.gravity,
        element_order: args.element_order,
        hex_element: args.hex_element,
        ..FeSpec::default()
    };
    let mut mesh = read_mesh(&args.mesh, &ReadOptions::default()).map_err(CliError::input)?;
    let (bytes, name) = match &args.muscles {
        Some(p) => (
            std::fs::read(p).map_err(|e| CliError::input(format!("{}: {e}", p.display())))?,
            p.display().to_string(),
        ),
        None => (TONGUE_MUSCLES_JSON.to_vec(), "tongue_muscles.json (embedded)".to_string()),
    };
    let via = mesh.cell_data.iter().any(|a| a.name == "parent_hex").then_some("parent_hex");
    attach_muscles_bytes(&mut mesh, &bytes, &name, via).map_err(CliError::input)?;
    let muscles = parse_muscle_file(&bytes, &name).map_err(CliError::input)?;
    let derived = ensure_fixed_node_sets(&mut mesh, &spec.axes, &BoundaryParams::default());
    let solver = args.solver;
    let summary = write_model(&args.out, &mesh, &muscles, &spec, solver)
        .map_err(|e| CliError::input(format!("{}: {e}", args.mesh.display())))?;
    let elements_note = match solver {
        Solver::Calculix => match summary.element_order {
            ElementOrder::Quadratic => format!(
                ", quadratic: {} midside nodes, {} pyramids as collapsed C3D20R",
                summary.midside_nodes, summary.pyramids_collapsed
            ),
            ElementOrder::Linear => {
                format!(", linear: {} pyramids as collapsed C3D8", summary.pyramids_collapsed)
            }
        },
        Solver::Febio => String::new(),
    };
    println!(
        "wrote {}: {} deck {}, {} nodes, {} elements{elements_note}, {} active, {} fixed nodes ({}){}",
        args.out.display(),
        match solver {
            Solver::Calculix => "CalculiX",
            Solver::Febio => "FEBio 4",
        },
        solver.deck_file(),
        summary.nodes,
        summary.elements.values().sum::<usize>(),
        summary.active_elements,
        summary.fixed_nodes,
        if derived {
            "mandible and base derived from this mesh"
        } else {
            "the mesh's own mandible and base sets"
        },
        if summary.gravity { ", gravity" } else { "" }
    );
    Ok(())
}
