//! Dense outputs from the exact transform: `T(x) − x` at every voxel of a grid, to a stated accuracy.
//!
//! Evaluating every elementary B-spline at every voxel costs `N_voxels × N_cycles × 64` taps — tens of
//! seconds on a 512×512×72 subject. Instead the non-rigid part `N = E_1 ∘ … ∘ E_N` is evaluated
//! **exactly** on a sub-lattice of the voxel grid (every `m`-th voxel along each axis, `m` voxels
//! about half the finest control spacing, plus one lattice node before and two after the grid)
//! and interpolated to the voxels with separable Catmull–Rom cubic convolution (exact at lattice
//! nodes, third-order accurate in between: the field is a composition of cubic B-splines, smooth on
//! the scale of the finest δ). The affine is applied exactly per voxel.
//!
//! The result is checked against the exact `T` at up to `checks` voxels spread over the grid; when the
//! largest difference exceeds [`DENSE_TOLERANCE_MM`] the field is evaluated exactly at every voxel
//! instead. So the written displacement is within the
//! tolerance of the transform at every checked voxel, and the figure reported is the measured one.

use rayon::prelude::*;

use super::transform::{DenseTransform, Transform};
use crate::volume::Geometry;

/// Largest accepted difference (mm) between the dense field and the exact transform at the checked
/// voxels; beyond it every voxel is evaluated exactly.
pub const DENSE_TOLERANCE_MM: f64 = 0.005;

/// Lattice spacing as a fraction of the finest control spacing. A whole-subject grid's kink (its
/// constant extension) lies on the subject's border, and a region-of-interest grid decays smoothly
/// beyond its support ([`super::ffd::Beyond`]), so the field is smooth inside the voxel grid;
/// where the check still fails, every voxel is evaluated exactly.
const LATTICE_FRACTION: f64 = 0.5;

/// `T` on every voxel of `g` and the largest difference (mm) from the exact `T` at up to `checks`
/// voxels spread over the grid.
pub fn dense_transform(t: &Transform, g: &Geometry, checks: usize) -> (DenseTransform, f64) {
    let finest = t.elementary.iter().map(|e| e.grid.spacing).fold(f64::INFINITY, f64::min);
    let stride = if finest.is_finite() {
        [0, 1, 2].map(|a| ((LATTICE_FRACTION * finest / g.spacing[a]).floor() as usize).max(1))
    } else {
        [1; 3]
    };
    let dense = interpolated(t, g, stride);
    let err = worst_difference(t, &dense, checks);
    if err <= DENSE_TOLERANCE_MM || stride == [1; 3] {
        return (dense, err);
    }
    // Detail the cubic cannot follow: finer lattices fail alike (as measured on kinked fields), so
    // go straight to exact evaluation at every voxel (the rejected field freed first).
    drop(dense);
    let exact = DenseTransform::new(t, g);
    let err = worst_difference(t, &exact, checks);
    (exact, err)
}

/// Catmull–Rom weights of the taps at −1, 0, 1, 2 for a local coordinate `t ∈ [0, 1)`.
#[inline]
fn catmull_rom(t: f64) -> [f64; 4] {
    let (t2, t3) = (t * t, t * t * t);
    [
        0.5 * (-t3 + 2.0 * t2 - t),
        0.5 * (3.0 * t3 - 5.0 * t2 + 2.0),
        0.5 * (-3.0 * t3 + 4.0 * t2 + t),
        0.5 * (t3 - t2),
    ]
}

/// One axis of the lattice: node `L` (from −1) sits at voxel index `L·m`.
struct LatticeAxis {
    m: usize,
    /// Lattice nodes, from −1 to `⌊(n − 1)/m⌋ + 2`: every voxel has its four taps.
    nodes: usize,
}

impl LatticeAxis {
    fn new(n: usize, m: usize) -> Self {
        Self { m, nodes: n.saturating_sub(1) / m + 4 }
    }

    /// Voxel index of lattice node `l` (0-based storage index; node −1 is stored at 0).
    fn voxel(&self, l: usize) -> f64 {
        (l as f64 - 1.0) * self.m as f64
    }

    /// First tap (storage index) and the four weights for voxel `i`.
    #[inline]
    fn taps(&self, i: usize) -> (usize, [f64; 4]) {
        let l = i / self.m;
        let t = (i - l * self.m) as f64 / self.m as f64;
        (l, catmull_rom(t))
    }
}

/// The non-rigid displacement exactly on a lattice of stride `m`, interpolated separably, then the
/// affine applied exactly.
fn interpolated(t: &Transform, g: &Geometry, m: [usize; 3]) -> DenseTransform {
    let [nx, ny, nz] = g.shape;
    if m == [1; 3] || t.elementary.is_empty() {
        return DenseTransform::new(t, g);
    }
    let ax = [0, 1, 2].map(|a| LatticeAxis::new(g.shape[a], m[a]));
    let [lx, ly, lz] = [ax[0].nodes, ax[1].nodes, ax[2].nodes];
    // Exact non-rigid displacement at the lattice nodes.
    let mut lattice = vec![[0f64; 3]; lx * ly * lz];
    lattice.par_chunks_mut(lx * ly).enumerate().for_each(|(c, s)| {
        for b in 0..ly {
            for a in 0..lx {
                let x = g.index_to_world([ax[0].voxel(a), ax[1].voxel(b), ax[2].voxel(c)]);
                let y = t.apply_nonrigid(x);
                s[a + lx * b] = [y[0] - x[0], y[1] - x[1], y[2] - x[2]];
            }
        }
    });
    // Along i: lattice rows (b, c) → voxel rows.
    let mut rows = vec![[0f64; 3]; nx * ly * lz];
    rows.par_chunks_mut(nx).enumerate().for_each(|(bc, out)| {
        let src = &lattice[bc * lx..(bc + 1) * lx];
        for (i, o) in out.iter_mut().enumerate() {
            let (l, w) = ax[0].taps(i);
            *o = combine(&w, |q| src[l + q]);
        }
    });
    drop(lattice);
    // Along j, then k, one output slice at a time; then the affine.
    let mut displacement = vec![[0f32; 3]; nx * ny * nz];
    displacement.par_chunks_mut(nx * ny).enumerate().for_each(|(k, s)| {
        let (lk, wk) = ax[2].taps(k);
        for j in 0..ny {
            let (lj, wj) = ax[1].taps(j);
            for i in 0..nx {
                let d = combine(&wk, |r| combine(&wj, |q| rows[i + nx * ((lj + q) + ly * (lk + r))]));
                let x = g.index_to_world([i as f64, j as f64, k as f64]);
                let y = t.apply_affine([x[0] + d[0], x[1] + d[1], x[2] + d[2]]);
                s[i + nx * j] = [(y[0] - x[0]) as f32, (y[1] - x[1]) as f32, (y[2] - x[2]) as f32];
            }
        }
    });
    DenseTransform { geometry: g.clone(), displacement }
}

#[inline]
fn combine(w: &[f64; 4], at: impl Fn(usize) -> [f64; 3]) -> [f64; 3] {
    let mut out = [0.0; 3];
    for (q, wq) in w.iter().enumerate() {
        let v = at(q);
        out[0] += wq * v[0];
        out[1] += wq * v[1];
        out[2] += wq * v[2];
    }
    out
}

/// Largest `|(T(x) − x) − field(x)|∞` (mm) over up to `checks` voxels spread over the grid (a stride
/// that is not a multiple of the lattice's, so the checks fall between lattice nodes).
fn worst_difference(t: &Transform, dense: &DenseTransform, checks: usize) -> f64 {
    let g = &dense.geometry;
    let [nx, ny, _] = g.shape;
    let n = g.len();
    let stride = (n / checks.max(1)).max(1) | 1;
    (0..n)
        .into_par_iter()
        .step_by(stride)
        .map(|o| {
            let (i, j, k) = (o % nx, (o / nx) % ny, o / (nx * ny));
            let x = g.index_to_world([i as f64, j as f64, k as f64]);
            let y = t.apply(x);
            let d = dense.displacement[o];
            (0..3).map(|r| ((y[r] - x[r]) - d[r] as f64).abs()).fold(0.0, f64::max)
        })
        .reduce(|| 0.0, f64::max)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::registration::ffd::BSplineFfd;

    fn wavy(g: &Geometry, delta: f64, amp: f64, phase: f64) -> BSplineFfd {
        crate::registration::transform::tests::wavy_with(g, delta, amp, phase, [0.31, 0.27, 0.15, 0.29])
    }

    #[test]
    fn the_dense_field_is_within_the_tolerance_of_the_exact_transform_at_every_voxel() {
        // An oblique, anisotropic grid and 15 elementary transforms down to δ = 5 mm, each at the
        // 0.4·δ bound's order of magnitude, after an affine with rotation and scale.
        let dir = [[0.96, -0.2, 0.19], [0.24, 0.95, -0.2], [-0.14, 0.24, 0.96]];
        let g = Geometry::with_direction([70, 64, 18], [0.6, 0.6, 3.0], [-20.0, -18.0, -25.0], dir).unwrap();
        let mut t = Transform::identity();
        t.affine =
            [[1.03, 0.05, 0.0, 2.0], [-0.04, 0.98, 0.02, -1.0], [0.0, 0.03, 1.05, 3.0], [0.0, 0.0, 0.0, 1.0]];
        for (c, delta) in [20.0, 20.0, 10.0, 10.0, 5.0, 5.0, 5.0].iter().enumerate() {
            t.elementary.push(wavy(&g, *delta, 0.15 * delta, c as f64));
        }
        let (dense, reported) = dense_transform(&t, &g, 500);
        let exact = DenseTransform::new(&t, &g);
        let worst = dense
            .displacement
            .iter()
            .zip(&exact.displacement)
            .map(|(a, b)| (0..3).map(|r| (a[r] - b[r]).abs()).fold(0f32, f32::max))
            .fold(0f32, f32::max) as f64;
        // Every voxel, not only the checked ones, within twice the refinement tolerance.
        assert!(worst <= 2.0 * DENSE_TOLERANCE_MM, "worst {worst} mm (reported {reported})");
        assert!(reported <= DENSE_TOLERANCE_MM + 1e-6 && reported <= worst + 1e-6, "{reported} vs {worst}");
    }

    #[test]
    fn catmull_rom_reproduces_lattice_values_and_quadratics() {
        assert_eq!(catmull_rom(0.0), [0.0, 1.0, 0.0, 0.0]);
        for t in [0.1, 0.37, 0.5, 0.93] {
            let w = catmull_rom(t);
            let f = |x: f64| 2.0 - 3.0 * x + 0.7 * x * x;
            let v: f64 = (0..4).map(|q| w[q] * f(q as f64 - 1.0)).sum();
            assert!((v - f(t)).abs() < 1e-12, "t {t}: {v} vs {}", f(t));
        }
    }
}
