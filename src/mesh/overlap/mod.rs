//! Registration assessment (paper "Image Registration Assessment", Eqs. 13–18): Dice, overlap
//! (Jaccard), symmetric Hausdorff distance and mean absolute surface distance of two masks on one
//! grid, in mm; and [`rasterize_mesh`], which turns a (morphed) mesh into a mask on any grid so it can
//! be compared with a subject's segmentation.
//!
//! Definitions used here:
//! - A voxel is **in** a mask by a [`MaskRule`]: value > 0.5, or value rounding to a given label.
//! - Dice `D = 2|A∩B| / (|A|+|B|)` (Eq. 13), overlap `O = |A∩B| / |A∪B|` (Eq. 14), counted in voxels.
//! - The **surface** of a mask is the set of its voxels with at least one of their 6 face neighbours
//!   outside the mask; a neighbour beyond the grid border counts as outside, so a mask touching the
//!   border has surface there.
//! - `d_min(p, S)` is the Euclidean distance (mm) from the centre of surface voxel `p` to the nearest
//!   surface-voxel centre of `S`, from an exact anisotropic distance transform ([`super::edt`]).
//! - Hausdorff `H = max(h(S_A, S_B), h(S_B, S_A))`, `h(X, Y) = max_{p∈X} d_min(p, Y)` (Eqs. 15–17);
//!   mean absolute surface distance `M = (mean_{p∈S_A} d_min(p,S_B) + mean_{p∈S_B} d_min(p,S_A)) / 2`
//!   (Eq. 18).
//! - Empty masks: both empty → `D = O = 1` (identical sets); one empty → `D = O = 0`. Whenever a mask
//!   is empty it has no surface, so `H` and `M` are `None` (JSON `null`).
//!
//! The grid must be the same for both masks (shape exactly; spacing, origin and direction within
//! [`GRID_TOL_MM`]) and its axes orthogonal (an oblique but orthonormal direction is fine; a sheared
//! grid is an error because the separable distance transform assumes orthogonal axes).

mod rasterize;

pub use rasterize::rasterize_mesh;

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::edt;
use crate::volume::{Geometry, Volume};

/// Two grids are "the same" when spacing, origin (mm) and direction cosines agree within this.
pub const GRID_TOL_MM: f64 = 1e-4;

/// Which voxels of a volume belong to the mask.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum MaskRule {
    /// Voxels with a value greater than 0.5 (binary masks, warped masks).
    Threshold,
    /// Voxels whose value rounds to this label (label maps; tolerant of float round-off in files).
    Label(i64),
}

impl MaskRule {
    /// Whether a voxel value is in the mask (NaN never is).
    #[inline]
    pub fn contains(self, v: f32) -> bool {
        match self {
            MaskRule::Threshold => v > 0.5,
            MaskRule::Label(l) => {
                let v = v as f64;
                v.is_finite() && (v - l as f64).abs() < 0.5
            }
        }
    }
}

/// The registration-assessment figures of two masks A and B (paper Eqs. 13–18).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct OverlapReport {
    /// Dice coefficient `2|A∩B| / (|A|+|B|)`, in [0, 1] (Eq. 13).
    pub dice: f64,
    /// Volumetric overlap (Jaccard) `|A∩B| / |A∪B|`, in [0, 1] (Eq. 14).
    pub overlap: f64,
    /// Symmetric Hausdorff distance between the surfaces, mm (Eq. 15); `None` if a mask is empty.
    pub hausdorff_mm: Option<f64>,
    /// Mean absolute surface distance, mm (Eq. 18); `None` if a mask is empty.
    pub mean_surface_mm: Option<f64>,
    /// Volume of A, mm³ (voxel count × voxel volume).
    pub volume_a_mm3: f64,
    /// Volume of B, mm³.
    pub volume_b_mm3: f64,
}

/// Errors of the overlap metrics.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum OverlapError {
    /// The two masks are not on one grid.
    #[error("the masks are on different grids: {0}")]
    GridMismatch(String),
    /// The grid's axes are not orthogonal, so voxel-centre distances cannot be computed separably.
    #[error("the grid's direction matrix is sheared (axes not orthogonal); resample the masks first")]
    ShearedGrid,
    /// A mask buffer does not match its grid.
    #[error("mask has {got} voxels but the grid {shape:?} needs {want}")]
    SizeMismatch {
        /// Grid shape.
        shape: [usize; 3],
        /// Voxels needed.
        want: usize,
        /// Voxels given.
        got: usize,
    },
}

/// Dice, overlap, Hausdorff and mean surface distance of the masks of `a` and `b` (see the module
/// docs for the exact definitions). Both volumes must be on one grid.
pub fn overlap(a: &Volume, b: &Volume, rule: MaskRule) -> Result<OverlapReport, OverlapError> {
    same_grid(&a.geometry, &b.geometry)?;
    let ma = to_mask(a.as_slice(), rule);
    let mb = to_mask(b.as_slice(), rule);
    overlap_masks(&a.geometry, &ma, &mb)
}

/// [`overlap`] on boolean masks (one flag per voxel, i-fastest) on the grid `geometry`.
pub fn overlap_masks(geometry: &Geometry, a: &[bool], b: &[bool]) -> Result<OverlapReport, OverlapError> {
    let want = geometry.len();
    for m in [a, b] {
        if m.len() != want {
            return Err(OverlapError::SizeMismatch { shape: geometry.shape, want, got: m.len() });
        }
    }
    if !geometry.is_orthonormal() {
        return Err(OverlapError::ShearedGrid);
    }
    let (na, nb, both) = a
        .par_iter()
        .zip(b.par_iter())
        .with_min_len(1 << 16)
        .fold(
            || (0usize, 0usize, 0usize),
            |(x, y, z), (&p, &q)| (x + p as usize, y + q as usize, z + (p && q) as usize),
        )
        .reduce(|| (0, 0, 0), |u, v| (u.0 + v.0, u.1 + v.1, u.2 + v.2));
    let voxel_mm3 = geometry.linear().determinant().abs();
    let union = na + nb - both;
    let (dice, overlap) = if union == 0 {
        (1.0, 1.0)
    } else {
        (2.0 * both as f64 / (na + nb) as f64, both as f64 / union as f64)
    };
    let (hausdorff_mm, mean_surface_mm) = if na == 0 || nb == 0 {
        (None, None)
    } else {
        let (h, m) = surface_distances(geometry.shape, geometry.spacing, a, b);
        (Some(h), Some(m))
    };
    Ok(OverlapReport {
        dice,
        overlap,
        hausdorff_mm,
        mean_surface_mm,
        volume_a_mm3: na as f64 * voxel_mm3,
        volume_b_mm3: nb as f64 * voxel_mm3,
    })
}

/// Whether two grids are one grid (shape exact; spacing, origin, direction within [`GRID_TOL_MM`]).
pub fn same_grid(a: &Geometry, b: &Geometry) -> Result<(), OverlapError> {
    let close = |x: &[f64], y: &[f64]| x.iter().zip(y).all(|(p, q)| (p - q).abs() <= GRID_TOL_MM);
    let why = if a.shape != b.shape {
        format!("shape {:?} vs {:?}", a.shape, b.shape)
    } else if !close(&a.spacing, &b.spacing) {
        format!("spacing {:?} vs {:?} mm", a.spacing, b.spacing)
    } else if !close(&a.origin, &b.origin) {
        format!("origin {:?} vs {:?} mm (LPS)", a.origin, b.origin)
    } else if !close(a.direction.as_flattened(), b.direction.as_flattened()) {
        format!("direction {:?} vs {:?}", a.direction, b.direction)
    } else {
        return Ok(());
    };
    Err(OverlapError::GridMismatch(why))
}

/// The mask of a voxel buffer.
pub fn to_mask(values: &[f32], rule: MaskRule) -> Vec<bool> {
    values.par_iter().with_min_len(1 << 16).map(|&v| rule.contains(v)).collect()
}

/// Surface voxels of a mask: mask voxels with a 6-neighbour outside the mask or beyond the grid.
pub fn surface(shape: [usize; 3], mask: &[bool]) -> Vec<bool> {
    let [nx, ny, nz] = shape;
    let mut out = vec![false; mask.len()];
    if nx * ny == 0 || mask.len() != nx * ny * nz {
        return out;
    }
    let stride = nx * ny;
    out.par_chunks_mut(stride).enumerate().for_each(|(k, slab)| {
        for j in 0..ny {
            let row = stride * k + nx * j;
            if !mask[row..row + nx].contains(&true) {
                continue;
            }
            let edge = j == 0 || k == 0 || j + 1 == ny || k + 1 == nz;
            for i in 0..nx {
                let o = row + i;
                if mask[o] {
                    // Short-circuit order keeps every neighbour index inside the grid.
                    slab[nx * j + i] = edge
                        || i == 0
                        || i + 1 == nx
                        || !mask[o - 1]
                        || !mask[o + 1]
                        || !mask[o - nx]
                        || !mask[o + nx]
                        || !mask[o - stride]
                        || !mask[o + stride];
                }
            }
        }
    });
    out
}

/// Inclusive voxel bounding box `(lo, hi)` of the true flags, or `None` if there are none.
fn bounding_box(shape: [usize; 3], flags: &[bool]) -> Option<([usize; 3], [usize; 3])> {
    let [nx, ny, _] = shape;
    flags
        .par_chunks(nx * ny)
        .enumerate()
        .filter_map(|(k, slab)| {
            let mut b: Option<([usize; 3], [usize; 3])> = None;
            for (o, _) in slab.iter().enumerate().filter(|(_, &f)| f) {
                let p = [o % nx, o / nx, k];
                b = Some(match b {
                    None => (p, p),
                    Some((lo, hi)) => (min3(lo, p), max3(hi, p)),
                });
            }
            b
        })
        .reduce_with(|(l1, h1), (l2, h2)| (min3(l1, l2), max3(h1, h2)))
}

fn min3(a: [usize; 3], b: [usize; 3]) -> [usize; 3] {
    [a[0].min(b[0]), a[1].min(b[1]), a[2].min(b[2])]
}

fn max3(a: [usize; 3], b: [usize; 3]) -> [usize; 3] {
    [a[0].max(b[0]), a[1].max(b[1]), a[2].max(b[2])]
}

/// Copy the box `[lo, hi]` (inclusive) of a full-grid flag array into its own i-fastest array.
fn crop(shape: [usize; 3], flags: &[bool], lo: [usize; 3], sub: [usize; 3]) -> Vec<bool> {
    let [nx, ny, _] = shape;
    let mut out = vec![false; sub[0] * sub[1] * sub[2]];
    out.par_chunks_mut(sub[0] * sub[1]).enumerate().for_each(|(kk, slab)| {
        for jj in 0..sub[1] {
            let src = lo[0] + nx * (lo[1] + jj + ny * (lo[2] + kk));
            slab[sub[0] * jj..sub[0] * (jj + 1)].copy_from_slice(&flags[src..src + sub[0]]);
        }
    });
    out
}

/// Running max / sum / count of surface distances (mm).
#[derive(Debug, Default, Clone, Copy)]
struct DistAcc {
    max: f64,
    sum: f64,
    count: usize,
}

impl DistAcc {
    fn merge(self, o: DistAcc) -> DistAcc {
        DistAcc { max: self.max.max(o.max), sum: self.sum + o.sum, count: self.count + o.count }
    }
}

/// Hausdorff and mean absolute surface distance (mm) of two non-empty masks. The distance transforms
/// run on the bounding box of both surfaces only: every feature and every query voxel lies in it, so
/// the distances are the same as on the full grid.
fn surface_distances(shape: [usize; 3], spacing: [f64; 3], a: &[bool], b: &[bool]) -> (f64, f64) {
    let (sa, sb) = rayon::join(|| surface(shape, a), || surface(shape, b));
    let union: Vec<bool> = sa.par_iter().zip(sb.par_iter()).map(|(&p, &q)| p || q).collect();
    let Some((lo, hi)) = bounding_box(shape, &union) else {
        return (f64::NAN, f64::NAN); // unreachable: a non-empty mask on a finite grid has a surface
    };
    drop(union);
    let sub = [hi[0] - lo[0] + 1, hi[1] - lo[1] + 1, hi[2] - lo[2] + 1];
    let (ca, cb) = (crop(shape, &sa, lo, sub), crop(shape, &sb, lo, sub));
    drop((sa, sb));
    let ab = directed(sub, spacing, &cb, &ca);
    let ba = directed(sub, spacing, &ca, &cb);
    let h = ab.max.max(ba.max);
    let m = (ab.sum / ab.count.max(1) as f64 + ba.sum / ba.count.max(1) as f64) / 2.0;
    (h, m)
}

/// Distances (mm) from every `query` voxel to the nearest `feature` voxel, accumulated.
fn directed(shape: [usize; 3], spacing: [f64; 3], feature: &[bool], query: &[bool]) -> DistAcc {
    let partial = edt::partial_ij(shape, spacing, feature);
    let planes = edt::k_pass_at(&partial, shape, spacing[2], query, DistAcc::default, |acc, d2| {
        let d = d2.sqrt();
        acc.max = acc.max.max(d);
        acc.sum += d;
        acc.count += 1;
    });
    planes.into_iter().fold(DistAcc::default(), DistAcc::merge)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn label_rule_rounds_and_rejects_nan() {
        assert!(MaskRule::Label(2).contains(2.0));
        assert!(MaskRule::Label(2).contains(2.000_001));
        assert!(!MaskRule::Label(2).contains(3.0));
        assert!(!MaskRule::Label(0).contains(f32::NAN));
        assert!(MaskRule::Threshold.contains(0.51));
        assert!(!MaskRule::Threshold.contains(0.5));
        assert!(!MaskRule::Threshold.contains(f32::NAN));
    }

    #[test]
    fn surface_of_a_solid_block_is_its_shell() {
        let shape = [5, 5, 5];
        let mask: Vec<bool> = (0..125)
            .map(|o| (1..4).contains(&(o % 5)) && (1..4).contains(&(o / 5 % 5)) && (1..4).contains(&(o / 25)))
            .collect();
        let s = surface(shape, &mask);
        assert_eq!(s.iter().filter(|&&v| v).count(), 26); // 3³ block minus its centre
        assert!(!s[2 + 5 * (2 + 5 * 2)]);
        // A mask filling the grid: its surface is the grid border.
        let full = vec![true; 125];
        assert_eq!(surface(shape, &full).iter().filter(|&&v| v).count(), 125 - 27);
    }

    #[test]
    fn mismatched_grids_and_sheared_grids_are_errors() {
        let g = Geometry::new([4, 4, 4], [1.0; 3], [0.0; 3]).unwrap();
        let h = Geometry::new([4, 4, 4], [1.0, 1.0, 2.0], [0.0; 3]).unwrap();
        let a = Volume::zeros(g.clone());
        let b = Volume::zeros(h);
        assert!(matches!(overlap(&a, &b, MaskRule::Threshold), Err(OverlapError::GridMismatch(_))));
        let c = Volume::zeros(Geometry::new([4, 4, 3], [1.0; 3], [0.0; 3]).unwrap());
        assert!(matches!(overlap(&a, &c, MaskRule::Threshold), Err(OverlapError::GridMismatch(_))));
        let sheared = Geometry::with_direction(
            [4, 4, 4],
            [1.0; 3],
            [0.0; 3],
            [[1.0, 0.5, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
        )
        .unwrap();
        let m = vec![true; 64];
        assert_eq!(overlap_masks(&sheared, &m, &m), Err(OverlapError::ShearedGrid));
        assert!(matches!(overlap_masks(&g, &m, &m[..10]), Err(OverlapError::SizeMismatch { .. })));
    }
}
