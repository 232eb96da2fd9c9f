//! Synthetic images with known answers, for the demo, the benchmarks and the tests.
//!
//! A phantom is an analytic intensity function of the LPS position (mm), so it can be sampled on any
//! grid (anisotropic, oblique) without interpolation error, and warped exactly by a known smooth map.

use crate::volume::{Geometry, Volume};

/// An MR-like head phantom: a bright ellipsoidal "tongue" with a smooth internal texture (muscle
/// bundles, wavelength ~15–40 mm) inside a darker "soft tissue" shell and air outside. Intensities in
/// arbitrary MR-like units (0–600).
pub fn head_phantom(p: [f64; 3]) -> f64 {
    let sig = |x: f64| 1.0 / (1.0 + (-x).exp());
    let head = (p[0] / 85.0).powi(2) + (p[1] / 95.0).powi(2) + (p[2] / 70.0).powi(2);
    let tongue =
        ((p[0] - 5.0) / 38.0).powi(2) + ((p[1] + 10.0) / 30.0).powi(2) + ((p[2] + 5.0) / 26.0).powi(2);
    let in_head = sig((1.0 - head) * 25.0);
    let in_tongue = sig((1.0 - tongue) * 12.0);
    let texture = (p[0] / 6.0).sin() * (p[1] / 7.0).cos() + 0.7 * (p[2] / 5.5 + p[0] / 13.0).sin();
    let shell = 0.5 * (p[1] / 11.0).sin() * (p[2] / 9.0).cos();
    20.0 + in_head * (180.0 + 40.0 * shell) + in_tongue * (250.0 + 90.0 * texture)
}

/// A smooth, invertible map of LPS space (mm): `S(y) = y + u(y)` with `|u| ≤ amplitude·√3` and
/// wavelength long enough that `|∇u| < 1` (so S is a diffeomorphism).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SmoothWarp {
    /// Peak displacement per component (mm).
    pub amplitude_mm: f64,
    /// Spatial wavelength scale (mm); the map is a diffeomorphism while amplitude/wavelength < 1/2.
    pub wavelength_mm: f64,
}

impl SmoothWarp {
    /// The displacement `u(y)` (mm).
    pub fn displacement(&self, y: [f64; 3]) -> [f64; 3] {
        let (a, w) = (self.amplitude_mm, self.wavelength_mm);
        [
            a * (y[1] / w).sin() * 0.9 + 0.3 * a * (y[2] / w).cos(),
            a * 0.8 * (y[0] / (1.2 * w)).sin(),
            a * 0.7 * (y[0] / (1.1 * w) + y[1] / (1.4 * w)).sin(),
        ]
    }

    /// `S(y) = y + u(y)`.
    pub fn apply(&self, y: [f64; 3]) -> [f64; 3] {
        let u = self.displacement(y);
        [y[0] + u[0], y[1] + u[1], y[2] + u[2]]
    }
}

/// Sample an analytic image on a grid (parallel over slices).
pub fn sample(g: &Geometry, f: impl Fn([f64; 3]) -> f64 + Sync) -> Volume {
    use rayon::prelude::*;
    let [nx, ny, _] = g.shape;
    let mut v = Volume::zeros(g.clone());
    v.as_mut_slice().par_chunks_mut(nx * ny).enumerate().for_each(|(k, s)| {
        for j in 0..ny {
            for i in 0..nx {
                s[i + nx * j] = f(g.index_to_world([i as f64, j as f64, k as f64])) as f32;
            }
        }
    });
    v
}

/// A subject / atlas pair with a known answer: `atlas(y) = phantom(S(y))`, `subject(x) = phantom(x)`,
/// so the registration's `T` (subject → atlas) should be `S⁻¹` and an atlas node `y` belongs at `S(y)`.
pub struct SyntheticPair {
    /// Fixed image.
    pub subject: Volume,
    /// Moving image.
    pub atlas: Volume,
    /// The atlas → subject map that moves atlas nodes to their true subject positions.
    pub truth: SmoothWarp,
}

/// The benchmark's tongue-sized case: a 256×256×32 subject at 1×1×5 mm against a 256×256×25 atlas at
/// 1×1×4 mm (both centred on the origin).
pub fn tongue_sized_pair() -> SyntheticPair {
    let centred = |shape: [usize; 3], spacing: [f64; 3]| {
        let origin = [0, 1, 2].map(|a| -(shape[a] as f64 - 1.0) * spacing[a] / 2.0);
        Geometry::new(shape, spacing, origin).expect("valid phantom geometry")
    };
    let truth = SmoothWarp { amplitude_mm: 4.0, wavelength_mm: 30.0 };
    let subject = sample(&centred([256, 256, 32], [1.0, 1.0, 5.0]), head_phantom);
    let atlas = sample(&centred([256, 256, 25], [1.0, 1.0, 4.0]), |y| head_phantom(truth.apply(y)));
    SyntheticPair { subject, atlas, truth }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn warp_is_a_diffeomorphism_at_the_benchmark_setting() {
        // |∂u_r/∂y_c| ≤ a/w · 0.9 etc.; check det(I + ∇u) > 0 by finite differences on a lattice.
        let w = SmoothWarp { amplitude_mm: 4.0, wavelength_mm: 30.0 };
        let h = 1e-4;
        for x in (-100..=100).step_by(10) {
            for y in (-100..=100).step_by(10) {
                for z in (-60..=60).step_by(10) {
                    let p = [x as f64, y as f64, z as f64];
                    let mut j = nalgebra::Matrix3::zeros();
                    for c in 0..3 {
                        let (mut a, mut b) = (p, p);
                        a[c] += h;
                        b[c] -= h;
                        let (ya, yb) = (w.apply(a), w.apply(b));
                        for r in 0..3 {
                            j[(r, c)] = (ya[r] - yb[r]) / (2.0 * h);
                        }
                    }
                    assert!(j.determinant() > 0.5);
                }
            }
        }
        assert!(head_phantom([5.0, -10.0, -5.0]) > 300.0 && head_phantom([0.0, 0.0, 200.0]) < 25.0);
    }
}
