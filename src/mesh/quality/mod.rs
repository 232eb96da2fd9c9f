//! Mesh quality (paper "Mesh Quality Assessment", Tables 1–2; DESIGN §5), one file per element
//! kind in Verdict's style: functions `<kind>_<metric>` taking the cell's node positions (LPS mm,
//! VTK 9 node order — the right-hand normal of the base points into the cell).
//!
//! Per element ([`ElementQuality`]):
//! - **corner detJ** — the Jacobian determinant of the isoparametric map at each node, in the
//!   edge-vector convention (mm³: the determinant of the three edge vectors at the corner, as
//!   Verdict's `*_jacobian`); the pyramid's apex uses the ANSYS rule (see [`pyramid`]). An element is
//!   **irregular** if any corner detJ ≤ 0 (a tetrahedron: if Q ≤ 0).
//! - **Jacobian ratio** `JR = min detJ / max detJ` (paper Eq. 19), −1 when `max ≤ 0`, clipped to
//!   `[-1, 1]`. It is the Table 1 value of hexahedra, wedges and pyramids.
//! - **Q** `= 2·√6·R_in / L_max` for tetrahedra (their JR is always ±1): the Table 1 value of tets.
//! - **scaled Jacobian** exactly as Verdict (VTK `vtkMeshQuality`) defines it for each kind.
//! - **aspect ratio**: ANSYS-style, defined as the reference figures do (`edge_ratio_np`): longest /
//!   shortest edge. Table 2 counts warnings (> 20) and errors (> 1e6).
//! - **maximum corner angle** of the element's faces (quads signed in their plane, so re-entrant
//!   corners exceed 180°). Table 2 counts warnings (> 165°) and errors (> 179.9°).
//!
//! [`summarize`] pools them into a [`QualitySummary`]; [`attach_cell_data`] writes them as cell data
//! for ParaView. Everything runs in parallel over the elements with rayon.
//!
//! Reference figures and exact definitions: `../shared/data/tongue-fe-mesh*/quality_reference.json`
//! (VTK 9.7.2 Verdict + numpy), checked by `tests/quality.rs`.

mod compare;
mod geom;
pub mod hexahedron;
pub mod pyramid;
mod summary;
pub mod tetra;
pub mod wedge;

pub use compare::{QualityReport, QualityVsAtlas, SideBySide};
pub use geom::{VERDICT_DBL_MAX, VERDICT_DBL_MIN};
pub use hexahedron::*;
pub use pyramid::*;
pub use summary::{
    summarize, summarize_with, summary_of, Distribution, ElementCounts, Histogram, MinMean, QualitySummary,
    QualityTolerances, ToleranceCounts, HISTOGRAM_EDGES, POOR_QUALITY_THRESHOLD,
};
pub use tetra::*;
pub use wedge::*;

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::{Cell, CellKind, DataArray, Mesh, MeshError, ScalarType};
use geom::take;

/// Every quality figure of one element. Lengths in mm, determinants in mm³, angles in degrees.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ElementQuality {
    /// Element kind.
    pub kind: CellKind,
    /// Smallest corner Jacobian determinant (mm³, edge-vector convention; the constant
    /// `6 × volume` for a tetrahedron).
    pub min_corner_jacobian: f64,
    /// Jacobian ratio min/max of the corner determinants (paper Eq. 19); −1 when the maximum is
    /// ≤ 0. For a linear tetrahedron this is 1 (or −1), as the paper notes, and not used in Table 1.
    pub jacobian_ratio: f64,
    /// Tetrahedron quality Q = 2·√6·R_in/L_max (`None` for the other kinds).
    pub tetra_q: Option<f64>,
    /// Verdict scaled Jacobian.
    pub scaled_jacobian: f64,
    /// Aspect ratio: longest / shortest edge (reference `edge_ratio_np`).
    pub aspect_ratio: f64,
    /// Largest face-corner angle (degrees).
    pub max_corner_angle_deg: f64,
    /// Smallest face-corner angle (degrees).
    pub min_corner_angle_deg: f64,
    /// Any corner detJ ≤ 0 (tetrahedron: Q ≤ 0).
    pub irregular: bool,
}

impl ElementQuality {
    /// The value the paper's Table 1 bins: Q for a tetrahedron, JR for the other kinds.
    #[inline]
    pub fn table1_value(&self) -> f64 {
        self.tetra_q.unwrap_or(self.jacobian_ratio)
    }
}

/// Quality of one element from its kind and its node positions (the first `kind.num_nodes()`
/// entries of `p` are used).
#[inline]
pub fn element_quality(kind: CellKind, p: &[[f64; 3]; 8]) -> ElementQuality {
    match kind {
        CellKind::Tetra => tetra_quality(&take::<4>(p)),
        CellKind::Pyramid => pyramid_quality(&take::<5>(p)),
        CellKind::Wedge => wedge_quality(&take::<6>(p)),
        CellKind::Hexahedron => hexahedron_quality(p),
    }
}

/// Errors of the quality module: the mesh cannot be measured as given.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum QualityError {
    /// A cell refers to a missing node, or a node coordinate is not finite.
    #[error("cannot measure mesh quality: {0}")]
    Mesh(#[from] MeshError),
}

/// Check what the metrics rely on: every cell's nodes exist and every coordinate is finite.
pub(crate) fn check_mesh(mesh: &Mesh) -> Result<(), QualityError> {
    let n = mesh.points.len();
    if let Some(i) = mesh.points.iter().position(|p| p.iter().any(|v| !v.is_finite())) {
        return Err(MeshError::NotFinite(i).into());
    }
    let bad =
        mesh.cells.par_iter().enumerate().find_first(|(_, c)| c.nodes().iter().any(|&v| v as usize >= n));
    if let Some((cell, c)) = bad {
        let node = c.nodes().iter().copied().find(|&v| v as usize >= n).unwrap_or(0);
        return Err(MeshError::NodeOutOfRange { cell, node, n_points: n }.into());
    }
    Ok(())
}

/// Quality of one cell of a mesh whose indices are known to be valid.
#[inline]
pub(crate) fn cell_quality(mesh: &Mesh, cell: &Cell) -> ElementQuality {
    element_quality(cell.kind, &mesh.cell_points(cell))
}

/// Per-element quality of every cell, in cell order (parallel).
pub fn element_qualities(mesh: &Mesh) -> Result<Vec<ElementQuality>, QualityError> {
    check_mesh(mesh)?;
    Ok(mesh.cells.par_iter().with_min_len(1024).map(|c| cell_quality(mesh, c)).collect())
}

/// Names of the cell-data arrays [`attach_cell_data`] writes.
pub const CELL_DATA_NAMES: [&str; 6] =
    ["jacobian_ratio", "tetra_q", "scaled_jacobian", "irregular", "aspect_ratio", "max_corner_angle_deg"];

/// Compute every element's quality and attach it to the mesh as cell data (replacing arrays of the
/// same name): `jacobian_ratio`, `tetra_q` (NaN for non-tetrahedra), `scaled_jacobian`,
/// `irregular` (0/1, uint8), `aspect_ratio`, `max_corner_angle_deg` (float64). Returns the records.
pub fn attach_cell_data(mesh: &mut Mesh) -> Result<Vec<ElementQuality>, QualityError> {
    let q = element_qualities(mesh)?;
    let col = |f: fn(&ElementQuality) -> f64| q.par_iter().map(f).collect::<Vec<f64>>();
    let arrays = [
        DataArray::scalars(CELL_DATA_NAMES[0], col(|e| e.jacobian_ratio), ScalarType::Float64),
        DataArray::scalars(CELL_DATA_NAMES[1], col(|e| e.tetra_q.unwrap_or(f64::NAN)), ScalarType::Float64),
        DataArray::scalars(CELL_DATA_NAMES[2], col(|e| e.scaled_jacobian), ScalarType::Float64),
        DataArray::scalars(CELL_DATA_NAMES[3], col(|e| f64::from(u8::from(e.irregular))), ScalarType::UInt8),
        DataArray::scalars(CELL_DATA_NAMES[4], col(|e| e.aspect_ratio), ScalarType::Float64),
        DataArray::scalars(CELL_DATA_NAMES[5], col(|e| e.max_corner_angle_deg), ScalarType::Float64),
    ];
    for a in arrays {
        mesh.set_cell_data(a);
    }
    Ok(q)
}

#[cfg(test)]
pub(crate) mod testutil {
    /// Default relative tolerance of the analytic tables.
    pub const RTOL: f64 = 1e-12;

    /// `|got − want| ≤ atol + rtol·|want|`, with a message naming the case.
    #[track_caller]
    pub fn assert_close(got: f64, want: f64, rtol: f64, atol: f64, what: &str) {
        let ok = (got - want).abs() <= atol + rtol * want.abs() || (got == want);
        assert!(ok, "{what}: got {got:e}, want {want:e} (rtol {rtol:e}, atol {atol:e})");
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn unit_cube_mesh() -> Mesh {
        let mut points = Vec::new();
        for z in 0..2 {
            for (x, y) in [(0, 0), (1, 0), (1, 1), (0, 1)] {
                points.push([x as f64, y as f64, z as f64]);
            }
        }
        Mesh {
            points,
            cells: vec![
                Cell::new(CellKind::Hexahedron, &[0, 1, 2, 3, 4, 5, 6, 7]).unwrap(),
                Cell::new(CellKind::Tetra, &[0, 1, 3, 4]).unwrap(),
                Cell::new(CellKind::Tetra, &[0, 3, 1, 4]).unwrap(), // inverted
            ],
            ..Default::default()
        }
    }

    #[test]
    fn cell_data_names_lengths_and_values() {
        let mut m = unit_cube_mesh();
        let q = attach_cell_data(&mut m).unwrap();
        assert_eq!(m.validate(), Ok(()));
        for name in CELL_DATA_NAMES {
            let a = m.cell_data.iter().find(|a| a.name == name).unwrap();
            assert_eq!(a.len(), 3, "{name}");
        }
        let get = |n: &str| m.cell_data.iter().find(|a| a.name == n).unwrap().values.clone();
        assert_eq!(get("irregular"), vec![0.0, 0.0, 1.0]);
        assert_eq!(get("jacobian_ratio"), vec![1.0, 1.0, -1.0]);
        let tq = get("tetra_q");
        assert!(tq[0].is_nan() && tq[1] > 0.7 && tq[2] < -0.7);
        assert_eq!(q[0].table1_value(), 1.0);
        // Attaching twice replaces, never duplicates.
        attach_cell_data(&mut m).unwrap();
        assert_eq!(m.cell_data.len(), CELL_DATA_NAMES.len());
    }

    #[test]
    fn bad_meshes_are_errors_not_panics() {
        let mut m = unit_cube_mesh();
        m.cells.push(Cell::new(CellKind::Tetra, &[0, 1, 2, 99]).unwrap());
        assert_eq!(
            element_qualities(&m),
            Err(QualityError::Mesh(MeshError::NodeOutOfRange { cell: 3, node: 99, n_points: 8 }))
        );
        let mut m = unit_cube_mesh();
        m.points[5][1] = f64::NAN;
        assert_eq!(summarize(&m), Err(QualityError::Mesh(MeshError::NotFinite(5))));
    }
}
