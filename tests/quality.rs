//! Quality metrics against reference tools:
//! - element by element against VTK 9.7.2's `vtkMeshQuality` (Verdict), recorded by
//!   `tests/fixtures/make_quality_fixtures.py` into `tests/fixtures/quality_vtk.json`;
//! - whole tongue meshes against `../shared/data/tongue-fe-mesh*/quality_reference.json`.

use std::path::{Path, PathBuf};

use atlasmorph::mesh::quality::*;
use atlasmorph::mesh::CellKind;
use serde_json::Value;

fn manifest() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn read_json(p: &Path) -> Value {
    let s = std::fs::read_to_string(p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
    serde_json::from_str(&s).unwrap_or_else(|e| panic!("{}: {e}", p.display()))
}

#[track_caller]
fn close(got: f64, want: f64, rtol: f64, atol: f64, what: &str) {
    assert!(
        (got - want).abs() <= atol + rtol * want.abs(),
        "{what}: got {got:.17e}, want {want:.17e} (diff {:e})",
        (got - want).abs()
    );
}

fn points<const N: usize>(v: &Value) -> [[f64; 3]; N] {
    let a = v.as_array().unwrap();
    assert_eq!(a.len(), N);
    std::array::from_fn(|i| {
        let p = a[i].as_array().unwrap();
        [p[0].as_f64().unwrap(), p[1].as_f64().unwrap(), p[2].as_f64().unwrap()]
    })
}

/// Every element of the fixture: our Verdict-defined metrics equal VTK's to ~1e-10.
#[test]
fn elements_match_vtk_mesh_quality() {
    let doc = read_json(&manifest().join("tests/fixtures/quality_vtk.json"));
    let elements = doc["elements"].as_array().unwrap();
    assert!(elements.len() > 100, "fixture holds {} elements", elements.len());
    let (rtol, atol) = (1e-9, 1e-12);
    let mut seen = [0usize; 4];
    for e in elements {
        let name = format!("{} {}", e["kind"].as_str().unwrap(), e["name"].as_str().unwrap());
        let v = &e["verdict"];
        let want = |k: &str| v[k].as_f64().unwrap_or_else(|| panic!("{name}: no {k}"));
        match e["kind"].as_str().unwrap() {
            "tetra" => {
                seen[0] += 1;
                let p = points::<4>(&e["points"]);
                close(tetra_scaled_jacobian(&p), want("scaled_jacobian"), rtol, atol, &format!("{name} SJ"));
                close(tetra_jacobian(&p), want("jacobian"), rtol, atol, &format!("{name} jacobian"));
                close(tetra_edge_ratio(&p), want("edge_ratio"), rtol, atol, &format!("{name} edge ratio"));
                let ar = want("aspect_ratio");
                close(tetra_aspect_ratio(&p), ar, rtol, atol, &format!("{name} aspect ratio"));
                // Q = 1 / Verdict aspect ratio, signed by the orientation.
                let sign = want("jacobian").signum();
                close(tetra_q(&p), sign / ar, rtol, atol, &format!("{name} Q vs 1/aspect ratio"));
            }
            "pyramid" => {
                seen[1] += 1;
                let p = points::<5>(&e["points"]);
                close(
                    pyramid_scaled_jacobian(&p),
                    want("scaled_jacobian"),
                    rtol,
                    atol,
                    &format!("{name} SJ"),
                );
                close(pyramid_jacobian(&p), want("jacobian"), rtol, atol, &format!("{name} jacobian"));
            }
            "wedge" => {
                seen[2] += 1;
                let p = points::<6>(&e["points"]);
                close(wedge_scaled_jacobian(&p), want("scaled_jacobian"), rtol, atol, &format!("{name} SJ"));
                close(wedge_jacobian(&p), want("jacobian"), rtol, atol, &format!("{name} jacobian"));
                close(wedge_edge_ratio(&p), want("edge_ratio"), rtol, atol, &format!("{name} edge ratio"));
            }
            "hexahedron" => {
                seen[3] += 1;
                let p = points::<8>(&e["points"]);
                close(
                    hexahedron_scaled_jacobian(&p),
                    want("scaled_jacobian"),
                    rtol,
                    atol,
                    &format!("{name} SJ"),
                );
                close(hexahedron_jacobian(&p), want("jacobian"), rtol, atol, &format!("{name} jacobian"));
                // Verdict returns -1e30 when the largest corner detJ is <= 0; we return -1 (the
                // reference rule) and clip to [-1, 1].
                let njr = want("nodal_jacobian_ratio");
                let njr = if njr <= -1e29 { -1.0 } else { njr.clamp(-1.0, 1.0) };
                close(hexahedron_jacobian_ratio(&p), njr, rtol, atol, &format!("{name} JR"));
            }
            k => panic!("unknown kind {k}"),
        }
    }
    assert!(seen.iter().all(|&n| n >= 25), "elements per kind: {seen:?}");
}

// ---------------------------------------------------------------------------------------------
// Whole tongue meshes against quality_reference.json.

use atlasmorph::io::mesh_formats::{read_mesh, ReadOptions};
use atlasmorph::mesh::repair::{repair, RepairParams};
use atlasmorph::mesh::Mesh;

fn data(rel: &str) -> PathBuf {
    manifest().join("../shared/data").join(rel)
}

fn load(rel: &str) -> Mesh {
    read_mesh(&data(rel), &ReadOptions::default()).unwrap_or_else(|e| panic!("{rel}: {e}"))
}

/// min / mean / max / n of a list of values.
fn stats(v: &[f64]) -> (f64, f64, f64, usize) {
    let min = v.iter().copied().fold(f64::INFINITY, f64::min);
    let max = v.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    (min, v.iter().sum::<f64>() / v.len() as f64, max, v.len())
}

const RT: f64 = 1e-9;

#[track_caller]
fn check_stats(got: &[f64], want: &Value, what: &str) {
    let (min, mean, max, n) = stats(got);
    assert_eq!(n as u64, want["n"].as_u64().unwrap(), "{what}: n");
    close(min, want["min"].as_f64().unwrap(), RT, 1e-12, &format!("{what}: min"));
    close(mean, want["mean"].as_f64().unwrap(), RT, 1e-12, &format!("{what}: mean"));
    close(max, want["max"].as_f64().unwrap(), RT, 1e-12, &format!("{what}: max"));
}

fn kind_key(k: CellKind) -> &'static str {
    match k {
        CellKind::Tetra => "tetra",
        CellKind::Pyramid => "pyramid",
        CellKind::Wedge => "wedge",
        CellKind::Hexahedron => "hexahedron",
    }
}

/// Verdict's `tet_minimum_angle` as the reference describes it, from the true dihedral angles:
/// `min(d01, d12, d03, d23, 180 − d02, 180 − d13)` for a positive tetrahedron.
fn verdict_style_tet_min_angle(d: [f64; 6]) -> f64 {
    // TETRA_EDGES order: 01, 12, 20, 03, 13, 23
    [d[0], d[1], d[3], d[5], 180.0 - d[2], 180.0 - d[4]].into_iter().fold(f64::INFINITY, f64::min)
}

/// Every figure of one quality_reference.json that atlasmorph computes.
fn compare_with_reference(mesh_rel: &str, reference_rel: &str) {
    let mesh = load(mesh_rel);
    let r = read_json(&data(reference_rel));
    assert_eq!(mesh.points.len() as u64, r["n_points"].as_u64().unwrap());
    assert_eq!(mesh.cells.len() as u64, r["n_cells"].as_u64().unwrap());
    let recs = element_qualities(&mesh).unwrap();
    let summary = summarize(&mesh).unwrap();
    assert_eq!(summary_of(&recs, &QualityTolerances::default()), summary, "summary from records");

    // Element counts.
    let counts = r["cell_type_counts"].as_object().unwrap();
    let by_kind = |k: CellKind| recs.iter().filter(|e| e.kind == k).collect::<Vec<_>>();
    let n_of = |k: &str| counts.get(k).and_then(|v| v.as_u64()).unwrap_or(0) as usize;
    let e = summary.elements;
    assert_eq!(
        (e.total, e.tetra, e.pyramid, e.wedge, e.hexahedron),
        (mesh.cells.len(), n_of("tetra"), n_of("pyramid"), n_of("wedge"), n_of("hexahedron"))
    );

    // Table 1: irregular count and histogram (counts and percent).
    let jr = &r["jr"];
    assert_eq!(summary.irregular as u64, jr["irregular_count"].as_u64().unwrap());
    let labels: Vec<&str> =
        jr["histogram_bins"].as_array().unwrap().iter().map(|v| v.as_str().unwrap()).collect();
    assert_eq!(labels.len(), 6);
    for (i, label) in labels.iter().enumerate() {
        let lo = if i == 0 { f64::NEG_INFINITY } else { HISTOGRAM_EDGES[i] };
        let hi = if i == 5 { f64::INFINITY } else { HISTOGRAM_EDGES[i + 1] };
        let count = recs.iter().filter(|e| e.table1_value() >= lo && e.table1_value() < hi).count();
        assert_eq!(count as u64, jr["histogram_counts"][label].as_u64().unwrap(), "bin {label}");
        let pct = jr["histogram_percent"][label].as_f64().unwrap();
        close(summary.histogram.percent[i], pct, 1e-12, 1e-12, &format!("bin {label} %"));
    }
    let t1: Vec<f64> = recs.iter().map(|e| e.table1_value()).collect();
    check_stats(&t1, &jr["summary"], "JR/Q pooled");

    // The JR distribution (pyramids, wedges, hexahedra pooled) and the Q distribution against the
    // reference's per-kind figures; percentiles against numpy's rule on the records.
    let kinds = r["by_type"].as_object().unwrap();
    let pooled = |names: &[&str], f: &str| -> Vec<f64> {
        names.iter().filter_map(|k| kinds.get(*k)).map(|k| k["jr"][f].as_f64().unwrap()).collect()
    };
    let jr_kinds = ["pyramid", "wedge", "hexahedron"];
    if let Some(d) = summary.jacobian_ratio_distribution {
        let n: f64 = pooled(&jr_kinds, "n").iter().sum();
        let mean = jr_kinds
            .iter()
            .filter_map(|k| kinds.get(*k))
            .map(|k| k["jr"]["mean"].as_f64().unwrap() * k["jr"]["n"].as_f64().unwrap())
            .sum::<f64>()
            / n;
        assert_eq!(d.n as f64, n);
        close(
            d.min,
            pooled(&jr_kinds, "min").into_iter().fold(f64::INFINITY, f64::min),
            RT,
            1e-12,
            "JR dist min",
        );
        close(
            d.max,
            pooled(&jr_kinds, "max").into_iter().fold(f64::NEG_INFINITY, f64::max),
            RT,
            1e-12,
            "JR dist max",
        );
        close(d.mean, mean, RT, 1e-12, "JR dist mean");
        let mut v: Vec<f64> = recs.iter().filter(|e| e.tetra_q.is_none()).map(|e| e.jacobian_ratio).collect();
        v.sort_by(f64::total_cmp);
        let at = |p: f64| {
            let x = p / 100.0 * (v.len() - 1) as f64;
            let i = x.floor() as usize;
            v[i] + (x - i as f64) * (v[(i + 1).min(v.len() - 1)] - v[i])
        };
        close(d.p1, at(1.0), 1e-12, 1e-15, "JR p1");
        close(d.p5, at(5.0), 1e-12, 1e-15, "JR p5");
        close(d.median, at(50.0), 1e-12, 1e-15, "JR median");
        assert_eq!(d.below_poor, v.iter().filter(|&&x| x < 0.03).count());
        assert_eq!(d.non_positive, 0);
    }
    match (summary.tetra_q_distribution, kinds.get("tetra")) {
        (Some(d), Some(t)) => {
            assert_eq!(d.n as u64, t["jr"]["n"].as_u64().unwrap());
            close(d.min, t["jr"]["min"].as_f64().unwrap(), RT, 1e-12, "Q dist min");
            close(d.mean, t["jr"]["mean"].as_f64().unwrap(), RT, 1e-12, "Q dist mean");
            close(d.max, t["jr"]["max"].as_f64().unwrap(), RT, 1e-12, "Q dist max");
        }
        (None, None) => {}
        (d, t) => panic!("tetra Q distribution {d:?} but reference {t:?}"),
    }

    // Per kind: JR (or Q), irregular, edge ratio, corner angles.
    for (kind_name, want) in r["by_type"].as_object().unwrap() {
        let kind = CellKind::ALL.into_iter().find(|&k| kind_key(k) == kind_name).unwrap();
        let es = by_kind(kind);
        assert_eq!(es.len() as u64, want["count"].as_u64().unwrap());
        let what = |m: &str| format!("{kind_name} {m}");
        check_stats(&es.iter().map(|e| e.table1_value()).collect::<Vec<_>>(), &want["jr"], &what("JR/Q"));
        assert_eq!(es.iter().filter(|e| e.irregular).count() as u64, want["irregular"].as_u64().unwrap());
        check_stats(
            &es.iter().map(|e| e.aspect_ratio).collect::<Vec<_>>(),
            &want["edge_ratio_np"],
            &what("edge ratio"),
        );
        check_stats(
            &es.iter().map(|e| e.max_corner_angle_deg).collect::<Vec<_>>(),
            &want["max_corner_angle"],
            &what("max angle"),
        );
        check_stats(
            &es.iter().map(|e| e.min_corner_angle_deg).collect::<Vec<_>>(),
            &want["min_corner_angle"],
            &what("min angle"),
        );
    }

    // Table 2: aspect ratio and corner angle, pooled.
    let ar = &r["aspect_ratio"];
    let s_ar = summary.aspect_ratio.unwrap();
    assert_eq!(s_ar.warnings as u64, ar["warnings"].as_u64().unwrap(), "aspect ratio warnings");
    assert_eq!(s_ar.errors, 0);
    close(s_ar.max, ar["summary"]["max"].as_f64().unwrap(), RT, 0.0, "aspect ratio max");
    check_stats(&recs.iter().map(|e| e.aspect_ratio).collect::<Vec<_>>(), &ar["summary"], "aspect ratio");
    let ca = &r["corner_angle"];
    let s_ca = summary.max_corner_angle_deg.unwrap();
    assert_eq!(s_ca.warnings as u64, ca["warnings"].as_u64().unwrap(), "corner angle warnings");
    assert_eq!(s_ca.errors as u64, ca["errors"].as_u64().unwrap(), "corner angle errors");
    close(s_ca.max, ca["max_summary"]["max"].as_f64().unwrap(), RT, 0.0, "corner angle max");
    check_stats(
        &recs.iter().map(|e| e.min_corner_angle_deg).collect::<Vec<_>>(),
        &ca["min_summary"],
        "min angle",
    );

    // Verdict's figures, per kind, from the element functions.
    let mut sj_all = Vec::new();
    for (kind_name, v) in r["verdict"].as_object().unwrap() {
        let kind = CellKind::ALL.into_iter().find(|&k| kind_key(k) == kind_name).unwrap();
        let cells: Vec<[[f64; 3]; 8]> =
            mesh.cells.iter().filter(|c| c.kind == kind).map(|c| mesh.cell_points(c)).collect();
        let what = |m: &str| format!("verdict {kind_name} {m}");
        let sj: Vec<f64> = by_kind(kind).iter().map(|e| e.scaled_jacobian).collect();
        check_stats(&sj, &v["scaled_jacobian"], &what("scaled Jacobian"));
        assert_eq!(
            sj.iter().filter(|&&x| x <= 0.0).count() as u64,
            v["scaled_jacobian"]["n_nonpositive"].as_u64().unwrap()
        );
        sj_all.extend(sj);
        let t4 = |p: &[[f64; 3]; 8]| [p[0], p[1], p[2], p[3]];
        let t6 = |p: &[[f64; 3]; 8]| [p[0], p[1], p[2], p[3], p[4], p[5]];
        let jac: Vec<f64> = cells
            .iter()
            .map(|p| match kind {
                CellKind::Tetra => tetra_jacobian(&t4(p)),
                CellKind::Pyramid => pyramid_jacobian(&[p[0], p[1], p[2], p[3], p[4]]),
                CellKind::Wedge => wedge_jacobian(&t6(p)),
                CellKind::Hexahedron => hexahedron_jacobian(p),
            })
            .collect();
        check_stats(&jac, &v["jacobian"], &what("jacobian"));
        match kind {
            CellKind::Tetra => {
                let ar: Vec<f64> = cells.iter().map(|p| tetra_aspect_ratio(&t4(p))).collect();
                check_stats(&ar, &v["aspect_ratio"], &what("aspect ratio"));
                let inv_q: Vec<f64> = by_kind(kind).iter().map(|e| 1.0 / e.tetra_q.unwrap()).collect();
                check_stats(&inv_q, &v["aspect_ratio"], &what("1/Q"));
                check_stats(
                    &cells.iter().map(|p| tetra_edge_ratio(&t4(p))).collect::<Vec<_>>(),
                    &v["edge_ratio"],
                    &what("edge ratio"),
                );
                let dih: Vec<[f64; 6]> = cells.iter().map(|p| tetra_dihedral_angles(&t4(p))).collect();
                let dmin: Vec<f64> =
                    dih.iter().map(|d| d.iter().copied().fold(f64::INFINITY, f64::min)).collect();
                let dmax: Vec<f64> = dih.iter().map(|d| d.iter().copied().fold(0.0, f64::max)).collect();
                check_stats(&dmin, &r["by_type"]["tetra"]["dihedral_min"], "tet dihedral min");
                check_stats(&dmax, &r["by_type"]["tetra"]["dihedral_max"], "tet dihedral max");
                let vmin: Vec<f64> = dih.iter().map(|d| verdict_style_tet_min_angle(*d)).collect();
                check_stats(&vmin, &v["min_angle"], &what("min angle (Verdict's definition)"));
            }
            CellKind::Wedge => {
                let er: Vec<f64> = cells.iter().map(|p| wedge_edge_ratio(&t6(p))).collect();
                check_stats(&er, &v["edge_ratio"], &what("edge ratio"));
            }
            CellKind::Hexahedron => {
                let jr: Vec<f64> = cells.iter().map(hexahedron_jacobian_ratio).collect();
                check_stats(&jr, &v["nodal_jacobian_ratio"], &what("nodal Jacobian ratio"));
            }
            CellKind::Pyramid => {}
        }
    }
    // The summary's pooled figures.
    let sj = summary.scaled_jacobian.unwrap();
    let (min, mean, _, _) = stats(&sj_all);
    close(sj.min, min, RT, 0.0, "summary SJ min");
    close(sj.mean, mean, RT, 0.0, "summary SJ mean");
    let jr_non_tet: Vec<f64> =
        recs.iter().filter(|e| e.kind != CellKind::Tetra).map(|e| e.jacobian_ratio).collect();
    let s_jr = summary.jacobian_ratio.unwrap();
    let (min, mean, _, _) = stats(&jr_non_tet);
    close(s_jr.min, min, RT, 0.0, "summary JR min");
    close(s_jr.mean, mean, RT, 0.0, "summary JR mean");
    match r["by_type"].get("tetra") {
        Some(t) => {
            let q = summary.tetra_q.unwrap();
            close(q.min, t["jr"]["min"].as_f64().unwrap(), RT, 0.0, "summary Q min");
            close(q.mean, t["jr"]["mean"].as_f64().unwrap(), RT, 0.0, "summary Q mean");
        }
        None => assert!(summary.tetra_q.is_none()),
    }
}

#[test]
fn tongue_hex_matches_quality_reference() {
    compare_with_reference("tongue-fe-mesh/tongue_hex.vtk", "tongue-fe-mesh/quality_reference.json");
}

#[test]
fn tongue_mixed_matches_quality_reference() {
    compare_with_reference(
        "tongue-fe-mesh-mixed/tongue_mixed.vtk",
        "tongue-fe-mesh-mixed/quality_reference.json",
    );
}

#[test]
fn cell_data_round_trips_through_vtk() {
    let mut mesh = load("tongue-fe-mesh-mixed/tongue_mixed.vtk");
    let recs = attach_cell_data(&mut mesh).unwrap();
    assert_eq!(mesh.validate(), Ok(()));
    let path = std::env::temp_dir().join(format!("atlasmorph-quality-{}.vtk", std::process::id()));
    atlasmorph::io::mesh_formats::write_mesh(&path, &mesh).unwrap();
    let back = read_mesh(&path, &ReadOptions::default()).unwrap();
    let _ = std::fs::remove_file(&path);
    for name in CELL_DATA_NAMES {
        let a = back.cell_data.iter().find(|a| a.name == name).unwrap_or_else(|| panic!("{name} lost"));
        assert_eq!(a.values.len(), recs.len(), "{name}");
    }
    let col = |n: &str| back.cell_data.iter().find(|a| a.name == n).unwrap().values.clone();
    for (i, e) in recs.iter().enumerate() {
        close(col("scaled_jacobian")[i], e.scaled_jacobian, 1e-12, 1e-15, "scaled_jacobian");
        close(col("jacobian_ratio")[i], e.jacobian_ratio, 1e-12, 1e-15, "jacobian_ratio");
        assert_eq!(col("irregular")[i], 0.0);
        match e.tetra_q {
            Some(q) => close(col("tetra_q")[i], q, 1e-12, 1e-15, "tetra_q"),
            None => assert!(col("tetra_q")[i].is_nan(), "tetra_q of a non-tet is NaN"),
        }
    }
}

// ---------------------------------------------------------------------------------------------
// Repair after a smooth deformation of the real tongue mesh.

/// The shear `x ← x + 0.2 mm · cos(2π y / 15 mm)` (det ∇φ = 1 everywhere, |∇u| ≤ 0.084): smooth,
/// volume-preserving and one-to-one, yet it inverts 4 nearly flat hexahedra of tongue_hex.vtk —
/// cells 32, 34, 402 and 404 (two mirror pairs, original JR 0.016, 0.0075, 0.016, 0.0075) —
/// because their trilinear corner Jacobians are close to zero.
fn sheared_tongue() -> Mesh {
    let mut m = load("tongue-fe-mesh/tongue_hex.vtk");
    for p in &mut m.points {
        p[0] += 0.2 * (2.0 * std::f64::consts::PI * p[1] / 15.0).cos();
    }
    m
}

#[test]
fn repair_fixes_the_inverted_tongue_elements_with_small_moves() {
    let mut m = sheared_tongue();
    let before = element_qualities(&m).unwrap();
    let inverted: Vec<usize> =
        before.iter().enumerate().filter(|(_, e)| e.irregular).map(|(i, _)| i).collect();
    assert_eq!(inverted, vec![32, 34, 402, 404]);
    let points_before = m.points.clone();
    let r = repair(&mut m, &RepairParams::default()).unwrap();
    assert_eq!(r.irregular_before, 4);
    assert!(r.repaired && r.irregular_after == 0, "{r:?}");
    assert_eq!(summarize(&m).unwrap().irregular, 0);
    // Few nodes, little distance: one node per inverted element (4 nodes, 0.22 mm mean, 0.24 mm
    // max when this was written), against edges of several mm.
    assert!(r.nodes_moved >= 1 && r.nodes_moved <= 4, "{r:?}");
    assert!(r.max_move_mm < 0.3 && r.mean_move_mm <= r.max_move_mm, "{r:?}");
    // Only nodes of the inverted elements moved.
    let allowed: std::collections::BTreeSet<u32> =
        inverted.iter().flat_map(|&c| m.cells[c].nodes().to_vec()).collect();
    for (i, (a, b)) in points_before.iter().zip(&m.points).enumerate() {
        if a != b {
            assert!(allowed.contains(&(i as u32)), "node {i} moved but is not in an inverted element");
        }
    }
}

#[test]
fn repair_of_the_hex_atlas_mends_its_own_two_corner_angle_errors() {
    // tongue_hex.vtk is regular but has 2 corner-angle errors (max 180.224°, quality_reference.json):
    // `repair` (no atlas) targets them, 2 surface nodes by 0.045 mm each when this was written.
    let mut m = load("tongue-fe-mesh/tongue_hex.vtk");
    let r = repair(&mut m, &RepairParams::default()).unwrap();
    assert_eq!((r.irregular_before, r.irregular_after), (0, 0), "{r:?}");
    assert_eq!((r.corner_angle_errors_before, r.corner_angle_errors_after), (2, 0), "{r:?}");
    assert!(r.repaired && r.nodes_moved == 2 && r.max_move_mm < 0.1, "{r:?}");
    assert_eq!(summarize(&m).unwrap().max_corner_angle_deg.unwrap().errors, 0);
}

#[test]
fn repair_of_a_regular_mesh_is_byte_identical() {
    // The mixed atlas: no irregular element, no Table 2 error (its largest corner angle is
    // 179.804°, just below the 179.9° tolerance); the hexahedral atlas as its own atlas (its two
    // corner-angle errors are exempt) — nothing may move.
    use atlasmorph::mesh::repair::repair_morphed;
    for (rel, own_atlas) in
        [("tongue-fe-mesh-mixed/tongue_mixed.vtk", false), ("tongue-fe-mesh/tongue_hex.vtk", true)]
    {
        let mut m = load(rel);
        let before = m.clone();
        let r = if own_atlas {
            repair_morphed(&mut m, &before, &RepairParams::default()).unwrap()
        } else {
            repair(&mut m, &RepairParams::default()).unwrap()
        };
        let errors = if own_atlas { 2 } else { 0 };
        assert_eq!((r.corner_angle_errors_before, r.exempt, r.nodes_moved), (errors, errors, 0), "{rel}");
        assert!(r.repaired && r.max_move_mm == 0.0, "{rel}");
        assert_eq!(m, before, "{rel}");
        let bits = |m: &Mesh| m.points.iter().flat_map(|p| p.map(f64::to_bits)).collect::<Vec<u64>>();
        assert_eq!(bits(&m), bits(&before), "{rel}: coordinates bit for bit");
        let dir = std::env::temp_dir();
        let (a, b) = (
            dir.join(format!("am-rep-a-{}.vtk", std::process::id())),
            dir.join(format!("am-rep-b-{}.vtk", std::process::id())),
        );
        atlasmorph::io::mesh_formats::write_mesh(&a, &before).unwrap();
        atlasmorph::io::mesh_formats::write_mesh(&b, &m).unwrap();
        let (fa, fb) = (std::fs::read(&a).unwrap(), std::fs::read(&b).unwrap());
        let _ = (std::fs::remove_file(&a), std::fs::remove_file(&b));
        assert!(fa == fb, "{rel}: written files differ");
    }
}

/// The mixed-element atlas under a smooth warp (a 6 % stretch plus sine shears of 2.5 mm amplitude
/// and 6 mm period): elements with corner angles near 180° in the atlas fold past it (3 corner-angle
/// errors, max 184.8°, by an independent numpy check of the same definition).
fn warped_mixed() -> (Mesh, Mesh) {
    use atlasmorph::mesh::morph::{morph, FnMap};
    let atlas = load("tongue-fe-mesh-mixed/tongue_mixed.vtk");
    let warp = |p: [f64; 3]| {
        [
            1.06 * p[0] + MIXED_WARP_MM * (p[2] / MIXED_WARP_PERIOD_MM).sin(),
            0.97 * p[1] + MIXED_WARP_MM * (p[0] / MIXED_WARP_PERIOD_MM).cos(),
            p[2] + MIXED_WARP_MM * (p[1] / MIXED_WARP_PERIOD_MM).sin(),
        ]
    };
    let m = morph(&atlas, &FnMap(warp));
    (atlas, m)
}
const MIXED_WARP_MM: f64 = 2.5;
const MIXED_WARP_PERIOD_MM: f64 = 6.0;
/// Regular cells of the warped mixed atlas the repair gives a new corner-angle warning (> 165°),
/// traded for the 61 inversions it fixes: measured 2 (e.g. cell 2119, 147.6° → 171.2°).
const MIXED_WARP_NEW_WARNINGS: usize = 2;

#[test]
fn repair_of_the_warped_mixed_atlas_removes_the_corner_angle_errors_it_created() {
    use atlasmorph::mesh::repair::repair_morphed;
    let (atlas, mut m) = warped_mixed();
    let morphed = m.clone();
    let tol = QualityTolerances::default();
    let (qa, q0) = (element_qualities(&atlas).unwrap(), element_qualities(&m).unwrap());
    let errors = |q: &[ElementQuality]| q.iter().filter(|e| tol.is_table2_error(e)).count();
    eprintln!(
        "warped mixed atlas: {} Table 2 errors (atlas {}), {} irregular",
        errors(&q0),
        errors(&qa),
        q0.iter().filter(|e| e.irregular).count()
    );
    let r = repair_morphed(&mut m, &atlas, &RepairParams::default()).unwrap();
    eprintln!("{r:?}");
    let q1 = element_qualities(&m).unwrap();
    assert!(r.repaired && r.irregular_after == 0, "{r:?}");
    assert!(errors(&q1) <= errors(&qa), "{} Table 2 errors, the atlas has {}", errors(&q1), errors(&qa));
    assert_eq!(
        r.corner_angle_errors_after,
        q1.iter().filter(|e| tol.is_corner_angle_error(e.max_corner_angle_deg)).count()
    );
    // Never a new error: every element ends regular, with an aspect ratio and a largest corner
    // angle at most max(what it had, the target 179.4°) unless it was irregular. New warnings
    // (above max(before, 165°)) are allowed where an inversion could not be fixed otherwise; they
    // are counted here.
    let target = tol.corner_angle_error_deg - RepairParams::default().corner_angle_margin_deg;
    let mut new_warnings = 0;
    for (i, (b, a)) in q0.iter().zip(&q1).enumerate() {
        assert!(!a.irregular, "cell {i} irregular");
        assert!(!tol.is_table2_error(a), "cell {i}: {a:?}");
        if !b.irregular {
            assert!(a.max_corner_angle_deg <= b.max_corner_angle_deg.max(target), "cell {i}: {b:?} -> {a:?}");
            assert!(a.aspect_ratio <= b.aspect_ratio.max(tol.aspect_ratio_warning), "cell {i}: aspect ratio");
            new_warnings += usize::from(
                a.max_corner_angle_deg > b.max_corner_angle_deg.max(tol.corner_angle_warning_deg),
            );
        }
    }
    eprintln!("cells given a new corner-angle warning: {new_warnings}");
    assert!(new_warnings <= MIXED_WARP_NEW_WARNINGS, "{new_warnings} new warnings");
    // Few nodes, little distance, the surface kept within its cap.
    let moved: Vec<usize> = (0..m.points.len()).filter(|&i| m.points[i] != morphed.points[i]).collect();
    assert_eq!(moved.len(), r.nodes_moved);
    assert!(r.max_surface_move_mm <= RepairParams::default().max_surface_move_mm);
    assert_eq!(r.corner_angle_errors_before, 3, "{r:?}");
    assert!(r.nodes_moved <= 3 * (r.corner_angle_errors_before + r.irregular_before), "{r:?}");
}
