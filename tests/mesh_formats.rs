//! Mesh formats against the real tongue meshes in `../shared/data/tongue-fe-mesh*`: reference counts
//! and bounding boxes from `mesh_stats.json`, lossless round trips, and malformed-input errors.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};

use atlasmorph::io::mesh_formats::vtk::{self, VtkEncoding};
use atlasmorph::io::mesh_formats::vtu::{self, VtuEncoding, VtuWriteOptions};
use atlasmorph::io::mesh_formats::{abaqus, ansys, febio, gmsh, json, muscles};
use atlasmorph::io::mesh_formats::{
    read_mesh, read_mesh_bytes, write_mesh, Location, MeshFormat, MeshFormatError, ReadOptions,
};
use atlasmorph::mesh::{CellKind, DataArray, Mesh, ScalarType};

fn data(rel: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/data").join(rel)
}

fn hex_path() -> PathBuf {
    data("tongue-fe-mesh/tongue_hex.vtk")
}

fn mixed_path() -> PathBuf {
    data("tongue-fe-mesh-mixed/tongue_mixed.vtk")
}

/// A unique file name in the temp folder.
fn temp(ext: &str) -> PathBuf {
    static N: AtomicUsize = AtomicUsize::new(0);
    let n = N.fetch_add(1, Ordering::SeqCst);
    std::env::temp_dir().join(format!("atlasmorph-mesh-formats-{}-{n}.{ext}", std::process::id()))
}

fn stats(rel: &str) -> serde_json::Value {
    serde_json::from_slice(&std::fs::read(data(rel)).unwrap()).unwrap()
}

fn read(path: &Path) -> Mesh {
    read_mesh(path, &ReadOptions::default()).unwrap_or_else(|e| panic!("{e}"))
}

/// Points equal to 1e-9 mm, identical cells, sets and data (arrays compared by name).
fn assert_same(a: &Mesh, b: &Mesh, what: &str) {
    assert_eq!(a.points.len(), b.points.len(), "{what}: point count");
    for (i, (p, q)) in a.points.iter().zip(&b.points).enumerate() {
        for k in 0..3 {
            assert!((p[k] - q[k]).abs() <= 1e-9, "{what}: point {i} {p:?} vs {q:?}");
        }
    }
    assert_eq!(a.cells, b.cells, "{what}: cells");
    assert_eq!(a.element_sets, b.element_sets, "{what}: element sets");
    assert_eq!(a.node_sets, b.node_sets, "{what}: node sets");
    for (x, y, kind) in [(&a.cell_data, &b.cell_data, "cell"), (&a.point_data, &b.point_data, "point")] {
        let mut xs: Vec<_> = x.iter().collect();
        let mut ys: Vec<_> = y.iter().collect();
        xs.sort_by(|p, q| p.name.cmp(&q.name));
        ys.sort_by(|p, q| p.name.cmp(&q.name));
        assert_eq!(xs, ys, "{what}: {kind} data");
    }
    assert_eq!(a.polylines, b.polylines, "{what}: polylines");
}

/// A tongue mesh with element sets (one per muscle bit of `muscle_bitmask`), node sets (jaw/hyoid from
/// `attachment`) and a unit direction field, so round trips have sets and directions to keep.
fn enriched(path: &Path) -> Mesh {
    let mut m = read(path);
    let bits = m.cell_data.iter().find(|a| a.name == "muscle_bitmask").unwrap().values.clone();
    for b in 0..21 {
        let ids: Vec<u32> =
            (0..bits.len() as u32).filter(|&i| (bits[i as usize] as u64 >> b) & 1 == 1).collect();
        m.element_sets.insert(format!("muscle {b}"), ids);
    }
    let att = m.point_data.iter().find(|a| a.name == "attachment").unwrap().values.clone();
    for (b, name) in [(0, "jaw"), (1, "hyoid")] {
        let ids: Vec<u32> =
            (0..att.len() as u32).filter(|&i| (att[i as usize] as u64 >> b) & 1 == 1).collect();
        m.node_sets.insert(name.into(), ids);
    }
    let dirs: Vec<f64> = m
        .points
        .iter()
        .flat_map(|p| {
            let n = (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt();
            [p[0] / n, p[1] / n, p[2] / n]
        })
        .collect();
    m.point_data.push(DataArray {
        name: "fibre dir".into(),
        components: 3,
        values: dirs,
        stored: ScalarType::Float64,
        is_direction: true,
    });
    m
}

#[test]
fn enriched_meshes_have_sets() {
    let m = enriched(&hex_path());
    assert_eq!(m.element_sets.len(), 21);
    // GGP_L (muscle bit 0) has 49 cells in mesh_stats.json.
    assert_eq!(m.element_sets["muscle 0"].len(), 49);
    assert_eq!(m.node_sets["jaw"].len(), stats_jaw_count());
}

fn stats_jaw_count() -> usize {
    let j: serde_json::Value =
        serde_json::from_slice(&std::fs::read(data("tongue-fe-mesh/tongue_muscles.json")).unwrap()).unwrap();
    j["jaw_attachment_nodes"].as_array().unwrap().len()
}

fn check_stats(m: &Mesh, s: &serde_json::Value) {
    assert_eq!(m.points.len() as u64, s["n_points"].as_u64().unwrap());
    assert_eq!(m.cells.len() as u64, s["n_cells"].as_u64().unwrap());
}

#[test]
fn vtk_hex_matches_mesh_stats() {
    let m = read(&hex_path());
    let s = stats("tongue-fe-mesh/mesh_stats.json");
    check_stats(&m, &s);
    assert_eq!(m.count_by_kind().get(&CellKind::Hexahedron), Some(&740));
    assert_eq!(m.count_by_kind().len(), 1);
    let (lo, hi) = m.bounds().unwrap();
    for k in 0..3 {
        // mesh_stats.json rounds to 3 decimals.
        assert!((lo[k] - s["bbox_mm_min"][k].as_f64().unwrap()).abs() <= 5e-4, "bbox min {lo:?}");
        assert!((hi[k] - s["bbox_mm_max"][k].as_f64().unwrap()).abs() <= 5e-4, "bbox max {hi:?}");
    }
    let names: Vec<&str> = m.cell_data.iter().map(|a| a.name.as_str()).collect();
    assert_eq!(names, ["ansys_elem_id", "muscle_bitmask", "muscle_primary", "muscle_count"]);
    let ids = &m.cell_data[0];
    assert_eq!(ids.stored, atlasmorph::mesh::ScalarType::Int32);
    assert_eq!(ids.values.first(), Some(&1.0));
    assert_eq!(ids.values.last(), Some(&740.0));
    assert_eq!(m.point_data.len(), 2);
    assert_eq!(m.points[0], [113.6, -23.972, 87.835]);
    assert_eq!(m.cells[0].nodes(), [10, 8, 7, 9, 169, 170, 167, 168]);
}

#[test]
fn vtk_mixed_matches_mesh_stats() {
    let m = read(&mixed_path());
    let s = stats("tongue-fe-mesh-mixed/mesh_stats.json");
    check_stats(&m, &s);
    let by = m.count_by_kind();
    for (kind, key) in [
        (CellKind::Tetra, "tetra"),
        (CellKind::Pyramid, "pyramid"),
        (CellKind::Wedge, "wedge"),
        (CellKind::Hexahedron, "hexahedron"),
    ] {
        assert_eq!(by[&kind] as u64, s["per_type"][key]["count"].as_u64().unwrap(), "{key}");
    }
    // Nodes 0..945 are the hex mesh's nodes; the new nodes lie inside, so the boxes agree.
    let hex = read(&hex_path());
    assert_eq!(m.points[..946], hex.points[..]);
    assert_eq!(m.bounds(), hex.bounds());
    assert_eq!(m.cell_data.len(), 5);
    assert_eq!(m.point_data.len(), 2);
}

#[test]
fn fibres_read_308_lines() {
    let f = vtk::read_polylines(&data("tongue-fe-mesh/tongue_fibres.vtk")).unwrap();
    assert_eq!(f.points.len(), 948);
    assert_eq!(f.lines.len(), 308);
    assert_eq!(f.line_data.len(), 1);
    assert_eq!(f.line_data[0].name, "muscle_index");
    let idx = &f.line_data[0].values;
    assert_eq!(idx.len(), 308);
    assert_eq!(idx.iter().cloned().fold(f64::MAX, f64::min), 1.0);
    assert_eq!(idx.iter().cloned().fold(0.0, f64::max), 21.0);
    // First GGP_L fibre of tongue_muscles.json.
    assert_eq!(f.lines[0], [397, 396, 133, 270, 123, 115, 110, 109, 203, 204, 205, 120]);
    let tmp = temp("vtk");
    for enc in [VtkEncoding::Ascii, VtkEncoding::Binary] {
        vtk::write_polylines(&tmp, &f, enc).unwrap();
        assert_eq!(vtk::read_polylines(&tmp).unwrap(), f, "{enc:?}");
    }
    let _ = std::fs::remove_file(tmp);
}

#[test]
fn vtk_round_trips_ascii_and_binary() {
    for path in [hex_path(), mixed_path()] {
        let m = read(&path);
        for enc in [VtkEncoding::Ascii, VtkEncoding::Binary] {
            let tmp = temp("vtk");
            vtk::write_vtk_with(&tmp, &m, enc).unwrap();
            let back = read(&tmp);
            assert_same(&m, &back, &format!("{} {enc:?}", path.display()));
            let bytes = std::fs::read(&tmp).unwrap();
            let mem = read_mesh_bytes(&bytes, MeshFormat::Vtk, &ReadOptions::default()).unwrap();
            assert_same(&m, &mem, "from bytes");
            let _ = std::fs::remove_file(tmp);
        }
        let tmp = temp("vtk");
        write_mesh(&tmp, &m).unwrap();
        assert_same(&m, &read(&tmp), "write_mesh");
        let _ = std::fs::remove_file(tmp);
    }
}

/// The error of reading `text` as a legacy VTK file.
fn vtk_err(text: &str) -> MeshFormatError {
    read_mesh_bytes(text.as_bytes(), MeshFormat::Vtk, &ReadOptions::default()).unwrap_err()
}

fn line_of(e: &MeshFormatError) -> usize {
    match e {
        MeshFormatError::Malformed { at: Location::Line(l), .. } => *l,
        other => panic!("expected a malformed-input error with a line, got {other:?}"),
    }
}

const HEAD: &str = "# vtk DataFile Version 3.0\nt\nASCII\nDATASET UNSTRUCTURED_GRID\n";

#[test]
fn vtk_malformed_files_name_the_line() {
    let tet = "POINTS 4 double\n0 0 0\n1 0 0\n0 1 0\n0 0 1\nCELLS 1 5\n4 0 1 2 3\nCELL_TYPES 1\n10\n";
    let ok = format!("{HEAD}{tet}");
    assert!(read_mesh_bytes(ok.as_bytes(), MeshFormat::Vtk, &ReadOptions::default()).is_ok());
    // Truncated inside the points.
    let e = vtk_err(&ok[..ok.find("0 1 0").unwrap()]);
    assert_eq!(line_of(&e), 8, "{e}");
    // Garbage number on line 8.
    let e = vtk_err(&ok.replace("0 1 0", "0 x1 0"));
    assert_eq!(line_of(&e), 8, "{e}");
    assert!(e.to_string().contains("<memory>") && e.to_string().contains("x1"), "{e}");
    // Node index out of range on line 11.
    let e = vtk_err(&ok.replace("4 0 1 2 3", "4 0 1 2 9"));
    assert_eq!(line_of(&e), 11, "{e}");
    // Bad counts: more cells announced than present.
    let e = vtk_err(&ok.replace("CELLS 1 5", "CELLS 2 5"));
    assert_eq!(line_of(&e), 10, "{e}");
    // A huge count is refused before allocating.
    let e = vtk_err(&ok.replace("POINTS 4", "POINTS 4000000000000"));
    assert_eq!(line_of(&e), 5, "{e}");
    // Cell data length disagrees with the cells.
    let e = vtk_err(&format!("{ok}CELL_DATA 2\nSCALARS a int 1\nLOOKUP_TABLE default\n1 2\n"));
    assert_eq!(line_of(&e), 14, "{e}");
    // Not a VTK file at all.
    assert_eq!(line_of(&vtk_err("hello\n")), 1);
    // Binary file cut short: the error gives a byte offset.
    let m = read(&hex_path());
    let b = vtk::vtk_bytes(&m, VtkEncoding::Binary, "b").unwrap();
    let e = read_mesh_bytes(&b[..b.len() / 2], MeshFormat::Vtk, &ReadOptions::default()).unwrap_err();
    assert!(matches!(e, MeshFormatError::Malformed { at: Location::Byte(_), .. }), "{e}");
}

#[test]
fn vtk_round_trips_sets_and_directions() {
    for path in [hex_path(), mixed_path()] {
        let m = enriched(&path);
        for enc in [VtkEncoding::Ascii, VtkEncoding::Binary] {
            let b = vtk::vtk_bytes(&m, enc, "x").unwrap();
            let back = read_mesh_bytes(&b, MeshFormat::Vtk, &ReadOptions::default()).unwrap();
            assert_same(&m, &back, &format!("{} {enc:?}", path.display()));
        }
    }
}

#[test]
fn vtu_round_trips_every_encoding() {
    for path in [hex_path(), mixed_path()] {
        let m = enriched(&path);
        for encoding in
            [VtuEncoding::Ascii, VtuEncoding::Binary, VtuEncoding::AppendedBase64, VtuEncoding::AppendedRaw]
        {
            for compress in [false, true] {
                for header64 in [false, true] {
                    let o = VtuWriteOptions { encoding, compress, header64 };
                    let b = vtu::vtu_bytes(&m, &o, "x.vtu").unwrap();
                    let back = read_mesh_bytes(&b, MeshFormat::Vtu, &ReadOptions::default())
                        .unwrap_or_else(|e| panic!("{o:?}: {e}"));
                    assert_same(&m, &back, &format!("{} {o:?}", path.display()));
                }
            }
        }
        let tmp = temp("vtu");
        write_mesh(&tmp, &m).unwrap();
        assert_same(&m, &read(&tmp), "vtu via write_mesh");
        let _ = std::fs::remove_file(tmp);
    }
}

/// The byte offset of a malformed-input error.
fn byte_of(e: &MeshFormatError) -> u64 {
    match e {
        MeshFormatError::Malformed { at: Location::Byte(b), .. } => *b,
        other => panic!("expected a malformed-input error with a byte offset, got {other:?}"),
    }
}

#[test]
fn vtu_malformed_files_name_the_offset() {
    let m = read(&hex_path());
    let ascii = VtuWriteOptions { encoding: VtuEncoding::Ascii, compress: false, header64: true };
    let text = String::from_utf8(vtu::vtu_bytes(&m, &ascii, "x").unwrap()).unwrap();
    let err = |t: &[u8]| read_mesh_bytes(t, MeshFormat::Vtu, &ReadOptions::default()).unwrap_err();
    // Truncated.
    let e = err(&text.as_bytes()[..text.len() / 2]);
    assert!(byte_of(&e) > 0, "{e}");
    // Garbage number: the error points at the DataArray holding it.
    let at = text.find("113.6 ").unwrap();
    let e = err(text.replacen("113.6 ", "11x3.6 ", 1).as_bytes());
    let b = byte_of(&e) as usize;
    assert!(b < at && text[b..].starts_with("<DataArray") && e.to_string().contains("11x3.6"), "{e}");
    // Bad count.
    let e = err(text.replace("NumberOfPoints=\"946\"", "NumberOfPoints=\"947\"").as_bytes());
    assert!(e.to_string().contains("values, expected 2841"), "{e}");
    // Bad node index.
    let conn = text.find("Name=\"connectivity\"").unwrap();
    let mut bad = text.clone();
    let first = conn + text[conn..].find("10 ").unwrap();
    bad.replace_range(first..first + 3, "9999 ");
    let e = err(bad.as_bytes());
    let b = byte_of(&e) as usize;
    assert!(
        e.to_string().contains("9999")
            && bad[b..].starts_with("<DataArray type=\"Int64\" Name=\"connectivity\""),
        "{e}"
    );
    // Compressed binary with a corrupt zlib stream.
    let bin = vtu::vtu_bytes(
        &m,
        &VtuWriteOptions { encoding: VtuEncoding::AppendedRaw, compress: true, header64: false },
        "x",
    )
    .unwrap();
    let mut bad = bin.clone();
    let n = bad.len();
    for b in &mut bad[n - 400..n - 40] {
        *b ^= 0x5a;
    }
    let e = err(&bad);
    assert!(byte_of(&e) > 0, "{e}");
    // A header claiming 2^40 points is refused without allocating.
    let e = err(text.replace("NumberOfPoints=\"946\"", "NumberOfPoints=\"1099511627776\"").as_bytes());
    assert!(e.to_string().contains("NumberOfPoints"), "{e}");
}

fn array<'a>(arrays: &'a [DataArray], name: &str) -> &'a DataArray {
    arrays.iter().find(|a| a.name == name).unwrap_or_else(|| panic!("no array {name}"))
}

#[test]
fn ansys_original_is_tongue_hex_after_scale() {
    let opts = ReadOptions { ansys_scale: 1000.0, ..Default::default() };
    let a = read_mesh(&data("tongue-fe-mesh/original/tongue.node"), &opts).unwrap();
    let b = read_mesh(&data("tongue-fe-mesh/original/tongue.elem"), &opts).unwrap();
    assert_eq!(a, b, "either file of the pair names the mesh");
    let v = read(&hex_path());
    assert_eq!(a.points.len(), 946);
    for (p, q) in a.points.iter().zip(&v.points) {
        for k in 0..3 {
            assert!((p[k] - q[k]).abs() <= 1e-9, "{p:?} vs {q:?}");
        }
    }
    assert_eq!(a.cells, v.cells);
    assert_eq!(array(&a.cell_data, "ansys_elem_id"), array(&v.cell_data, "ansys_elem_id"));
    assert_eq!(array(&a.point_data, "ansys_node_id"), array(&v.point_data, "ansys_node_id"));
    for name in ["ansys_mat", "ansys_type", "ansys_real", "ansys_secnum"] {
        assert!(array(&a.cell_data, name).values.iter().all(|&x| x == 1.0), "{name}");
    }
    assert!(array(&a.cell_data, "ansys_esys").values.iter().all(|&x| x == 0.0));
    // Without the scale the same numbers come out in metres: no guessing.
    let m = read_mesh(&data("tongue-fe-mesh/original/tongue.node"), &ReadOptions::default()).unwrap();
    assert!((m.points[0][0] - 0.1136).abs() < 1e-15);
}

#[test]
fn ansys_round_trips_both_meshes() {
    for path in [hex_path(), mixed_path()] {
        let m = read(&path);
        for scale in [1.0, 1000.0] {
            let tmp = temp("node");
            ansys::write_ansys_scaled(&tmp, &m, scale).unwrap();
            let back = read_mesh(
                &tmp.with_extension("elem"),
                &ReadOptions { ansys_scale: scale, ..Default::default() },
            )
            .unwrap();
            for (p, q) in m.points.iter().zip(&back.points) {
                for k in 0..3 {
                    assert!((p[k] - q[k]).abs() <= 1e-9, "{p:?} vs {q:?}");
                }
            }
            assert_eq!(back.points.len(), m.points.len());
            assert_eq!(back.cells, m.cells, "{} scale {scale}", path.display());
            // ANSYS ids present in the source come back unchanged.
            for a in m.cell_data.iter().chain(&m.point_data).filter(|a| a.name.starts_with("ansys_")) {
                let all = back.cell_data.iter().chain(&back.point_data);
                assert_eq!(all.clone().find(|b| b.name == a.name), Some(a));
            }
            let _ = std::fs::remove_file(&tmp);
            let _ = std::fs::remove_file(tmp.with_extension("elem"));
        }
    }
}

#[test]
fn ansys_malformed_files_name_the_line() {
    let node = "1 0 0 0\n2 1 0 0\n3 0 1 0\n4 0 0 1\n5 1 1 1\n";
    let elem = "1 2 3 3 4 4 4 4 1 1 1 1 0 1\n";
    let o = ReadOptions::default();
    let m = ansys::read_ansys_bytes(node.as_bytes(), elem.as_bytes(), "n", "e", &o).unwrap();
    assert_eq!(m.cells[0].kind, CellKind::Tetra);
    let err =
        |n: &str, e: &str| ansys::read_ansys_bytes(n.as_bytes(), e.as_bytes(), "n", "e", &o).unwrap_err();
    let check = |e: MeshFormatError, file: &str, line: usize| match &e {
        MeshFormatError::Malformed { file: f, at: Location::Line(l), .. } if f == file && *l == line => {}
        _ => panic!("expected {file} line {line}: {e}"),
    };
    check(err(&node.replace("3 0 1 0", "3 0 1x 0"), elem), "n", 3);
    check(err(&node.replace("3 0 1 0", "3 0 1"), elem), "n", 3);
    check(err(&node.replace("5 1 1 1", "2 1 1 1"), elem), "n", 5);
    // A node id that is not in the node file.
    check(err(node, &format!("{elem}1 2 3 3 4 4 4 9 1 1 1 1 0 2\n")), "e", 2);
    // A degenerate brick of none of ANSYS' forms (O = P but K ≠ L and not M = N = O = P).
    check(err(node, &format!("{elem}1 2 3 4 5 5 6 6 1 1 1 1 0 2\n")), "e", 2);
    check(err(node, &format!("{elem}1 2 3 4\n")), "e", 2);
    check(err(node, &format!("{elem}1 2 3 4 5 5 5 5 1 1 1 1 0 1\n")), "e", 2);
    check(err(node, &format!("{elem}\n\n1 1 3 4 5 5 5 5 1 1 1 1 0 3\n")), "e", 4);
}

/// Like [`assert_same`] for formats that keep values but not the stored type or direction flag.
fn assert_same_values(a: &Mesh, b: &Mesh, what: &str) {
    let strip = |m: &Mesh| {
        let mut m = m.clone();
        for d in m.cell_data.iter_mut().chain(m.point_data.iter_mut()) {
            d.stored = ScalarType::Float64;
            d.is_direction = false;
        }
        m
    };
    assert_same(&strip(a), &strip(b), what);
}

/// `b` with every float data value replaced by `a`'s when the two differ by at most 2 ulp: serde_json's
/// default float parser (no `float_roundtrip` feature) may be 1 ulp off on long mantissas.
fn json_float_rounded(a: &Mesh, b: &Mesh) -> Mesh {
    let mut b = b.clone();
    let fix = |xs: &[DataArray], ys: &mut [DataArray]| {
        for (x, y) in xs.iter().zip(ys.iter_mut()) {
            for (u, v) in x.values.iter().zip(y.values.iter_mut()) {
                if (u - *v).abs() <= 2.0 * f64::EPSILON * u.abs() {
                    *v = *u;
                }
            }
        }
    };
    fix(&a.cell_data, &mut b.cell_data);
    fix(&a.point_data, &mut b.point_data);
    b
}

#[test]
fn json_round_trips_everything() {
    for path in [hex_path(), mixed_path()] {
        let mut m = enriched(&path);
        vtk::read_fibres(&data("tongue-fe-mesh/tongue_fibres.vtk"), &mut m).unwrap();
        let tmp = temp("json");
        write_mesh(&tmp, &m).unwrap();
        let back = read(&tmp);
        assert_same(&m, &json_float_rounded(&m, &back), "json");
        let _ = std::fs::remove_file(tmp);
    }
}

#[test]
fn json_malformed_names_the_line() {
    let m = read(&hex_path());
    let text = String::from_utf8(json::json_bytes(&m, "x").unwrap()).unwrap();
    let err = |t: &str| read_mesh_bytes(t.as_bytes(), MeshFormat::Json, &ReadOptions::default()).unwrap_err();
    let e = err(&text[..text.len() / 2]);
    assert_eq!(line_of(&e), 1, "{e}");
    let pretty =
        serde_json::to_string_pretty(&serde_json::from_str::<serde_json::Value>(&text).unwrap()).unwrap();
    let line = pretty[..pretty.find("113.6").unwrap()].matches('\n').count() + 1;
    let e = err(&pretty.replacen("113.6", "11x3.6", 1));
    assert_eq!(line_of(&e), line, "{e}");
    // A cell pointing at a missing node is caught by validation.
    let bad = text.replacen("\"nodes_buf\":[10,", "\"nodes_buf\":[99999,", 1);
    let e = err(&bad);
    assert!(e.to_string().contains("99999"), "{e}");
}

#[test]
fn gmsh_round_trips_sets_and_data() {
    for path in [hex_path(), mixed_path()] {
        let m = enriched(&path);
        let tmp = temp("msh");
        write_mesh(&tmp, &m).unwrap();
        let back = read(&tmp);
        assert_same_values(&m, &back, "gmsh");
        let _ = std::fs::remove_file(tmp);
    }
}

#[test]
fn gmsh_malformed_names_the_line() {
    let m = read(&hex_path());
    let text = String::from_utf8(gmsh::gmsh_bytes(&m, "x").unwrap()).unwrap();
    let err = |t: &str| read_mesh_bytes(t.as_bytes(), MeshFormat::Gmsh, &ReadOptions::default()).unwrap_err();
    let line_with = |needle: &str| text[..text.find(needle).unwrap()].matches('\n').count() + 1;
    // Truncated inside $Nodes.
    let cut = text.find("$EndNodes").unwrap() / 2;
    let e = err(&text[..cut]);
    assert!(line_of(&e) > 1, "{e}");
    // Garbage coordinate.
    let e = err(&text.replacen("113.6 ", "11x3.6 ", 1));
    assert_eq!(line_of(&e), line_with("113.6 "), "{e}");
    // Bad count: a block announcing more elements than present runs into the next block.
    let e = err(&text.replacen("$Elements\n1 740 1 740\n3 1 5 740", "$Elements\n1 740 1 740\n3 1 5 741", 1));
    assert!(matches!(e, MeshFormatError::Malformed { at: Location::Line(_), .. }), "{e}");
    // Bad node index.
    let el = text.find("$Elements").unwrap();
    let first = el + text[el..].find("\n1 11 ").unwrap();
    let mut bad = text.clone();
    bad.replace_range(first..first + 6, "\n1 9999 ");
    let e = err(&bad);
    assert_eq!(line_of(&e), line_with("\n1 11 ") + 1, "{e}");
    assert!(e.to_string().contains("9999"), "{e}");
}

fn muscles_path() -> PathBuf {
    data("tongue-fe-mesh/tongue_muscles.json")
}

#[test]
fn abaqus_round_trips_cells_and_sets() {
    for path in [hex_path(), mixed_path()] {
        let mut m = enriched(&path);
        if path == hex_path() {
            muscles::attach_muscles(&mut m, &muscles_path()).unwrap();
        } else {
            muscles::attach_muscles_via(&mut m, &muscles_path(), "parent_hex").unwrap();
        }
        let tmp = temp("inp");
        write_mesh(&tmp, &m).unwrap();
        let back = read(&tmp);
        let mut want = m.clone();
        want.cell_data.clear();
        want.point_data.clear();
        want.polylines = None;
        assert_same(&want, &back, "abaqus");
        let _ = std::fs::remove_file(tmp);
    }
}

#[test]
fn abaqus_malformed_names_the_line() {
    let m = read(&hex_path());
    let text = String::from_utf8(abaqus::abaqus_bytes(&m, "x").unwrap()).unwrap();
    let err =
        |t: &str| read_mesh_bytes(t.as_bytes(), MeshFormat::Abaqus, &ReadOptions::default()).unwrap_err();
    let line_with = |t: &str, needle: &str| t[..t.find(needle).unwrap()].matches('\n').count() + 1;
    let e = err(&text.replacen("113.6,", "11x3.6,", 1));
    assert_eq!(line_of(&e), line_with(&text, "113.6,"), "{e}");
    let e = err(&text.replacen("\n1, 11, 9,", "\n1, 99999, 9,", 1));
    assert_eq!(line_of(&e), line_with(&text, "\n1, 11, 9,") + 1, "{e}");
    // Truncated in the middle of an element line: too few nodes.
    let at = text.find("\n2, ").unwrap() + 8;
    let e = err(&text[..at]);
    assert!(matches!(e, MeshFormatError::Malformed { at: Location::Line(_), .. }), "{e}");
    let e = err(&format!("{text}*NSET, NSET=x, GENERATE\n1, 5000000000\n"));
    assert!(e.to_string().contains("GENERATE"), "{e}");
}

#[test]
fn febio_writes_nodes_parts_and_sets() {
    use quick_xml::events::Event;
    for (path, with_sets) in [(hex_path(), true), (mixed_path(), false)] {
        let mut m = read(&path);
        if with_sets {
            muscles::attach_muscles(&mut m, &muscles_path()).unwrap();
        }
        let tmp = temp("feb");
        write_mesh(&tmp, &m).unwrap();
        let text = std::fs::read_to_string(&tmp).unwrap();
        let _ = std::fs::remove_file(&tmp);
        assert!(text.contains("<febio_spec version=\"4.0\">"));
        // Parse it back: nodes, elements (id -> type, nodes), sets.
        let mut r = quick_xml::Reader::from_str(&text);
        let (mut nodes, mut elems, mut sets, mut nsets) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
        let (mut tag, mut etype, mut name) = (String::new(), String::new(), String::new());
        loop {
            match r.read_event().unwrap() {
                Event::Start(e) => {
                    tag = String::from_utf8(e.name().as_ref().to_vec()).unwrap();
                    for a in e.attributes() {
                        let a = a.unwrap();
                        let v = a.unescape_value().unwrap().into_owned();
                        match a.key.as_ref() {
                            b"type" if tag == "Elements" => etype = v,
                            b"name" => name = v,
                            _ => {}
                        }
                    }
                }
                Event::Text(t) => {
                    let v: Vec<f64> =
                        t.decode().unwrap().split(',').filter_map(|x| x.trim().parse().ok()).collect();
                    match tag.as_str() {
                        "node" => nodes.push([v[0], v[1], v[2]]),
                        "elem" => {
                            elems.push((etype.clone(), v.iter().map(|&x| x as u32 - 1).collect::<Vec<_>>()))
                        }
                        "ElementSet" => sets.push((name.clone(), v)),
                        "NodeSet" => nsets.push((name.clone(), v)),
                        _ => {}
                    }
                }
                Event::End(_) => tag.clear(),
                Event::Eof => break,
                _ => {}
            }
        }
        assert_eq!(nodes.len(), m.points.len());
        for (p, q) in nodes.iter().zip(&m.points) {
            for k in 0..3 {
                assert!((p[k] - q[k]).abs() <= 1e-9);
            }
        }
        // Same cells (as sorted lists, since FEBio ids follow the written part order).
        let mut got: Vec<(String, Vec<u32>)> = elems.clone();
        let mut want: Vec<(String, Vec<u32>)> =
            m.cells.iter().map(|c| (febio::febio_type(c.kind).to_string(), c.nodes().to_vec())).collect();
        got.sort();
        want.sort();
        assert_eq!(got, want);
        // Each element set's elements are that set's cells.
        assert_eq!(sets.len(), m.element_sets.len());
        for (n, ids) in &sets {
            let mut a: Vec<Vec<u32>> = ids.iter().map(|&i| elems[i as usize - 1].1.clone()).collect();
            let mut b: Vec<Vec<u32>> =
                m.element_sets[n].iter().map(|&c| m.cells[c as usize].nodes().to_vec()).collect();
            a.sort();
            b.sort();
            assert_eq!(a, b, "set {n}");
        }
        assert_eq!(nsets.len(), m.node_sets.len());
        if with_sets {
            assert_eq!(nsets.iter().find(|(n, _)| n == "jaw").unwrap().1.len(), 59);
        }
    }
}

#[test]
fn muscles_attach_21_sets_and_the_fibres() {
    let mut m = read(&hex_path());
    muscles::attach_muscles(&mut m, &muscles_path()).unwrap();
    assert_eq!(m.element_sets.len(), 21);
    let s = stats("tongue-fe-mesh/mesh_stats.json");
    for mu in s["muscles"].as_array().unwrap() {
        let name = mu["name"].as_str().unwrap();
        assert_eq!(m.element_sets[name].len() as u64, mu["n_cells"].as_u64().unwrap(), "{name}");
    }
    // The sets agree with the muscle_bitmask cell data of tongue_hex.vtk.
    let bits = &array(&m.cell_data, "muscle_bitmask").values;
    for (b, mu) in s["muscles"].as_array().unwrap().iter().enumerate() {
        let from_bits: Vec<u32> = (0..740).filter(|&c| (bits[c as usize] as u64 >> b) & 1 == 1).collect();
        assert_eq!(m.element_sets[mu["name"].as_str().unwrap()], from_bits);
    }
    assert_eq!(m.node_sets["jaw"].len(), 59);
    assert_eq!(m.node_sets["hyoid"].len(), 56);
    // The fibres equal tongue_fibres.vtk.
    let f = vtk::read_polylines(&data("tongue-fe-mesh/tongue_fibres.vtk")).unwrap();
    let p = m.polylines.as_ref().unwrap();
    assert_eq!(p.lines.len(), 308);
    assert_eq!(p.lines, f.lines);
    assert_eq!(p.line_data[0].values, f.line_data[0].values);
    for (a, b) in p.points.iter().zip(&f.points) {
        for k in 0..3 {
            assert!((a[k] - b[k]).abs() <= 1e-9, "{a:?} {b:?}");
        }
    }
    // Validation: a mesh with fewer cells than the file names is refused.
    let mut small = m.clone();
    small.cells.truncate(100);
    small.cell_data.clear();
    small.element_sets.clear();
    let e = muscles::attach_muscles(&mut small, &muscles_path()).unwrap_err();
    assert!(e.to_string().contains("does not exist"), "{e}");
}

#[test]
fn muscles_map_onto_the_mixed_mesh_through_parent_hex() {
    let mut m = read(&mixed_path());
    muscles::attach_muscles_via(&mut m, &muscles_path(), "parent_hex").unwrap();
    assert_eq!(m.element_sets.len(), 21);
    // Cells per muscle from tongue-fe-mesh-mixed/PROVENANCE.md (each side).
    for (prefix, n) in [
        ("GGP", 117),
        ("GGM", 31),
        ("GGA", 77),
        ("STY", 83),
        ("GH", 67),
        ("MH", 48),
        ("HG", 72),
        ("VERT", 514),
        ("TRANS", 683),
        ("IL", 49),
    ] {
        for side in ["_L", "_R"] {
            assert_eq!(m.element_sets[&format!("{prefix}{side}")].len(), n, "{prefix}{side}");
        }
    }
    assert_eq!(m.element_sets["SL"].len(), 650);
    assert_eq!(m.polylines.as_ref().unwrap().points.len(), 948);
}

#[test]
fn cli_convert_ansys_to_vtu_with_muscles() {
    let out = temp("vtu");
    let run = std::process::Command::new(env!("CARGO_BIN_EXE_atlasmorph"))
        .arg("convert")
        .arg(data("tongue-fe-mesh/original/tongue.node"))
        .arg(&out)
        .args(["--ansys-scale", "1000", "--muscles"])
        .arg(muscles_path())
        .output()
        .unwrap();
    assert!(run.status.success(), "{}", String::from_utf8_lossy(&run.stderr));
    let stdout = String::from_utf8_lossy(&run.stdout);
    assert!(stdout.contains("946 nodes, 740 cells (740 Hexahedron), 21 element sets"), "{stdout}");
    let m = read(&out);
    let _ = std::fs::remove_file(&out);
    let mut want = read(&hex_path());
    muscles::attach_muscles(&mut want, &muscles_path()).unwrap();
    assert_eq!(m.cells, want.cells);
    assert_eq!(m.element_sets, want.element_sets);
    assert_eq!(m.node_sets, want.node_sets);
    for (p, q) in m.points.iter().zip(&want.points) {
        for k in 0..3 {
            assert!((p[k] - q[k]).abs() <= 1e-9);
        }
    }
}

#[test]
fn cli_convert_errors_are_one_line() {
    let bad = temp("vtk");
    std::fs::write(&bad, format!("{HEAD}POINTS 2 double\n0 0 0\n1 x 0\n")).unwrap();
    for args in [
        vec![bad.clone(), temp("vtu")],
        vec![hex_path(), temp("xyz")],
        vec![data("tongue-fe-mesh/missing.vtk"), temp("vtu")],
    ] {
        let run = std::process::Command::new(env!("CARGO_BIN_EXE_atlasmorph"))
            .arg("convert")
            .args(&args)
            .output()
            .unwrap();
        assert_eq!(run.status.code(), Some(2));
        let err = String::from_utf8_lossy(&run.stderr);
        assert_eq!(err.trim_end().lines().count(), 1, "{err}");
        assert!(err.starts_with("atlasmorph: "), "{err}");
    }
    let run = std::process::Command::new(env!("CARGO_BIN_EXE_atlasmorph"))
        .arg("convert")
        .args([&bad, &temp("vtu")])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&run.stderr);
    assert!(err.contains("line 7") && err.contains("'x'"), "{err}");
    let _ = std::fs::remove_file(bad);
}

/// The first `n` cells of the hex mesh with only their nodes, plus sets and data, as a small fixture.
fn small_mesh(n: usize) -> Mesh {
    let m = enriched(&mixed_path());
    let keep: Vec<usize> = (0..m.cells.len()).step_by(m.cells.len() / n).collect();
    let mut map = vec![u32::MAX; m.points.len()];
    let mut points = Vec::new();
    let mut cells = Vec::new();
    for &c in &keep {
        let cell = m.cells[c];
        let nodes: Vec<u32> = cell
            .nodes()
            .iter()
            .map(|&v| {
                if map[v as usize] == u32::MAX {
                    map[v as usize] = points.len() as u32;
                    points.push(m.points[v as usize]);
                }
                map[v as usize]
            })
            .collect();
        cells.push(atlasmorph::mesh::Cell::new(cell.kind, &nodes).unwrap());
    }
    let mut s = Mesh { points, cells, ..Default::default() };
    s.cell_data.push(DataArray::scalars(
        "id",
        (0..keep.len()).map(|i| i as f64 * 3.0).collect(),
        ScalarType::Int32,
    ));
    s.point_data.push(DataArray::scalars(
        "w",
        (0..s.points.len()).map(|i| i as f64 / 7.0).collect(),
        ScalarType::Float64,
    ));
    s.element_sets.insert("odd".into(), (1..keep.len() as u32).step_by(2).collect());
    s.node_sets.insert("first".into(), vec![0, 1, 2]);
    s
}

/// Truncated and corrupted files of every format are errors, never panics (and never hang).
#[test]
fn corrupted_files_never_panic() {
    let m = small_mesh(24);
    assert!(m.count_by_kind().len() >= 3, "the fixture should mix kinds: {:?}", m.count_by_kind());
    let mut files: Vec<(MeshFormat, Vec<u8>)> = vec![
        (MeshFormat::Vtk, vtk::vtk_bytes(&m, VtkEncoding::Ascii, "x").unwrap()),
        (MeshFormat::Vtk, vtk::vtk_bytes(&m, VtkEncoding::Binary, "x").unwrap()),
        (MeshFormat::Json, json::json_bytes(&m, "x").unwrap()),
        (MeshFormat::Gmsh, gmsh::gmsh_bytes(&m, "x").unwrap()),
        (MeshFormat::Abaqus, abaqus::abaqus_bytes(&m, "x").unwrap()),
        (MeshFormat::Febio, febio::febio_bytes(&m, "x").unwrap()),
    ];
    for encoding in
        [VtuEncoding::Ascii, VtuEncoding::Binary, VtuEncoding::AppendedBase64, VtuEncoding::AppendedRaw]
    {
        for compress in [false, true] {
            let o = VtuWriteOptions { encoding, compress, header64: compress };
            files.push((MeshFormat::Vtu, vtu::vtu_bytes(&m, &o, "x").unwrap()));
        }
    }
    let (node, elem) = ansys::ansys_bytes(&m, 1.0, "x").unwrap();
    let opts = ReadOptions::default();
    let mut state = 0x2545_f491_4f6c_dd1du64;
    let mut rand = move || {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        state
    };
    let junk = b"0123456789-+.eE \n\t,x\"<>=_$*\xff\x00";
    let mut errors = 0;
    for (format, bytes) in &files {
        let mut back = read_mesh_bytes(bytes, *format, &opts).unwrap().cells;
        let mut want = m.cells.clone();
        if *format == MeshFormat::Febio {
            // FEBio files hold the cells part by part (here: kind by kind).
            let key = |c: &atlasmorph::mesh::Cell| c.nodes().to_vec();
            back.sort_by_key(key);
            want.sort_by_key(key);
        }
        assert_eq!(back, want, "{format:?} intact");
        for k in 0..150 {
            let mut b = bytes.clone();
            let at = (rand() as usize) % b.len();
            if k % 3 == 0 {
                b.truncate(at);
            } else {
                for _ in 0..1 + k % 4 {
                    let at = (rand() as usize) % b.len();
                    b[at] = junk[(rand() as usize) % junk.len()];
                }
            }
            errors += usize::from(read_mesh_bytes(&b, *format, &opts).is_err());
        }
        for k in 0..60 {
            let (mut n, mut e) = (node.clone(), elem.clone());
            let t = if k % 2 == 0 { &mut n } else { &mut e };
            let at = (rand() as usize) % t.len();
            t[at] = junk[(rand() as usize) % junk.len()];
            let _ = ansys::read_ansys_bytes(&n, &e, "n", "e", &opts);
        }
    }
    // Most corruptions must be detected (a flipped digit inside a coordinate is still a valid file).
    assert!(errors > files.len() * 50, "only {errors} corruptions detected");
}

/// A 10 mm box meshed by Gmsh 4.15.2 itself (`Mesh.MeshSizeMin/Max = 20`, physical volume "block",
/// physical surface "bottom face" at z = 0), saved as MSH 2.2 and 4.1.
const GMSH_BOX_22: &str = r#"$MeshFormat
2.2 0 8
$EndMeshFormat
$PhysicalNames
2
2 2 "bottom face"
3 1 "block"
$EndPhysicalNames
$Nodes
14
1 0 0 10
2 0 0 0
3 0 10 10
4 0 10 0
5 10 0 10
6 10 0 0
7 10 10 10
8 10 10 0
9 0 5 5
10 10 5 5
11 5 0 5
12 5 10 5
13 5 5 0
14 5 5 10
$EndNodes
$Elements
28
1 2 2 2 5 2 4 13
2 2 2 2 5 6 2 13
3 2 2 2 5 4 8 13
4 2 2 2 5 8 6 13
5 4 2 1 1 12 9 11 14
6 4 2 1 1 9 13 12 11
7 4 2 1 1 13 12 11 10
8 4 2 1 1 14 11 12 10
9 4 2 1 1 13 4 12 8
10 4 2 1 1 13 2 9 4
11 4 2 1 1 12 4 9 3
12 4 2 1 1 1 9 3 14
13 4 2 1 1 9 2 11 1
14 4 2 1 1 2 13 11 6
15 4 2 1 1 14 1 11 5
16 4 2 1 1 12 3 14 7
17 4 2 1 1 7 5 14 10
18 4 2 1 1 8 7 12 10
19 4 2 1 1 10 5 11 6
20 4 2 1 1 10 13 8 6
21 4 2 1 1 1 11 9 14
22 4 2 1 1 9 12 3 14
23 4 2 1 1 9 13 4 12
24 4 2 1 1 9 2 13 11
25 4 2 1 1 11 14 5 10
26 4 2 1 1 7 14 12 10
27 4 2 1 1 12 13 8 10
28 4 2 1 1 10 11 13 6
$EndElements
"#;
const GMSH_BOX_41: &str = r#"$MeshFormat
4.1 0 8
$EndMeshFormat
$PhysicalNames
2
2 2 "bottom face"
3 1 "block"
$EndPhysicalNames
$Entities
8 12 6 1
1 0 0 10 0 
2 0 0 0 0 
3 0 10 10 0 
4 0 10 0 0 
5 10 0 10 0 
6 10 0 0 0 
7 10 10 10 0 
8 10 10 0 0 
1 -1e-07 -1e-07 -1.000000002804313e-07 1e-07 1e-07 10.0000001 0 2 2 -1 
2 -1e-07 -1.000000002804313e-07 9.999999900000001 1e-07 10.0000001 10.0000001 0 2 1 -3 
3 -1e-07 9.999999900000001 -1.000000002804313e-07 1e-07 10.0000001 10.0000001 0 2 4 -3 
4 -1e-07 -1.000000002804313e-07 -1e-07 1e-07 10.0000001 1e-07 0 2 2 -4 
5 9.999999900000001 -1e-07 -1.000000002804313e-07 10.0000001 1e-07 10.0000001 0 2 6 -5 
6 9.999999900000001 -1.000000002804313e-07 9.999999900000001 10.0000001 10.0000001 10.0000001 0 2 5 -7 
7 9.999999900000001 9.999999900000001 -1.000000002804313e-07 10.0000001 10.0000001 10.0000001 0 2 8 -7 
8 9.999999900000001 -1.000000002804313e-07 -1e-07 10.0000001 10.0000001 1e-07 0 2 6 -8 
9 -1.000000002804313e-07 -1e-07 -1e-07 10.0000001 1e-07 1e-07 0 2 2 -6 
10 -1.000000002804313e-07 -1e-07 9.999999900000001 10.0000001 1e-07 10.0000001 0 2 1 -5 
11 -1.000000002804313e-07 9.999999900000001 -1e-07 10.0000001 10.0000001 1e-07 0 2 4 -8 
12 -1.000000002804313e-07 9.999999900000001 9.999999900000001 10.0000001 10.0000001 10.0000001 0 2 3 -7 
1 -1e-07 -1.000000002804313e-07 -1.000000002804313e-07 1e-07 10.0000001 10.0000001 0 4 -1 4 3 -2 
2 9.999999900000001 -1.000000002804313e-07 -1.000000002804313e-07 10.0000001 10.0000001 10.0000001 0 4 -5 8 7 -6 
3 -1.000000002804313e-07 -1e-07 -1.000000002804313e-07 10.0000001 1e-07 10.0000001 0 4 -9 1 10 -5 
4 -1.000000002804313e-07 9.999999900000001 -1.000000002804313e-07 10.0000001 10.0000001 10.0000001 0 4 -11 3 12 -7 
5 -1.000000002804313e-07 -1.000000002804313e-07 -1e-07 10.0000001 10.0000001 1e-07 1 2 4 -4 9 8 -11 
6 -1.000000002804313e-07 -1.000000002804313e-07 9.999999900000001 10.0000001 10.0000001 10.0000001 0 4 -2 10 6 -12 
1 -1.000000002804313e-07 -1.000000002804313e-07 -1.000000002804313e-07 10.0000001 10.0000001 10.0000001 1 1 6 -1 2 -3 4 -5 6 
$EndEntities
$Nodes
15 14 1 14
0 1 0 1
1
0 0 10
0 2 0 1
2
0 0 0
0 3 0 1
3
0 10 10
0 4 0 1
4
0 10 0
0 5 0 1
5
10 0 10
0 6 0 1
6
10 0 0
0 7 0 1
7
10 10 10
0 8 0 1
8
10 10 0
2 1 0 1
9
0 5 5
2 2 0 1
10
10 5 5
2 3 0 1
11
5 0 5
2 4 0 1
12
5 10 5
2 5 0 1
13
5 5 0
2 6 0 1
14
5 5 10
3 1 0 0
$EndNodes
$Elements
2 28 1 28
2 5 2 4
1 2 4 13 
2 6 2 13 
3 4 8 13 
4 8 6 13 
3 1 4 24
5 12 9 11 14 
6 9 13 12 11 
7 13 12 11 10 
8 14 11 12 10 
9 13 4 12 8 
10 13 2 9 4 
11 12 4 9 3 
12 1 9 3 14 
13 9 2 11 1 
14 2 13 11 6 
15 14 1 11 5 
16 12 3 14 7 
17 7 5 14 10 
18 8 7 12 10 
19 10 5 11 6 
20 10 13 8 6 
21 1 11 9 14 
22 9 12 3 14 
23 9 13 4 12 
24 9 2 13 11 
25 11 14 5 10 
26 7 14 12 10 
27 12 13 8 10 
28 10 11 13 6 
$EndElements
"#;

#[test]
fn gmsh_files_written_by_gmsh_read_the_same_in_both_versions() {
    let o = ReadOptions::default();
    let a = read_mesh_bytes(GMSH_BOX_22.as_bytes(), MeshFormat::Gmsh, &o).unwrap();
    let b = read_mesh_bytes(GMSH_BOX_41.as_bytes(), MeshFormat::Gmsh, &o).unwrap();
    assert_same(&a, &b, "gmsh 2.2 vs 4.1");
    // Gmsh's API reports 14 nodes, 24 tetrahedra, bottom-face nodes with tags 2 4 6 8 13.
    assert_eq!(a.points.len(), 14);
    assert_eq!(a.count_by_kind().get(&CellKind::Tetra), Some(&24));
    assert_eq!(a.element_sets["block"], (0..24).collect::<Vec<u32>>());
    assert_eq!(a.node_sets["bottom face"], vec![1, 3, 5, 7, 12]);
    assert!(a.node_sets["bottom face"].iter().all(|&n| a.points[n as usize][2] == 0.0));
    // Gmsh's tetra order is VTK's: every tetra has positive volume and they fill the 1000 mm³ box.
    let vol: Vec<f64> = a
        .cells
        .iter()
        .map(|c| {
            let p = a.cell_points(c);
            let d = |i: usize| [p[i][0] - p[0][0], p[i][1] - p[0][1], p[i][2] - p[0][2]];
            let (u, v, w) = (d(1), d(2), d(3));
            (u[0] * (v[1] * w[2] - v[2] * w[1]) - u[1] * (v[0] * w[2] - v[2] * w[0])
                + u[2] * (v[0] * w[1] - v[1] * w[0]))
                / 6.0
        })
        .collect();
    assert!(vol.iter().all(|&v| v > 0.0), "{vol:?}");
    assert!((vol.iter().sum::<f64>() - 1000.0).abs() < 1e-9);
}

// The Gmsh box above, converted to .vtk by atlasmorph, then read and written by VTK 9.7.2 itself
// (vtkUnstructuredGridWriter ASCII = legacy 5.1; vtkXMLUnstructuredGridWriter binary + zlib, and appended
// base64 with UInt32 headers), with a cell array `cell id` (int, 7·i) and a point array `height`
// (float, z/3) added in VTK.
const VTK_BOX_51: &str = r#"# vtk DataFile Version 5.1
vtk output
ASCII
DATASET UNSTRUCTURED_GRID
POINTS 14 double
0 0 10 0 0 0 0 10 10 
0 10 0 10 0 10 10 0 0 
10 10 10 10 10 0 0 5 5 
10 5 5 5 0 5 5 10 5 
5 5 0 5 5 10 
CELLS 25 96
OFFSETS vtktypeint64
0 4 8 12 16 20 24 28 32 
36 40 44 48 52 56 60 64 68 
72 76 80 84 88 92 96 
CONNECTIVITY vtktypeint64
11 8 10 13 8 12 11 10 12 
11 10 9 13 10 11 9 12 3 
11 7 12 1 8 3 11 3 8 
2 0 8 2 13 8 1 10 0 
1 12 10 5 13 0 10 4 11 
2 13 6 6 4 13 9 7 6 
11 9 9 4 10 5 9 12 7 
5 0 10 8 13 8 11 2 13 
8 12 3 11 8 1 12 10 10 
13 4 9 6 13 11 9 11 12 
7 9 9 10 12 5 
CELL_TYPES 24
10
10
10
10
10
10
10
10
10
10
10
10
10
10
10
10
10
10
10
10
10
10
10
10

CELL_DATA 24
COLOR_SCALARS elset:block 1
0.00392157 0.00392157 0.00392157 
0.00392157 0.00392157 
0.00392157 0.00392157 
0.00392157 0.00392157 
0.00392157 0.00392157 
0.00392157 0.00392157 
0.00392157 0.00392157 
0.00392157 0.00392157 
0.00392157 0.00392157 
0.00392157 0.00392157 
0.00392157 0.00392157 
0.00392157 
FIELD FieldData 1
cell%20id 1 24 int
0 7 14 21 28 35 42 49 56 
63 70 77 84 91 98 105 112 119 
126 133 140 147 154 161 
POINT_DATA 14
COLOR_SCALARS nset:bottom%20face 1
0 0.00392157 0 
0.00392157 0 
0.00392157 0 
0.00392157 0 
0 0 
0 0.00392157 
0 
FIELD FieldData 1
height 1 14 float
3.33333 0 3.33333 0 3.33333 0 3.33333 0 1.66667 
1.66667 1.66667 1.66667 0 3.33333 
"#;
const VTK_BOX_VTU_ZLIB: &str = r#"<?xml version="1.0"?>
<VTKFile type="UnstructuredGrid" version="0.1" byte_order="LittleEndian" header_type="UInt32" compressor="vtkZLibDataCompressor">
  <UnstructuredGrid>
    <Piece NumberOfPoints="14" NumberOfCells="24">
      <PointData Scalars="nset:bottom face">
        <DataArray type="UInt8" Name="nset:bottom face" format="binary" RangeMin="0" RangeMax="1">
          AQAAAACAAAAOAAAAEAAAAA==eF5jYGSAQCBgZAAAADgABg==
        </DataArray>
        <DataArray type="Float32" Name="height" format="binary" RangeMin="0" RangeMax="3.3333332538604736">
          AQAAAACAAAA4AAAAFwAAAA==eF4LDQ11YACCUJz0VXtkDJMDAEpYDTQ=
        </DataArray>
      </PointData>
      <CellData Scalars="elset:block">
        <DataArray type="UInt8" Name="elset:block" format="binary" RangeMin="1" RangeMax="1">
          AQAAAACAAAAYAAAACwAAAA==eF5jZMQOAAFEABk=
        </DataArray>
        <DataArray type="Int32" Name="cell id" format="binary" RangeMin="0" RangeMax="161">
          AQAAAACAAABgAAAAQAAAAA==eF4Nw5ESgEAUAMBnZ9lZlmXZWZZlWZZlWZadZVnWn7Y7sxERycZsa2fvYHF0cnZxdXP38PSyevv4+vkD+/AHjQ==
        </DataArray>
      </CellData>
      <Points>
        <DataArray type="Float64" Name="Points" NumberOfComponents="3" format="binary" RangeMin="0" RangeMax="17.320508075688775">
          AQAAAACAAABQAQAALQAAAA==eF5jYMAGVBywCmMAmDp09cTycdmDLo+LRgciDqg0TB26OIyGAerpAwBQUwnN
          <InformationKey name="L2_NORM_RANGE" location="vtkDataArray" length="2">
            <Value index="0">
              0
            </Value>
            <Value index="1">
              17.320508076
            </Value>
          </InformationKey>
        </DataArray>
      </Points>
      <Cells>
        <DataArray type="Int64" Name="connectivity" format="binary" RangeMin="0" RangeMax="13">
          AQAAAACAAAAAAwAAhgAAAA==eF510ksSg1AIRFHzNcZk/9vNQM4gt0omXY8GpFv25YjX4Hvwm/xncE/dWX4bNEdeHV7/Lfwa/jJon9Z746/LfzRffebbU8jbA/8YNEfg74P263efQfV4/vBBXf2D+rtffTYPL/Txo/6c6eh99L/U3/rYe6PD3nTjq9+7+upP75X+H6UEAxE=
        </DataArray>
        <DataArray type="Int64" Name="offsets" format="binary" RangeMin="4" RangeMax="96">
          AQAAAACAAADAAAAARAAAAA==eF4txRECgDAAAMBgEAyCIAiCIAiCIBgEQTAYBEHQ/18RdCcXql/t6MatO/cePHry7MWrNyfvPnw6u/jy7cevP0XPBLE=
        </DataArray>
        <DataArray type="UInt8" Name="types" format="binary" RangeMin="10" RangeMax="10">
          AQAAAACAAAAYAAAACwAAAA==eF7j4sIOAAvQAPE=
        </DataArray>
      </Cells>
    </Piece>
  </UnstructuredGrid>
</VTKFile>
"#;
const VTK_BOX_VTU_APPENDED_B64: &str = r#"<?xml version="1.0"?>
<VTKFile type="UnstructuredGrid" version="0.1" byte_order="LittleEndian" header_type="UInt32">
  <UnstructuredGrid>
    <Piece NumberOfPoints="14"                   NumberOfCells="24"                  >
      <PointData Scalars="nset:bottom face">
        <DataArray type="UInt8" Name="nset:bottom face" format="appended" RangeMin="0"                    RangeMax="1"                    offset="0"                   >
        </DataArray>
        <DataArray type="Float32" Name="height" format="appended" RangeMin="0"                    RangeMax="3.3333332539"         offset="24"                  >
        </DataArray>
      </PointData>
      <CellData Scalars="elset:block">
        <DataArray type="UInt8" Name="elset:block" format="appended" RangeMin="1"                    RangeMax="1"                    offset="104"                 >
        </DataArray>
        <DataArray type="Int32" Name="cell id" format="appended" RangeMin="0"                    RangeMax="161"                  offset="144"                 >
        </DataArray>
      </CellData>
      <Points>
        <DataArray type="Float64" Name="Points" NumberOfComponents="3" format="appended" RangeMin="0"                    RangeMax="17.320508076"         offset="280"                 >
          <InformationKey name="L2_NORM_RANGE" location="vtkDataArray" length="2">
            <Value index="0">
              0
            </Value>
            <Value index="1">
              17.320508076
            </Value>
          </InformationKey>
        </DataArray>
      </Points>
      <Cells>
        <DataArray type="Int64" Name="connectivity" format="appended" RangeMin=""                     RangeMax=""                     offset="736"                 />
        <DataArray type="Int64" Name="offsets" format="appended" RangeMin=""                     RangeMax=""                     offset="1768"                />
        <DataArray type="UInt8" Name="types" format="appended" RangeMin=""                     RangeMax=""                     offset="2032"                >
        </DataArray>
      </Cells>
    </Piece>
  </UnstructuredGrid>
  <AppendedData encoding="base64">
   _DgAAAAABAAEAAQABAAAAAAEAOAAAAFVVVUAAAAAAVVVVQAAAAABVVVVAAAAAAFVVVUAAAAAAVVXVP1VV1T9VVdU/VVXVPwAAAABVVVVAGAAAAAEBAQEBAQEBAQEBAQEBAQEBAQEBAQEBAQ==YAAAAAAAAAAHAAAADgAAABUAAAAcAAAAIwAAACoAAAAxAAAAOAAAAD8AAABGAAAATQAAAFQAAABbAAAAYgAAAGkAAABwAAAAdwAAAH4AAACFAAAAjAAAAJMAAACaAAAAoQAAAA==UAEAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAkQAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAJEAAAAAAAAAkQAAAAAAAAAAAAAAAAAAAJEAAAAAAAAAAAAAAAAAAACRAAAAAAAAAAAAAAAAAAAAkQAAAAAAAACRAAAAAAAAAAAAAAAAAAAAAAAAAAAAAACRAAAAAAAAAJEAAAAAAAAAkQAAAAAAAACRAAAAAAAAAJEAAAAAAAAAAAAAAAAAAAAAAAAAAAAAAFEAAAAAAAAAUQAAAAAAAACRAAAAAAAAAFEAAAAAAAAAUQAAAAAAAABRAAAAAAAAAAAAAAAAAAAAUQAAAAAAAABRAAAAAAAAAJEAAAAAAAAAUQAAAAAAAABRAAAAAAAAAFEAAAAAAAAAAAAAAAAAAABRAAAAAAAAAFEAAAAAAAAAkQA==AAMAAAsAAAAAAAAACAAAAAAAAAAKAAAAAAAAAA0AAAAAAAAACAAAAAAAAAAMAAAAAAAAAAsAAAAAAAAACgAAAAAAAAAMAAAAAAAAAAsAAAAAAAAACgAAAAAAAAAJAAAAAAAAAA0AAAAAAAAACgAAAAAAAAALAAAAAAAAAAkAAAAAAAAADAAAAAAAAAADAAAAAAAAAAsAAAAAAAAABwAAAAAAAAAMAAAAAAAAAAEAAAAAAAAACAAAAAAAAAADAAAAAAAAAAsAAAAAAAAAAwAAAAAAAAAIAAAAAAAAAAIAAAAAAAAAAAAAAAAAAAAIAAAAAAAAAAIAAAAAAAAADQAAAAAAAAAIAAAAAAAAAAEAAAAAAAAACgAAAAAAAAAAAAAAAAAAAAEAAAAAAAAADAAAAAAAAAAKAAAAAAAAAAUAAAAAAAAADQAAAAAAAAAAAAAAAAAAAAoAAAAAAAAABAAAAAAAAAALAAAAAAAAAAIAAAAAAAAADQAAAAAAAAAGAAAAAAAAAAYAAAAAAAAABAAAAAAAAAANAAAAAAAAAAkAAAAAAAAABwAAAAAAAAAGAAAAAAAAAAsAAAAAAAAACQAAAAAAAAAJAAAAAAAAAAQAAAAAAAAACgAAAAAAAAAFAAAAAAAAAAkAAAAAAAAADAAAAAAAAAAHAAAAAAAAAAUAAAAAAAAAAAAAAAAAAAAKAAAAAAAAAAgAAAAAAAAADQAAAAAAAAAIAAAAAAAAAAsAAAAAAAAAAgAAAAAAAAANAAAAAAAAAAgAAAAAAAAADAAAAAAAAAADAAAAAAAAAAsAAAAAAAAACAAAAAAAAAABAAAAAAAAAAwAAAAAAAAACgAAAAAAAAAKAAAAAAAAAA0AAAAAAAAABAAAAAAAAAAJAAAAAAAAAAYAAAAAAAAADQAAAAAAAAALAAAAAAAAAAkAAAAAAAAACwAAAAAAAAAMAAAAAAAAAAcAAAAAAAAACQAAAAAAAAAJAAAAAAAAAAoAAAAAAAAADAAAAAAAAAAFAAAAAAAAAA==wAAAAAQAAAAAAAAACAAAAAAAAAAMAAAAAAAAABAAAAAAAAAAFAAAAAAAAAAYAAAAAAAAABwAAAAAAAAAIAAAAAAAAAAkAAAAAAAAACgAAAAAAAAALAAAAAAAAAAwAAAAAAAAADQAAAAAAAAAOAAAAAAAAAA8AAAAAAAAAEAAAAAAAAAARAAAAAAAAABIAAAAAAAAAEwAAAAAAAAAUAAAAAAAAABUAAAAAAAAAFgAAAAAAAAAXAAAAAAAAABgAAAAAAAAAA==GAAAAAoKCgoKCgoKCgoKCgoKCgoKCgoKCgoKCg==
  </AppendedData>
</VTKFile>
"#;

#[test]
fn files_written_by_vtk_read_like_the_gmsh_box() {
    let o = ReadOptions::default();
    let want = read_mesh_bytes(GMSH_BOX_41.as_bytes(), MeshFormat::Gmsh, &o).unwrap();
    for (text, format) in [
        (VTK_BOX_51, MeshFormat::Vtk),
        (VTK_BOX_VTU_ZLIB, MeshFormat::Vtu),
        (VTK_BOX_VTU_APPENDED_B64, MeshFormat::Vtu),
    ] {
        let m = read_mesh_bytes(text.as_bytes(), format, &o).unwrap_or_else(|e| panic!("{format:?}: {e}"));
        assert_eq!(m.points, want.points, "{format:?}");
        assert_eq!(m.cells, want.cells, "{format:?}");
        // The elset:/nset: arrays written by atlasmorph survived VTK and come back as sets.
        assert_eq!(m.element_sets, want.element_sets, "{format:?}");
        assert_eq!(m.node_sets, want.node_sets, "{format:?}");
        let id = array(&m.cell_data, "cell id");
        assert_eq!(id.stored, ScalarType::Int32);
        assert_eq!(id.values, (0..24).map(|i| f64::from(i * 7)).collect::<Vec<_>>());
        let h = array(&m.point_data, "height");
        assert_eq!(h.stored, ScalarType::Float32);
        for (v, p) in h.values.iter().zip(&m.points) {
            // VTK's legacy ASCII writer prints floats with 6 significant digits; binary is exact.
            let tol = if format == MeshFormat::Vtk { 1e-5 } else { 0.0 };
            assert!((*v - f64::from((p[2] / 3.0) as f32)).abs() <= tol, "{format:?}: {v}");
        }
    }
}

/// Quality arrays are NaN where a metric does not apply (`tetra_q` of a hexahedron): every format
/// that carries cell data keeps the defined values and the undefined places.
#[test]
fn undefined_cell_values_survive_every_format() {
    let mut m = read(&mixed_path());
    atlasmorph::mesh::quality::attach_cell_data(&mut m).unwrap();
    let tq = m.cell_data.iter().find(|a| a.name == "tetra_q").unwrap().values.clone();
    let defined = tq.iter().filter(|v| v.is_finite()).count();
    assert!(defined > 0 && defined < tq.len(), "the mixed mesh has tetrahedra and other kinds");
    for ext in ["vtk", "vtu", "msh", "json"] {
        let p = temp(ext);
        write_mesh(&p, &m).unwrap_or_else(|e| panic!("{ext}: {e}"));
        let back = read(&p);
        let got = &back
            .cell_data
            .iter()
            .find(|a| a.name == "tetra_q")
            .unwrap_or_else(|| panic!("{ext} lost tetra_q"))
            .values;
        assert_eq!(got.len(), tq.len(), "{ext}");
        for (i, (a, b)) in got.iter().zip(&tq).enumerate() {
            assert!(
                a.is_nan() == b.is_nan() && (a.is_nan() || (a - b).abs() <= 1e-9 * b.abs().max(1.0)),
                "{ext} cell {i}: {a} vs {b}"
            );
        }
    }
}

/// Declared counts over `ReadOptions::max_nodes` / `max_cells` are refused before anything is read
/// for them: these files declare more than they hold, and the error is the limit, not the truncation.
#[test]
fn declared_counts_over_the_limits_are_refused_before_reading() {
    use atlasmorph::io::mesh_formats::{read_mesh_bytes, MeshFormat, MeshFormatError, ReadOptions};
    let opts = ReadOptions { max_nodes: 10, max_cells: 5, ..ReadOptions::default() };
    let vtk_points =
        b"# vtk DataFile Version 3.0\nx\nASCII\nDATASET UNSTRUCTURED_GRID\nPOINTS 11 float\n0 0 0\n";
    let vtk_cells =
        b"# vtk DataFile Version 3.0\nx\nASCII\nDATASET UNSTRUCTURED_GRID\nPOINTS 1 float\n0 0 0\n\
                      CELLS 6 12\n4 0 0 0 0\n";
    let vtu = br#"<VTKFile type="UnstructuredGrid"><UnstructuredGrid><Piece NumberOfPoints="4" NumberOfCells="6"><Points><DataArray NumberOfComponents="3" format="ascii">0 0 0</DataArray></Points></Piece></UnstructuredGrid></VTKFile>"#;
    let gmsh2 = b"$MeshFormat\n2.2 0 8\n$EndMeshFormat\n$Nodes\n11\n1 0 0 0\n$EndNodes\n";
    let gmsh4 = b"$MeshFormat\n4.1 0 8\n$EndMeshFormat\n$Nodes\n1 11 1 11\n3 1 0 11\n1\n";
    let mut abaqus = String::from("*NODE\n");
    for i in 1..=11 {
        abaqus.push_str(&format!("{i}, 0, 0, 0\n"));
    }
    // (case, file, format, what, declared count, limit)
    type Case<'a> = (&'a str, &'a [u8], MeshFormat, &'a str, u64, u64);
    let cases: [Case; 6] = [
        ("vtk points", vtk_points, MeshFormat::Vtk, "nodes", 11, 10),
        ("vtk cells", vtk_cells, MeshFormat::Vtk, "cells", 6, 5),
        ("vtu", vtu, MeshFormat::Vtu, "cells", 6, 5),
        ("gmsh 2", gmsh2, MeshFormat::Gmsh, "nodes", 11, 10),
        ("gmsh 4", gmsh4, MeshFormat::Gmsh, "nodes", 11, 10),
        ("abaqus", abaqus.as_bytes(), MeshFormat::Abaqus, "nodes", 11, 10),
    ];
    for (what, bytes, format, kind, count, limit) in cases {
        match read_mesh_bytes(bytes, format, &opts) {
            Err(MeshFormatError::TooLarge { what: w, count: c, limit: l, .. }) => {
                assert_eq!((w, c, l), (kind, count, limit), "{what}")
            }
            other => panic!("{what}: {other:?}"),
        }
        // Without limits the same files fail on what they really hold (or parse).
        assert!(
            !matches!(
                read_mesh_bytes(bytes, format, &ReadOptions::default()),
                Err(MeshFormatError::TooLarge { .. })
            ),
            "{what}"
        );
    }
}

// ---------------------------------------------------------------------------------------------
// Hexahedra, wedges and pyramids from other tools, and our files read by them
// ---------------------------------------------------------------------------------------------

fn fixtures(rel: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures").join(rel)
}

fn kind_of(name: &str) -> CellKind {
    match name {
        "hexahedron" => CellKind::Hexahedron,
        "wedge" => CellKind::Wedge,
        "pyramid" => CellKind::Pyramid,
        "tetra" => CellKind::Tetra,
        k => panic!("cell kind {k}"),
    }
}

/// Cells from `[{"kind": …, "nodes": […]}]`.
fn cells_of(v: &serde_json::Value) -> Vec<atlasmorph::mesh::Cell> {
    v.as_array()
        .unwrap()
        .iter()
        .map(|c| {
            let nodes: Vec<u32> =
                c["nodes"].as_array().unwrap().iter().map(|n| n.as_u64().unwrap() as u32).collect();
            atlasmorph::mesh::Cell::new(kind_of(c["kind"].as_str().unwrap()), &nodes).unwrap()
        })
        .collect()
}

fn points_of(v: &serde_json::Value) -> Vec<[f64; 3]> {
    v.as_array().unwrap().iter().map(|p| [0, 1, 2].map(|a| p[a].as_f64().unwrap())).collect()
}

/// Signed volume (mm³) of a cell by the divergence theorem over its faces split into triangles from
/// each face's first node (exact for planar faces; the fixtures' faces are nearly planar).
fn signed_volume(m: &Mesh, c: &atlasmorph::mesh::Cell) -> f64 {
    let faces: &[&[usize]] = match c.kind {
        CellKind::Tetra => &[&[0, 2, 1], &[0, 1, 3], &[1, 2, 3], &[0, 3, 2]],
        CellKind::Pyramid => &[&[0, 3, 2, 1], &[0, 1, 4], &[1, 2, 4], &[2, 3, 4], &[3, 0, 4]],
        CellKind::Wedge => &[&[0, 2, 1], &[3, 4, 5], &[0, 1, 4, 3], &[1, 2, 5, 4], &[2, 0, 3, 5]],
        CellKind::Hexahedron => {
            &[&[0, 3, 2, 1], &[4, 5, 6, 7], &[0, 1, 5, 4], &[1, 2, 6, 5], &[2, 3, 7, 6], &[3, 0, 4, 7]]
        }
    };
    let p = m.cell_points(c);
    let mut v = 0.0;
    for f in faces {
        for k in 1..f.len() - 1 {
            let (a, b, d) = (p[f[0]], p[f[k]], p[f[k + 1]]);
            v += a[0] * (b[1] * d[2] - b[2] * d[1]) - a[1] * (b[0] * d[2] - b[2] * d[0])
                + a[2] * (b[0] * d[1] - b[1] * d[0]);
        }
    }
    v / 6.0
}

/// One hexahedron, wedge, pyramid and tetrahedron written by VTK, meshio and Gmsh themselves
/// (`tests/fixtures/make_element_fixtures.py`): ours reads every file node by node and cell by cell
/// as the format's own tool reads it, and the reference cells have VTK's positive volumes.
#[test]
fn element_files_written_by_vtk_meshio_and_gmsh() {
    let e: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(fixtures("elements/expected.json")).unwrap()).unwrap();
    let points = points_of(&e["points"]);
    let reference = cells_of(&e["cells"]);
    let kinds: Vec<CellKind> = reference.iter().map(|c| c.kind).collect();
    assert_eq!(kinds, [CellKind::Hexahedron, CellKind::Wedge, CellKind::Pyramid, CellKind::Tetra]);
    let files = e["files"].as_object().unwrap();
    assert_eq!(files.len(), 11);
    for (name, f) in files {
        let m = read(&fixtures(&format!("elements/{name}")));
        assert_eq!(m.points.len(), points.len(), "{name}");
        for (p, q) in m.points.iter().zip(&points) {
            for a in 0..3 {
                // VTK's legacy ASCII writer prints 6 significant digits.
                assert!((p[a] - q[a]).abs() <= 1e-4, "{name}: {p:?} vs {q:?}");
            }
        }
        assert_eq!(m.cells, cells_of(&f["cells"]), "{name} (read by {})", f["read_by"]);
        // VTK's and Gmsh's own files hold the reference cells (Gmsh's MSH 2.2 numbers them by kind;
        // meshio's Abaqus file has no pyramid); meshio's VTK files hold its reversed wedge.
        let expected_same = !name.starts_with("meshio") || name.ends_with(".msh") || name.ends_with(".inp");
        assert_eq!(f["same_as_reference"].as_bool(), Some(expected_same), "{name}");
        for c in &m.cells {
            assert_eq!(reference.contains(c), expected_same || c.kind != CellKind::Wedge, "{name}: {c:?}");
        }
    }
    // VTK's volumes of the reference cells, and ours (by faces) agree in sign and size.
    let m = Mesh { points, cells: reference, ..Mesh::default() };
    for (c, v) in m.cells.iter().zip(e["vtk_volumes"].as_array().unwrap()) {
        let (ours, vtk) = (signed_volume(&m, c), v.as_f64().unwrap());
        assert!(vtk > 0.0 && (ours - vtk).abs() <= 0.02 * vtk, "{:?}: {ours} vs VTK {vtk}", c.kind);
    }
}

/// The Python with VTK, Gmsh and meshio: `ATLASMORPH_PYTHON`, else `target/py/bin/python`, the venv
/// `.ci/run` makes from `tests/fixtures/requirements.txt` (and exports as `ATLASMORPH_PYTHON`).
/// Without it the test fails under CI (`CI` set, not `false` or `0`) and is skipped, saying so,
/// elsewhere; an interpreter without the tools fails everywhere (the script's import error).
fn tool_python() -> Option<PathBuf> {
    let p = std::env::var_os("ATLASMORPH_PYTHON")
        .map(PathBuf::from)
        .unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join("target/py/bin/python"));
    if p.exists() {
        return Some(p);
    }
    let ci = std::env::var("CI").is_ok_and(|v| !v.is_empty() && v != "false" && v != "0");
    assert!(!ci, "{} is missing (CI): .ci/run makes it from tests/fixtures/requirements.txt", p.display());
    eprintln!("skipped: no {} (run .ci/run, or set ATLASMORPH_PYTHON)", p.display());
    None
}

/// Our writers' VTK, VTU, Gmsh and Abaqus files of the reference cells and of the mixed tongue mesh,
/// read back by VTK, Gmsh and meshio: the same points and the same cells, node by node.
#[test]
fn our_files_read_back_by_vtk_gmsh_and_meshio() {
    let Some(python) = tool_python() else { return };
    let e: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(fixtures("elements/expected.json")).unwrap()).unwrap();
    let small = Mesh { points: points_of(&e["points"]), cells: cells_of(&e["cells"]), ..Mesh::default() };
    let mixed = read(&mixed_path());
    assert!(mixed.count_by_kind().len() >= 3, "{:?}", mixed.count_by_kind());
    // meshio (the only Abaqus reader at hand) has no C3D5 pyramid: the .inp files go without them.
    let no_pyramids = |m: &Mesh| Mesh {
        points: m.points.clone(),
        cells: m.cells.iter().filter(|c| c.kind != CellKind::Pyramid).copied().collect(),
        ..Mesh::default()
    };
    let (small_inp, mixed_inp) = (no_pyramids(&small), no_pyramids(&mixed));
    let mut files = Vec::new();
    for (what, m, inp) in [("small", &small, &small_inp), ("mixed", &mixed, &mixed_inp)] {
        for ext in ["vtk", "vtu", "msh"] {
            let p = temp(&format!("{what}.{ext}"));
            write_mesh(&p, m).unwrap();
            files.push((p, m));
        }
        let p = temp(&format!("{what}.inp"));
        write_mesh(&p, inp).unwrap();
        files.push((p, inp));
        let p = temp(&format!("{what}-binary.vtk"));
        vtk::write_vtk_with(&p, m, VtkEncoding::Binary).unwrap();
        files.push((p, m));
    }
    let out = std::process::Command::new(&python)
        .arg(fixtures("read_mesh_with_tools.py"))
        .args(files.iter().map(|(p, _)| p))
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let got: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    for (p, m) in &files {
        let g = &got[p.to_str().unwrap()];
        let by = g["read_by"].as_str().unwrap();
        let pts = points_of(&g["points"]);
        assert_eq!(pts.len(), m.points.len(), "{} ({by})", p.display());
        let worst = pts
            .iter()
            .zip(&m.points)
            .flat_map(|(a, b)| (0..3).map(move |k| (a[k] - b[k]).abs() / b[k].abs().max(1.0)))
            .fold(0.0, f64::max);
        assert!(worst <= 1e-6, "{} ({by}): points off by {worst}", p.display());
        assert_eq!(cells_of(&g["cells"]), m.cells, "{} ({by})", p.display());
        if let Some(mc) = g.get("meshio_cells") {
            // meshio groups cells by kind; compare as sets.
            let mut a = cells_of(mc);
            let mut b = m.cells.clone();
            let key = |c: &atlasmorph::mesh::Cell| (c.kind, c.nodes().to_vec());
            a.sort_by_key(key);
            b.sort_by_key(key);
            assert_eq!(a, b, "{} (meshio)", p.display());
        }
        let _ = std::fs::remove_file(p);
    }
}
