//! What one job may ask for: explicit limits on the registration parameters, checked at
//! `POST /v1/jobs` against the subject's grid, and an estimate of the job's peak memory and run
//! time ([`cost_model`]) checked against `max_job_memory_bytes` and `job_timeout_seconds` (422
//! `job_too_large`, with the estimate). The estimate is stored with the job; workers reserve its
//! memory before they compute ([`super::jobs`]).
//!
//! The registration core validates its parameters for meaning (`RegistrationParams::validate`);
//! these limits are the service's: what one request may cost the shared machine.

pub mod cost_model;

use crate::registration::mrf::SolverKind;
use crate::registration::params::{FfdStageParams, RegistrationParams};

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

/// The sizes a job's cost depends on besides its parameters: the subject's and the atlas' grids
/// and the atlas mesh.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct JobSize {
    /// The subject's voxels along i, j, k.
    pub subject_shape: [usize; 3],
    /// The subject's voxel spacing (mm).
    pub subject_spacing: [f64; 3],
    /// The atlas image's voxels along i, j, k.
    pub atlas_shape: [usize; 3],
    /// The atlas image's voxel spacing (mm).
    pub atlas_spacing: [f64; 3],
    /// Atlas mesh nodes.
    pub mesh_nodes: u64,
    /// Atlas mesh elements.
    pub mesh_elements: u64,
}

/// The configured part of the limits.
#[derive(Debug, Clone, Copy)]
pub struct JobLimits {
    /// Most control points of any level's grid (`max_control_points`).
    pub max_control_points: u64,
    /// Most estimated peak memory of one job (`max_job_memory_bytes`).
    pub max_job_memory_bytes: u64,
    /// Most estimated run time of one job (`job_timeout_seconds`).
    pub max_job_seconds: u64,
}

/// A job's estimated cost, computed when it is created and stored with it: a worker reserves
/// `memory_bytes` of its memory budget before it starts the job.
#[derive(
    Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize, utoipa::ToSchema,
)]
pub struct JobCost {
    /// Estimated peak memory (bytes): calibrated to lie above the measured peak RSS, with a
    /// margin.
    pub memory_bytes: u64,
    /// Estimated run time (seconds; calibrated on 2 cores, a guide rather than a bound).
    pub seconds: u64,
}

/// What a job is expected to cost.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct JobEstimate {
    /// Peak memory and run time.
    pub cost: JobCost,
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
    /// The job would need more memory or time than one job may take.
    #[error(
        "the job would need about {} MiB of memory at its peak and about {} s ({} control points at \
         the finest level, {} MRF cycles); one job may take at most {} MiB (max_job_memory_bytes) and \
         {} s (job_timeout_seconds); use fewer levels or cycles, or a coarser initial spacing",
        .estimate.cost.memory_bytes >> 20, .estimate.cost.seconds, .estimate.max_control_points,
        .estimate.cycles, .limits.max_job_memory_bytes >> 20, .limits.max_job_seconds
    )]
    TooLarge { estimate: JobEstimate, limits: LimitFigures },
}

/// The limits a refused job was held against (for the message).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct LimitFigures {
    /// `max_job_memory_bytes`.
    pub max_job_memory_bytes: u64,
    /// `job_timeout_seconds`.
    pub max_job_seconds: u64,
}

impl JobLimits {
    /// Check `params` for a job of `size`; the estimate when it fits both the parameter limits and
    /// the per-job memory and time limits.
    pub fn check(&self, params: &RegistrationParams, size: &JobSize) -> Result<JobEstimate, JobLimitError> {
        if params.stages.len() > MAX_STAGES {
            return Err(JobLimitError::Param(format!(
                "stages: at most {MAX_STAGES} stages (got {})",
                params.stages.len()
            )));
        }
        check_solver(&params.solver)?;
        let estimate = cost_model::estimate(params, size, self.max_control_points)?;
        if estimate.cost.memory_bytes > self.max_job_memory_bytes
            || estimate.cost.seconds > self.max_job_seconds
        {
            let limits = LimitFigures {
                max_job_memory_bytes: self.max_job_memory_bytes,
                max_job_seconds: self.max_job_seconds,
            };
            return Err(JobLimitError::TooLarge { estimate, limits });
        }
        Ok(estimate)
    }
}

/// Check one stage's levels, cycles and finest spacing against the limits.
fn check_stage(i: usize, s: &FfdStageParams, spacing: [f64; 3]) -> Result<(), JobLimitError> {
    let bad = |m: String| Err(JobLimitError::Param(m));
    if s.levels > MAX_LEVELS {
        return bad(format!("stages[{i}].levels: at most {MAX_LEVELS} (got {})", s.levels));
    }
    if s.cycles > MAX_CYCLES {
        return bad(format!("stages[{i}].cycles: at most {MAX_CYCLES} (got {})", s.cycles));
    }
    // The in-plane (smallest) voxel edge: thick slices (5–6 mm MR) are normal input, and the
    // tongue preset's finest grid (5 mm) must stay allowed on them.
    let voxel = spacing.iter().copied().fold(f64::INFINITY, f64::min);
    let min_finest = MIN_FINEST_SPACING_MM.max(voxel);
    let finest = s.spacing_at(s.levels.saturating_sub(1));
    if finest < min_finest - 1e-9 {
        return bad(format!(
            "stages[{i}]: the finest control-point spacing is {finest} mm \
             (initial_spacing_mm / 2^(levels - 1)); it must be at least {min_finest} mm \
             (the larger of {MIN_FINEST_SPACING_MM} mm and the subject's smallest voxel edge)"
        ));
    }
    Ok(())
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

    const LIMITS: JobLimits =
        JobLimits { max_control_points: 1_000_000, max_job_memory_bytes: 8 << 30, max_job_seconds: 3600 };

    /// A subject of `shape` voxels of `spacing` mm, the demo atlas' grid and a small mesh.
    fn size(shape: [usize; 3], spacing: [f64; 3]) -> JobSize {
        JobSize {
            subject_shape: shape,
            subject_spacing: spacing,
            atlas_shape: [100, 100, 100],
            atlas_spacing: [1.0; 3],
            mesh_nodes: 1_000,
            mesh_elements: 1_000,
        }
    }

    #[test]
    fn the_tongue_preset_fits_and_its_estimate_is_counted() {
        // 200 × 200 × 100 voxels of 1 mm; δ 20 → 10 → 5 mm.
        let e = LIMITS.check(&RegistrationParams::tongue(), &size([200, 200, 100], [1.0; 3])).unwrap();
        // Finest grid: ceil(199 / 5) + 3 = 43 per in-plane axis, ceil(99 / 5) + 3 = 23.
        assert_eq!(e.max_control_points, 43 * 43 * 23);
        assert_eq!(e.cycles, 3 * RegistrationParams::tongue().stages[0].cycles as u64);
        assert!(e.cost.memory_bytes > 4_000_000 * cost_model::BYTES_PER_SUBJECT_VOXEL);
        assert!(e.cost.seconds > 0);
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
        let big = size([200, 200, 100], [1.0; 3]);
        let err = |p: RegistrationParams| LIMITS.check(&p, &big).unwrap_err().to_string();
        // The request: 1 mm, 8 levels, 50 cycles.
        assert!(err(with(vec![stage(1.0, 8, 50)])).contains("levels: at most 6 (got 8)"));
        assert!(err(with(vec![stage(20.0, 3, 50)])).contains("cycles: at most 20 (got 50)"));
        assert!(LIMITS.check(&with(vec![stage(8.0, 3, 5)]), &big).is_ok());
        assert!(err(with(vec![stage(4.0, 3, 5)])).contains("finest control-point spacing is 1 mm"));
        assert!(err(with(vec![stage(20.0, 2, 2); 5])).contains("at most 4 stages"));
        let mut p = RegistrationParams::tongue();
        p.solver = SolverKind::TreeDp(crate::registration::mrf::TreeDpParams {
            icm_sweeps: 1_000_000_000,
            ..Default::default()
        });
        assert!(err(p).contains("solver.icm_sweeps: at most 100 (got 1000000000)"));
        // The finest spacing must reach the smallest voxel edge (3 mm here): a 2 mm grid is refused.
        let e = LIMITS.check(&with(vec![stage(8.0, 3, 2)]), &size([100, 100, 30], [3.0, 3.0, 5.0]));
        assert!(e.unwrap_err().to_string().contains("at least 3 mm"));
        // Thick slices do not refuse the tongue preset (finest 5 mm on 1×1×6 mm voxels).
        let thick = size([256, 256, 24], [1.0, 1.0, 6.0]);
        assert!(LIMITS.check(&RegistrationParams::tongue(), &thick).is_ok());
    }

    #[test]
    fn a_job_over_the_memory_or_time_limit_is_too_large_with_its_estimate() {
        let tight = JobLimits { max_job_memory_bytes: 64 << 20, ..LIMITS };
        let big = size([400, 400, 200], [0.5; 3]);
        match tight.check(&RegistrationParams::tongue(), &big) {
            Err(JobLimitError::TooLarge { estimate, limits }) => {
                assert_eq!(limits.max_job_memory_bytes, 64 << 20);
                assert!(estimate.cost.memory_bytes >= 32_000_000 * cost_model::BYTES_PER_SUBJECT_VOXEL);
            }
            other => panic!("{other:?}"),
        }
        let fits = LIMITS.check(&RegistrationParams::tongue(), &big).unwrap();
        let short = JobLimits { max_job_seconds: fits.cost.seconds - 1, ..LIMITS };
        let e = short.check(&RegistrationParams::tongue(), &big).unwrap_err();
        assert!(matches!(e, JobLimitError::TooLarge { .. }), "{e:?}");
        assert!(e.to_string().contains(&format!("about {} s", fits.cost.seconds)), "{e}");
    }
}
