//! Continuous refinement of a level: after a level's discrete MRF cycles, the control displacements
//! of the level's last elementary B-spline transform are moved by gradient descent on the
//! similarity, starting from its labels (the transform is replaced, not followed by another one).
//!
//! The labelling reaches a level's optimum only as precisely as its labels allow: 6n + 1 displacements
//! along the axes (one axis per control point and cycle), steps of `max/n`, and the paper's unary
//! simplification (the whole support moved by the label). A continuous step on the same grid removes
//! that quantisation, which is what lets a 20 mm grid fit smooth large-scale deformations as closely
//! as a continuous optimiser does. The refined transform takes the last cycle's place in the
//! composition (`T = T_prev ∘ E`, `T_prev` the transform before that cycle, through which the atlas
//! was warped for it), so it is exactly what gradient steps on one more transform on the same grid
//! would find to first order, without a further elementary transform in every later evaluation of
//! `T` (level caches, compositions, dense outputs, inversions). Each control displacement — label plus
//! refinement — is kept below `0.4·δ` (clamped to [`MAX_FRACTION`]`·δ`), so the diffeomorphism
//! guarantee is unchanged.
//!
//! The criterion is local normalised cross-correlation (box windows of `2r + 1` working voxels; robust
//! to another scanner's scale, offset and bias, as the NCC unary is) or, for the SAD/SSD stages, SSD
//! of the normalised intensities, plus a membrane penalty on the refinement's own change of the
//! control displacements (from the labels). The gradient with respect to the control displacements is the B-spline projection
//! of `∂S/∂J · ∇J`, computed separably on the working grid (which shares the control grid's axes).

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::box_filter::{box_axis_fields_into, box_count, box_sum};
use super::ffd::{BSplineFfd, ControlGrid};
use crate::volume::Geometry;

/// Settings of the continuous refinement of each level.
///
/// On by default: on the validation set (`benches/validation/RESULTS.md`, 8 tongue cases) the mean
/// node RMS goes from 0.937 mm (labelling alone, with outliers and one line sweep) to 0.801 mm with
/// 25 iterations at the coarser levels and 8 at the finest (0.778 with 25 everywhere, at 1.4× the
/// registration time; 0.859 without the finest level's); the brain pair's mean Dice 0.781 → 0.788,
/// the lung's landmark error 2.04 → 2.01 mm. The finest level gets fewer iterations because its
/// working grid dominates the time (16 of 27 s on the whole brain with 25). Those figures are of the
/// refinement as a further elementary transform per level; in place of the last labelled one (now)
/// `compare.sh` gives node RMS 0.00–0.03 mm higher per case (0.68–0.94 mm), brain mean Dice 0.788,
/// lung 2.02 mm, with 15 elementary transforms instead of 18 to evaluate.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RefineParams {
    /// Gradient iterations per level (0 turns the refinement off).
    pub iterations: usize,
    /// Half-width `r` of the LNCC box window, in working voxels.
    pub window_radius: usize,
    /// Weight of the membrane penalty: mean over control-grid edges of `|c_p − c_q|² / δ²`, `c` the
    /// refinement's change of the control displacements.
    pub smoothness: f64,
    /// First step: largest control displacement change of the first iteration, as a fraction of δ.
    pub initial_step_fraction: f64,
    /// Gradient iterations of a stage's finest level, where the working grid is largest (`null`:
    /// `iterations`; no effect when `iterations` is 0).
    pub finest_level_iterations: Option<usize>,
}

impl Default for RefineParams {
    fn default() -> Self {
        Self {
            iterations: DEFAULT_ITERATIONS,
            window_radius: 2,
            smoothness: 0.05,
            initial_step_fraction: 0.02,
            finest_level_iterations: Some(DEFAULT_FINEST_LEVEL_ITERATIONS),
        }
    }
}

impl RefineParams {
    /// Gradient iterations of a level (`finest`: the stage's last level); 0 everywhere when
    /// `iterations` is 0.
    pub fn iterations_at(&self, finest: bool) -> usize {
        match (finest, self.finest_level_iterations) {
            _ if self.iterations == 0 => 0,
            (true, Some(n)) => n,
            _ => self.iterations,
        }
    }

    /// Check every field; the message names the field.
    pub fn validate(&self) -> Result<(), String> {
        if self.iterations > MAX_ITERATIONS
            || self.finest_level_iterations.is_some_and(|n| n > MAX_ITERATIONS)
        {
            return Err(format!(
                "refine.iterations and refine.finest_level_iterations must be within 0..={MAX_ITERATIONS}"
            ));
        }
        if self.window_radius == 0 || self.window_radius > 8 {
            return Err("refine.window_radius must be within 1..=8".into());
        }
        if !(self.smoothness.is_finite() && self.smoothness >= 0.0) {
            return Err("refine.smoothness must be finite and >= 0".into());
        }
        if !(self.initial_step_fraction > 0.0 && self.initial_step_fraction <= 0.2) {
            return Err("refine.initial_step_fraction must be within (0, 0.2]".into());
        }
        Ok(())
    }
}

/// The criterion of the refinement.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RefineCriterion {
    /// Local NCC over box windows.
    Lncc,
    /// Mean squared difference.
    Ssd,
}

/// Gradient iterations of every level but the finest (see [`RefineParams`]'s default).
pub const DEFAULT_ITERATIONS: usize = 25;
/// Gradient iterations of the finest level, whose working grid is the largest (8× the voxels of
/// the level before): a third of the coarser levels' (see [`RefineParams`]'s default).
pub const DEFAULT_FINEST_LEVEL_ITERATIONS: usize = 8;

/// Most gradient iterations a level may ask for.
const MAX_ITERATIONS: usize = 500;

/// Largest control displacement of a refined transform (labels and refinement together), as a
/// fraction of δ (below the 0.4 bound).
pub const MAX_FRACTION: f64 = 0.39;
/// Variance floor of LNCC windows (normalised intensity²).
const LNCC_EPS: f64 = 1e-5;

/// What one refinement did.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RefineReport {
    /// Cost before (similarity part).
    pub cost_before: f64,
    /// Cost after (similarity + penalty).
    pub cost_after: f64,
    /// Iterations that lowered the cost.
    pub accepted: usize,
    /// Largest control displacement of the refined transform (mm).
    pub max_displacement_mm: f64,
}

/// Cubic B-spline weights of every working voxel along one axis: first control index and 4 weights.
struct AxisSpline {
    first: Vec<usize>,
    w: Vec<[f64; 4]>,
}

impl AxisSpline {
    fn new(g: &Geometry, grid: &ControlGrid, axis: usize) -> Self {
        let o = grid.grid_coords(g.origin)[axis];
        let step = g.spacing[axis] / grid.spacing;
        let (first, w) = (0..g.shape[axis]).map(|t| grid.weights(o + t as f64 * step, axis)).unzip();
        Self { first, w }
    }
}

/// The B-spline of one control grid on the working grid: evaluation and its transpose.
struct Splines {
    axes: [AxisSpline; 3],
    shape: [usize; 3],
    dims: [usize; 3],
}

impl Splines {
    fn new(g: &Geometry, grid: &ControlGrid) -> Self {
        Self {
            axes: [AxisSpline::new(g, grid, 0), AxisSpline::new(g, grid, 1), AxisSpline::new(g, grid, 2)],
            shape: g.shape,
            dims: grid.dims,
        }
    }

    /// `u(x) = Σ_q β_q(x) c_q` at every working voxel.
    #[cfg(test)]
    fn evaluate(&self, c: &[[f64; 3]]) -> Vec<[f64; 3]> {
        let (mut out, mut along_k) = (Vec::new(), Vec::new());
        self.evaluate_into(c, &mut out, &mut along_k);
        out
    }

    /// [`Self::evaluate`] into `out`, through `along_k` (both resized; their allocations are reused).
    fn evaluate_into(&self, c: &[[f64; 3]], out: &mut Vec<[f64; 3]>, along_k: &mut Vec<[f64; 3]>) {
        let [nx, ny, nz] = self.shape;
        let [dx, dy, _] = self.dims;
        // Along k: (cx, cy, k); every value is written.
        along_k.resize(dx * dy * nz, [0.0; 3]);
        let a = &mut *along_k;
        a.par_chunks_mut(dx * dy).enumerate().for_each(|(k, s)| {
            let (k0, wk) = (self.axes[2].first[k], self.axes[2].w[k]);
            for (t, o) in s.iter_mut().enumerate() {
                *o = sum4(&wk, |q| c[t + dx * dy * (k0 + q)]);
            }
        });
        // Along j, then i.
        out.resize(nx * ny * nz, [0.0; 3]);
        out.par_chunks_mut(nx * ny).enumerate().for_each(|(k, s)| {
            let plane = &a[dx * dy * k..dx * dy * (k + 1)];
            let mut row = vec![[0.0; 3]; dx];
            for j in 0..ny {
                let (j0, wj) = (self.axes[1].first[j], self.axes[1].w[j]);
                for (cx, r) in row.iter_mut().enumerate() {
                    *r = sum4(&wj, |q| plane[cx + dx * (j0 + q)]);
                }
                for i in 0..nx {
                    let (i0, wi) = (self.axes[0].first[i], self.axes[0].w[i]);
                    s[i + nx * j] = sum4(&wi, |q| row[i0 + q]);
                }
            }
        });
    }

    /// The transpose: `G_q = Σ_x β_q(x) f(x)`.
    fn project(&self, f: &[[f64; 3]]) -> Vec<[f64; 3]> {
        let [nx, ny, nz] = self.shape;
        let [dx, dy, dz] = self.dims;
        // Per slice k: along i then j into a (cx, cy) plane.
        let planes: Vec<Vec<[f64; 3]>> = (0..nz)
            .into_par_iter()
            .map(|k| {
                let mut plane = vec![[0.0; 3]; dx * dy];
                let mut row = vec![[0.0; 3]; dx];
                for j in 0..ny {
                    row.iter_mut().for_each(|r| *r = [0.0; 3]);
                    for i in 0..nx {
                        let v = f[i + nx * (j + ny * k)];
                        let (i0, wi) = (self.axes[0].first[i], self.axes[0].w[i]);
                        for q in 0..4 {
                            add(&mut row[i0 + q], wi[q], v);
                        }
                    }
                    let (j0, wj) = (self.axes[1].first[j], self.axes[1].w[j]);
                    for q in 0..4 {
                        for cx in 0..dx {
                            let r = row[cx];
                            add(&mut plane[cx + dx * (j0 + q)], wj[q], r);
                        }
                    }
                }
                plane
            })
            .collect();
        let mut out = vec![[0.0; 3]; dx * dy * dz];
        for (k, plane) in planes.iter().enumerate() {
            let (k0, wk) = (self.axes[2].first[k], self.axes[2].w[k]);
            for q in 0..4 {
                for (t, v) in plane.iter().enumerate() {
                    add(&mut out[t + dx * dy * (k0 + q)], wk[q], *v);
                }
            }
        }
        out
    }
}

#[inline]
fn sum4(w: &[f64; 4], at: impl Fn(usize) -> [f64; 3]) -> [f64; 3] {
    let mut o = [0.0; 3];
    for (q, wq) in w.iter().enumerate() {
        add(&mut o, *wq, at(q));
    }
    o
}

#[inline]
fn add(o: &mut [f64; 3], w: f64, v: [f64; 3]) {
    o[0] += w * v[0];
    o[1] += w * v[1];
    o[2] += w * v[2];
}

/// Everything fixed during one level's refinement.
pub struct RefineInput<'a> {
    /// The working grid (axes shared with the control grid).
    pub geometry: &'a Geometry,
    /// Fixed intensities on the working grid.
    pub fixed: &'a [f32],
    /// `J ∘ T_prev` on the working grid: the atlas through the transform before the one refined.
    pub warped: &'a [f32],
    /// The level's control grid.
    pub grid: &'a ControlGrid,
    /// Criterion.
    pub criterion: RefineCriterion,
    /// The control displacements the refinement starts from, one per control point of `grid` (mm):
    /// the labels of the transform it replaces; all zero for a new transform.
    pub start: &'a [[f64; 3]],
}

/// The similarity part of the cost and its derivative with respect to each warped intensity.
struct Criterion<'a> {
    input: &'a RefineInput<'a>,
    r: usize,
    counts: Vec<f64>,
    /// Window mean and centred sum of squares of the fixed image (LNCC).
    fixed_mean: Vec<f64>,
    fixed_var: Vec<f64>,
}

impl<'a> Criterion<'a> {
    fn new(input: &'a RefineInput<'a>, r: usize) -> Self {
        let shape = input.geometry.shape;
        if input.criterion == RefineCriterion::Ssd {
            return Self { input, r, counts: vec![], fixed_mean: vec![], fixed_var: vec![] };
        }
        let counts = box_count(shape, [r; 3]);
        let f: Vec<f64> = input.fixed.iter().map(|v| *v as f64).collect();
        let s1 = box_sum(&f, shape, [r; 3]);
        let s2 = box_sum(&f.iter().map(|v| v * v).collect::<Vec<_>>(), shape, [r; 3]);
        let fixed_mean: Vec<f64> = s1.iter().zip(&counts).map(|(s, n)| s / n).collect();
        let fixed_var: Vec<f64> =
            s2.iter().zip(&s1).zip(&counts).map(|((s2, s1), n)| s2 - s1 * s1 / n).collect();
        Self { input, r, counts, fixed_mean, fixed_var }
    }

    /// Cost (lower is better) for warped intensities `j`, and `∂cost/∂J(x)` into `b.dj`.
    fn eval(&self, j: &[f64], b: &mut CriterionBuffers) -> f64 {
        let fixed = self.input.fixed;
        let n = j.len() as f64;
        let dj = &mut b.dj;
        dj.resize(j.len(), 0.0);
        match self.input.criterion {
            RefineCriterion::Ssd => {
                dj.par_iter_mut()
                    .zip(j.par_iter().zip(fixed))
                    .for_each(|(d, (a, f))| *d = 2.0 * (a - *f as f64) / n);
                j.par_iter().zip(fixed).map(|(a, f)| (a - *f as f64).powi(2)).sum::<f64>() / n
            }
            RefineCriterion::Lncc => {
                let shape = self.input.geometry.shape;
                // Σ J, Σ J² and Σ I·J over every window, interleaved and boxed together.
                let (sums, scratch, cc) = (&mut b.sums, &mut b.scratch, &mut b.cc);
                sums.resize(3 * j.len(), 0.0);
                sums.par_chunks_mut(3 * FILL_CHUNK)
                    .zip(j.par_chunks(FILL_CHUNK).zip(fixed.par_chunks(FILL_CHUNK)))
                    .for_each(|(s, (j, fixed))| {
                        for ((s, &a), &f) in s.chunks_exact_mut(3).zip(j).zip(fixed) {
                            s.copy_from_slice(&[a, a * a, a * f as f64]);
                        }
                    });
                scratch.resize(sums.len(), 0.0);
                for axis in 0..3 {
                    box_axis_fields_into(sums, scratch, 3, shape, axis, self.r);
                    std::mem::swap(sums, scratch);
                }
                let sums = &*sums;
                cc.resize(j.len(), 0.0);
                dj.par_iter_mut().zip(cc.par_iter_mut()).enumerate().for_each(|(o, (d, cc))| {
                    let (sj, sjj, sij) = (sums[3 * o], sums[3 * o + 1], sums[3 * o + 2]);
                    let c = self.counts[o];
                    let (mi, mj) = (self.fixed_mean[o], sj / c);
                    let a = sij - c * mi * mj;
                    let b = self.fixed_var[o] + LNCC_EPS * c;
                    let v = sjj - sj * sj / c + LNCC_EPS * c;
                    *cc = a * a / (b * v);
                    // ANTs' derivative at the window centre.
                    *d = -2.0 * a / (b * v) * ((fixed[o] as f64 - mi) - a / v * (j[o] - mj)) / n;
                });
                // In voxel order (deterministic).
                -cc.iter().sum::<f64>() / n
            }
        }
    }
}

/// Voxels per task when the LNCC's interleaved sums are filled.
const FILL_CHUNK: usize = 1 << 14;

/// The criterion's buffers, kept across a level's iterations.
#[derive(Default)]
struct CriterionBuffers {
    dj: Vec<f64>,
    sums: Vec<f64>,
    scratch: Vec<f64>,
    cc: Vec<f64>,
}

/// A level's per-iteration buffers, allocated once: on a large working grid (3.5 M voxels on the
/// whole brain) fresh ones cost page faults at every iteration.
#[derive(Default)]
struct Buffers {
    u: Vec<[f64; 3]>,
    along_k: Vec<[f64; 3]>,
    j: Vec<f64>,
    gidx: Vec<[f64; 3]>,
    criterion: CriterionBuffers,
}

/// Sample a scalar field on a grid at a continuous index (clamped to the grid's edge).
#[inline]
fn sample_clamped(f: &[f32], shape: [usize; 3], q: [f64; 3]) -> (f64, [f64; 3]) {
    let mut lo = [0usize; 3];
    let mut t = [0f64; 3];
    for a in 0..3 {
        let n = shape[a];
        let b = if q[a].is_finite() { q[a].clamp(0.0, (n - 1) as f64) } else { 0.0 };
        // `b ≥ 0`: the cast truncates, the floor.
        lo[a] = (b as usize).min(n.saturating_sub(2));
        t[a] = if n > 1 { b - lo[a] as f64 } else { 0.0 };
    }
    let at = |i: usize, j: usize, k: usize| {
        let (i, j, k) = (i.min(shape[0] - 1), j.min(shape[1] - 1), k.min(shape[2] - 1));
        f[i + shape[0] * (j + shape[1] * k)] as f64
    };
    let c = |a: usize, b: usize, c: usize| at(lo[0] + a, lo[1] + b, lo[2] + c);
    let (c000, c100, c010, c110) = (c(0, 0, 0), c(1, 0, 0), c(0, 1, 0), c(1, 1, 0));
    let (c001, c101, c011, c111) = (c(0, 0, 1), c(1, 0, 1), c(0, 1, 1), c(1, 1, 1));
    let [x, y, z] = t;
    let l = |a: f64, b: f64, s: f64| a + s * (b - a);
    let v = l(l(l(c000, c100, x), l(c010, c110, x), y), l(l(c001, c101, x), l(c011, c111, x), y), z);
    // Index-space gradient of the trilinear interpolant.
    let gx = l(l(c100 - c000, c110 - c010, y), l(c101 - c001, c111 - c011, y), z);
    let gy = l(l(c010 - c000, c110 - c100, x), l(c011 - c001, c111 - c101, x), z);
    let gz = l(l(c001 - c000, c101 - c100, x), l(c011 - c010, c111 - c110, x), y);
    (v, [gx, gy, gz])
}

/// Refine one level: the elementary transform (on `input.grid`, in place of the one whose control
/// displacements are `input.start`) that lowers the criterion, or `None` when no iteration lowered
/// it (the transform at `input.start` stays).
pub fn refine_level(
    input: &RefineInput,
    params: &RefineParams,
    iterations: usize,
) -> Option<(BSplineFfd, RefineReport)> {
    if iterations == 0 {
        return None;
    }
    let g = input.geometry;
    let grid = input.grid;
    let start = input.start;
    assert_eq!(start.len(), grid.len(), "one starting displacement per control point");
    let splines = Splines::new(g, grid);
    let criterion = Criterion::new(input, params.window_radius);
    let to_idx = g.world_to_index_map();
    let zero = to_idx.apply([0.0; 3]);
    // mm displacement → index offset, and index gradient → world gradient (orthonormal axes).
    let dir = g.direction;
    let sp = g.spacing;
    let edges = grid.edges();
    let delta = grid.spacing;
    let penalty = |c: &[[f64; 3]]| -> (f64, Vec<[f64; 3]>) {
        let mut grad = vec![[0.0; 3]; c.len()];
        if params.smoothness == 0.0 || edges.is_empty() {
            return (0.0, grad);
        }
        let w = params.smoothness / (edges.len() as f64 * delta * delta);
        let mut e = 0.0;
        for [p, q] in &edges {
            let (p, q) = (*p as usize, *q as usize);
            for r in 0..3 {
                // The change from the labels, edge by edge.
                let d = (c[p][r] - start[p][r]) - (c[q][r] - start[q][r]);
                e += w * d * d;
                grad[p][r] += 2.0 * w * d;
                grad[q][r] -= 2.0 * w * d;
            }
        }
        (e, grad)
    };
    // The cost at `c`, leaving in `b` what its gradient needs (see `gradient`).
    let evaluate = |c: &[[f64; 3]], b: &mut Buffers| -> f64 {
        let Buffers { u, along_k, j, gidx, criterion: cb } = b;
        splines.evaluate_into(c, u, along_k);
        let u = &*u;
        let [nx, ny, _] = g.shape;
        // The warped intensity at x + u(x) and its index gradient, one slice per task.
        j.resize(u.len(), 0.0);
        gidx.resize(u.len(), [0.0; 3]);
        j.par_chunks_mut(nx * ny).zip(gidx.par_chunks_mut(nx * ny)).enumerate().for_each(|(k, (js, gs))| {
            for jj in 0..ny {
                for i in 0..nx {
                    let o = i + nx * jj;
                    let off = to_idx.apply(u[o + nx * ny * k]);
                    let q = [
                        i as f64 + off[0] - zero[0],
                        jj as f64 + off[1] - zero[1],
                        k as f64 + off[2] - zero[2],
                    ];
                    let (v, gr) = sample_clamped(input.warped, g.shape, q);
                    js[o] = v;
                    gs[o] = gr;
                }
            }
        });
        let cost = criterion.eval(j, cb);
        cost + penalty(c).0
    };
    // The gradient at `c`, from what `evaluate(c)` left in `b` (only for the points kept: a rejected
    // trial's is never needed).
    let gradient = |c: &[[f64; 3]], b: &mut Buffers| -> Vec<[f64; 3]> {
        let (gidx, dj) = (&mut b.gidx, &b.criterion.dj);
        let pg = penalty(c).1;
        // ∂cost/∂J · ∇J in world coordinates, in place of the index gradients.
        gidx.par_iter_mut().zip(dj.par_iter()).for_each(|(gi, d)| {
            // World gradient = D · (index gradient / spacing).
            let s = [gi[0] / sp[0], gi[1] / sp[1], gi[2] / sp[2]];
            let w = [0, 1, 2].map(|r| dir[r][0] * s[0] + dir[r][1] * s[1] + dir[r][2] * s[2]);
            *gi = [d * w[0], d * w[1], d * w[2]];
        });
        let mut grad = splines.project(gidx);
        for (gq, pq) in grad.iter_mut().zip(&pg) {
            add(gq, 1.0, *pq);
        }
        grad
    };
    let limit = MAX_FRACTION * delta;
    let mut c = start.to_vec();
    let mut buffers = Buffers::default();
    let cost_before = evaluate(&c, &mut buffers);
    let mut grad = gradient(&c, &mut buffers);
    let mut cost = cost_before;
    let mut step = params.initial_step_fraction * delta;
    let mut accepted = 0;
    for _ in 0..iterations {
        let gmax = grad.iter().map(|v| (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt()).fold(0.0, f64::max);
        if gmax <= 0.0 || !gmax.is_finite() {
            break;
        }
        let trial: Vec<[f64; 3]> = c
            .iter()
            .zip(&grad)
            .map(|(ci, gi)| {
                let v = [0, 1, 2].map(|r| ci[r] - step * gi[r] / gmax);
                let n = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
                if n > limit {
                    v.map(|x| x * limit / n)
                } else {
                    v
                }
            })
            .collect();
        let tc = evaluate(&trial, &mut buffers);
        if tc < cost {
            grad = gradient(&trial, &mut buffers);
            c = trial;
            cost = tc;
            accepted += 1;
            step *= 1.2;
        } else {
            step *= 0.5;
            if step < 1e-4 * delta {
                break;
            }
        }
    }
    if accepted == 0 {
        return None;
    }
    let ffd = BSplineFfd { grid: grid.clone(), coefficients: c };
    let report =
        RefineReport { cost_before, cost_after: cost, accepted, max_displacement_mm: ffd.max_coefficient() };
    Some((ffd, report))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn projection_is_the_transpose_of_evaluation() {
        let g = Geometry::new([13, 11, 7], [1.5, 1.5, 3.0], [-9.0, -8.0, -10.0]).unwrap();
        let grid = ControlGrid::covering(&g, 6.0);
        let s = Splines::new(&g, &grid);
        let c: Vec<[f64; 3]> =
            (0..grid.len()).map(|p| [(p as f64 * 0.37).sin(), (p as f64).cos(), 0.1]).collect();
        let f: Vec<[f64; 3]> =
            (0..g.len()).map(|o| [(o as f64 * 0.11).cos(), 0.3, (o as f64 * 0.7).sin()]).collect();
        let u = s.evaluate(&c);
        let pf = s.project(&f);
        let lhs: f64 = u.iter().zip(&f).map(|(a, b)| a[0] * b[0] + a[1] * b[1] + a[2] * b[2]).sum();
        let rhs: f64 = c.iter().zip(&pf).map(|(a, b)| a[0] * b[0] + a[1] * b[1] + a[2] * b[2]).sum();
        assert!((lhs - rhs).abs() < 1e-9 * lhs.abs().max(1.0), "{lhs} vs {rhs}");
        // Evaluation agrees with the B-spline transform itself.
        let ffd = BSplineFfd { grid: grid.clone(), coefficients: c };
        for o in [0, 17, 400, g.len() - 1] {
            let (i, j, k) = (o % 13, (o / 13) % 11, o / 143);
            let d = ffd.displacement(g.index_to_world([i as f64, j as f64, k as f64]));
            assert!((0..3).all(|r| (d[r] - u[o][r]).abs() < 1e-12));
        }
    }

    #[test]
    fn refinement_recovers_a_smooth_shift() {
        // Fixed: a blob; warped: the same blob 1.2 mm along x. The refinement must move by about that.
        let g = Geometry::new([40, 40, 30], [1.0, 1.0, 1.0], [-20.0, -20.0, -15.0]).unwrap();
        let blob = |x: f64, y: f64, z: f64| (-(x * x + y * y + z * z) / 60.0).exp() + 0.3 * (x / 3.0).sin();
        let mut fixed = vec![0f32; g.len()];
        let mut warped = vec![0f32; g.len()];
        for k in 0..30 {
            for j in 0..40 {
                for i in 0..40 {
                    let p = g.index_to_world([i as f64, j as f64, k as f64]);
                    fixed[g.offset(i, j, k)] = blob(p[0], p[1], p[2]) as f32;
                    warped[g.offset(i, j, k)] = blob(p[0] - 1.2, p[1], p[2]) as f32;
                }
            }
        }
        let grid = ControlGrid::covering(&g, 10.0);
        for criterion in [RefineCriterion::Lncc, RefineCriterion::Ssd] {
            let start = vec![[0.0; 3]; grid.len()];
            let input = RefineInput {
                geometry: &g,
                fixed: &fixed,
                warped: &warped,
                grid: &grid,
                criterion,
                start: &start,
            };
            let params = RefineParams { iterations: 200, smoothness: 0.0, ..RefineParams::default() };
            let (ffd, rep) =
                refine_level(&input, &params, params.iterations).expect("the cost can be lowered");
            assert!(rep.cost_after < rep.cost_before);
            // J∘E ≈ I needs E(x) = x + (1.2, 0, 0) near the centre. SSD stalls at 1.02 mm: the
            // gradient of the trilinear interpolant jumps where the shift crosses a voxel (1 mm), so
            // plain gradient steps stop there; LNCC reaches 1.2 within 0.1.
            let d = ffd.displacement([0.0, 0.0, 0.0]);
            let tol = if criterion == RefineCriterion::Ssd { 0.25 } else { 0.1 };
            assert!((d[0] - 1.2).abs() < tol && d[1].abs() < 0.1 && d[2].abs() < 0.1, "{criterion:?}: {d:?}");
        }
    }

    #[test]
    fn refinement_continues_from_the_labels_it_replaces() {
        // The shift of `refinement_recovers_a_smooth_shift`, half of it already in the labels: the
        // refined transform carries the whole shift, and its first cost is the labels' own.
        let g = Geometry::new([40, 40, 30], [1.0, 1.0, 1.0], [-20.0, -20.0, -15.0]).unwrap();
        let blob = |x: f64, y: f64, z: f64| (-(x * x + y * y + z * z) / 60.0).exp() + 0.3 * (x / 3.0).sin();
        let mut fixed = vec![0f32; g.len()];
        let mut warped = vec![0f32; g.len()];
        for k in 0..30 {
            for j in 0..40 {
                for i in 0..40 {
                    let p = g.index_to_world([i as f64, j as f64, k as f64]);
                    fixed[g.offset(i, j, k)] = blob(p[0], p[1], p[2]) as f32;
                    warped[g.offset(i, j, k)] = blob(p[0] - 1.2, p[1], p[2]) as f32;
                }
            }
        }
        let grid = ControlGrid::covering(&g, 10.0);
        let zero = vec![[0.0; 3]; grid.len()];
        let half = vec![[0.6, 0.0, 0.0]; grid.len()];
        let params = RefineParams { iterations: 200, smoothness: 0.05, ..RefineParams::default() };
        let run = |start: &[[f64; 3]]| {
            let input = RefineInput {
                geometry: &g,
                fixed: &fixed,
                warped: &warped,
                grid: &grid,
                criterion: RefineCriterion::Lncc,
                start,
            };
            refine_level(&input, &params, params.iterations).expect("the cost can be lowered")
        };
        let (from_zero, rep_zero) = run(&zero);
        let (from_half, rep_half) = run(&half);
        assert!(rep_half.cost_before < rep_zero.cost_before, "{rep_half:?} vs {rep_zero:?}");
        for ffd in [&from_zero, &from_half] {
            let d = ffd.displacement([0.0, 0.0, 0.0]);
            assert!((d[0] - 1.2).abs() < 0.1 && d[1].abs() < 0.1 && d[2].abs() < 0.1, "{d:?}");
        }
        // Never beyond the bound, labels and refinement together: from labels just above it, every
        // accepted step is clamped to it.
        let far = vec![[3.85, 1.0, 0.0]; grid.len()];
        let input = RefineInput {
            geometry: &g,
            fixed: &fixed,
            warped: &warped,
            grid: &grid,
            criterion: RefineCriterion::Lncc,
            start: &far,
        };
        let (ffd, _) = refine_level(&input, &params, params.iterations).expect("the cost can be lowered");
        assert!(ffd.max_coefficient() <= MAX_FRACTION * 10.0 + 1e-12, "{}", ffd.max_coefficient());
    }
}
