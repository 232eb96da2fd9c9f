//! Mesh file formats: reading and writing [`Mesh`] (nodes in LPS mm, VTK node order).
//!
//! One file per format; [`read_mesh`] / [`write_mesh`] choose the format by the file extension:
//!
//! | extension | format | read | write | keeps | cannot carry |
//! |---|---|---|---|---|---|
//! | `.vtk` | VTK legacy `UNSTRUCTURED_GRID` ASCII/BINARY, `POLYDATA` lines; [`vtk`] | yes | yes | points, cells, all data with type, sets (as arrays), directions (`NORMALS`) | polylines (separate POLYDATA file: [`vtk::write_polylines`]) |
//! | `.vtu` | VTK XML, ascii / base64 / appended raw or base64, zlib; [`vtu`] | yes | yes | as `.vtk` | polylines |
//! | `.node` + `.elem` | ANSYS lists, coordinates × [`ReadOptions::ansys_scale`]; [`ansys`] | yes | yes | points, cells, ANSYS ids and attributes | sets, other data, polylines |
//! | `.json` | the [`Mesh`] model; [`json`] | yes | yes | everything | — |
//! | `.msh` | Gmsh ASCII 4.1 (read/write), 2.2 (read); [`gmsh`] | yes | yes | points, cells, sets (physical groups), data values | data types (Float64), directions, polylines |
//! | `.inp` | Abaqus `*NODE`/`*ELEMENT`/`*NSET`/`*ELSET`; [`abaqus`] | yes | yes | points, cells, sets | data, polylines |
//! | `.feb` | FEBio 4.0 (the `<Mesh>` section); [`febio`] | yes | yes | points, cells (ids in written order), sets | data, polylines |
//!
//! Muscle element sets and fibres come from a separate file: [`muscles::attach_muscles`].
//!
//! Element and node sets have no native place in VTK files; the VTK writers store each set as a
//! `UInt8` 0/1 array named `elset:NAME` (cell data) or `nset:NAME` (point data), and the readers turn
//! such arrays back into sets (see [`sets_to_arrays`]).
//!
//! Every reader treats its input as untrusted: malformed input is a [`MeshFormatError`] naming the
//! file and the line (text formats) or byte offset (binary and XML) and the problem, never a panic,
//! and counts are checked against the input size before anything is allocated.

pub mod abaqus;
pub mod ansys;
pub mod febio;
pub mod gmsh;
pub mod json;
pub mod muscles;
pub mod stl;
pub(crate) mod text;
pub mod vtk;
pub mod vtu;
pub(crate) mod xml;

use std::collections::BTreeMap;
use std::fmt;
use std::path::Path;

use crate::mesh::{DataArray, Mesh, ScalarType};

/// Where in a file a problem is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Location {
    /// 1-based line number (text formats).
    Line(usize),
    /// 0-based byte offset (binary sections, XML).
    Byte(u64),
    /// The file as a whole (a cross-check after parsing, or a missing section).
    Whole,
}

impl fmt::Display for Location {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Location::Line(l) => write!(f, "line {l}"),
            Location::Byte(b) => write!(f, "byte {b}"),
            Location::Whole => write!(f, "whole file"),
        }
    }
}

/// Errors of mesh reading and writing. Each names the file, and for malformed input where in it.
#[derive(Debug, thiserror::Error)]
pub enum MeshFormatError {
    /// The file could not be read or written.
    #[error("{file}: {source}")]
    Io {
        /// File name.
        file: String,
        /// The OS error.
        #[source]
        source: std::io::Error,
    },
    /// The input is not a valid file of its format.
    #[error("{file}: {at}: {msg}")]
    Malformed {
        /// File name.
        file: String,
        /// Line or byte offset.
        at: Location,
        /// What is wrong.
        msg: String,
    },
    /// The input is valid for its format but uses something atlasmorph does not handle.
    #[error("{file}: {at}: unsupported: {msg}")]
    Unsupported {
        /// File name.
        file: String,
        /// Line or byte offset.
        at: Location,
        /// What is not supported.
        msg: String,
    },
    /// The file declares more nodes or cells than [`ReadOptions`] allow.
    #[error("{file}: the file declares {count} {what}, more than the limit of {limit}")]
    TooLarge {
        /// File name.
        file: String,
        /// `nodes` or `cells`.
        what: &'static str,
        /// The declared count.
        count: u64,
        /// The limit.
        limit: u64,
    },
    /// The extension names no known mesh format (or one that cannot be read/written).
    #[error("{file}: {msg}")]
    Format {
        /// File name.
        file: String,
        /// What is wrong with the choice of format.
        msg: String,
    },
    /// The mesh cannot be written in the requested format (invalid mesh, or a value the format cannot
    /// hold, such as 1.5 in an integer array).
    #[error("{file}: cannot write: {msg}")]
    Unwritable {
        /// File name.
        file: String,
        /// Why.
        msg: String,
    },
}

impl MeshFormatError {
    pub(crate) fn malformed(file: &str, at: Location, msg: impl Into<String>) -> Self {
        Self::Malformed { file: file.to_string(), at, msg: msg.into() }
    }

    pub(crate) fn unsupported(file: &str, at: Location, msg: impl Into<String>) -> Self {
        Self::Unsupported { file: file.to_string(), at, msg: msg.into() }
    }

    pub(crate) fn unwritable(file: &str, msg: impl Into<String>) -> Self {
        Self::Unwritable { file: file.to_string(), msg: msg.into() }
    }

    pub(crate) fn io(file: &Path, source: std::io::Error) -> Self {
        Self::Io { file: file.display().to_string(), source }
    }
}

/// Options for reading meshes.
#[derive(Debug, Clone, PartialEq)]
pub struct ReadOptions {
    /// Factor that turns ANSYS node coordinates into millimetres: `1000.0` for a file in metres.
    /// Default `1.0`: the coordinates are taken as millimetres. atlasmorph never guesses the unit.
    pub ansys_scale: f64,
    /// Skip cells of types atlasmorph does not handle (anything but linear tetra, pyramid, wedge,
    /// hexahedron; VTK voxels are converted to hexahedra) with a warning in the log, dropping their
    /// cell data, instead of failing. Default `false`: such a cell is an [`MeshFormatError::Unsupported`].
    pub skip_unsupported_cells: bool,
    /// Most nodes a file may declare (VTK `POINTS`, VTU `NumberOfPoints`, Gmsh `$Nodes`, Abaqus
    /// `*NODE` lines): checked before anything is allocated for them. Default: no limit.
    pub max_nodes: usize,
    /// Most cells a file may declare (VTK `CELLS`, VTU `NumberOfCells`, Gmsh `$Elements` of any
    /// dimension, Abaqus `*ELEMENT` lines). Default: no limit.
    pub max_cells: usize,
}

impl Default for ReadOptions {
    fn default() -> Self {
        Self { ansys_scale: 1.0, skip_unsupported_cells: false, max_nodes: usize::MAX, max_cells: usize::MAX }
    }
}

impl ReadOptions {
    /// [`MeshFormatError::TooLarge`] when `count` nodes are more than [`ReadOptions::max_nodes`].
    pub(crate) fn check_nodes(&self, file: &str, count: usize) -> Result<(), MeshFormatError> {
        check_count(file, "nodes", count, self.max_nodes)
    }

    /// [`MeshFormatError::TooLarge`] when `count` cells are more than [`ReadOptions::max_cells`].
    pub(crate) fn check_cells(&self, file: &str, count: usize) -> Result<(), MeshFormatError> {
        check_count(file, "cells", count, self.max_cells)
    }
}

fn check_count(file: &str, what: &'static str, count: usize, limit: usize) -> Result<(), MeshFormatError> {
    if count > limit {
        return Err(MeshFormatError::TooLarge {
            file: file.to_string(),
            what,
            count: count as u64,
            limit: limit as u64,
        });
    }
    Ok(())
}

/// The mesh file formats, chosen by extension in [`read_mesh`] and [`write_mesh`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MeshFormat {
    /// VTK legacy `.vtk`.
    Vtk,
    /// VTK XML `.vtu`.
    Vtu,
    /// ANSYS `.node` + `.elem` (either path names the pair).
    Ansys,
    /// The model as JSON `.json`.
    Json,
    /// Gmsh `.msh`.
    Gmsh,
    /// Abaqus `.inp`.
    Abaqus,
    /// FEBio `.feb` (the mesh section).
    Febio,
}

impl MeshFormat {
    /// The format of a path, from its extension (case-insensitive).
    pub fn from_path(path: &Path) -> Result<Self, MeshFormatError> {
        let ext = path.extension().and_then(|e| e.to_str()).unwrap_or("").to_ascii_lowercase();
        match ext.as_str() {
            "vtk" => Ok(MeshFormat::Vtk),
            "vtu" => Ok(MeshFormat::Vtu),
            "node" | "elem" => Ok(MeshFormat::Ansys),
            "json" => Ok(MeshFormat::Json),
            "msh" => Ok(MeshFormat::Gmsh),
            "inp" => Ok(MeshFormat::Abaqus),
            "feb" => Ok(MeshFormat::Febio),
            _ => Err(MeshFormatError::Format {
                file: path.display().to_string(),
                msg: format!(
                    "unknown mesh file extension '{ext}' (known: .vtk, .vtu, .node/.elem, .json, .msh, .inp, .feb)"
                ),
            }),
        }
    }
}

/// Read a mesh, choosing the format by extension. Coordinates come out in LPS mm.
pub fn read_mesh(path: &Path, opts: &ReadOptions) -> Result<Mesh, MeshFormatError> {
    match MeshFormat::from_path(path)? {
        MeshFormat::Vtk => vtk::read_vtk(path, opts),
        MeshFormat::Vtu => vtu::read_vtu(path, opts),
        MeshFormat::Ansys => ansys::read_ansys(path, opts),
        MeshFormat::Json => json::read_json(path),
        MeshFormat::Gmsh => gmsh::read_gmsh(path, opts),
        MeshFormat::Abaqus => abaqus::read_abaqus(path, opts),
        MeshFormat::Febio => febio::read_febio(path, opts),
    }
}

/// Read a mesh from bytes in memory (an upload); errors name the file `<memory>`.
pub fn read_mesh_bytes(
    bytes: &[u8],
    format: MeshFormat,
    opts: &ReadOptions,
) -> Result<Mesh, MeshFormatError> {
    let name = "<memory>";
    match format {
        MeshFormat::Vtk => vtk::read_vtk_bytes(bytes, name, opts),
        MeshFormat::Vtu => vtu::read_vtu_bytes(bytes, name, opts),
        MeshFormat::Json => json::read_json_bytes(bytes, name),
        MeshFormat::Gmsh => gmsh::read_gmsh_bytes(bytes, name, opts),
        MeshFormat::Abaqus => abaqus::read_abaqus_bytes(bytes, name, opts),
        MeshFormat::Febio => febio::read_febio_bytes(bytes, name, opts),
        MeshFormat::Ansys => Err(MeshFormatError::Format {
            file: name.to_string(),
            msg: "an ANSYS mesh is two files; use ansys::read_ansys_bytes(node, elem, ..)".into(),
        }),
    }
}

/// Write a mesh, choosing the format by extension (each format's default encoding).
pub fn write_mesh(path: &Path, mesh: &Mesh) -> Result<(), MeshFormatError> {
    match MeshFormat::from_path(path)? {
        MeshFormat::Vtk => vtk::write_vtk(path, mesh),
        MeshFormat::Vtu => vtu::write_vtu(path, mesh),
        MeshFormat::Ansys => ansys::write_ansys(path, mesh),
        MeshFormat::Json => json::write_json(path, mesh),
        MeshFormat::Gmsh => gmsh::write_gmsh(path, mesh),
        MeshFormat::Abaqus => abaqus::write_abaqus(path, mesh),
        MeshFormat::Febio => febio::write_febio(path, mesh),
    }
}

/// Read a whole file.
pub(crate) fn read_file(path: &Path) -> Result<Vec<u8>, MeshFormatError> {
    std::fs::read(path).map_err(|e| MeshFormatError::io(path, e))
}

/// Write a whole file.
pub(crate) fn write_file(path: &Path, bytes: &[u8]) -> Result<(), MeshFormatError> {
    std::fs::write(path, bytes).map_err(|e| MeshFormatError::io(path, e))
}

/// Prefix of the cell-data array that stores an element set in formats without sets (VTK, VTU).
pub const ELEMENT_SET_PREFIX: &str = "elset:";
/// Prefix of the point-data array that stores a node set in formats without sets (VTK, VTU).
pub const NODE_SET_PREFIX: &str = "nset:";

/// The mesh's cell and point data plus one `UInt8` 0/1 array per element set (`elset:NAME`, cell data)
/// and per node set (`nset:NAME`, point data), for formats that have arrays but no sets.
pub fn sets_to_arrays(mesh: &Mesh) -> (Vec<DataArray>, Vec<DataArray>) {
    fn encode(prefix: &str, sets: &BTreeMap<String, Vec<u32>>, n: usize) -> Vec<DataArray> {
        sets.iter()
            .map(|(name, ids)| {
                let mut v = vec![0.0; n];
                for &i in ids {
                    if let Some(x) = v.get_mut(i as usize) {
                        *x = 1.0;
                    }
                }
                DataArray::scalars(&format!("{prefix}{name}"), v, ScalarType::UInt8)
            })
            .collect()
    }
    let mut cell = mesh.cell_data.clone();
    cell.extend(encode(ELEMENT_SET_PREFIX, &mesh.element_sets, mesh.cells.len()));
    let mut point = mesh.point_data.clone();
    point.extend(encode(NODE_SET_PREFIX, &mesh.node_sets, mesh.points.len()));
    (cell, point)
}

/// The inverse of [`sets_to_arrays`]: move 1-component arrays named `elset:NAME` / `nset:NAME` whose
/// values are all 0 or 1 out of the data into the mesh's sets (indices ascending).
pub fn arrays_to_sets(mesh: &mut Mesh) {
    fn take(arrays: &mut Vec<DataArray>, prefix: &str, sets: &mut BTreeMap<String, Vec<u32>>) {
        arrays.retain(|a| {
            let Some(name) = a.name.strip_prefix(prefix) else { return true };
            if a.components != 1 || a.values.iter().any(|&v| v != 0.0 && v != 1.0) {
                return true;
            }
            let ids = a.values.iter().enumerate().filter(|(_, &v)| v == 1.0).map(|(i, _)| i as u32);
            sets.insert(name.to_string(), ids.collect());
            false
        });
    }
    take(&mut mesh.cell_data, ELEMENT_SET_PREFIX, &mut mesh.element_sets);
    take(&mut mesh.point_data, NODE_SET_PREFIX, &mut mesh.node_sets);
}

/// Check a mesh before writing it.
pub(crate) fn check_writable(file: &str, mesh: &Mesh) -> Result<(), MeshFormatError> {
    mesh.validate().map_err(|e| MeshFormatError::unwritable(file, e.to_string()))
}

/// Check that `v` fits the integer type `stored` (exactly integral and in range) before writing it.
pub(crate) fn check_value(
    file: &str,
    array: &str,
    v: f64,
    stored: ScalarType,
) -> Result<(), MeshFormatError> {
    let (lo, hi) = match stored {
        ScalarType::Float32 | ScalarType::Float64 => return Ok(()),
        ScalarType::Int32 => (i32::MIN as f64, i32::MAX as f64),
        ScalarType::Int64 => (-9.223372036854775e18, 9.223372036854775e18),
        ScalarType::UInt8 => (0.0, 255.0),
    };
    if v.fract() != 0.0 || !(lo..=hi).contains(&v) {
        return Err(MeshFormatError::unwritable(
            file,
            format!("array '{array}': value {v} is not a {stored:?}"),
        ));
    }
    Ok(())
}
