//! The non-rigid part of a [`Transform`] packed for evaluation at millions of points (the dense
//! outputs): each elementary grid's coefficients as `f32` in four lanes (x, y, z, 0), so that a
//! row of four control points is one short vector sum, and the world → grid map folded into one
//! affine per grid.
//!
//! The same B-spline as [`BSplineFfd::displacement`] (the same weights, beyond-support rules and
//! composition order); only the coefficient sums run in `f32`, whose rounding (about 1e-7 of the
//! displacement, micrometres below a millimetre of motion) is far below the dense outputs'
//! tolerance ([`super::dense::DENSE_TOLERANCE_MM`]) and the `f32` they are written in.

use super::ffd::{BSplineFfd, ControlGrid};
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
        Self { grid: g.clone(), to_grid, offset, coefficients, tiles, steps }
    }

    #[inline]
    fn displacement(&self, p: [f64; 3]) -> [f64; 3] {
        let (m, o) = (&self.to_grid, &self.offset);
        let u = [
            m[0][0] * p[0] + m[0][1] * p[1] + m[0][2] * p[2] + o[0],
            m[1][0] * p[0] + m[1][1] * p[1] + m[1][2] * p[2] + o[1],
            m[2][0] * p[0] + m[2][1] * p[1] + m[2][2] * p[2] + o[2],
        ];
        let t = &self.tiles;
        let inside = u[0] >= 1.0
            && u[0] < t[0] + 1.0
            && u[1] >= 1.0
            && u[1] < t[1] + 1.0
            && u[2] >= 1.0
            && u[2] < t[2] + 1.0;
        if inside {
            self.inside(u)
        } else {
            self.beyond(u)
        }
    }

    /// Inside the support: the plain B-spline, the weights in `f32`, one bounds check per row of
    /// four control points.
    #[inline]
    fn inside(&self, u: [f64; 3]) -> [f64; 3] {
        // The casts truncate, the floor of these positive coordinates.
        let (i, j, k) = (u[0] as usize, u[1] as usize, u[2] as usize);
        let wx = bspline_weights_f32((u[0] - i as f64) as f32);
        let wy = bspline_weights_f32((u[1] - j as f64) as f32);
        let wz = bspline_weights_f32((u[2] - k as f64) as f32);
        let base = (i - 1) + self.steps[0] * (j - 1) + self.steps[1] * (k - 1);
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
            for j in 0..ny {
                for i in 0..nx {
                    let x = g.index_to_world([i as f64, j as f64, k as f64]);
                    let y = self.apply(x);
                    slice[i + nx * j] = [(y[0] - x[0]) as f32, (y[1] - x[1]) as f32, (y[2] - x[2]) as f32];
                }
            }
        });
        out
    }

    /// `E_1 ∘ … ∘ E_N (p)` (mm).
    #[inline]
    pub fn apply(&self, p: [f64; 3]) -> [f64; 3] {
        self.grids.iter().fold(p, |x, e| {
            let d = e.displacement(x);
            [x[0] + d[0], x[1] + d[1], x[2] + d[2]]
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::registration::ffd::Beyond;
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
            let packed = PackedNonrigid::new(&t);
            let mut worst = 0f64;
            // From 30 mm before the grid to 30 mm beyond it along a diagonal, through the support.
            for s in 0..=400 {
                let f = s as f64 / 400.0;
                let p = [-50.0 + 110.0 * f, -48.0 + 100.0 * f, -55.0 + 120.0 * f];
                let (a, b) = (t.apply_nonrigid(p), packed.apply(p));
                worst = worst.max((0..3).map(|r| (a[r] - b[r]).abs()).fold(0.0, f64::max));
            }
            // f32 sums of displacements of a few millimetres: micrometres at most.
            assert!(worst < 1e-5, "{beyond:?}: {worst} mm");
        }
    }
}
