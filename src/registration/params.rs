//! Registration parameters: one struct per stage with the paper's defaults, and the presets.
//!
//! Every field is named after the paper's symbol where it has one and documented with its unit.
//! The whole set serialises as JSON; a job records the parameters it ran with.

use serde::{Deserialize, Serialize};

use super::affine::AffineParams;
use super::mrf::SolverKind;
use super::outliers::OutlierParams;
use super::refine::RefineParams;
use super::unary::Similarity;
use crate::volume::normalize::NormalizeParams;

/// One non-rigid stage: a multi-level cubic B-spline FFD, each cycle an MRF labelling.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct FfdStageParams {
    /// Matching criterion S of the unary potentials (Eq. 9).
    pub similarity: Similarity,
    /// λ, the weight of the pairwise regulariser (Eq. 7): energy per mm of displacement difference,
    /// where the unary energy is the similarity of intensities normalised to [0, 1] (p1 → 0, p99 → 1)
    /// averaged over each control point's support. Typical values are 1e-4 … 1e-2.
    pub lambda: f64,
    /// λ at level `l` is `lambda · lambda_level_factor^l`. 1 keeps λ in energy per mm at every level;
    /// 2 keeps it per unit strain (`|Δd| / δ`: the same smooth field costs the same at every level).
    pub lambda_level_factor: f64,
    /// δ0, the control point spacing of the first level (mm). Halved at every further level.
    pub initial_spacing_mm: f64,
    /// Number of grid levels (δ0, δ0/2, …).
    pub levels: usize,
    /// O, optimisation cycles (elementary transforms) per level.
    pub cycles: usize,
    /// α, the factor by which the maximum displacement shrinks from one cycle to the next.
    pub alpha: f64,
    /// n, displacement steps per axis direction: 6n + 1 labels.
    pub steps: usize,
    /// Maximum control displacement of a cycle as a fraction of δ (0.4 keeps each elementary
    /// transform a diffeomorphism; must be < 0.4).
    pub max_displacement_fraction: f64,
    /// Working-grid spacing of a level as a fraction of δ (mm); never finer than the subject's voxels.
    pub image_spacing_fraction: f64,
    /// Upper bound of a level's working-grid spacing (mm), whatever δ.
    pub max_image_spacing_mm: f64,
    /// Continuous refinement after each level's cycles (see [`super::refine`]).
    pub refine: RefineParams,
    /// Subject tissue with no counterpart in the atlas, left out of the data term (see
    /// [`super::outliers`]).
    pub outliers: OutlierParams,
}

impl Default for FfdStageParams {
    fn default() -> Self {
        Self {
            similarity: Similarity::Ncc,
            lambda: 3e-3,
            lambda_level_factor: 2.0,
            initial_spacing_mm: 20.0,
            levels: 3,
            cycles: 5,
            alpha: 0.67,
            steps: 5,
            max_displacement_fraction: 0.4,
            image_spacing_fraction: 0.25,
            max_image_spacing_mm: 4.0,
            refine: RefineParams::default(),
            outliers: OutlierParams::default(),
        }
    }
}

impl FfdStageParams {
    /// Control spacing δ (mm) of a level.
    pub fn spacing_at(&self, level: usize) -> f64 {
        self.initial_spacing_mm / 2f64.powi(level as i32)
    }

    /// λ of a level.
    pub fn lambda_at(&self, level: usize) -> f64 {
        self.lambda * self.lambda_level_factor.powi(level as i32)
    }

    /// Maximum control displacement (mm) of cycle `c` of a level with spacing δ: `f · δ · α^c`.
    pub fn max_displacement(&self, delta: f64, cycle: usize) -> f64 {
        self.max_displacement_fraction * delta * self.alpha.powi(cycle as i32)
    }
}

/// The non-rigid stages' intensity normalisation (MR has no unit): the robust percentiles p1 → 0 and
/// p99 → 1 by one linear map, not clamped (λ is calibrated on this scale); the one definition of
/// percentile normalisation is [`crate::volume::normalize`].
pub fn ffd_normalization() -> NormalizeParams {
    NormalizeParams { clamp: false, ..NormalizeParams::default() }
}

/// Everything a registration runs with.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RegistrationParams {
    /// Intensity normalisation of both images before the non-rigid stages.
    pub normalization: NormalizeParams,
    /// The rigid-then-affine stage; `null` skips it (identity affine).
    pub affine: Option<AffineParams>,
    /// Non-rigid stages, run in order (the lung protocol has two).
    pub stages: Vec<FfdStageParams>,
    /// MRF solver (and its settings).
    pub solver: SolverKind,
    /// Margin (mm) of the region of interest around the atlas mesh: when the atlas' region (its
    /// mesh's bounding box) is known, the non-rigid stages run on the part of the subject that the
    /// region, widened by this margin, covers after the affine stage. `null`: the whole subject.
    /// The transform is still defined everywhere (beyond the region each control grid's border
    /// control points are replicated, [`super::ffd::Beyond::Extend`]); only the mesh's neighbourhood
    /// drives it.
    pub roi_margin_mm: Option<f64>,
}

impl Default for RegistrationParams {
    fn default() -> Self {
        Self::tongue()
    }
}

/// The tongue preset's region-of-interest margin (mm): one first-level control spacing (δ0 = 20 mm)
/// around the mesh, so the coarsest grid sees the tongue's surroundings.
pub const DEFAULT_ROI_MARGIN_MM: f64 = 20.0;

/// The lung preset's first control spacing (mm): a lung is ~3× a tongue's size.
pub const LUNG_INITIAL_SPACING_MM: f64 = 60.0;
/// The lung preset's levels: down to δ = 7.5 mm.
pub const LUNG_LEVELS: usize = 4;
/// The lung preset's λ (per unit strain): half the tongue's. The two CTs are of one subject on one
/// scanner, so the data term is trusted more than across scanners, and the finest level follows
/// the lung's border (Dice 0.980 → 0.984).
pub const LUNG_LAMBDA: f64 = 1.5e-3;

/// A named parameter set.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum Preset {
    /// Tongue MR (paper): δ0 = 20 mm, 3 levels, O = 5, α = 0.67, n = 5; NCC (robust to another
    /// scanner's scale and bias), λ = 3e-3 per unit strain (doubled per level in mm), the non-rigid
    /// stages on the mesh's neighbourhood (20 mm margin).
    Tongue,
    /// Thoracic CT: the tongue's similarity with half its λ on a pyramid from δ0 = 60 mm over 4
    /// levels, on the whole image (see [`RegistrationParams::lung`]).
    Lung,
}

impl RegistrationParams {
    /// The tongue preset.
    pub fn tongue() -> Self {
        Self {
            normalization: ffd_normalization(),
            affine: Some(AffineParams::default()),
            stages: vec![FfdStageParams::default()],
            solver: SolverKind::default(),
            roi_margin_mm: Some(DEFAULT_ROI_MARGIN_MM),
        }
    }

    /// The lung preset: the tongue's method (NCC, λ per unit strain) on a coarser, deeper pyramid
    /// for a larger organ: δ0 = [`LUNG_INITIAL_SPACING_MM`] over [`LUNG_LEVELS`] levels (60, 30, 15,
    /// 7.5 mm), λ = [`LUNG_LAMBDA`], on the whole image. On the lung CT pair (10 landmark pairs) it
    /// reaches 2.02 mm mean landmark error and lung Dice 0.984, where the paper's two-stage protocol
    /// (SAD + λ 5e-4 from 60 mm, then SSD + λ 2e-4 from 25 mm, two levels each) reached 3.20 mm,
    /// three NCC levels from 40 mm 2.28 mm, and this pyramid with the tongue's λ 2.06 mm but Dice
    /// 0.980 (`benches/validation/RESULTS.md`). One pair only: no second lung case to tune on.
    pub fn lung() -> Self {
        Self {
            normalization: ffd_normalization(),
            affine: Some(AffineParams::default()),
            stages: vec![FfdStageParams {
                initial_spacing_mm: LUNG_INITIAL_SPACING_MM,
                levels: LUNG_LEVELS,
                lambda: LUNG_LAMBDA,
                ..FfdStageParams::default()
            }],
            solver: SolverKind::default(),
            roi_margin_mm: None,
        }
    }

    /// Parameters of a preset.
    pub fn preset(p: Preset) -> Self {
        match p {
            Preset::Tongue => Self::tongue(),
            Preset::Lung => Self::lung(),
        }
    }

    /// Check every field; the message names the field.
    pub fn validate(&self) -> Result<(), String> {
        if let Some(a) = &self.affine {
            a.validate().map_err(|e| format!("affine: {e}"))?;
        }
        let n = &self.normalization;
        let ordered = (0.0..100.0).contains(&n.low_percentile)
            && n.low_percentile < n.high_percentile
            && n.high_percentile <= 100.0;
        if !ordered {
            return Err(
                "normalization percentiles must satisfy 0 <= low_percentile < high_percentile <= 100".into(),
            );
        }
        if let Some(m) = self.roi_margin_mm {
            if !(m.is_finite() && (0.0..=500.0).contains(&m)) {
                return Err("roi_margin_mm must be within 0..=500 mm (or null)".into());
            }
        }
        for (i, s) in self.stages.iter().enumerate() {
            let bad = |f: &str, why: &str| Err(format!("stages[{i}].{f} {why}"));
            if !(s.lambda.is_finite() && s.lambda >= 0.0) {
                return bad("lambda", "must be finite and >= 0");
            }
            if !(s.lambda_level_factor.is_finite() && (0.25..=8.0).contains(&s.lambda_level_factor)) {
                return bad("lambda_level_factor", "must be within 0.25..=8");
            }
            if !(s.initial_spacing_mm.is_finite()
                && s.initial_spacing_mm >= 1.0
                && s.initial_spacing_mm <= 500.0)
            {
                return bad("initial_spacing_mm", "must be within 1..500 mm");
            }
            if s.levels == 0 || s.levels > 8 {
                return bad("levels", "must be within 1..8");
            }
            if s.cycles == 0 || s.cycles > 50 {
                return bad("cycles", "must be within 1..50");
            }
            if !(s.alpha > 0.0 && s.alpha <= 1.0) {
                return bad("alpha", "must be within (0, 1]");
            }
            if s.steps == 0 || s.steps > 20 {
                return bad("steps", "must be within 1..20");
            }
            if !(s.max_displacement_fraction > 0.0 && s.max_displacement_fraction < 0.4 + 1e-12) {
                return bad(
                    "max_displacement_fraction",
                    "must be within (0, 0.4] (0.4 keeps each cycle diffeomorphic)",
                );
            }
            if !(s.max_image_spacing_mm.is_finite() && s.max_image_spacing_mm > 0.0) {
                return bad("max_image_spacing_mm", "must be > 0");
            }
            if !(s.image_spacing_fraction > 0.0 && s.image_spacing_fraction <= 1.0) {
                return bad("image_spacing_fraction", "must be within (0, 1]");
            }
            s.refine.validate().map_err(|e| format!("stages[{i}].{e}"))?;
            s.outliers.validate().map_err(|e| format!("stages[{i}].{e}"))?;
        }
        Ok(())
    }
}

/// Merge a partial JSON object into parameters; unknown fields are errors.
pub fn apply_override(
    base: &RegistrationParams,
    patch: &serde_json::Value,
) -> Result<RegistrationParams, String> {
    if !patch.is_object() {
        return Err("parameters must be a JSON object".into());
    }
    let mut v = serde_json::to_value(base).map_err(|e| e.to_string())?;
    merge(&mut v, patch);
    serde_json::from_value(v).map_err(|e| e.to_string())
}

fn merge(dst: &mut serde_json::Value, patch: &serde_json::Value) {
    use serde_json::Value;
    match (dst, patch) {
        (Value::Object(d), Value::Object(p)) => {
            for (k, pv) in p {
                match d.get_mut(k) {
                    Some(dv) if dv.is_object() || dv.is_array() => merge(dv, pv),
                    _ => {
                        d.insert(k.clone(), pv.clone());
                    }
                }
            }
        }
        (Value::Array(d), Value::Array(p)) => {
            for (i, pv) in p.iter().enumerate() {
                match d.get_mut(i) {
                    Some(dv) if dv.is_object() => merge(dv, pv),
                    Some(dv) => *dv = pv.clone(),
                    None => d.push(pv.clone()),
                }
            }
            d.truncate(p.len());
        }
        (d, p) => *d = p.clone(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn paper_defaults_and_json_round_trip() {
        let p = RegistrationParams::tongue();
        let s = &p.stages[0];
        assert_eq!(
            (s.initial_spacing_mm, s.cycles, s.alpha, s.steps, s.max_displacement_fraction),
            (20.0, 5, 0.67, 5, 0.4)
        );
        assert!((s.max_displacement(20.0, 2) - 0.4 * 20.0 * 0.67 * 0.67).abs() < 1e-12);
        assert_eq!(s.spacing_at(2), 5.0);
        let json = serde_json::to_string(&p).unwrap();
        let back: RegistrationParams = serde_json::from_str(&json).unwrap();
        assert_eq!(back, p);
        assert!(p.validate().is_ok());
        let lung = RegistrationParams::lung();
        assert_eq!(lung.stages.len(), 1);
        assert_eq!((lung.stages[0].initial_spacing_mm, lung.stages[0].levels), (60.0, 4));
        assert_eq!(lung.stages[0].spacing_at(3), 7.5);
        assert_eq!(lung.stages[0].similarity, Similarity::Ncc);
        assert!(lung.validate().is_ok());
    }

    #[test]
    fn validation_names_the_field() {
        let mut p = RegistrationParams::tongue();
        p.stages[0].max_displacement_fraction = 0.6;
        assert!(p.validate().unwrap_err().contains("max_displacement_fraction"));
        let err = serde_json::from_str::<RegistrationParams>(r#"{"stages":[{"lamda":1}]}"#).unwrap_err();
        assert!(err.to_string().contains("lamda"));
    }
}
