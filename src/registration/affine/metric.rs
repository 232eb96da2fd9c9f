//! Similarity of the fixed (subject) samples and the moving (atlas) image under an affine map, with
//! its analytic gradient: normalised cross-correlation and Mattes mutual information.
//!
//! Both metrics are "higher is better". Their gradient with respect to the map `y = A·r + o` (with
//! `r = x − c` the sample position relative to the transform centre, LPS mm) is returned as
//! `∂M/∂A` (3×3) and `∂M/∂o` (3): per sample `i`, `∂M/∂m_i · ∇J(y_i) · (r_iᵀ, 1)`. The optimiser chains
//! that to any parametrisation. Samples mapped outside the moving image are left out (as ITK does);
//! the number that counted is reported.
//!
//! Determinism: every sum is taken per fixed-size chunk of samples, and the per-chunk partial sums
//! are added in chunk order, so the result does not depend on the number of threads.

use nalgebra::{Matrix3, Vector3};
use rayon::prelude::*;

use crate::volume::{Volume, WorldToIndex};

/// Samples per chunk of the parallel passes (fixed, so sums are reproducible).
const CHUNK: usize = 1024;
/// At most this many partial joint histograms are kept per MI evaluation (memory bound: 64 × bins²
/// f64). The chunk length derives from the sample count only, so sums stay reproducible.
const MI_MAX_PARTIALS: usize = 64;
/// Padding bins at each end of the moving-image histogram axis (cubic B-spline support, as ITK).
const MI_PAD: usize = 2;

/// Which similarity, with its settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) enum MetricKind {
    /// Pearson correlation of fixed and moving values over the valid samples.
    Ncc,
    /// Mattes mutual information with `bins` histogram bins per image.
    MutualInformation { bins: usize },
}

/// A fixed set of subject sample points with their fixed-image values.
#[derive(Debug, Clone)]
pub(crate) struct SampleSet {
    /// Position relative to the transform centre (LPS mm).
    pub rel: Vec<[f64; 3]>,
    /// Fixed image value at the sample.
    pub value: Vec<f64>,
}

impl SampleSet {
    /// `mean(r rᵀ)` over the samples (mm²), for parameter scales.
    pub fn second_moment(&self) -> Matrix3<f64> {
        let n = self.rel.len().max(1) as f64;
        let partial: Vec<Matrix3<f64>> = self
            .rel
            .par_chunks(CHUNK)
            .map(|c| {
                c.iter()
                    .fold(Matrix3::zeros(), |acc, r| acc + Vector3::from(*r) * Vector3::from(*r).transpose())
            })
            .collect();
        partial.iter().fold(Matrix3::zeros(), |a, b| a + b) / n
    }
}

/// Value and gradient of a metric.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Evaluation {
    /// Metric value (NCC in [−1, 1], or MI in nats); higher is better.
    pub value: f64,
    /// ∂value/∂A.
    pub d_a: Matrix3<f64>,
    /// ∂value/∂o (per mm).
    pub d_o: Vector3<f64>,
    /// Samples that fell inside the moving image.
    pub valid: usize,
}

/// Moving value and world-space gradient at one sample; `m` is NaN when the sample fell outside.
#[derive(Debug, Clone, Copy)]
struct MovingSample {
    m: f64,
    g: [f64; 3],
}

/// The moving image with what the metric needs precomputed.
pub(crate) struct Evaluator<'a> {
    samples: &'a SampleSet,
    moving: &'a Volume,
    to_index: WorldToIndex,
    /// `M⁻ᵀ`-style map from index-space gradient to LPS gradient: `∇_world = gt · ∇_ijk`.
    grad_to_world: Matrix3<f64>,
    kind: MetricKind,
    /// Fixed histogram bin per sample (MI only).
    fixed_bin: Vec<u16>,
    /// Moving intensity range (MI only): min and bin width.
    moving_min: f64,
    moving_bin_width: f64,
    buffer: Vec<MovingSample>,
}

impl<'a> Evaluator<'a> {
    /// Prepare an evaluator. `fixed_range` and `moving_range` are the (min, max) intensities of the
    /// two level images, used by MI to place its bins.
    pub fn new(
        samples: &'a SampleSet,
        moving: &'a Volume,
        kind: MetricKind,
        fixed_range: (f64, f64),
        moving_range: (f64, f64),
    ) -> Self {
        let g = &moving.geometry;
        let inv = g.linear().try_inverse().unwrap_or_else(Matrix3::identity);
        let (mut fixed_bin, mut moving_min, mut moving_bin_width) = (Vec::new(), 0.0, 1.0);
        if let MetricKind::MutualInformation { bins } = kind {
            let (lo, hi) = fixed_range;
            let w = if hi > lo { (hi - lo) / bins as f64 } else { 1.0 };
            fixed_bin = samples
                .value
                .iter()
                .map(|&f| (((f - lo) / w).floor().max(0.0) as usize).min(bins - 1) as u16)
                .collect();
            moving_min = moving_range.0;
            let span = moving_range.1 - moving_range.0;
            moving_bin_width = if span > 0.0 { span / (bins - 2 * MI_PAD) as f64 } else { 1.0 };
        }
        Self {
            samples,
            moving,
            to_index: g.world_to_index_map(),
            grad_to_world: inv.transpose(),
            kind,
            fixed_bin,
            moving_min,
            moving_bin_width,
            buffer: vec![MovingSample { m: f64::NAN, g: [0.0; 3] }; samples.rel.len()],
        }
    }

    /// Evaluate the metric and its gradient for `y = A·r + o`.
    pub fn evaluate(&mut self, a: &Matrix3<f64>, o: &Vector3<f64>) -> Evaluation {
        self.sample_moving(a, o);
        match self.kind {
            MetricKind::Ncc => self.ncc(),
            MetricKind::MutualInformation { bins } => self.mutual_information(bins),
        }
    }

    fn sample_moving(&mut self, a: &Matrix3<f64>, o: &Vector3<f64>) {
        let (moving, to_index, gt) = (self.moving, self.to_index, self.grad_to_world);
        let shape = moving.geometry.shape;
        let data = moving.as_slice();
        self.buffer.par_chunks_mut(CHUNK).zip(self.samples.rel.par_chunks(CHUNK)).for_each(|(out, rel)| {
            for (s, r) in out.iter_mut().zip(rel) {
                let y = a * Vector3::from(*r) + o;
                *s = match sample_with_gradient(data, shape, to_index.apply(y.into())) {
                    Some((m, gi)) => MovingSample { m, g: (gt * Vector3::from(gi)).into() },
                    None => MovingSample { m: f64::NAN, g: [0.0; 3] },
                };
            }
        });
    }

    /// Gradient of the value given `∂M/∂m_i` per sample (`weight`, 0 for invalid samples).
    fn chain(&self, weight: impl Fn(usize, &MovingSample) -> f64 + Sync) -> (Matrix3<f64>, Vector3<f64>) {
        let partial: Vec<(Matrix3<f64>, Vector3<f64>)> = self
            .buffer
            .par_chunks(CHUNK)
            .zip(self.samples.rel.par_chunks(CHUNK))
            .enumerate()
            .map(|(c, (buf, rel))| {
                let mut da = Matrix3::zeros();
                let mut d_o = Vector3::zeros();
                for (n, (s, r)) in buf.iter().zip(rel).enumerate() {
                    if s.m.is_nan() {
                        continue;
                    }
                    let wg = Vector3::from(s.g) * weight(c * CHUNK + n, s);
                    da += wg * Vector3::from(*r).transpose();
                    d_o += wg;
                }
                (da, d_o)
            })
            .collect();
        partial.iter().fold((Matrix3::zeros(), Vector3::zeros()), |(a, b), (c, d)| (a + c, b + d))
    }

    fn ncc(&self) -> Evaluation {
        let fixed = &self.samples.value;
        let partial: Vec<[f64; 6]> = self
            .buffer
            .par_chunks(CHUNK)
            .zip(fixed.par_chunks(CHUNK))
            .map(|(buf, f)| {
                let mut s = [0.0; 6];
                for (b, &fv) in buf.iter().zip(f) {
                    if !b.m.is_nan() {
                        s[0] += 1.0;
                        s[1] += fv;
                        s[2] += b.m;
                        s[3] += fv * fv;
                        s[4] += b.m * b.m;
                        s[5] += fv * b.m;
                    }
                }
                s
            })
            .collect();
        let mut t = [0.0; 6];
        for p in &partial {
            for (a, b) in t.iter_mut().zip(p) {
                *a += b;
            }
        }
        let n = t[0];
        let valid = n as usize;
        let zero = Evaluation { value: 0.0, d_a: Matrix3::zeros(), d_o: Vector3::zeros(), valid };
        if n < 2.0 {
            return zero;
        }
        let (fm, mm) = (t[1] / n, t[2] / n);
        let sff = (t[3] - n * fm * fm).max(0.0);
        let smm = (t[4] - n * mm * mm).max(0.0);
        let sfm = t[5] - n * fm * mm;
        let denom = (sff * smm).sqrt();
        if denom.is_nan() || denom <= 1e-300 {
            return zero;
        }
        let value = sfm / denom;
        let ratio = sfm / smm;
        // ∂NCC/∂m_i = ((f_i − f̄) − (Sfm/Smm)(m_i − m̄)) / √(Sff·Smm)
        let (d_a, d_o) = self.chain(|i, s| ((fixed[i] - fm) - ratio * (s.m - mm)) / denom);
        Evaluation { value, d_a, d_o, valid }
    }

    fn mutual_information(&self, bins: usize) -> Evaluation {
        let (mmin, width) = (self.moving_min, self.moving_bin_width);
        let fixed_bin = &self.fixed_bin;
        let moving_pos =
            |m: f64| ((m - mmin) / width + MI_PAD as f64).clamp(MI_PAD as f64, (bins - MI_PAD) as f64);
        // Joint histogram, box kernel on the fixed axis, cubic B-spline on the moving axis.
        let chunk = self.buffer.len().div_ceil(MI_MAX_PARTIALS).max(CHUNK);
        let partial: Vec<(Vec<f64>, f64)> = self
            .buffer
            .par_chunks(chunk)
            .zip(fixed_bin.par_chunks(chunk))
            .map(|(buf, fb)| {
                let mut h = vec![0.0; bins * bins];
                let mut n = 0.0;
                for (s, &fbin) in buf.iter().zip(fb) {
                    if s.m.is_nan() {
                        continue;
                    }
                    n += 1.0;
                    let u = moving_pos(s.m);
                    let k0 = u.floor() as usize - 1;
                    let row = &mut h[fbin as usize * bins..(fbin as usize + 1) * bins];
                    for (k, cell) in row.iter_mut().enumerate().take((k0 + 4).min(bins)).skip(k0) {
                        *cell += bspline3(k as f64 - u);
                    }
                }
                (h, n)
            })
            .collect();
        let mut joint = vec![0.0; bins * bins];
        let mut n = 0.0;
        for (h, c) in &partial {
            n += c;
            for (a, b) in joint.iter_mut().zip(h) {
                *a += b;
            }
        }
        let valid = n as usize;
        if valid == 0 {
            return Evaluation { value: 0.0, d_a: Matrix3::zeros(), d_o: Vector3::zeros(), valid };
        }
        joint.iter_mut().for_each(|p| *p /= n);
        let pf: Vec<f64> = (0..bins).map(|i| joint[i * bins..(i + 1) * bins].iter().sum()).collect();
        let pm: Vec<f64> = (0..bins).map(|k| (0..bins).map(|i| joint[i * bins + k]).sum()).collect();
        let mut value = 0.0;
        // log(p(ι,κ) / p_m(κ)): the factor of ∂p in dMI (the p_f and normalisation terms cancel).
        let mut log_ratio = vec![0.0; bins * bins];
        for i in 0..bins {
            for k in 0..bins {
                let p = joint[i * bins + k];
                if p > 0.0 && pf[i] > 0.0 && pm[k] > 0.0 {
                    value += p * (p / (pf[i] * pm[k])).ln();
                    log_ratio[i * bins + k] = (p / pm[k]).ln();
                }
            }
        }
        // ∂MI/∂m_i = −1/(N·Δm) · Σ_κ β3′(κ − u_i) · log(p(ι_i, κ) / p_m(κ))
        let scale = -1.0 / (n * width);
        let (d_a, d_o) = self.chain(|i, s| {
            let u = moving_pos(s.m);
            let k0 = u.floor() as usize - 1;
            let row = &log_ratio[fixed_bin[i] as usize * bins..(fixed_bin[i] as usize + 1) * bins];
            let mut acc = 0.0;
            for (k, lr) in row.iter().enumerate().take((k0 + 4).min(bins)).skip(k0) {
                acc += bspline3_derivative(k as f64 - u) * lr;
            }
            scale * acc
        });
        Evaluation { value, d_a, d_o, valid }
    }
}

/// Cubic B-spline kernel β³(u), support (−2, 2).
#[inline]
fn bspline3(u: f64) -> f64 {
    let a = u.abs();
    if a < 1.0 {
        (4.0 - 6.0 * a * a + 3.0 * a * a * a) / 6.0
    } else if a < 2.0 {
        let b = 2.0 - a;
        b * b * b / 6.0
    } else {
        0.0
    }
}

/// dβ³/du.
#[inline]
fn bspline3_derivative(u: f64) -> f64 {
    let a = u.abs();
    if a < 1.0 {
        -2.0 * u + 1.5 * u * a
    } else if a < 2.0 {
        let b = 2.0 - a;
        -0.5 * b * b * u.signum()
    } else {
        0.0
    }
}

/// Trilinear value and its index-space gradient at a continuous index; `None` outside the voxel
/// footprints `[-0.5, n − 0.5]` (same inside rule and edge repeat as [`Volume::sample_linear`]). In
/// the repeated-edge margin the gradient along that axis is zero, as is the interpolant's.
#[inline]
pub(crate) fn sample_with_gradient(
    data: &[f32],
    shape: [usize; 3],
    ijk: [f64; 3],
) -> Option<(f64, [f64; 3])> {
    let mut i0 = [0usize; 3];
    let mut i1 = [0usize; 3];
    let mut f = [0f64; 3];
    let mut live = [0f64; 3];
    for a in 0..3 {
        let (x, n) = (ijk[a], shape[a]);
        if !(x >= -0.5 && x <= n as f64 - 0.5) {
            return None;
        }
        if n == 1 {
            continue;
        }
        let xc = x.clamp(0.0, (n - 1) as f64);
        let lo = (xc.floor() as usize).min(n - 2);
        i0[a] = lo;
        i1[a] = lo + 1;
        f[a] = xc - lo as f64;
        live[a] = if x == xc { 1.0 } else { 0.0 };
    }
    let (nx, nxy) = (shape[0], shape[0] * shape[1]);
    let at = |i: usize, j: usize, k: usize| data[i + nx * j + nxy * k] as f64;
    let c000 = at(i0[0], i0[1], i0[2]);
    let c100 = at(i1[0], i0[1], i0[2]);
    let c010 = at(i0[0], i1[1], i0[2]);
    let c110 = at(i1[0], i1[1], i0[2]);
    let c001 = at(i0[0], i0[1], i1[2]);
    let c101 = at(i1[0], i0[1], i1[2]);
    let c011 = at(i0[0], i1[1], i1[2]);
    let c111 = at(i1[0], i1[1], i1[2]);
    let (fx, fy, fz) = (f[0], f[1], f[2]);
    let c00 = c000 + (c100 - c000) * fx;
    let c10 = c010 + (c110 - c010) * fx;
    let c01 = c001 + (c101 - c001) * fx;
    let c11 = c011 + (c111 - c011) * fx;
    let c0 = c00 + (c10 - c00) * fy;
    let c1 = c01 + (c11 - c01) * fy;
    let value = c0 + (c1 - c0) * fz;
    let dx0 = (c100 - c000) + ((c110 - c010) - (c100 - c000)) * fy;
    let dx1 = (c101 - c001) + ((c111 - c011) - (c101 - c001)) * fy;
    let gx = dx0 + (dx1 - dx0) * fz;
    let gy = (c10 - c00) + ((c11 - c01) - (c10 - c00)) * fz;
    let gz = c1 - c0;
    Some((value, [gx * live[0], gy * live[1], gz * live[2]]))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::volume::Geometry;

    #[test]
    fn trilinear_gradient_matches_value_and_finite_differences() {
        let a = 20f64.to_radians();
        let dir = [[a.cos(), -a.sin(), 0.0], [a.sin(), a.cos(), 0.0], [0.0, 0.0, 1.0]];
        let g = Geometry::with_direction([7, 6, 5], [1.0, 1.5, 4.0], [1.0, 2.0, 3.0], dir).unwrap();
        let v = Volume::from_fn(g, |i, j, k| {
            ((i * i) as f32 * 0.3 + (j * k) as f32 - (k * i) as f32 * 0.7).sin()
        });
        let s = v.geometry.shape;
        for p in [[1.3, 2.7, 1.1], [0.2, 4.4, 3.9], [5.5, 0.5, 2.5]] {
            let (val, grad) = sample_with_gradient(v.as_slice(), s, p).unwrap();
            assert!((val - v.sample_linear(p).unwrap() as f64).abs() < 1e-6);
            for ax in 0..3 {
                let h = 1e-5;
                let (mut lo, mut hi) = (p, p);
                lo[ax] -= h;
                hi[ax] += h;
                let fd = (sample_with_gradient(v.as_slice(), s, hi).unwrap().0
                    - sample_with_gradient(v.as_slice(), s, lo).unwrap().0)
                    / (2.0 * h);
                assert!((fd - grad[ax]).abs() < 1e-4, "axis {ax} at {p:?}: {fd} vs {}", grad[ax]);
            }
        }
        assert!(sample_with_gradient(v.as_slice(), s, [-0.6, 1.0, 1.0]).is_none());
        // Edge margin: value repeated, gradient zero along the clamped axis.
        let (_, g) = sample_with_gradient(v.as_slice(), s, [-0.3, 1.0, 1.0]).unwrap();
        assert_eq!(g[0], 0.0);
    }

    #[test]
    fn bspline_is_a_partition_of_unity_and_derivative_is_consistent() {
        for u in [2.0f64, 2.3, 3.75, 5.5] {
            let k0 = u.floor() as usize - 1;
            let s: f64 = (k0..k0 + 4).map(|k| bspline3(k as f64 - u)).sum();
            assert!((s - 1.0).abs() < 1e-12);
            let d: f64 = (k0..k0 + 4).map(|k| bspline3_derivative(k as f64 - u)).sum();
            assert!(d.abs() < 1e-12);
        }
        for u in [-1.7, -0.4, 0.3, 1.2] {
            let fd = (bspline3(u + 1e-6) - bspline3(u - 1e-6)) / 2e-6;
            assert!((fd - bspline3_derivative(u)).abs() < 1e-6);
        }
    }

    fn blob_setup() -> (SampleSet, Volume) {
        let g = Geometry::new([20, 18, 10], [2.0, 2.0, 3.0], [-20.0, -18.0, -15.0]).unwrap();
        let f = |p: [f64; 3]| {
            (-((p[0] - 3.0).powi(2) + (p[1] + 2.0).powi(2) * 1.5 + p[2].powi(2) * 0.7) / 80.0).exp()
        };
        let v =
            Volume::from_fn(g.clone(), |i, j, k| f(g.index_to_world([i as f64, j as f64, k as f64])) as f32);
        let mut rel = Vec::new();
        let mut value = Vec::new();
        for x in (-10..=10).step_by(2) {
            for y in (-8..=8).step_by(2) {
                for z in (-6..=6).step_by(3) {
                    let p = [x as f64 + 0.3, y as f64, z as f64];
                    rel.push(p);
                    value.push(f([p[0] * 1.05, p[1] - 1.0, p[2]]) * 2.0 + 1.0);
                }
            }
        }
        (SampleSet { rel, value }, v)
    }

    /// The analytic gradient of each metric agrees with central differences of its value.
    #[test]
    fn metric_gradients_match_finite_differences() {
        let (samples, moving) = blob_setup();
        for kind in [MetricKind::Ncc, MetricKind::MutualInformation { bins: 16 }] {
            let mut ev = Evaluator::new(&samples, &moving, kind, (1.0, 3.0), (0.0, 1.0));
            let a = Matrix3::new(1.02, 0.03, 0.0, -0.02, 0.98, 0.01, 0.0, 0.02, 1.0);
            let o = Vector3::new(0.7, -0.4, 0.2);
            let e = ev.evaluate(&a, &o);
            assert!(e.valid > samples.rel.len() / 2);
            let h = 1e-4;
            for ax in 0..3 {
                let mut d = Vector3::zeros();
                d[ax] = h;
                let fd = (ev.evaluate(&a, &(o + d)).value - ev.evaluate(&a, &(o - d)).value) / (2.0 * h);
                let tol = 1e-3 * e.d_o.norm().max(1e-3);
                assert!((fd - e.d_o[ax]).abs() < tol, "{kind:?} offset {ax}: fd {fd} vs {}", e.d_o[ax]);
            }
            for (r, c) in [(0, 0), (1, 2), (2, 1)] {
                let mut d = Matrix3::zeros();
                d[(r, c)] = h;
                let fd = (ev.evaluate(&(a + d), &o).value - ev.evaluate(&(a - d), &o).value) / (2.0 * h);
                let tol = 1e-3 * e.d_a.norm().max(1e-3);
                assert!((fd - e.d_a[(r, c)]).abs() < tol, "{kind:?} A{r}{c}: fd {fd} vs {}", e.d_a[(r, c)]);
            }
        }
    }

    #[test]
    fn ncc_is_one_for_an_affine_copy_and_mi_drops_when_misaligned() {
        let (samples, moving) = blob_setup();
        let a = Matrix3::from_diagonal(&Vector3::new(1.05, 1.0, 1.0));
        let o = Vector3::new(0.0, -1.0, 0.0);
        let mut ev = Evaluator::new(&samples, &moving, MetricKind::Ncc, (1.0, 3.0), (0.0, 1.0));
        // Trilinear interpolation of the smooth blob is close to, not exactly, the analytic blob.
        assert!(ev.evaluate(&a, &o).value > 0.995);
        let mut mi = Evaluator::new(
            &samples,
            &moving,
            MetricKind::MutualInformation { bins: 16 },
            (1.0, 3.0),
            (0.0, 1.0),
        );
        let aligned = mi.evaluate(&a, &o).value;
        let off = mi.evaluate(&a, &(o + Vector3::new(6.0, 0.0, 0.0))).value;
        assert!(aligned > off + 0.1, "MI aligned {aligned} vs shifted {off}");
    }
}
