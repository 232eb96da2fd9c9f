//! The whole job, end to end (DESIGN §1): register the atlas onto the subject, morph the atlas mesh
//! through `T⁻¹`, repair and score it, and write every result into a folder. The CLI's `register`,
//! the demo and the service's workers all run this one function.

use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicBool;
use std::time::Instant;

use serde::Serialize;

use crate::io::mesh_formats::{write_mesh, MeshFormatError};
use crate::io::nifti::{write_displacement, write_volume, NiftiDtype, NiftiError};
use crate::mesh::morph::{morph, PointMap};
use crate::mesh::overlap::{overlap, MaskRule, OverlapReport};
use crate::mesh::quality::{summarize, QualityReport, QualitySummary, QualityVsAtlas};
use crate::mesh::repair::{repair_morphed, RepairParams, RepairReport};
use crate::mesh::Mesh;
use crate::registration::params::RegistrationParams;
use crate::registration::pipeline::{register_region, AtlasRegion, ProgressStep, RegistrationError};
use crate::registration::transform::{InverseMap, Transform};
use crate::volume::{Interpolation, Volume};

/// The inputs of one job, already decoded.
pub struct JobInputs<'a> {
    /// Atlas image (moving, J), LPS mm.
    pub atlas_image: &'a Volume,
    /// Atlas FE mesh in the atlas image's LPS frame (mm).
    pub atlas_mesh: &'a Mesh,
    /// Optional atlas mask (on the atlas image's grid or any grid in the atlas frame).
    pub atlas_mask: Option<&'a Volume>,
    /// Subject image (fixed, I).
    pub subject_image: &'a Volume,
    /// Optional subject mask, on the subject grid.
    pub subject_mask: Option<&'a Volume>,
}

/// Options of the job beyond the registration parameters.
#[derive(Debug, Clone)]
pub struct JobOptions {
    /// Run the post-morph repair step when elements are irregular or have Table 2 errors.
    pub repair: bool,
    /// Repair parameters.
    pub repair_params: RepairParams,
}

impl Default for JobOptions {
    fn default() -> Self {
        Self { repair: true, repair_params: RepairParams::default() }
    }
}

/// Errors of a job.
#[derive(Debug, thiserror::Error)]
pub enum JobError {
    /// Registration failed or was cancelled.
    #[error(transparent)]
    Registration(#[from] RegistrationError),
    /// The morphed mesh could not be scored.
    #[error("mesh quality: {0}")]
    Quality(#[from] crate::mesh::quality::QualityError),
    /// The morphed mesh could not be repaired.
    #[error("mesh repair: {0}")]
    Repair(#[from] crate::mesh::repair::RepairError),
    /// The warped atlas mask could not be compared with the subject mask.
    #[error("mask overlap: {0}")]
    Overlap(#[from] crate::mesh::overlap::OverlapError),
    /// Writing a NIfTI result failed.
    #[error(transparent)]
    Nifti(#[from] NiftiError),
    /// Writing the mesh failed.
    #[error(transparent)]
    Mesh(#[from] MeshFormatError),
    /// Writing a JSON result failed.
    #[error("{path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
}

/// What a finished job reports (also written as `registration.json`).
#[derive(Debug, Clone, Serialize)]
pub struct JobSummary {
    /// Software version.
    pub software_version: &'static str,
    /// Parameters the run used.
    pub params: RegistrationParams,
    /// Seconds per step.
    pub timings: Vec<(String, f64)>,
    /// Per-cycle MRF figures.
    pub cycles: Vec<crate::registration::pipeline::CycleReport>,
    /// Mean |I − J∘T| over the subject grid, after the registration.
    pub final_similarity: SimilarityFigures,
    /// `det ∇T` of the written displacement over the subject grid.
    pub jacobian: JacobianFigures,
    /// Worst `|T(x_node) − node|` over the morphed mesh nodes (mm).
    pub worst_inversion_residual_mm: f64,
    /// Largest difference between the dense outputs and the exact transform at sampled voxels (mm).
    pub dense_field_error_mm: f64,
    /// How the dense outputs were made (lattice, cells evaluated exactly).
    pub dense_field: crate::registration::dense::DenseReport,
    /// Repair of the morphed mesh.
    pub repair: Option<RepairReport>,
    /// Irregular elements before repair.
    pub irregular_before_repair: usize,
    /// Quality of the final mesh.
    pub quality: QualitySummary,
    /// Quality of the atlas mesh (the same figures).
    pub atlas_quality: QualitySummary,
    /// The final mesh's quality next to the atlas's (JR/Q distributions, Table 2 errors).
    pub quality_vs_atlas: QualityVsAtlas,
    /// Overlap of the warped atlas mask with the subject mask, when both are given.
    pub overlap: Option<OverlapReport>,
}

/// The atlas mesh moved into the subject through `T⁻¹` (fibres pushed forward by its Jacobian): the
/// job's morph step, for any atlas mesh in the atlas image's frame.
pub fn morph_atlas(atlas: &Mesh, transform: &Transform) -> Mesh {
    morph(atlas, &Inverse(InverseMap { transform }))
}

struct Inverse<'a>(InverseMap<'a>);

impl PointMap for Inverse<'_> {
    fn apply(&self, p: [f64; 3]) -> [f64; 3] {
        self.0.point(p).point
    }

    fn jacobian(&self, p: [f64; 3]) -> [[f64; 3]; 3] {
        self.0.jacobian(p)
    }
}

/// Run a job and write its results into `out` (created if missing).
pub fn run_job(
    inputs: &JobInputs,
    params: &RegistrationParams,
    options: &JobOptions,
    out: &Path,
    progress: &(dyn Fn(&ProgressStep) + Sync),
    cancel: &AtomicBool,
) -> Result<(JobSummary, Mesh, Transform), JobError> {
    let io = |path: &Path| {
        let path = path.to_path_buf();
        move |source| JobError::Io { path, source }
    };
    std::fs::create_dir_all(out).map_err(io(out))?;
    let region = inputs.atlas_mesh.bounds().map(|(lo, hi)| AtlasRegion { lo, hi });
    let reg = register_region(inputs.subject_image, inputs.atlas_image, region, params, progress, cancel)?;
    let mut timings = reg.timings.clone();

    // Morph the atlas mesh through T⁻¹, then score and repair it.
    let t = Instant::now();
    let mut mesh = morph_atlas(inputs.atlas_mesh, &reg.transform);
    let worst_residual = inputs
        .atlas_mesh
        .points
        .iter()
        .zip(&mesh.points)
        .map(|(y, x)| {
            let back = reg.transform.apply(*x);
            ((back[0] - y[0]).powi(2) + (back[1] - y[1]).powi(2) + (back[2] - y[2]).powi(2)).sqrt()
        })
        .fold(0.0, f64::max);
    timings.push(("morph".into(), t.elapsed().as_secs_f64()));
    let t = Instant::now();
    let scored = repair_and_score(&mut mesh, inputs.atlas_mesh, options)?;
    timings.push(("quality_and_repair".into(), t.elapsed().as_secs_f64()));

    // Dense outputs on the subject grid, each written and dropped before the next is made (on the
    // 512×512×72 validation case the field is 226 MB and every warped image 75 MB).
    let dense = dense_outputs(inputs, &reg, out, &mut timings)?;
    let t = Instant::now();
    write_mesh(&out.join("mesh.vtk"), &mesh)?;
    let quality_report = QualityReport {
        summary: scored.quality.clone(),
        atlas: Some(scored.atlas_quality.clone()),
        vs_atlas: Some(scored.vs_atlas.clone()),
    };
    write_json(&out.join("quality.json"), &serde_json::to_value(&quality_report).unwrap_or_default())?;
    // The exact transform (affine + every elementary grid): compact, it is large and read by programs.
    let t_json = serde_json::to_vec(&reg.transform).unwrap_or_default();
    let t_path = out.join("transform.json");
    std::fs::write(&t_path, t_json).map_err(|source| JobError::Io { path: t_path.clone(), source })?;
    timings.push(("write".into(), t.elapsed().as_secs_f64()));

    let summary = JobSummary {
        software_version: env!("CARGO_PKG_VERSION"),
        params: params.clone(),
        timings,
        cycles: reg.cycles.clone(),
        final_similarity: dense.similarity,
        jacobian: dense.jacobian,
        worst_inversion_residual_mm: worst_residual,
        dense_field_error_mm: dense.report.error_mm,
        dense_field: dense.report,
        irregular_before_repair: scored.irregular_before,
        repair: scored.repair,
        quality: scored.quality,
        atlas_quality: scored.atlas_quality,
        quality_vs_atlas: scored.vs_atlas,
        overlap: dense.overlap,
    };
    write_json(&out.join("registration.json"), &serde_json::to_value(&summary).unwrap_or_default())?;
    Ok((summary, mesh, reg.transform))
}

/// The morphed mesh scored, repaired and scored again, next to its atlas.
struct Scored {
    irregular_before: usize,
    repair: Option<RepairReport>,
    quality: QualitySummary,
    atlas_quality: QualitySummary,
    vs_atlas: QualityVsAtlas,
}

/// Repair the morphed mesh when it has irregular elements or Table 2 errors (the atlas' own Table 2
/// errors are left alone), attach the per-element quality arrays, and score it next to its atlas.
fn repair_and_score(mesh: &mut Mesh, atlas: &Mesh, options: &JobOptions) -> Result<Scored, JobError> {
    let before = summarize(mesh)?;
    let atlas_quality = summarize(atlas)?;
    let table2_errors = |s: &QualitySummary| {
        s.aspect_ratio.map_or(0, |t| t.errors) + s.max_corner_angle_deg.map_or(0, |t| t.errors)
    };
    let repair = if options.repair && (before.irregular > 0 || table2_errors(&before) > 0) {
        Some(repair_morphed(mesh, atlas, &options.repair_params)?)
    } else {
        None
    };
    crate::mesh::quality::attach_cell_data(mesh)?;
    let quality = summarize(mesh)?;
    let vs_atlas = QualityVsAtlas::of(&atlas_quality, &quality);
    Ok(Scored { irregular_before: before.irregular, repair, quality, atlas_quality, vs_atlas })
}

/// What the dense outputs report.
struct DenseOutputs {
    report: crate::registration::dense::DenseReport,
    jacobian: JacobianFigures,
    similarity: SimilarityFigures,
    overlap: Option<OverlapReport>,
}

/// `T` on the subject grid: writes `displacement.nii.gz`, `warped_atlas.nii.gz` and, with an atlas
/// mask, `warped_atlas_mask.nii.gz` (and `overlap.json` with a subject mask). Holds the field and
/// one warped image at a time.
fn dense_outputs(
    inputs: &JobInputs,
    reg: &crate::registration::pipeline::Registration,
    out: &Path,
    timings: &mut Vec<(String, f64)>,
) -> Result<DenseOutputs, JobError> {
    let g = &inputs.subject_image.geometry;
    let t = Instant::now();
    let (dense, report) = reg.dense_on(g, DENSE_FIELD_CHECKS);
    timings.push(("dense_field".into(), t.elapsed().as_secs_f64()));
    let t = Instant::now();
    let jacobian = JacobianFigures::from(dense.jacobian_stats());
    timings.push(("dense_jacobian".into(), t.elapsed().as_secs_f64()));
    let (mut warp_s, mut write_s) = (0.0, 0.0);
    let timed = |slot: &mut f64, t: Instant| *slot += t.elapsed().as_secs_f64();

    let t = Instant::now();
    write_displacement(&out.join("displacement.nii.gz"), g, &dense.displacement)?;
    timed(&mut write_s, t);
    let t = Instant::now();
    let warped = dense.warp(inputs.atlas_image, Interpolation::Linear);
    timed(&mut warp_s, t);
    let similarity = SimilarityFigures::between(inputs.subject_image, &warped);
    let t = Instant::now();
    write_volume(&out.join("warped_atlas.nii.gz"), &warped, NiftiDtype::Float32)?;
    timed(&mut write_s, t);
    drop(warped);

    let mut overlap_report = None;
    if let Some(am) = inputs.atlas_mask {
        let t = Instant::now();
        let wm = dense.warp(am, Interpolation::Nearest);
        timed(&mut warp_s, t);
        let t = Instant::now();
        write_volume(&out.join("warped_atlas_mask.nii.gz"), &wm, NiftiDtype::UInt8)?;
        if let Some(sm) = inputs.subject_mask {
            let r = overlap(&wm, sm, MaskRule::Threshold)?;
            write_json(&out.join("overlap.json"), &serde_json::to_value(&r).unwrap_or_default())?;
            overlap_report = Some(r);
        }
        timed(&mut write_s, t);
    }
    timings.push(("warp".into(), warp_s));
    timings.push(("write_dense".into(), write_s));
    Ok(DenseOutputs { report, jacobian, similarity, overlap: overlap_report })
}

/// Voxels spread over the subject grid at which the dense field is checked against the exact
/// transform (`dense_field_error_mm`).
const DENSE_FIELD_CHECKS: usize = 4000;

/// `det ∇T` of the written displacement over the subject grid (`registration.json`'s `jacobian`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct JacobianFigures {
    /// Smallest and largest determinant.
    pub min: f64,
    pub max: f64,
    /// Voxels with a determinant ≤ 0 (folds; 0 for every transform this project makes).
    pub non_positive_voxels: usize,
    /// Voxels examined.
    pub voxels: usize,
}

impl From<crate::registration::transform::JacobianStats> for JacobianFigures {
    fn from(j: crate::registration::transform::JacobianStats) -> Self {
        Self { min: j.min, max: j.max, non_positive_voxels: j.non_positive, voxels: j.count }
    }
}

/// How closely the warped atlas matches the subject (`registration.json`'s `final_similarity`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct SimilarityFigures {
    /// Mean |I − J∘T| over the subject grid, in the images' own intensities.
    pub mean_abs_difference: f64,
    /// The same over the subject's intensity range.
    pub mean_abs_difference_over_subject_range: f64,
}

impl SimilarityFigures {
    fn between(subject: &Volume, warped: &Volume) -> Self {
        let s = subject.as_slice();
        let w = warped.as_slice();
        let (lo, hi, _) = subject.stats();
        let scale = if hi > lo { 1.0 / (hi - lo) as f64 } else { 1.0 };
        let mad: f64 =
            s.iter().zip(w).map(|(a, b)| ((a - b) as f64).abs()).sum::<f64>() / s.len().max(1) as f64;
        Self { mean_abs_difference: mad, mean_abs_difference_over_subject_range: mad * scale }
    }
}

fn write_json(path: &Path, v: &serde_json::Value) -> Result<(), JobError> {
    let s = serde_json::to_string_pretty(v).unwrap_or_default();
    std::fs::write(path, s).map_err(|source| JobError::Io { path: path.to_path_buf(), source })
}
