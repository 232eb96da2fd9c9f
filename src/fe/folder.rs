//! A model folder, as `atlasmorph fe-model` writes it and `atlasmorph simulate` reads it:
//!
//! | file | content |
//! |---|---|
//! | `model.inp` (CalculiX) or `model.feb` (FEBio) | the deck |
//! | `mesh.vtu` | the mesh with its element and node sets, cell data `active` (0/1) and `fibre` (unit fibre axis of active elements, 0 elsewhere) |
//! | `fe_model.json` | [`ModelFile`]: solver, the [`FeSpec`], what the deck holds |
//!
//! and after `simulate`: `result.vtu` (the mesh with `displacement`, `displacement_magnitude` and
//! `von_mises_strain`, [`super::results`]), `displacement.png` ([`super::picture`]), `summary.json`
//! ([`SolveSummary`]), CalculiX's own files.

use std::path::Path;

use serde::{Deserialize, Serialize};

use super::calculix::{calculix_deck, DeckSummary, DECK_FILE};
use super::febio::{febio_deck, FEBIO_DECK_FILE};
use super::fibres::active_expansions;
use super::picture::displacement_png;
use super::run::{run_calculix, CalculixRun, SolveSummary};
use super::ElementOrder;
use super::{FeError, FeSpec};
use crate::io::mesh_formats::muscles::MuscleFile;
use crate::io::mesh_formats::vtu::{read_vtu, write_vtu};
use crate::io::mesh_formats::ReadOptions;
use crate::mesh::quadratic::QuadraticCells;
use crate::mesh::{DataArray, Mesh, ScalarType};

/// The model description file of a folder.
pub const MODEL_FILE: &str = "fe_model.json";
/// The mesh of a folder.
pub const MESH_FILE: &str = "mesh.vtu";
/// The results mesh of a folder.
pub const RESULT_FILE: &str = "result.vtu";
/// The displacement picture of a folder ([`super::picture`]).
pub const PICTURE_FILE: &str = "displacement.png";
/// The solve summary of a folder.
pub const SUMMARY_FILE: &str = "summary.json";

/// The solvers a deck can be written for.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum Solver {
    /// CalculiX `ccx` (Abaqus-style `.inp`).
    Calculix,
    /// FEBio 4 (`.feb`).
    Febio,
}

/// `fe_model.json`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ModelFile {
    /// The solver the deck is for.
    pub solver: Solver,
    /// The deck's file name.
    pub deck: String,
    /// The model's specification.
    pub spec: FeSpec,
    /// What the deck holds (informative).
    pub contents: serde_json::Value,
}

fn write_json(path: &Path, v: &impl Serialize) -> Result<(), FeError> {
    let text = serde_json::to_string_pretty(v).map_err(|e| FeError::BadValue(e.to_string()))?;
    std::fs::write(path, text).map_err(|e| FeError::io(path, e))
}

impl Solver {
    /// The deck's file name in a model folder.
    pub fn deck_file(self) -> &'static str {
        match self {
            Solver::Calculix => DECK_FILE,
            Solver::Febio => FEBIO_DECK_FILE,
        }
    }

    /// The deck text and what it holds.
    pub fn deck(
        self,
        mesh: &Mesh,
        muscles: &MuscleFile,
        spec: &FeSpec,
    ) -> Result<(String, DeckSummary), FeError> {
        match self {
            Solver::Calculix => calculix_deck(mesh, muscles, spec),
            Solver::Febio => febio_deck(mesh, muscles, spec),
        }
    }
}

/// Write a CalculiX model folder `dir` (created) for `mesh`; returns what the deck holds.
pub fn write_calculix_model(
    dir: &Path,
    mesh: &Mesh,
    muscles: &MuscleFile,
    spec: &FeSpec,
) -> Result<DeckSummary, FeError> {
    write_model(dir, mesh, muscles, spec, Solver::Calculix)
}

/// Write a model folder `dir` (created) for `mesh` and `solver`; returns what the deck holds.
pub fn write_model(
    dir: &Path,
    mesh: &Mesh,
    muscles: &MuscleFile,
    spec: &FeSpec,
    solver: Solver,
) -> Result<DeckSummary, FeError> {
    std::fs::create_dir_all(dir).map_err(|e| FeError::io(dir, e))?;
    let (deck, summary) = solver.deck(mesh, muscles, spec)?;
    let deck_path = dir.join(solver.deck_file());
    std::fs::write(&deck_path, deck).map_err(|e| FeError::io(&deck_path, e))?;
    let mut m = mesh.clone();
    let active = active_expansions(mesh, muscles, spec)?;
    let mut flag = vec![0.0; mesh.cells.len()];
    let mut fibre = vec![0.0; 3 * mesh.cells.len()];
    for (&c, x) in &active {
        flag[c as usize] = 1.0;
        fibre[3 * c as usize..3 * c as usize + 3].copy_from_slice(&x.axes[0]);
    }
    m.set_cell_data(DataArray::scalars("active", flag, ScalarType::UInt8));
    m.set_cell_data(DataArray {
        name: "fibre".into(),
        components: 3,
        values: fibre,
        stored: ScalarType::Float64,
        is_direction: true,
    });
    write_vtu(&dir.join(MESH_FILE), &m)?;
    let file = ModelFile {
        solver,
        deck: solver.deck_file().to_string(),
        spec: spec.clone(),
        contents: serde_json::to_value(&summary).unwrap_or_default(),
    };
    write_json(&dir.join(MODEL_FILE), &file)?;
    Ok(summary)
}

/// Read a folder's `fe_model.json` and `mesh.vtu`.
pub fn read_model(dir: &Path) -> Result<(ModelFile, Mesh), FeError> {
    let p = dir.join(MODEL_FILE);
    let text = std::fs::read_to_string(&p).map_err(|e| FeError::io(&p, e))?;
    let file: ModelFile =
        serde_json::from_str(&text).map_err(|e| FeError::BadValue(format!("{}: {e}", p.display())))?;
    let mesh = read_vtu(&dir.join(MESH_FILE), &ReadOptions::default())?;
    Ok((file, mesh))
}

/// Solve a CalculiX model folder with `ccx`, writing `result.vtu` (when there are results) and
/// `summary.json`.
pub fn simulate_folder(dir: &Path, ccx: &Path, threads: usize) -> Result<SolveSummary, FeError> {
    let (file, mesh) = read_model(dir)?;
    if file.solver != Solver::Calculix {
        return Err(FeError::BadValue(format!(
            "{}: the deck is for {:?}; `atlasmorph simulate` runs CalculiX decks (run FEBio 4 itself: febio4 -i model.feb)",
            dir.display(),
            file.solver
        )));
    }
    let mut fixed: Vec<u32> = Vec::new();
    // Nodes fixed in all three components, which must not move at all.
    for f in file.spec.fixed.iter().filter(|f| f.dofs == [true; 3]) {
        fixed.extend(mesh.node_sets.get(&f.set).ok_or_else(|| FeError::UnknownNodeSet(f.set.clone()))?);
    }
    let job = file.deck.trim_end_matches(".inp");
    let midside_nodes = match file.spec.element_order {
        ElementOrder::Quadratic => QuadraticCells::of(&mesh).midside.len(),
        ElementOrder::Linear => 0,
    };
    let run = CalculixRun { dir, job, mesh: &mesh, midside_nodes, fixed: &fixed, axes: &file.spec.axes };
    let (summary, result) = run_calculix(ccx, &run, threads)?;
    if let Some(r) = result {
        write_vtu(&dir.join(RESULT_FILE), &r)?;
        if let Some(a) = r.point_data.iter().find(|a| a.name == "displacement") {
            let u: Vec<[f64; 3]> = a.values.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect();
            let png = displacement_png(&mesh, &u, &file.spec.axes, None)?;
            let p = dir.join(PICTURE_FILE);
            std::fs::write(&p, png).map_err(|e| FeError::io(&p, e))?;
        }
    }
    write_json(&dir.join(SUMMARY_FILE), &summary)?;
    Ok(summary)
}
