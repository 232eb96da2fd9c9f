//! Exact Euclidean distance transform on an anisotropic voxel grid (distances in mm).
//!
//! Separable squared EDT (Saito & Toriwaki 1994; lower envelope of parabolas after Felzenszwalb &
//! Huttenlocher, "Distance Transforms of Sampled Functions", 2012): one pass along i (nearest feature
//! in the line), then one pass along j and one along k, each taking the lower envelope of the parabolas
//! `(x − x_q)² + f(q)` with `x` in mm (`index · spacing` of that axis). The result is the **exact**
//! squared distance (mm²) from every voxel centre to the nearest feature voxel centre, for any positive
//! spacing: no chamfer approximation, no isotropy assumption.
//!
//! The axes are taken as orthogonal (distances use `spacing` only): right for any grid whose direction
//! matrix is orthonormal (axis-aligned or oblique), wrong for a sheared grid, which callers must reject.
//!
//! Layout: i-fastest (Fortran), as [`crate::volume::Volume`] stores voxels. Work is parallel (rayon)
//! over k-slabs for the i and j passes and over j-planes for the k pass.
//!
//! ```
//! use atlasmorph::mesh::edt::squared_edt;
//! // One feature voxel in a 3×1×2 grid of 1×1×5 mm voxels.
//! let features = [true, false, false, false, false, false];
//! let d2 = squared_edt([3, 1, 2], [1.0, 1.0, 5.0], &features).unwrap();
//! assert_eq!(d2, vec![0.0, 1.0, 4.0, 25.0, 26.0, 29.0]);
//! ```

use rayon::prelude::*;

/// Errors of the distance transform.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum EdtError {
    /// The feature buffer does not match the grid.
    #[error("feature mask has {got} voxels but the grid {shape:?} needs {want:?}")]
    SizeMismatch {
        /// Grid shape (voxels).
        shape: [usize; 3],
        /// Voxels the grid needs (`None` when the product overflows).
        want: Option<usize>,
        /// Voxels given.
        got: usize,
    },
    /// A spacing is zero, negative or not finite.
    #[error("voxel spacing must be positive and finite, got {0:?} mm")]
    BadSpacing([f64; 3]),
}

/// Squared Euclidean distance (mm²) from every voxel centre to the nearest voxel centre where
/// `features` is true; `f64::INFINITY` everywhere when there is no feature voxel.
///
/// `shape` is the grid size (voxels), `spacing` the voxel size along i, j, k (mm), `features` one flag
/// per voxel, i-fastest. The result is exact (to floating-point rounding of the sums of squares).
pub fn squared_edt(shape: [usize; 3], spacing: [f64; 3], features: &[bool]) -> Result<Vec<f64>, EdtError> {
    check_input(shape, spacing, features.len())?;
    let [nx, ny, nz] = shape;
    let partial = partial_ij(shape, spacing, features);
    let planes = k_pass(
        &partial,
        shape,
        spacing[2],
        || vec![f64::INFINITY; nx * nz],
        |plane, i, col| {
            for (k, &d) in col.iter().enumerate() {
                plane[i + nx * k] = d;
            }
        },
    );
    let mut out = partial;
    out.par_chunks_mut(nx * ny).enumerate().for_each(|(k, slab)| {
        for (j, plane) in planes.iter().enumerate() {
            slab[nx * j..nx * (j + 1)].copy_from_slice(&plane[nx * k..nx * (k + 1)]);
        }
    });
    Ok(out)
}

/// Euclidean distance (mm) from every voxel centre to the nearest feature voxel centre (the square
/// root of [`squared_edt`]); `f64::INFINITY` when there is no feature voxel.
pub fn edt(shape: [usize; 3], spacing: [f64; 3], features: &[bool]) -> Result<Vec<f64>, EdtError> {
    let mut d = squared_edt(shape, spacing, features)?;
    d.par_iter_mut().for_each(|v| *v = v.sqrt());
    Ok(d)
}

/// Check the grid, spacing and buffer length before any work.
pub(crate) fn check_input(shape: [usize; 3], spacing: [f64; 3], len: usize) -> Result<(), EdtError> {
    if spacing.iter().any(|s| !(s.is_finite() && *s > 0.0)) {
        return Err(EdtError::BadSpacing(spacing));
    }
    let want = shape[0].checked_mul(shape[1]).and_then(|v| v.checked_mul(shape[2]));
    if want != Some(len) {
        return Err(EdtError::SizeMismatch { shape, want, got: len });
    }
    Ok(())
}

/// The i and j passes: squared distance (mm²) to the nearest feature voxel within the same k-slab.
/// Inputs must have passed [`check_input`].
pub(crate) fn partial_ij(shape: [usize; 3], spacing: [f64; 3], features: &[bool]) -> Vec<f64> {
    let [nx, ny, _] = shape;
    let slab_len = nx * ny;
    let mut out = vec![f64::INFINITY; features.len()];
    if slab_len == 0 {
        return out;
    }
    out.par_chunks_mut(slab_len).zip(features.par_chunks(slab_len)).for_each(|(slab, feat)| {
        let mut any = false;
        for (line, fl) in slab.chunks_mut(nx).zip(feat.chunks(nx)) {
            any |= nearest_in_line(fl, spacing[0], line);
        }
        if !any {
            return; // no feature in this slab: every value stays infinite
        }
        let mut env = Envelope::new(ny);
        let mut col = vec![0.0; ny];
        for i in 0..nx {
            let mut finite = false;
            for (j, c) in col.iter_mut().enumerate() {
                *c = slab[i + nx * j];
                finite |= c.is_finite();
            }
            if !finite {
                continue;
            }
            env.transform(&col, spacing[1]);
            for (j, &d) in env.out.iter().enumerate() {
                slab[i + nx * j] = d;
            }
        }
    });
    out
}

/// The k pass over the output of [`partial_ij`]: the exact squared distances (mm²) of column (i, j)
/// along k are handed to `visit(acc, i, column)`, where `acc` is the accumulator of plane j (made by
/// `init`). Returns the accumulators, one per j, in order.
fn k_pass<T, I, V>(partial: &[f64], shape: [usize; 3], sk: f64, init: I, visit: V) -> Vec<T>
where
    T: Send,
    I: Fn() -> T + Sync,
    V: Fn(&mut T, usize, &[f64]) + Sync,
{
    let [nx, ny, nz] = shape;
    let stride = nx * ny;
    (0..ny)
        .into_par_iter()
        .map(|j| {
            let mut acc = init();
            let mut env = Envelope::new(nz);
            let mut col = vec![0.0; nz];
            for i in 0..nx {
                for (k, c) in col.iter_mut().enumerate() {
                    *c = partial[i + nx * j + stride * k];
                }
                env.transform(&col, sk);
                visit(&mut acc, i, &env.out);
            }
            acc
        })
        .collect()
}

/// The k pass over the output of [`partial_ij`], evaluated only at the voxels where `query` is true:
/// `visit(acc, d²)` gets the exact squared distance (mm², infinite without features) of each, with
/// `acc` the accumulator of plane j. Returns the accumulators, one per j, in order.
pub(crate) fn k_pass_at<T, I, V>(
    partial: &[f64],
    shape: [usize; 3],
    sk: f64,
    query: &[bool],
    init: I,
    visit: V,
) -> Vec<T>
where
    T: Send,
    I: Fn() -> T + Sync,
    V: Fn(&mut T, f64) + Sync,
{
    let [nx, ny, nz] = shape;
    let stride = nx * ny;
    (0..ny)
        .into_par_iter()
        .map(|j| {
            let mut acc = init();
            let mut env = Envelope::new(nz);
            let mut col = vec![0.0; nz];
            let mut ks = Vec::with_capacity(nz);
            for i in 0..nx {
                let base = i + nx * j;
                ks.clear();
                ks.extend((0..nz).filter(|&k| query[base + stride * k]));
                if ks.is_empty() {
                    continue;
                }
                for (k, c) in col.iter_mut().enumerate() {
                    *c = partial[base + stride * k];
                }
                env.build(&col, sk);
                env.eval_sorted(sk, ks.iter().copied(), |d2| visit(&mut acc, d2));
            }
            acc
        })
        .collect()
}

/// Squared distance (mm²) to the nearest feature in one line along i, by a forward and a backward
/// sweep; infinite where the line has no feature. Returns whether the line has a feature.
fn nearest_in_line(features: &[bool], s: f64, out: &mut [f64]) -> bool {
    let mut last: Option<usize> = None;
    for (q, (&f, o)) in features.iter().zip(out.iter_mut()).enumerate() {
        if f {
            last = Some(q);
        }
        *o = match last {
            Some(l) => sq((q - l) as f64 * s),
            None => f64::INFINITY,
        };
    }
    if last.is_none() {
        return false;
    }
    let mut next: Option<usize> = None;
    for (q, (&f, o)) in features.iter().zip(out.iter_mut()).enumerate().rev() {
        if f {
            next = Some(q);
        }
        if let Some(n) = next {
            let d = sq((n - q) as f64 * s);
            if d < *o {
                *o = d;
            }
        }
    }
    true
}

#[inline]
fn sq(x: f64) -> f64 {
    x * x
}

/// Scratch space for the 1-D lower envelope of parabolas (Felzenszwalb–Huttenlocher).
struct Envelope {
    /// The envelope's parabolas: apex position (mm), apex height (mm²), left end of its interval (mm).
    par: Vec<Parabola>,
    /// The transformed line.
    out: Vec<f64>,
}

#[derive(Clone, Copy)]
struct Parabola {
    x: f64,
    f: f64,
    z: f64,
}

impl Envelope {
    fn new(n: usize) -> Self {
        Self { par: Vec::with_capacity(n), out: vec![0.0; n] }
    }

    /// Build the lower envelope of `((x − q·s)² + f[q])` over the finite `f[q]`.
    fn build(&mut self, f: &[f64], s: f64) {
        self.par.clear();
        for (q, &fq) in f.iter().enumerate() {
            if !fq.is_finite() {
                continue;
            }
            let xq = q as f64 * s;
            // Pop parabolas that the new one hides; the first one's interval starts at −∞, so it stays.
            let mut z = f64::NEG_INFINITY;
            while let Some(top) = self.par.last() {
                z = ((fq - top.f) / (xq - top.x) + xq + top.x) * 0.5;
                if z <= top.z {
                    self.par.pop();
                    z = f64::NEG_INFINITY;
                } else {
                    break;
                }
            }
            self.par.push(Parabola { x: xq, f: fq, z });
        }
    }

    /// `out[x] = min_q ((x − q)·s)² + f[q]` over the finite `f[q]` (infinite if there is none).
    fn transform(&mut self, f: &[f64], s: f64) {
        self.build(f, s);
        let par = &self.par;
        let mut k = 0;
        for (x, o) in self.out.iter_mut().enumerate() {
            let xx = x as f64 * s;
            while k + 1 < par.len() && par[k + 1].z < xx {
                k += 1;
            }
            *o = match par.get(k) {
                Some(p) => sq(xx - p.x) + p.f,
                None => f64::INFINITY,
            };
        }
    }

    /// The envelope built by [`Envelope::build`] at grid positions `x` given in increasing order.
    fn eval_sorted(&self, s: f64, xs: impl Iterator<Item = usize>, mut emit: impl FnMut(f64)) {
        let par = &self.par;
        let mut k = 0;
        for x in xs {
            let xx = x as f64 * s;
            while k + 1 < par.len() && par[k + 1].z < xx {
                k += 1;
            }
            emit(par.get(k).map_or(f64::INFINITY, |p| sq(xx - p.x) + p.f));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn envelope_matches_brute_force_in_one_dimension() {
        let f = [f64::INFINITY, 3.0, f64::INFINITY, 0.0, 10.0, f64::INFINITY, 0.5, f64::INFINITY];
        let s = 1.7;
        let mut env = Envelope::new(f.len());
        env.transform(&f, s);
        for x in 0..f.len() {
            let want = (0..f.len())
                .filter(|&q| f[q].is_finite())
                .map(|q| sq((x as f64 - q as f64) * s) + f[q])
                .fold(f64::INFINITY, f64::min);
            assert!((env.out[x] - want).abs() < 1e-12, "x={x}: {} vs {want}", env.out[x]);
        }
    }

    #[test]
    fn rejects_bad_input() {
        assert_eq!(
            squared_edt([2, 2, 2], [1.0, 0.0, 1.0], &[false; 8]),
            Err(EdtError::BadSpacing([1.0, 0.0, 1.0]))
        );
        assert_eq!(
            squared_edt([2, 2, 2], [1.0; 3], &[false; 7]),
            Err(EdtError::SizeMismatch { shape: [2, 2, 2], want: Some(8), got: 7 })
        );
        assert!(matches!(
            squared_edt([usize::MAX, 2, 2], [1.0; 3], &[]),
            Err(EdtError::SizeMismatch { want: None, .. })
        ));
    }

    #[test]
    fn no_feature_gives_infinity() {
        let d = squared_edt([3, 2, 2], [1.0, 2.0, 3.0], &[false; 12]).unwrap();
        assert!(d.iter().all(|v| v.is_infinite()));
    }
}
