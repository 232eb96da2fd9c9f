//! Box sums over clamped windows of a field on a grid (i-fastest), separably by running sums: the
//! local NCC of the continuous refinement ([`super::refine`]) and the opening of the outlier search
//! ([`super::outliers`]). Exact up to the rounding of the running sums; every value of an output is
//! written.

use rayon::prelude::*;

/// Box sums over windows `[t − r_a, t + r_a]` per axis `a`, clamped to the grid (an axis with
/// `r_a = 0` is left as it is).
pub fn box_sum(f: &[f64], shape: [usize; 3], r: [usize; 3]) -> Vec<f64> {
    let mut cur = f.to_vec();
    for (axis, &ra) in r.iter().enumerate() {
        if ra > 0 {
            cur = box_axis(&cur, shape, axis, ra);
        }
    }
    cur
}

/// Voxels in each clamped window of [`box_sum`].
pub fn box_count(shape: [usize; 3], r: [usize; 3]) -> Vec<f64> {
    box_sum(&vec![1.0; shape.iter().product()], shape, r)
}

/// Box sums along one axis, half-width `r`.
pub fn box_axis(f: &[f64], shape: [usize; 3], axis: usize, r: usize) -> Vec<f64> {
    box_axis_fields(f, 1, shape, axis, r)
}

/// [`box_axis`] of `m` fields stored interleaved (`f[m·voxel + field]`), all at once.
fn box_axis_fields(f: &[f64], m: usize, shape: [usize; 3], axis: usize, r: usize) -> Vec<f64> {
    let mut out = vec![0.0; f.len()];
    box_axis_fields_into(f, &mut out, m, shape, axis, r);
    out
}

/// [`box_axis_fields`] into `out` (same length as `f`; every value is written).
pub fn box_axis_fields_into(f: &[f64], out: &mut [f64], m: usize, shape: [usize; 3], axis: usize, r: usize) {
    let [nx, ny, _] = shape;
    let w = nx * m;
    match axis {
        // Along i: a running sum over each row, per field.
        0 => out.par_chunks_mut(w).zip(f.par_chunks(w)).for_each(|(o, row)| window_sums(row, m, r, o)),
        // Along j: running sums of whole rows within each slice (contiguous, vectorisable).
        1 => out.par_chunks_mut(w * ny).zip(f.par_chunks(w * ny)).for_each(|(o, slice)| {
            lines_window(slice, w, ny, r, o);
        }),
        // Along k: the same over slices, a band of each slice per task (every band through all the
        // slices, its running sums in cache), written in place: the same additions in the same
        // order for every value as one line of slices at a time.
        _ => {
            let (nz, plane) = (shape[2], w * ny);
            let out = SharedOut(out.as_mut_ptr(), out.len());
            (0..plane.div_ceil(K_BAND)).into_par_iter().for_each(|b| {
                let (a, e) = (b * K_BAND, ((b + 1) * K_BAND).min(plane));
                let line = |t: usize| &f[plane * t + a..plane * t + e];
                let mut acc = vec![0.0; e - a];
                for t in 0..(r + 1).min(nz) {
                    acc.iter_mut().zip(line(t)).for_each(|(s, v)| *s += v);
                }
                for t in 0..nz {
                    // SAFETY: the bands `a..e` of the slices are disjoint between tasks, and within
                    // `out` (`plane · nz` values, as `f`).
                    unsafe { out.band(plane * t + a, e - a) }.copy_from_slice(&acc);
                    if t + r + 1 < nz {
                        acc.iter_mut().zip(line(t + r + 1)).for_each(|(s, v)| *s += v);
                    }
                    if t >= r {
                        acc.iter_mut().zip(line(t - r)).for_each(|(s, v)| *s -= v);
                    }
                }
            });
        }
    }
}

/// Values per band of a slice in the k pass of [`box_axis_fields_into`] (32 KiB of `f64`).
const K_BAND: usize = 4096;

/// `out` of the k pass, shared between the tasks that write its disjoint bands.
struct SharedOut(*mut f64, usize);

// SAFETY: the tasks write disjoint parts of the buffer (see its use), which outlives them.
unsafe impl Sync for SharedOut {}

impl SharedOut {
    /// `len` values from `start`.
    ///
    /// # Safety
    /// Within the buffer, and no other task touches these values meanwhile.
    #[allow(clippy::mut_from_ref)]
    unsafe fn band(&self, start: usize, len: usize) -> &mut [f64] {
        assert!(start + len <= self.1);
        // SAFETY: in bounds (checked), exclusive (the caller's contract).
        unsafe { std::slice::from_raw_parts_mut(self.0.add(start), len) }
    }
}

/// `out[m·t + c] = Σ f[m·s + c]` over `s` in `t − r ..= t + r` (clamped to the line), for each of the
/// `m` interleaved fields `c`, by a running sum.
fn window_sums(f: &[f64], m: usize, r: usize, out: &mut [f64]) {
    let n = f.len() / m;
    for c in 0..m {
        let at = |t: usize| f[m * t + c];
        let mut acc: f64 = (0..(r + 1).min(n)).map(at).sum();
        for t in 0..n {
            out[m * t + c] = acc;
            if t + r + 1 < n {
                acc += at(t + r + 1);
            }
            if t >= r {
                acc -= at(t - r);
            }
        }
    }
}

/// [`window_sums`] across `m` lines of `w` values each (line `t` is `f[w·t .. w·t + w]`): every
/// output line is the sum of the input lines within `r` of it.
fn lines_window(f: &[f64], w: usize, m: usize, r: usize, out: &mut [f64]) {
    let line = |t: usize| &f[w * t..w * t + w];
    let mut acc = vec![0.0; w];
    for t in 0..(r + 1).min(m) {
        acc.iter_mut().zip(line(t)).for_each(|(a, v)| *a += v);
    }
    for t in 0..m {
        out[w * t..w * t + w].copy_from_slice(&acc);
        if t + r + 1 < m {
            acc.iter_mut().zip(line(t + r + 1)).for_each(|(a, v)| *a += v);
        }
        if t >= r {
            acc.iter_mut().zip(line(t - r)).for_each(|(a, v)| *a -= v);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn interleaved_fields_are_boxed_as_each_field_alone() {
        let shape = [6, 4, 5];
        let a: Vec<f64> = (0..120).map(|o| ((o * 13) % 7) as f64).collect();
        let b: Vec<f64> = (0..120).map(|o| ((o * 5) % 11) as f64 - 3.0).collect();
        let both: Vec<f64> = a.iter().zip(&b).flat_map(|(x, y)| [*x, *y]).collect();
        for axis in 0..3 {
            let got = box_axis_fields(&both, 2, shape, axis, 2);
            let (wa, wb) = (box_axis(&a, shape, axis, 2), box_axis(&b, shape, axis, 2));
            for o in 0..120 {
                assert_eq!((got[2 * o], got[2 * o + 1]), (wa[o], wb[o]), "axis {axis}, voxel {o}");
            }
        }
    }

    #[test]
    fn box_sums_are_the_clamped_window_sums_along_every_axis() {
        let shape = [7, 5, 6];
        let f: Vec<f64> = (0..210).map(|o| ((o * 37) % 23) as f64 - 11.0).collect();
        for r in [1, 2, 4, 9] {
            for axis in 0..3 {
                let got = box_axis(&f, shape, axis, r);
                for k in 0..6 {
                    for j in 0..5 {
                        for i in 0..7 {
                            let q: [usize; 3] = [i, j, k];
                            let lo = q[axis].saturating_sub(r);
                            let hi = (q[axis] + r).min(shape[axis] - 1);
                            let want: f64 = (lo..=hi)
                                .map(|t| {
                                    let mut p = q;
                                    p[axis] = t;
                                    f[p[0] + 7 * (p[1] + 5 * p[2])]
                                })
                                .sum();
                            let o = i + 7 * (j + 5 * k);
                            assert!(
                                (got[o] - want).abs() < 1e-9,
                                "axis {axis}, r {r}, {q:?}: {} vs {want}",
                                got[o]
                            );
                        }
                    }
                }
            }
        }
    }

    #[test]
    fn the_k_pass_in_bands_is_the_running_sum_of_each_column_to_the_bit() {
        // Slices of 2 × 4800 values: two bands and a part of a third; the reference is the running
        // sum of each (i, j) column on its own, the same additions in the same order.
        let shape = [80, 60, 7];
        let (m, r) = (2, 2);
        let n = m * shape.iter().product::<usize>();
        let f: Vec<f64> = (0..n).map(|o| ((o * 7919) % 1009) as f64 * 0.37 - 150.0).collect();
        let mut got = vec![f64::NAN; n];
        box_axis_fields_into(&f, &mut got, m, shape, 2, r);
        let plane = m * shape[0] * shape[1];
        for c in 0..plane {
            let at = |t: usize| f[c + plane * t];
            let mut acc = 0.0;
            for t in 0..=r {
                acc += at(t);
            }
            for t in 0..shape[2] {
                assert_eq!(got[c + plane * t].to_bits(), acc.to_bits(), "column {c}, slice {t}");
                if t + r + 1 < shape[2] {
                    acc += at(t + r + 1);
                }
                if t >= r {
                    acc -= at(t - r);
                }
            }
        }
    }
}
