//! An FE model as one zip file: the model folder ([`super::folder`]) of a job's morphed mesh, with the
//! solver's results when it was simulated. The service hands it out at `GET /v1/jobs/{id}/fe-model`
//! and makes it at the end of a job that asks for it (the `fe_model` job option).
//!
//! Fibres: the muscle file of the job's atlas (`assets/tongue/tongue_muscles.json` for the built-in
//! one, the `muscles` part of an upload), whose node and cell numbering every job mesh of that atlas
//! keeps. An atlas without one gives passive models only.

use std::io::Write as _;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use super::folder::{simulate_folder, write_model, Solver};
use super::run::SolveSummary;
use super::{Activation, FeError, FeSpec, MuscleSelector};
use crate::io::mesh_formats::muscles::MuscleFile;
use crate::mesh::Mesh;

/// What a job's FE model is: the solver, the model, and whether the worker solves it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FeModelJob {
    /// The deck's solver.
    pub solver: Solver,
    /// Material, activations, passive regions, loads and fixed sets.
    pub spec: FeSpec,
    /// Solve the (CalculiX) model on the worker after the morph.
    pub simulate: bool,
}

impl FeModelJob {
    /// The model from its request's words: `activate` as `MUSCLE[:side]=LEVEL`, `passive` as
    /// `MUSCLE[:side]`, each checked against the element set names of the atlas mesh (`sets`).
    pub fn parse(
        solver: Solver,
        activate: &[String],
        passive: &[String],
        gravity: bool,
        simulate: bool,
        sets: &[String],
    ) -> Result<Self, FeError> {
        let activations: Vec<Activation> =
            activate.iter().map(|a| Activation::parse(a)).collect::<Result<_, _>>()?;
        let passive: Vec<MuscleSelector> =
            passive.iter().map(|p| MuscleSelector::parse(p)).collect::<Result<_, _>>()?;
        for m in activations.iter().map(|a| &a.muscle).chain(&passive) {
            m.set_names_among(sets)?;
        }
        if simulate && solver != Solver::Calculix {
            return Err(FeError::BadValue("simulate runs CalculiX: it needs solver 'calculix'".into()));
        }
        Ok(Self { solver, spec: FeSpec { activations, passive, gravity, ..FeSpec::default() }, simulate })
    }
}

/// The zip's file name for `solver` among a job's results.
pub fn model_zip_name(solver: Solver) -> &'static str {
    match solver {
        Solver::Calculix => "fe_model_calculix.zip",
        Solver::Febio => "fe_model_febio.zip",
    }
}

/// The simulation summary's file name among a job's results.
pub const SIMULATION_FILE: &str = "simulation.json";

/// Write `model`'s folder for `mesh` (fibres from `muscles`) into `dir`, solve it with `ccx` when the
/// model asks for it, and zip the folder into `zip`. Returns the solve summary when it was solved.
pub fn write_model_zip(
    dir: &Path,
    mesh: &Mesh,
    model: &FeModelJob,
    muscles: Option<&MuscleFile>,
    ccx: Option<&Path>,
    zip: &Path,
) -> Result<Option<SolveSummary>, FeError> {
    let none = MuscleFile { muscles: Vec::new(), first_extra_point: usize::MAX };
    let muscles = muscles.unwrap_or(&none);
    let mut mesh = mesh.clone();
    super::boundary::ensure_fixed_node_sets(
        &mut mesh,
        &model.spec.axes,
        &super::boundary::BoundaryParams::default(),
    );
    write_model(dir, &mesh, muscles, &model.spec, model.solver)?;
    let solved = match (model.simulate, ccx) {
        (true, Some(ccx)) => Some(simulate_folder(dir, ccx, 1)?),
        (true, None) => {
            return Err(FeError::BadValue("simulate: CalculiX (ccx) is not installed here".into()))
        }
        (false, _) => None,
    };
    zip_folder(dir, zip)?;
    Ok(solved)
}

/// Zip the regular files of `dir` (not recursive), sorted by name, deflated.
fn zip_folder(dir: &Path, zip: &Path) -> Result<(), FeError> {
    let mut files: Vec<PathBuf> = std::fs::read_dir(dir)
        .map_err(|e| FeError::io(dir, e))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.is_file())
        .collect();
    files.sort();
    let out = std::fs::File::create(zip).map_err(|e| FeError::io(zip, e))?;
    let mut w = zip::ZipWriter::new(out);
    let opts = zip::write::SimpleFileOptions::default().compression_method(zip::CompressionMethod::Deflated);
    let zerr = |e: zip::result::ZipError| FeError::io(zip, std::io::Error::other(e));
    for f in &files {
        let name = f.file_name().and_then(|n| n.to_str()).unwrap_or("file");
        w.start_file(name, opts).map_err(zerr)?;
        let bytes = std::fs::read(f).map_err(|e| FeError::io(f, e))?;
        w.write_all(&bytes).map_err(|e| FeError::io(zip, e))?;
    }
    w.finish().map_err(zerr)?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn requests_are_parsed_against_the_atlas_sets() {
        let sets: Vec<String> = ["GGP_L", "GGP_R", "SL"].map(String::from).to_vec();
        let ok = FeModelJob::parse(
            Solver::Calculix,
            &["GGP=0.1".into()],
            &["GGP:right".into()],
            false,
            true,
            &sets,
        )
        .unwrap();
        assert_eq!(ok.spec.activations[0].level, 0.1);
        assert_eq!(ok.spec.passive[0].name, "GGP");
        for (act, pas, solver, sim, want) in [
            (vec!["XX=0.1".to_string()], vec![], Solver::Calculix, false, "no muscle 'XX'"),
            (vec!["GGP=2".to_string()], vec![], Solver::Calculix, false, "must be a contraction"),
            (vec![], vec!["GGP:up".to_string()], Solver::Calculix, false, "not 'left' or 'right'"),
            (vec![], vec![], Solver::Febio, true, "needs solver 'calculix'"),
        ] {
            let e = FeModelJob::parse(solver, &act, &pas, false, sim, &sets).unwrap_err().to_string();
            assert!(e.contains(want), "{e}");
        }
    }
}
