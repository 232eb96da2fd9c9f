//! Muscle definitions (`tongue_muscles.json` of `../shared/data/tongue-fe-mesh/`) attached to a mesh.
//!
//! The file lists, for each muscle, its 0-based cells and its fibre polylines (0-based point lists,
//! where points `0..B` are mesh nodes and the `extra_points` — the styloid insertions, indices `B`,
//! `B+1`, ... — lie outside the mesh), plus `jaw_attachment_nodes` and `hyoid_attachment_nodes`.
//! [`attach_muscles`] adds one element set per muscle (named as in the file), node sets `jaw` and
//! `hyoid`, and the fibres as [`Mesh::polylines`] (points = the first `B` mesh nodes then the extra
//! points; line data `muscle_index`, Int32, 1-based), after checking every index. The bilateral
//! groups of the file (unions of `_L` and `_R`) are not added.
//!
//! The cell indices refer to the hexahedral mesh. For a mesh derived from it (e.g. the mixed
//! tet/pyramid/wedge/hex mesh, whose cells carry `parent_hex`), [`attach_muscles_via`] maps them
//! through such a per-cell parent array: a cell belongs to a muscle when its parent does.

use std::collections::HashMap;
use std::path::Path;

use serde::Deserialize;

use super::{read_file, Location, MeshFormatError};
use crate::mesh::{DataArray, Mesh, Polylines, ScalarType};

#[derive(Deserialize)]
struct File {
    muscles: Vec<MuscleDef>,
    #[serde(default)]
    jaw_attachment_nodes: Vec<u32>,
    #[serde(default)]
    hyoid_attachment_nodes: Vec<u32>,
    #[serde(default)]
    extra_points: Vec<Extra>,
}

/// One muscle of a muscle file, as written there.
#[derive(Debug, Clone, Deserialize)]
pub struct MuscleDef {
    /// 1-based index in the file.
    pub index: u32,
    /// Name (e.g. `GGP_R`).
    pub name: String,
    /// 0-based cells of the mesh the file indexes (the hexahedral atlas).
    pub cells: Vec<u32>,
    /// Fibre polylines as 0-based point lists: indices below the first extra point are mesh nodes.
    #[serde(default)]
    pub fibres: Vec<Vec<u32>>,
}

/// The muscles of a muscle file and the index of its first point that is not a mesh node.
#[derive(Debug, Clone)]
pub struct MuscleFile {
    /// The muscles in file order.
    pub muscles: Vec<MuscleDef>,
    /// Fibre point indices `>= first_extra_point` are the file's `extra_points` (not mesh nodes).
    pub first_extra_point: usize,
}

/// Parse a muscle file (JSON bytes); `name` labels errors. Indices are not checked against a mesh.
pub fn parse_muscle_file(bytes: &[u8], name: &str) -> Result<MuscleFile, MeshFormatError> {
    let f: File = serde_json::from_slice(bytes)
        .map_err(|e| MeshFormatError::malformed(name, Location::Line(e.line()), format!("JSON: {e}")))?;
    let first_extra_point = f.extra_points.iter().map(|e| e.index as usize).min().unwrap_or(usize::MAX);
    Ok(MuscleFile { muscles: f.muscles, first_extra_point })
}

/// Read and parse a muscle file ([`parse_muscle_file`]).
pub fn read_muscle_file(path: &Path) -> Result<MuscleFile, MeshFormatError> {
    parse_muscle_file(&read_file(path)?, &path.display().to_string())
}

#[derive(Deserialize)]
struct Extra {
    index: u32,
    xyz_mm: [f64; 3],
}

/// Attach the muscles of `path` to `mesh` (cell indices used as they are).
pub fn attach_muscles(mesh: &mut Mesh, path: &Path) -> Result<(), MeshFormatError> {
    attach(mesh, path, None)
}

/// Attach the muscles of `path` to a mesh derived from the one they index, mapping cells through the
/// per-cell array `parent` (e.g. `parent_hex`).
pub fn attach_muscles_via(mesh: &mut Mesh, path: &Path, parent: &str) -> Result<(), MeshFormatError> {
    attach(mesh, path, Some(parent))
}

fn attach(mesh: &mut Mesh, path: &Path, parent: Option<&str>) -> Result<(), MeshFormatError> {
    attach_muscles_bytes(mesh, &read_file(path)?, &path.display().to_string(), parent)
}

/// [`attach_muscles`] / [`attach_muscles_via`] (with `parent`) for a muscle file in memory (e.g. the
/// embedded `assets/tongue/tongue_muscles.json`); `name` labels errors.
pub fn attach_muscles_bytes(
    mesh: &mut Mesh,
    bytes: &[u8],
    name: &str,
    parent: Option<&str>,
) -> Result<(), MeshFormatError> {
    let name = name.to_string();
    let f: File = serde_json::from_slice(bytes)
        .map_err(|e| MeshFormatError::malformed(&name, Location::Line(e.line()), format!("JSON: {e}")))?;
    let bad = |m: String| MeshFormatError::malformed(&name, Location::Whole, m);
    let n_cells = mesh.cells.len();
    let n_points = mesh.points.len();
    // Cell index in the muscle file -> cells of this mesh.
    let members: HashMap<u32, Vec<u32>> = match parent {
        None => HashMap::new(),
        Some(p) => {
            let a = mesh
                .cell_data
                .iter()
                .find(|a| a.name == p && a.components == 1)
                .ok_or_else(|| bad(format!("the mesh has no 1-component cell array '{p}'")))?;
            let mut m: HashMap<u32, Vec<u32>> = HashMap::new();
            for (c, &v) in a.values.iter().enumerate() {
                if v < 0.0 || v.fract() != 0.0 || v > f64::from(u32::MAX) {
                    return Err(bad(format!("'{p}' of cell {c} is {v}, not a cell index")));
                }
                m.entry(v as u32).or_default().push(c as u32);
            }
            m
        }
    };
    let mut sets = Vec::with_capacity(f.muscles.len());
    for mu in &f.muscles {
        let mut ids = Vec::with_capacity(mu.cells.len());
        for &c in &mu.cells {
            match parent {
                None if (c as usize) < n_cells => ids.push(c),
                None => {
                    return Err(bad(format!(
                        "muscle {}: cell {c} does not exist (mesh has {n_cells})",
                        mu.name
                    )))
                }
                Some(p) => match members.get(&c) {
                    Some(m) if !m.is_empty() => ids.extend_from_slice(m),
                    _ => return Err(bad(format!("muscle {}: no cell has {p} = {c}", mu.name))),
                },
            }
        }
        ids.sort_unstable();
        ids.dedup();
        sets.push((mu.name.clone(), ids));
    }
    let base = f.extra_points.iter().map(|e| e.index as usize).min().unwrap_or(n_points);
    for (i, e) in f.extra_points.iter().enumerate() {
        if e.index as usize != base + i || e.xyz_mm.iter().any(|v| !v.is_finite()) {
            return Err(bad(format!("extra point {i} has index {} (expected {})", e.index, base + i)));
        }
    }
    if base > n_points {
        return Err(bad(format!("the fibres use {base} mesh nodes, the mesh has {n_points}")));
    }
    let mut points: Vec<[f64; 3]> = mesh.points[..base].to_vec();
    points.extend(f.extra_points.iter().map(|e| e.xyz_mm));
    let mut lines = Vec::new();
    let mut muscle_index = Vec::new();
    for mu in &f.muscles {
        for (k, l) in mu.fibres.iter().enumerate() {
            if let Some(&p) = l.iter().find(|&&p| p as usize >= points.len()) {
                return Err(bad(format!(
                    "muscle {} fibre {k}: point {p} does not exist ({} points)",
                    mu.name,
                    points.len()
                )));
            }
            lines.push(l.clone());
            muscle_index.push(f64::from(mu.index));
        }
    }
    for (set, list) in [("jaw", &f.jaw_attachment_nodes), ("hyoid", &f.hyoid_attachment_nodes)] {
        if let Some(&n) = list.iter().find(|&&n| n as usize >= n_points) {
            return Err(bad(format!("{set} attachment node {n} does not exist (mesh has {n_points})")));
        }
    }
    for (n, ids) in sets {
        mesh.element_sets.insert(n, ids);
    }
    for (set, list) in [("jaw", f.jaw_attachment_nodes), ("hyoid", f.hyoid_attachment_nodes)] {
        if !list.is_empty() {
            let mut l = list;
            l.sort_unstable();
            l.dedup();
            mesh.node_sets.insert(set.to_string(), l);
        }
    }
    if !lines.is_empty() {
        let line_data = vec![DataArray::scalars("muscle_index", muscle_index, ScalarType::Int32)];
        mesh.polylines = Some(Polylines { points, lines, line_data });
    }
    Ok(())
}
