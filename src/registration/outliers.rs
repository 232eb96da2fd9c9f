//! Subject tissue with no counterpart in the atlas (a lesion, a resection, a tumour): found after a
//! level from the joint intensity statistics of the aligned images, and left out of the next levels'
//! data term, so the labelling does not pull atlas tissue into it.
//!
//! After a level, most subject voxels meet atlas intensities they usually meet: for each warped-atlas
//! intensity `j`, the subject intensities `i` are spread around a mode (another scanner's response,
//! bias, noise, partial volume). A voxel whose pair is rare, `p(i | j) < ρ · max_i' p(i' | j)`, is a
//! candidate. Candidates also line the borders the registration has not matched yet — thin bands
//! that are exactly what the next level is to fix — so only blobs at least `t` mm thick are kept: the
//! candidate set is opened (eroded, then dilated) by a box of half-width `t / 2`, then widened by a
//! rim of [`RIM_MM`] to cover the blob's partial-volume edge. Those voxels get weight 0 in the NCC
//! unary ([`super::unary`]); a control point whose support is mostly outliers keeps only its
//! regulariser.
//!
//! Measured on the validation set (`benches/validation/RESULTS.md`; labelling alone, no line sweeps):
//! on the three lesion cases 0.09–0.22 % of the working voxels are outliers and the node RMS goes
//! 1.462 → 0.963 mm (sagittal, max 7.06 → 2.74 mm), 0.879 → 0.833 and 1.544 → 1.655 (axial, max 5.92
//! → 4.44; 0.956 with one line sweep); on the five cases without a lesion no voxel is an outlier and
//! nothing changes. The histogram spans each image's whole range: with the MI unary's [0, 1] a lesion
//! brighter than the 99th percentile shared the end bin with every bright voxel and was not found.

use serde::{Deserialize, Serialize};

use super::box_filter::{box_count, box_sum};
use super::histogram::{IntensityRange, JointHistogram};
use crate::volume::Geometry;

/// Width (mm) added around every kept blob: the partial-volume rim of the region.
pub const RIM_MM: f64 = 1.5;

/// Settings of the outlier weighting of a non-rigid stage.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct OutlierParams {
    /// Whether outliers are looked for at all.
    pub enabled: bool,
    /// First level (0-based) whose data term leaves outliers out; they are found from the alignment
    /// that the levels before it reached, at the start of each level from this one on.
    pub from_level: usize,
    /// ρ: a voxel is a candidate when its subject intensity is less than ρ times as likely, given
    /// the warped atlas' intensity there, as the most likely subject intensity.
    pub relative_likelihood: f64,
    /// t: the thinnest region (mm) of candidates that counts as an outlier.
    pub min_thickness_mm: f64,
}

impl Default for OutlierParams {
    fn default() -> Self {
        Self { enabled: true, from_level: 1, relative_likelihood: 0.05, min_thickness_mm: 6.0 }
    }
}

impl OutlierParams {
    /// Check every field; the message names the field.
    pub fn validate(&self) -> Result<(), String> {
        if !(self.relative_likelihood > 0.0 && self.relative_likelihood < 1.0) {
            return Err("outliers.relative_likelihood must be within (0, 1)".into());
        }
        if !(self.min_thickness_mm.is_finite() && (0.0..=100.0).contains(&self.min_thickness_mm)) {
            return Err("outliers.min_thickness_mm must be within 0..=100 mm".into());
        }
        Ok(())
    }

    /// Whether a level leaves outliers out.
    pub fn applies_at(&self, level: usize) -> bool {
        self.enabled && level >= self.from_level
    }
}

/// The weights of one level's working grid.
#[derive(Debug, Clone)]
pub struct OutlierWeights {
    /// 0 for an outlier voxel, 1 otherwise (i-fastest, the working grid's order).
    pub weights: Vec<f32>,
    /// Fraction of the working grid's voxels that are outliers.
    pub fraction: f64,
}

/// Find the outliers of a working grid `g` from the fixed image and the warped atlas on it.
pub fn find(g: &Geometry, fixed: &[f32], warped: &[f32], p: &OutlierParams) -> OutlierWeights {
    let ranges = [IntensityRange::of(fixed), IntensityRange::of(warped)];
    let histogram = JointHistogram::estimate(fixed, warped, ranges);
    let relative = histogram.relative_conditional();
    let candidate: Vec<f64> = fixed
        .iter()
        .zip(warped)
        .map(|(&a, &b)| indicator(relative[histogram.pair(a, b)] < p.relative_likelihood))
        .collect();
    let half = [0, 1, 2].map(|a| (0.5 * p.min_thickness_mm / g.spacing[a]).floor() as usize);
    let rim = [0, 1, 2].map(|a| (RIM_MM / g.spacing[a]).round() as usize);
    // Opening: the union of the boxes that hold only candidates (erode, then dilate by the same box).
    let opened = dilate(&erode(&candidate, g.shape, half), g.shape, half);
    let kept = dilate(&opened, g.shape, rim);
    let outliers = kept.iter().filter(|&&v| v > 0.5).count();
    OutlierWeights {
        weights: kept.iter().map(|&v| if v > 0.5 { 0.0 } else { 1.0 }).collect(),
        fraction: outliers as f64 / kept.len().max(1) as f64,
    }
}

/// The voxels within a box of half-widths `r` of a set voxel (sets are 0/1).
fn dilate(set: &[f64], shape: [usize; 3], r: [usize; 3]) -> Vec<f64> {
    box_sum(set, shape, r).iter().map(|&s| indicator(s > 0.5)).collect()
}

/// The voxels whose whole box of half-widths `r` (clamped to the grid) is in the set.
fn erode(set: &[f64], shape: [usize; 3], r: [usize; 3]) -> Vec<f64> {
    let n = box_count(shape, r);
    box_sum(set, shape, r).iter().zip(&n).map(|(&s, &n)| indicator(s > n - 0.5)).collect()
}

fn indicator(b: bool) -> f64 {
    if b {
        1.0
    } else {
        0.0
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A two-tissue image pair that agrees everywhere except a ball of radius `r` (mm) around
    /// (26, 20, 20) in the fixed image with an intensity the atlas never has, and a one-voxel band
    /// (x = 8) where the subject's border sits one voxel off the atlas'.
    fn pair(r: f64) -> (Geometry, Vec<f32>, Vec<f32>) {
        let g = Geometry::new([40, 40, 40], [1.0, 1.0, 1.0], [0.0, 0.0, 0.0]).unwrap();
        let (mut fixed, mut warped) = (Vec::new(), Vec::new());
        for k in 0..40 {
            for j in 0..40 {
                for i in 0..40 {
                    // Tissue A (atlas 0.2 → subject 0.6) left of x = 8, tissue B (0.8 → 0.3) right.
                    let d2 =
                        (i as f64 - 26.0).powi(2) + (j as f64 - 20.0).powi(2) + (k as f64 - 20.0).powi(2);
                    warped.push(if i >= 8 { 0.8 } else { 0.2 });
                    fixed.push(if d2 <= r * r {
                        0.95
                    } else if i >= 9 {
                        0.3
                    } else {
                        0.6
                    });
                }
            }
        }
        (g, fixed, warped)
    }

    fn on() -> OutlierParams {
        OutlierParams { enabled: true, ..OutlierParams::default() }
    }

    #[test]
    fn a_lesion_is_an_outlier_and_a_misplaced_border_is_not() {
        let (g, fixed, warped) = pair(6.0);
        let w = find(&g, &fixed, &warped, &on());
        let at = |i: usize, j: usize, k: usize| w.weights[i + 40 * (j + 40 * k)];
        assert_eq!(at(26, 20, 20), 0.0, "the lesion's centre");
        assert_eq!(at(26, 20, 24), 0.0, "inside the lesion, 2 voxels from its surface");
        assert_eq!(at(26, 20, 26), 0.0, "the lesion's surface voxel, in the rim");
        assert_eq!(at(26, 20, 29), 1.0, "tissue 3 voxels from the lesion");
        // Every outlier lies within the ball widened by the rim box (2 voxels per axis: 2·√3).
        for k in 0..40 {
            for j in 0..40 {
                for i in 0..40 {
                    let d =
                        ((i as f64 - 26.0).powi(2) + (j as f64 - 20.0).powi(2) + (k as f64 - 20.0).powi(2))
                            .sqrt();
                    assert!(at(i, j, k) == 1.0 || d <= 6.0 + 2.0 * 3f64.sqrt(), "({i}, {j}, {k})");
                }
            }
        }
        // The band x = 8 (atlas B, subject A: a rare pair, but one voxel thin) keeps its weight.
        for j in [2, 20, 37] {
            assert_eq!(at(8, j, 5), 1.0);
        }
        // The ball holds 925 voxels of 64,000 (1.45 %); with its rim (a box of 2 voxels) 2,057
        // (3.21 %, measured).
        assert!(w.fraction > 0.0145 && w.fraction < 0.04, "{}", w.fraction);
    }

    #[test]
    fn a_region_thinner_than_the_minimum_is_kept() {
        let (g, fixed, warped) = pair(2.0);
        let w = find(&g, &fixed, &warped, &on());
        assert!(w.weights.iter().all(|&v| v == 1.0));
        assert_eq!(w.fraction, 0.0);
    }

    #[test]
    fn parameters_out_of_range_are_named() {
        let bad = OutlierParams { relative_likelihood: 1.0, ..on() };
        assert!(bad.validate().unwrap_err().contains("relative_likelihood"));
        let bad = OutlierParams { min_thickness_mm: f64::NAN, ..on() };
        assert!(bad.validate().unwrap_err().contains("min_thickness_mm"));
        assert!(on().validate().is_ok());
        assert!(!OutlierParams { enabled: false, ..on() }.applies_at(2));
        assert!(on().applies_at(1) && !on().applies_at(0));
    }
}
