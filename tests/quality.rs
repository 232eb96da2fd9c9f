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
                close(pyramid_scaled_jacobian(&p), want("scaled_jacobian"), rtol, atol, &format!("{name} SJ"));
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
                close(hexahedron_scaled_jacobian(&p), want("scaled_jacobian"), rtol, atol, &format!("{name} SJ"));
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
