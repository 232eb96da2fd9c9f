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
        // Along k: the same over slices, one row j at a time so each task writes its own rows.
        _ => {
            let nz = shape[2];
            let rows: Vec<(usize, Vec<f64>)> = (0..ny)
                .into_par_iter()
                .map(|j| {
                    let col: Vec<f64> =
                        (0..nz).flat_map(|k| &f[w * (j + ny * k)..w * (j + ny * k) + w]).copied().collect();
                    let mut o = vec![0.0; w * nz];
                    lines_window(&col, w, nz, r, &mut o);
                    (j, o)
                })
                .collect();
            for (j, o) in rows {
                for k in 0..nz {
                    out[w * (j + ny * k)..w * (j + ny * k) + w].copy_from_slice(&o[w * k..w * k + w]);
                }
            }
        }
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
}
