//! The mesh model as JSON (`.json`): [`Mesh`] serialised by serde exactly as it is, so nothing is lost
//! (sets, data with their stored types and direction flags, polylines).
//!
//! Schema (all coordinates LPS mm, all indices 0-based):
//!
//! ```text
//! {
//!   "points":  [[x, y, z], ...],
//!   "cells":   [{"kind": "tetra" | "pyramid" | "wedge" | "hexahedron",
//!                "nodes_buf": [n0, ..., n7]}, ...],      // first kind.num_nodes() used, rest 0
//!   "point_data": [DataArray, ...],                       // one tuple per point
//!   "cell_data":  [DataArray, ...],                       // one tuple per cell
//!   "node_sets":    {"name": [node, ...], ...},
//!   "element_sets": {"name": [cell, ...], ...},
//!   "polylines": null | {"points": [[x, y, z], ...], "lines": [[i, ...], ...],
//!                        "line_data": [DataArray, ...]}
//! }
//! DataArray = {"name": str, "components": int, "values": [number, ...] (tuple-major),
//!              "stored": "float32" | "float64" | "int32" | "int64" | "u_int8",
//!              "is_direction": bool}
//! ```
//!
//! Numbers are written in shortest round-trip form. Integers and coordinates read back exactly to far
//! below 1e-9 mm; serde_json's default float parser (the crate does not enable its `float_roundtrip`
//! feature) may read a long-mantissa value 1 ulp off. Non-finite
//! data values have no JSON form and make writing fail. Reading validates the mesh (indices, lengths).

use std::path::Path;

use super::{check_writable, read_file, write_file, Location, MeshFormatError};
use crate::mesh::Mesh;

/// Read a mesh from a JSON file.
pub fn read_json(path: &Path) -> Result<Mesh, MeshFormatError> {
    read_json_bytes(&read_file(path)?, &path.display().to_string())
}

/// Read a mesh from JSON bytes; `name` labels errors (which give the line).
pub fn read_json_bytes(bytes: &[u8], name: &str) -> Result<Mesh, MeshFormatError> {
    let mesh: Mesh = serde_json::from_slice(bytes).map_err(|e| {
        MeshFormatError::malformed(
            name,
            Location::Line(e.line()),
            format!("JSON (column {}): {e}", e.column()),
        )
    })?;
    mesh.validate().map_err(|e| MeshFormatError::malformed(name, Location::Whole, e.to_string()))?;
    if let Some(p) = &mesh.polylines {
        if let Some(i) = p.lines.iter().position(|l| l.iter().any(|&n| n as usize >= p.points.len())) {
            return Err(MeshFormatError::malformed(
                name,
                Location::Whole,
                format!("polyline {i} refers to a missing point"),
            ));
        }
    }
    Ok(mesh)
}

/// Write a mesh as JSON.
pub fn write_json(path: &Path, mesh: &Mesh) -> Result<(), MeshFormatError> {
    write_file(path, &json_bytes(mesh, &path.display().to_string())?)
}

/// The JSON text of a mesh; `name` labels errors.
pub fn json_bytes(mesh: &Mesh, name: &str) -> Result<Vec<u8>, MeshFormatError> {
    check_writable(name, mesh)?;
    // Non-finite values ("not defined here") are written as null and read back as NaN.
    serde_json::to_vec(mesh).map_err(|e| MeshFormatError::unwritable(name, e.to_string()))
}
