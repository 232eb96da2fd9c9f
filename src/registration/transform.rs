//! The whole subject → atlas transform (paper Eqs. 4 and 12), kept exactly as its parts.
//!
//! `T(x) = A(E_1(E_2(… E_N(x))))`: each cycle's elementary B-spline transform `E_c` lives on a
//! control grid over the fixed (subject) image and is composed on the fixed side of the previous
//! transform (`T_c = T_{c-1} ∘ E_c`, the atlas is re-warped through `T_{c-1}` before cycle `c` is
//! estimated), then the affine `A` maps into the atlas frame. Every `E_c` is a diffeomorphism
//! (control displacements < 0.4 δ) and so is their composition.
//!
//! Atlas mesh nodes go the other way: `T⁻¹(y) = E_N⁻¹(… E_1⁻¹(A⁻¹(y)))`, each `E_c⁻¹` by fixed-point
//! iteration. All points are LPS millimetres.

use nalgebra::{Matrix3, Matrix4, Vector4};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::ffd::BSplineFfd;
use crate::volume::Geometry;

/// Tolerance (mm) of the point inversion of one elementary transform.
pub const INVERSION_TOL_MM: f64 = 1e-7;
/// Iteration cap of the fixed-point inversion.
const INVERSION_MAX_ITER: usize = 200;

/// Affine ∘ elementary FFDs: the registration result (subject LPS mm → atlas LPS mm).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Transform {
    /// 4×4 homogeneous affine, row-major, subject-side point (after the FFDs) → atlas point (mm).
    pub affine: [[f64; 4]; 4],
    /// Elementary transforms in the order they were estimated (`E_1` first).
    pub elementary: Vec<BSplineFfd>,
}

/// A point that could not be inverted to the requested precision.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct InverseResult {
    /// The subject point (mm).
    pub point: [f64; 3],
    /// `|T(point) − y|` in mm.
    pub residual_mm: f64,
}

impl Transform {
    /// The identity.
    pub fn identity() -> Self {
        Self::from_affine(Matrix4::identity())
    }

    /// A purely affine transform.
    pub fn from_affine(m: Matrix4<f64>) -> Self {
        let mut affine = [[0.0; 4]; 4];
        for (r, row) in affine.iter_mut().enumerate() {
            for (c, v) in row.iter_mut().enumerate() {
                *v = m[(r, c)];
            }
        }
        Self { affine, elementary: Vec::new() }
    }

    /// The affine as a matrix.
    pub fn affine_matrix(&self) -> Matrix4<f64> {
        Matrix4::from_fn(|r, c| self.affine[r][c])
    }

    /// `A(p)`.
    #[inline]
    pub fn apply_affine(&self, p: [f64; 3]) -> [f64; 3] {
        let a = &self.affine;
        [
            a[0][0] * p[0] + a[0][1] * p[1] + a[0][2] * p[2] + a[0][3],
            a[1][0] * p[0] + a[1][1] * p[1] + a[1][2] * p[2] + a[1][3],
            a[2][0] * p[0] + a[2][1] * p[1] + a[2][2] * p[2] + a[2][3],
        ]
    }

    /// The non-rigid part `E_1 ∘ … ∘ E_N` at a subject point (mm).
    #[inline]
    pub fn apply_nonrigid(&self, p: [f64; 3]) -> [f64; 3] {
        self.elementary.iter().rev().fold(p, |x, e| e.apply(x))
    }

    /// `T(p)`: subject point → atlas point (mm).
    #[inline]
    pub fn apply(&self, p: [f64; 3]) -> [f64; 3] {
        self.apply_affine(self.apply_nonrigid(p))
    }

    /// `det ∇T(p)` by the chain rule over the exact parts.
    pub fn jacobian_determinant(&self, p: [f64; 3]) -> f64 {
        self.gradient(p).determinant()
    }

    /// `T⁻¹(y)`: atlas point → subject point (mm), with the residual `|T(x) − y|`.
    /// Returns `None` when the affine is singular.
    pub fn inverse(&self, y: [f64; 3]) -> Option<InverseResult> {
        let inv = self.affine_matrix().try_inverse()?;
        let h = inv * Vector4::new(y[0], y[1], y[2], 1.0);
        let mut x = [h[0], h[1], h[2]];
        for e in &self.elementary {
            x = e.invert_point(x, INVERSION_TOL_MM, INVERSION_MAX_ITER).0;
        }
        let back = self.apply(x);
        let r = ((back[0] - y[0]).powi(2) + (back[1] - y[1]).powi(2) + (back[2] - y[2]).powi(2)).sqrt();
        Some(InverseResult { point: x, residual_mm: r })
    }

    /// Min and max of `det ∇T` over the voxel centres of `g`, and how many are ≤ 0.
    pub fn jacobian_stats(&self, g: &Geometry) -> JacobianStats {
        JacobianStats::over_grid(g.shape, |i, j, k| {
            self.jacobian_determinant(g.index_to_world([i as f64, j as f64, k as f64]))
        })
    }
}

/// Summary of `det ∇T` over a grid.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct JacobianStats {
    /// Smallest determinant.
    pub min: f64,
    /// Largest determinant.
    pub max: f64,
    /// Voxels with determinant ≤ 0 (folds; must be 0).
    pub non_positive: usize,
    /// Voxels examined.
    pub count: usize,
}

impl JacobianStats {
    /// Summarise `det(i, j, k)` over every voxel of a grid (parallel over slices, merged in order).
    fn over_grid(shape: [usize; 3], det: impl Fn(usize, usize, usize) -> f64 + Sync) -> Self {
        let [nx, ny, nz] = shape;
        (0..nz)
            .into_par_iter()
            .map(|k| {
                let mut s = Self::empty();
                for j in 0..ny {
                    for i in 0..nx {
                        s.add(det(i, j, k));
                    }
                }
                s
            })
            .reduce(Self::empty, Self::merge)
    }

    fn empty() -> Self {
        Self { min: f64::INFINITY, max: f64::NEG_INFINITY, non_positive: 0, count: 0 }
    }

    fn add(&mut self, d: f64) {
        self.min = self.min.min(d);
        self.max = self.max.max(d);
        self.count += 1;
        if d.is_nan() || d <= 0.0 {
            self.non_positive += 1;
        }
    }

    fn merge(a: Self, b: Self) -> Self {
        Self {
            min: a.min.min(b.min),
            max: a.max.max(b.max),
            non_positive: a.non_positive + b.non_positive,
            count: a.count + b.count,
        }
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::registration::ffd::ControlGrid;

    fn wavy(g: &Geometry, delta: f64, amp: f64, phase: f64) -> BSplineFfd {
        wavy_with(g, delta, amp, phase, [0.11, 0.07, 0.05, 0.09])
    }

    /// A smooth test deformation on the grid of spacing `delta` covering `g`: control displacements
    /// `amp·(sin(k0·y + φ), cos(k1·z + k2·x), sin(k3·x − φ))` (wavenumbers `k` in rad/mm).
    pub(crate) fn wavy_with(g: &Geometry, delta: f64, amp: f64, phase: f64, k: [f64; 4]) -> BSplineFfd {
        let grid = ControlGrid::covering(g, delta);
        let mut c = Vec::with_capacity(grid.len());
        for kk in 0..grid.dims[2] {
            for j in 0..grid.dims[1] {
                for i in 0..grid.dims[0] {
                    let p = grid.position(i, j, kk);
                    c.push([
                        amp * (p[1] * k[0] + phase).sin(),
                        amp * (p[2] * k[1] + p[0] * k[2]).cos(),
                        amp * (p[0] * k[3] - phase).sin(),
                    ]);
                }
            }
        }
        BSplineFfd { grid, coefficients: c }
    }

    fn transform() -> (Geometry, Transform) {
        let g = Geometry::new([24, 20, 8], [1.0, 1.0, 5.0], [-12.0, -10.0, -20.0]).unwrap();
        let a = 7f64.to_radians();
        let m = Matrix4::new(
            1.05 * a.cos(),
            -a.sin(),
            0.02,
            3.0,
            a.sin(),
            0.97 * a.cos(),
            0.0,
            -2.0,
            0.01,
            0.0,
            1.02,
            1.5,
            0.0,
            0.0,
            0.0,
            1.0,
        );
        let mut t = Transform::from_affine(m);
        t.elementary.push(wavy(&g, 10.0, 0.4 * 10.0 * 0.8, 0.3));
        t.elementary.push(wavy(&g, 5.0, 0.4 * 5.0 * 0.8, 1.1));
        (g, t)
    }

    #[test]
    fn inverse_round_trips_to_micrometres() {
        let (g, t) = transform();
        for ijk in [[0.0, 0.0, 0.0], [12.5, 3.2, 4.0], [23.0, 19.0, 7.0]] {
            let x = g.index_to_world(ijk);
            let y = t.apply(x);
            let inv = t.inverse(y).unwrap();
            assert!(inv.residual_mm < 1e-6, "{}", inv.residual_mm);
            assert!(inv.point.iter().zip(&x).all(|(p, q)| (p - q).abs() < 1e-5));
        }
    }

    /// The residual is `|T(x) − y|` for the point returned, also where the inversion fails: a field
    /// of 30 mm amplitude on a 5 mm control grid folds, the fixed-point iteration does not settle at
    /// some points, and the miss must be reported as it is (a job summary reports the worst).
    #[test]
    fn the_inverse_reports_its_residual_exactly_where_it_fails() {
        let (g, mut t) = transform();
        t.elementary.push(wavy_with(&g, 5.0, 30.0, 0.7, [0.3, 0.25, 0.2, 0.35]));
        let mut failed = 0;
        for ijk in [[2.0, 3.0, 1.0], [12.5, 3.2, 4.0], [7.0, 15.0, 6.0], [20.0, 9.0, 2.0]] {
            let y = t.apply(g.index_to_world(ijk));
            let inv = t.inverse(y).unwrap();
            let back = t.apply(inv.point);
            let miss =
                ((back[0] - y[0]).powi(2) + (back[1] - y[1]).powi(2) + (back[2] - y[2]).powi(2)).sqrt();
            assert!((inv.residual_mm - miss).abs() <= 1e-12 * miss.max(1.0), "{} vs {miss}", inv.residual_mm);
            if miss > 0.1 {
                failed += 1;
            }
        }
        // Measured: 2 of the 4 points miss (by 39.5 and 42.0 mm), the other two settle to 1e-7 mm.
        assert!(failed >= 1, "the folding field was inverted at every point: the check above is vacuous");
    }

    #[test]
    fn jacobian_is_positive_and_matches_finite_differences() {
        let (g, t) = transform();
        let s = t.jacobian_stats(&g);
        assert_eq!(s.non_positive, 0);
        assert_eq!(s.count, g.len());
        assert!(s.min > 0.0 && s.max > s.min);
        let p = g.index_to_world([9.3, 7.7, 3.4]);
        let h = 1e-4;
        let mut j = Matrix3::zeros();
        for c in 0..3 {
            let (mut a, mut b) = (p, p);
            a[c] += h;
            b[c] -= h;
            let (ya, yb) = (t.apply(a), t.apply(b));
            for r in 0..3 {
                j[(r, c)] = (ya[r] - yb[r]) / (2.0 * h);
            }
        }
        assert!((j.determinant() - t.jacobian_determinant(p)).abs() < 1e-6);
    }

    #[test]
    fn dense_field_and_finite_difference_jacobian_agree_with_analytic() {
        let (g, t) = transform();
        let dense = DenseTransform::new(&t, &g);
        let p = g.index_to_world([10.0, 9.0, 4.0]);
        let d = dense.displacement[g.offset(10, 9, 4)];
        let y = t.apply(p);
        for r in 0..3 {
            assert!(((y[r] - p[r]) as f32 - d[r]).abs() < 1e-4);
        }
        let fd = dense.jacobian_stats();
        let exact = t.jacobian_stats(&g);
        assert_eq!(fd.non_positive, 0);
        // Central differences over 1 and 5 mm steps of a smooth field: within a few percent.
        assert!((fd.min - exact.min).abs() < 0.05 * exact.min, "{fd:?} vs {exact:?}");
        assert!((fd.max - exact.max).abs() < 0.05 * exact.max, "{fd:?} vs {exact:?}");
        let grad = t.gradient(p);
        assert!((grad.determinant() - t.jacobian_determinant(p)).abs() < 1e-10);
        let inv = InverseMap { transform: &t };
        let jinv = inv.jacobian(y);
        let prod = Matrix3::from_fn(|r, c| jinv[r][c]) * grad;
        assert!((prod - Matrix3::identity()).abs().max() < 1e-6);
    }

    /// A 4×4 affine with no zero in its upper 3×4 block, so that every term of `apply_affine` counts.
    fn dense_affine() -> Matrix4<f64> {
        Matrix4::new(1.1, 0.2, -0.3, 4.0, -0.15, 0.9, 0.25, -5.0, 0.05, -0.35, 1.2, 6.5, 0.0, 0.0, 0.0, 1.0)
    }

    #[test]
    fn the_affine_part_is_the_matrix_product_and_composes_after_the_ffds() {
        let m = dense_affine();
        let mut t = Transform::from_affine(m);
        assert_eq!(t.affine_matrix(), m);
        let det = m.fixed_view::<3, 3>(0, 0).determinant();
        for p in [[0.0, 0.0, 0.0], [1.0, -2.0, 3.0], [-7.5, 11.0, 0.25]] {
            let want = m * Vector4::new(p[0], p[1], p[2], 1.0);
            let got = t.apply_affine(p);
            for r in 0..3 {
                assert!((got[r] - want[r]).abs() < 1e-12, "{p:?}: {got:?} vs {want:?}");
            }
            assert_eq!(t.apply_nonrigid(p), p, "no elementary transform: the identity");
            assert_eq!(t.apply(p), got);
            assert!((t.jacobian_determinant(p) - det).abs() < 1e-12);
        }
        // With elementary transforms: T = A ∘ E_1 ∘ E_2 (E_2 applied first).
        let (g, wavy_t) = transform();
        t.elementary = wavy_t.elementary.clone();
        let p = g.index_to_world([5.5, 8.0, 3.0]);
        let inner = t.elementary[0].apply(t.elementary[1].apply(p));
        assert_eq!(t.apply_nonrigid(p), inner);
        assert_eq!(t.apply(p), t.apply_affine(inner));
        let other_order = t.elementary[1].apply(t.elementary[0].apply(p));
        assert!(
            other_order.iter().zip(&inner).any(|(a, b)| (a - b).abs() > 1e-3),
            "the order is visible here"
        );
        // The inverse of the dense affine alone, and a singular affine has none.
        let y = Transform::from_affine(m).apply([3.0, -1.0, 2.0]);
        let back = Transform::from_affine(m).inverse(y).unwrap();
        assert!(back.point.iter().zip([3.0, -1.0, 2.0]).all(|(a, b)| (a - b).abs() < 1e-12), "{back:?}");
        assert!(back.residual_mm < 1e-12);
        let mut singular = m;
        singular.fixed_view_mut::<1, 4>(2, 0).fill(0.0);
        assert_eq!(Transform::from_affine(singular).inverse(y), None);
    }

    #[test]
    fn jacobian_stats_count_folds_and_undefined_determinants() {
        // det(i, j, k) over a 3×2×2 grid: one negative, one zero and one NaN are the three
        // non-positive ones; min and max ignore the NaN.
        let s = JacobianStats::over_grid([3, 2, 2], |i, j, k| match (i, j, k) {
            (0, 0, 0) => -0.5,
            (2, 1, 0) => 0.0,
            (1, 0, 1) => f64::NAN,
            (2, 1, 1) => 3.5,
            _ => 1.0 + 0.1 * i as f64,
        });
        assert_eq!(s, JacobianStats { min: -0.5, max: 3.5, non_positive: 3, count: 12 });
        let t = JacobianStats::over_grid([1, 1, 1], |_, _, _| 0.25);
        assert_eq!(
            JacobianStats::merge(s, t),
            JacobianStats { min: -0.5, max: 3.5, non_positive: 3, count: 13 }
        );
        assert_eq!(JacobianStats::merge(t, JacobianStats::empty()), t);
    }

    #[test]
    fn a_dense_translation_by_whole_voxels_shifts_the_atlas() {
        // T(x) = x + (2, -1, -5) mm on a 1 × 1 × 5 mm grid: two voxels along i, one back along j
        // and k. J ∘ T at voxel (i, j, k) is the atlas at (i + 2, j − 1, k − 1), 0 outside.
        let g = Geometry::new([6, 3, 4], [1.0, 1.0, 5.0], [-3.0, 2.0, 10.0]).unwrap();
        let mut m = Matrix4::identity();
        m[(0, 3)] = 2.0;
        m[(1, 3)] = -1.0;
        m[(2, 3)] = -5.0;
        let dense = DenseTransform::new(&Transform::from_affine(m), &g);
        assert!(dense.displacement.iter().all(|d| *d == [2.0, -1.0, -5.0]));
        let s = dense.jacobian_stats();
        assert_eq!((s.min, s.max, s.non_positive, s.count), (1.0, 1.0, 0, g.len()));
        let atlas = crate::volume::Volume::from_fn(g.clone(), |i, j, k| (1 + i + 10 * j + 100 * k) as f32);
        for interp in [crate::volume::Interpolation::Nearest, crate::volume::Interpolation::Linear] {
            let w = dense.warp(&atlas, interp);
            for ((i, j, k), v) in w.data.indexed_iter() {
                let inside = i + 2 < 6 && j >= 1 && k >= 1;
                let want = if inside { (1 + (i + 2) + 10 * (j - 1) + 100 * (k - 1)) as f32 } else { 0.0 };
                assert_eq!(*v, want, "{interp:?} at ({i}, {j}, {k})");
            }
        }
    }

    /// On a grid of one slice (and two rows) the dense Jacobian differentiates along the axes it
    /// can and takes the single-voxel axis as undeformed: an in-plane affine has its exact
    /// determinant there (1.1·0.9 + 0.2·0.15 = 1.02), with no voxel left undefined.
    #[test]
    fn the_dense_jacobian_of_a_single_slice_is_the_in_plane_determinant() {
        let g = Geometry::new([6, 2, 1], [1.0, 1.0, 5.0], [-3.0, 2.0, 10.0]).unwrap();
        let m =
            Matrix4::new(1.1, 0.2, 0.0, 4.0, -0.15, 0.9, 0.0, -5.0, 0.0, 0.0, 1.0, 6.5, 0.0, 0.0, 0.0, 1.0);
        let s = DenseTransform::new(&Transform::from_affine(m), &g).jacobian_stats();
        assert_eq!((s.non_positive, s.count), (0, 12));
        for d in [s.min, s.max] {
            assert!((d - 1.02).abs() < 1e-4, "{s:?}");
        }
    }

    #[test]
    fn identity_is_identity() {
        let t = Transform::identity();
        assert_eq!(t.apply([1.0, 2.0, 3.0]), [1.0, 2.0, 3.0]);
        assert_eq!(t.jacobian_determinant([1.0, 2.0, 3.0]), 1.0);
    }
}

/// `T` evaluated on every voxel of a grid: the displacement `T(x) − x` (LPS mm, i-fastest) and
/// `det ∇T` from central differences of the exact field (one-sided at the borders).
#[derive(Debug, Clone)]
pub struct DenseTransform {
    /// The grid.
    pub geometry: Geometry,
    /// `T(x) − x` per voxel (mm).
    pub displacement: Vec<[f32; 3]>,
}

impl DenseTransform {
    /// Evaluate `t` exactly at every voxel centre of `g` (parallel over slices).
    pub fn new(t: &Transform, g: &Geometry) -> Self {
        Self::from_packed(t, &super::packed::PackedNonrigid::new(t), g)
    }

    /// [`Self::new`] with `t`'s non-rigid part already packed.
    pub(crate) fn from_packed(t: &Transform, packed: &super::packed::PackedNonrigid, g: &Geometry) -> Self {
        let [nx, ny, nz] = g.shape;
        let mut displacement = vec![[0f32; 3]; nx * ny * nz];
        displacement.par_chunks_mut(nx * ny).enumerate().for_each(|(k, slice)| {
            let mut row = vec![[0f64; 3]; nx];
            for (j, s) in slice.chunks_mut(nx).enumerate() {
                packed.apply_row(g, j, k, 0, &mut row);
                for (i, (o, n)) in s.iter_mut().zip(&row).enumerate() {
                    let x = g.index_to_world([i as f64, j as f64, k as f64]);
                    let y = t.apply_affine(*n);
                    *o = [(y[0] - x[0]) as f32, (y[1] - x[1]) as f32, (y[2] - x[2]) as f32];
                }
            }
        });
        Self { geometry: g.clone(), displacement }
    }

    /// An image of the atlas frame (e.g. the atlas or its mask) resampled on this grid through `T`
    /// (`J ∘ T`); points outside it get 0.
    pub fn warp(
        &self,
        atlas: &crate::volume::Volume,
        interp: crate::volume::Interpolation,
    ) -> crate::volume::Volume {
        let g = &self.geometry;
        let to_g = g.world_to_index_map();
        crate::volume::resample(atlas, g, interp, 0.0, |x| {
            let q = to_g.apply(x);
            let o = g.offset(q[0].round() as usize, q[1].round() as usize, q[2].round() as usize);
            let d = self.displacement[o];
            [x[0] + d[0] as f64, x[1] + d[1] as f64, x[2] + d[2] as f64]
        })
    }

    /// Min / max of `det ∇T` over the voxels and the count ≤ 0, by central differences (mm⁻¹·mm).
    pub fn jacobian_stats(&self) -> JacobianStats {
        let g = &self.geometry;
        let [nx, ny, nz] = g.shape;
        let lin = g.linear();
        let inv = lin.try_inverse().unwrap_or_else(Matrix3::identity);
        let d = &self.displacement;
        JacobianStats::over_grid(g.shape, |i, j, k| {
            // ∂u/∂(index) along each axis.
            let mut du = Matrix3::zeros();
            for (a, (idx, n)) in [(i, nx), (j, ny), (k, nz)].into_iter().enumerate() {
                if n < 2 {
                    continue;
                }
                let (lo, hi) = (idx.saturating_sub(1), (idx + 1).min(n - 1));
                let at = |t: usize| {
                    let mut c = [i, j, k];
                    c[a] = t;
                    d[c[0] + nx * (c[1] + ny * c[2])]
                };
                let (p, m) = (at(hi), at(lo));
                let h = (hi - lo) as f64;
                for r in 0..3 {
                    du[(r, a)] = (p[r] - m[r]) as f64 / h;
                }
            }
            // ∇T = I + ∂u/∂x = I + ∂u/∂idx · ∂idx/∂x.
            let jac = Matrix3::identity() + du * inv;
            jac.determinant()
        })
    }
}

/// `T⁻¹` as a point map for morphing atlas nodes into the subject (its Jacobian is `(∇T(x))⁻¹`).
pub struct InverseMap<'a> {
    /// The registration transform.
    pub transform: &'a Transform,
}

impl InverseMap<'_> {
    /// `T⁻¹(y)` (falls back to `y` if the affine is singular, which validation excludes).
    pub fn point(&self, y: [f64; 3]) -> InverseResult {
        self.transform.inverse(y).unwrap_or(InverseResult { point: y, residual_mm: f64::INFINITY })
    }

    /// `∇(T⁻¹)(y) = (∇T(x))⁻¹` at `x = T⁻¹(y)`, row-major.
    pub fn jacobian(&self, y: [f64; 3]) -> [[f64; 3]; 3] {
        let x = self.point(y).point;
        let g = self.transform.gradient(x).try_inverse().unwrap_or_else(Matrix3::identity);
        let mut out = [[0.0; 3]; 3];
        for (r, row) in out.iter_mut().enumerate() {
            for (c, v) in row.iter_mut().enumerate() {
                *v = g[(r, c)];
            }
        }
        out
    }
}

impl Transform {
    /// `∇T(p)` (3×3, LPS) by the chain rule over the exact parts.
    pub fn gradient(&self, p: [f64; 3]) -> Matrix3<f64> {
        let mut x = p;
        let mut m = Matrix3::identity();
        for e in self.elementary.iter().rev() {
            let (d, g) = e.displacement_and_gradient(x);
            let j = Matrix3::from_fn(|r, c| g[r][c] + if r == c { 1.0 } else { 0.0 });
            m = j * m;
            x = [x[0] + d[0], x[1] + d[1], x[2] + d[2]];
        }
        self.affine_matrix().fixed_view::<3, 3>(0, 0) * m
    }
}
