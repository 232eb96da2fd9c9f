//! ANSYS node and element lists (`.node` + `.elem`), as written by `NWRITE` / `EWRITE` and read by
//! ArtiSynth (the layout of `../shared/data/tongue-fe-mesh/original/`).
//!
//! * `.node`: one node a line, `id x y z` separated by blanks (optionally followed by the three rotation
//!   angles `THXY THYZ THZX`, which are ignored). Numbers written together Fortran style
//!   (`0.1E+00-0.2E-01`) are split at the sign. Coordinates are multiplied by
//!   [`ReadOptions::ansys_scale`] to give mm (`1000` for a file in metres; the default `1` takes them
//!   as mm — the unit is never guessed). Node index = position in the file (not the id).
//! * `.elem`: one element a line, 14 integer columns `I J K L M N O P MAT TYPE REAL SECNUM ESYS ID`
//!   (blank-separated, or fixed columns of width 6/7/8/10 when numbers run together). Node order
//!   `I..P` is VTK's hexahedron order. ANSYS degenerate bricks become the matching kind:
//!   `I J K K M N O O` → wedge `I J K M N O`; `I J K L M M M M` → pyramid `I J K L M`;
//!   `I J K K M M M M` → tetra `I J K M`; lists ending in zeros (`I J K L 0 0 0 0`) give the first
//!   4/5/6 nodes as tetra/pyramid/wedge. Other repetitions are an error naming the line.
//!
//! Read meshes carry point data `ansys_node_id` and cell data `ansys_elem_id`, `ansys_mat`,
//! `ansys_type`, `ansys_real`, `ansys_secnum`, `ansys_esys` (Int32). The writer uses these arrays
//! when present (and valid) and 1..n / `1 1 1 1 0` otherwise; other data and all sets cannot be
//! stored in these files and are dropped. Written coordinates are mm divided by the scale given to
//! [`write_ansys_scaled`] ([`write_ansys`]: mm), in shortest round-trip decimal text.

use std::collections::HashMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use super::text::{clip, fmt_f64, parse_real};
use super::{check_writable, read_file, write_file, Location, MeshFormatError, ReadOptions};
use crate::mesh::{Cell, CellKind, DataArray, Mesh, ScalarType};

/// Names of the element attribute columns 9–13, as cell-data arrays.
const ATTRS: [&str; 5] = ["ansys_mat", "ansys_type", "ansys_real", "ansys_secnum", "ansys_esys"];
/// Their values when the mesh has no such arrays.
const DEFAULT_ATTRS: [i64; 5] = [1, 1, 1, 1, 0];

/// The `.node` and `.elem` paths of an ANSYS mesh given either of them (or a base name).
pub fn ansys_paths(path: &Path) -> (PathBuf, PathBuf) {
    (path.with_extension("node"), path.with_extension("elem"))
}

/// Read `X.node` + `X.elem` (either path may be given).
pub fn read_ansys(path: &Path, opts: &ReadOptions) -> Result<Mesh, MeshFormatError> {
    let (node, elem) = ansys_paths(path);
    let nb = read_file(&node)?;
    let eb = read_file(&elem)?;
    read_ansys_bytes(&nb, &eb, &node.display().to_string(), &elem.display().to_string(), opts)
}

/// Read an ANSYS node list and element list from memory; the names label errors.
pub fn read_ansys_bytes(
    node: &[u8],
    elem: &[u8],
    node_name: &str,
    elem_name: &str,
    opts: &ReadOptions,
) -> Result<Mesh, MeshFormatError> {
    if !(opts.ansys_scale.is_finite() && opts.ansys_scale > 0.0) {
        return Err(MeshFormatError::Format {
            file: node_name.to_string(),
            msg: format!("ANSYS scale {} must be a positive number (1000 for metres)", opts.ansys_scale),
        });
    }
    let (points, ids) = read_nodes(node, node_name, opts.ansys_scale)?;
    let index: HashMap<i64, u32> = ids.iter().enumerate().map(|(i, &id)| (id, i as u32)).collect();
    let mut mesh = read_elements(elem, elem_name, &index)?;
    mesh.points = points;
    mesh.point_data.push(int_array("ansys_node_id", &ids));
    mesh.validate().map_err(|e| MeshFormatError::malformed(elem_name, Location::Whole, e.to_string()))?;
    Ok(mesh)
}

fn int_array(name: &str, v: &[i64]) -> DataArray {
    let fits = v.iter().all(|&x| i32::try_from(x).is_ok());
    let stored = if fits { ScalarType::Int32 } else { ScalarType::Int64 };
    DataArray::scalars(name, v.iter().map(|&x| x as f64).collect(), stored)
}

/// Split Fortran-style run-together numbers (`0.1E+00-0.2E-01`) at signs that follow a digit or point.
fn split_fortran(t: &str) -> Vec<&str> {
    let b = t.as_bytes();
    let mut out = Vec::new();
    let mut start = 0;
    for i in 1..b.len() {
        if (b[i] == b'-' || b[i] == b'+') && (b[i - 1].is_ascii_digit() || b[i - 1] == b'.') {
            out.push(&t[start..i]);
            start = i;
        }
    }
    out.push(&t[start..]);
    out
}

fn lines(bytes: &[u8]) -> impl Iterator<Item = (usize, String)> + '_ {
    bytes.split(|&b| b == b'\n').enumerate().map(|(i, l)| (i + 1, String::from_utf8_lossy(l).into_owned()))
}

fn read_nodes(bytes: &[u8], file: &str, scale: f64) -> Result<(Vec<[f64; 3]>, Vec<i64>), MeshFormatError> {
    let mut points = Vec::new();
    let mut ids = Vec::new();
    let mut seen: HashMap<i64, usize> = HashMap::new();
    for (ln, line) in lines(bytes) {
        let err = |m: String| MeshFormatError::malformed(file, Location::Line(ln), m);
        let toks: Vec<&str> = line.split_whitespace().flat_map(split_fortran).collect();
        if toks.is_empty() {
            continue;
        }
        if toks.len() != 4 && toks.len() != 7 {
            return Err(err(format!(
                "{} columns; a node line is 'id x y z' (or with 3 rotation angles)",
                toks.len()
            )));
        }
        let id = toks[0].parse::<i64>().ok().filter(|&i| i > 0);
        let id = id.ok_or_else(|| err(format!("node id '{}' is not a positive integer", clip(toks[0]))))?;
        let mut p = [0.0; 3];
        for k in 0..3 {
            let v = parse_real(toks[k + 1]).filter(|v| v.is_finite());
            p[k] = v
                .ok_or_else(|| err(format!("coordinate '{}' is not a finite number", clip(toks[k + 1]))))?
                * scale;
        }
        if let Some(prev) = seen.insert(id, ln) {
            return Err(err(format!("node id {id} already defined on line {prev}")));
        }
        points.push(p);
        ids.push(id);
    }
    if points.is_empty() {
        return Err(MeshFormatError::malformed(file, Location::Whole, "no nodes"));
    }
    Ok((points, ids))
}

/// The 14 integer fields of an element line: blank-separated or fixed-width.
fn elem_fields(line: &str) -> Option<Vec<i64>> {
    let toks: Vec<&str> = line.split_whitespace().collect();
    if toks.len() == 14 {
        return toks.iter().map(|t| t.parse().ok()).collect();
    }
    let l = line.trim_end();
    for w in [6, 7, 8, 10] {
        if l.len() > 13 * w && l.is_char_boundary(13 * w) {
            let mut v: Vec<i64> = Vec::with_capacity(14);
            for k in 0..13 {
                match l.get(k * w..(k + 1) * w).and_then(|f| f.trim().parse().ok()) {
                    Some(x) => v.push(x),
                    None => break,
                }
            }
            if let (13, Ok(id)) = (v.len(), l[13 * w..].trim().parse()) {
                v.push(id);
                return Some(v);
            }
        }
    }
    None
}

/// The VTK kind and node positions (into the 8 ANSYS nodes) of an ANSYS 8-node brick.
fn brick_kind(n: &[i64; 8]) -> Result<(CellKind, Vec<usize>), String> {
    let used = n.iter().position(|&x| x == 0).unwrap_or(8);
    if n[used..].iter().any(|&x| x != 0) {
        return Err("node 0 inside the node list".into());
    }
    let distinct =
        |ix: &[usize]| ix.iter().enumerate().all(|(a, &i)| ix[a + 1..].iter().all(|&j| n[i] != n[j]));
    let pick = |kind: CellKind, ix: &[usize]| {
        if distinct(ix) {
            Ok((kind, ix.to_vec()))
        } else {
            Err(format!("repeated nodes in {:?}", &n[..used]))
        }
    };
    match used {
        4 => return pick(CellKind::Tetra, &[0, 1, 2, 3]),
        5 => return pick(CellKind::Pyramid, &[0, 1, 2, 3, 4]),
        6 => return pick(CellKind::Wedge, &[0, 1, 2, 3, 4, 5]),
        8 => {}
        u => return Err(format!("{u} nodes (4, 5, 6 or 8 expected)")),
    }
    let (kl, op, top) = (n[2] == n[3], n[6] == n[7], n[4] == n[5] && n[5] == n[6] && n[6] == n[7]);
    let r = match (kl, op, top) {
        (false, false, false) => pick(CellKind::Hexahedron, &[0, 1, 2, 3, 4, 5, 6, 7]),
        (true, true, false) => pick(CellKind::Wedge, &[0, 1, 2, 4, 5, 6]),
        (false, _, true) => pick(CellKind::Pyramid, &[0, 1, 2, 3, 4]),
        (true, _, true) => pick(CellKind::Tetra, &[0, 1, 2, 4]),
        _ => Err(String::new()),
    };
    r.map_err(|_| {
        format!(
            "degenerate brick {n:?} is none of ANSYS' wedge (K=L, O=P), pyramid (M=N=O=P) or tetra \
             (K=L, M=N=O=P) forms"
        )
    })
}

fn read_elements(bytes: &[u8], file: &str, index: &HashMap<i64, u32>) -> Result<Mesh, MeshFormatError> {
    let mut cells = Vec::new();
    let mut elem_ids = Vec::new();
    let mut attrs: [Vec<i64>; 5] = Default::default();
    let mut seen: HashMap<i64, usize> = HashMap::new();
    for (ln, line) in lines(bytes) {
        if line.trim().is_empty() {
            continue;
        }
        let err = |m: String| MeshFormatError::malformed(file, Location::Line(ln), m);
        let f = elem_fields(&line).ok_or_else(|| {
            err(format!(
                "not an element line of 14 integers (I J K L M N O P MAT TYPE REAL SECNUM ESYS ID): '{}'",
                clip(line.trim())
            ))
        })?;
        let mut n = [0i64; 8];
        n.copy_from_slice(&f[..8]);
        let (kind, pos) = brick_kind(&n).map_err(|m| err(format!("element: {m}")))?;
        let mut nodes = Vec::with_capacity(pos.len());
        for &p in &pos {
            let idx =
                index.get(&n[p]).ok_or_else(|| err(format!("node id {} is not in the node file", n[p])))?;
            nodes.push(*idx);
        }
        let id = f[13];
        if let Some(prev) = seen.insert(id, ln) {
            return Err(err(format!("element id {id} already used on line {prev}")));
        }
        let cell = Cell::new(kind, &nodes).ok_or_else(|| err("node count".into()))?;
        cells.push(cell);
        elem_ids.push(id);
        for k in 0..5 {
            attrs[k].push(f[8 + k]);
        }
    }
    let mut mesh = Mesh { cells, ..Default::default() };
    mesh.cell_data.push(int_array("ansys_elem_id", &elem_ids));
    for (k, name) in ATTRS.iter().enumerate() {
        mesh.cell_data.push(int_array(name, &attrs[k]));
    }
    Ok(mesh)
}

/// Write `X.node` + `X.elem` with coordinates in mm.
pub fn write_ansys(path: &Path, mesh: &Mesh) -> Result<(), MeshFormatError> {
    write_ansys_scaled(path, mesh, 1.0)
}

/// Write `X.node` + `X.elem` with coordinates = mm / `ansys_scale` (`1000` writes metres), so that
/// reading with the same `ansys_scale` gives the mesh back.
pub fn write_ansys_scaled(path: &Path, mesh: &Mesh, ansys_scale: f64) -> Result<(), MeshFormatError> {
    let (node, elem) = ansys_paths(path);
    let (nb, eb) = ansys_bytes(mesh, ansys_scale, &node.display().to_string())?;
    write_file(&node, &nb)?;
    write_file(&elem, &eb)
}

/// Integer ids from the array `name` if it exists and holds distinct positive integers.
fn ids_from(arrays: &[DataArray], name: &str, n: usize) -> Vec<i64> {
    let fallback = || (1..=n as i64).collect();
    let Some(a) = arrays.iter().find(|a| a.name == name && a.components == 1) else { return fallback() };
    let ok = a.values.iter().all(|&v| v >= 1.0 && v.fract() == 0.0 && v < 1e15);
    let ids: Vec<i64> = a.values.iter().map(|&v| v as i64).collect();
    let mut sorted = ids.clone();
    sorted.sort_unstable();
    sorted.dedup();
    if ok && sorted.len() == n {
        ids
    } else {
        fallback()
    }
}

/// The `.node` and `.elem` texts of `mesh`; `name` labels errors.
pub fn ansys_bytes(mesh: &Mesh, ansys_scale: f64, name: &str) -> Result<(Vec<u8>, Vec<u8>), MeshFormatError> {
    check_writable(name, mesh)?;
    if !(ansys_scale.is_finite() && ansys_scale > 0.0) {
        return Err(MeshFormatError::unwritable(name, format!("ANSYS scale {ansys_scale} must be positive")));
    }
    let node_ids = ids_from(&mesh.point_data, "ansys_node_id", mesh.points.len());
    let elem_ids = ids_from(&mesh.cell_data, "ansys_elem_id", mesh.cells.len());
    let mut nodes = String::new();
    for (p, id) in mesh.points.iter().zip(&node_ids) {
        let c = p.map(|v| fmt_f64(v / ansys_scale));
        let _ = writeln!(nodes, "{id} {} {} {}", c[0], c[1], c[2]);
    }
    let attr_arrays: Vec<Option<&DataArray>> = ATTRS
        .iter()
        .map(|n| {
            mesh.cell_data.iter().find(|a| &a.name == n && a.components == 1 && a.len() == mesh.cells.len())
        })
        .collect();
    let mut elems = String::new();
    for (ci, c) in mesh.cells.iter().enumerate() {
        let v = c.nodes();
        let pos: &[usize] = match c.kind {
            CellKind::Hexahedron => &[0, 1, 2, 3, 4, 5, 6, 7],
            CellKind::Wedge => &[0, 1, 2, 2, 3, 4, 5, 5],
            CellKind::Pyramid => &[0, 1, 2, 3, 4, 4, 4, 4],
            CellKind::Tetra => &[0, 1, 2, 2, 3, 3, 3, 3],
        };
        for &p in pos {
            let _ = write!(elems, " {:>5}", node_ids[v[p] as usize]);
        }
        for (k, a) in attr_arrays.iter().enumerate() {
            let x = a.map_or(DEFAULT_ATTRS[k] as f64, |a| a.values[ci]);
            if x.fract() != 0.0 || x.abs() > 1e15 {
                return Err(MeshFormatError::unwritable(
                    name,
                    format!("{} of cell {ci} is {x}, not an integer", ATTRS[k]),
                ));
            }
            let _ = write!(elems, " {:>5}", x as i64);
        }
        let _ = writeln!(elems, " {:>5}", elem_ids[ci]);
    }
    Ok((nodes.into_bytes(), elems.into_bytes()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn degenerate_bricks_map_to_kinds() {
        let k = |n: [i64; 8]| brick_kind(&n);
        assert_eq!(k([1, 2, 3, 4, 5, 6, 7, 8]).unwrap().0, CellKind::Hexahedron);
        assert_eq!(k([1, 2, 3, 3, 5, 6, 7, 7]).unwrap(), (CellKind::Wedge, vec![0, 1, 2, 4, 5, 6]));
        assert_eq!(k([1, 2, 3, 4, 5, 5, 5, 5]).unwrap(), (CellKind::Pyramid, vec![0, 1, 2, 3, 4]));
        assert_eq!(k([1, 2, 3, 3, 5, 5, 5, 5]).unwrap(), (CellKind::Tetra, vec![0, 1, 2, 4]));
        assert_eq!(k([1, 2, 3, 4, 0, 0, 0, 0]).unwrap().0, CellKind::Tetra);
        assert!(k([1, 1, 3, 4, 5, 6, 7, 8]).is_err());
        assert!(k([1, 2, 3, 3, 5, 6, 7, 8]).is_err());
        assert!(k([1, 2, 0, 4, 5, 6, 7, 8]).is_err());
    }

    #[test]
    fn fortran_numbers_and_fixed_columns() {
        assert_eq!(split_fortran("0.1E+00-0.2E-01"), ["0.1E+00", "-0.2E-01"]);
        assert_eq!(split_fortran("-1.5"), ["-1.5"]);
        let f = elem_fields(
            "123456234567     3     4     5     6     7     8     1     1     1     1     0999999",
        )
        .unwrap();
        assert_eq!(f[0], 123456);
        assert_eq!(f[1], 234567);
        assert_eq!(f[13], 999999);
    }

    #[test]
    fn written_degenerate_cells_read_back_as_the_same_kinds() {
        let pts = vec![
            [0.0, 0.0, 0.0],
            [1.0, 0.0, 0.0],
            [0.0, 1.0, 0.0],
            [0.0, 0.0, 1.0],
            [1.0, 0.0, 1.0],
            [0.0, 1.0, 1.0],
        ];
        let mesh = Mesh {
            points: pts,
            cells: vec![
                Cell::new(CellKind::Wedge, &[0, 1, 2, 3, 4, 5]).unwrap(),
                Cell::new(CellKind::Tetra, &[0, 1, 2, 3]).unwrap(),
                Cell::new(CellKind::Pyramid, &[0, 1, 4, 3, 5]).unwrap(),
            ],
            ..Default::default()
        };
        let (n, e) = ansys_bytes(&mesh, 1000.0, "t").unwrap();
        let opts = ReadOptions { ansys_scale: 1000.0, ..Default::default() };
        let back = read_ansys_bytes(&n, &e, "n", "e", &opts).unwrap();
        assert_eq!(back.cells, mesh.cells);
        for (a, b) in back.points.iter().zip(&mesh.points) {
            for k in 0..3 {
                assert!((a[k] - b[k]).abs() < 1e-12);
            }
        }
        let bad = ReadOptions { ansys_scale: 0.0, ..Default::default() };
        assert!(read_ansys_bytes(&n, &e, "n", "e", &bad).is_err());
    }
}
