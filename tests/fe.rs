//! FE models run in CalculiX, the real peer (issue 13): known answers of a single element and a
//! column under its own weight, the atlas and a morphed mixed-element atlas solved to convergence
//! with their fixed nodes not moving, and the direction of the tongue's response to GGp activation.
//!
//! `ccx` comes from `calculix-ccx` (`.ci/run` installs it). Without it a test is skipped with a
//! message, except under `CI=true`, where it fails.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

use atlasmorph::demo::TONGUE_MUSCLES_JSON;
use atlasmorph::fe::boundary::{ensure_fixed_node_sets, fixed_node_sets, BoundaryParams, BASE, MANDIBLE};
use atlasmorph::fe::folder::{simulate_folder, write_calculix_model};
use atlasmorph::fe::results::{cell_deformation_gradient, von_mises_strain};
use atlasmorph::fe::run::find_ccx;
use atlasmorph::fe::{Activation, Axes, ElementOrder, FeSpec, FixedSet, HexElement, MooneyRivlin};
use atlasmorph::io::mesh_formats::muscles::{attach_muscles_bytes, parse_muscle_file, MuscleFile};
use atlasmorph::io::mesh_formats::vtu::read_vtu;
use atlasmorph::io::mesh_formats::{read_mesh, ReadOptions};
use atlasmorph::mesh::morph::{morph, FnMap};
use atlasmorph::mesh::Mesh;
use serde_json::Value;

/// `ccx`, or `None` (skip) when it is missing outside CI.
fn ccx() -> Option<PathBuf> {
    match find_ccx() {
        Some(p) => Some(p),
        None if std::env::var("CI").as_deref() == Ok("true") => {
            panic!("CalculiX 'ccx' is missing under CI=true (.ci/run installs calculix-ccx)")
        }
        None => {
            eprintln!("skipped: CalculiX 'ccx' is not installed (apt-get install calculix-ccx)");
            None
        }
    }
}

fn tmp(name: &str) -> PathBuf {
    let d = Path::new(env!("CARGO_TARGET_TMPDIR")).join("fe").join(name);
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn asset(p: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join(p)
}

fn solve(name: &str, mesh: &Mesh, muscles: &MuscleFile, spec: &FeSpec) -> (Value, Mesh) {
    let dir = tmp(name);
    write_calculix_model(&dir, mesh, muscles, spec).unwrap();
    let ccx = find_ccx().unwrap();
    let s = simulate_folder(&dir, &ccx, 1).unwrap();
    assert!(s.converged, "{name}: not converged: {s:?}");
    let result = read_vtu(&dir.join("result.vtu"), &ReadOptions::default()).unwrap();
    (serde_json::to_value(&s).unwrap(), result)
}

fn displacement(m: &Mesh) -> Vec<[f64; 3]> {
    let a = m.point_data.iter().find(|a| a.name == "displacement").unwrap();
    a.values.chunks(3).map(|c| [c[0], c[1], c[2]]).collect()
}

/// One 10 mm cube whose fibre is its body diagonal, contracted by 10 % and held only against rigid
/// motion (3-2-1): it takes its stress-free active shape, principal stretches 0.9 and 1/√0.9 twice
/// (CalculiX's thermal stretch `1 + α`), volume kept, the contracted direction along the fibre. The
/// direction is off by a little, measured 2.5° (principal values 0.8101, 1.1111, 1.1112; det F
/// 1.0001): CalculiX's expansion axes do not follow the small rigid rotation that the 3-2-1 supports
/// let the cube make (2.4° for a fibre along a face diagonal). Linear: a single reduced-integration
/// `C3D20R` has spurious zero-energy modes (they do not spread through a mesh of several elements).
#[test]
fn one_element_contracts_along_its_fibre_isochorically() {
    if ccx().is_none() {
        return;
    }
    let mut m = Mesh::hex_box([1, 1, 1], [10.0; 3]);
    m.element_sets.insert("M".into(), vec![0]);
    m.node_sets.insert("a".into(), vec![0]);
    m.node_sets.insert("b".into(), vec![1]);
    m.node_sets.insert("c".into(), vec![2]);
    // Nodes 0 and 7 are the corners (0, 0, 0) and (10, 10, 10).
    let file = r#"{"muscles":[{"index":1,"name":"M","cells":[0],"fibres":[[0,7]]}]}"#;
    let muscles = parse_muscle_file(file.as_bytes(), "m.json").unwrap();
    let spec = FeSpec {
        activations: vec![Activation::parse("M=0.1").unwrap()],
        fixed: vec![
            FixedSet::all("a"),
            FixedSet { set: "b".into(), dofs: [false, true, true] },
            FixedSet { set: "c".into(), dofs: [false, false, true] },
        ],
        element_order: ElementOrder::Linear,
        ..FeSpec::default()
    };
    let (s, r) = solve("one_element", &m, &muscles, &spec);
    let u = displacement(&r);
    let f = cell_deformation_gradient(&m, &m.cells[0], &u);
    let eig = nalgebra::SymmetricEigen::new(f.transpose() * f);
    let mut ev: Vec<(f64, nalgebra::Vector3<f64>)> =
        (0..3).map(|k| (eig.eigenvalues[k], eig.eigenvectors.column(k).into_owned())).collect();
    ev.sort_by(|a, b| a.0.total_cmp(&b.0));
    // Principal values of C = FᵀF: 0.9² = 0.81 and 1/0.9 twice; det F = 1.
    for (got, want) in ev.iter().map(|e| e.0).zip([0.81, 1.0 / 0.9, 1.0 / 0.9]) {
        assert!((got - want).abs() < 2e-3, "C eigenvalues {ev:?}");
    }
    let fib = nalgebra::Vector3::new(1.0, 1.0, 1.0).normalize();
    let angle = ev[0].1.dot(&fib).abs().min(1.0).acos().to_degrees();
    eprintln!("one element: C eigenvalues {ev:?}, det F {}, contracted axis {angle}° off", f.determinant());
    assert!((f.determinant() - 1.0).abs() < 1e-3, "{}", f.determinant());
    assert!(angle < 4.0, "contracted axis {:?} is {angle}° from the fibre", ev[0].1);
    // Green–Lagrange principal strains ½(0.81 − 1) and ½(1/0.9 − 1) twice.
    let (e1, e2): (f64, f64) = (0.5 * (0.81 - 1.0), 0.5 * (1.0 / 0.9 - 1.0));
    let mean = (e1 + 2.0 * e2) / 3.0;
    let want = (2.0 / 3.0 * ((e1 - mean).powi(2) + 2.0 * (e2 - mean).powi(2))).sqrt();
    assert!((von_mises_strain(&f) - want).abs() < 2e-3, "{} vs {want}", von_mises_strain(&f));
    assert_eq!(s["max_fixed_displacement_mm"].as_f64(), Some(0.0), "{s}");
}

/// A 10 × 10 × 50 mm column of the tongue's material, its base fixed, under gravity: the top sags by
/// about ρgH²/(2E) = 1050 · 9.81 · 0.05² / (2 · 6221.8) m = 2.07 mm (uniaxial stress growing linearly
/// downwards; the clamped base, which the estimate ignores, stiffens the bottom). The two element
/// formulations that do not lock agree: quadratic `C3D20R` (the default) measured 1.854 mm, linear
/// `C3D8I` 1.824 mm — both about 11 % under the estimate. The linear `C3D8` locks volumetrically at
/// K = 2·10⁷ Pa: measured 0.169 mm, a known limit stated here so that a change shows.
#[test]
fn a_column_under_its_own_weight_sags_as_the_analytic_estimate() {
    if ccx().is_none() {
        return;
    }
    let mut m = Mesh::hex_box([2, 2, 10], [5.0, 5.0, 5.0]);
    let base: Vec<u32> = (0..m.points.len() as u32).filter(|&n| m.points[n as usize][2] == 0.0).collect();
    let top: Vec<usize> = (0..m.points.len()).filter(|&n| m.points[n][2] == 50.0).collect();
    m.node_sets.insert("base".into(), base);
    let muscles = parse_muscle_file(br#"{"muscles":[]}"#, "none.json").unwrap();
    let sag = |element_order: ElementOrder, hex_element: HexElement| {
        let spec = FeSpec {
            gravity: true,
            fixed: vec![FixedSet::all("base")],
            element_order,
            hex_element,
            ..FeSpec::default()
        };
        let (_, r) = solve(&format!("column_{element_order:?}_{hex_element:?}"), &m, &muscles, &spec);
        let u = displacement(&r);
        -top.iter().map(|&n| u[n][2]).sum::<f64>() / top.len() as f64
    };
    let e = MooneyRivlin::default().youngs_modulus_pa();
    let want_mm = 1050.0 * 9.81 * 0.05f64.powi(2) / (2.0 * e) * 1000.0;
    let quadratic = sag(ElementOrder::Quadratic, HexElement::C3d8);
    let good = sag(ElementOrder::Linear, HexElement::C3d8i);
    let locked = sag(ElementOrder::Linear, HexElement::C3d8);
    eprintln!(
        "column sag: quadratic {quadratic} mm, C3D8I {good} mm, C3D8 {locked} mm, analytic {want_mm} mm"
    );
    assert!((quadratic / want_mm - 1.0).abs() < 0.15, "C3D20R sag {quadratic} mm, analytic {want_mm} mm");
    assert!((good / want_mm - 1.0).abs() < 0.15, "C3D8I sag {good} mm, analytic {want_mm} mm");
    assert!((quadratic / good - 1.0).abs() < 0.03, "C3D20R {quadratic} mm and C3D8I {good} mm disagree");
    assert!(locked < 0.1 * want_mm, "C3D8 sag {locked} mm: no longer locked? update the docs");
}

/// The hexahedral atlas with its muscles and derived fixed sets.
fn hex_atlas() -> (Mesh, MuscleFile) {
    let mut m = read_mesh(&asset("assets/tongue/tongue_hex.vtk"), &ReadOptions::default()).unwrap();
    attach_muscles_bytes(&mut m, TONGUE_MUSCLES_JSON, "muscles", None).unwrap();
    assert!(ensure_fixed_node_sets(&mut m, &Axes::default(), &BoundaryParams::default()));
    (m, parse_muscle_file(TONGUE_MUSCLES_JSON, "muscles").unwrap())
}

#[test]
fn the_fixed_sets_of_the_atlas_cover_the_jaw_attachments() {
    let (m, _) = hex_atlas();
    let (mandible, base) = (&m.node_sets[MANDIBLE], &m.node_sets[BASE]);
    assert_eq!((mandible.len(), base.len()), (86, 89));
    assert!(m.node_sets["jaw"].iter().all(|n| mandible.contains(n)), "every jaw attachment is fixed");
    let hyoid_in_base = m.node_sets["hyoid"].iter().filter(|n| base.contains(n)).count();
    assert_eq!(hyoid_in_base, 40);
    // The rule is geometric: the same sets from a rigidly moved copy with its axes moved along.
    let (c, s) = (0.4f64.cos(), 0.4f64.sin());
    let rot = |p: [f64; 3]| [c * p[0] - s * p[2] + 3.0, p[1] - 7.0, s * p[0] + c * p[2]];
    let moved = morph(&m, &FnMap(rot));
    let linear = |v: [f64; 3]| {
        let (a, o) = (rot(v), rot([0.0; 3]));
        [a[0] - o[0], a[1] - o[1], a[2] - o[2]]
    };
    let axes = Axes::new(linear([-1.0, 0.0, 0.0]), linear([0.0, 0.0, 1.0])).unwrap();
    let (m2, b2) = fixed_node_sets(&moved, &axes, &BoundaryParams::default());
    assert_eq!((&m2, &b2), (mandible, base));
}

/// The atlas with its GGp contracted by 10 % (quadratic elements): CalculiX converges, the 172 fixed
/// nodes stay put, and the front of the tongue moves frontwards (paper: the GGp "propels the tongue
/// frontwards and upwards in its front part"); measured front mean 0.513 mm forwards (0.201 mm with
/// the locking linear C3D8). The vertical part is not asserted: it is −0.307 mm (downwards; the upper
/// tongue turns forwards about the top of the fixed mandible contact, and the tip, in front of it,
/// drops), so "upwards" is not reproduced by this model. The largest displacement (0.973 mm) is on
/// the dorsum above the GGp's fan, forwards and upwards (−0.904, 0, +0.362 mm).
#[test]
fn ggp_activation_of_the_atlas_moves_the_front_forwards() {
    if ccx().is_none() {
        return;
    }
    let (m, muscles) = hex_atlas();
    let spec = FeSpec { activations: vec![Activation::parse("GGP=0.1").unwrap()], ..FeSpec::default() };
    let (s, _) = solve("atlas_ggp", &m, &muscles, &spec);
    eprintln!("atlas GGp: {s}");
    assert_eq!(s["max_fixed_displacement_mm"].as_f64(), Some(0.0), "{s}");
    let front = &s["displacement"]["front_mean_mm"];
    let (fwd, lateral) = (front[0].as_f64().unwrap(), front[2].as_f64().unwrap());
    assert!(fwd > 0.4, "front mean forwards {fwd} mm");
    assert!(lateral.abs() < 0.01 * fwd, "a symmetric activation moves the front straight: {front}");
    // Both sides alike, up to the atlas' own asymmetry (36 of its nodes have no mirror image within
    // 0.001 mm, and the fixed sets differ by 8 nodes): right/left mean displacement measured 1.017.
    let rl = &s["displacement"]["right_left_mean_mm"];
    let (r, l) = (rl[0].as_f64().unwrap(), rl[1].as_f64().unwrap());
    assert!((r / l - 1.0).abs() < 0.2, "right {r} left {l}");
}

/// The atlas under gravity alone, fixed at the mandible and base: the sag is bounded by the free
/// column's ρgH²/(2E) over the tongue's 59 mm height (2.9 mm) and of its order; measured 1.752 mm
/// with quadratic elements (0.172 mm with the locking linear C3D8), at the tip, downwards.
#[test]
fn gravity_on_the_atlas_is_of_the_analytic_order() {
    if ccx().is_none() {
        return;
    }
    let (m, muscles) = hex_atlas();
    let spec = FeSpec { gravity: true, ..FeSpec::default() };
    let (s, _) = solve("atlas_gravity", &m, &muscles, &spec);
    eprintln!("atlas gravity: {s}");
    let (lo, hi) = m.bounds().unwrap();
    let h = (hi[2] - lo[2]) / 1000.0;
    let column_mm = 1050.0 * 9.81 * h * h / (2.0 * spec.material.youngs_modulus_pa()) * 1000.0;
    let max = s["displacement"]["max_displacement_mm"].as_f64().unwrap();
    assert!(max < column_mm && max > 0.4 * column_mm, "max {max} mm, column estimate {column_mm} mm");
    let v = &s["displacement"]["max_vector_mm"];
    assert!(v[2].as_f64().unwrap() < 0.0, "the largest displacement points down: {v}");
    assert_eq!(s["max_fixed_displacement_mm"].as_f64(), Some(0.0));
}

/// The mixed-element atlas (tetrahedra, pyramids as collapsed C3D8, wedges, hexahedra) morphed by a
/// smooth non-affine map, GGp activated with gravity: CalculiX converges and the fixed nodes, carried
/// from the atlas by index, stay put.
#[test]
fn a_morphed_mixed_element_atlas_solves() {
    if ccx().is_none() {
        return;
    }
    let path = asset("../shared/data/tongue-fe-mesh-mixed/tongue_mixed.vtk");
    let mut atlas = read_mesh(&path, &ReadOptions::default()).unwrap();
    attach_muscles_bytes(&mut atlas, TONGUE_MUSCLES_JSON, "muscles", Some("parent_hex")).unwrap();
    ensure_fixed_node_sets(&mut atlas, &Axes::default(), &BoundaryParams::default());
    let warp = |p: [f64; 3]| {
        [
            1.05 * p[0] + 1.5 * (p[2] / 15.0).sin(),
            0.95 * p[1] + 1.0 * (p[0] / 20.0).sin(),
            p[2] + 1.5 * (p[1] / 12.0).cos(),
        ]
    };
    let mut morphed = morph(&atlas, &FnMap(warp));
    assert!(!ensure_fixed_node_sets(&mut morphed, &Axes::default(), &BoundaryParams::default()));
    let muscles = parse_muscle_file(TONGUE_MUSCLES_JSON, "muscles").unwrap();
    let spec = FeSpec {
        activations: vec![Activation::parse("GGP=0.1").unwrap()],
        gravity: true,
        // Linear: the quadratic deck of the mixed atlas (9,554 nodes) takes about 5 minutes.
        element_order: ElementOrder::Linear,
        ..FeSpec::default()
    };
    let (s, r) = solve("mixed_morphed", &morphed, &muscles, &spec);
    assert_eq!(s["max_fixed_displacement_mm"].as_f64(), Some(0.0), "{s}");
    let max = s["displacement"]["max_displacement_mm"].as_f64().unwrap();
    assert!(max > 0.05 && max < 10.0, "{s}");
    let strain = r.cell_data.iter().find(|a| a.name == "von_mises_strain").unwrap();
    assert!(strain.values.iter().all(|v| v.is_finite() && *v >= 0.0));
}

fn atlasmorph(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_atlasmorph")).args(args).stdin(Stdio::null()).output().unwrap()
}

#[test]
fn fe_model_rejects_bad_input_in_one_line() {
    let out = tmp("bad_input");
    let mesh = asset("assets/tongue/tongue_hex.vtk");
    let o = out.display().to_string();
    for (args, want) in [
        (vec!["fe-model", mesh.to_str().unwrap(), "--out", &o, "--activate", "XYZ=0.1"], "no muscle 'XYZ'"),
        (vec!["fe-model", mesh.to_str().unwrap(), "--out", &o, "--activate", "GGP=2"], "level 2"),
        (vec!["fe-model", mesh.to_str().unwrap(), "--out", &o, "--passive", "GGP:top"], "region 'top'"),
        (vec!["simulate", "/nonexistent-folder"], if find_ccx().is_some() { "fe_model.json" } else { "ccx" }),
    ] {
        let r = atlasmorph(&args);
        let err = String::from_utf8_lossy(&r.stderr);
        assert_eq!(r.status.code(), Some(2), "{args:?}: {err}");
        assert_eq!(err.lines().count(), 1, "{err}");
        assert!(err.contains(want), "{args:?}: {err}");
    }
}

fn simulate_json(dir: &Path) -> Value {
    let r = atlasmorph(&["simulate", dir.to_str().unwrap(), "--json"]);
    assert_eq!(r.status.code(), Some(0), "{}", String::from_utf8_lossy(&r.stderr));
    serde_json::from_slice(&r.stdout).unwrap()
}

/// The paper's experiment (its Fig. 9, qualitatively) through the two commands, on the demo
/// subject's tongue (the atlas through the demo's known deformation, the mesh the registration
/// approximates), with the default quadratic elements: GGp contracted by 10 %, before and after a
/// hemiglossectomy that leaves the right half of the GGp (GGP_R) passive. After it, the response is
/// asymmetric — the passive right side moves less, and the front turns towards the passive side (the
/// deviation of the protruded tongue towards the operated side seen after hemiglossectomy) — and the
/// front moves less far forwards. Measured: right/left mean displacement 0.298 / 0.338 mm before
/// (ratio 0.881), 0.134 / 0.181 mm after (0.739); front mean forwards 0.528 mm before, 0.284 mm after;
/// front mean to the right −0.055 mm before, +0.046 mm after. The front's vertical motion
/// (−0.334 / −0.154 mm) is not the paper's "upwards" and is not asserted (see
/// `ggp_activation_of_the_atlas_moves_the_front_forwards`).
#[test]
fn the_ggp_experiment_on_the_demo_subject() {
    if ccx().is_none() {
        return;
    }
    let atlas = atlasmorph::demo::demo_atlas().unwrap();
    let truth = atlasmorph::demo::demo_truth(&atlas);
    let mut mesh = atlas.mesh.clone();
    attach_muscles_bytes(&mut mesh, TONGUE_MUSCLES_JSON, "muscles", None).unwrap();
    ensure_fixed_node_sets(&mut mesh, &Axes::default(), &BoundaryParams::default());
    let subject = morph(&mesh, &FnMap(|p| truth.apply(p)));
    let dir = tmp("experiment");
    let path = dir.join("subject.vtk");
    atlasmorph::io::mesh_formats::write_mesh(&path, &subject).unwrap();
    let (pre, post) = (dir.join("pre"), dir.join("post"));
    let p = path.to_str().unwrap();
    for (out, extra) in [(&pre, vec![]), (&post, vec!["--passive", "GGP:right"])] {
        let mut args = vec!["fe-model", p, "--out", out.to_str().unwrap(), "--activate", "GGP=0.1"];
        args.extend(extra);
        let r = atlasmorph(&args);
        assert_eq!(r.status.code(), Some(0), "{}", String::from_utf8_lossy(&r.stderr));
    }
    // 98 GGp elements, 49 of them GGP_R (the atlas' labels, not the side of a tilted mid-plane).
    for (dir, active) in [(&pre, 98), (&post, 49)] {
        let model: Value =
            serde_json::from_slice(&std::fs::read(dir.join("fe_model.json")).unwrap()).unwrap();
        assert_eq!(model["contents"]["active_elements"], active, "{}", dir.display());
    }
    let (a, b) = (simulate_json(&pre), simulate_json(&post));
    eprintln!("GGp experiment: before {a}\nafter {b}");
    for s in [&a, &b] {
        assert_eq!(s["converged"], true);
        assert_eq!(s["max_fixed_displacement_mm"].as_f64(), Some(0.0));
    }
    let f = |s: &Value, k: usize| s["displacement"]["front_mean_mm"][k].as_f64().unwrap();
    let ratio = |s: &Value| {
        let rl = &s["displacement"]["right_left_mean_mm"];
        rl[0].as_f64().unwrap() / rl[1].as_f64().unwrap()
    };
    assert!(f(&a, 0) > 0.4 && f(&b, 0) > 0.2, "the front moves forwards before and after: {a} {b}");
    assert!(f(&b, 0) < 0.7 * f(&a, 0), "after surgery the front moves less far forwards: {a} {b}");
    assert!(f(&b, 2) - f(&a, 2) > 0.05, "after surgery the front turns towards the passive side: {a} {b}");
    assert!(
        ratio(&b) < 0.9 * ratio(&a),
        "after: the passive right side moves less, {} vs {}",
        ratio(&b),
        ratio(&a)
    );
}
