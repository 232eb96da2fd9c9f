//! What one job may ask for: explicit limits on the registration parameters, checked at
//! `POST /v1/jobs` against the subject's grid, and an estimate of the job's peak memory checked
//! against `max_job_memory_bytes` (422 `job_too_large`, with the estimate).
//!
//! The registration core validates its parameters for meaning (`RegistrationParams::validate`);
//! these limits are the service's: what one request may cost the shared machine.

use crate::registration::ffd::ControlGrid;
use crate::registration::mrf::SolverKind;
use crate::registration::params::RegistrationParams;
use crate::volume::Geometry;

/// Most non-rigid stages.
pub const MAX_STAGES: usize = 4;
/// Most control-grid levels per stage (δ halves at each level).
pub const MAX_LEVELS: usize = 6;
/// Most MRF cycles per level.
pub const MAX_CYCLES: usize = 20;
/// Finest control-point spacing allowed (mm), whatever the subject's voxels.
pub const MIN_FINEST_SPACING_MM: f64 = 2.0;
/// Most sweeps / rounds / iterations of any solver setting (`line_rounds`, `icm_sweeps`,
/// `max_iterations`, `max_sweeps`).
pub const MAX_SOLVER_SWEEPS: usize = 100;

/// Bytes per subject voxel held for the whole job: the normalised subject, the warped atlas, the
/// displacement (3 × f32), det ∇T and masks of the dense outputs, with slack (f32 each).
const BYTES_PER_SUBJECT_VOXEL: u64 = 32;
/// Bytes per atlas voxel: the atlas image and its normalised copy (f32).
const BYTES_PER_ATLAS_VOXEL: u64 = 8;
/// Bytes per working-grid voxel of a level: both smoothed images, the warped atlas (f32) and the
/// displacement cache (3 × f64).
const BYTES_PER_WORKING_VOXEL: u64 = 40;
/// Bytes per control point and label: unary costs plus solver messages (TRW-S keeps one per edge
/// direction and label; the tree DP less).
const BYTES_PER_CONTROL_LABEL: u64 = 32;

/// The configured part of the limits.
#[derive(Debug, Clone, Copy)]
pub struct JobLimits {
    /// Most control points of any level's grid (`max_control_points`).
    pub max_control_points: u64,
    /// Most estimated peak memory of one job (`max_job_memory_bytes`).
    pub max_job_memory_bytes: u64,
}

/// What a job is expected to cost.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct JobEstimate {
    /// Estimated peak memory (bytes).
    pub peak_memory_bytes: u64,
    /// Control points of the finest level.
    pub max_control_points: u64,
    /// MRF cycles in all.
    pub cycles: u64,
}

/// Why a job was refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum JobLimitError {
    /// A parameter beyond a limit (the message names it and the limit).
    #[error("{0}")]
    Param(String),
    /// The job would need more memory than one job may take.
    #[error(
        "the job would need about {} MiB of memory at its peak ({} control points at the finest \
         level), more than the limit of {} MiB per job; use fewer levels or a coarser initial \
         spacing",
        .estimate.peak_memory_bytes >> 20, .estimate.max_control_points, .limit >> 20
    )]
    TooLarge { estimate: JobEstimate, limit: u64 },
}

impl JobLimits {
    /// Check `params` for a subject of `shape` voxels of `spacing` mm and an atlas of
    /// `atlas_voxels` voxels; the estimate when it fits.
    pub fn check(
        &self,
        params: &RegistrationParams,
        shape: [usize; 3],
        spacing: [f64; 3],
        atlas_voxels: u64,
    ) -> Result<JobEstimate, JobLimitError> {
        let bad = |m: String| Err(JobLimitError::Param(m));
        if params.stages.len() > MAX_STAGES {
            return bad(format!("stages: at most {MAX_STAGES} stages (got {})", params.stages.len()));
        }
        check_solver(&params.solver)?;
        let geometry = Geometry::new(shape, spacing, [0.0; 3])
            .map_err(|e| JobLimitError::Param(format!("the subject's grid: {e}")))?;
        // The in-plane (smallest) voxel edge: thick slices (5–6 mm MR) are normal input, and the
        // tongue preset's finest grid (5 mm) must stay allowed on them.
        let voxel = spacing.iter().copied().fold(f64::INFINITY, f64::min);
        let min_finest = MIN_FINEST_SPACING_MM.max(voxel);
        let subject_voxels: u64 = shape.iter().map(|&d| d as u64).product();
        let mut peak_level = 0u64;
        let mut finest_points = 0u64;
        let mut cycles = 0u64;
        for (i, s) in params.stages.iter().enumerate() {
            if s.levels > MAX_LEVELS {
                return bad(format!("stages[{i}].levels: at most {MAX_LEVELS} (got {})", s.levels));
            }
            if s.cycles > MAX_CYCLES {
                return bad(format!("stages[{i}].cycles: at most {MAX_CYCLES} (got {})", s.cycles));
            }
            let finest = s.spacing_at(s.levels.saturating_sub(1));
            if finest < min_finest - 1e-9 {
                return bad(format!(
                    "stages[{i}]: the finest control-point spacing is {finest} mm \
                     (initial_spacing_mm / 2^(levels - 1)); it must be at least {min_finest} mm \
                     (the larger of {MIN_FINEST_SPACING_MM} mm and the subject's smallest voxel edge)"
                ));
            }
            let labels = 6 * s.steps as u64 + 1;
            for level in 0..s.levels {
                let delta = s.spacing_at(level);
                let points = ControlGrid::covering(&geometry, delta).len() as u64;
                if points > self.max_control_points {
                    return bad(format!(
                        "stages[{i}] level {level}: {points} control points at {delta} mm spacing, more \
                         than the limit of {}; use a coarser spacing",
                        self.max_control_points
                    ));
                }
                let target = (delta * s.image_spacing_fraction).min(s.max_image_spacing_mm);
                let working: u64 = (0..3)
                    .map(|a| {
                        let extent = (shape[a] as f64 - 1.0) * spacing[a];
                        (extent / target.max(spacing[a])).ceil() as u64 + 1
                    })
                    .product();
                let level_bytes = working
                    .min(subject_voxels)
                    .saturating_mul(BYTES_PER_WORKING_VOXEL)
                    .saturating_add(points.saturating_mul(labels).saturating_mul(BYTES_PER_CONTROL_LABEL));
                peak_level = peak_level.max(level_bytes);
                finest_points = finest_points.max(points);
            }
            cycles += (s.levels * s.cycles) as u64;
        }
        let estimate = JobEstimate {
            peak_memory_bytes: subject_voxels
                .saturating_mul(BYTES_PER_SUBJECT_VOXEL)
                .saturating_add(atlas_voxels.saturating_mul(BYTES_PER_ATLAS_VOXEL))
                .saturating_add(peak_level),
            max_control_points: finest_points,
            cycles,
        };
        if estimate.peak_memory_bytes > self.max_job_memory_bytes {
            return Err(JobLimitError::TooLarge { estimate, limit: self.max_job_memory_bytes });
        }
        Ok(estimate)
    }
}

fn check_solver(solver: &SolverKind) -> Result<(), JobLimitError> {
    let settings: Vec<(&str, usize)> = match solver {
        SolverKind::Expansion(p) => vec![("max_sweeps", p.max_sweeps)],
        SolverKind::Trws(p) => vec![
            ("max_iterations", p.max_iterations),
            ("line_rounds", p.line_rounds),
            ("icm_sweeps", p.icm_sweeps),
        ],
        SolverKind::TreeDp(p) => vec![("line_rounds", p.line_rounds), ("icm_sweeps", p.icm_sweeps)],
    };
    for (name, v) in settings {
        if v > MAX_SOLVER_SWEEPS {
            return Err(JobLimitError::Param(format!(
                "solver.{name}: at most {MAX_SOLVER_SWEEPS} (got {v})"
            )));
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::registration::params::FfdStageParams;

    const LIMITS: JobLimits = JobLimits { max_control_points: 1_000_000, max_job_memory_bytes: 8 << 30 };

    #[test]
    fn the_tongue_preset_fits_and_its_estimate_is_counted() {
        // 200 × 200 × 100 voxels of 1 mm; δ 20 → 10 → 5 mm.
        let e = LIMITS.check(&RegistrationParams::tongue(), [200, 200, 100], [1.0; 3], 1_000_000).unwrap();
        // Finest grid: ceil(199 / 5) + 3 = 43 per in-plane axis, ceil(99 / 5) + 3 = 23.
        assert_eq!(e.max_control_points, 43 * 43 * 23);
        assert_eq!(e.cycles, 3 * RegistrationParams::tongue().stages[0].cycles as u64);
        assert!(e.peak_memory_bytes > 4_000_000 * 32);
    }

    #[test]
    fn each_limit_names_its_parameter() {
        let stage = |initial_spacing_mm: f64, levels: usize, cycles: usize| FfdStageParams {
            initial_spacing_mm,
            levels,
            cycles,
            ..FfdStageParams::default()
        };
        let with =
            |stages: Vec<FfdStageParams>| RegistrationParams { stages, ..RegistrationParams::tongue() };
        let err =
            |p: RegistrationParams| LIMITS.check(&p, [200, 200, 100], [1.0; 3], 0).unwrap_err().to_string();
        // The request: 1 mm, 8 levels, 50 cycles.
        assert!(err(with(vec![stage(1.0, 8, 50)])).contains("levels: at most 6 (got 8)"));
        assert!(err(with(vec![stage(20.0, 3, 50)])).contains("cycles: at most 20 (got 50)"));
        assert!(LIMITS.check(&with(vec![stage(8.0, 3, 5)]), [200, 200, 100], [1.0; 3], 0).is_ok());
        assert!(err(with(vec![stage(4.0, 3, 5)])).contains("finest control-point spacing is 1 mm"));
        assert!(err(with(vec![stage(20.0, 2, 2); 5])).contains("at most 4 stages"));
        let mut p = RegistrationParams::tongue();
        p.solver = SolverKind::TreeDp(crate::registration::mrf::TreeDpParams {
            icm_sweeps: 1_000_000_000,
            ..Default::default()
        });
        assert!(err(p).contains("solver.icm_sweeps: at most 100 (got 1000000000)"));
        // The finest spacing must reach the smallest voxel edge (3 mm here): a 2 mm grid is refused.
        let e = LIMITS.check(&with(vec![stage(8.0, 3, 2)]), [100, 100, 30], [3.0, 3.0, 5.0], 0);
        assert!(e.unwrap_err().to_string().contains("at least 3 mm"));
        // Thick slices do not refuse the tongue preset (finest 5 mm on 1×1×6 mm voxels).
        assert!(LIMITS.check(&RegistrationParams::tongue(), [256, 256, 24], [1.0, 1.0, 6.0], 0).is_ok());
    }

    #[test]
    fn a_job_over_the_memory_limit_is_too_large_with_its_estimate() {
        let small = JobLimits { max_control_points: 1_000_000, max_job_memory_bytes: 64 << 20 };
        match small.check(&RegistrationParams::tongue(), [400, 400, 200], [0.5; 3], 0) {
            Err(JobLimitError::TooLarge { estimate, limit }) => {
                assert_eq!(limit, 64 << 20);
                assert!(estimate.peak_memory_bytes >= 32_000_000 * 32);
            }
            other => panic!("{other:?}"),
        }
    }
}
