//! Gaussian smoothing and image pyramids in world millimetres.
//!
//! Every size here is in mm, never in voxel counts: a Gaussian σ is given in mm per axis and divided
//! by that axis' spacing (on a 1×1×5 mm grid a 2 mm σ is 2 voxels along i and j, 0.4 voxel along k),
//! and a pyramid level is a *target spacing* in mm. An axis whose spacing is already at least the
//! target is neither smoothed nor resampled: thick slices stay as they are.
//!
//! **Kernel.** The 1-D kernel is the discrete Gaussian `T(n, t) = e^{-t} I_n(t)` with `t = σ²` (σ in
//! voxels; `I_n` the modified Bessel function), the kernel ITK's `DiscreteGaussianImageFilter` uses.
//! Unlike a sampled Gaussian it has variance exactly σ² even for σ well below a voxel (a sampled
//! Gaussian of σ = 0.4 voxel has variance 0.08, half of what was asked). It is truncated at
//! `⌈4σ⌉ + 1` voxels and renormalised to sum 1. Edges repeat the border value (zero-flux), so a
//! constant image stays constant.
//!
//! **Downsampling** to a target spacing `s*` along an axis of `n` voxels of spacing `s < s*`: the
//! new count is `n' = max(1, round(n·s / s*))` and the new spacing `s' = n·s / n'`, so the voxel
//! footprints of the new grid cover exactly the same physical extent as the old ones (`s'` is `s*`
//! up to rounding of the count). The origin moves along the axis direction to the centre of the
//! first new voxel; the direction matrix is unchanged (oblique grids stay oblique). Before sampling
//! the image is smoothed with `σ = ½·√(s'² − s²)` mm (anti-aliasing: the old voxel already carries
//! about `s/2` of blur, the new one needs about `s'/2`), then linearly interpolated at the new voxel
//! centres. Both steps are separable, so they run axis by axis on a shrinking buffer; the result is
//! exactly "3-D smoothing, then trilinear sampling", at a fraction of the cost.
//!
//! All passes are parallel (rayon) over contiguous rows or blocks of the i-fastest buffer.

use rayon::prelude::*;

use super::{Geometry, GeometryError, Volume};

/// Kernel half-width in σ (plus one voxel), beyond which the discrete Gaussian is cut.
const TRUNCATE_SIGMAS: f64 = 4.0;
/// Block length (voxels) for the strided passes: the output block stays in L1 while the kernel taps
/// stream over it.
const BLOCK: usize = 4096;

/// Errors of smoothing and pyramid building.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum PyramidError {
    /// A Gaussian σ is negative or not finite.
    #[error("Gaussian sigma must be finite and >= 0 mm, got {0:?}")]
    BadSigma([f64; 3]),
    /// A target spacing is zero, negative or not finite.
    #[error("pyramid level {level}: target spacing must be finite and > 0 mm, got {spacing:?}")]
    BadSpacing {
        /// Index of the level in the list given.
        level: usize,
        /// The spacing given (mm).
        spacing: [f64; 3],
    },
    /// No levels were asked for.
    #[error("an image pyramid needs at least one level")]
    NoLevels,
    /// The downsampled geometry is invalid (cannot happen for a valid input geometry).
    #[error(transparent)]
    Geometry(#[from] GeometryError),
}

/// One level of a [`Pyramid`].
#[derive(Debug, Clone)]
pub struct PyramidLevel {
    /// The spacing asked for (mm, per axis).
    pub target_spacing_mm: [f64; 3],
    /// The image at this level; its spacing is the target up to rounding, or the input spacing on
    /// axes that were already coarser.
    pub volume: Volume,
}

/// A multi-resolution stack of one image, in the order the levels were given (usually coarse first).
/// Every level is computed from the full-resolution input, so no level inherits another's rounding.
#[derive(Debug, Clone)]
pub struct Pyramid {
    /// The levels, in the order asked for.
    pub levels: Vec<PyramidLevel>,
}

impl Pyramid {
    /// Build a pyramid with isotropic target spacings (mm), e.g. `[8.0, 4.0, 2.0]`.
    pub fn build(volume: &Volume, spacings_mm: &[f64]) -> Result<Self, PyramidError> {
        let per_axis: Vec<[f64; 3]> = spacings_mm.iter().map(|&s| [s; 3]).collect();
        Self::build_per_axis(volume, &per_axis)
    }

    /// Build a pyramid with per-axis target spacings (mm, along i, j, k).
    pub fn build_per_axis(volume: &Volume, spacings_mm: &[[f64; 3]]) -> Result<Self, PyramidError> {
        if spacings_mm.is_empty() {
            return Err(PyramidError::NoLevels);
        }
        for (level, s) in spacings_mm.iter().enumerate() {
            check_spacing(level, *s)?;
        }
        let levels = spacings_mm
            .iter()
            .map(|&s| Ok(PyramidLevel { target_spacing_mm: s, volume: downsample(volume, s)? }))
            .collect::<Result<Vec<_>, PyramidError>>()?;
        Ok(Self { levels })
    }
}

fn check_spacing(level: usize, s: [f64; 3]) -> Result<(), PyramidError> {
    if s.iter().all(|v| v.is_finite() && *v > 0.0) {
        Ok(())
    } else {
        Err(PyramidError::BadSpacing { level, spacing: s })
    }
}

/// Gaussian smoothing with a standard deviation in mm per axis (i, j, k); σ = 0 leaves an axis
/// untouched. Geometry is unchanged.
pub fn gaussian_smooth(volume: &Volume, sigma_mm: [f64; 3]) -> Result<Volume, PyramidError> {
    if sigma_mm.iter().any(|s| !(s.is_finite() && *s >= 0.0)) {
        return Err(PyramidError::BadSigma(sigma_mm));
    }
    let g = &volume.geometry;
    let mut buf = volume.as_slice().to_vec();
    for (axis, (sigma, spacing)) in sigma_mm.iter().zip(g.spacing).enumerate() {
        let kernel = discrete_gaussian(sigma / spacing);
        if kernel.len() > 1 {
            buf = convolve_axis(&buf, g.shape, axis, &kernel);
        }
    }
    Volume::from_vec(g.clone(), buf).map_err(|_| PyramidError::Geometry(GeometryError::Singular))
}

/// The geometry [`downsample`] produces for a target spacing (mm per axis): same extent, same
/// direction, spacing the target up to rounding of the voxel count, axes already coarser unchanged.
pub fn downsampled_geometry(g: &Geometry, target_spacing_mm: [f64; 3]) -> Result<Geometry, PyramidError> {
    check_spacing(0, target_spacing_mm)?;
    let mut shape = g.shape;
    let mut spacing = g.spacing;
    let mut first = [0.0; 3];
    for a in 0..3 {
        let n = new_count(g.shape[a], g.spacing[a], target_spacing_mm[a]);
        if n != g.shape[a] {
            shape[a] = n;
            spacing[a] = g.spacing[a] * g.shape[a] as f64 / n as f64;
            // Continuous old index of the first new voxel centre.
            first[a] = 0.5 * g.shape[a] as f64 / n as f64 - 0.5;
        }
    }
    let origin = g.index_to_world(first);
    Ok(Geometry::with_direction(shape, spacing, origin, g.direction)?)
}

/// Smooth (anti-alias) and resample to a target spacing in mm per axis; see the module docs.
pub fn downsample(volume: &Volume, target_spacing_mm: [f64; 3]) -> Result<Volume, PyramidError> {
    let g = &volume.geometry;
    let out_geometry = downsampled_geometry(g, target_spacing_mm)?;
    let mut shape = g.shape;
    let mut buf = volume.as_slice().to_vec();
    for a in 0..3 {
        let n_new = out_geometry.shape[a];
        if n_new == shape[a] {
            continue;
        }
        let (s_old, s_new) = (g.spacing[a], out_geometry.spacing[a]);
        let sigma_vox = 0.5 * (s_new * s_new - s_old * s_old).max(0.0).sqrt() / s_old;
        let kernel = discrete_gaussian(sigma_vox);
        if kernel.len() > 1 {
            buf = convolve_axis(&buf, shape, a, &kernel);
        }
        buf = resample_axis(&buf, shape, a, n_new);
        shape[a] = n_new;
    }
    Volume::from_vec(out_geometry, buf).map_err(|_| PyramidError::Geometry(GeometryError::Singular))
}

fn new_count(n: usize, spacing: f64, target: f64) -> usize {
    if spacing >= target {
        return n;
    }
    let want = (n as f64 * spacing / target).round();
    // `want` is finite and below n here (spacing < target); at least one voxel.
    (want.max(1.0) as usize).min(n)
}

/// The discrete Gaussian kernel of variance `sigma²` (σ in voxels), length `2r + 1`, sum 1.
///
/// `e^{-t} I_n(t) = (1/π) ∫₀^π e^{t(cos θ − 1)} cos(nθ) dθ`; the integrand is smooth and periodic,
/// so the trapezoidal rule converges geometrically. With `M` intervals its only error is aliasing of
/// the coefficients of order `2M ± n`, which is far in the kernel's tail for the `M` chosen here.
pub fn discrete_gaussian(sigma: f64) -> Vec<f32> {
    if !(sigma.is_finite() && sigma > 0.0) {
        return vec![1.0];
    }
    let t = sigma * sigma;
    let r = (TRUNCATE_SIGMAS * sigma).ceil() as usize + 1;
    let m = 2 * r + 64;
    let h = std::f64::consts::PI / m as f64;
    let f: Vec<f64> = (0..=m).map(|q| (t * ((q as f64 * h).cos() - 1.0)).exp()).collect();
    let mut half = Vec::with_capacity(r + 1);
    for n in 0..=r {
        let mut s = 0.5 * (f[0] + f[m] * (n as f64 * std::f64::consts::PI).cos());
        for (q, fq) in f.iter().enumerate().take(m).skip(1) {
            s += fq * (n as f64 * q as f64 * h).cos();
        }
        half.push((s / m as f64).max(0.0));
    }
    let total = half[0] + 2.0 * half[1..].iter().sum::<f64>();
    let mut k = Vec::with_capacity(2 * r + 1);
    k.extend(half.iter().rev().map(|w| (w / total) as f32));
    k.extend(half[1..].iter().map(|w| (w / total) as f32));
    k
}

/// Memory layout of a pass along `axis` of an i-fastest buffer: `outer` groups of `n` blocks of
/// `inner` contiguous values.
fn layout(shape: [usize; 3], axis: usize) -> (usize, usize, usize) {
    let inner: usize = shape[..axis].iter().product();
    let outer: usize = shape[axis + 1..].iter().product();
    (inner, shape[axis], outer)
}

/// Convolve along one axis with an odd-length kernel, repeating border values.
fn convolve_axis(src: &[f32], shape: [usize; 3], axis: usize, kernel: &[f32]) -> Vec<f32> {
    let (inner, n, _) = layout(shape, axis);
    let r = kernel.len() / 2;
    let mut out = vec![0f32; src.len()];
    if inner == 1 {
        // Contiguous lines: copy into a padded line buffer, then one shifted multiply-add of the
        // whole line per tap (vectorises, unlike a per-voxel dot product: 3× faster measured).
        out.par_chunks_mut(n).zip(src.par_chunks(n)).for_each_init(
            || vec![0f32; n + 2 * r],
            |pad, (o, line)| {
                pad[..r].fill(line[0]);
                pad[r..r + n].copy_from_slice(line);
                pad[r + n..].fill(line[n - 1]);
                for (t, &w) in kernel.iter().enumerate() {
                    for (v, p) in o.iter_mut().zip(&pad[t..t + n]) {
                        *v += w * p;
                    }
                }
            },
        );
    } else {
        // Strided axis: every output block (one position along the axis) is a weighted sum of whole
        // contiguous input blocks, done in sub-blocks that stay in cache.
        out.par_chunks_mut(inner).enumerate().for_each(|(idx, o)| {
            let (group, a) = (idx / n, idx % n);
            let base = group * n * inner;
            for start in (0..inner).step_by(BLOCK) {
                let end = (start + BLOCK).min(inner);
                let ob = &mut o[start..end];
                for (tap, &w) in kernel.iter().enumerate() {
                    let b = (a + tap).saturating_sub(r).min(n - 1);
                    let ib = &src[base + b * inner + start..base + b * inner + end];
                    for (v, s) in ob.iter_mut().zip(ib) {
                        *v += w * s;
                    }
                }
            }
        });
    }
    out
}

/// Linear resampling along one axis from `n` to `n_new` voxels over the same footprint extent: new
/// voxel `m` sits at old continuous index `(m + ½)·n/n_new − ½`, border values repeated.
fn resample_axis(src: &[f32], shape: [usize; 3], axis: usize, n_new: usize) -> Vec<f32> {
    let (inner, n, outer) = layout(shape, axis);
    let ratio = n as f64 / n_new as f64;
    let taps: Vec<(usize, usize, f32)> = (0..n_new)
        .map(|m| {
            let x = ((m as f64 + 0.5) * ratio - 0.5).clamp(0.0, (n - 1) as f64);
            let i0 = x.floor() as usize;
            let i1 = (i0 + 1).min(n - 1);
            (i0, i1, (x - i0 as f64) as f32)
        })
        .collect();
    let mut out = vec![0f32; inner * n_new * outer];
    if inner == 1 {
        out.par_chunks_mut(n_new).zip(src.par_chunks(n)).for_each(|(o, line)| {
            for (v, &(i0, i1, f)) in o.iter_mut().zip(&taps) {
                *v = line[i0] * (1.0 - f) + line[i1] * f;
            }
        });
    } else {
        out.par_chunks_mut(inner).enumerate().for_each(|(idx, o)| {
            let (group, m) = (idx / n_new, idx % n_new);
            let (i0, i1, f) = taps[m];
            let b0 = &src[(group * n + i0) * inner..(group * n + i0 + 1) * inner];
            let b1 = &src[(group * n + i1) * inner..(group * n + i1 + 1) * inner];
            for ((v, a), b) in o.iter_mut().zip(b0).zip(b1) {
                *v = a * (1.0 - f) + b * f;
            }
        });
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Matrix3;

    fn rows(m: &Matrix3<f64>) -> [[f64; 3]; 3] {
        [
            [m[(0, 0)], m[(0, 1)], m[(0, 2)]],
            [m[(1, 0)], m[(1, 1)], m[(1, 2)]],
            [m[(2, 0)], m[(2, 1)], m[(2, 2)]],
        ]
    }

    fn oblique_dir() -> [[f64; 3]; 3] {
        let (a, b) = (30f64.to_radians(), 20f64.to_radians());
        let rz = Matrix3::new(a.cos(), -a.sin(), 0.0, a.sin(), a.cos(), 0.0, 0.0, 0.0, 1.0);
        let rx = Matrix3::new(1.0, 0.0, 0.0, 0.0, b.cos(), -b.sin(), 0.0, b.sin(), b.cos());
        rows(&(rx * rz))
    }

    #[test]
    fn discrete_gaussian_has_exact_variance_even_below_a_voxel() {
        for sigma in [0.4, 0.8, 1.5, 3.0, 6.0] {
            let k = discrete_gaussian(sigma);
            let r = (k.len() / 2) as f64;
            let sum: f64 = k.iter().map(|&w| w as f64).sum();
            let var: f64 = k.iter().enumerate().map(|(n, &w)| w as f64 * (n as f64 - r).powi(2)).sum();
            assert!((sum - 1.0).abs() < 1e-6, "sum {sum}");
            assert!((var - sigma * sigma).abs() < 2e-3 * sigma * sigma, "sigma {sigma}: var {var}");
            // Symmetric, peaked at the centre.
            for n in 0..k.len() {
                assert_eq!(k[n], k[k.len() - 1 - n]);
            }
            assert!(k.windows(2).take(k.len() / 2).all(|w| w[0] <= w[1]));
        }
        // Known value: e^{-1} I_0(1) = 0.4657596 for t = 1 (before truncation, which is tiny here).
        let k = discrete_gaussian(1.0);
        assert!((k[k.len() / 2] as f64 - 0.465_759_6).abs() < 1e-5, "{}", k[k.len() / 2]);
        assert_eq!(discrete_gaussian(0.0), vec![1.0]);
    }

    #[test]
    fn smoothing_a_constant_is_constant() {
        let g =
            Geometry::with_direction([9, 7, 5], [1.0, 1.0, 5.0], [3.0, -2.0, 1.0], oblique_dir()).unwrap();
        let v = Volume::from_fn(g, |_, _, _| 42.5);
        let s = gaussian_smooth(&v, [3.0, 2.0, 7.0]).unwrap();
        assert!(s.as_slice().iter().all(|&x| (x - 42.5).abs() < 1e-4));
        let d = downsample(&v, [4.0; 3]).unwrap();
        assert!(d.as_slice().iter().all(|&x| (x - 42.5).abs() < 1e-4));
    }

    #[test]
    fn delta_gives_a_normalised_gaussian_with_sigma_in_mm() {
        // 1×1×5 mm voxels, σ = 2 mm on every axis: 2 voxels along i, j and 0.4 voxel along k.
        let g = Geometry::new([25, 31, 9], [1.0, 1.0, 5.0], [0.0; 3]).unwrap();
        let c = [12usize, 15, 4];
        let v = Volume::from_fn(g.clone(), |i, j, k| if [i, j, k] == c { 1.0 } else { 0.0 });
        let sigma = [2.0, 3.0, 2.0];
        let s = gaussian_smooth(&v, sigma).unwrap();
        let (mut sum, mut mean, mut var) = (0.0, [0.0; 3], [0.0; 3]);
        for ((i, j, k), &w) in s.data.indexed_iter() {
            let x = [i as f64, j as f64, 5.0 * k as f64];
            let xc = [c[0] as f64, c[1] as f64, 5.0 * c[2] as f64];
            sum += w as f64;
            for a in 0..3 {
                mean[a] += w as f64 * (x[a] - xc[a]);
                var[a] += w as f64 * (x[a] - xc[a]).powi(2);
            }
        }
        assert!((sum - 1.0).abs() < 1e-5, "mass {sum}");
        for a in 0..3 {
            assert!(mean[a].abs() < 1e-5, "axis {a} mean {}", mean[a]);
            let want = sigma[a] * sigma[a];
            assert!((var[a] - want).abs() < 5e-3 * want, "axis {a}: variance {} mm², want {want}", var[a]);
        }
        // Separable: the 3-D kernel is the product of its 1-D marginals.
        let ki = discrete_gaussian(2.0);
        let kk = discrete_gaussian(0.4);
        let kj = discrete_gaussian(3.0);
        let (ri, rj, rk) = (ki.len() / 2, kj.len() / 2, kk.len() / 2);
        let want = ki[ri + 1] * kj[rj] * kk[rk + 1];
        assert!((s.data[[c[0] + 1, c[1], c[2] + 1]] - want).abs() < 1e-7);
    }

    #[test]
    fn downsampled_geometry_covers_the_same_extent_and_keeps_thick_axes() {
        let g = Geometry::with_direction([50, 41, 12], [0.9, 1.1, 5.0], [10.0, -4.0, 7.5], oblique_dir())
            .unwrap();
        let d = downsampled_geometry(&g, [4.0; 3]).unwrap();
        // i: 45 mm / 4 → 11 voxels; j: 45.1 mm → 11; k is already 5 mm: unchanged.
        assert_eq!(d.shape, [11, 11, 12]);
        assert!((d.spacing[0] * 11.0 - 45.0).abs() < 1e-12);
        assert!((d.spacing[1] * 11.0 - 45.1).abs() < 1e-12);
        assert_eq!(d.spacing[2], 5.0);
        assert_eq!(d.direction, g.direction);
        // The outer faces of the voxel footprints coincide in LPS space.
        for corner in 0..8 {
            let pick = |bit: usize, n: usize| if corner & bit != 0 { n as f64 - 0.5 } else { -0.5 };
            let a = g.index_to_world([pick(1, g.shape[0]), pick(2, g.shape[1]), pick(4, g.shape[2])]);
            let b = d.index_to_world([pick(1, d.shape[0]), pick(2, d.shape[1]), pick(4, d.shape[2])]);
            for x in 0..3 {
                assert!((a[x] - b[x]).abs() < 1e-9, "corner {corner}: {a:?} vs {b:?}");
            }
        }
        // A target finer than the grid changes nothing.
        assert_eq!(downsampled_geometry(&g, [0.5; 3]).unwrap(), g);
        assert!(matches!(downsampled_geometry(&g, [4.0, 0.0, 1.0]), Err(PyramidError::BadSpacing { .. })));
    }

    #[test]
    fn downsampling_keeps_a_linear_world_field_on_an_oblique_grid() {
        // value = linear function of the LPS position: smoothing and linear interpolation keep it
        // exactly away from the borders (the border repeat bends it within a kernel radius).
        let g =
            Geometry::with_direction([64, 48, 10], [1.0, 1.0, 3.0], [5.0, 2.0, -3.0], oblique_dir()).unwrap();
        let f = |p: [f64; 3]| 0.3 * p[0] - 0.2 * p[1] + 0.1 * p[2];
        let v =
            Volume::from_fn(g.clone(), |i, j, k| f(g.index_to_world([i as f64, j as f64, k as f64])) as f32);
        let d = downsample(&v, [4.0, 4.0, 4.0]).unwrap();
        assert_eq!(d.geometry.shape, [16, 12, 8]);
        for k in 3..5 {
            for j in 3..9 {
                for i in 3..13 {
                    let p = d.geometry.index_to_world([i as f64, j as f64, k as f64]);
                    let got = d.data[[i, j, k]] as f64;
                    assert!((got - f(p)).abs() < 1e-3, "({i},{j},{k}): {got} vs {}", f(p));
                }
            }
        }
    }

    #[test]
    fn pyramid_levels_in_order_and_errors() {
        let g = Geometry::new([32, 32, 8], [1.0, 1.0, 4.0], [0.0; 3]).unwrap();
        let v = Volume::from_fn(g, |i, j, k| (i * j + k) as f32);
        let p = Pyramid::build(&v, &[8.0, 4.0, 2.0]).unwrap();
        let shapes: Vec<_> = p.levels.iter().map(|l| l.volume.geometry.shape).collect();
        assert_eq!(shapes, vec![[4, 4, 4], [8, 8, 8], [16, 16, 8]]);
        assert_eq!(Pyramid::build(&v, &[]).unwrap_err(), PyramidError::NoLevels);
        assert!(matches!(
            Pyramid::build(&v, &[4.0, f64::NAN]),
            Err(PyramidError::BadSpacing { level: 1, .. })
        ));
        assert_eq!(
            gaussian_smooth(&v, [1.0, -1.0, 0.0]).unwrap_err(),
            PyramidError::BadSigma([1.0, -1.0, 0.0])
        );
    }
}
