//! Patient geometry of a voxel grid in the LPS world frame (millimetres).
//!
//! `world = origin + direction · diag(spacing) · ijk`, where `ijk` are 0-based voxel indices, `origin`
//! is the LPS position (mm) of voxel (0,0,0) and `direction` has unit columns (the LPS directions of
//! the i, j and k axes). This is the DICOM/ITK convention; NIfTI's RAS affines are converted by
//! negating the x and y rows (see [`Geometry::affine_ras`]).

use nalgebra::{Matrix3, Matrix4, Vector3};
use serde::{Deserialize, Serialize};

/// Tolerance on the orthonormality of a direction matrix (unit columns, |det| = 1).
const DIRECTION_TOL: f64 = 1e-4;

/// Errors building a geometry from untrusted numbers.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum GeometryError {
    /// A spacing is zero, negative or not finite.
    #[error("voxel spacing must be positive and finite, got {0:?} mm")]
    BadSpacing([f64; 3]),
    /// The origin or direction has a NaN or infinite value.
    #[error("geometry has a non-finite value")]
    NotFinite,
    /// The 3×3 part of an affine is singular: the axes do not span space.
    #[error("the voxel-to-world affine is singular (its axes do not span 3-D space)")]
    Singular,
    /// A grid dimension is zero.
    #[error("grid shape {0:?} has a zero dimension")]
    EmptyShape([usize; 3]),
}

/// Geometry of a 3-D voxel grid: shape (voxels), spacing (mm), origin (LPS mm), direction (unit columns).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Geometry {
    /// Number of voxels along i, j, k.
    pub shape: [usize; 3],
    /// Voxel size along i, j, k in mm (always > 0).
    pub spacing: [f64; 3],
    /// LPS position (mm) of the centre of voxel (0,0,0).
    pub origin: [f64; 3],
    /// Direction cosines, row-major: `direction[r][c]` is the LPS component `r` of axis `c`.
    /// Columns are unit vectors; they need not be orthogonal (sheared NIfTI affines are kept).
    pub direction: [[f64; 3]; 3],
}

impl Geometry {
    /// An axis-aligned grid (identity direction).
    pub fn new(shape: [usize; 3], spacing: [f64; 3], origin: [f64; 3]) -> Result<Self, GeometryError> {
        Self::with_direction(shape, spacing, origin, [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    }

    /// A grid with a given direction matrix (row-major, unit columns; re-normalised here).
    pub fn with_direction(
        shape: [usize; 3],
        spacing: [f64; 3],
        origin: [f64; 3],
        direction: [[f64; 3]; 3],
    ) -> Result<Self, GeometryError> {
        if shape.contains(&0) {
            return Err(GeometryError::EmptyShape(shape));
        }
        if spacing.iter().any(|s| !(s.is_finite() && *s > 0.0)) {
            return Err(GeometryError::BadSpacing(spacing));
        }
        if origin.iter().chain(direction.iter().flatten()).any(|v| !v.is_finite()) {
            return Err(GeometryError::NotFinite);
        }
        let mut d = Matrix3::from_fn(|r, c| direction[r][c]);
        for c in 0..3 {
            let n = d.column(c).norm();
            if n < 1e-12 {
                return Err(GeometryError::Singular);
            }
            d.set_column(c, &(d.column(c) / n));
        }
        if d.determinant().abs() < 1e-6 {
            return Err(GeometryError::Singular);
        }
        Ok(Self { shape, spacing, origin, direction: to_rows(&d) })
    }

    /// Build from a 4×4 voxel-index → LPS-mm affine. Spacing is the norm of each column.
    pub fn from_affine_lps(shape: [usize; 3], affine: &Matrix4<f64>) -> Result<Self, GeometryError> {
        let m = affine.fixed_view::<3, 3>(0, 0);
        let spacing = [m.column(0).norm(), m.column(1).norm(), m.column(2).norm()];
        if spacing.iter().any(|s| !(s.is_finite() && *s > 0.0)) {
            return Err(GeometryError::Singular);
        }
        let mut dir = [[0.0; 3]; 3];
        for (c, s) in spacing.iter().enumerate() {
            for (r, row) in dir.iter_mut().enumerate() {
                row[c] = m[(r, c)] / s;
            }
        }
        let origin = [affine[(0, 3)], affine[(1, 3)], affine[(2, 3)]];
        Self::with_direction(shape, spacing, origin, dir)
    }

    /// Build from a 4×4 voxel-index → RAS-mm affine (the NIfTI / nibabel `affine`).
    pub fn from_affine_ras(shape: [usize; 3], affine: &Matrix4<f64>) -> Result<Self, GeometryError> {
        Self::from_affine_lps(shape, &(ras_lps_flip() * affine))
    }

    /// Direction as a matrix (unit columns).
    pub fn direction_matrix(&self) -> Matrix3<f64> {
        Matrix3::from_fn(|r, c| self.direction[r][c])
    }

    /// The 3×3 linear part `direction · diag(spacing)` (mm per voxel step, LPS).
    pub fn linear(&self) -> Matrix3<f64> {
        let mut m = self.direction_matrix();
        for c in 0..3 {
            m.set_column(c, &(m.column(c) * self.spacing[c]));
        }
        m
    }

    /// 4×4 affine mapping voxel index (i, j, k, 1) to LPS mm.
    pub fn affine_lps(&self) -> Matrix4<f64> {
        let mut a = Matrix4::identity();
        a.fixed_view_mut::<3, 3>(0, 0).copy_from(&self.linear());
        for r in 0..3 {
            a[(r, 3)] = self.origin[r];
        }
        a
    }

    /// 4×4 affine mapping voxel index to RAS mm (what nibabel calls `affine`).
    pub fn affine_ras(&self) -> Matrix4<f64> {
        ras_lps_flip() * self.affine_lps()
    }

    /// LPS world position (mm) of a continuous voxel index.
    #[inline]
    pub fn index_to_world(&self, ijk: [f64; 3]) -> [f64; 3] {
        let d = &self.direction;
        let s = &self.spacing;
        let (a, b, c) = (ijk[0] * s[0], ijk[1] * s[1], ijk[2] * s[2]);
        [
            self.origin[0] + d[0][0] * a + d[0][1] * b + d[0][2] * c,
            self.origin[1] + d[1][0] * a + d[1][1] * b + d[1][2] * c,
            self.origin[2] + d[2][0] * a + d[2][1] * b + d[2][2] * c,
        ]
    }

    /// The inverse map as a precomputed [`WorldToIndex`], for hot loops.
    pub fn world_to_index_map(&self) -> WorldToIndex {
        // Validated at construction: the linear part is invertible.
        let inv = self.linear().try_inverse().unwrap_or_else(Matrix3::identity);
        let o = Vector3::from(self.origin);
        WorldToIndex { m: to_rows(&inv), t: (-(inv * o)).into() }
    }

    /// Continuous voxel index of an LPS world point (mm).
    pub fn world_to_index(&self, p: [f64; 3]) -> [f64; 3] {
        self.world_to_index_map().apply(p)
    }

    /// Number of voxels.
    pub fn len(&self) -> usize {
        self.shape.iter().product()
    }

    /// Whether the grid has no voxels (never true for a validated geometry).
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Linear offset of voxel (i, j, k) in i-fastest (Fortran) order.
    #[inline]
    pub fn offset(&self, i: usize, j: usize, k: usize) -> usize {
        i + self.shape[0] * (j + self.shape[1] * k)
    }

    /// LPS world position (mm) of the grid centre.
    pub fn center(&self) -> [f64; 3] {
        self.index_to_world([
            (self.shape[0] as f64 - 1.0) / 2.0,
            (self.shape[1] as f64 - 1.0) / 2.0,
            (self.shape[2] as f64 - 1.0) / 2.0,
        ])
    }

    /// The eight corner voxel centres in LPS mm.
    pub fn corners(&self) -> [[f64; 3]; 8] {
        let e = [self.shape[0] as f64 - 1.0, self.shape[1] as f64 - 1.0, self.shape[2] as f64 - 1.0];
        let mut out = [[0.0; 3]; 8];
        for (n, c) in out.iter_mut().enumerate() {
            let ijk = [
                if n & 1 != 0 { e[0] } else { 0.0 },
                if n & 2 != 0 { e[1] } else { 0.0 },
                if n & 4 != 0 { e[2] } else { 0.0 },
            ];
            *c = self.index_to_world(ijk);
        }
        out
    }

    /// Whether the direction columns are orthonormal (no shear) within a small tolerance.
    pub fn is_orthonormal(&self) -> bool {
        let d = self.direction_matrix();
        (d.transpose() * d - Matrix3::identity()).abs().max() < DIRECTION_TOL
    }
}

/// Precomputed LPS-mm → continuous voxel index map.
#[derive(Debug, Clone, Copy)]
pub struct WorldToIndex {
    m: [[f64; 3]; 3],
    t: [f64; 3],
}

impl WorldToIndex {
    /// Continuous voxel index of an LPS point (mm).
    #[inline]
    pub fn apply(&self, p: [f64; 3]) -> [f64; 3] {
        let m = &self.m;
        [
            m[0][0] * p[0] + m[0][1] * p[1] + m[0][2] * p[2] + self.t[0],
            m[1][0] * p[0] + m[1][1] * p[1] + m[1][2] * p[2] + self.t[1],
            m[2][0] * p[0] + m[2][1] * p[1] + m[2][2] * p[2] + self.t[2],
        ]
    }
}

/// diag(-1, -1, 1, 1): converts between RAS and LPS (its own inverse).
pub fn ras_lps_flip() -> Matrix4<f64> {
    Matrix4::from_diagonal(&nalgebra::Vector4::new(-1.0, -1.0, 1.0, 1.0))
}

/// A 4×4 matrix as nested rows, for JSON output.
pub fn matrix4_rows(m: &Matrix4<f64>) -> [[f64; 4]; 4] {
    let mut out = [[0.0; 4]; 4];
    for (r, row) in out.iter_mut().enumerate() {
        for (c, v) in row.iter_mut().enumerate() {
            *v = m[(r, c)];
        }
    }
    out
}

fn to_rows(m: &Matrix3<f64>) -> [[f64; 3]; 3] {
    let mut out = [[0.0; 3]; 3];
    for (r, row) in out.iter_mut().enumerate() {
        for (c, v) in row.iter_mut().enumerate() {
            *v = m[(r, c)];
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn oblique() -> Geometry {
        // 30° about z then 20° about x; 1×1×5 mm voxels.
        let (a, b) = (30f64.to_radians(), 20f64.to_radians());
        let rz = Matrix3::new(a.cos(), -a.sin(), 0.0, a.sin(), a.cos(), 0.0, 0.0, 0.0, 1.0);
        let rx = Matrix3::new(1.0, 0.0, 0.0, 0.0, b.cos(), -b.sin(), 0.0, b.sin(), b.cos());
        let d = rx * rz;
        Geometry::with_direction([10, 12, 7], [1.0, 1.0, 5.0], [-20.0, 35.5, 7.25], to_rows(&d)).unwrap()
    }

    #[test]
    fn world_index_round_trip_oblique_anisotropic() {
        let g = oblique();
        for ijk in [[0.0, 0.0, 0.0], [3.5, 7.25, 6.0], [9.0, 11.0, 6.0]] {
            let w = g.index_to_world(ijk);
            let back = g.world_to_index(w);
            for a in 0..3 {
                assert!((back[a] - ijk[a]).abs() < 1e-10, "{back:?} vs {ijk:?}");
            }
        }
        // One step along k moves 5 mm in world space.
        let p0 = g.index_to_world([0.0, 0.0, 0.0]);
        let p1 = g.index_to_world([0.0, 0.0, 1.0]);
        let d = ((p1[0] - p0[0]).powi(2) + (p1[1] - p0[1]).powi(2) + (p1[2] - p0[2]).powi(2)).sqrt();
        assert!((d - 5.0).abs() < 1e-12);
        assert!(g.is_orthonormal());
    }

    #[test]
    fn affine_round_trip_and_ras_flip() {
        let g = oblique();
        let a = g.affine_lps();
        let g2 = Geometry::from_affine_lps(g.shape, &a).unwrap();
        assert!((g2.affine_lps() - a).abs().max() < 1e-12);
        let ras = g.affine_ras();
        assert_eq!(ras[(0, 3)], -g.origin[0]);
        assert_eq!(ras[(1, 3)], -g.origin[1]);
        assert_eq!(ras[(2, 3)], g.origin[2]);
        let g3 = Geometry::from_affine_ras(g.shape, &ras).unwrap();
        assert!((g3.affine_lps() - a).abs().max() < 1e-12);
    }

    #[test]
    fn rejects_bad_input() {
        assert_eq!(
            Geometry::new([1, 1, 1], [1.0, 0.0, 1.0], [0.0; 3]),
            Err(GeometryError::BadSpacing([1.0, 0.0, 1.0]))
        );
        assert_eq!(Geometry::new([0, 1, 1], [1.0; 3], [0.0; 3]), Err(GeometryError::EmptyShape([0, 1, 1])));
        let flat = [[1.0, 1.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 1.0]];
        assert_eq!(
            Geometry::with_direction([1, 1, 1], [1.0; 3], [0.0; 3], flat),
            Err(GeometryError::Singular)
        );
        assert_eq!(Geometry::new([1, 1, 1], [1.0; 3], [f64::NAN, 0.0, 0.0]), Err(GeometryError::NotFinite));
    }
}
