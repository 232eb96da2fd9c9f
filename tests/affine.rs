//! Global (rigid → affine) registration on synthetic volumes with known answers.
//!
//! Phantom: soft-edged ellipsoidal regions (a body and five asymmetric "organs", one darker than the
//! body) in LPS mm, each edge a tanh profile 2.5 mm wide, like tissue boundaries. The subject is the
//! phantom sampled on a 48×48×24 grid of 2×2×4 mm; the atlas is `J(y) = P(T⁻¹(y))` for a known `T`
//! (subject → atlas), sampled on a *different*, oblique grid, so that `J ∘ T = I` up to sampling and
//! the registration must find `T`.
//!
//! Tolerances: the recovered map must agree with the true one to better than half the finest voxel
//! (1 mm) at every corner of the subject grid — the worst place for an affine error, ~70 mm from the
//! centre. Parameter tolerances follow from that: translation 0.5 mm, angles 0.5°, scales and shears
//! 0.01 (0.01 × 70 mm = 0.7 mm at the corners).
//!
//! What limits the accuracy here (measured while building this): the images are sampled at 4 mm
//! along k on two different grids, so even the best NCC alignment sits ~0.5 mm (at the corners) from
//! the truth; on grids twice as fine it is 0.15 mm. Mattes MI with 32 bins has in addition a Parzen-
//! smoothing bias: on two identical copies of this phantom (80% flat background) its maximum lies
//! ~0.55 mm (corners) from the identity, falling as 1/bins (0.24 mm at 64 bins). So the identity test
//! is exact for NCC and held to the 1 mm bound for MI.

use std::sync::atomic::{AtomicBool, Ordering};

use atlasmorph::registration::affine::{
    identity_parameters, register_affine, AffineError, AffineMetric, AffineParams, AffineResult,
    AffineTransform, Initialization, N_PARAMS,
};
use atlasmorph::volume::{Geometry, Volume};

/// (value added inside, centre mm, semi-axes mm).
const REGIONS: [(f64, [f64; 3], [f64; 3]); 6] = [
    (0.5, [0.0, 0.0, 0.0], [38.0, 32.0, 35.0]),
    (0.5, [15.0, -10.0, 8.0], [10.0, 13.0, 9.0]),
    (-0.4, [-12.0, 8.0, -5.0], [11.0, 8.0, 14.0]),
    (0.3, [5.0, 18.0, -15.0], [8.0, 9.0, 8.0]),
    (0.4, [-18.0, -15.0, 12.0], [8.0, 11.0, 10.0]),
    (0.2, [10.0, 12.0, 16.0], [13.0, 8.0, 8.0]),
];
/// Width of the tanh edge profile (mm).
const EDGE_MM: f64 = 2.5;

fn phantom(p: [f64; 3]) -> f64 {
    REGIONS
        .iter()
        .map(|(a, c, s)| {
            // Radial ellipsoid coordinate (1 on the surface), scaled to mm by the smallest semi-axis.
            let q = (0..3).map(|i| ((p[i] - c[i]) / s[i]).powi(2)).sum::<f64>().sqrt();
            let r = s.iter().cloned().fold(f64::INFINITY, f64::min);
            a * 0.5 * (1.0 - ((q - 1.0) * r / EDGE_MM).tanh())
        })
        .sum()
}

fn subject_grid() -> Geometry {
    // 96 × 96 × 96 mm, centred near the LPS origin.
    Geometry::new([48, 48, 24], [2.0, 2.0, 4.0], [-47.0, -47.0, -46.0]).unwrap()
}

fn atlas_grid(shape: [usize; 3]) -> Geometry {
    // Oblique (12° about z, 5° about x), 2×2×4 mm, centred near the origin.
    let (a, b) = (12f64.to_radians(), 5f64.to_radians());
    let rz = [[a.cos(), -a.sin(), 0.0], [a.sin(), a.cos(), 0.0], [0.0, 0.0, 1.0]];
    let rx = [[1.0, 0.0, 0.0], [0.0, b.cos(), -b.sin()], [0.0, b.sin(), b.cos()]];
    let mut d = [[0.0; 3]; 3];
    for r in 0..3 {
        for c in 0..3 {
            d[r][c] = (0..3).map(|k| rx[r][k] * rz[k][c]).sum();
        }
    }
    // Centre the grid on (1.5, −2, 0.5) mm.
    let g0 = Geometry::with_direction(shape, [2.0, 2.0, 4.0], [0.0; 3], d).unwrap();
    let c = g0.center();
    Geometry::with_direction(shape, [2.0, 2.0, 4.0], [1.5 - c[0], -2.0 - c[1], 0.5 - c[2]], d).unwrap()
}

fn sample(g: &Geometry, f: impl Fn([f64; 3]) -> f64) -> Volume {
    Volume::from_fn(g.clone(), |i, j, k| f(g.index_to_world([i as f64, j as f64, k as f64])) as f32)
}

/// Subject image and an atlas image with `J ∘ truth = I` (`intensity` maps the phantom's values).
fn pair(truth: &AffineTransform, atlas_shape: [usize; 3], intensity: fn(f64) -> f64) -> (Volume, Volume) {
    let fixed = sample(&subject_grid(), phantom);
    let inv = truth.inverse().unwrap();
    let moving = sample(&atlas_grid(atlas_shape), |y| intensity(phantom(inv.apply(y))));
    (fixed, moving)
}

fn params(metric: AffineMetric) -> AffineParams {
    AffineParams { metric, ..AffineParams::default() }
}

fn run(fixed: &Volume, moving: &Volume, p: &AffineParams) -> AffineResult {
    let cancel = AtomicBool::new(false);
    register_affine(fixed, moving, p, &|_, _| {}, &cancel).unwrap()
}

fn corner_error(result: &AffineResult, truth: &AffineTransform) -> f64 {
    result.transform.max_distance(truth, &subject_grid().corners())
}

fn check_parameters(result: &AffineResult, truth: &AffineTransform) {
    let want = truth.to_parameters(result.center_mm).unwrap();
    let got = result.parameters;
    let tol = [0.5, 0.5, 0.5, 0.5f64.to_radians(), 0.5f64.to_radians(), 0.5f64.to_radians()];
    for j in 0..N_PARAMS {
        let t = if j < 6 { tol[j] } else { 0.01 };
        assert!(
            (got[j] - want[j]).abs() < t,
            "parameter {j}: got {} want {} (all: {got:?})",
            got[j],
            want[j]
        );
    }
}

fn rigid_truth(center: [f64; 3]) -> AffineTransform {
    // ~8° rotation (about an oblique axis), ~6 mm translation.
    let mut p = identity_parameters();
    p[..6].copy_from_slice(&[4.0, -3.0, 3.5, 3f64.to_radians(), -4f64.to_radians(), 6f64.to_radians()]);
    AffineTransform::from_parameters(&p, center)
}

fn affine_truth(center: [f64; 3]) -> AffineTransform {
    // Scale 1.1 along x, shear 0.05, plus small rotation, anisotropic scale and translation.
    let p = [2.0, -3.0, 1.0, 0.0, 0.0, 4f64.to_radians(), 1.1, 1.0, 0.95, 0.05, 0.0, 0.02];
    AffineTransform::from_parameters(&p, center)
}

#[test]
fn rigid_motion_is_recovered_with_ncc_and_mi() {
    let truth = rigid_truth([2.0, -1.0, 3.0]);
    let (fixed, moving) = pair(&truth, [50, 50, 26], |v| v);
    let before = AffineTransform::identity().max_distance(&truth, &subject_grid().corners());
    assert!(before > 10.0, "the test motion is large: {before} mm at the corners");
    for metric in [AffineMetric::Ncc, AffineMetric::MutualInformation { bins: 32 }] {
        let r = run(&fixed, &moving, &params(metric));
        let err = corner_error(&r, &truth);
        eprintln!(
            "rigid {metric:?}: corner error {err:.3} mm, metric {:.4}, levels {:?}",
            r.final_metric,
            r.levels.iter().map(|l| (l.iterations, l.stop)).collect::<Vec<_>>()
        );
        assert!(err < 1.0, "{metric:?}: corner error {err} mm");
        check_parameters(&r, &truth);
        assert_eq!(r.levels.len(), 6);
        if metric == AffineMetric::Ncc {
            assert!(r.final_metric > 0.99, "NCC at the solution {}", r.final_metric);
        }
    }
}

#[test]
fn affine_scale_and_shear_are_recovered() {
    let truth = affine_truth([0.0, 0.0, 0.0]);
    let (fixed, moving) = pair(&truth, [58, 56, 28], |v| v);
    for metric in [AffineMetric::Ncc, AffineMetric::MutualInformation { bins: 32 }] {
        let r = run(&fixed, &moving, &params(metric));
        let err = corner_error(&r, &truth);
        eprintln!("affine {metric:?}: corner error {err:.3} mm, params {:?}", r.parameters);
        assert!(err < 1.0, "{metric:?}: corner error {err} mm");
        check_parameters(&r, &truth);
    }
}

#[test]
fn mutual_information_handles_inverted_intensities() {
    // Simulated modality change: the atlas is dark where the subject is bright.
    let truth = rigid_truth([0.0, 0.0, 0.0]);
    let (fixed, moving) = pair(&truth, [50, 50, 26], |v| 2.0 - 1.5 * v);
    let p = AffineParams {
        initialization: Initialization::GeometricCenters,
        ..params(AffineMetric::MutualInformation { bins: 32 })
    };
    let r = run(&fixed, &moving, &p);
    let err = corner_error(&r, &truth);
    eprintln!("inverted MI: corner error {err:.3} mm");
    assert!(err < 1.0, "corner error {err} mm");
    check_parameters(&r, &truth);
}

#[test]
fn identity_stays_identity() {
    let fixed = sample(&subject_grid(), phantom);
    for (metric, tol) in [(AffineMetric::Ncc, 1e-9), (AffineMetric::MutualInformation { bins: 32 }, 1.0)] {
        let r = run(&fixed, &fixed, &params(metric));
        let err = r.transform.max_distance(&AffineTransform::identity(), &subject_grid().corners());
        eprintln!("identity {metric:?}: drift {err:.3} mm");
        assert!(err < tol, "{metric:?}: identity drifted by {err} mm");
    }
}

#[test]
fn deterministic_for_a_seed_on_any_thread_count() {
    let truth = affine_truth([0.0, 0.0, 0.0]);
    let (fixed, moving) = pair(&truth, [58, 56, 28], |v| v);
    let mut p = params(AffineMetric::MutualInformation { bins: 32 });
    p.samples = 5000;
    p.rigid_levels.truncate(2);
    p.affine_levels.truncate(2);
    let in_pool = |threads: usize| {
        let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
        pool.install(|| run(&fixed, &moving, &p))
    };
    let a = in_pool(1);
    let b = in_pool(3);
    let c = run(&fixed, &moving, &p);
    assert_eq!(a.parameters.map(f64::to_bits), b.parameters.map(f64::to_bits));
    assert_eq!(a.parameters.map(f64::to_bits), c.parameters.map(f64::to_bits));
    assert_eq!(a.final_metric.to_bits(), b.final_metric.to_bits());
    // A different seed draws other samples: a different (still close) answer.
    let d = run(&fixed, &moving, &AffineParams { seed: p.seed + 1, ..p.clone() });
    assert_ne!(a.parameters, d.parameters);
}

#[test]
fn cancel_before_and_during_the_run() {
    let fixed = sample(&subject_grid(), phantom);
    let cancel = AtomicBool::new(true);
    let r = register_affine(&fixed, &fixed, &AffineParams::default(), &|_, _| {}, &cancel);
    assert!(matches!(r, Err(AffineError::Cancelled)));
    // Raised by the progress sink once the first rigid level has started iterating.
    let cancel = AtomicBool::new(false);
    let truth = rigid_truth([0.0; 3]);
    let (fixed, moving) = pair(&truth, [50, 50, 26], |v| v);
    let calls = std::sync::Mutex::new(Vec::new());
    let progress = |step: &str, f: f64| {
        calls.lock().unwrap().push((step.to_string(), f));
        if step.contains("rigid") && f > 0.0 {
            cancel.store(true, Ordering::Relaxed);
        }
    };
    let r = register_affine(&fixed, &moving, &AffineParams::default(), &progress, &cancel);
    assert!(matches!(r, Err(AffineError::Cancelled)), "{r:?}");
    let calls = calls.into_inner().unwrap();
    assert!(calls.iter().all(|(_, f)| (0.0..=1.0).contains(f)));
    assert!(!calls.iter().any(|(s, _)| s.contains("affine 8")), "stopped before the affine stage: {calls:?}");
}

#[test]
fn no_overlap_and_bad_parameters_are_errors() {
    let fixed = sample(&subject_grid(), phantom);
    let far = Geometry::new([10, 10, 10], [2.0; 3], [5000.0, 0.0, 0.0]).unwrap();
    let moving = sample(&far, |p| phantom([p[0] - 5000.0, p[1], p[2]]));
    let cancel = AtomicBool::new(false);
    let p = AffineParams { initialization: Initialization::Identity, ..AffineParams::default() };
    let r = register_affine(&fixed, &moving, &p, &|_, _| {}, &cancel);
    assert!(matches!(r, Err(AffineError::NoOverlap { .. })), "{r:?}");
    let bad = AffineParams { samples: 3, ..AffineParams::default() };
    let r = register_affine(&fixed, &fixed, &bad, &|_, _| {}, &cancel);
    assert!(matches!(r, Err(AffineError::InvalidParameter { field: "samples", .. })), "{r:?}");
    // Parameters round-trip through JSON (a job records them).
    let json = serde_json::to_string(&AffineParams::default()).unwrap();
    assert_eq!(serde_json::from_str::<AffineParams>(&json).unwrap(), AffineParams::default());
}

// ---------------------------------------------------------------------------------------------
// Real data: the elastix lung CT pair (../shared/data/lung-ct-pair, see its PROVENANCE.md).
// Fixed = subject = baseline, moving = atlas = follow-up (the pair's own fixed/moving roles).

mod lung {
    use super::*;
    use atlasmorph::io::nifti::read_nifti;
    use atlasmorph::volume::{resample, Interpolation};
    use std::path::{Path, PathBuf};

    fn data(name: &str) -> PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/data/lung-ct-pair").join(name)
    }

    fn read(name: &str) -> Volume {
        let mut img = read_nifti(&data(name)).unwrap_or_else(|e| panic!("{name}: {e}"));
        assert_eq!(img.frames.len(), 1, "{name}");
        img.frames.remove(0)
    }

    /// Landmarks in LPS mm: (baseline point, follow-up point) pairs. The JSON gives, per scan, the
    /// 0-based voxel index (i fastest) and the LPS and RAS world positions of the voxel centre; the
    /// LPS positions are checked against the index mapped through the image geometry we read.
    fn landmarks(fixed: &Geometry, moving: &Geometry) -> Vec<([f64; 3], [f64; 3])> {
        let text = std::fs::read_to_string(data("lung_landmarks_10pairs.json")).unwrap();
        let j: serde_json::Value = serde_json::from_str(&text).unwrap();
        let points = |scan: &str, key: &str| -> Vec<[f64; 3]> {
            j[scan][key]
                .as_array()
                .unwrap()
                .iter()
                .map(|p| {
                    let v: Vec<f64> = p.as_array().unwrap().iter().map(|x| x.as_f64().unwrap()).collect();
                    [v[0], v[1], v[2]]
                })
                .collect()
        };
        let check = |scan: &str, g: &Geometry| -> Vec<[f64; 3]> {
            let lps = points(scan, "world_lps_mm");
            for (ijk, w) in points(scan, "voxel_index_ijk").iter().zip(&lps) {
                let p = g.index_to_world(*ijk);
                assert!(
                    (0..3).all(|a| (p[a] - w[a]).abs() < 2e-3),
                    "{scan}: index {ijk:?} is {p:?}, JSON says {w:?}"
                );
            }
            lps
        };
        let b = check("baseline", fixed);
        let f = check("followup", moving);
        assert_eq!(b.len(), 10);
        b.into_iter().zip(f).collect()
    }

    fn dice(a: &Volume, b: &Volume) -> f64 {
        let (mut both, mut na, mut nb) = (0usize, 0usize, 0usize);
        for (x, y) in a.as_slice().iter().zip(b.as_slice()) {
            let (x, y) = (*x > 0.5, *y > 0.5);
            both += (x && y) as usize;
            na += x as usize;
            nb += y as usize;
        }
        2.0 * both as f64 / (na + nb) as f64
    }

    fn dist(a: [f64; 3], b: [f64; 3]) -> f64 {
        ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
    }

    fn evaluate(name: &str, params: &AffineParams) {
        let fixed = read("lung_baseline_ct.nii.gz");
        let moving = read("lung_followup_ct.nii.gz");
        let fixed_mask = read("lung_baseline_lungmask.nii.gz");
        let moving_mask = read("lung_followup_lungmask.nii.gz");
        assert_eq!(fixed.geometry.shape, [115, 157, 129]);
        assert_eq!(moving.geometry.shape, [115, 166, 131]);
        let pairs = landmarks(&fixed.geometry, &moving.geometry);

        let warp = |t: &AffineTransform| {
            resample(&moving_mask, &fixed.geometry, Interpolation::Nearest, 0.0, |p| t.apply(p))
        };
        let tre = |t: &AffineTransform| pairs.iter().map(|(b, f)| dist(t.apply(*b), *f)).collect::<Vec<_>>();
        let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;

        let id = AffineTransform::identity();
        let (dice0, tre0) = (dice(&warp(&id), &fixed_mask), tre(&id));
        let cancel = AtomicBool::new(false);
        let start = std::time::Instant::now();
        let r = register_affine(&fixed, &moving, params, &|_, _| {}, &cancel).unwrap();
        let seconds = start.elapsed().as_secs_f64();
        let (dice1, tre1) = (dice(&warp(&r.transform), &fixed_mask), tre(&r.transform));
        let (dice_init, tre_init) =
            (dice(&warp(&r.initial_transform), &fixed_mask), tre(&r.initial_transform));
        eprintln!(
            "lung {name}: Dice {dice0:.4} (identity) → {dice_init:.4} (initialisation) → {dice1:.4}; \
             landmark error mean {:.2} → {:.2} → {:.2} mm (max {:.2} → {:.2}); {seconds:.2} s; timings {:?}",
            mean(&tre0),
            mean(&tre_init),
            mean(&tre1),
            tre0.iter().cloned().fold(0.0, f64::max),
            tre1.iter().cloned().fold(0.0, f64::max),
            r.timings
        );
        eprintln!(
            "  per-landmark after (mm): {:?}",
            tre1.iter().map(|e| (e * 100.0).round() / 100.0).collect::<Vec<_>>()
        );
        eprintln!("  parameters {:?}", r.parameters);
        for l in &r.levels {
            eprintln!(
                "  {:?} {} mm {:?}: {} steps ({} evals), metric {:.4} → {:.4}, {:.2} s",
                l.stage,
                l.spacing_mm,
                l.fixed_shape,
                l.iterations,
                l.evaluations,
                l.initial_metric,
                l.final_metric,
                l.seconds
            );
        }
        assert!(dice1 >= 0.93, "{name}: Dice after affine registration {dice1}");
        assert!(mean(&tre1) < mean(&tre0), "{name}: landmark error {} → {}", mean(&tre0), mean(&tre1));
    }

    #[test]
    fn lung_pair_default_parameters_mi() {
        evaluate("MI (defaults)", &AffineParams::default());
    }

    #[test]
    fn lung_pair_ncc() {
        evaluate("NCC", &AffineParams { metric: AffineMetric::Ncc, ..AffineParams::default() });
    }
}
