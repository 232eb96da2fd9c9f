//! Known-answer tests on small versions of the validation set (`benches/validation/generator.rs`):
//! the whole job (`workflow::run_job`: register, morph through `T⁻¹`, repair, dense outputs) on
//! subjects made from the atlas by a known map and imaged by another scanner, checked against the
//! truth. Bounds sit near the measured values (in comments); wall-clock is never asserted.

#[path = "../benches/validation/generator.rs"]
#[allow(dead_code)]
mod generator;

use std::sync::atomic::AtomicBool;

use atlasmorph::demo::atlas_with_margin;
use atlasmorph::io::mesh_formats::{read_mesh, ReadOptions};
use atlasmorph::mesh::quality::{summarize, QualityVsAtlas};
use atlasmorph::mesh::repair::{repair_morphed, RepairParams, RepairReport};
use atlasmorph::mesh::Mesh;
use atlasmorph::registration::params::RegistrationParams;
use atlasmorph::registration::transform::Transform;
use atlasmorph::workflow::{morph_atlas, run_job, JobInputs, JobOptions};

struct Outcome {
    rms: f64,
    max: f64,
    affine_rms: f64,
    dense_error: f64,
    non_positive: usize,
    irregular_after: usize,
    dice: f64,
    written_error: f64,
    /// The job's repair of the morphed hexahedral atlas.
    repair: Option<RepairReport>,
    /// The job's mesh next to its atlas.
    vs_atlas: QualityVsAtlas,
    /// The mixed-element atlas moved through the same `T⁻¹`: its repair and its quality next to the atlas.
    mixed_repair: RepairReport,
    mixed_vs_atlas: QualityVsAtlas,
    /// Corner-angle errors the repaired mixed mesh may have beyond its atlas' (a known defect).
    known_mixed_corner_errors: usize,
}

/// The mixed-element atlas (same frame as the hexahedral one) morphed through `T⁻¹` and repaired
/// as the job repairs its mesh.
fn morph_mixed(transform: &Transform) -> (RepairReport, QualityVsAtlas) {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../shared/data/tongue-fe-mesh-mixed/tongue_mixed.vtk");
    let atlas: Mesh = read_mesh(&path, &ReadOptions::default()).unwrap();
    let mut m = morph_atlas(&atlas, transform);
    let r = repair_morphed(&mut m, &atlas, &RepairParams::default()).unwrap();
    (r, QualityVsAtlas::of(&summarize(&atlas).unwrap(), &summarize(&m).unwrap()))
}

fn run(name: &str, factor: usize, known_mixed_corner_errors: usize) -> Outcome {
    let (atlas, anatomy) = atlas_with_margin(generator::ATLAS_MARGIN_MM).unwrap();
    let spec = generator::cases().into_iter().find(|c| c.name == name).unwrap().small(factor);
    let case = generator::generate(&spec, &atlas, &anatomy);
    let out = std::env::temp_dir().join(format!("atlasmorph-validation-{name}-{}", std::process::id()));
    let inputs = JobInputs {
        atlas_image: &atlas.image,
        atlas_mesh: &atlas.mesh,
        atlas_mask: Some(&atlas.mask),
        subject_image: &case.subject,
        subject_mask: Some(&case.mask),
    };
    let cancel = AtomicBool::new(false);
    let params = RegistrationParams::tongue();
    let (summary, mesh, transform) =
        run_job(&inputs, &params, &JobOptions::default(), &out, &|_| {}, &cancel).unwrap();
    let dist = |a: [f64; 3], b: [f64; 3]| {
        ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
    };
    let d: Vec<f64> = mesh.points.iter().zip(&case.truth_nodes).map(|(p, t)| dist(*p, *t)).collect();
    let rms = (d.iter().map(|v| v * v).sum::<f64>() / d.len() as f64).sqrt();
    let affine_only =
        atlasmorph::registration::transform::Transform { affine: transform.affine, elementary: vec![] };
    let da: Vec<f64> = atlas
        .mesh
        .points
        .iter()
        .zip(&case.truth_nodes)
        .map(|(y, t)| dist(affine_only.inverse(*y).unwrap().point, *t))
        .collect();
    // The written displacement against the exact transform at sampled voxels.
    let (g, field) = atlasmorph::io::nifti::read_displacement(&out.join("displacement.nii.gz")).unwrap();
    assert_eq!(g.shape, case.subject.geometry.shape);
    let mut written_error = 0.0f64;
    for o in (0..g.len()).step_by(997) {
        let (i, j, k) = (o % g.shape[0], (o / g.shape[0]) % g.shape[1], o / (g.shape[0] * g.shape[1]));
        let x = g.index_to_world([i as f64, j as f64, k as f64]);
        let y = transform.apply(x);
        let w = field[o];
        for r in 0..3 {
            written_error = written_error.max(((y[r] - x[r]) - w[r] as f64).abs());
        }
    }
    std::fs::remove_dir_all(&out).ok();
    let (mixed_repair, mixed_vs_atlas) = morph_mixed(&transform);
    Outcome {
        rms,
        max: d.iter().copied().fold(0.0, f64::max),
        affine_rms: (da.iter().map(|v| v * v).sum::<f64>() / da.len() as f64).sqrt(),
        dense_error: summary.dense_field_error_mm,
        non_positive: summary.jacobian.non_positive_voxels,
        irregular_after: summary.quality.irregular,
        dice: summary.overlap.map_or(0.0, |o| o.dice),
        written_error,
        repair: summary.repair,
        vs_atlas: summary.quality_vs_atlas,
        mixed_repair,
        mixed_vs_atlas,
        known_mixed_corner_errors,
    }
}

fn check(name: &str, o: &Outcome, rms_bound: f64, dice_bound: f64) {
    check_with_irregular(name, o, rms_bound, dice_bound, 0);
}

fn check_with_irregular(name: &str, o: &Outcome, rms_bound: f64, dice_bound: f64, irregular: usize) {
    eprintln!(
        "{name}: node RMS {:.3} max {:.3} (affine {:.3}) mm, Dice {:.4}, dense error {:.2e} (written {:.2e}) mm, det≤0 {}, irregular {}",
        o.rms, o.max, o.affine_rms, o.dice, o.dense_error, o.written_error, o.non_positive, o.irregular_after
    );
    assert!(o.rms <= rms_bound, "{name}: node RMS {} mm > {rms_bound}", o.rms);
    assert!(o.rms < 0.5 * o.affine_rms, "{name}: the non-rigid stages must halve the affine error");
    assert!(o.dice >= dice_bound, "{name}: Dice {}", o.dice);
    assert!(o.dense_error <= DENSE_ERROR_MM, "{name}: dense field error {} mm", o.dense_error);
    assert!(
        o.written_error <= WRITTEN_ERROR_MM,
        "{name}: written displacement off by {} mm",
        o.written_error
    );
    assert_eq!(o.non_positive, 0, "{name}: folded voxels in the dense field");
    assert!(o.irregular_after <= irregular, "{name}: {} irregular elements after repair", o.irregular_after);
    check_fe_ready(name, "hexahedral atlas", o.repair.as_ref(), &o.vs_atlas, 0);
    check_fe_ready(
        name,
        "mixed atlas",
        Some(&o.mixed_repair),
        &o.mixed_vs_atlas,
        o.known_mixed_corner_errors,
    );
}

/// The repaired mesh is as FE-ready as its atlas (0 irregular, no more Table 2 errors of either
/// kind, but for `known_corner_errors` corner-angle errors more, a known defect), with small moves,
/// and its JR/Q distribution is printed next to the atlas'.
fn check_fe_ready(
    name: &str,
    what: &str,
    r: Option<&RepairReport>,
    v: &QualityVsAtlas,
    known_corner_errors: usize,
) {
    let d = |d: Option<atlasmorph::mesh::quality::Distribution>| {
        d.map_or("-".into(), |d| {
            format!(
                "min {:.4} p1 {:.4} p5 {:.4} median {:.4} mean {:.4} <0.03 {}",
                d.min, d.p1, d.p5, d.median, d.mean, d.below_poor
            )
        })
    };
    eprintln!("{name}, {what}: repair {r:?}");
    eprintln!("  JR atlas   {}\n  JR morphed {}", d(v.jacobian_ratio.atlas), d(v.jacobian_ratio.morphed));
    eprintln!("  Q  atlas   {}\n  Q  morphed {}", d(v.tetra_q.atlas), d(v.tetra_q.morphed));
    eprintln!(
        "  Table 2 errors atlas/morphed: aspect ratio {}/{}, corner angle {}/{} (max {:?}/{:?} deg)",
        v.aspect_ratio_errors.atlas,
        v.aspect_ratio_errors.morphed,
        v.corner_angle_errors.atlas,
        v.corner_angle_errors.morphed,
        v.max_corner_angle_deg.atlas,
        v.max_corner_angle_deg.morphed
    );
    assert_eq!(v.irregular.morphed, 0, "{name}, {what}: irregular elements after repair: {v:?}");
    assert!(v.aspect_ratio_errors.morphed <= v.aspect_ratio_errors.atlas, "{name}, {what}: {v:?}");
    assert!(
        v.corner_angle_errors.morphed <= v.corner_angle_errors.atlas + known_corner_errors,
        "{name}, {what}: more corner-angle errors than the atlas: {v:?}"
    );
    if known_corner_errors == 0 {
        assert!(v.fe_ready, "{name}, {what}: not as FE-ready as the atlas: {v:?}");
    }
    if let Some(r) = r {
        assert!(r.repaired || known_corner_errors > 0, "{name}, {what}: {r:?}");
        assert!(r.max_move_mm <= MAX_REPAIR_MOVE_MM, "{name}, {what}: a node moved {} mm", r.max_move_mm);
        // The 0.5 mm cap of surface nodes is the corner-angle phase's; inversions move them as far as
        // interior nodes (0.3 × the shortest edge).
        let surface_cap = if r.irregular_before == 0 {
            RepairParams::default().max_surface_move_mm
        } else {
            MAX_REPAIR_MOVE_MM
        };
        assert!(r.max_surface_move_mm <= surface_cap, "{r:?}");
    }
}

#[test]
fn coronal_thick_slices_from_another_scanner() {
    let o = run("coronal-256x32-1x5", 2, KNOWN_CORNER_ERRORS_MIXED_CORONAL);
    check("coronal-256x32-1x5 (small 2)", &o, RMS_CORONAL, DICE_CORONAL);
}

#[test]
fn oblique_with_a_lesion() {
    let o = run("oblique-256x25-0.8x4-lesion", 2, 0);
    check_with_irregular(
        "oblique-256x25-0.8x4-lesion (small 2)",
        &o,
        RMS_OBLIQUE,
        DICE_OBLIQUE,
        KNOWN_IRREGULAR_OBLIQUE,
    );
}

/// Irregular elements after repair on the small oblique lesion case: measured 0 (11 before; 10
/// corner-angle errors before, 2 after, the 2 the atlas has; with the refinement in place,
/// `f73e5e7`: 8 before, corner-angle errors 3 before and 1 after). Before the repair also took Table 2
/// errors into account (its moves now keep the cells around a node free of new errors, and its undo
/// step counts them) one hex stayed irregular here (1 since `Beyond::Extend`, commit b643ad1); which
/// of the changes fixed it was not isolated.
const KNOWN_IRREGULAR_OBLIQUE: usize = 0;
/// Corner-angle errors the repaired mixed-element atlas keeps on the small coronal case beyond its
/// atlas' 0, a known defect of the repair (issue 13 item 0). Measured: 0 when the repair was written
/// (its branch), then, after transform changes of about 1e-6 mm (the AVX2 sums of `dcc8672`), 2
/// irregular elements left; with the second inversion pass (an inversion may be traded for a
/// corner-angle error) 0 irregular and 2 corner angles of up to 181.9° that no single-node move
/// within the bounds mends. With outlier weighting, line sweeps and continuous refinement (the
/// registration of `benches/validation/RESULTS.md`'s latest run) the morph leaves 7 corner-angle
/// errors that the repair mends all: 0.
const KNOWN_CORNER_ERRORS_MIXED_CORONAL: usize = 0;
/// Largest node move of a repair on these cases (mm): measured 1.115 (coronal) and 1.146 (oblique)
/// on the hexahedral atlas, 1.304 (coronal) and 0.578 (oblique) on the mixed one — interior nodes,
/// bounded by 0.3 × their shortest edge; surface nodes at most 0.458 mm. With the refinement in
/// place of each level's last labelled transform (`f73e5e7`): 0.997 and 0.452 (hexahedral), 0.862
/// and 0.329 (mixed), surface nodes at most 0.551 mm.
const MAX_REPAIR_MOVE_MM: f64 = 1.5;
/// Node RMS bound (mm) of the small coronal case; measured 0.973 (affine alone 2.925; Dice 0.9705)
/// with the refinement in place (`f73e5e7`), 0.970 (Dice 0.9706) with a refinement transform of its
/// own; 1.178 (Dice 0.9714) before outlier weighting, line sweeps and continuous refinement.
const RMS_CORONAL: f64 = 1.10;
/// Node RMS bound (mm) of the small oblique lesion case; measured 0.732 (affine alone 3.036; Dice
/// 0.9801) with the refinement in place (`f73e5e7`), 0.739 (Dice 0.9798) with a refinement transform
/// of its own; 0.951 (Dice 0.9792), then 0.960 with extended grids, before outlier weighting, line
/// sweeps and continuous refinement.
const RMS_OBLIQUE: f64 = 0.85;
/// Dice bounds of the warped atlas mask against the subject's: measured 0.9705 (coronal) and 0.9801
/// (oblique; 0.9706 and 0.9798, 0.9714 and 0.9792 earlier); the bounds allow a quarter more disagreement (1 − Dice).
const DICE_CORONAL: f64 = 0.964;
const DICE_OBLIQUE: f64 = 0.974;
/// `dense_field_error_mm` bound (the dense outputs against the exact transform at 4000 voxels);
/// measured 9.53e-7 in both cases (9.54e-7 after commit 915b150's decaying region grids): the f32
/// rounding of the stored field (half an f32 ulp is 9.5e-7 mm for displacements of 16–32 mm); with
/// the f32 sums of `registration::packed` (b643ad1) 1.29e-6 (coronal) and 1.41e-6 (oblique); with
/// its AVX2 sums (fused multiply-adds, two accumulators) 2.77e-6 (oblique), three f32 ulps of a
/// 16–32 mm displacement; with the refinement's three more elementary transforms 4.46e-6 (coronal)
/// and 3.67e-6 (oblique), with the refinement in place (`f73e5e7`) 4.25e-6 and 3.84e-6. The bound, 6e-6, fails an interpolation error of 6 nm, where the job
/// accepts up to `DENSE_TOLERANCE_MM` = 5 µm.
const DENSE_ERROR_MM: f64 = 6e-6;
/// The written `displacement.nii.gz` against the exact transform at every 997th voxel, the voxel
/// positions taken from the geometry read back (f32 in the header) and the field stored as f32;
/// measured 3.11e-6 (coronal) and 5.38e-6 (oblique; 1.16e-5 with the interpolated lattice of
/// commit 915b150; 4.17e-6 and 1.38e-5 at b643ad1; 1.55e-5 on the oblique case at 1c31b19, whose packed
/// evaluation sums with `f32` B-spline weights; 1.65e-5 and 1.90e-5 with the refinement, 1.58e-5 and
/// 2.03e-5 with it in place). Bound: 30 nm; a displacement off by a voxel, an axis
/// or a sign is off by millimetres.
const WRITTEN_ERROR_MM: f64 = 3e-5;
