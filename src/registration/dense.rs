//! Dense outputs from the exact transform: `T(x) − x` at every voxel of a grid, to a stated accuracy.
//!
//! Evaluating every elementary B-spline at every voxel costs `N_voxels × N_cycles × 64` taps — tens of
//! seconds on a 512×512×72 subject. Instead the non-rigid part `N = E_1 ∘ … ∘ E_N` is evaluated
//! **exactly** on a sub-lattice of the voxel grid (every `m`-th voxel along each axis, `m` voxels
//! about a quarter of the finest control spacing, [`LATTICE_FRACTION`], plus one lattice node before
//! and two after the grid)
//! and interpolated to the voxels with separable Catmull–Rom cubic convolution (exact at lattice
//! nodes, third-order accurate in between: the field is a composition of cubic B-splines, smooth on
//! the scale of the finest δ). The affine is applied exactly per voxel.
//!
//! Each lattice cell's interpolation error is estimated from the lattice itself (the third differences
//! of its taps and of the windows beside them, which bound the Catmull–Rom error to third order
//! where the third derivative jumps at knots), and the cells whose estimate exceeds
//! [`CELL_TOLERANCE_MM`] are evaluated exactly at every voxel. Exact evaluation goes through
//! [`PackedNonrigid`] (the same B-splines, `f32` sums). The result is then checked against the exact
//! `T` at up to `checks` voxels spread over the grid; while the largest difference exceeds
//! [`DENSE_TOLERANCE_MM`], the cells with the next-largest estimates follow ([`CELL_REFINEMENTS`]
//! times), and then every voxel is evaluated exactly. So the written displacement is within the tolerance of
//! the transform at every checked voxel, and the figure reported is the measured one.

use rayon::prelude::*;

use super::packed::PackedNonrigid;
use super::transform::{DenseTransform, Transform};
use crate::volume::Geometry;

/// Largest accepted difference (mm) between the dense field and the exact transform at the checked
/// voxels; beyond it more cells, and at last every voxel, are evaluated exactly.
pub const DENSE_TOLERANCE_MM: f64 = 0.005;

/// Lattice spacing as a fraction of the finest control spacing. On the 512×512×72 validation case
/// (0.45×0.45×2 mm voxels, δ = 5 mm, extended grids: strides 2×2×1) δ/4 flagged 4.3 % of the cells
/// and passed the checks at once (dense field 16.8 s on a loaded machine); δ·0.35 (3×3×1) flagged
/// 19 % (19.7 s), δ/2 (5×5×1) 63 % (37.9 s). With clamped grids the kinks where the grids end took
/// δ/4 to 36 % of the cells over three refinements (28 s, unloaded). On the brain pair (1 mm
/// voxels, δ = 5 mm) δ/4 is the voxel grid itself, and a δ/2 lattice flagged 87 % of its cells: its
/// nodes and those cells cost more exact evaluations than every voxel, so it is not tried.
const LATTICE_FRACTION: f64 = 0.25;

/// A lattice cell is interpolated when its estimated error is within this (mm): half of
/// [`DENSE_TOLERANCE_MM`], the rest left to the higher-order terms that the estimate omits.
const CELL_TOLERANCE_MM: f64 = DENSE_TOLERANCE_MM / 2.0;

/// When the spread checks still miss, the cell threshold is divided by this, at most
/// [`CELL_REFINEMENTS`] times, before every voxel is evaluated exactly.
const CELL_REFINEMENT_FACTOR: f64 = 4.0;
const CELL_REFINEMENTS: usize = 3;

/// Largest Catmull–Rom error per unit third difference of the taps, along one axis. Catmull–Rom
/// reproduces quadratics; on `x³` (third difference 6) its error is `t(1 − t)(1 − 2t)`, largest at
/// `t = (3 − √3)/6` where it is 0.0962.
const CATMULL_ROM_CUBIC_ERROR: f64 = 0.0962 / 6.0;

/// Largest sum of the absolute Catmull–Rom weights (at `t = ½`: 1/16 + 9/16 + 9/16 + 1/16): how much
/// interpolating along the other axes can amplify one axis' error.
const CATMULL_ROM_WEIGHT_SUM: f64 = 1.25;

/// `T` on every voxel of `g` and the largest difference (mm) from the exact `T` at up to `checks`
/// voxels spread over the grid.
pub fn dense_transform(t: &Transform, g: &Geometry, checks: usize) -> (DenseTransform, f64) {
    let (dense, report) = dense_with_report(t, g, checks);
    (dense, report.error_mm)
}

/// How a dense field was made (written into a job's `registration.json`).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct DenseReport {
    /// Largest difference (mm) from the exact transform at the checked voxels.
    pub error_mm: f64,
    /// Voxels between lattice nodes along each axis (`[1, 1, 1]`: every voxel evaluated exactly).
    pub lattice_stride: [usize; 3],
    /// Lattice cells, and how many of them were evaluated exactly at every voxel.
    pub cells: usize,
    pub exact_cells: usize,
    /// Whether the checks failed after every refinement and every voxel was evaluated exactly.
    pub exact_everywhere: bool,
}

/// [`dense_transform`] with its [`DenseReport`].
pub fn dense_with_report(t: &Transform, g: &Geometry, checks: usize) -> (DenseTransform, DenseReport) {
    let packed = PackedNonrigid::new(t);
    let stride = lattice_stride(t, g, LATTICE_FRACTION);
    let (mut dense, estimates) = interpolated(t, &packed, g, stride);
    let cells = estimates.len();
    // Cells whose estimate exceeds the threshold are evaluated exactly; when the spread checks still
    // miss, the threshold is lowered and the next cells follow (the estimate orders the cells by
    // their error, but its scale omits the higher-order terms).
    let mut threshold = CELL_TOLERANCE_MM;
    let mut exact_cells =
        exact_where_needed(t, &packed, &mut dense, stride, &estimates, threshold, f64::INFINITY);
    let mut error_mm = worst_difference(t, &dense, checks);
    for _ in 0..CELL_REFINEMENTS {
        if error_mm <= DENSE_TOLERANCE_MM || stride == [1; 3] {
            return (
                dense,
                DenseReport { error_mm, lattice_stride: stride, cells, exact_cells, exact_everywhere: false },
            );
        }
        let lower = threshold / CELL_REFINEMENT_FACTOR;
        exact_cells += exact_where_needed(t, &packed, &mut dense, stride, &estimates, lower, threshold);
        threshold = lower;
        error_mm = worst_difference(t, &dense, checks);
    }
    if error_mm <= DENSE_TOLERANCE_MM || stride == [1; 3] {
        return (
            dense,
            DenseReport { error_mm, lattice_stride: stride, cells, exact_cells, exact_everywhere: false },
        );
    }
    // The estimates missed detail that the spread checks found: evaluate every voxel exactly (the
    // rejected field freed first).
    drop(dense);
    let exact = DenseTransform::from_packed(t, &packed, g);
    let error_mm = worst_difference(t, &exact, checks);
    (
        exact,
        DenseReport { error_mm, lattice_stride: stride, cells, exact_cells: cells, exact_everywhere: true },
    )
}

/// Voxels between lattice nodes along each axis for a lattice spacing of `fraction` of the finest
/// control spacing (at least one voxel).
fn lattice_stride(t: &Transform, g: &Geometry, fraction: f64) -> [usize; 3] {
    let finest = t.elementary.iter().map(|e| e.grid.spacing).fold(f64::INFINITY, f64::min);
    if !finest.is_finite() {
        return [1; 3];
    }
    [0, 1, 2].map(|a| ((fraction * finest / g.spacing[a]).floor() as usize).max(1))
}

/// Every lattice cell (the voxels between lattice nodes, `m` per axis; index `ci + cx·(cj + cy·ck)`)
/// whose error estimate lies in `(above, up_to]` is evaluated exactly at every voxel. Returns how
/// many.
fn exact_where_needed(
    t: &Transform,
    packed: &PackedNonrigid,
    dense: &mut DenseTransform,
    m: [usize; 3],
    estimates: &[f32],
    above: f64,
    up_to: f64,
) -> usize {
    if estimates.is_empty() {
        return 0;
    }
    let g = dense.geometry.clone();
    let [nx, ny, nz] = g.shape;
    let (cx, cy) = (nx.div_ceil(m[0]), ny.div_ceil(m[1]));
    dense
        .displacement
        .par_chunks_mut(nx * ny * m[2])
        .enumerate()
        .map(|(ck, slab)| {
            let (k0, k1) = (ck * m[2], ((ck + 1) * m[2]).min(nz));
            let mut exact_cells = 0;
            let mut row = vec![[0f64; 3]; m[0]];
            for cj in 0..cy {
                let chosen = |ci: &usize| {
                    let e = estimates[ci + cx * (cj + cy * ck)] as f64;
                    e > above && e <= up_to
                };
                for ci in (0..cx).filter(chosen) {
                    exact_cells += 1;
                    let (i0, i1) = (ci * m[0], ((ci + 1) * m[0]).min(nx));
                    for k in k0..k1 {
                        for j in cj * m[1]..((cj + 1) * m[1]).min(ny) {
                            let row = &mut row[..i1 - i0];
                            packed.apply_row(&g, j, k, i0, row);
                            for (n, y) in row.iter().enumerate() {
                                let x = g.index_to_world([(i0 + n) as f64, j as f64, k as f64]);
                                let y = t.apply_affine(*y);
                                slab[i0 + n + nx * (j + ny * (k - k0))] =
                                    [(y[0] - x[0]) as f32, (y[1] - x[1]) as f32, (y[2] - x[2]) as f32];
                            }
                        }
                    }
                }
            }
            exact_cells
        })
        .sum()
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
/// affine applied exactly; and each lattice cell's error estimate (mm, [`cell_estimates`]; none
/// when every voxel was evaluated exactly).
fn interpolated(
    t: &Transform,
    packed: &PackedNonrigid,
    g: &Geometry,
    m: [usize; 3],
) -> (DenseTransform, Vec<f32>) {
    let [nx, ny, nz] = g.shape;
    if m == [1; 3] || t.elementary.is_empty() {
        return (DenseTransform::from_packed(t, packed, g), Vec::new());
    }
    let ax = [0, 1, 2].map(|a| LatticeAxis::new(g.shape[a], m[a]));
    let [lx, ly, lz] = [ax[0].nodes, ax[1].nodes, ax[2].nodes];
    // Exact non-rigid displacement at the lattice nodes.
    let mut lattice = vec![[0f64; 3]; lx * ly * lz];
    lattice.par_chunks_mut(lx * ly).enumerate().for_each(|(c, s)| {
        let node = |a: usize, b: usize| g.index_to_world([ax[0].voxel(a), ax[1].voxel(b), ax[2].voxel(c)]);
        let mut row = vec![[0f64; 3]; lx];
        for (b, s) in s.chunks_mut(lx).enumerate() {
            row.iter_mut().enumerate().for_each(|(a, p)| *p = node(a, b));
            packed.apply_many(&mut row);
            for (a, (o, y)) in s.iter_mut().zip(&row).enumerate() {
                let x = node(a, b);
                *o = [y[0] - x[0], y[1] - x[1], y[2] - x[2]];
            }
        }
    });
    let estimates = cell_estimates(&lattice, &ax, g.shape);
    // Along i: lattice rows (b, c) → voxel rows.
    // (`f32`: rounding of 1e-6 mm on displacements of millimetres, and half the memory of the largest
    // buffer here — 121 MB on a 512×512×72 subject.)
    let mut rows = vec![[0f32; 3]; nx * ly * lz];
    rows.par_chunks_mut(nx).enumerate().for_each(|(bc, out)| {
        let src = &lattice[bc * lx..(bc + 1) * lx];
        for (i, o) in out.iter_mut().enumerate() {
            let (l, w) = ax[0].taps(i);
            *o = combine(&w, |q| src[l + q]).map(|v| v as f32);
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
                let d = combine(&wk, |r| {
                    combine(&wj, |q| rows[i + nx * ((lj + q) + ly * (lk + r))].map(f64::from))
                });
                let x = g.index_to_world([i as f64, j as f64, k as f64]);
                let y = t.apply_affine([x[0] + d[0], x[1] + d[1], x[2] + d[2]]);
                s[i + nx * j] = [(y[0] - x[0]) as f32, (y[1] - x[1]) as f32, (y[2] - x[2]) as f32];
            }
        }
    });
    (DenseTransform { geometry: g.clone(), displacement }, estimates)
}

/// Per lattice cell (index `ci + cx·(cj + cy·ck)`), an estimate of its Catmull–Rom error (mm). Along an
/// interpolated axis the error is at most [`CATMULL_ROM_CUBIC_ERROR`] times the third difference of
/// the four taps (to third order), and the other axes' interpolation scales it by at most
/// [`CATMULL_ROM_WEIGHT_SUM`] each. The field is a composition of cubic B-splines, whose third
/// derivative jumps at every knot: a window of taps that straddles a knot averages the jump away
/// (on the 512×512×72 validation case the cell's own window underestimated the error up to 18×).
/// So per axis the estimate takes the largest third difference of the cell's window and of the two
/// windows beside it along that axis, over the cell's 4×4 rows of taps; the estimate is the sum
/// over the axes. Computed as separable running maxima over the lattice.
fn cell_estimates(lattice: &[[f64; 3]], ax: &[LatticeAxis; 3], shape: [usize; 3]) -> Vec<f32> {
    let n = [ax[0].nodes, ax[1].nodes, ax[2].nodes];
    let c = [0, 1, 2].map(|a| shape[a].div_ceil(ax[a].m));
    let interpolated_axes = ax.iter().filter(|a| a.m > 1).count() as i32;
    let gain = CATMULL_ROM_CUBIC_ERROR * CATMULL_ROM_WEIGHT_SUM.powi(interpolated_axes - 1);
    let mut estimate = vec![0f32; c[0] * c[1] * c[2]];
    for a in (0..3).filter(|&a| ax[a].m > 1) {
        let (b, d) = ((a + 1) % 3, (a + 2) % 3);
        // Largest component of the third difference of the window starting at each node along a.
        let third: Vec<f32> = (0..lattice.len())
            .into_par_iter()
            .map(|o| {
                let p = unflatten(o, n);
                if p[a] + 3 >= n[a] {
                    return 0.0;
                }
                let at = |s: usize| lattice[o + s * stride_of(a, n)];
                let (f0, f1, f2, f3) = (at(0), at(1), at(2), at(3));
                (0..3).map(|r| (f3[r] - 3.0 * f2[r] + 3.0 * f1[r] - f0[r]).abs()).fold(0.0, f64::max) as f32
            })
            .collect();
        // Windows first − 1 … first + 1 along a, then taps first … first + 3 along b and d.
        let m = running_max(&third, n, a, -1, 3);
        let m = running_max(&m, n, b, 0, 4);
        let m = running_max(&m, n, d, 0, 4);
        estimate.par_iter_mut().enumerate().for_each(|(cell, e)| {
            let q = unflatten(cell, c);
            *e += (gain * m[q[0] + n[0] * (q[1] + n[1] * q[2])] as f64) as f32;
        });
    }
    estimate
}

/// `(i, j, k)` of linear index `o` in an array of shape `n` (i fastest).
#[inline]
fn unflatten(o: usize, n: [usize; 3]) -> [usize; 3] {
    [o % n[0], (o / n[0]) % n[1], o / (n[0] * n[1])]
}

/// Linear-index step along axis `a` of an array of shape `n`.
#[inline]
fn stride_of(a: usize, n: [usize; 3]) -> usize {
    [1, n[0], n[0] * n[1]][a]
}

/// `out[p] = max of v over p + from … p + from + len − 1 along axis a` (the part inside the array).
fn running_max(v: &[f32], n: [usize; 3], a: usize, from: isize, len: usize) -> Vec<f32> {
    let step = stride_of(a, n);
    (0..v.len())
        .into_par_iter()
        .map(|o| {
            let pa = unflatten(o, n)[a] as isize;
            (from..from + len as isize)
                .filter(|s| (0..n[a] as isize).contains(&(pa + s)))
                .map(|s| v[(o as isize + s * step as isize) as usize])
                .fold(0f32, f32::max)
        })
        .collect()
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

    /// Largest component difference (mm) between two fields over every voxel.
    fn worst_voxel_difference(a: &DenseTransform, b: &DenseTransform) -> f64 {
        a.displacement
            .iter()
            .zip(&b.displacement)
            .map(|(a, b)| (0..3).map(|r| (a[r] - b[r]).abs()).fold(0f32, f32::max))
            .fold(0f32, f32::max) as f64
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
        let worst = worst_voxel_difference(&dense, &DenseTransform::new(&t, &g));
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

    #[test]
    fn the_edges_of_a_region_are_evaluated_exactly_and_the_rest_interpolated() {
        // Decaying grids on the middle of the subject only (a region of interest), each near the
        // 0.4·δ bound and smooth inside (wavelengths 57–125 mm): beyond the region the composed
        // field falls steeply to zero.
        let dir = [[0.96, -0.2, 0.19], [0.24, 0.95, -0.2], [-0.14, 0.24, 0.96]];
        // A subject 2.3× the region across, as a tongue in a head scan.
        let g =
            Geometry::with_direction([230, 220, 30], [0.5, 0.5, 2.0], [-20.0, -18.0, -25.0], dir).unwrap();
        let roi = Geometry::with_direction(
            [100, 96, 15],
            [0.5, 0.5, 2.0],
            g.index_to_world([65.0, 62.0, 7.0]),
            dir,
        )
        .unwrap();
        use crate::registration::ffd::Beyond;
        let mut exact_fraction = Vec::new();
        for beyond in [Beyond::Decay, Beyond::Extend] {
            let mut t = Transform::identity();
            for c in 0..6 {
                let delta = if c < 3 { 10.0 } else { 5.0 };
                let mut e = crate::registration::transform::tests::wavy_with(
                    &roi,
                    delta,
                    0.38 * delta,
                    c as f64,
                    [0.11, 0.07, 0.05, 0.09],
                );
                e.grid = e.grid.with_beyond(beyond);
                t.elementary.push(e);
            }
            let (dense, report) = dense_with_report(&t, &g, 2000);
            let worst = worst_voxel_difference(&dense, &DenseTransform::new(&t, &g));
            assert!(worst <= 2.0 * DENSE_TOLERANCE_MM, "{beyond:?}: worst {worst} mm ({report:?})");
            assert!(!report.exact_everywhere && report.exact_cells < report.cells, "{beyond:?}: {report:?}");
            exact_fraction.push(report.exact_cells as f64 / report.cells as f64);
        }
        // Extended grids have no steep fall where they end: fewer cells need the exact evaluation.
        assert!(exact_fraction[1] < exact_fraction[0], "{exact_fraction:?}");
    }
}
