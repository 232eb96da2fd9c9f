//! The non-rigid part of a [`Transform`] packed for evaluation at millions of points (the dense
//! outputs): each elementary grid's coefficients as `f32` in four lanes (x, y, z, 0), so that a
//! row of four control points is one short vector sum, and the world → grid map folded into one
//! affine per grid.
//!
//! The same B-spline as [`BSplineFfd::displacement`] (the same weights, beyond-support rules and
//! composition order); only the coefficient sums run in `f32`, whose rounding (about 1e-7 of the
//! displacement, micrometres below a millimetre of motion) is far below the dense outputs'
//! tolerance ([`super::dense::DENSE_TOLERANCE_MM`]) and the `f32` they are written in.

use super::ffd::{BSplineFfd, Beyond, ControlGrid};
use super::transform::Transform;

/// One elementary transform, packed.
struct PackedFfd {
    grid: ControlGrid,
    /// Grid coordinates `u_a = Σ_r to_grid[a][r] · p_r + offset[a]`.
    to_grid: [[f64; 3]; 3],
    offset: [f64; 3],
    coefficients: Vec<[f32; 4]>,
    /// Tiles of the support along each axis (`dims − 3`): grid coordinates in `[1, tiles + 1)`
    /// are inside it, where every beyond rule is the plain B-spline.
    tiles: [f64; 3],
    /// Linear-index steps along j and k.
    steps: [usize; 2],
    /// Whether the CPU runs the AVX2 + FMA sums ([`avx2::taps`]).
    avx2: bool,
}

impl PackedFfd {
    fn new(e: &BSplineFfd) -> Self {
        let g = &e.grid;
        let inv = 1.0 / g.spacing;
        let d = &g.direction;
        let to_grid = [0, 1, 2].map(|a| [d[0][a] * inv, d[1][a] * inv, d[2][a] * inv]);
        let offset = [0, 1, 2].map(|a| -(0..3).map(|r| to_grid[a][r] * g.origin[r]).sum::<f64>());
        let coefficients =
            e.coefficients.iter().map(|c| [c[0] as f32, c[1] as f32, c[2] as f32, 0.0]).collect();
        let tiles = [0, 1, 2].map(|a| (g.dims[a] - 3) as f64);
        let steps = [g.dims[0], g.dims[0] * g.dims[1]];
        #[cfg(target_arch = "x86_64")]
        let avx2 = std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma");
        #[cfg(not(target_arch = "x86_64"))]
        let avx2 = false;
        Self { grid: g.clone(), to_grid, offset, coefficients, tiles, steps, avx2 }
    }

    /// `D(p)`; with `SIMD` the sums inside the support run in [`avx2::taps`] (callers: only from
    /// code compiled for AVX2 + FMA on a CPU that has them, i.e. [`avx2::apply_grid`]).
    #[inline(always)]
    fn displacement<const SIMD: bool>(&self, p: [f64; 3]) -> [f64; 3] {
        let u = self.grid_coordinates(p);
        if self.is_inside(u) {
            self.inside::<SIMD>(u)
        } else if self.grid.beyond == Beyond::Extend {
            self.extended(u)
        } else {
            self.beyond(u)
        }
    }

    /// Grid coordinates of a point.
    #[inline(always)]
    fn grid_coordinates(&self, p: [f64; 3]) -> [f64; 3] {
        let (m, o) = (&self.to_grid, &self.offset);
        [
            m[0][0] * p[0] + m[0][1] * p[1] + m[0][2] * p[2] + o[0],
            m[1][0] * p[0] + m[1][1] * p[1] + m[1][2] * p[2] + o[1],
            m[2][0] * p[0] + m[2][1] * p[1] + m[2][2] * p[2] + o[2],
        ]
    }

    /// Whether grid coordinates `u` lie inside the support, where the plain B-spline applies.
    #[inline(always)]
    fn is_inside(&self, u: [f64; 3]) -> bool {
        let t = &self.tiles;
        u[0] >= 1.0
            && u[0] < t[0] + 1.0
            && u[1] >= 1.0
            && u[1] < t[1] + 1.0
            && u[2] >= 1.0
            && u[2] < t[2] + 1.0
    }

    /// Beyond the support of an extended grid: every control index clamped to the grid. Taps that
    /// clamp to the same control point are merged, so a point beyond the support along an axis
    /// (two spacings or more) has one tap there: beyond along all three axes, one coefficient.
    #[inline]
    fn extended(&self, u: [f64; 3]) -> [f64; 3] {
        let axis = |a: usize| -> ([usize; 4], [f32; 4], usize) {
            let n = self.grid.dims[a] as isize;
            // A coordinate far outside (±∞ too) behaves as two spacings beyond the nearest face,
            // where every tap is the border control point; NaN as far below (ControlGrid's rule).
            let v = if u[a].is_nan() { -2.0 } else { u[a].clamp(-2.0, n as f64 + 1.0) };
            let f = v.floor();
            let w = bspline_weights_f32((v - f) as f32);
            let (mut idx, mut wt, mut len) = ([0usize; 4], [0f32; 4], 0usize);
            for (q, wq) in w.iter().enumerate() {
                let i = (f as isize - 1 + q as isize).clamp(0, n - 1) as usize;
                if len > 0 && idx[len - 1] == i {
                    wt[len - 1] += wq;
                } else {
                    idx[len] = i;
                    wt[len] = *wq;
                    len += 1;
                }
            }
            (idx, wt, len)
        };
        let ((ix, wx, nx), (iy, wy, ny), (iz, wz, nz)) = (axis(0), axis(1), axis(2));
        let mut acc = [0f32; 4];
        for c in 0..nz {
            for b in 0..ny {
                let row = iy[b] * self.steps[0] + iz[c] * self.steps[1];
                let w = wz[c] * wy[b];
                for a in 0..nx {
                    lanes_add(&mut acc, w * wx[a], &self.coefficients[row + ix[a]]);
                }
            }
        }
        [acc[0] as f64, acc[1] as f64, acc[2] as f64]
    }

    /// Inside the support: the plain B-spline, the weights in `f32`, one bounds check per row of
    /// four control points.
    #[inline(always)]
    fn inside<const SIMD: bool>(&self, u: [f64; 3]) -> [f64; 3] {
        // The casts truncate, the floor of these positive coordinates.
        let (i, j, k) = (u[0] as usize, u[1] as usize, u[2] as usize);
        let wx = bspline_weights_f32((u[0] - i as f64) as f32);
        let wy = bspline_weights_f32((u[1] - j as f64) as f32);
        let wz = bspline_weights_f32((u[2] - k as f64) as f32);
        self.inside_sum::<SIMD>([i, j, k], wx, wy, wz)
    }

    /// The sum of [`Self::inside`] for the cell `[i, j, k]` (the floors of the grid coordinates) and the
    /// weights along each axis.
    #[inline(always)]
    fn inside_sum<const SIMD: bool>(
        &self,
        [i, j, k]: [usize; 3],
        wx: [f32; 4],
        wy: [f32; 4],
        wz: [f32; 4],
    ) -> [f64; 3] {
        let base = (i - 1) + self.steps[0] * (j - 1) + self.steps[1] * (k - 1);
        #[cfg(target_arch = "x86_64")]
        if SIMD && base + 3 * (self.steps[0] + self.steps[1]) + 4 <= self.coefficients.len() {
            // SAFETY: `SIMD` is only set by `avx2::apply_grid`, which runs on a CPU with AVX2 and
            // FMA; the 4×4 rows of four control points at `base` lie in `coefficients` (checked
            // just above).
            let acc = unsafe { avx2::taps(&self.coefficients, base, self.steps, wx, wy, wz) };
            return [acc[0] as f64, acc[1] as f64, acc[2] as f64];
        }
        let mut acc = [0f32; 4];
        for (c, wzc) in wz.iter().enumerate() {
            for (b, wyb) in wy.iter().enumerate() {
                let row = base + b * self.steps[0] + c * self.steps[1];
                let Some(r) = self.coefficients.get(row..row + 4) else { continue };
                let mut s = [0f32; 4];
                lanes_add(&mut s, wx[0], &r[0]);
                lanes_add(&mut s, wx[1], &r[1]);
                lanes_add(&mut s, wx[2], &r[2]);
                lanes_add(&mut s, wx[3], &r[3]);
                lanes_add(&mut acc, wzc * wyb, &s);
            }
        }
        [acc[0] as f64, acc[1] as f64, acc[2] as f64]
    }

    /// Anywhere: the grid's own weights and beyond-support rule.
    fn beyond(&self, u: [f64; 3]) -> [f64; 3] {
        if !self.grid.supports(u) {
            return [0.0; 3];
        }
        let (i0, wx) = self.grid.weights(u[0], 0);
        let (j0, wy) = self.grid.weights(u[1], 1);
        let (k0, wz) = self.grid.weights(u[2], 2);
        let wx = wx.map(|w| w as f32);
        let mut acc = [0f32; 4];
        for (c, wzc) in wz.iter().enumerate() {
            for (b, wyb) in wy.iter().enumerate() {
                let row = self.grid.index(i0, j0 + b, k0 + c);
                let Some(r) = self.coefficients.get(row..row + 4) else { continue };
                let mut s = [0f32; 4];
                for (wa, ra) in wx.iter().zip(r) {
                    for q in 0..4 {
                        s[q] += wa * ra[q];
                    }
                }
                let w = (wzc * wyb) as f32;
                for q in 0..4 {
                    acc[q] += w * s[q];
                }
            }
        }
        [acc[0] as f64, acc[1] as f64, acc[2] as f64]
    }
}

/// `p ← p + D_e(p)` for every point.
#[inline(always)]
fn apply_grid<const SIMD: bool>(e: &PackedFfd, points: &mut [[f64; 3]]) {
    for p in points.iter_mut() {
        let d = e.displacement::<SIMD>(*p);
        *p = [p[0] + d[0], p[1] + d[1], p[2] + d[2]];
    }
}

#[cfg(target_arch = "x86_64")]
mod avx2 {
    use std::arch::x86_64::*;

    /// [`super::apply_grid`] compiled for AVX2 + FMA, the sums in [`taps`] inlined, and the B-spline
    /// weights of eight points at a time computed in the eight lanes of a vector ([`weights8`]: the
    /// same operations in the same order as [`super::bspline_weights_f32`], so the same numbers) when
    /// all eight lie inside the support; other points go one by one.
    ///
    /// # Safety
    /// The CPU supports AVX2 and FMA.
    ///
    /// Plain loops, no closures: whether the compiler inlined the closures here varied from build to
    /// build (the brain's dense field took 20 % longer where it called them).
    #[target_feature(enable = "avx2,fma")]
    #[allow(clippy::needless_range_loop)] // `q` and `a` index several arrays each
    pub(super) unsafe fn apply_grid(e: &super::PackedFfd, points: &mut [[f64; 3]]) {
        let mut blocks = points.chunks_exact_mut(8);
        for block in &mut blocks {
            let mut u = [[0f64; 3]; 8];
            let mut inside = true;
            for q in 0..8 {
                u[q] = e.grid_coordinates(block[q]);
                inside &= e.is_inside(u[q]);
            }
            if !inside {
                super::apply_grid::<true>(e, block);
                continue;
            }
            let mut cell = [[0usize; 3]; 8];
            let mut fraction = [[0f32; 8]; 3];
            for q in 0..8 {
                for a in 0..3 {
                    // The cast truncates, the floor of these positive coordinates.
                    cell[q][a] = u[q][a] as usize;
                    fraction[a][q] = (u[q][a] - cell[q][a] as f64) as f32;
                }
            }
            // SAFETY: the CPU has AVX2 (this function's contract).
            let (wx, wy, wz) =
                unsafe { (weights8(fraction[0]), weights8(fraction[1]), weights8(fraction[2])) };
            for q in 0..8 {
                let d = e.inside_sum::<true>(
                    cell[q],
                    [wx[0][q], wx[1][q], wx[2][q], wx[3][q]],
                    [wy[0][q], wy[1][q], wy[2][q], wy[3][q]],
                    [wz[0][q], wz[1][q], wz[2][q], wz[3][q]],
                );
                let p = &mut block[q];
                *p = [p[0] + d[0], p[1] + d[1], p[2] + d[2]];
            }
        }
        super::apply_grid::<true>(e, blocks.into_remainder());
    }

    /// [`super::bspline_weights_f32`] of eight coordinates, lane by lane: the four weights, each as
    /// eight lanes.
    ///
    /// # Safety
    /// The CPU supports AVX2.
    #[target_feature(enable = "avx2")]
    unsafe fn weights8(t: [f32; 8]) -> [[f32; 8]; 4] {
        // SAFETY: `t` holds eight `f32`.
        let t = unsafe { _mm256_loadu_ps(t.as_ptr()) };
        let c = _mm256_set1_ps;
        let s = _mm256_sub_ps(c(1.0), t);
        let (t2, t3) = (_mm256_mul_ps(t, t), _mm256_mul_ps(_mm256_mul_ps(t, t), t));
        let sixth = c(1.0 / 6.0);
        let w = [
            _mm256_mul_ps(_mm256_mul_ps(_mm256_mul_ps(s, s), s), sixth),
            _mm256_mul_ps(
                _mm256_add_ps(_mm256_sub_ps(_mm256_mul_ps(c(3.0), t3), _mm256_mul_ps(c(6.0), t2)), c(4.0)),
                sixth,
            ),
            _mm256_mul_ps(
                _mm256_add_ps(
                    _mm256_add_ps(
                        _mm256_add_ps(_mm256_mul_ps(c(-3.0), t3), _mm256_mul_ps(c(3.0), t2)),
                        _mm256_mul_ps(c(3.0), t),
                    ),
                    c(1.0),
                ),
                sixth,
            ),
            _mm256_mul_ps(t3, sixth),
        ];
        let mut out = [[0f32; 8]; 4];
        for (o, v) in out.iter_mut().zip(w) {
            // SAFETY: `o` holds eight `f32`.
            unsafe { _mm256_storeu_ps(o.as_mut_ptr(), v) };
        }
        out
    }

    /// The sum of [`super::PackedFfd::inside`] with AVX2 + FMA: each row of four control points
    /// (16 `f32`) is two 8-lane vectors, taps 0–1 and 2–3, so a row costs two loads, a multiply and
    /// three fused multiply-adds; the two halves are added at the end. Two accumulators, alternating
    /// by row, shorten the chain of dependent additions.
    ///
    /// # Safety
    /// The CPU supports AVX2 and FMA, and `base + 3·(steps[0] + steps[1]) + 4 ≤ c.len()`.
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn taps(
        c: &[[f32; 4]],
        base: usize,
        steps: [usize; 2],
        wx: [f32; 4],
        wy: [f32; 4],
        wz: [f32; 4],
    ) -> [f32; 4] {
        let w01 = _mm256_setr_ps(wx[0], wx[0], wx[0], wx[0], wx[1], wx[1], wx[1], wx[1]);
        let w23 = _mm256_setr_ps(wx[2], wx[2], wx[2], wx[2], wx[3], wx[3], wx[3], wx[3]);
        let p = c.as_ptr() as *const f32;
        let mut acc = [_mm256_setzero_ps(); 2];
        for (zc, wzc) in wz.iter().enumerate() {
            for (b, wyb) in wy.iter().enumerate() {
                let row = base + b * steps[0] + zc * steps[1];
                // SAFETY: row + 4 ≤ c.len() (the caller's bound), and a row of four `[f32; 4]` is 16
                // contiguous `f32`.
                let (r01, r23) =
                    unsafe { (_mm256_loadu_ps(p.add(4 * row)), _mm256_loadu_ps(p.add(4 * row + 8))) };
                let s = _mm256_fmadd_ps(r01, w01, _mm256_mul_ps(r23, w23));
                acc[b & 1] = _mm256_fmadd_ps(s, _mm256_set1_ps(wzc * wyb), acc[b & 1]);
            }
        }
        let a = _mm256_add_ps(acc[0], acc[1]);
        let v = _mm_add_ps(_mm256_castps256_ps128(a), _mm256_extractf128_ps::<1>(a));
        let mut out = [0f32; 4];
        // SAFETY: `out` holds four `f32`.
        unsafe { _mm_storeu_ps(out.as_mut_ptr(), v) };
        out
    }
}

/// `acc += w · r`, lane by lane (one short vector multiply-add).
#[inline(always)]
fn lanes_add(acc: &mut [f32; 4], w: f32, r: &[f32; 4]) {
    for q in 0..4 {
        acc[q] += w * r[q];
    }
}

/// [`super::ffd::bspline_weights`] in `f32`.
#[inline]
fn bspline_weights_f32(t: f32) -> [f32; 4] {
    let s = 1.0 - t;
    let (t2, t3) = (t * t, t * t * t);
    const SIXTH: f32 = 1.0 / 6.0;
    [
        s * s * s * SIXTH,
        (3.0 * t3 - 6.0 * t2 + 4.0) * SIXTH,
        (-3.0 * t3 + 3.0 * t2 + 3.0 * t + 1.0) * SIXTH,
        t3 * SIXTH,
    ]
}

/// The non-rigid part `E_1 ∘ … ∘ E_N` of a transform, packed (see the module docs).
pub struct PackedNonrigid {
    /// In the order of application (`E_N` first).
    grids: Vec<PackedFfd>,
}

impl PackedNonrigid {
    /// Pack the elementary transforms of `t`.
    pub fn new(t: &Transform) -> Self {
        Self { grids: t.elementary.iter().rev().map(PackedFfd::new).collect() }
    }

    /// `N(x) − x` (mm) at every voxel of `g`, i fastest.
    pub fn displacement_on(&self, g: &crate::volume::Geometry) -> Vec<[f32; 3]> {
        use rayon::prelude::*;
        let [nx, ny, nz] = g.shape;
        let mut out = vec![[0f32; 3]; nx * ny * nz];
        out.par_chunks_mut(nx * ny).enumerate().for_each(|(k, slice)| {
            let mut row = vec![[0f64; 3]; nx];
            for (j, s) in slice.chunks_mut(nx).enumerate() {
                self.apply_row(g, j, k, 0, &mut row);
                for (i, (o, y)) in s.iter_mut().zip(&row).enumerate() {
                    let x = g.index_to_world([i as f64, j as f64, k as f64]);
                    *o = [(y[0] - x[0]) as f32, (y[1] - x[1]) as f32, (y[2] - x[2]) as f32];
                }
            }
        });
        out
    }

    /// `N` at the voxels `(i0 + n, j, k)` of `g` for `n` in `0..out.len()`, into `out` (mm).
    pub fn apply_row(
        &self,
        g: &crate::volume::Geometry,
        j: usize,
        k: usize,
        i0: usize,
        out: &mut [[f64; 3]],
    ) {
        for (n, p) in out.iter_mut().enumerate() {
            *p = g.index_to_world([(i0 + n) as f64, j as f64, k as f64]);
        }
        self.apply_many(out);
    }

    /// `N(p)` for every point of `points`, in place (mm). The same sums as [`Self::apply`], one
    /// elementary grid over all the points at a time: the points' evaluations are independent, so
    /// the processor overlaps them (one point's composition is a chain of dependent grid
    /// evaluations), and each grid's coefficients stay in cache while the points go through it.
    pub fn apply_many(&self, points: &mut [[f64; 3]]) {
        for e in &self.grids {
            #[cfg(target_arch = "x86_64")]
            if e.avx2 {
                // SAFETY: `avx2` is set only when the CPU has AVX2 and FMA.
                unsafe { avx2::apply_grid(e, points) };
                continue;
            }
            apply_grid::<false>(e, points);
        }
    }

    /// `E_1 ∘ … ∘ E_N (p)` (mm).
    #[inline]
    pub fn apply(&self, p: [f64; 3]) -> [f64; 3] {
        let mut q = [p];
        self.apply_many(&mut q);
        q[0]
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::volume::Geometry;

    #[test]
    fn packed_evaluation_agrees_with_the_transform_inside_and_beyond_every_grid() {
        let dir = [[0.96, -0.2, 0.19], [0.24, 0.95, -0.2], [-0.14, 0.24, 0.96]];
        let g = Geometry::with_direction([40, 36, 12], [0.8, 0.8, 3.0], [-20.0, -18.0, -25.0], dir).unwrap();
        for beyond in [Beyond::Clamp, Beyond::Decay, Beyond::Extend] {
            let mut t = Transform::identity();
            for (c, delta) in [20.0, 10.0, 10.0, 5.0].iter().enumerate() {
                let mut e = crate::registration::transform::tests::wavy_with(
                    &g,
                    *delta,
                    0.35 * delta,
                    c as f64,
                    [0.31, 0.27, 0.15, 0.29],
                );
                e.grid = e.grid.with_beyond(beyond);
                t.elementary.push(e);
            }
            let simd = PackedNonrigid::new(&t);
            // The portable sums too, wherever the CPU would take the AVX2 ones.
            let mut portable = PackedNonrigid::new(&t);
            portable.grids.iter_mut().for_each(|e| e.avx2 = false);
            for (name, packed) in [("cpu's", &simd), ("portable", &portable)] {
                let mut worst = 0f64;
                // From 30 mm before the grid to 30 mm beyond it along a diagonal, through the support.
                for s in 0..=400 {
                    let f = s as f64 / 400.0;
                    let p = [-50.0 + 110.0 * f, -48.0 + 100.0 * f, -55.0 + 120.0 * f];
                    let (a, b) = (t.apply_nonrigid(p), packed.apply(p));
                    worst = worst.max((0..3).map(|r| (a[r] - b[r]).abs()).fold(0.0, f64::max));
                }
                // Not finite: both paths agree (f32 sums, or both NaN) and neither panics.
                for p in [[f64::NAN, 0.0, 0.0], [f64::INFINITY; 3], [f64::NEG_INFINITY, 1e300, 0.0]] {
                    let (a, b) = (t.apply_nonrigid(p), packed.apply(p));
                    let same = (0..3).all(|r| {
                        a[r] == b[r] || (a[r] - b[r]).abs() < 1e-5 || (a[r].is_nan() && b[r].is_nan())
                    });
                    assert!(same, "{beyond:?}, {name} sums at {p:?}: {a:?} vs {b:?}");
                }
                // f32 sums of displacements of a few millimetres: micrometres at most.
                assert!(worst < 1e-5, "{beyond:?}, {name} sums: {worst} mm");
            }
            // Rows of voxels (blocks of eight inside the support, and the rest one by one): the
            // eight-lane weights give the same numbers as the one-point path, to the last bit.
            let (mut many, mut one) = (vec![[0f64; 3]; 37], vec![[0f64; 3]; 37]);
            for j in [0, 7, 18, 35] {
                for k in [0, 5, 11] {
                    simd.apply_row(&g, j, k, 2, &mut many);
                    for (n, p) in one.iter_mut().enumerate() {
                        *p = simd.apply(g.index_to_world([(2 + n) as f64, j as f64, k as f64]));
                    }
                    assert_eq!(many, one, "{beyond:?}, row j {j}, k {k}");
                }
            }
        }
    }
}
