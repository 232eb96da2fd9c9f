//! Cubic B-spline free-form deformations (paper Eqs. 1–2).
//!
//! A [`ControlGrid`] of control points with spacing δ (mm) is laid over the fixed (subject) image,
//! aligned with its voxel axes, with one control point beyond the image on the low side and two on the
//! high side so that every image point has its full 4×4×4 support. A [`BSplineFfd`] holds one LPS-mm
//! displacement per control point; `D(x) = Σ B_l(u) B_m(v) B_n(w) d_{i+l-1, j+m-1, k+n-1}` and the
//! elementary transform is `E(x) = x + D(x)`.
//!
//! Beyond the grid's support `E` is still defined, by the grid's [`Beyond`] rule: the border control
//! points replicated outwards (the displacement C² everywhere, constant along an axis two control
//! spacings beyond the support), the coordinates clamped to the support (constant along each axis,
//! with a kink at the support's faces), or the control points beyond the grid taken as zero (the
//! displacement decays to zero within three control spacings). Inside the support all three are the
//! same cubic B-spline.

use serde::{Deserialize, Serialize};

use crate::volume::Geometry;

/// Uniform cubic B-spline basis weights `B_0..B_3` at local coordinate `t ∈ [0, 1]`.
#[inline]
pub fn bspline_weights(t: f64) -> [f64; 4] {
    let s = 1.0 - t;
    let t2 = t * t;
    let t3 = t2 * t;
    [
        s * s * s / 6.0,
        (3.0 * t3 - 6.0 * t2 + 4.0) / 6.0,
        (-3.0 * t3 + 3.0 * t2 + 3.0 * t + 1.0) / 6.0,
        t3 / 6.0,
    ]
}

/// Derivatives `dB_l/dt` of the cubic B-spline basis at `t`.
#[inline]
pub fn bspline_derivatives(t: f64) -> [f64; 4] {
    let s = 1.0 - t;
    [-0.5 * s * s, 1.5 * t * t - 2.0 * t, -1.5 * t * t + t + 0.5, 0.5 * t * t]
}

/// How a control grid's displacement continues beyond its support.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Beyond {
    /// The coordinates clamped to the support: constant along each axis beyond it (points outside
    /// the grid move as its border does). A kink at the support's faces, which a composition of
    /// transforms carries into the subject as thin sheets that a lattice cannot interpolate: on the
    /// 512×512×72 validation case 36 % of the dense outputs' lattice cells had to be evaluated
    /// exactly. Transforms written before [`ControlGrid::beyond`] existed have such grids.
    #[default]
    Clamp,
    /// The control points beyond the grid are zero: the displacement decays smoothly to zero within
    /// three control spacings, so every composition is smooth (C²) and the dense outputs can be
    /// interpolated from a lattice. Tried as the default for the registration's grids and not
    /// adopted: as accurate and no faster (a repaired mesh of the validation set kept one
    /// irregular element it did not keep with clamped grids).
    Decay,
    /// The border control points replicated beyond the grid (every control index clamped to the
    /// grid): the same B-spline inside the support, C² everywhere, and constant along an axis from
    /// two control spacings beyond the support on. The replicated coefficients keep the 0.4·δ
    /// bound, so each elementary transform stays a diffeomorphism of the whole space.
    /// [`ControlGrid::covering`] makes such grids.
    Extend,
}

/// A shift of 4 or more moves every weight out of the window: the point is beyond all support.
const NO_SUPPORT: isize = 4;

/// Weights of the taps `first + q` when the 4 taps really start at `first + shift` (taps outside the
/// grid carry zero coefficients, so their weights are dropped).
#[inline]
fn shifted(w: [f64; 4], shift: isize) -> [f64; 4] {
    if shift == 0 {
        return w;
    }
    let mut out = [0.0; 4];
    for (q, wq) in w.iter().enumerate() {
        let slot = q as isize + shift;
        if (0..4).contains(&slot) {
            out[slot as usize] = *wq;
        }
    }
    out
}

/// Weights of the taps `first + q` when the 4 taps really start at `first + shift` on an axis of `n`
/// control points and every tap beyond the axis is the nearest control point (its weight added to
/// that point's).
#[inline]
fn folded(w: [f64; 4], first: usize, shift: isize, n: usize) -> [f64; 4] {
    if shift == 0 {
        return w;
    }
    let mut out = [0.0; 4];
    for (q, wq) in w.iter().enumerate() {
        let index = (first as isize + shift + q as isize).clamp(0, n as isize - 1) as usize;
        out[index - first] += *wq;
    }
    out
}

/// A regular grid of control points (LPS mm), aligned with the fixed image's axes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ControlGrid {
    /// Control points along each axis.
    pub dims: [usize; 3],
    /// Control point spacing δ in mm (the same along every axis).
    pub spacing: f64,
    /// LPS position (mm) of control point (0, 0, 0).
    pub origin: [f64; 3],
    /// Axis directions (unit columns, row-major), the fixed image's.
    pub direction: [[f64; 3]; 3],
    /// The displacement beyond the support (files written before this field clamp).
    #[serde(default)]
    pub beyond: Beyond,
}

impl ControlGrid {
    /// The grid with spacing `delta` mm covering `image`: one control point before voxel 0 and two
    /// past the last voxel along each axis (the cubic support); extended beyond ([`Beyond::Extend`]).
    pub fn covering(image: &Geometry, delta: f64) -> Self {
        let mut dims = [0usize; 3];
        for (a, d) in dims.iter_mut().enumerate() {
            let extent = (image.shape[a] as f64 - 1.0) * image.spacing[a];
            let tiles = ((extent / delta) - 1e-9).ceil().max(1.0) as usize;
            *d = tiles + 3;
        }
        let dir = image.direction;
        let mut origin = image.origin;
        for (r, o) in origin.iter_mut().enumerate() {
            *o -= delta * (dir[r][0] + dir[r][1] + dir[r][2]);
        }
        Self { dims, spacing: delta, origin, direction: dir, beyond: Beyond::Extend }
    }

    /// Number of control points.
    pub fn len(&self) -> usize {
        self.dims.iter().product()
    }

    /// Whether the grid has no control points.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Linear index of control point (i, j, k), i fastest.
    #[inline]
    pub fn index(&self, i: usize, j: usize, k: usize) -> usize {
        i + self.dims[0] * (j + self.dims[1] * k)
    }

    /// LPS position (mm) of control point (i, j, k).
    pub fn position(&self, i: usize, j: usize, k: usize) -> [f64; 3] {
        let d = &self.direction;
        let (a, b, c) = (i as f64 * self.spacing, j as f64 * self.spacing, k as f64 * self.spacing);
        [
            self.origin[0] + d[0][0] * a + d[0][1] * b + d[0][2] * c,
            self.origin[1] + d[1][0] * a + d[1][1] * b + d[1][2] * c,
            self.origin[2] + d[2][0] * a + d[2][1] * b + d[2][2] * c,
        ]
    }

    /// Continuous control-grid coordinates of an LPS point (mm): control point (i,j,k) is at (i,j,k).
    /// Directions are orthonormal here (fixed images with sheared axes are resampled first), so the
    /// inverse of the direction matrix is its transpose.
    #[inline]
    pub fn grid_coords(&self, p: [f64; 3]) -> [f64; 3] {
        let d = &self.direction;
        let q = [p[0] - self.origin[0], p[1] - self.origin[1], p[2] - self.origin[2]];
        let inv = 1.0 / self.spacing;
        [
            (d[0][0] * q[0] + d[1][0] * q[1] + d[2][0] * q[2]) * inv,
            (d[0][1] * q[0] + d[1][1] * q[1] + d[2][1] * q[2]) * inv,
            (d[0][2] * q[0] + d[1][2] * q[1] + d[2][2] * q[2]) * inv,
        ]
    }

    /// The 6-neighbour edges of the grid, each once, as pairs of linear indices (lower first).
    pub fn edges(&self) -> Vec<[u32; 2]> {
        let [nx, ny, nz] = self.dims;
        let mut e = Vec::with_capacity(3 * self.len());
        for k in 0..nz {
            for j in 0..ny {
                for i in 0..nx {
                    let p = self.index(i, j, k) as u32;
                    if i + 1 < nx {
                        e.push([p, self.index(i + 1, j, k) as u32]);
                    }
                    if j + 1 < ny {
                        e.push([p, self.index(i, j + 1, k) as u32]);
                    }
                    if k + 1 < nz {
                        e.push([p, self.index(i, j, k + 1) as u32]);
                    }
                }
            }
        }
        e
    }

    /// This grid with another rule beyond its support.
    pub fn with_beyond(self, beyond: Beyond) -> Self {
        Self { beyond, ..self }
    }

    /// Along one axis at grid coordinate `u`: the first of 4 consecutive control points, the local
    /// coordinate `t ∈ [0, 1]`, and the shift of the true taps (nonzero only beyond the support
    /// under [`Beyond::Decay`]; see [`shifted`]).
    #[inline]
    fn locate(&self, u: f64, axis: usize) -> (usize, f64, isize) {
        // Image points have u in [1, tiles + 1]; tile starts are 1..=tiles, tiles = dims - 3.
        let tiles = (self.dims[axis] - 3) as f64;
        // Inside the support (nearly every evaluation) every rule is the plain B-spline; the cast
        // truncates, which is the floor of a positive u (and avoids a libm call).
        if u >= 1.0 && u < tiles + 1.0 {
            let i = u as usize;
            return (i - 1, u - i as f64, 0);
        }
        match self.beyond {
            Beyond::Clamp => {
                let u = if u.is_nan() { 1.0 } else { u.clamp(1.0, tiles + 1.0) };
                let i = u.floor().min(tiles);
                ((i as usize) - 1, u - i, 0)
            }
            Beyond::Decay | Beyond::Extend => {
                // Far beyond the grid there is no support; the clamp keeps the cast exact (±∞ too).
                // NaN is far below, as under Clamp (beyond every side, a fold at 0 would overrun).
                let u = if u.is_nan() { -8.0 } else { u.clamp(-8.0, tiles + 8.0) };
                let i = u.floor();
                let start = i as isize - 1;
                let last = self.dims[axis] as isize - 4;
                let first = start.clamp(0, last);
                (first as usize, u - i, (start - first).clamp(-NO_SUPPORT, NO_SUPPORT))
            }
        }
    }

    /// Whether any control point supports grid coordinates `u` (always, for a clamped or extended grid); beyond
    /// that a decaying grid's displacement is zero, and evaluating it can stop at once (most of a
    /// subject lies there when the grid covers only the region of interest).
    #[inline]
    pub(crate) fn supports(&self, u: [f64; 3]) -> bool {
        match self.beyond {
            Beyond::Clamp | Beyond::Extend => true,
            // Taps i−1 … i+2 of tile i = ⌊u⌋ reach the grid's indices 0 … dims−1.
            Beyond::Decay => (0..3).all(|a| u[a] > -2.0 && u[a] < self.dims[a] as f64 + 1.0),
        }
    }

    /// The first of the 4 supporting control points along one axis and their B-spline weights.
    #[inline]
    pub(crate) fn weights(&self, u: f64, axis: usize) -> (usize, [f64; 4]) {
        let (first, t, shift) = self.locate(u, axis);
        (first, self.beyond_rule(bspline_weights(t), first, shift, axis))
    }

    /// The weights of the window at `first` for taps that really start at `first + shift`.
    #[inline]
    fn beyond_rule(&self, w: [f64; 4], first: usize, shift: isize, axis: usize) -> [f64; 4] {
        match self.beyond {
            Beyond::Extend => folded(w, first, shift, self.dims[axis]),
            Beyond::Clamp | Beyond::Decay => shifted(w, shift),
        }
    }

    /// [`Self::weights`] and the weights' derivatives along the axis (per grid unit).
    #[inline]
    pub(crate) fn weights_and_derivatives(&self, u: f64, axis: usize) -> (usize, [f64; 4], [f64; 4]) {
        let (first, t, shift) = self.locate(u, axis);
        let rule = |w| self.beyond_rule(w, first, shift, axis);
        // Beyond a clamped grid's support (u outside [1, tiles + 1]) D is constant along the axis.
        let flat = self.beyond == Beyond::Clamp && !(1.0..=(self.dims[axis] - 2) as f64).contains(&u);
        (first, rule(bspline_weights(t)), if flat { [0.0; 4] } else { rule(bspline_derivatives(t)) })
    }
}

/// One elementary cubic B-spline transform `E(x) = x + D(x)` with LPS-mm control displacements.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BSplineFfd {
    /// The control grid.
    pub grid: ControlGrid,
    /// One LPS-mm displacement per control point, in [`ControlGrid::index`] order.
    pub coefficients: Vec<[f64; 3]>,
}

impl BSplineFfd {
    /// The zero deformation on a grid.
    pub fn zero(grid: ControlGrid) -> Self {
        let n = grid.len();
        Self { grid, coefficients: vec![[0.0; 3]; n] }
    }

    /// Largest control displacement magnitude (mm).
    pub fn max_coefficient(&self) -> f64 {
        self.coefficients.iter().map(|c| (c[0] * c[0] + c[1] * c[1] + c[2] * c[2]).sqrt()).fold(0.0, f64::max)
    }

    /// Displacement `D(p)` (mm) at an LPS point.
    #[inline]
    pub fn displacement(&self, p: [f64; 3]) -> [f64; 3] {
        let u = self.grid.grid_coords(p);
        if !self.grid.supports(u) {
            return [0.0; 3];
        }
        let (i0, wx) = self.grid.weights(u[0], 0);
        let (j0, wy) = self.grid.weights(u[1], 1);
        let (k0, wz) = self.grid.weights(u[2], 2);
        let mut d = [0.0; 3];
        for (c, wzc) in wz.iter().enumerate() {
            for (b, wyb) in wy.iter().enumerate() {
                let wyz = wzc * wyb;
                let row = self.grid.index(i0, j0 + b, k0 + c);
                for (a, wxa) in wx.iter().enumerate() {
                    let w = wyz * wxa;
                    let q = &self.coefficients[row + a];
                    d[0] += w * q[0];
                    d[1] += w * q[1];
                    d[2] += w * q[2];
                }
            }
        }
        d
    }

    /// Displacement `D(p)` (mm) and its spatial derivative `∂D_r/∂x_c` (row-major, LPS) at a point.
    pub fn displacement_and_gradient(&self, p: [f64; 3]) -> ([f64; 3], [[f64; 3]; 3]) {
        let u = self.grid.grid_coords(p);
        if !self.grid.supports(u) {
            return ([0.0; 3], [[0.0; 3]; 3]);
        }
        let (i0, wx, dx) = self.grid.weights_and_derivatives(u[0], 0);
        let (j0, wy, dy) = self.grid.weights_and_derivatives(u[1], 1);
        let (k0, wz, dz) = self.grid.weights_and_derivatives(u[2], 2);
        let (w, dw) = ([wx, wy, wz], [dx, dy, dz]);
        let mut d = [0.0; 3];
        // g[r][a]: derivative of component r along grid axis a (per grid unit).
        let mut g = [[0.0; 3]; 3];
        for c in 0..4 {
            for b in 0..4 {
                let row = self.grid.index(i0, j0 + b, k0 + c);
                for a in 0..4 {
                    let q = &self.coefficients[row + a];
                    let v = w[0][a] * w[1][b] * w[2][c];
                    let da = [
                        dw[0][a] * w[1][b] * w[2][c],
                        w[0][a] * dw[1][b] * w[2][c],
                        w[0][a] * w[1][b] * dw[2][c],
                    ];
                    for r in 0..3 {
                        d[r] += v * q[r];
                        for ax in 0..3 {
                            g[r][ax] += da[ax] * q[r];
                        }
                    }
                }
            }
        }
        // Chain rule: ∂u_a/∂x = direction column a / δ  ⇒  ∂D_r/∂x_c = Σ_a g[r][a] · dir[c][a] / δ.
        let dir = &self.grid.direction;
        let inv = 1.0 / self.grid.spacing;
        let mut grad = [[0.0; 3]; 3];
        for r in 0..3 {
            for c in 0..3 {
                grad[r][c] = (g[r][0] * dir[c][0] + g[r][1] * dir[c][1] + g[r][2] * dir[c][2]) * inv;
            }
        }
        (d, grad)
    }

    /// `E(p) = p + D(p)`.
    #[inline]
    pub fn apply(&self, p: [f64; 3]) -> [f64; 3] {
        let d = self.displacement(p);
        [p[0] + d[0], p[1] + d[1], p[2] + d[2]]
    }

    /// Solve `E(x) = y` by the fixed-point iteration `x ← y − D(x)`, which contracts because every
    /// control displacement is below 0.4 δ. Returns `x` and the residual `|E(x) − y|` in mm.
    pub fn invert_point(&self, y: [f64; 3], tol_mm: f64, max_iter: usize) -> ([f64; 3], f64) {
        let mut x = y;
        let mut residual = f64::INFINITY;
        for _ in 0..max_iter {
            let d = self.displacement(x);
            let e = [x[0] + d[0] - y[0], x[1] + d[1] - y[1], x[2] + d[2] - y[2]];
            residual = (e[0] * e[0] + e[1] * e[1] + e[2] * e[2]).sqrt();
            if residual <= tol_mm {
                break;
            }
            x = [y[0] - d[0], y[1] - d[1], y[2] - d[2]];
        }
        (x, residual)
    }

    /// Dense displacement on every voxel centre of `g` (i-fastest), computed separably: the B-spline
    /// weights of each voxel row, column and slice are computed once. `g` must share the grid's axes
    /// (any origin and spacing).
    pub fn dense(&self, g: &Geometry) -> Vec<[f32; 3]> {
        use rayon::prelude::*;
        let [nx, ny, nz] = g.shape;
        // Grid coordinate of voxel index n along axis a: u = (offset_a + n·s_a)/δ, where offset_a is
        // the voxel-0 position relative to the grid origin along axis a.
        let o = self.grid.grid_coords(g.origin);
        let axis_supports = |a: usize, n: usize| -> Vec<(usize, [f64; 4])> {
            (0..n).map(|t| self.grid.weights(o[a] + t as f64 * g.spacing[a] / self.grid.spacing, a)).collect()
        };
        let (sx, sy, sz) = (axis_supports(0, nx), axis_supports(1, ny), axis_supports(2, nz));
        let mut out = vec![[0f32; 3]; nx * ny * nz];
        out.par_chunks_mut(nx * ny).enumerate().for_each(|(k, slice)| {
            let (k0, wz) = sz[k];
            for j in 0..ny {
                let (j0, wy) = sy[j];
                // Contract z and y first: 4 coefficients per x control column.
                let mut col = vec![[0f64; 3]; self.grid.dims[0]];
                for (c, wzc) in wz.iter().enumerate() {
                    for (b, wyb) in wy.iter().enumerate() {
                        let w = wzc * wyb;
                        let row = self.grid.index(0, j0 + b, k0 + c);
                        for (i, acc) in col.iter_mut().enumerate() {
                            let q = &self.coefficients[row + i];
                            acc[0] += w * q[0];
                            acc[1] += w * q[1];
                            acc[2] += w * q[2];
                        }
                    }
                }
                for i in 0..nx {
                    let (i0, wx) = sx[i];
                    let mut d = [0f64; 3];
                    for (a, wxa) in wx.iter().enumerate() {
                        let q = &col[i0 + a];
                        d[0] += wxa * q[0];
                        d[1] += wxa * q[1];
                        d[2] += wxa * q[2];
                    }
                    slice[i + nx * j] = [d[0] as f32, d[1] as f32, d[2] as f32];
                }
            }
        });
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn grid() -> (Geometry, ControlGrid) {
        let g = Geometry::new([20, 16, 6], [1.0, 1.0, 5.0], [-10.0, 4.0, 2.0]).unwrap();
        let cg = ControlGrid::covering(&g, 8.0);
        (g, cg)
    }

    /// The next of a linear congruential sequence, uniform in [0, 1).
    fn unit(s: &mut u64) -> f64 {
        *s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        (*s >> 11) as f64 / (1u64 << 53) as f64
    }

    fn random_ffd(cg: ControlGrid, amp: f64) -> BSplineFfd {
        let mut s = 12345u64;
        let mut rnd = || unit(&mut s) * 2.0 - 1.0;
        let n = cg.len();
        BSplineFfd {
            grid: cg,
            coefficients: (0..n).map(|_| [amp * rnd(), amp * rnd(), amp * rnd()]).collect(),
        }
    }

    #[test]
    fn basis_is_partition_of_unity_and_derivative_sums_to_zero() {
        for t in [0.0, 0.2, 0.5, 0.9, 1.0] {
            let w = bspline_weights(t);
            assert!((w.iter().sum::<f64>() - 1.0).abs() < 1e-14);
            assert!(bspline_derivatives(t).iter().sum::<f64>().abs() < 1e-14);
        }
        assert!((bspline_weights(0.0)[1] - 4.0 / 6.0).abs() < 1e-15);
    }

    #[test]
    fn grid_covers_image_with_cubic_support() {
        let (g, cg) = grid();
        // 19 mm / 8 → 3 tiles, 15/8 → 2, 25/8 → 4; plus 3.
        assert_eq!(cg.dims, [6, 5, 7]);
        let u = cg.grid_coords(g.origin);
        assert!((u[0] - 1.0).abs() < 1e-12 && (u[1] - 1.0).abs() < 1e-12 && (u[2] - 1.0).abs() < 1e-12);
        let last = cg.grid_coords(g.index_to_world([19.0, 15.0, 5.0]));
        for (a, l) in last.iter().enumerate() {
            assert!(*l <= (cg.dims[a] - 2) as f64 + 1e-9);
        }
        assert_eq!(cg.edges().len(), 5 * 5 * 7 + 6 * 4 * 7 + 6 * 5 * 6);
    }

    #[test]
    fn constant_coefficients_give_a_translation() {
        let (g, cg) = grid();
        let n = cg.len();
        let ffd = BSplineFfd { grid: cg, coefficients: vec![[1.5, -2.0, 0.25]; n] };
        for p in [g.origin, g.center(), g.index_to_world([19.0, 15.0, 5.0])] {
            let d = ffd.displacement(p);
            assert!((d[0] - 1.5).abs() < 1e-12 && (d[1] + 2.0).abs() < 1e-12 && (d[2] - 0.25).abs() < 1e-12);
        }
    }

    #[test]
    fn linear_coefficients_reproduce_a_linear_field_and_its_gradient() {
        // Cubic B-splines reproduce linear functions: coefficients sampled from A·x give D(x) = A·x.
        let (g, cg) = grid();
        let a = [[0.01, 0.02, 0.0], [0.0, -0.03, 0.01], [0.02, 0.0, 0.015]];
        let mut coefficients = Vec::new();
        for k in 0..cg.dims[2] {
            for j in 0..cg.dims[1] {
                for i in 0..cg.dims[0] {
                    let p = cg.position(i, j, k);
                    coefficients.push([0, 1, 2].map(|r| a[r][0] * p[0] + a[r][1] * p[1] + a[r][2] * p[2]));
                }
            }
        }
        let ffd = BSplineFfd { grid: cg, coefficients };
        for p in [g.index_to_world([7.3, 3.9, 2.6]), g.index_to_world([19.0, 15.0, 5.0]), g.origin] {
            let (d, grad) = ffd.displacement_and_gradient(p);
            for r in 0..3 {
                let want = a[r][0] * p[0] + a[r][1] * p[1] + a[r][2] * p[2];
                assert!((d[r] - want).abs() < 1e-10);
                for c in 0..3 {
                    assert!((grad[r][c] - a[r][c]).abs() < 1e-12);
                }
            }
        }
    }

    #[test]
    fn gradient_matches_finite_differences_on_oblique_grid() {
        let a = 20f64.to_radians();
        let dir = [[a.cos(), -a.sin(), 0.0], [a.sin(), a.cos(), 0.0], [0.0, 0.0, 1.0]];
        let g = Geometry::with_direction([12, 12, 5], [1.5, 1.5, 4.0], [3.0, -7.0, 1.0], dir).unwrap();
        let ffd = random_ffd(ControlGrid::covering(&g, 6.0), 2.0);
        let p = g.index_to_world([5.2, 6.7, 2.1]);
        let (_, grad) = ffd.displacement_and_gradient(p);
        let h = 1e-5;
        for c in 0..3 {
            let mut pp = p;
            let mut pm = p;
            pp[c] += h;
            pm[c] -= h;
            let (dp, dm) = (ffd.displacement(pp), ffd.displacement(pm));
            for r in 0..3 {
                let fd = (dp[r] - dm[r]) / (2.0 * h);
                assert!((fd - grad[r][c]).abs() < 1e-6, "{fd} vs {}", grad[r][c]);
            }
        }
    }

    #[test]
    fn dense_matches_pointwise_and_inverse_converges() {
        let (g, cg) = grid();
        let ffd = random_ffd(cg, 0.4 * 8.0 * 0.9);
        let dense = ffd.dense(&g);
        for (i, j, k) in [(0, 0, 0), (7, 3, 2), (19, 15, 5), (11, 8, 4)] {
            let p = g.index_to_world([i as f64, j as f64, k as f64]);
            let d = ffd.displacement(p);
            let q = dense[g.offset(i, j, k)];
            for r in 0..3 {
                assert!((d[r] - q[r] as f64).abs() < 1e-5);
            }
            let y = ffd.apply(p);
            let (x, res) = ffd.invert_point(y, 1e-9, 200);
            assert!(res < 1e-9);
            assert!((x[0] - p[0]).abs() < 1e-8 && (x[1] - p[1]).abs() < 1e-8 && (x[2] - p[2]).abs() < 1e-8);
        }
    }

    #[test]
    fn a_decaying_grid_equals_the_clamped_one_inside_and_vanishes_far_beyond() {
        let (g, cg) = grid();
        let clamp = random_ffd(cg.clone().with_beyond(Beyond::Clamp), 2.0);
        let decay = BSplineFfd { grid: cg.with_beyond(Beyond::Decay), ..clamp.clone() };
        for p in
            [g.origin, g.center(), g.index_to_world([19.0, 15.0, 5.0]), g.index_to_world([3.3, 9.1, 0.4])]
        {
            let (a, b) = (clamp.displacement_and_gradient(p), decay.displacement_and_gradient(p));
            for r in 0..3 {
                assert!((a.0[r] - b.0[r]).abs() < 1e-12);
                for c in 0..3 {
                    assert!((a.1[r][c] - b.1[r][c]).abs() < 1e-12);
                }
            }
        }
        // Three control spacings (24 mm) beyond the support there is no control point left.
        for p in
            [g.index_to_world([-25.0, 5.0, 2.0]), g.index_to_world([5.0, 40.0, 2.0]), [1e9, 0.0, f64::NAN]]
        {
            assert_eq!(decay.displacement(p), [0.0; 3]);
        }
        // Beyond the support the clamped grid is constant along the axis; the decaying one is not.
        let (q1, q2) = (g.index_to_world([-4.0, 7.0, 2.0]), g.index_to_world([-9.0, 7.0, 2.0]));
        assert_eq!(clamp.displacement(q1), clamp.displacement(q2));
        assert_ne!(decay.displacement(q1), decay.displacement(q2));
    }

    #[test]
    fn an_extended_grid_equals_the_clamped_one_inside_and_is_constant_two_spacings_beyond() {
        let (g, cg) = grid();
        let clamp = random_ffd(cg.clone().with_beyond(Beyond::Clamp), 2.0);
        let extend = BSplineFfd { grid: cg.with_beyond(Beyond::Extend), ..clamp.clone() };
        for p in
            [g.origin, g.center(), g.index_to_world([19.0, 15.0, 5.0]), g.index_to_world([3.3, 9.1, 0.4])]
        {
            let (a, b) = (clamp.displacement_and_gradient(p), extend.displacement_and_gradient(p));
            for r in 0..3 {
                assert!((a.0[r] - b.0[r]).abs() < 1e-12);
                for c in 0..3 {
                    assert!((a.1[r][c] - b.1[r][c]).abs() < 1e-12);
                }
            }
        }
        // δ = 8 mm, the support starts at voxel 0 (u = 1): from u < −1 (16 mm before) every tap is
        // the border control point, so the displacement is constant along the axis there and the
        // gradient along it zero; between the two it still changes.
        let (q1, q2) = (g.index_to_world([-20.0, 7.0, 2.0]), g.index_to_world([-60.0, 7.0, 2.0]));
        let (d1, d2) = (extend.displacement(q1), extend.displacement(q2));
        assert_eq!(d1, d2);
        assert!(extend.displacement_and_gradient(q1).1.iter().all(|row| row[0].abs() < 1e-12));
        assert_ne!(extend.displacement(g.index_to_world([-6.0, 7.0, 2.0])), d1);
        // Far beyond a corner: the corner control point's displacement (within the 0.4·δ bound).
        let far = extend.displacement(g.index_to_world([-1e6, -1e6, -1e6]));
        let corner = extend.coefficients[0];
        assert!((0..3).all(|r| (far[r] - corner[r]).abs() < 1e-12), "{far:?} vs {corner:?}");
    }

    #[test]
    fn decaying_and_extended_grids_are_smooth_across_their_support_faces() {
        for beyond in [Beyond::Decay, Beyond::Extend] {
            smooth_across_the_support_faces(beyond);
        }
    }

    fn smooth_across_the_support_faces(beyond: Beyond) {
        // Finite differences of the displacement match the analytic gradient everywhere along a
        // line that leaves the grid on both sides (no kink), and the dense evaluation agrees.
        let (g, cg) = grid();
        let ffd = BSplineFfd { grid: cg.clone().with_beyond(beyond), ..random_ffd(cg, 2.0) };
        let h = 1e-5;
        for s in 0..=60 {
            let p = g.index_to_world([-30.0 + s as f64 * 1.3, 7.3, 2.2]);
            let (_, grad) = ffd.displacement_and_gradient(p);
            let (mut pp, mut pm) = (p, p);
            pp[0] += h;
            pm[0] -= h;
            let (dp, dm) = (ffd.displacement(pp), ffd.displacement(pm));
            for r in 0..3 {
                let fd = (dp[r] - dm[r]) / (2.0 * h);
                assert!((fd - grad[r][0]).abs() < 1e-6, "{beyond:?} at {s}: {fd} vs {}", grad[r][0]);
            }
        }
        let wide = Geometry::new([60, 40, 12], [1.0, 1.0, 5.0], [-30.0, -8.0, -18.0]).unwrap();
        let dense = ffd.dense(&wide);
        for (i, j, k) in [(0, 0, 0), (5, 30, 11), (59, 39, 0), (31, 17, 6)] {
            let d = ffd.displacement(wide.index_to_world([i as f64, j as f64, k as f64]));
            let q = dense[wide.offset(i, j, k)];
            for r in 0..3 {
                assert!((d[r] - q[r] as f64).abs() < 1e-5);
            }
        }
    }

    /// A rotation about all three axes (every direction cosine non-zero), as a matrix and as the
    /// row-major direction of a grid.
    fn oblique() -> (nalgebra::Matrix3<f64>, [[f64; 3]; 3]) {
        let r = nalgebra::Rotation3::from_euler_angles(0.3, -0.2, 0.5).into_inner();
        (r, [0, 1, 2].map(|row| [0, 1, 2].map(|col| r[(row, col)])))
    }

    /// On an oblique grid (every direction cosine non-zero) a control point sits at
    /// `origin + δ · D · (i, j, k)`, computed here with nalgebra, and `grid_coords` maps it back.
    #[test]
    fn control_points_of_an_oblique_grid_are_where_its_directions_put_them() {
        let (_, mut cg) = grid();
        let (r, dir) = oblique();
        cg.direction = dir;
        for (i, j, k) in [(0, 0, 0), (1, 2, 3), (4, 0, 2), (2, 3, 1)] {
            let want = nalgebra::Vector3::from(cg.origin)
                + r * nalgebra::Vector3::new(i as f64, j as f64, k as f64) * cg.spacing;
            let got = cg.position(i, j, k);
            let back = cg.grid_coords(got);
            for a in 0..3 {
                assert!((got[a] - want[a]).abs() < 1e-12, "({i}, {j}, {k}): {got:?} vs {want:?}");
                assert!((back[a] - [i, j, k][a] as f64).abs() < 1e-12, "({i}, {j}, {k}) -> {back:?}");
            }
        }
    }

    /// The grid covering an image: ⌈extent/δ⌉ tiles per axis (an exact multiple adds none) plus 3,
    /// its first control point one δ before voxel 0 along each of the image's axes, so its last one
    /// at voxel 0 + δ·(tiles + 1).
    #[test]
    fn the_covering_grid_has_its_tiles_and_starts_one_spacing_before_the_image() {
        // Extents 10, 10 and 8 mm; δ = 5: 2, 2 and ⌈1.6⌉ = 2 tiles.
        let (shape, spacing, origin) = ([11, 21, 5], [1.0, 0.5, 2.0], [1.0, 2.0, 3.0]);
        let cg = ControlGrid::covering(&Geometry::new(shape, spacing, origin).unwrap(), 5.0);
        assert_eq!(cg.dims, [5, 5, 5]);
        assert_eq!(cg.origin, [-4.0, -3.0, -2.0]);
        assert_eq!(cg.position(4, 4, 4), [16.0, 17.0, 18.0]);
        assert!(!cg.is_empty() && cg.len() == 125);
        assert!(ControlGrid { dims: [5, 0, 5], ..cg.clone() }.is_empty());
        let (r, dir) = oblique();
        let oc = ControlGrid::covering(&Geometry::with_direction(shape, spacing, origin, dir).unwrap(), 5.0);
        let want = nalgebra::Vector3::from(origin) - r * nalgebra::Vector3::new(5.0, 5.0, 5.0);
        assert_eq!(oc.dims, [5, 5, 5]);
        for a in 0..3 {
            assert!((oc.origin[a] - want[a]).abs() < 1e-12, "{:?} vs {want:?}", oc.origin);
        }
    }

    /// The centred cubic B-spline `B(x)` and `B'(x)`: control point i weighs `B(u − i)` at grid
    /// coordinate u.
    fn kernel(x: f64) -> (f64, f64) {
        let (a, s) = (x.abs(), x.signum());
        if a < 1.0 {
            (2.0 / 3.0 - a * a + a * a * a / 2.0, s * (1.5 * a * a - 2.0 * a))
        } else if a < 2.0 {
            ((2.0 - a).powi(3) / 6.0, -s * (2.0 - a).powi(2) / 2.0)
        } else {
            (0.0, 0.0)
        }
    }

    /// The control points along an axis of `n` that weigh on grid coordinate `u` under `beyond`,
    /// each with its weight and the weight's derivative, from the rules' definitions: the
    /// coordinate clamped to the support `[1, n − 2]` (constant beyond it), control points beyond
    /// the grid zero, or the border control points replicated.
    fn taps(u: f64, n: usize, beyond: Beyond) -> Vec<(usize, f64, f64)> {
        let top = (n - 2) as f64;
        let (u, flat) = match beyond {
            Beyond::Clamp => (u.clamp(1.0, top), !(1.0..=top).contains(&u)),
            Beyond::Decay | Beyond::Extend => (u, false),
        };
        let mut out = Vec::new();
        for i in (u.floor() as i64 - 2)..=(u.floor() as i64 + 2) {
            let (w, dw) = kernel(u - i as f64);
            let index = match beyond {
                Beyond::Extend => i.clamp(0, n as i64 - 1),
                _ if (0..n as i64).contains(&i) => i,
                _ => continue,
            };
            out.push((index as usize, w, if flat { 0.0 } else { dw }));
        }
        out
    }

    /// `D(p)` and `∇D(p)` (LPS) as sums over the control points of [`taps`]: `∇D = G·Dᵀ/δ` with `G`
    /// the derivative along the grid axes, since `u = Dᵀ(p − origin)/δ`.
    fn by_definition(ffd: &BSplineFfd, p: [f64; 3]) -> ([f64; 3], nalgebra::Matrix3<f64>) {
        let cg = &ffd.grid;
        let u = cg.grid_coords(p);
        let [tx, ty, tz] = [0, 1, 2].map(|a| taps(u[a], cg.dims[a], cg.beyond));
        let (mut d, mut g) = ([0.0; 3], nalgebra::Matrix3::<f64>::zeros());
        for &(k, wz, dz) in &tz {
            for &(j, wy, dy) in &ty {
                for &(i, wx, dx) in &tx {
                    let q = ffd.coefficients[cg.index(i, j, k)];
                    for r in 0..3 {
                        d[r] += wx * wy * wz * q[r];
                        g[(r, 0)] += dx * wy * wz * q[r];
                        g[(r, 1)] += wx * dy * wz * q[r];
                        g[(r, 2)] += wx * wy * dz * q[r];
                    }
                }
            }
        }
        let dir = nalgebra::Matrix3::from_fn(|r, c| cg.direction[r][c]);
        (d, g * dir.transpose() / cg.spacing)
    }

    fn assert_by_definition(ffd: &BSplineFfd, p: [f64; 3]) {
        let (want, want_grad) = by_definition(ffd, p);
        let (d, grad) = ffd.displacement_and_gradient(p);
        let plain = ffd.displacement(p);
        let beyond = ffd.grid.beyond;
        for r in 0..3 {
            assert!((d[r] - want[r]).abs() < 1e-12, "{beyond:?} at {p:?}: {d:?} vs {want:?}");
            assert!((plain[r] - want[r]).abs() < 1e-12, "{beyond:?} at {p:?}: {plain:?} vs {want:?}");
            for c in 0..3 {
                let w = want_grad[(r, c)];
                assert!((grad[r][c] - w).abs() < 1e-12, "{beyond:?} at {p:?}: ∇D {grad:?} vs {want_grad}");
            }
        }
    }

    /// Every rule, inside the support and up to three spacings beyond it on both sides, on an
    /// oblique grid and on a grid whose support faces fall exactly on voxels: the displacement and
    /// its gradient are the sums of centred cubic B-spline kernels over the control points
    /// ([`by_definition`]), and a clamped grid's gradient along an axis is zero beyond its support.
    #[test]
    fn every_beyond_rule_is_a_sum_of_centred_kernels_over_its_control_points() {
        let (r, dir) = oblique();
        let g = Geometry::with_direction([20, 16, 6], [1.0, 1.0, 5.0], [-10.0, 4.0, 2.0], dir).unwrap();
        let tilted = ControlGrid::covering(&g, 8.0);
        let mut s = 7u64;
        let mut rnd = move || unit(&mut s);
        // δ = 4 mm over 8 mm from the origin: u = 1 + (p + 0)/4, the faces u = 1 and 3 at 0 and 8 mm.
        let exact = ControlGrid::covering(&Geometry::new([9, 9, 9], [1.0; 3], [0.0; 3]).unwrap(), 4.0);
        assert_eq!((exact.dims, exact.origin), ([5; 3], [-4.0; 3]));
        let at = [-9.0, -6.0, -4.5, 0.0, 3.0, 8.0, 9.5, 13.0, 17.5];
        for beyond in [Beyond::Clamp, Beyond::Decay, Beyond::Extend] {
            let ffd = random_ffd(tilted.clone().with_beyond(beyond), 2.0);
            for _ in 0..400 {
                let u =
                    nalgebra::Vector3::from([0, 1, 2].map(|a| rnd() * (tilted.dims[a] as f64 + 6.0) - 3.0));
                let p = nalgebra::Vector3::from(tilted.origin) + r * u * tilted.spacing;
                assert_by_definition(&ffd, p.into());
            }
            let ffd = random_ffd(exact.clone().with_beyond(beyond), 2.0);
            for (x, y, z) in at.iter().flat_map(|&x| at.iter().flat_map(move |&y| at.map(|z| (x, y, z)))) {
                assert_by_definition(&ffd, [x, y, z]);
            }
        }
    }

    /// A point with a NaN coordinate (NaN along every grid axis, as 0·NaN is NaN) is taken as far
    /// below the grid's corner under every rule: the corner's displacement, or none under Decay.
    /// On an extended (covering) grid such a point once indexed past the B-spline window.
    #[test]
    fn a_nan_point_is_far_below_the_grid() {
        let (g, cg) = grid();
        for beyond in [Beyond::Clamp, Beyond::Decay, Beyond::Extend] {
            let ffd = random_ffd(cg.clone().with_beyond(beyond), 2.0);
            let far = ffd.displacement_and_gradient([-1e9; 3]);
            for a in 0..3 {
                let mut nan = g.center();
                nan[a] = f64::NAN;
                assert_eq!(ffd.displacement(nan), far.0, "{beyond:?} along {a}");
                assert_eq!(ffd.displacement_and_gradient(nan), far, "{beyond:?} along {a}");
            }
        }
        let extend = random_ffd(cg.with_beyond(Beyond::Extend), 2.0);
        let (d, corner) = (extend.displacement([f64::NAN; 3]), extend.coefficients[0]);
        assert!((0..3).all(|r| (d[r] - corner[r]).abs() < 1e-12), "{d:?} vs {corner:?}");
    }

    /// Each control point is joined to its next neighbour along each axis, once, lower index first.
    #[test]
    fn the_grid_edges_join_each_control_point_to_its_next_neighbours_once() {
        let (_, cg) = grid();
        let [nx, ny, _] = cg.dims;
        let ijk = |p: usize| [p % nx, p / nx % ny, p / (nx * ny)];
        let mut want = Vec::new();
        for p in 0..cg.len() {
            for q in p + 1..cg.len() {
                let (a, b) = (ijk(p), ijk(q));
                let steps: usize = (0..3).map(|x| a[x].abs_diff(b[x])).sum();
                if steps == 1 {
                    want.push([p as u32, q as u32]);
                }
            }
        }
        let mut got = cg.edges();
        got.sort();
        assert_eq!(got, want);
    }

    #[test]
    fn the_largest_coefficient_is_the_longest_control_displacement() {
        let (_, cg) = grid();
        let mut ffd = BSplineFfd::zero(cg);
        assert_eq!(ffd.max_coefficient(), 0.0);
        ffd.coefficients[17] = [3.0, -4.0, 0.0];
        ffd.coefficients[40] = [-2.0, 2.0, -1.0];
        assert_eq!(ffd.max_coefficient(), 5.0);
        // Each component counts: the longest is now one mostly along z, √(1 + 4 + 36).
        ffd.coefficients[41] = [1.0, -2.0, 6.0];
        assert_eq!(ffd.max_coefficient(), 41f64.sqrt());
    }

    /// The separable dense evaluation on a lattice with its own origin and spacing, sharing the
    /// oblique grid's axes: every voxel equals the pointwise displacement (f32).
    #[test]
    fn dense_on_an_oblique_lattice_of_its_own_equals_the_pointwise_displacement() {
        let (_, dir) = oblique();
        let g = Geometry::with_direction([20, 16, 6], [1.0, 1.0, 5.0], [-10.0, 4.0, 2.0], dir).unwrap();
        for beyond in [Beyond::Clamp, Beyond::Decay, Beyond::Extend] {
            let ffd = random_ffd(ControlGrid::covering(&g, 8.0).with_beyond(beyond), 3.0);
            let lattice = Geometry::with_direction(
                [13, 11, 9],
                [2.5, 3.0, 4.5],
                g.index_to_world([-6.3, -4.1, -2.2]),
                dir,
            )
            .unwrap();
            let dense = ffd.dense(&lattice);
            assert_eq!(dense.len(), 13 * 11 * 9);
            for k in 0..9 {
                for j in 0..11 {
                    for i in 0..13 {
                        let d = ffd.displacement(lattice.index_to_world([i as f64, j as f64, k as f64]));
                        let q = dense[lattice.offset(i, j, k)];
                        assert!(
                            (0..3).all(|r| (d[r] - q[r] as f64).abs() < 1e-5),
                            "{beyond:?} ({i}, {j}, {k})"
                        );
                    }
                }
            }
        }
    }

    /// The inverse: no iteration returns the point itself with an infinite residual; otherwise the
    /// residual is `|E(x) − y|` of the `x` returned, and the iteration stops once it is within
    /// the tolerance.
    #[test]
    fn invert_point_reports_the_residual_of_what_it_returns() {
        let (g, cg) = grid();
        let ffd = random_ffd(cg, 0.4 * 8.0 * 0.9);
        let y = ffd.apply(g.index_to_world([7.3, 3.9, 2.6]));
        assert_eq!(ffd.invert_point(y, 1e-9, 0), (y, f64::INFINITY));
        for tol in [1e-2, 1e-6, 1e-10] {
            let (x, res) = ffd.invert_point(y, tol, 200);
            let e = ffd.apply(x);
            let want = ((e[0] - y[0]).powi(2) + (e[1] - y[1]).powi(2) + (e[2] - y[2]).powi(2)).sqrt();
            assert!(res <= tol && (res - want).abs() < 1e-15, "{tol}: {res} vs {want}");
        }
    }
}
