//! Unary potentials `V_p(l)` (paper Eqs. 8–9) and the projection `R(p)` (Eq. 11).
//!
//! With the paper's two simplifications: every voxel near control point p is moved by the label's
//! displacement `d_l` directly, and the projection weights are linear (tent) weights normalised per
//! control point, `η̂(x, p) = η(x, p) / Σ_y η(y, p)` with `η` the trilinear hat of one control
//! spacing. The fixed image I and the warped atlas `J_w = J ∘ T_prev` are sampled on one working
//! grid whose axes are the control grid's; a label displacement then is a constant voxel-index offset,
//! and for the axis-aligned labels of the paper a 1-D interpolation along one axis (the hot loop).
//!
//! Projections are separable: costs are accumulated along i into control columns, then along j and k.

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::ffd::ControlGrid;
use super::histogram::{IntensityRange, JointHistogram};
use crate::volume::Geometry;

/// Variance regulariser of NCC (normalised intensity², i.e. a standard deviation of 1 % of the range).
const NCC_EPS: f64 = 1e-4;

/// A support whose weight ([`UnaryInput::weights`]) is below this share of its voxels' has no data
/// term (NCC of a handful of voxels is noise).
const MIN_WEIGHT_SHARE: f64 = 0.05;

/// Matching criterion S between fixed and warped-atlas intensities.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Similarity {
    /// Sum of absolute differences (same modality).
    Sad,
    /// Sum of squared differences (same modality).
    Ssd,
    /// 1 − normalised cross-correlation over each control point's support (robust to scale/offset).
    Ncc,
    /// Pointwise mutual information from the current joint histogram (MR ↔ CT).
    Mi,
}

/// Tent weights of a working grid along one axis: for each voxel index, the lower control index and
/// the weight `f` of the upper one (the lower gets `1 − f`).
#[derive(Debug, Clone)]
pub(crate) struct AxisTent {
    pub lo: Vec<u32>,
    pub f: Vec<f32>,
    /// Runs of consecutive voxels with the same lower control index: `(control index, first voxel,
    /// end voxel)`. A run's weighted sums are accumulated in registers, then added to its two
    /// control columns once (instead of two read-modify-writes per voxel on the same columns).
    pub runs: Vec<(usize, usize, usize)>,
}

impl AxisTent {
    fn new(lo: Vec<u32>, f: Vec<f32>) -> Self {
        let mut runs: Vec<(usize, usize, usize)> = Vec::new();
        for (t, &c) in lo.iter().enumerate() {
            match runs.last_mut() {
                Some(r) if r.0 == c as usize => r.2 = t + 1,
                _ => runs.push((c as usize, t, t + 1)),
            }
        }
        Self { lo, f, runs }
    }
}

/// Tent weights of the voxels of `g` on `grid` along all three axes.
#[derive(Debug, Clone)]
pub struct Tents {
    axes: [AxisTent; 3],
    shape: [usize; 3],
    dims: [usize; 3],
}

impl Tents {
    /// Precompute, for a working grid sharing the control grid's axes.
    pub fn new(g: &Geometry, grid: &ControlGrid) -> Self {
        let o = grid.grid_coords(g.origin);
        let axis = |a: usize| {
            let n = g.shape[a];
            let hi = (grid.dims[a] - 2) as f64;
            let mut lo = Vec::with_capacity(n);
            let mut f = Vec::with_capacity(n);
            for t in 0..n {
                let u = (o[a] + t as f64 * g.spacing[a] / grid.spacing).clamp(0.0, hi + 1.0);
                let c = u.floor().min(hi);
                lo.push(c as u32);
                f.push((u - c) as f32);
            }
            AxisTent::new(lo, f)
        };
        Self { axes: [axis(0), axis(1), axis(2)], shape: g.shape, dims: grid.dims }
    }

    /// Project `m` voxel fields at once: `out[p·m + c] = Σ_x η(x,p) · field_c(x)` (not normalised).
    /// `fill(j, k, row)` writes the `m` fields of row (j, k) component-major (`row[c·nx + i]`).
    fn project<F>(&self, m: usize, fill: F) -> Vec<f64>
    where
        F: Fn(usize, usize, &mut [f32]) + Sync,
    {
        let [nx, ny, nz] = self.shape;
        let [dx, dy, dz] = self.dims;
        let (runs_x, f_x) = (&self.axes[0].runs, &self.axes[0].f);
        // Pass 1 (per slice k, parallel): rows → control columns, then along j → (cx, cy) plane.
        let planes: Vec<Vec<f64>> = (0..nz)
            .into_par_iter()
            .map(|k| {
                let mut plane = vec![0.0f64; dx * dy * m];
                let mut row = vec![0f32; nx * m];
                let mut acc = vec![0f32; dx * m];
                for j in 0..ny {
                    fill(j, k, &mut row);
                    acc.iter_mut().for_each(|v| *v = 0.0);
                    for c in 0..m {
                        let r = &row[c * nx..(c + 1) * nx];
                        let a = &mut acc[c * dx..(c + 1) * dx];
                        for &(cx, from, to) in runs_x {
                            let (mut lo, mut hi) = (0f32, 0f32);
                            for (v, f) in r[from..to].iter().zip(&f_x[from..to]) {
                                let fv = f * v;
                                lo += v - fv;
                                hi += fv;
                            }
                            a[cx] += lo;
                            a[cx + 1] += hi;
                        }
                    }
                    let (cy, fy) = (self.axes[1].lo[j] as usize, self.axes[1].f[j] as f64);
                    for c in 0..m {
                        for cx in 0..dx {
                            let v = acc[c * dx + cx] as f64;
                            plane[(cy * dx + cx) * m + c] += (1.0 - fy) * v;
                            plane[((cy + 1) * dx + cx) * m + c] += fy * v;
                        }
                    }
                }
                plane
            })
            .collect();
        // Pass 2: along k, in slice order (deterministic).
        let mut out = vec![0.0f64; dx * dy * dz * m];
        let stride = dx * dy * m;
        for (k, plane) in planes.iter().enumerate() {
            let (cz, fz) = (self.axes[2].lo[k] as usize, self.axes[2].f[k] as f64);
            for (t, v) in plane.iter().enumerate() {
                out[cz * stride + t] += (1.0 - fz) * v;
                out[(cz + 1) * stride + t] += fz * v;
            }
        }
        out
    }

    /// Normalisation `Σ_x η(x, p)` of every control point.
    pub fn weight_sums(&self) -> Vec<f64> {
        self.project(1, |_, _, row| row.iter_mut().for_each(|v| *v = 1.0))
    }

    /// `R(p) = Σ_x η̂(x,p) · D(x)` (Eq. 11) for a displacement field on the working grid (mm, i-fastest).
    pub fn project_displacement(&self, field: &[[f32; 3]], weight_sums: &[f64]) -> Vec<[f64; 3]> {
        let [nx, ny, _] = self.shape;
        let raw = self.project(3, |j, k, row| {
            let base = nx * (j + ny * k);
            for i in 0..nx {
                let d = field[base + i];
                row[i] = d[0];
                row[nx + i] = d[1];
                row[2 * nx + i] = d[2];
            }
        });
        weight_sums
            .iter()
            .enumerate()
            .map(
                |(p, &w)| {
                    if w > 0.0 {
                        [raw[3 * p] / w, raw[3 * p + 1] / w, raw[3 * p + 2] / w]
                    } else {
                        [0.0; 3]
                    }
                },
            )
            .collect()
    }
}

/// A label displacement as a voxel-index offset on the working grid.
#[derive(Debug, Clone, Copy)]
enum Offset {
    /// No displacement.
    Zero,
    /// Along one index axis by `steps` voxels (may be fractional).
    Axis { axis: usize, steps: f64 },
    /// General offset (sheared grids): trilinear.
    General([f64; 3]),
}

/// Everything the unary computation needs for one cycle.
pub struct UnaryInput<'a> {
    /// Working grid (shares the control grid's axes).
    pub geometry: &'a Geometry,
    /// Fixed (subject) intensities on the working grid, i-fastest.
    pub fixed: &'a [f32],
    /// Warped atlas `J ∘ T_prev` on the working grid, i-fastest.
    pub warped: &'a [f32],
    /// The cycle's control grid.
    pub grid: &'a ControlGrid,
    /// Precomputed tent weights of the working grid on the control grid.
    pub tents: &'a Tents,
    /// `Σ_x η(x,p)` per control point.
    pub weight_sums: &'a [f64],
    /// Label displacements (LPS mm).
    pub labels: &'a [[f64; 3]],
    /// Matching criterion.
    pub similarity: Similarity,
    /// Per-voxel weights of the data term on the working grid ([`super::outliers`]: 0 leaves a voxel
    /// out); `None` weighs every voxel 1. A control point's cost is scaled by the share of its
    /// support's weight that is left, so a support made of outliers keeps only its regulariser.
    pub weights: Option<&'a [f32]>,
}

/// The unary table `V_p(l)`, node-major (`[p · L + l]`), as f32.
pub fn unary_costs(input: &UnaryInput) -> Vec<f32> {
    let g = input.geometry;
    let to_idx = g.world_to_index_map();
    let zero = to_idx.apply([0.0; 3]);
    let offsets: Vec<Offset> = input
        .labels
        .iter()
        .map(|d| {
            let q = to_idx.apply(*d);
            let o = [q[0] - zero[0], q[1] - zero[1], q[2] - zero[2]];
            let big: Vec<usize> = (0..3).filter(|&a| o[a].abs() > 1e-9).collect();
            match big.as_slice() {
                [] => Offset::Zero,
                [a] => Offset::Axis { axis: *a, steps: o[*a] },
                _ => Offset::General(o),
            }
        })
        .collect();
    let n_labels = offsets.len();
    let n_cp = input.grid.len();
    let mi = match input.similarity {
        Similarity::Mi => Some(PointwiseMi::estimate(input.fixed, input.warped)),
        _ => None,
    };
    // Label-independent fixed-image moments for NCC.
    let fixed_moments = match input.similarity {
        Similarity::Ncc => Some(project_fixed_moments(input)),
        _ => None,
    };
    let per_label: Vec<Vec<f64>> = offsets
        .par_iter()
        .map(|off| label_costs(input, *off, mi.as_ref(), fixed_moments.as_deref()))
        .collect();
    let mut out = vec![0f32; n_cp * n_labels];
    for (l, costs) in per_label.iter().enumerate() {
        for p in 0..n_cp {
            out[p * n_labels + l] = costs[p] as f32;
        }
    }
    out
}

/// Σ η·w, Σ η·w·I and Σ η·w·I² per control point (NCC; w = 1 without weights).
fn project_fixed_moments(input: &UnaryInput) -> Vec<f64> {
    let [nx, ny, _] = input.geometry.shape;
    input.tents.project(3, |j, k, row| {
        let base = nx * (j + ny * k);
        let (a, rest) = row.split_at_mut(nx);
        let (b, c) = rest.split_at_mut(nx);
        for i in 0..nx {
            let w = input.weights.map_or(1.0, |w| w[base + i]);
            let v = input.fixed[base + i];
            a[i] = w;
            b[i] = w * v;
            c[i] = w * v * v;
        }
    })
}

/// Row (j, k) of the warped image moved by a label offset, clamped to the grid, into `out[..nx]`.
fn shifted_row(w: &[f32], shape: [usize; 3], j: usize, k: usize, off: Offset, out: &mut [f32]) {
    let [nx, ny, nz] = shape;
    let row = |j: usize, k: usize| &w[nx * (j + ny * k)..nx * (j + ny * k) + nx];
    let split = |x: f64, n: usize| {
        let b = x.clamp(0.0, (n - 1) as f64);
        // `b ≥ 0` (or NaN: 0 either way): the cast truncates, the floor.
        let lo = b as usize;
        (lo, (lo + 1).min(n - 1), (b - lo as f64) as f32)
    };
    match off {
        Offset::Zero => out[..nx].copy_from_slice(row(j, k)),
        Offset::Axis { axis: 0, steps } => {
            // One integer shift and one fraction for the whole row: `i + steps` lies in
            // `[i + whole, i + whole + 1)`. Where both taps are inside the row (the middle) the loop
            // has no clamps; near the ends the clamped form is used.
            let r = row(j, k);
            let whole = steps.floor();
            let f = (steps - whole) as f32;
            let first = (-whole).max(0.0).min(nx as f64) as usize;
            let last = (nx as f64 - 1.0 - whole).clamp(first as f64, nx as f64) as usize;
            for (i, o) in out[..nx].iter_mut().enumerate() {
                if i < first || i >= last {
                    let (lo, hi, f) = split(i as f64 + steps, nx);
                    *o = r[lo] + f * (r[hi] - r[lo]);
                }
            }
            // Voxel i reads taps i + whole and i + whole + 1: the window of r from first + whole on.
            if first < last {
                let taps = &r[(first as isize + whole as isize) as usize..];
                for (o, pair) in out[first..last].iter_mut().zip(taps.windows(2)) {
                    *o = pair[0] + f * (pair[1] - pair[0]);
                }
            }
        }
        Offset::Axis { axis, steps } => {
            let (a, b, f) = if axis == 1 {
                let (lo, hi, f) = split(j as f64 + steps, ny);
                (row(lo, k), row(hi, k), f)
            } else {
                let (lo, hi, f) = split(k as f64 + steps, nz);
                (row(j, lo), row(j, hi), f)
            };
            for ((o, x), y) in out[..nx].iter_mut().zip(a).zip(b) {
                *o = x + f * (y - x);
            }
        }
        Offset::General(o) => {
            let (j0, j1, fj) = split(j as f64 + o[1], ny);
            let (k0, k1, fk) = split(k as f64 + o[2], nz);
            let rows = [row(j0, k0), row(j1, k0), row(j0, k1), row(j1, k1)];
            for (i, out) in out[..nx].iter_mut().enumerate() {
                let (lo, hi, fi) = split(i as f64 + o[0], nx);
                let l = |r: &[f32]| r[lo] + fi * (r[hi] - r[lo]);
                let (c00, c10, c01, c11) = (l(rows[0]), l(rows[1]), l(rows[2]), l(rows[3]));
                let c0 = c00 + fj * (c10 - c00);
                let c1 = c01 + fj * (c11 - c01);
                *out = c0 + fk * (c1 - c0);
            }
        }
    }
}

/// `V_p(l)` for one label, every control point (normalised by the weight sums).
fn label_costs(
    input: &UnaryInput,
    off: Offset,
    mi: Option<&PointwiseMi>,
    fixed_moments: Option<&[f64]>,
) -> Vec<f64> {
    let shape = input.geometry.shape;
    let [nx, ny, _] = shape;
    let (fixed, warped, tents) = (input.fixed, input.warped, input.tents);
    match input.similarity {
        Similarity::Sad | Similarity::Ssd | Similarity::Mi => {
            let sim = input.similarity;
            let weights = input.weights;
            let raw = tents.project(1, |j, k, row| {
                let base = nx * (j + ny * k);
                shifted_row(warped, shape, j, k, off, row);
                let f = &fixed[base..base + nx];
                match sim {
                    Similarity::Sad => row.iter_mut().zip(f).for_each(|(b, a)| *b = (a - *b).abs()),
                    Similarity::Ssd => row.iter_mut().zip(f).for_each(|(b, a)| *b = (a - *b) * (a - *b)),
                    _ => row
                        .iter_mut()
                        .zip(f)
                        .for_each(|(b, a)| *b = mi.map_or(0.0, |m| m.cost(*a, *b) as f32)),
                }
                if let Some(w) = weights {
                    row[..nx].iter_mut().zip(&w[base..base + nx]).for_each(|(b, w)| *b *= w);
                }
            });
            raw.iter().zip(input.weight_sums).map(|(v, w)| if *w > 0.0 { v / w } else { 0.0 }).collect()
        }
        Similarity::Ncc => {
            let weights = input.weights;
            let raw = tents.project(3, |j, k, row| {
                let base = nx * (j + ny * k);
                let (b, rest) = row.split_at_mut(nx);
                shifted_row(warped, shape, j, k, off, b);
                let (bb, ab) = rest.split_at_mut(nx);
                let f = &fixed[base..base + nx];
                // The hot loop: the weights' test once per row, not per voxel.
                match weights {
                    None => {
                        for i in 0..nx {
                            bb[i] = b[i] * b[i];
                            ab[i] = f[i] * b[i];
                        }
                    }
                    Some(w) => {
                        let w = &w[base..base + nx];
                        for i in 0..nx {
                            bb[i] = w[i] * b[i] * b[i];
                            ab[i] = w[i] * f[i] * b[i];
                            b[i] *= w[i];
                        }
                    }
                }
            });
            let fm = fixed_moments.unwrap_or(&[]);
            (0..input.weight_sums.len())
                .map(|p| {
                    let all = input.weight_sums[p];
                    if all <= 0.0 || fm.len() < 3 * p + 3 {
                        return 0.0;
                    }
                    // Supports with (almost) no weight left have no data term.
                    let w = fm[3 * p];
                    if w <= MIN_WEIGHT_SHARE * all {
                        return 0.0;
                    }
                    let share = if input.weights.is_some() { w / all } else { 1.0 };
                    let (si, sii) = (fm[3 * p + 1] / w, fm[3 * p + 2] / w);
                    let (sj, sjj, sij) = (raw[3 * p] / w, raw[3 * p + 1] / w, raw[3 * p + 2] / w);
                    let vi = (sii - si * si).max(0.0);
                    let vj = (sjj - sj * sj).max(0.0);
                    // The fixed patch's variance is ε-regularised: a flat subject patch (std ≪ 1 % of
                    // the normalised range) correlates with nothing, so every label costs ~1 there
                    // instead of round-off noise; the moving side is not, so NCC stays invariant to
                    // the moving patch's contrast (a shifted ramp scores as the ramp itself).
                    if vj < 1e-12 {
                        return share;
                    }
                    let denom = ((vi + NCC_EPS) * vj).sqrt();
                    share * (1.0 - ((sij - si * sj) / denom).clamp(-1.0, 1.0))
                })
                .collect()
        }
    }
}

/// Pointwise mutual information `−log p(i,j) / (p(i) p(j))` from the Parzen-smoothed joint
/// histogram ([`super::histogram`]) of intensities normalised to [0, 1] (values outside are clamped).
pub struct PointwiseMi {
    histogram: JointHistogram,
    table: Vec<f64>,
}

impl PointwiseMi {
    /// Estimate from the current alignment of the two images.
    pub fn estimate(fixed: &[f32], warped: &[f32]) -> Self {
        let histogram = JointHistogram::estimate(fixed, warped, [IntensityRange::UNIT; 2]);
        Self { table: histogram.pointwise_mi(), histogram }
    }

    /// Cost of a fixed / warped intensity pair.
    #[inline]
    pub fn cost(&self, fixed: f32, warped: f32) -> f64 {
        self.table[self.histogram.pair(fixed, warped)]
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::volume::Volume;

    #[test]
    fn a_row_shifted_along_i_is_the_clamped_linear_interpolation_of_the_row() {
        let shape = [13, 2, 2];
        let w: Vec<f32> = (0..52).map(|o| ((o * 37) % 11) as f32 * 0.25 - 1.0).collect();
        let row = &w[13 * 3..13 * 4]; // (j, k) = (1, 1)
        for steps in [0.0, 0.4, 1.0, 2.75, -0.6, -3.0, -12.5, 12.2, 40.0, -40.0, 11.999] {
            let mut out = vec![0f32; 13];
            shifted_row(&w, shape, 1, 1, Offset::Axis { axis: 0, steps }, &mut out);
            for (i, o) in out.iter().enumerate() {
                let b = (i as f64 + steps).clamp(0.0, 12.0);
                let (lo, t) = (b.floor() as usize, b - b.floor());
                let want = row[lo] as f64 + t * (row[(lo + 1).min(12)] as f64 - row[lo] as f64);
                assert!((*o as f64 - want).abs() < 1e-5, "steps {steps}, i {i}: {o} vs {want}");
            }
        }
    }

    #[test]
    fn runs_of_a_tent_axis_cover_every_voxel_once_in_order() {
        let (g, grid) = setup();
        let tents = Tents::new(&g, &grid);
        for a in &tents.axes {
            let mut next = 0;
            for &(c, from, to) in &a.runs {
                assert_eq!(from, next);
                assert!(to > from && a.lo[from..to].iter().all(|&l| l as usize == c));
                next = to;
            }
            assert_eq!(next, a.lo.len());
        }
    }

    fn setup() -> (Geometry, ControlGrid) {
        let g = Geometry::new([32, 28, 10], [1.0, 1.0, 3.0], [0.0, 0.0, 0.0]).unwrap();
        let grid = ControlGrid::covering(&g, 8.0);
        (g, grid)
    }

    fn blob(g: &Geometry, shift: [f64; 3]) -> Volume {
        Volume::from_fn(g.clone(), |i, j, k| {
            let p = g.index_to_world([i as f64, j as f64, k as f64]);
            let c = [15.0 + shift[0], 13.0 + shift[1], 13.0 + shift[2]];
            let r2 =
                (p[0] - c[0]).powi(2) / 40.0 + (p[1] - c[1]).powi(2) / 30.0 + (p[2] - c[2]).powi(2) / 60.0;
            (-r2).exp() as f32
        })
    }

    #[test]
    fn tent_weights_sum_to_voxel_count_and_project_constants_exactly() {
        let (g, grid) = setup();
        let tents = Tents::new(&g, &grid);
        let w = tents.weight_sums();
        assert!((w.iter().sum::<f64>() - g.len() as f64).abs() < 1e-6);
        let field = vec![[1.5f32, -2.0, 0.5]; g.len()];
        let r = tents.project_displacement(&field, &w);
        for (p, v) in r.iter().enumerate() {
            if w[p] > 0.0 {
                assert!((v[0] - 1.5).abs() < 1e-6 && (v[1] + 2.0).abs() < 1e-6 && (v[2] - 0.5).abs() < 1e-6);
            }
        }
    }

    #[test]
    fn unary_minimum_is_at_the_true_shift_for_every_similarity() {
        // The warped image is the fixed one moved by +2 mm along x: J_w(x + d) = I(x) for d = (+2, 0, 0)
        // wherever the blob has structure, so the label d = (2,0,0) must have the lowest summed cost.
        let (g, grid) = setup();
        let fixed = blob(&g, [0.0; 3]);
        let warped = blob(&g, [2.0, 0.0, 0.0]);
        let tents = Tents::new(&g, &grid);
        let w = tents.weight_sums();
        let labels = [
            [0.0, 0.0, 0.0],
            [1.0, 0.0, 0.0],
            [2.0, 0.0, 0.0],
            [-2.0, 0.0, 0.0],
            [0.0, 2.0, 0.0],
            [0.0, 0.0, 3.0],
        ];
        for sim in [Similarity::Sad, Similarity::Ssd, Similarity::Ncc, Similarity::Mi] {
            let input = UnaryInput {
                geometry: &g,
                fixed: fixed.as_slice(),
                warped: warped.as_slice(),
                grid: &grid,
                tents: &tents,
                weight_sums: &w,
                labels: &labels,
                similarity: sim,
                weights: None,
            };
            let u = unary_costs(&input);
            let totals: Vec<f64> = (0..labels.len())
                .map(|l| (0..grid.len()).map(|p| u[p * labels.len() + l] as f64).sum())
                .collect();
            let best = (0..labels.len()).min_by(|&a, &b| totals[a].total_cmp(&totals[b])).unwrap();
            assert_eq!(best, 2, "{sim:?}: {totals:?}");
        }
    }
}
