//! The cost model of one job: its peak memory and its run time, from the subject's and the atlas'
//! grids, the resolved parameters and the mesh, calibrated by measuring the release binary
//! (`atlasmorph register`, `--threads 2`; peak RSS from `/usr/bin/time -v`, wall time;
//! `benches/job_cost/measure.sh`) on the demo and on validation cases from 256×256×25 to
//! 512×512×72 voxels, with the tongue preset and with finer grids and the whole image
//! (HARDENING_STATUS.md, round 5, has the measured-vs-estimated table; the test below holds it).
//!
//! Memory is a sum of the buffers of every phase (the inputs, their normalised copies and the
//! dense outputs on the subject grid; the largest level's working grids and MRF tables; every
//! cycle's elementary transform; the mesh), more than is alive at any one moment. The sum alone is
//! at least 1.04× every measured peak; [`MEMORY_MARGIN`] (1.2) comes on top, so the estimate is at
//! least 1.25× every measurement. Levels are counted on the whole subject: with a region of
//! interest (the tongue preset) the real grids are smaller and the estimate looser (up to 3× on a
//! large subject with a fine grid).
//!
//! Time is a sum of per-voxel, per-litre, per-cycle and per-element terms, times [`TIME_MARGIN`]
//! (1.5): 1.8–4.6× the measured wall times at 2 threads on a shared machine. It depends on the
//! machine and its load, so it is a guide for `job_timeout_seconds`, not a bound.

use super::{check_stage, JobCost, JobEstimate, JobLimitError, JobSize};
use crate::registration::ffd::ControlGrid;
use crate::registration::params::{FfdStageParams, RegistrationParams};
use crate::volume::pyramid::downsampled_geometry;
use crate::volume::Geometry;

/// Memory of the process before the job's buffers (binary, allocator, thread stacks).
pub const BASE_BYTES: u64 = 24 << 20;
/// Bytes per subject voxel: the image and its mask (f32), the normalised copy, the copies a
/// level-0 downsample and the region-of-interest crop make, and the dense outputs (displacement
/// 3 × f32, warped atlas and mask, det ∇T, the NIfTI writer's buffers), not all alive at once.
pub const BYTES_PER_SUBJECT_VOXEL: u64 = 44;
/// Bytes per atlas voxel: the image and its mask, the normalised copy and a downsample's copies.
pub const BYTES_PER_ATLAS_VOXEL: u64 = 20;
/// Bytes per working-grid voxel of a level (the subject's and the atlas' working grids, counted
/// on the whole subject; a region of interest only shrinks them): the smoothed images, the warped
/// atlas and the displacement caches (3 × f32, old and new).
pub const BYTES_PER_WORKING_VOXEL: u64 = 16;
/// Bytes per working-grid voxel of a level with continuous refinement
/// ([`crate::registration::refine`]): the sampled intensities and their gradients (f64), the LNCC
/// window sums of both images and their temporaries, the criterion's derivative.
pub const BYTES_PER_REFINE_VOXEL: u64 = 160;
/// Bytes per control point and label of a level: unary costs (f32) and the solver's messages.
pub const BYTES_PER_CONTROL_LABEL: u64 = 20;
/// Bytes per control point of every cycle's elementary transform, kept to the end (3 × f64 and
/// its packed f32 copy).
pub const BYTES_PER_CONTROL_POINT_KEPT: u64 = 40;
/// Bytes per mesh node (the atlas and morphed points, quality and repair data).
pub const BYTES_PER_MESH_NODE: u64 = 256;
/// Bytes per mesh element (connectivity and per-cell quality).
pub const BYTES_PER_MESH_ELEMENT: u64 = 256;
/// Factor over the sum of the terms above (which alone already bounds every measured run).
pub const MEMORY_MARGIN: f64 = 1.2;

/// Seconds of a job besides its voxel work (start-up, reading the mesh, writing JSON).
pub const BASE_SECONDS: f64 = 0.5;
/// Seconds per subject voxel: normalising, the affine stage, the dense field and its det ∇T,
/// the warps and writing the NIfTI outputs.
pub const SECONDS_PER_SUBJECT_VOXEL: f64 = 1.3e-6;
/// Seconds per litre of the subject's extent (the dense field's exact evaluations and the
/// affine stage's samples scale with the imaged volume more than with its voxels).
pub const SECONDS_PER_SUBJECT_LITRE: f64 = 0.9;
/// Seconds per working-grid voxel of one cycle besides the unary (warp, projection, cache
/// composition).
pub const SECONDS_PER_WORKING_VOXEL: f64 = 4.5e-7;
/// Seconds per working-grid voxel and label of one cycle (the unary costs).
pub const SECONDS_PER_WORKING_LABEL: f64 = 2e-8;
/// Seconds per control point and label of one cycle (the MRF solver).
pub const SECONDS_PER_CONTROL_LABEL: f64 = 1.8e-7;
/// Seconds per working-grid voxel of one refinement iteration (B-spline evaluation, sampling, the
/// LNCC window sums, the gradient's projection): 1.2e-7 measured on the whole brain pair's finest
/// level (3.5 M voxels, 2 threads, dev profile).
pub const SECONDS_PER_REFINE_VOXEL_ITERATION: f64 = 1.5e-7;
/// Seconds per mesh element (morph, quality, repair).
pub const SECONDS_PER_MESH_ELEMENT: f64 = 1e-4;
/// Factor over the sum of the terms above.
pub const TIME_MARGIN: f64 = 1.5;

/// The estimate of `params` on `size`; a level whose grid has more than `max_control_points`, or a
/// stage beyond the limits of [`check_stage`], is refused naming the parameter.
pub fn estimate(
    params: &RegistrationParams,
    size: &JobSize,
    max_control_points: u64,
) -> Result<JobEstimate, JobLimitError> {
    let subject = Geometry::new(size.subject_shape, size.subject_spacing, [0.0; 3])
        .map_err(|e| JobLimitError::Param(format!("the subject's grid: {e}")))?;
    let atlas = Geometry::new(size.atlas_shape, size.atlas_spacing, [0.0; 3])
        .map_err(|e| JobLimitError::Param(format!("the atlas image's grid: {e}")))?;
    let subject_voxels = voxels(&subject);
    let mut peak_level = 0u64;
    let mut kept_points = 0u64;
    let mut finest_points = 0u64;
    let mut cycles = 0u64;
    let mut cycle_seconds = 0.0;
    for (i, s) in params.stages.iter().enumerate() {
        check_stage(i, s, size.subject_spacing)?;
        for level in 0..s.levels {
            let l = level_size(s, level, &subject, &atlas);
            if l.points > max_control_points {
                return Err(JobLimitError::Param(format!(
                    "stages[{i}] level {level}: {} control points at {} mm spacing, more than the \
                     limit of {max_control_points}; use a coarser spacing",
                    l.points,
                    s.spacing_at(level)
                )));
            }
            let labels = 6 * s.steps as u64 + 1;
            let refine_iterations = s.refine.iterations_at(level + 1 == s.levels) as u64;
            let refine_bytes = if refine_iterations > 0 {
                l.working_fixed.saturating_mul(BYTES_PER_REFINE_VOXEL)
            } else {
                0
            };
            let level_bytes = (l.working_fixed + l.working_moving)
                .saturating_mul(BYTES_PER_WORKING_VOXEL)
                .saturating_add(l.points.saturating_mul(labels).saturating_mul(BYTES_PER_CONTROL_LABEL))
                .saturating_add(refine_bytes);
            peak_level = peak_level.max(level_bytes);
            finest_points = finest_points.max(l.points);
            kept_points = kept_points.saturating_add(l.points.saturating_mul(s.cycles as u64));
            cycles += s.cycles as u64;
            cycle_seconds += s.cycles as f64
                * (l.working_fixed as f64 * SECONDS_PER_WORKING_VOXEL
                    + labels as f64
                        * (l.working_fixed as f64 * SECONDS_PER_WORKING_LABEL
                            + l.points as f64 * SECONDS_PER_CONTROL_LABEL))
                + (refine_iterations * l.working_fixed) as f64 * SECONDS_PER_REFINE_VOXEL_ITERATION;
        }
    }
    let bytes = BASE_BYTES
        .saturating_add(subject_voxels.saturating_mul(BYTES_PER_SUBJECT_VOXEL))
        .saturating_add(voxels(&atlas).saturating_mul(BYTES_PER_ATLAS_VOXEL))
        .saturating_add(peak_level)
        .saturating_add(kept_points.saturating_mul(BYTES_PER_CONTROL_POINT_KEPT))
        .saturating_add(size.mesh_nodes.saturating_mul(BYTES_PER_MESH_NODE))
        .saturating_add(size.mesh_elements.saturating_mul(BYTES_PER_MESH_ELEMENT));
    let seconds = BASE_SECONDS
        + subject_voxels as f64 * SECONDS_PER_SUBJECT_VOXEL
        + litres(&subject) * SECONDS_PER_SUBJECT_LITRE
        + cycle_seconds
        + size.mesh_elements as f64 * SECONDS_PER_MESH_ELEMENT;
    Ok(JobEstimate {
        cost: JobCost {
            memory_bytes: (bytes as f64 * MEMORY_MARGIN).min(u64::MAX as f64) as u64,
            seconds: (seconds * TIME_MARGIN).ceil().min(u64::MAX as f64) as u64,
        },
        max_control_points: finest_points,
        cycles,
    })
}

/// The grids of one level.
struct LevelSize {
    /// Control points.
    points: u64,
    /// Voxels of the subject's working grid.
    working_fixed: u64,
    /// Voxels of the atlas' working grid.
    working_moving: u64,
}

/// The grids of `level` of stage `s` as the pipeline makes them (both images downsampled to the
/// level's working spacing, the control grid covering the subject).
fn level_size(s: &FfdStageParams, level: usize, subject: &Geometry, atlas: &Geometry) -> LevelSize {
    let delta = s.spacing_at(level);
    let target = (delta * s.image_spacing_fraction).min(s.max_image_spacing_mm);
    let working =
        |g: &Geometry| downsampled_geometry(g, [target; 3]).map(|w| voxels(&w)).unwrap_or(voxels(g));
    LevelSize {
        points: ControlGrid::covering(subject, delta).len() as u64,
        working_fixed: working(subject),
        working_moving: working(atlas),
    }
}

/// The grid's extent (litres: the product of shape × spacing, mm³ / 10⁶).
fn litres(g: &Geometry) -> f64 {
    (0..3).map(|a| g.shape[a] as f64 * g.spacing[a]).product::<f64>() / 1e6
}

fn voxels(g: &Geometry) -> u64 {
    g.shape.iter().map(|&d| d as u64).product()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// One calibration run: `atlasmorph register` (release, `--threads 2`, the tongue preset and
    /// the masks) on a subject of `subject` voxels of `spacing` mm and an atlas of `atlas` voxels of
    /// `atlas_spacing` mm (the tongue mesh: 946 nodes, 740 elements); `params` patches the preset.
    struct Run {
        case: &'static str,
        subject: [usize; 3],
        spacing: [f64; 3],
        atlas: [usize; 3],
        atlas_spacing: [f64; 3],
        params: &'static str,
        /// "Maximum resident set size" of `/usr/bin/time -v` (KiB).
        rss_kib: u64,
        /// Wall time (s).
        wall_s: f64,
    }

    const DEMO_ATLAS: [usize; 3] = [126, 116, 56];
    const VALIDATION_ATLAS: [usize; 3] = [196, 186, 91];
    const ATLAS_SPACING: [f64; 3] = [1.0, 1.0, 2.0];

    /// The runs of HARDENING_STATUS.md, round 5.
    const RUNS: &[Run] = &[
        Run {
            case: "demo (tongue preset)",
            subject: [126, 116, 23],
            spacing: [1.0, 1.0, 5.0],
            atlas: DEMO_ATLAS,
            atlas_spacing: ATLAS_SPACING,
            params: "",
            rss_kib: 71_904,
            wall_s: 3.21,
        },
        Run {
            case: "oblique-256x25-0.8x4-lesion",
            subject: [256, 256, 25],
            spacing: [0.8, 0.8, 4.0],
            atlas: VALIDATION_ATLAS,
            atlas_spacing: ATLAS_SPACING,
            params: "",
            rss_kib: 214_304,
            wall_s: 9.19,
        },
        Run {
            case: "coronal-256x32-1x5",
            subject: [256, 256, 32],
            spacing: [1.0, 1.0, 5.0],
            atlas: VALIDATION_ATLAS,
            atlas_spacing: ATLAS_SPACING,
            params: "",
            rss_kib: 225_456,
            wall_s: 9.55,
        },
        Run {
            case: "sagittal-256x60-0.9x3-lesion",
            subject: [256, 256, 60],
            spacing: [0.9, 0.9, 3.0],
            atlas: VALIDATION_ATLAS,
            atlas_spacing: ATLAS_SPACING,
            params: "",
            rss_kib: 363_152,
            wall_s: 14.21,
        },
        Run {
            case: "axial-512x29-0.5x5-lesion",
            subject: [512, 512, 29],
            spacing: [0.5, 0.5, 5.0],
            atlas: VALIDATION_ATLAS,
            atlas_spacing: ATLAS_SPACING,
            params: "",
            rss_kib: 478_748,
            wall_s: 12.64,
        },
        Run {
            case: "oblique-512x72-0.45x2",
            subject: [512, 512, 72],
            spacing: [0.45, 0.45, 2.0],
            atlas: VALIDATION_ATLAS,
            atlas_spacing: ATLAS_SPACING,
            params: "",
            rss_kib: 990_472,
            wall_s: 29.54,
        },
        Run {
            case: "demo, 4 levels (δ 20 → 2.5 mm)",
            subject: [126, 116, 23],
            spacing: [1.0, 1.0, 5.0],
            atlas: DEMO_ATLAS,
            atlas_spacing: ATLAS_SPACING,
            params: r#"{"stages":[{"levels":4}]}"#,
            rss_kib: 156_272,
            wall_s: 6.53,
        },
        Run {
            case: "sagittal-256x60, 4 levels",
            subject: [256, 256, 60],
            spacing: [0.9, 0.9, 3.0],
            atlas: VALIDATION_ATLAS,
            atlas_spacing: ATLAS_SPACING,
            params: r#"{"stages":[{"levels":4}]}"#,
            rss_kib: 376_184,
            wall_s: 23.73,
        },
        Run {
            case: "demo, whole image",
            subject: [126, 116, 23],
            spacing: [1.0, 1.0, 5.0],
            atlas: DEMO_ATLAS,
            atlas_spacing: ATLAS_SPACING,
            params: r#"{"roi_margin_mm":null}"#,
            rss_kib: 72_852,
            wall_s: 3.29,
        },
        Run {
            case: "sagittal-256x60, whole image",
            subject: [256, 256, 60],
            spacing: [0.9, 0.9, 3.0],
            atlas: VALIDATION_ATLAS,
            atlas_spacing: ATLAS_SPACING,
            params: r#"{"roi_margin_mm":null}"#,
            rss_kib: 363_456,
            wall_s: 23.46,
        },
        Run {
            case: "oblique-512x72, whole image",
            subject: [512, 512, 72],
            spacing: [0.45, 0.45, 2.0],
            atlas: VALIDATION_ATLAS,
            atlas_spacing: ATLAS_SPACING,
            params: r#"{"roi_margin_mm":null}"#,
            rss_kib: 998_992,
            wall_s: 37.85,
        },
        Run {
            case: "demo, 4 levels, whole image",
            subject: [126, 116, 23],
            spacing: [1.0, 1.0, 5.0],
            atlas: DEMO_ATLAS,
            atlas_spacing: ATLAS_SPACING,
            params: r#"{"stages":[{"levels":4}],"roi_margin_mm":null}"#,
            rss_kib: 167_424,
            wall_s: 8.41,
        },
        Run {
            case: "sagittal-256x60, 4 levels, whole image",
            subject: [256, 256, 60],
            spacing: [0.9, 0.9, 3.0],
            atlas: VALIDATION_ATLAS,
            atlas_spacing: ATLAS_SPACING,
            params: r#"{"stages":[{"levels":4}],"roi_margin_mm":null}"#,
            rss_kib: 761_328,
            wall_s: 56.56,
        },
    ];

    #[test]
    fn the_memory_estimate_bounds_every_measured_run() {
        for r in RUNS {
            let mut params = RegistrationParams::tongue();
            if !r.params.is_empty() {
                let patch: serde_json::Value = serde_json::from_str(r.params).unwrap();
                params = crate::registration::params::apply_override(&params, &patch).unwrap();
            }
            let size = JobSize {
                subject_shape: r.subject,
                subject_spacing: r.spacing,
                atlas_shape: r.atlas,
                atlas_spacing: r.atlas_spacing,
                mesh_nodes: 946,
                mesh_elements: 740,
            };
            let e = estimate(&params, &size, u64::MAX).unwrap().cost;
            let measured = r.rss_kib * 1024;
            eprintln!(
                "{:<40} measured {:>5} MiB {:>6.1} s, estimated {:>5} MiB {:>4} s ({:.2}×, {:.2}×)",
                r.case,
                measured >> 20,
                r.wall_s,
                e.memory_bytes >> 20,
                e.seconds,
                e.memory_bytes as f64 / measured as f64,
                e.seconds as f64 / r.wall_s
            );
            // The model alone (without its margin) bounds every run; the margin comes on top.
            assert!(e.memory_bytes as f64 >= measured as f64 * MEMORY_MARGIN, "{}", r.case);
        }
    }
}
