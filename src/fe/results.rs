//! Results on the mesh: nodal displacement (point data) and the von Mises equivalent strain of each
//! element (cell data), and the summary figures of a solve.
//!
//! The element strain is computed from the nodal displacements: the deformation gradient `F` is the
//! least-squares affine fit of the element's deformed node positions to its reference ones (exact for a
//! tetrahedron, the element-average for the others), the Green–Lagrange strain `E = ½(FᵀF − I)`, and
//! the von Mises equivalent strain `ε_vM = √(⅔ E′:E′)` of its deviator `E′` (ANSYS's "equivalent
//! strain" with an effective Poisson's ratio of ½, the incompressible case).

use nalgebra::Matrix3;
use serde::Serialize;

use super::{dot, Axes};
use crate::mesh::{Cell, DataArray, Mesh, ScalarType};

/// The deformation gradient of a cell under nodal displacements `u` (least-squares affine fit).
pub fn cell_deformation_gradient(mesh: &Mesh, cell: &Cell, u: &[[f64; 3]]) -> Matrix3<f64> {
    let n = cell.nodes();
    let k = n.len() as f64;
    let mut x0 = [0.0; 3];
    let mut x1 = [0.0; 3];
    for &i in n {
        let (p, d) = (mesh.points[i as usize], u[i as usize]);
        for ((a, b), (q, e)) in x0.iter_mut().zip(x1.iter_mut()).zip(p.iter().zip(d)) {
            *a += q / k;
            *b += (q + e) / k;
        }
    }
    let (mut a, mut b) = (Matrix3::zeros(), Matrix3::zeros());
    for &i in n {
        let (p, d) = (mesh.points[i as usize], u[i as usize]);
        let dx = nalgebra::Vector3::from_fn(|r, _| p[r] - x0[r]);
        let dy = nalgebra::Vector3::from_fn(|r, _| p[r] + d[r] - x1[r]);
        a += dy * dx.transpose();
        b += dx * dx.transpose();
    }
    a * b.try_inverse().unwrap_or_else(Matrix3::identity)
}

/// The von Mises equivalent of the Green–Lagrange strain of `f`.
pub fn von_mises_strain(f: &Matrix3<f64>) -> f64 {
    let e = (f.transpose() * f - Matrix3::identity()) * 0.5;
    let dev = e - Matrix3::identity() * (e.trace() / 3.0);
    (2.0 / 3.0 * dev.component_mul(&dev).sum()).sqrt()
}

/// The mesh with point data `displacement` (mm, 3 components) and `displacement_magnitude` (mm) and
/// cell data `von_mises_strain`.
pub fn attach_results(mesh: &Mesh, u: &[[f64; 3]]) -> Mesh {
    let mut out = mesh.clone();
    let flat: Vec<f64> = u.iter().flat_map(|d| d.iter().copied()).collect();
    let mag: Vec<f64> = u.iter().map(|d| dot(*d, *d).sqrt()).collect();
    let strain: Vec<f64> =
        mesh.cells.iter().map(|c| von_mises_strain(&cell_deformation_gradient(mesh, c, u))).collect();
    out.point_data.retain(|a| a.name != "displacement" && a.name != "displacement_magnitude");
    out.point_data.push(DataArray {
        name: "displacement".into(),
        components: 3,
        values: flat,
        stored: ScalarType::Float64,
        is_direction: false,
    });
    out.point_data.push(DataArray::scalars("displacement_magnitude", mag, ScalarType::Float64));
    out.set_cell_data(DataArray::scalars("von_mises_strain", strain, ScalarType::Float64));
    out
}

/// Summary figures of a displacement field.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct DisplacementSummary {
    /// Largest nodal displacement magnitude (mm).
    pub max_displacement_mm: f64,
    /// Its node (0-based).
    pub max_node: usize,
    /// That node's reference position (mm).
    pub max_at_mm: [f64; 3],
    /// That node's displacement (mm).
    pub max_vector_mm: [f64; 3],
    /// Mean displacement of the front part — nodes within the anterior third of the length along
    /// `anterior` and in the upper half along `superior` — as (anterior, superior, right) components (mm).
    pub front_mean_mm: [f64; 3],
    /// Mean displacement magnitude (mm) of the nodes right and left of the mid-sagittal plane.
    pub right_left_mean_mm: [f64; 2],
}

/// The summary of displacements `u` on `mesh` with anatomical `axes`.
pub fn summarize_displacement(mesh: &Mesh, u: &[[f64; 3]], axes: &Axes) -> DisplacementSummary {
    let mag = |d: [f64; 3]| dot(d, d).sqrt();
    let max_node = (0..u.len()).max_by(|&a, &b| mag(u[a]).total_cmp(&mag(u[b]))).unwrap_or(0);
    let right = axes.right();
    let range = |dir: [f64; 3]| {
        mesh.points.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), p| {
            let v = dot(*p, dir);
            (lo.min(v), hi.max(v))
        })
    };
    let (a_lo, a_hi) = range(axes.anterior);
    let (s_lo, s_hi) = range(axes.superior);
    let (r_lo, r_hi) = range(right);
    let r_mid = 0.5 * (r_lo + r_hi);
    let mut front = [0.0; 3];
    let mut n_front = 0usize;
    let mut sides = [(0.0, 0usize); 2];
    for (p, d) in mesh.points.iter().zip(u) {
        if dot(*p, axes.anterior) >= a_hi - (a_hi - a_lo) / 3.0
            && dot(*p, axes.superior) >= 0.5 * (s_lo + s_hi)
        {
            front[0] += dot(*d, axes.anterior);
            front[1] += dot(*d, axes.superior);
            front[2] += dot(*d, right);
            n_front += 1;
        }
        let side = dot(*p, right) - r_mid;
        if side != 0.0 {
            let s = &mut sides[usize::from(side < 0.0)];
            s.0 += mag(*d);
            s.1 += 1;
        }
    }
    let mean = |s: f64, n: usize| if n == 0 { 0.0 } else { s / n as f64 };
    DisplacementSummary {
        max_displacement_mm: u.get(max_node).map_or(0.0, |d| mag(*d)),
        max_node,
        max_at_mm: mesh.points.get(max_node).copied().unwrap_or([0.0; 3]),
        max_vector_mm: u.get(max_node).copied().unwrap_or([0.0; 3]),
        front_mean_mm: front.map(|v| mean(v, n_front)),
        right_left_mean_mm: [mean(sides[0].0, sides[0].1), mean(sides[1].0, sides[1].1)],
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mesh::CellKind;

    #[test]
    fn strain_of_a_stretched_tetrahedron_is_analytic() {
        let mesh = Mesh {
            points: vec![[0.0; 3], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
            cells: vec![Cell::new(CellKind::Tetra, &[0, 1, 2, 3]).unwrap()],
            ..Default::default()
        };
        // Stretch 1.2 along x: E = diag(0.22, 0, 0); deviator diag(2, −1, −1)·0.22/3.
        let u: Vec<[f64; 3]> = mesh.points.iter().map(|p| [0.2 * p[0], 0.0, 0.0]).collect();
        let f = cell_deformation_gradient(&mesh, &mesh.cells[0], &u);
        assert!((f[(0, 0)] - 1.2).abs() < 1e-12 && (f[(1, 1)] - 1.0).abs() < 1e-12);
        let want = (2.0f64 / 3.0 * (0.22f64 / 3.0).powi(2) * 6.0).sqrt();
        assert!((von_mises_strain(&f) - want).abs() < 1e-12, "{} vs {want}", von_mises_strain(&f));
        // A rigid rotation has no strain.
        let (c, s) = (0.3f64.cos(), 0.3f64.sin());
        let u: Vec<[f64; 3]> = mesh
            .points
            .iter()
            .map(|p| [c * p[0] - s * p[1] - p[0], s * p[0] + c * p[1] - p[1], 0.0])
            .collect();
        let f = cell_deformation_gradient(&mesh, &mesh.cells[0], &u);
        assert!(von_mises_strain(&f) < 1e-12);
        let r = attach_results(&mesh, &u);
        assert_eq!(
            r.point_data.iter().map(|a| a.name.as_str()).collect::<Vec<_>>(),
            ["displacement", "displacement_magnitude"]
        );
    }
}
