//! Parameters of the global (rigid, then affine) registration stage.

use serde::{Deserialize, Serialize};

use super::AffineError;
use crate::volume::normalize::NormalizeParams;

/// The similarity maximised. Both are computed on the sampled subject voxels that map inside the
/// atlas image.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", tag = "kind", deny_unknown_fields)]
pub enum AffineMetric {
    /// Normalised cross-correlation (Pearson correlation of intensities): same modality, intensities
    /// related by an increasing affine map. Value in [−1, 1].
    Ncc,
    /// Mattes mutual information (Mattes et al., IEEE TMI 2003): joint histogram with a box kernel on
    /// the subject axis and a cubic B-spline Parzen window on the atlas axis, which makes it
    /// differentiable. For any intensity relation, e.g. MR ↔ CT or MR from different scanners.
    /// Value in nats (≥ 0).
    MutualInformation {
        /// Histogram bins per image (8–256; default 32). The atlas axis keeps 2 padding bins at each
        /// end for the B-spline support, as ITK does.
        bins: usize,
    },
}

/// How the transform centre and the starting translation are chosen.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Initialization {
    /// Centre at the subject grid centre; start from the identity map.
    Identity,
    /// Centre at the subject grid centre; start with the translation mapping it onto the atlas
    /// grid centre (ITK's `CenteredTransformInitializer` in geometry mode).
    GeometricCenters,
    /// Centre at the subject's intensity centre of mass; start with the translation mapping it onto
    /// the atlas' centre of mass (computed on the normalised images, weights `value − min`). Robust
    /// to different fields of view. Falls back to the grid centre for an all-zero image.
    CentersOfMass,
}

/// One resolution level of a stage.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LevelParams {
    /// Target voxel spacing of the image pyramid at this level (mm, isotropic target; axes already
    /// coarser are kept, see [`crate::volume::pyramid`]).
    pub spacing_mm: f64,
    /// Maximum number of optimiser steps at this level.
    pub max_iterations: usize,
    /// First step length, and the longest step allowed (mm of RMS point motion over the samples;
    /// see [`AffineParams`]).
    pub initial_step_mm: f64,
    /// The level ends when a step shorter than this is taken or would be needed (mm).
    pub min_step_mm: f64,
}

impl LevelParams {
    /// A level at `spacing_mm` with steps proportional to it: first (and longest) step half a voxel
    /// of the level, minimum step 1/200 of a voxel, at most 200 steps.
    pub fn at(spacing_mm: f64) -> Self {
        Self {
            spacing_mm,
            max_iterations: 200,
            initial_step_mm: 0.5 * spacing_mm,
            min_step_mm: 0.005 * spacing_mm,
        }
    }
}

/// Parameters of [`super::register_affine`].
///
/// The optimiser is quasi-Newton (BFGS) gradient ascent with a step-length cap and backtracking on
/// scaled parameters (see `optimizer.rs` for why not regular-step descent). The 12 parameters are those
/// of [`super::AffineTransform::from_parameters`]: translation (mm), rotation angles (rad), scales
/// and shears (unitless). Each is divided by its *scale*, the RMS displacement (mm) of the sample
/// points per unit of the parameter (1 for a translation, the RMS distance from the rotation axis for
/// an angle, the RMS distance along the axis for a scale…), recomputed at the start of every level.
/// A step length is therefore a length in mm of RMS point motion, whatever the parameter.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct AffineParams {
    /// The similarity maximised. Default: Mattes mutual information with 32 bins (works for any
    /// modality pair; NCC is a little sharper for images of one modality).
    pub metric: AffineMetric,
    /// Transform centre and starting translation. Default: centres of mass.
    pub initialization: Initialization,
    /// Intensity normalisation of both images before anything else (default p1 → 0, p99 → 1,
    /// clamped), so MI bins and optimiser steps do not depend on the scanner's scale. `None` uses the
    /// raw intensities.
    pub normalize: Option<NormalizeParams>,
    /// Levels of the rigid stage (6 parameters: translation and rotation), coarse to fine. Empty
    /// skips the stage. Default 8, 4, 2 mm.
    pub rigid_levels: Vec<LevelParams>,
    /// Levels of the affine stage (all 12 parameters), started from the rigid result. Empty skips the
    /// stage (the result is then rigid). Default 8, 4, 2 mm.
    pub affine_levels: Vec<LevelParams>,
    /// Subject voxels sampled per level (a fixed, seeded, stratified random subset; all voxels when
    /// the level has fewer). Default 30 000.
    pub samples: usize,
    /// Seed of the sample selection. The same seed gives bit-identical results on any number of
    /// threads.
    pub seed: u64,
    /// Factor by which a trial step that does not raise the metric enough is shortened before it is
    /// tried again (0 < b < 1; default 0.5).
    pub backtrack: f64,
    /// A level ends when the scaled gradient norm (metric units per mm) falls below this. Default
    /// 1e-10.
    pub gradient_tolerance: f64,
    /// Smallest share of the samples that must map inside the atlas image (default 0.1); a trial
    /// step that goes below is shortened, a level that starts below is an error.
    pub min_overlap_fraction: f64,
}

impl Default for AffineParams {
    fn default() -> Self {
        let levels = vec![LevelParams::at(8.0), LevelParams::at(4.0), LevelParams::at(2.0)];
        Self {
            metric: AffineMetric::MutualInformation { bins: 32 },
            initialization: Initialization::CentersOfMass,
            normalize: Some(NormalizeParams::default()),
            rigid_levels: levels.clone(),
            affine_levels: levels,
            samples: 30_000,
            seed: 0x005e_eda7_71a5,
            backtrack: 0.5,
            gradient_tolerance: 1e-10,
            min_overlap_fraction: 0.1,
        }
    }
}

fn bad(field: &'static str, reason: String) -> AffineError {
    AffineError::InvalidParameter { field, reason }
}

impl AffineParams {
    /// Check every field; the error names the field and what is wrong.
    pub fn validate(&self) -> Result<(), AffineError> {
        if let AffineMetric::MutualInformation { bins } = self.metric {
            if !(8..=256).contains(&bins) {
                return Err(bad("metric.bins", format!("must be in 8..=256, got {bins}")));
            }
        }
        if self.rigid_levels.is_empty() && self.affine_levels.is_empty() {
            return Err(bad("rigid_levels", "the rigid and affine stages cannot both be empty".into()));
        }
        for (field, levels) in [("rigid_levels", &self.rigid_levels), ("affine_levels", &self.affine_levels)]
        {
            for (i, l) in levels.iter().enumerate() {
                let ok = |v: f64| v.is_finite() && v > 0.0;
                if !ok(l.spacing_mm) || !ok(l.initial_step_mm) || !ok(l.min_step_mm) {
                    return Err(bad(
                        field,
                        format!("level {i}: spacing and steps must be finite and > 0 mm, got {l:?}"),
                    ));
                }
                if l.max_iterations == 0 || l.max_iterations > 100_000 {
                    return Err(bad(field, format!("level {i}: max_iterations must be in 1..=100000")));
                }
            }
        }
        if !(16..=10_000_000).contains(&self.samples) {
            return Err(bad("samples", format!("must be in 16..=10000000, got {}", self.samples)));
        }
        if !(self.backtrack > 0.0 && self.backtrack < 1.0) {
            return Err(bad("backtrack", format!("must be in (0, 1), got {}", self.backtrack)));
        }
        if !(self.gradient_tolerance >= 0.0 && self.gradient_tolerance.is_finite()) {
            return Err(bad(
                "gradient_tolerance",
                format!("must be finite and >= 0, got {}", self.gradient_tolerance),
            ));
        }
        if !(self.min_overlap_fraction > 0.0 && self.min_overlap_fraction <= 1.0) {
            return Err(bad(
                "min_overlap_fraction",
                format!("must be in (0, 1], got {}", self.min_overlap_fraction),
            ));
        }
        Ok(())
    }
}
