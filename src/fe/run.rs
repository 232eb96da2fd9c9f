//! Running CalculiX on a model folder and collecting its results.
//!
//! `ccx -i model` runs in the folder (it writes `model.frd`, `model.sta`, `model.dat`, `model.cvg`
//! there); its standard output goes to `ccx.log`. A solve has converged when `ccx` exits with 0,
//! its log says "Job finished" and the `.sta` file's last converged increment reaches the step's end
//! (time 1). The equation solver's threads are `OMP_NUM_THREADS` = the `threads` given.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::Instant;

use serde::Serialize;

use super::frd::{read_frd_displacements, read_sta};
use super::results::{attach_results, summarize_displacement, DisplacementSummary};
use super::{Axes, FeError};
use crate::mesh::Mesh;

/// The CalculiX program: `ATLASMORPH_CCX` if set, else `ccx` on the `PATH`; `None` when neither exists.
pub fn find_ccx() -> Option<PathBuf> {
    if let Some(p) = std::env::var_os("ATLASMORPH_CCX") {
        return Some(PathBuf::from(p));
    }
    let path = std::env::var_os("PATH")?;
    std::env::split_paths(&path).map(|d| d.join("ccx")).find(|p| p.is_file())
}

/// The outcome of one solve.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SolveSummary {
    /// Whether the step reached its end.
    pub converged: bool,
    /// `ccx`'s exit code.
    pub exit_code: Option<i32>,
    /// Converged increments (`.sta` rows).
    pub increments: usize,
    /// Step time reached (1 = the end).
    pub time_reached: f64,
    /// Wall-clock time of `ccx` (s), for reports; never asserted on.
    pub solve_seconds: f64,
    /// Largest displacement of a fixed node (mm); 0 for a correct solve.
    pub max_fixed_displacement_mm: f64,
    /// Displacement figures (present when a result block was read).
    pub displacement: Option<DisplacementSummary>,
}

/// A deck to run: `dir/<job>.inp`, written from `mesh`, whose nodes are the mesh's followed by
/// `midside_nodes` midside nodes (a quadratic deck), with `fixed` the nodes fixed in all components.
#[derive(Debug, Clone, Copy)]
pub struct CalculixRun<'a> {
    /// The model folder.
    pub dir: &'a Path,
    /// The deck's file stem.
    pub job: &'a str,
    /// The mesh the deck was written from.
    pub mesh: &'a Mesh,
    /// Midside nodes after the mesh's (0 for a linear deck); their results are not kept.
    pub midside_nodes: usize,
    /// Nodes that must not move.
    pub fixed: &'a [u32],
    /// Anatomical axes of the mesh frame.
    pub axes: &'a Axes,
}

/// Run `ccx` on a deck with `threads` threads; returns the solve's summary and the mesh with results
/// ([`attach_results`]) when the `.frd` file has a displacement block.
pub fn run_calculix(
    ccx: &Path,
    run: &CalculixRun,
    threads: usize,
) -> Result<(SolveSummary, Option<Mesh>), FeError> {
    let CalculixRun { dir, job, mesh, midside_nodes, fixed, axes } = *run;
    let log_path = dir.join("ccx.log");
    let log = std::fs::File::create(&log_path).map_err(|e| FeError::io(&log_path, e))?;
    let err_log = log.try_clone().map_err(|e| FeError::io(&log_path, e))?;
    let t = Instant::now();
    let status = Command::new(ccx)
        .arg("-i")
        .arg(job)
        .current_dir(dir)
        .env("OMP_NUM_THREADS", threads.max(1).to_string())
        .stdin(Stdio::null())
        .stdout(log)
        .stderr(err_log)
        .status()
        .map_err(|e| FeError::Solver { program: ccx.display().to_string(), source: e })?;
    let solve_seconds = t.elapsed().as_secs_f64();
    let read = |ext: &str| {
        let p = dir.join(format!("{job}.{ext}"));
        std::fs::read_to_string(&p).map_err(|e| FeError::io(&p, e))
    };
    let log_text = std::fs::read_to_string(&log_path).unwrap_or_default();
    let (increments, time_reached) = read("sta").map(|s| read_sta(&s)).unwrap_or((0, 0.0));
    let converged = status.success() && log_text.contains("Job finished") && time_reached >= 1.0 - 1e-9;
    let frd_name = format!("{job}.frd");
    let results = match read("frd") {
        Ok(text) => {
            let mut r = read_frd_displacements(&text, &frd_name, mesh.points.len() + midside_nodes)?;
            r.displacement.truncate(mesh.points.len());
            Some(r)
        }
        Err(_) => None,
    };
    let max_fixed = results.as_ref().map_or(0.0, |r| {
        fixed
            .iter()
            .map(|&n| super::dot(r.displacement[n as usize], r.displacement[n as usize]).sqrt())
            .fold(0.0, f64::max)
    });
    let summary = SolveSummary {
        converged,
        exit_code: status.code(),
        increments,
        time_reached,
        solve_seconds,
        max_fixed_displacement_mm: max_fixed,
        displacement: results.as_ref().map(|r| summarize_displacement(mesh, &r.displacement, axes)),
    };
    Ok((summary, results.map(|r| attach_results(mesh, &r.displacement))))
}
