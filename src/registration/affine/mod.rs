//! Global registration (paper "Volume Image Registration", DESIGN §3.1): rigid, then affine, on an
//! image pyramid in world millimetres, maximising NCC or Mattes mutual information.
//!
//! Fixed image I = subject, moving image J = atlas. The result maps a subject point (LPS mm) to an
//! atlas point (LPS mm), so resampling the atlas through it gives `J ∘ T` on the subject grid.
//!
//! The pipeline of [`register_affine`]:
//! 1. normalise both images' intensities (robust percentiles, [`crate::volume::normalize`]);
//! 2. choose the transform centre and starting translation ([`Initialization`]);
//! 3. build both pyramids at the level spacings in mm ([`crate::volume::pyramid`]);
//! 4. rigid stage (6 parameters) over its levels, then affine stage (12 parameters) over its own,
//!    each level maximising the metric on a fixed, seeded random subset of subject voxels with
//!    quasi-Newton gradient ascent (analytic metric gradient, rayon over samples).
//!
//! ```no_run
//! use std::sync::atomic::AtomicBool;
//! use atlasmorph::registration::affine::{register_affine, AffineParams};
//! # fn get() -> (atlasmorph::volume::Volume, atlasmorph::volume::Volume) { unimplemented!() }
//! let (subject, atlas) = get();
//! let cancel = AtomicBool::new(false);
//! let r = register_affine(&subject, &atlas, &AffineParams::default(), &|step, f| eprintln!("{step} {f:.2}"), &cancel)?;
//! println!("MI {:.3}, subject centre goes to {:?}", r.final_metric, r.transform.apply(subject.geometry.center()));
//! # Ok::<(), atlasmorph::registration::affine::AffineError>(())
//! ```

mod metric;
mod optimizer;
mod params;
mod sampling;
mod transform;

use std::sync::atomic::AtomicBool;
use std::time::Instant;

use nalgebra::{Matrix3, Vector3};
use serde::{Deserialize, Serialize};

pub use optimizer::StopReason;
pub use params::{AffineMetric, AffineParams, Initialization, LevelParams};
pub use transform::{identity_parameters, AffineTransform, N_PARAMS, N_RIGID};

use crate::volume::normalize::{normalize_percentiles, NormalizeError};
use crate::volume::pyramid::{Pyramid, PyramidError};
use crate::volume::Volume;
use metric::{Evaluator, MetricKind};
use transform::{linear_from_parameters, linear_jacobian};

/// Errors of the affine stage.
#[derive(Debug, thiserror::Error)]
pub enum AffineError {
    /// The cancel flag was raised.
    #[error("affine registration was cancelled")]
    Cancelled,
    /// A parameter is out of range.
    #[error("invalid affine parameter `{field}`: {reason}")]
    InvalidParameter {
        /// The field of [`AffineParams`].
        field: &'static str,
        /// What is wrong.
        reason: String,
    },
    /// Too few subject samples map inside the atlas image at the start of a level.
    #[error(
        "{stage:?} stage, {spacing_mm} mm level: fewer than {needed} of {samples} subject samples map inside \
         the atlas image (do the two images overlap in LPS space?)"
    )]
    NoOverlap {
        /// Stage.
        stage: Stage,
        /// Level spacing (mm).
        spacing_mm: f64,
        /// Samples drawn.
        samples: usize,
        /// Samples that had to be inside.
        needed: usize,
    },
    /// A 4×4 matrix is not a valid affine map.
    #[error("not an affine matrix: {0}")]
    BadMatrix(String),
    /// The linear part is singular.
    #[error("the affine map is singular (det {determinant:e}) and has no inverse")]
    NotInvertible {
        /// Determinant of the linear part.
        determinant: f64,
    },
    /// The linear part is a reflection or singular: no rotation/scale/shear parameters exist.
    #[error("the affine map has det {determinant:e} <= 0 (a reflection) and no 12-parameter form")]
    NotRepresentable {
        /// Determinant of the linear part.
        determinant: f64,
    },
    /// Intensity normalisation failed (e.g. a flat image).
    #[error("intensity normalisation: {0}")]
    Normalize(#[from] NormalizeError),
    /// Building an image pyramid failed.
    #[error("image pyramid: {0}")]
    Pyramid(#[from] PyramidError),
}

/// A stage of the global registration.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Stage {
    /// Translation and rotation (6 parameters).
    Rigid,
    /// All 12 parameters.
    Affine,
}

/// What happened at one level of one stage.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LevelReport {
    /// Stage.
    pub stage: Stage,
    /// Target spacing of the level (mm).
    pub spacing_mm: f64,
    /// Shape of the subject image at this level (voxels).
    pub fixed_shape: [usize; 3],
    /// Samples drawn.
    pub samples: usize,
    /// Samples inside the atlas image at the end.
    pub valid_samples: usize,
    /// Optimiser steps taken.
    pub iterations: usize,
    /// Metric evaluations (steps plus shortened trial steps).
    pub evaluations: usize,
    /// Why the level ended.
    pub stop: StopReason,
    /// Metric at the start of the level.
    pub initial_metric: f64,
    /// Metric at the end (best point).
    pub final_metric: f64,
    /// Wall time of the level (s).
    pub seconds: f64,
}

/// Wall times of the affine stage (s).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct AffineTimings {
    /// Intensity normalisation and initialisation.
    pub prepare_s: f64,
    /// Building both pyramids.
    pub pyramid_s: f64,
    /// All rigid levels.
    pub rigid_s: f64,
    /// All affine levels.
    pub affine_s: f64,
    /// Everything.
    pub total_s: f64,
}

/// Result of [`register_affine`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AffineResult {
    /// Subject (LPS mm) → atlas (LPS mm).
    pub transform: AffineTransform,
    /// Transform centre used by `parameters` (LPS mm).
    pub center_mm: [f64; 3],
    /// The 12 parameters of `transform` about `center_mm` (see [`AffineTransform::from_parameters`]).
    pub parameters: [f64; N_PARAMS],
    /// The transform the optimisation started from.
    pub initial_transform: AffineTransform,
    /// Metric used.
    pub metric: AffineMetric,
    /// Metric value at the end of the last level (NCC, or MI in nats; higher is better).
    pub final_metric: f64,
    /// One report per level, in the order run.
    pub levels: Vec<LevelReport>,
    /// Wall times.
    pub timings: AffineTimings,
}

/// Register `moving` (atlas) to `fixed` (subject) with a rigid then affine map; see the module docs.
///
/// `progress(step, fraction)` is called at the start of each phase and after every optimiser step,
/// with `fraction` in [0, 1] over the whole run; `cancel` is checked before every metric evaluation
/// and makes the call return [`AffineError::Cancelled`]. The result is deterministic for a given
/// `params.seed`, independent of the number of threads.
pub fn register_affine(
    fixed: &Volume,
    moving: &Volume,
    params: &AffineParams,
    progress: &dyn Fn(&str, f64),
    cancel: &AtomicBool,
) -> Result<AffineResult, AffineError> {
    let start = Instant::now();
    params.validate()?;
    check_cancel(cancel)?;
    progress("affine: normalise", 0.0);
    let (fixed_n, moving_n) = match &params.normalize {
        Some(np) => {
            let (f, m) = rayon::join(
                || normalize_percentiles(fixed, None, np),
                || normalize_percentiles(moving, None, np),
            );
            (f?.0, m?.0)
        }
        None => (fixed.clone(), moving.clone()),
    };
    let (center, t0) = initialise(params.initialization, &fixed_n, &moving_n);
    let mut p = identity_parameters();
    p[..3].copy_from_slice(&t0);
    let initial_transform = AffineTransform::from_parameters(&p, center);
    let prepare_s = start.elapsed().as_secs_f64();

    check_cancel(cancel)?;
    progress("affine: pyramids", 0.0);
    let t = Instant::now();
    let mut spacings: Vec<f64> = Vec::new();
    for l in params.rigid_levels.iter().chain(&params.affine_levels) {
        if !spacings.contains(&l.spacing_mm) {
            spacings.push(l.spacing_mm);
        }
    }
    let (fixed_pyr, moving_pyr) =
        rayon::join(|| Pyramid::build(&fixed_n, &spacings), || Pyramid::build(&moving_n, &spacings));
    let (fixed_pyr, moving_pyr) = (fixed_pyr?, moving_pyr?);
    drop((fixed_n, moving_n));
    let pyramid_s = t.elapsed().as_secs_f64();

    let kind = match params.metric {
        AffineMetric::Ncc => MetricKind::Ncc,
        AffineMetric::MutualInformation { bins } => MetricKind::MutualInformation { bins },
    };
    let total_levels = (params.rigid_levels.len() + params.affine_levels.len()) as f64;
    let mut levels = Vec::new();
    let mut stage_s = [0.0; 2];
    let mut final_metric = f64::NAN;
    let mut counter = 0usize;
    for (s, (stage, stage_levels, active)) in
        [(Stage::Rigid, &params.rigid_levels, N_RIGID), (Stage::Affine, &params.affine_levels, N_PARAMS)]
            .into_iter()
            .enumerate()
    {
        let t = Instant::now();
        for lp in stage_levels {
            let idx = spacings.iter().position(|&x| x == lp.spacing_mm).unwrap_or(0);
            let (fl, ml) = (&fixed_pyr.levels[idx].volume, &moving_pyr.levels[idx].volume);
            let ctx = LevelContext {
                stage,
                level: lp,
                active,
                center,
                kind,
                seed: params.seed ^ (counter as u64).wrapping_mul(0x9e37_79b9_7f4a_7c15),
                samples: params.samples,
                backtrack: params.backtrack,
                gradient_tolerance: params.gradient_tolerance,
                min_overlap_fraction: params.min_overlap_fraction,
            };
            let name = format!(
                "affine: {} {} mm",
                if stage == Stage::Rigid { "rigid" } else { "affine" },
                lp.spacing_mm
            );
            let done = counter as f64;
            let report_progress = |it: usize| {
                progress(&name, ((done + it as f64 / lp.max_iterations as f64) / total_levels).min(1.0))
            };
            report_progress(0);
            let report = run_level(&ctx, fl, ml, &mut p, cancel, &report_progress)?;
            final_metric = report.final_metric;
            levels.push(report);
            counter += 1;
        }
        stage_s[s] = t.elapsed().as_secs_f64();
    }
    progress("affine: done", 1.0);
    Ok(AffineResult {
        transform: AffineTransform::from_parameters(&p, center),
        center_mm: center,
        parameters: p,
        initial_transform,
        metric: params.metric,
        final_metric,
        levels,
        timings: AffineTimings {
            prepare_s,
            pyramid_s,
            rigid_s: stage_s[0],
            affine_s: stage_s[1],
            total_s: start.elapsed().as_secs_f64(),
        },
    })
}

fn check_cancel(cancel: &AtomicBool) -> Result<(), AffineError> {
    if cancel.load(std::sync::atomic::Ordering::Relaxed) {
        Err(AffineError::Cancelled)
    } else {
        Ok(())
    }
}

/// Transform centre (LPS mm) and starting translation (mm).
fn initialise(init: Initialization, fixed: &Volume, moving: &Volume) -> ([f64; 3], [f64; 3]) {
    let (cf, cm) = match init {
        Initialization::Identity => {
            let c = fixed.geometry.center();
            (c, c)
        }
        Initialization::GeometricCenters => (fixed.geometry.center(), moving.geometry.center()),
        Initialization::CentersOfMass => (
            sampling::center_of_mass(fixed).unwrap_or_else(|| fixed.geometry.center()),
            sampling::center_of_mass(moving).unwrap_or_else(|| moving.geometry.center()),
        ),
    };
    (cf, [cm[0] - cf[0], cm[1] - cf[1], cm[2] - cf[2]])
}

struct LevelContext<'a> {
    stage: Stage,
    level: &'a LevelParams,
    active: usize,
    center: [f64; 3],
    kind: MetricKind,
    seed: u64,
    samples: usize,
    backtrack: f64,
    gradient_tolerance: f64,
    min_overlap_fraction: f64,
}

/// Optimise the first `ctx.active` parameters of `p` at one level.
fn run_level(
    ctx: &LevelContext<'_>,
    fixed: &Volume,
    moving: &Volume,
    p: &mut [f64; N_PARAMS],
    cancel: &AtomicBool,
    progress: &dyn Fn(usize),
) -> Result<LevelReport, AffineError> {
    let t = Instant::now();
    let samples = sampling::stratified_samples(fixed, ctx.samples, ctx.seed, ctx.center);
    let n = samples.rel.len();
    let needed = ((ctx.min_overlap_fraction * n as f64).ceil() as usize).max(16);
    let no_overlap =
        || AffineError::NoOverlap { stage: ctx.stage, spacing_mm: ctx.level.spacing_mm, samples: n, needed };
    if n < needed {
        return Err(no_overlap());
    }
    let mut ev = Evaluator::new(
        &samples,
        moving,
        ctx.kind,
        sampling::value_range(fixed),
        sampling::value_range(moving),
    );
    // Scale of parameter j: RMS displacement (mm) of the samples per unit, √tr(D_j C D_jᵀ).
    let second = samples.second_moment();
    let jac = linear_jacobian(p);
    let scales: Vec<f64> = (0..ctx.active)
        .map(|j| {
            if j < 3 {
                1.0
            } else {
                let s = (jac[j] * second * jac[j].transpose()).trace().max(0.0).sqrt();
                if s > 1e-9 {
                    s
                } else {
                    1.0
                }
            }
        })
        .collect();
    let base = *p;
    let c = Vector3::from(ctx.center);
    let mut valid_at_best = 0usize;
    let mut last_valid = 0usize;
    let mut f = |x: &[f64]| -> Result<Option<(f64, Vec<f64>)>, AffineError> {
        let mut full = base;
        full[..x.len()].copy_from_slice(x);
        let a = linear_from_parameters(&full);
        let o = c + Vector3::new(full[0], full[1], full[2]);
        let e = ev.evaluate(&a, &o);
        last_valid = e.valid;
        if e.valid < needed {
            return Ok(None);
        }
        let jac = linear_jacobian(&full);
        let grad = (0..x.len()).map(|j| if j < 3 { e.d_o[j] } else { frobenius(&e.d_a, &jac[j]) }).collect();
        Ok(Some((e.value, grad)))
    };
    let settings = optimizer::Settings {
        initial_step: ctx.level.initial_step_mm,
        min_step: ctx.level.min_step_mm,
        backtrack: ctx.backtrack,
        max_iterations: ctx.level.max_iterations,
        gradient_tolerance: ctx.gradient_tolerance,
    };
    let outcome =
        optimizer::maximize(&p[..ctx.active], &scales, &settings, cancel, &mut f, |it, _| progress(it))?;
    let Some(outcome) = outcome else {
        return Err(no_overlap());
    };
    p[..ctx.active].copy_from_slice(&outcome.x);
    // Samples inside at the returned point (re-evaluated so the report matches the parameters).
    if f(&outcome.x)?.is_some() {
        valid_at_best = last_valid;
    }
    Ok(LevelReport {
        stage: ctx.stage,
        spacing_mm: ctx.level.spacing_mm,
        fixed_shape: fixed.geometry.shape,
        samples: n,
        valid_samples: valid_at_best,
        iterations: outcome.iterations,
        evaluations: outcome.evaluations,
        stop: outcome.stop,
        initial_metric: outcome.initial_value,
        final_metric: outcome.value,
        seconds: t.elapsed().as_secs_f64(),
    })
}

fn frobenius(a: &Matrix3<f64>, b: &Matrix3<f64>) -> f64 {
    a.component_mul(b).sum()
}
