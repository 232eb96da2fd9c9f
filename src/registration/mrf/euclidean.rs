//! Min-sum messages for a Euclidean pairwise term over point labels:
//! `out[a] = min_b h[b] + |c + p_a − p_b|`, with label points `p` (any weight already folded into
//! `p` and `c`). It is the inner loop of TRW-S and tree DP on the registration energy (Eq. 10), so
//! it is written for SIMD: label coordinates as a structure of arrays padded to 8 lanes, and on
//! x86-64 CPUs with AVX2 + FMA an explicit kernel whose square root is `rsqrt` refined by one
//! Newton step (relative error ≈ 3e-7, the order of `f32` rounding; a hardware square root costs
//! several times more and dominated the run time).

/// SIMD width (f32 lanes).
pub(crate) const LANES: usize = 8;

/// Label points, structure of arrays, padded with zeros to a multiple of `2 · LANES`.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Points {
    pub x: Vec<f32>,
    pub y: Vec<f32>,
    pub z: Vec<f32>,
    pub n: usize,
    /// When every point lies on a coordinate axis: per axis, the points on it as (label, coordinate).
    /// The origin goes with axis 0.
    pub axes: Option<[Vec<(u32, f32)>; 3]>,
    /// `max_b |p_b|`: with it, labels `b` whose `h[b]` is too high to win for any `a` are skipped.
    pub radius: f32,
}

impl Points {
    /// Points `scale · p` for the given points.
    pub fn new(points: &[[f32; 3]], scale: f32) -> Self {
        let n = points.len();
        // Two SIMD vectors per step in the AVX2 kernel.
        let padded = n.div_ceil(2 * LANES) * 2 * LANES;
        let col = |c: usize| {
            let mut v: Vec<f32> = points.iter().map(|p| scale * p[c]).collect();
            v.resize(padded, 0.0);
            v
        };
        let mut axes: Option<[Vec<(u32, f32)>; 3]> = Some([Vec::new(), Vec::new(), Vec::new()]);
        for (b, q) in points.iter().enumerate() {
            let nonzero: Vec<usize> = (0..3).filter(|&k| q[k] != 0.0).collect();
            match (nonzero.as_slice(), axes.as_mut()) {
                ([], Some(g)) => g[0].push((b as u32, 0.0)),
                (&[k], Some(g)) => g[k].push((b as u32, scale * q[k])),
                _ => axes = None,
            }
        }
        let radius = points
            .iter()
            .map(|q| scale.abs() * (q[0] * q[0] + q[1] * q[1] + q[2] * q[2]).sqrt())
            .fold(0.0f32, f32::max);
        Self { x: col(0), y: col(1), z: col(2), n, axes, radius }
    }

    /// `out[a] += |c + p_a − p_b|` for all `a` (exact `f32` square root).
    pub fn add_row(&self, c: [f32; 3], b: usize, out: &mut [f32]) {
        #[cfg(target_arch = "x86_64")]
        {
            if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
                // SAFETY: the CPU supports AVX2 and FMA (checked just above).
                unsafe { avx2::add_row(self, c, b, out) };
                return;
            }
        }
        add_row_portable(self, c, b, out);
    }

    /// `out[a] = min_b h[b] + |c + p_a − p_b|` (and the smallest minimising `b` per `a` into `arg`).
    pub fn min_conv(&self, c: [f32; 3], h: &[f32], out: &mut [f32], arg: Option<&mut [u16]>) {
        let n = self.n;
        let out = &mut out[..n];
        #[cfg(target_arch = "x86_64")]
        {
            if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
                // SAFETY (for both calls): the CPU supports AVX2 and FMA (checked just above).
                match arg {
                    Some(arg) => unsafe { avx2::min_conv::<true>(self, c, h, out, arg) },
                    None => unsafe { avx2::min_conv::<false>(self, c, h, out, &mut []) },
                }
                return;
            }
        }
        let padded = self.x.len();
        let mut stack = [f32::INFINITY; 64];
        let mut heap = Vec::new();
        let hp: &mut [f32] = if padded <= stack.len() {
            &mut stack[..padded]
        } else {
            heap.resize(padded, f32::INFINITY);
            &mut heap
        };
        hp[..n].copy_from_slice(&h[..n]);
        portable(self, c, hp, out, arg);
    }
}

/// Portable kernel (exact `f32` square root; auto-vectorised to the baseline SIMD width).
fn portable(p: &Points, c: [f32; 3], h: &[f32], out: &mut [f32], mut arg: Option<&mut [u16]>) {
    let chunks = p.x.len() / LANES;
    for (a, o) in out.iter_mut().enumerate() {
        let (vx, vy, vz) = (c[0] + p.x[a], c[1] + p.y[a], c[2] + p.z[a]);
        let mut best = [f32::INFINITY; LANES];
        let mut best_b = [0u32; LANES];
        for ch in 0..chunks {
            let o = ch * LANES;
            let (x, y, z, hh) =
                (&p.x[o..o + LANES], &p.y[o..o + LANES], &p.z[o..o + LANES], &h[o..o + LANES]);
            for l in 0..LANES {
                let (ex, ey, ez) = (vx - x[l], vy - y[l], vz - z[l]);
                let v = hh[l] + (ex * ex + ey * ey + ez * ez).sqrt();
                let better = v < best[l];
                best[l] = if better { v } else { best[l] };
                best_b[l] = if better { (o + l) as u32 } else { best_b[l] };
            }
        }
        let (m, mb) = reduce(&best, &best_b);
        *o = m;
        if let Some(arg) = arg.as_deref_mut() {
            arg[a] = mb as u16;
        }
    }
}

/// [`Points::add_row`] without target features.
#[inline(always)]
fn add_row_portable(p: &Points, c: [f32; 3], b: usize, out: &mut [f32]) {
    let (bx, by, bz) = (c[0] - p.x[b], c[1] - p.y[b], c[2] - p.z[b]);
    for (((o, &x), &y), &z) in out.iter_mut().zip(&p.x).zip(&p.y).zip(&p.z) {
        let (ex, ey, ez) = (bx + x, by + y, bz + z);
        *o += (ex * ex + ey * ey + ez * ez).sqrt();
    }
}

/// Minimum over lanes, the smallest index on ties.
#[inline(always)]
fn reduce(best: &[f32; LANES], best_b: &[u32; LANES]) -> (f32, u32) {
    let (mut m, mut mb) = (best[0], best_b[0]);
    for l in 1..LANES {
        if best[l] < m || (best[l] == m && best_b[l] < mb) {
            m = best[l];
            mb = best_b[l];
        }
    }
    (m, mb)
}

#[cfg(target_arch = "x86_64")]
mod avx2 {
    use super::{Points, LANES};

    /// Largest label count for which the kernel skips hopeless labels (a stack list).
    const MAX_PRUNED: usize = 128;
    use std::arch::x86_64::*;

    /// [`Points::add_row`] with AVX2: 8 labels at a time, `rsqrt` + one Newton step as in the
    /// message kernel. Callers must check the CPU.
    #[target_feature(enable = "avx2,fma")]
    pub(super) fn add_row(p: &Points, c: [f32; 3], b: usize, out: &mut [f32]) {
        let n = out.len().min(p.n);
        let padded = p.x.len();
        assert!(p.y.len() == padded && p.z.len() == padded && padded % LANES == 0 && b < p.n);
        let (bx, by, bz) =
            (_mm256_set1_ps(c[0] - p.x[b]), _mm256_set1_ps(c[1] - p.y[b]), _mm256_set1_ps(c[2] - p.z[b]));
        let dist = |o: usize, acc: __m256| {
            // SAFETY: o + LANES ≤ padded (o < n ≤ padded, padded a multiple of LANES).
            let (x, y, z) = unsafe {
                (
                    _mm256_loadu_ps(p.x.as_ptr().add(o)),
                    _mm256_loadu_ps(p.y.as_ptr().add(o)),
                    _mm256_loadu_ps(p.z.as_ptr().add(o)),
                )
            };
            let ex = _mm256_add_ps(bx, x);
            let ey = _mm256_add_ps(by, y);
            let ez = _mm256_add_ps(bz, z);
            sqrt_plus(_mm256_fmadd_ps(ex, ex, _mm256_fmadd_ps(ey, ey, _mm256_mul_ps(ez, ez))), acc)
        };
        let full = n / LANES * LANES;
        for o in (0..full).step_by(LANES) {
            let chunk = &mut out[o..o + LANES];
            // SAFETY: `chunk` holds exactly LANES values.
            unsafe { _mm256_storeu_ps(chunk.as_mut_ptr(), dist(o, _mm256_loadu_ps(chunk.as_ptr()))) };
        }
        if full < n {
            let mut buf = [0f32; LANES];
            let m = n - full;
            buf[..m].copy_from_slice(&out[full..n]);
            // SAFETY: `buf` holds LANES values.
            unsafe { _mm256_storeu_ps(buf.as_mut_ptr(), dist(full, _mm256_loadu_ps(buf.as_ptr()))) };
            out[full..n].copy_from_slice(&buf[..m]);
        }
    }

    /// `λ|…|` from a squared distance `d2` plus `h`: `sqrt(d2)` is `z = d2 · rsqrt(d2)` refined by one
    /// Newton step, `z (3/2 − z · rsqrt(d2) / 2)`; `d2` is clamped to 1e-30 so that 0 gives ~0.
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    fn sqrt_plus(d2: __m256, h: __m256) -> __m256 {
        let d2 = _mm256_max_ps(d2, _mm256_set1_ps(1e-30));
        let y0 = _mm256_rsqrt_ps(d2);
        let z = _mm256_mul_ps(d2, y0);
        let q = _mm256_fnmadd_ps(_mm256_mul_ps(z, y0), _mm256_set1_ps(0.5), _mm256_set1_ps(1.5));
        _mm256_fmadd_ps(z, q, h)
    }

    #[inline]
    #[target_feature(enable = "avx2,fma")]
    fn keep_best<const ARG: bool>(v: __m256, b: usize, best: &mut __m256, best_b: &mut __m256i) {
        if ARG {
            let lt = _mm256_cmp_ps::<_CMP_LT_OQ>(v, *best);
            *best = _mm256_blendv_ps(*best, v, lt);
            *best_b = _mm256_castps_si256(_mm256_blendv_ps(
                _mm256_castsi256_ps(*best_b),
                _mm256_castsi256_ps(_mm256_set1_epi32(b as i32)),
                lt,
            ));
        } else {
            *best = _mm256_min_ps(v, *best);
        }
    }

    /// AVX2 + FMA kernel, vectorised over the output labels `a` (16 at a time: two independent
    /// 8-lane chains keep the pipeline busy) so that no horizontal reduction is needed; `b` runs in
    /// increasing order so ties keep the smallest `b`. When every label point lies on a coordinate
    /// axis the squared distance to `b` on axis `k` is `(v_k − t_b)² + (|v|² − v_k²)`: two operations
    /// instead of six. Callers must check the CPU.
    #[target_feature(enable = "avx2,fma")]
    pub(super) fn min_conv<const ARG: bool>(
        p: &Points,
        c: [f32; 3],
        h: &[f32],
        out: &mut [f32],
        arg: &mut [u16],
    ) {
        const W: usize = 2 * LANES;
        let n = out.len();
        let padded = p.x.len();
        assert!(n <= p.n && h.len() >= p.n && p.y.len() == padded && p.z.len() == padded && padded % W == 0);
        assert!(!ARG || arg.len() >= n);
        // Skip labels that cannot win: with b0 = argmin h, every output a has a value at most
        // h[b0] + |c + p_a − p_b0| ≤ h[b0] + |c − p_b0| + radius, so a label b with h[b] above that
        // (with a margin for the approximate square root) is never the minimum, nor tied with it.
        // On registration problems this skips ~30–50 % of the labels in tree DP and line sweeps (whose
        // h are sums of many messages), a few % in TRW-S.
        let pruned = p.axes.as_ref().filter(|_| p.n <= MAX_PRUNED).map(|groups| {
            let b0 = (0..p.n).fold(0, |b, i| if h[i] < h[b] { i } else { b });
            let (dx, dy, dz) = (c[0] - p.x[b0], c[1] - p.y[b0], c[2] - p.z[b0]);
            let reach = (dx * dx + dy * dy + dz * dz).sqrt() + p.radius;
            let limit = h[b0] + reach + 1e-5 * (h[b0].abs() + reach) + 1e-6;
            let mut list = [(0u32, 0f32); MAX_PRUNED];
            let mut ends = [0usize; 3];
            let mut len = 0;
            for (k, group) in groups.iter().enumerate() {
                for &(b, t) in group {
                    if h[b as usize] <= limit {
                        list[len] = (b, t);
                        len += 1;
                    }
                }
                ends[k] = len;
            }
            (list, ends)
        });
        for o in (0..n).step_by(W) {
            // SAFETY: o + 2·LANES ≤ padded, the length of the coordinate arrays (asserted: padded is a
            // multiple of 2·LANES and o < n ≤ padded).
            let load = |v: &[f32], off: usize| unsafe { _mm256_loadu_ps(v.as_ptr().add(o + off)) };
            let mut v = [[_mm256_setzero_ps(); 3]; 2];
            for (j, vj) in v.iter_mut().enumerate() {
                *vj = [
                    _mm256_add_ps(_mm256_set1_ps(c[0]), load(&p.x, j * LANES)),
                    _mm256_add_ps(_mm256_set1_ps(c[1]), load(&p.y, j * LANES)),
                    _mm256_add_ps(_mm256_set1_ps(c[2]), load(&p.z, j * LANES)),
                ];
            }
            let mut best = [_mm256_set1_ps(f32::INFINITY); 2];
            let mut best_b = [_mm256_setzero_si256(); 2];
            match (&p.axes, &pruned) {
                (Some(_), Some((list, ends))) => {
                    let rest = |vj: &[__m256; 3], k: usize| {
                        let (a, b) = ((k + 1) % 3, (k + 2) % 3);
                        _mm256_fmadd_ps(vj[a], vj[a], _mm256_mul_ps(vj[b], vj[b]))
                    };
                    for k in 0..3 {
                        let group = &list[if k == 0 { 0 } else { ends[k - 1] }..ends[k]];
                        let (v0, v1) = (v[0][k], v[1][k]);
                        let (r0, r1) = (rest(&v[0], k), rest(&v[1], k));
                        for &(b, t) in group {
                            let tt = _mm256_set1_ps(t);
                            let hb = _mm256_set1_ps(h[b as usize]);
                            let e0 = _mm256_sub_ps(v0, tt);
                            let e1 = _mm256_sub_ps(v1, tt);
                            let x0 = sqrt_plus(_mm256_fmadd_ps(e0, e0, r0), hb);
                            let x1 = sqrt_plus(_mm256_fmadd_ps(e1, e1, r1), hb);
                            keep_best::<ARG>(x0, b as usize, &mut best[0], &mut best_b[0]);
                            keep_best::<ARG>(x1, b as usize, &mut best[1], &mut best_b[1]);
                        }
                    }
                }
                _ => {
                    for (b, &hv) in h.iter().enumerate().take(p.n) {
                        let (bx, by, bz) =
                            (_mm256_set1_ps(p.x[b]), _mm256_set1_ps(p.y[b]), _mm256_set1_ps(p.z[b]));
                        let hb = _mm256_set1_ps(hv);
                        for j in 0..2 {
                            let ex = _mm256_sub_ps(v[j][0], bx);
                            let ey = _mm256_sub_ps(v[j][1], by);
                            let ez = _mm256_sub_ps(v[j][2], bz);
                            let d2 = _mm256_fmadd_ps(ex, ex, _mm256_fmadd_ps(ey, ey, _mm256_mul_ps(ez, ez)));
                            keep_best::<ARG>(sqrt_plus(d2, hb), b, &mut best[j], &mut best_b[j]);
                        }
                    }
                }
            }
            let mut lanes = [0f32; W];
            let mut lanes_b = [0u32; W];
            // SAFETY: both arrays hold exactly 16 elements of 4 bytes; each store writes 8.
            unsafe {
                for j in 0..2 {
                    _mm256_storeu_ps(lanes.as_mut_ptr().add(j * LANES), best[j]);
                    _mm256_storeu_si256(lanes_b.as_mut_ptr().add(j * LANES) as *mut __m256i, best_b[j]);
                }
            }
            let m = (n - o).min(W);
            out[o..o + m].copy_from_slice(&lanes[..m]);
            if ARG {
                for l in 0..m {
                    arg[o + l] = lanes_b[l] as u16;
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn kernels_agree_with_the_definition() {
        let mut s = 5u64;
        let mut rnd = || {
            s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            ((s >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
        };
        for (n, axis_aligned, spread) in [
            (1usize, false, 3.0f32),
            (7, false, 3.0),
            (8, false, 3.0),
            (9, false, 3.0),
            (31, false, 3.0),
            (70, false, 3.0),
        ]
        .into_iter()
        .chain([(31, true, 3.0), (31, true, 60.0), (70, true, 60.0), (200, true, 60.0)])
        {
            // Axis-aligned points use the fast path; a large spread of h makes it skip labels.
            let pts: Vec<[f32; 3]> = (0..n)
                .map(|i| {
                    if axis_aligned {
                        let mut q = [0.0; 3];
                        q[i % 3] = rnd() * 5.0;
                        q
                    } else {
                        [rnd() * 5.0, rnd() * 5.0, rnd()]
                    }
                })
                .collect();
            let scale = 0.8;
            let p = Points::new(&pts, scale);
            assert_eq!(p.axes.is_some(), axis_aligned);
            let h: Vec<f32> = (0..n).map(|_| rnd() * spread + spread).collect();
            let c = [rnd(), rnd(), 0.0];
            let (mut out, mut arg) = (vec![0.0; n], vec![0u16; n]);
            p.min_conv(c, &h, &mut out, Some(&mut arg));
            let (mut out_p, mut arg_p) = (vec![0.0; n], vec![0u16; n]);
            let padded_h: Vec<f32> =
                h.iter().copied().chain(std::iter::repeat(f32::INFINITY)).take(p.x.len()).collect();
            portable(&p, c, &padded_h, &mut out_p, Some(&mut arg_p));
            for a in 0..n {
                let want = (0..n)
                    .map(|b| {
                        let d: f32 = (0..3).map(|k| (c[k] + scale * (pts[a][k] - pts[b][k])).powi(2)).sum();
                        h[b] + d.sqrt()
                    })
                    .fold(f32::INFINITY, f32::min);
                assert!((out[a] - want).abs() <= 1e-5 * (1.0 + want), "n={n} a={a}: {} vs {want}", out[a]);
                assert!((out_p[a] - want).abs() <= 1e-5 * (1.0 + want));
                for (g, o) in [(arg[a], out[a]), (arg_p[a], out_p[a])] {
                    let b = g as usize;
                    let d: f32 = (0..3).map(|k| (c[k] + scale * (pts[a][k] - pts[b][k])).powi(2)).sum();
                    assert!((h[b] + d.sqrt() - o).abs() <= 1e-5 * (1.0 + o));
                }
            }
            let mut out2 = vec![0.0; n];
            p.min_conv(c, &h, &mut out2, None);
            assert_eq!(out, out2);
            let b = n / 2;
            let mut row = h.clone();
            p.add_row(c, b, &mut row);
            for a in 0..n {
                let d: f32 = (0..3).map(|k| (c[k] + scale * (pts[a][k] - pts[b][k])).powi(2)).sum();
                assert!((row[a] - h[a] - d.sqrt()).abs() <= 1e-5 * (1.0 + row[a]), "row {a}");
            }
        }
    }
}

#[cfg(test)]
mod timing {
    use super::*;

    /// CPU time of this thread (s), from /proc (Linux; 0 elsewhere).
    fn thread_cpu() -> f64 {
        let s = std::fs::read_to_string("/proc/thread-self/stat").unwrap_or_default();
        let after = s.rsplit(')').next().unwrap_or("");
        let f: Vec<&str> = after.split_whitespace().collect();
        let tick = |i: usize| f.get(i).and_then(|v| v.parse::<f64>().ok()).unwrap_or(0.0);
        (tick(11) + tick(12)) / 100.0
    }

    /// Alternate the kernels in one process so that both see the same machine load.
    /// `cargo test --lib kernel_timing -- --ignored --nocapture`
    #[test]
    #[ignore]
    fn kernel_timing() {
        let set: Vec<[f32; 3]> = std::iter::once([0.0; 3])
            .chain((0..3).flat_map(|k| {
                [1.0f32, -1.0].into_iter().flat_map(move |s| {
                    (1..=5).map(move |i| {
                        let mut d = [0.0; 3];
                        d[k] = s * i as f32;
                        d
                    })
                })
            }))
            .collect();
        let mut skew = set.clone();
        skew[1][1] = 1e-3; // one point off the axes: the generic path
        let h: Vec<f32> = (0..32).map(|i| if i < 31 { (i * 7 % 11) as f32 } else { f32::INFINITY }).collect();
        let mut out = vec![0.0f32; 31];
        let mut arg = vec![0u16; 31];
        let reps = 100_000;
        for _ in 0..3 {
            let mut line = String::new();
            for (name, pts) in [("axes", &set), ("generic", &skew)] {
                let p = Points::new(pts, 0.7);
                let t = std::time::Instant::now();
                for r in 0..reps {
                    portable(&p, [r as f32 * 1e-6, 0.1, 0.2], &h, &mut out, None);
                }
                let tp = t.elapsed().as_secs_f64() / reps as f64 * 1e9;
                let t = std::time::Instant::now();
                let cpu = thread_cpu();
                for r in 0..10 * reps {
                    p.min_conv([r as f32 * 1e-6, 0.1, 0.2], &h[..31], &mut out, None);
                }
                let ta = t.elapsed().as_secs_f64() / (10 * reps) as f64 * 1e9;
                let tc = (thread_cpu() - cpu) / (10 * reps) as f64 * 1e9;
                line += &format!("[cpu {tc:.0} ns] ");
                let t = std::time::Instant::now();
                for r in 0..reps {
                    p.min_conv([r as f32 * 1e-6, 0.1, 0.2], &h[..31], &mut out, Some(&mut arg));
                }
                let tg = t.elapsed().as_secs_f64() / reps as f64 * 1e9;
                line +=
                    &format!("{name}: portable {tp:.0} ns, dispatched {ta:.0} ns, with argmin {tg:.0} ns; ");
            }
            println!("{line}");
        }
    }
}
