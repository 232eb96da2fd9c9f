//! The lung CT pair (elastix test data): fixed = baseline (the subject), moving = follow-up (the
//! atlas). With `--preset lung` the warped follow-up lung mask must reach Dice ≥ 0.98 with the
//! baseline mask, and the mean error of the 10 landmark pairs must fall below its value after the
//! affine stage alone; both landmark errors stay within bounds near their measured values (the
//! consts below).

use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicBool;

use atlasmorph::io::nifti::read_nifti;
use atlasmorph::registration::params::RegistrationParams;
use atlasmorph::registration::pipeline::register;
use atlasmorph::registration::transform::Transform;
use atlasmorph::volume::{resample, Interpolation, Volume};

/// Mean landmark error (mm) after the whole registration: below elastix's 2.24 mm on this pair
/// (issue 9's target); measured 2.01 (2.02 before outlier weighting, line sweeps and refinement).
const LANDMARKS_FULL_MM: f64 = 2.24;
/// Mean landmark error (mm) after the affine stage alone; measured 5.72.
const LANDMARKS_AFFINE_MM: f64 = 6.0;
/// The landmarks before registration (a check of the data); measured 34.86 mm (31–43 per pair).
const LANDMARKS_IDENTITY_MM: (f64, f64) = (34.0, 36.0);
/// Lung Dice after registration; measured 0.9846 (0.9842 before).
const DICE_MIN: f64 = 0.98;

fn data(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/data/lung-ct-pair").join(name)
}

fn load(name: &str) -> Volume {
    read_nifti(&data(name)).unwrap().into_volume()
}

fn dice(a: &Volume, b: &Volume) -> f64 {
    let (mut inter, mut na, mut nb) = (0usize, 0usize, 0usize);
    for (x, y) in a.as_slice().iter().zip(b.as_slice()) {
        let (x, y) = (*x > 0.5, *y > 0.5);
        inter += (x && y) as usize;
        na += x as usize;
        nb += y as usize;
    }
    2.0 * inter as f64 / (na + nb) as f64
}

fn landmarks() -> (Vec<[f64; 3]>, Vec<[f64; 3]>) {
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(data("lung_landmarks_10pairs.json")).unwrap()).unwrap();
    let pts = |k: &str| -> Vec<[f64; 3]> {
        v[k]["world_lps_mm"]
            .as_array()
            .unwrap()
            .iter()
            .map(|p| [0, 1, 2].map(|a| p[a].as_f64().unwrap()))
            .collect()
    };
    (pts("baseline"), pts("followup"))
}

fn landmark_error(t: &Transform, fixed: &[[f64; 3]], moving: &[[f64; 3]]) -> f64 {
    fixed
        .iter()
        .zip(moving)
        .map(|(f, m)| {
            let y = t.apply(*f);
            ((y[0] - m[0]).powi(2) + (y[1] - m[1]).powi(2) + (y[2] - m[2]).powi(2)).sqrt()
        })
        .sum::<f64>()
        / fixed.len() as f64
}

#[test]
fn lung_preset_reaches_dice_098_and_improves_landmarks() {
    let fixed = load("lung_baseline_ct.nii.gz");
    let moving = load("lung_followup_ct.nii.gz");
    let fixed_mask = load("lung_baseline_lungmask.nii.gz");
    let moving_mask = load("lung_followup_lungmask.nii.gz");
    let params = RegistrationParams::lung();
    let cancel = AtomicBool::new(false);
    let reg = register(&fixed, &moving, &params, &|_| {}, &cancel).unwrap();
    let (lf, lm) = landmarks();
    let affine_only = Transform { affine: reg.transform.affine, elementary: Vec::new() };
    let warp =
        |t: &Transform| resample(&moving_mask, &fixed.geometry, Interpolation::Nearest, 0.0, |x| t.apply(x));
    let dice_affine = dice(&warp(&affine_only), &fixed_mask);
    let dice_full = dice(&warp(&reg.transform), &fixed_mask);
    let err_identity = landmark_error(&Transform::identity(), &lf, &lm);
    let err_affine = landmark_error(&affine_only, &lf, &lm);
    let err_full = landmark_error(&reg.transform, &lf, &lm);
    for c in &reg.cycles {
        eprintln!(
            "stage {} level {} cycle {}: δ {:.1} E0 {:.4} E {:.4} sim {:.5} ({:.3}s)",
            c.ffd_stage,
            c.level,
            c.cycle,
            c.spacing_mm,
            c.energy_zero,
            c.energy,
            c.similarity_before,
            c.seconds
        );
    }
    eprintln!("timings {:?}", reg.timings);
    eprintln!("Dice affine {dice_affine:.4}, full {dice_full:.4}; landmarks identity {err_identity:.2} mm, affine {err_affine:.2} mm, full {err_full:.2} mm");
    assert!(dice_full >= DICE_MIN, "Dice {dice_full}");
    let (lo, hi) = LANDMARKS_IDENTITY_MM;
    assert!((lo..=hi).contains(&err_identity), "landmarks before registration {err_identity} mm");
    assert!(err_affine <= LANDMARKS_AFFINE_MM, "landmarks after the affine stage {err_affine} mm");
    assert!(err_full <= LANDMARKS_FULL_MM, "landmarks after registration {err_full} mm");
    assert!(err_full < err_affine, "landmarks {err_full} vs affine {err_affine}");
    assert_eq!(reg.transform.jacobian_stats(&fixed.geometry).non_positive, 0);
}
