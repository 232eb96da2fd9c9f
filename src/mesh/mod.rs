//! Finite-element meshes: nodes in the LPS world frame (mm), linear volume cells of mixed kinds
//! (tetrahedron, pyramid, wedge, hexahedron, VTK node order), named node and element sets, and
//! point/cell data arrays, all carried through every operation (morphing, quality, I/O).
//!
//! Node order follows VTK 9 (its cell validator and Verdict agree): the right-hand normal of the base
//! (nodes 0, 1, 2 and, for a quad, 3) points into the cell — towards node 3 (tetra), face 4-5-6-7 (hexahedron),
//! face 3-4-5 (wedge), the apex 4 (pyramid).

pub mod edt;
pub mod morph;
pub mod overlap;
pub mod quadratic;
pub mod quality;
pub mod repair;
pub mod surface;

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

/// The linear volume element kinds atlasmorph handles.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CellKind {
    /// 4-node tetrahedron (VTK_TETRA = 10).
    Tetra,
    /// 5-node pyramid, nodes 0-3 the base, 4 the apex (VTK_PYRAMID = 14).
    Pyramid,
    /// 6-node wedge / triangular prism, faces 0-1-2 and 3-4-5 (VTK_WEDGE = 13).
    Wedge,
    /// 8-node hexahedron, faces 0-1-2-3 and 4-5-6-7 (VTK_HEXAHEDRON = 12).
    Hexahedron,
}

impl CellKind {
    /// Number of nodes of the kind.
    pub const fn num_nodes(self) -> usize {
        match self {
            CellKind::Tetra => 4,
            CellKind::Pyramid => 5,
            CellKind::Wedge => 6,
            CellKind::Hexahedron => 8,
        }
    }

    /// The VTK cell type id.
    pub const fn vtk_type(self) -> u8 {
        match self {
            CellKind::Tetra => 10,
            CellKind::Pyramid => 14,
            CellKind::Wedge => 13,
            CellKind::Hexahedron => 12,
        }
    }

    /// Kind from a VTK cell type id (`None` for types atlasmorph does not treat as FE elements).
    pub const fn from_vtk_type(t: u8) -> Option<Self> {
        match t {
            10 => Some(CellKind::Tetra),
            14 => Some(CellKind::Pyramid),
            13 => Some(CellKind::Wedge),
            12 => Some(CellKind::Hexahedron),
            _ => None,
        }
    }

    /// All kinds, in a fixed order.
    pub const ALL: [CellKind; 4] =
        [CellKind::Tetra, CellKind::Pyramid, CellKind::Wedge, CellKind::Hexahedron];

    /// The faces of the kind as local node indices (triangles and quads, each quad in cyclic order;
    /// the winding is not oriented — callers that need an outward normal orient it themselves).
    pub const fn faces(self) -> &'static [&'static [usize]] {
        match self {
            CellKind::Tetra => &[&[0, 1, 2], &[0, 1, 3], &[1, 2, 3], &[0, 2, 3]],
            CellKind::Pyramid => &[&[0, 1, 2, 3], &[0, 1, 4], &[1, 2, 4], &[2, 3, 4], &[3, 0, 4]],
            CellKind::Wedge => &[&[0, 1, 2], &[3, 4, 5], &[0, 1, 4, 3], &[1, 2, 5, 4], &[2, 0, 3, 5]],
            CellKind::Hexahedron => {
                &[&[0, 1, 2, 3], &[4, 5, 6, 7], &[0, 1, 5, 4], &[1, 2, 6, 5], &[2, 3, 7, 6], &[3, 0, 4, 7]]
            }
        }
    }
}

/// One linear cell: its kind and node indices (0-based into [`Mesh::points`]); unused slots are 0.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Cell {
    /// Element kind.
    pub kind: CellKind,
    /// Node indices; only the first `kind.num_nodes()` are meaningful.
    pub nodes_buf: [u32; 8],
}

impl Cell {
    /// A cell from a kind and its node list (`nodes.len()` must equal `kind.num_nodes()`).
    pub fn new(kind: CellKind, nodes: &[u32]) -> Option<Self> {
        if nodes.len() != kind.num_nodes() {
            return None;
        }
        let mut nodes_buf = [0u32; 8];
        nodes_buf[..nodes.len()].copy_from_slice(nodes);
        Some(Self { kind, nodes_buf })
    }

    /// The cell's node indices.
    #[inline]
    pub fn nodes(&self) -> &[u32] {
        &self.nodes_buf[..self.kind.num_nodes()]
    }
}

/// The numeric type an array had in its file, so writers can write it back the same way.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ScalarType {
    /// 32-bit float.
    Float32,
    /// 64-bit float.
    Float64,
    /// Signed integer (stored as i32 or i64 in files).
    Int32,
    /// 64-bit signed integer.
    Int64,
    /// 8-bit unsigned integer.
    UInt8,
}

/// A named point- or cell-data array: `values.len() == count × components`, tuple-major.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DataArray {
    /// Array name (unique within its point or cell data).
    pub name: String,
    /// Components per tuple: 1 for scalars, 3 for vectors such as fibre directions.
    pub components: usize,
    /// Values, tuple-major (x0 y0 z0 x1 y1 z1 ...). NaN marks "not defined for this element"
    /// (e.g. `tetra_q` of a hexahedron); in JSON it is `null`.
    #[serde(serialize_with = "nan_as_null", deserialize_with = "null_as_nan")]
    pub values: Vec<f64>,
    /// Type the values had on disk (integers are exact in f64 up to 2^53).
    pub stored: ScalarType,
    /// Whether the array is a direction field (unit vectors, e.g. muscle fibres) that morphing pushes
    /// forward with the deformation gradient and renormalises; positions and scalars are not.
    pub is_direction: bool,
}

fn nan_as_null<S: serde::Serializer>(v: &[f64], s: S) -> Result<S::Ok, S::Error> {
    use serde::ser::SerializeSeq;
    let mut seq = s.serialize_seq(Some(v.len()))?;
    for x in v {
        seq.serialize_element(&x.is_finite().then_some(*x))?;
    }
    seq.end()
}

fn null_as_nan<'de, D: serde::Deserializer<'de>>(d: D) -> Result<Vec<f64>, D::Error> {
    let v: Vec<Option<f64>> = Deserialize::deserialize(d)?;
    Ok(v.into_iter().map(|x| x.unwrap_or(f64::NAN)).collect())
}

impl DataArray {
    /// A scalar array.
    pub fn scalars(name: &str, values: Vec<f64>, stored: ScalarType) -> Self {
        Self { name: name.to_string(), components: 1, values, stored, is_direction: false }
    }

    /// Number of tuples.
    pub fn len(&self) -> usize {
        self.values.len() / self.components.max(1)
    }

    /// Whether the array has no tuples.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// Muscle fibres or other polylines carried alongside a mesh (points in LPS mm, moved by morphing).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Polylines {
    /// Polyline vertices (LPS mm).
    pub points: Vec<[f64; 3]>,
    /// Each polyline as a list of indices into `points`.
    pub lines: Vec<Vec<u32>>,
    /// Per-line data (e.g. `muscle_index`).
    pub line_data: Vec<DataArray>,
}

/// A linear FE mesh with its sets and data. Coordinates are LPS millimetres.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Mesh {
    /// Node positions (LPS mm).
    pub points: Vec<[f64; 3]>,
    /// Volume cells.
    pub cells: Vec<Cell>,
    /// Per-node arrays (`len() == points.len()`).
    pub point_data: Vec<DataArray>,
    /// Per-cell arrays (`len() == cells.len()`).
    pub cell_data: Vec<DataArray>,
    /// Named node sets (0-based node indices).
    pub node_sets: BTreeMap<String, Vec<u32>>,
    /// Named element sets (0-based cell indices), e.g. muscles.
    pub element_sets: BTreeMap<String, Vec<u32>>,
    /// Fibres or other polylines that travel with the mesh.
    pub polylines: Option<Polylines>,
}

/// Errors of the mesh model.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum MeshError {
    /// A cell refers to a node that does not exist.
    #[error("cell {cell} refers to node {node}, but the mesh has {n_points} nodes")]
    NodeOutOfRange { cell: usize, node: u32, n_points: usize },
    /// A data array has the wrong length.
    #[error("{what} array '{name}' has {got} tuples, expected {want}")]
    DataLength { what: &'static str, name: String, got: usize, want: usize },
    /// A set refers to a missing node or cell.
    #[error("{what} set '{name}' refers to index {index}, out of range (< {len})")]
    SetOutOfRange { what: &'static str, name: String, index: u32, len: usize },
    /// A coordinate is NaN or infinite.
    #[error("node {0} has a non-finite coordinate")]
    NotFinite(usize),
}

impl Mesh {
    /// A box of `n` hexahedra of `h` mm along each axis, from the origin: node (i, j, k) is
    /// `i + (nx+1)(j + (ny+1)k)`, cells in VTK hexahedron order, i fastest.
    pub fn hex_box(n: [usize; 3], h: [f64; 3]) -> Self {
        let id = |i: usize, j: usize, k: usize| (i + (n[0] + 1) * (j + (n[1] + 1) * k)) as u32;
        let mut m = Mesh::default();
        for k in 0..=n[2] {
            for j in 0..=n[1] {
                for i in 0..=n[0] {
                    m.points.push([i as f64 * h[0], j as f64 * h[1], k as f64 * h[2]]);
                }
            }
        }
        for k in 0..n[2] {
            for j in 0..n[1] {
                for i in 0..n[0] {
                    let c = [
                        id(i, j, k),
                        id(i + 1, j, k),
                        id(i + 1, j + 1, k),
                        id(i, j + 1, k),
                        id(i, j, k + 1),
                        id(i + 1, j, k + 1),
                        id(i + 1, j + 1, k + 1),
                        id(i, j + 1, k + 1),
                    ];
                    m.cells.push(Cell::new(CellKind::Hexahedron, &c).expect("8 nodes"));
                }
            }
        }
        m
    }

    /// Check that every index and array length is consistent and every coordinate finite.
    pub fn validate(&self) -> Result<(), MeshError> {
        let n = self.points.len();
        if let Some(i) = self.points.iter().position(|p| p.iter().any(|v| !v.is_finite())) {
            return Err(MeshError::NotFinite(i));
        }
        for (ci, c) in self.cells.iter().enumerate() {
            if let Some(&node) = c.nodes().iter().find(|&&v| v as usize >= n) {
                return Err(MeshError::NodeOutOfRange { cell: ci, node, n_points: n });
            }
        }
        let check = |what: &'static str, arrays: &[DataArray], want: usize| {
            for a in arrays {
                if a.components == 0 || a.values.len() % a.components != 0 || a.len() != want {
                    return Err(MeshError::DataLength { what, name: a.name.clone(), got: a.len(), want });
                }
            }
            Ok(())
        };
        check("point data", &self.point_data, n)?;
        check("cell data", &self.cell_data, self.cells.len())?;
        let sets = |what: &'static str, sets: &BTreeMap<String, Vec<u32>>, len: usize| {
            for (name, ids) in sets {
                if let Some(&index) = ids.iter().find(|&&i| i as usize >= len) {
                    return Err(MeshError::SetOutOfRange { what, name: name.clone(), index, len });
                }
            }
            Ok(())
        };
        sets("node", &self.node_sets, n)?;
        sets("element", &self.element_sets, self.cells.len())?;
        Ok(())
    }

    /// Number of cells of each kind.
    pub fn count_by_kind(&self) -> BTreeMap<CellKind, usize> {
        let mut m = BTreeMap::new();
        for c in &self.cells {
            *m.entry(c.kind).or_insert(0) += 1;
        }
        m
    }

    /// Which nodes lie on the boundary surface: the nodes of every face that belongs to exactly one
    /// cell (faces matched by their node sets). Indexed like [`Mesh::points`]; cells must refer to
    /// existing nodes.
    pub fn boundary_nodes(&self) -> Vec<bool> {
        let mut count: std::collections::HashMap<Vec<u32>, u32> = std::collections::HashMap::new();
        for cell in &self.cells {
            for f in cell.kind.faces() {
                let mut key: Vec<u32> = f.iter().map(|&i| cell.nodes()[i]).collect();
                key.sort_unstable();
                *count.entry(key).or_insert(0) += 1;
            }
        }
        let mut out = vec![false; self.points.len()];
        for (face, n) in count {
            if n == 1 {
                for v in face {
                    out[v as usize] = true;
                }
            }
        }
        out
    }

    /// The positions of a cell's nodes.
    #[inline]
    pub fn cell_points(&self, cell: &Cell) -> [[f64; 3]; 8] {
        let mut out = [[0.0; 3]; 8];
        for (o, &n) in out.iter_mut().zip(cell.nodes()) {
            *o = self.points[n as usize];
        }
        out
    }

    /// Negate x and y of every node, fibre point and direction array (RAS ↔ LPS, mm).
    pub fn ras_to_lps(&mut self) {
        for p in &mut self.points {
            p[0] = -p[0];
            p[1] = -p[1];
        }
        for a in self.point_data.iter_mut().chain(self.cell_data.iter_mut()) {
            if a.is_direction && a.components == 3 {
                for t in a.values.chunks_mut(3) {
                    t[0] = -t[0];
                    t[1] = -t[1];
                }
            }
        }
        if let Some(pl) = &mut self.polylines {
            for p in &mut pl.points {
                p[0] = -p[0];
                p[1] = -p[1];
            }
        }
    }

    /// Axis-aligned bounding box (min, max) of the nodes, LPS mm.
    pub fn bounds(&self) -> Option<([f64; 3], [f64; 3])> {
        let first = *self.points.first()?;
        let (mut lo, mut hi) = (first, first);
        for p in &self.points {
            for a in 0..3 {
                lo[a] = lo[a].min(p[a]);
                hi[a] = hi[a].max(p[a]);
            }
        }
        Some((lo, hi))
    }

    /// Replace (or add) a cell-data array by name.
    pub fn set_cell_data(&mut self, array: DataArray) {
        match self.cell_data.iter_mut().find(|a| a.name == array.name) {
            Some(a) => *a = array,
            None => self.cell_data.push(array),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn validate_catches_bad_indices_and_lengths() {
        let mut m = Mesh {
            points: vec![[0.0; 3], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
            cells: vec![Cell::new(CellKind::Tetra, &[0, 1, 2, 3]).unwrap()],
            ..Default::default()
        };
        assert_eq!(m.validate(), Ok(()));
        m.cell_data.push(DataArray::scalars("x", vec![1.0, 2.0], ScalarType::Float64));
        assert!(matches!(m.validate(), Err(MeshError::DataLength { .. })));
        m.cell_data.clear();
        m.cells.push(Cell::new(CellKind::Tetra, &[0, 1, 2, 9]).unwrap());
        assert_eq!(m.validate(), Err(MeshError::NodeOutOfRange { cell: 1, node: 9, n_points: 4 }));
        assert!(Cell::new(CellKind::Hexahedron, &[0, 1, 2]).is_none());
        assert_eq!(CellKind::from_vtk_type(CellKind::Wedge.vtk_type()), Some(CellKind::Wedge));
    }
}
