//! Registration on synthetic volumes with a known smooth deformation.

use std::sync::atomic::AtomicBool;

use atlasmorph::registration::params::RegistrationParams;
use atlasmorph::registration::pipeline::register;
use atlasmorph::volume::{Geometry, Volume};

/// Mean node error (mm) after recovering the known smooth deformation; measured 0.490 (2.495
/// before; 0.614 before the continuous refinement), the same on 1 and 2 threads. The bound leaves
/// about 15 % for other compilers and processors and for small legitimate changes; a fifth worse
/// fails.
const SMOOTH_MEAN_NODE_ERROR_MM: f64 = 0.56;
/// Largest corner displacement (mm) registering an image onto itself with the affine stage (MI's
/// small estimation bias on identical images); measured 0.095, on 1 and 2 threads. Bound: 25 % over,
/// 6 % of the 2 mm voxel.
const IDENTITY_CORNER_MM: f64 = 0.12;

/// A smooth textured phantom: an ellipsoid "tongue" whose inside carries a smooth pattern with a
/// wavelength of ~20 mm, so the deformation is identifiable everywhere inside (LPS mm).
fn phantom(p: [f64; 3]) -> f64 {
    let e = (p[0] / 40.0).powi(2) + (p[1] / 32.0).powi(2) + (p[2] / 28.0).powi(2);
    let body = 1.0 / (1.0 + ((e - 1.0) * 12.0).exp());
    let texture = (p[0] / 6.0).sin() * (p[1] / 7.0).cos() + 0.7 * (p[2] / 5.5 + p[0] / 13.0).sin();
    100.0 + body * (300.0 + 120.0 * texture)
}

/// Atlas → subject map S(y) = y + u(y), smooth, |u| ≤ 4 mm.
fn s_map(y: [f64; 3]) -> [f64; 3] {
    [
        y[0] + 3.0 * (y[1] / 25.0).sin() + 1.0 * (y[2] / 20.0).cos(),
        y[1] + 2.5 * (y[0] / 30.0).sin(),
        y[2] + 2.0 * (y[0] / 28.0 + y[1] / 35.0).sin(),
    ]
}

fn volume(g: &Geometry, f: impl Fn([f64; 3]) -> f64) -> Volume {
    Volume::from_fn(g.clone(), |i, j, k| f(g.index_to_world([i as f64, j as f64, k as f64])) as f32)
}

#[test]
fn recovers_a_known_smooth_deformation() {
    let g = Geometry::new([56, 48, 20], [2.0, 2.0, 3.5], [-55.0, -47.0, -33.0]).unwrap();
    let subject = volume(&g, phantom);
    // J(y) = I(S(y)) so that J ∘ T = I for T = S⁻¹.
    let atlas = volume(&g, |y| phantom(s_map(y)));
    let mut params = RegistrationParams::tongue();
    params.affine = None;
    let cancel = AtomicBool::new(false);
    let reg = register(&subject, &atlas, &params, &|_| {}, &cancel).unwrap();
    let t = &reg.transform;
    // Atlas nodes inside the object move to S(y).
    let (mut before, mut after, mut n, mut worst_res) = (0.0, 0.0, 0, 0.0f64);
    for x in (-30..=30).step_by(6) {
        for y in (-24..=24).step_by(6) {
            for z in (-18..=18).step_by(6) {
                let a = [x as f64, y as f64, z as f64];
                let truth = s_map(a);
                let inv = t.inverse(a).unwrap();
                worst_res = worst_res.max(inv.residual_mm);
                let d = |p: [f64; 3]| {
                    ((p[0] - truth[0]).powi(2) + (p[1] - truth[1]).powi(2) + (p[2] - truth[2]).powi(2)).sqrt()
                };
                before += d(a);
                after += d(inv.point);
                n += 1;
            }
        }
    }
    let (before, after) = (before / n as f64, after / n as f64);
    for c in &reg.cycles {
        eprintln!(
            "stage {} level {} cycle {}: E0 {:.4} E {:.4} sim {:.5} ({:.3}s, unary {:.3}s, solver {:.3}s)",
            c.ffd_stage,
            c.level,
            c.cycle,
            c.energy_zero,
            c.energy,
            c.similarity_before,
            c.seconds,
            c.unary_seconds,
            c.solver_seconds
        );
    }
    eprintln!("mean node error before {before:.3} mm, after {after:.3} mm, worst inversion residual {worst_res:.2e}");
    assert!(after < 0.5 * before, "error {after} vs {before}");
    assert!(after <= SMOOTH_MEAN_NODE_ERROR_MM, "mean node error {after} mm (voxel 2×2×3.5 mm)");
    assert!(worst_res < 1e-3);
    let j = t.jacobian_stats(&g);
    assert_eq!(j.non_positive, 0);
}

#[test]
fn identical_images_give_the_identity() {
    let g = Geometry::new([40, 36, 14], [2.0, 2.0, 4.0], [-40.0, -35.0, -28.0]).unwrap();
    let img = volume(&g, phantom);
    let cancel = AtomicBool::new(false);
    // Non-rigid part alone: the zero label is optimal everywhere, so every elementary transform is 0.
    let mut params = RegistrationParams::tongue();
    params.affine = None;
    let reg = register(&img, &img, &params, &|_| {}, &cancel).unwrap();
    assert_eq!(reg.cycles.len(), 15);
    for c in &reg.cycles {
        eprintln!(
            "level {} cycle {}: E0 {:.6e} E {:.6e} solver {}",
            c.level, c.cycle, c.energy_zero, c.energy, c.solver
        );
    }
    for e in &reg.transform.elementary {
        assert_eq!(e.max_coefficient(), 0.0);
    }
    let p = [3.0, -4.0, 5.0];
    assert_eq!(reg.transform.apply(p), p);
    // With the affine stage: close to the identity over the image (MI's small estimation bias on
    // identical images moves the corners a little).
    let reg = register(&img, &img, &RegistrationParams::tongue(), &|_| {}, &cancel).unwrap();
    let mut worst = 0.0f64;
    for c in g.corners() {
        let q = reg.transform.apply(c);
        worst = worst.max(((q[0] - c[0]).powi(2) + (q[1] - c[1]).powi(2) + (q[2] - c[2]).powi(2)).sqrt());
    }
    eprintln!("identical images with the affine stage: corners move up to {worst:.3} mm");
    assert!(worst <= IDENTITY_CORNER_MM, "a corner moved {worst} mm");
}
