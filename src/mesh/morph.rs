//! Mesh morphing (paper "Mesh Morphing"; DESIGN §4): move every node of a linear FE mesh through a
//! point map, keeping connectivity, node and element sets and all point/cell data; direction fields
//! (muscle fibres, arrays with [`DataArray::is_direction`]) are pushed forward with the deformation
//! gradient `F = ∂map/∂x` and renormalised.
//!
//! The atlas mesh lives in atlas space and the registration's `T` maps subject → atlas, so the map
//! given here is `T⁻¹` (atlas LPS mm → subject LPS mm), which the registration implements as a
//! [`PointMap`]. Any closure `Fn([f64; 3]) -> [f64; 3]` can be used through [`FnMap`].
//!
//! ```
//! use atlasmorph::mesh::morph::{morph, FnMap};
//! use atlasmorph::mesh::{Cell, CellKind, Mesh};
//! let mesh = Mesh {
//!     points: vec![[0.0; 3], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
//!     cells: vec![Cell::new(CellKind::Tetra, &[0, 1, 2, 3]).unwrap()],
//!     ..Default::default()
//! };
//! let moved = morph(&mesh, &FnMap(|p: [f64; 3]| [p[0] + 10.0, p[1], 2.0 * p[2]]));
//! assert_eq!(moved.points[3], [10.0, 0.0, 2.0]);
//! assert_eq!(moved.cells, mesh.cells);
//! ```

use rayon::prelude::*;

use super::{DataArray, Mesh};

/// Step (mm) of the default central-difference Jacobian: `∂f/∂x_a ≈ (f(p + h e_a) − f(p − h e_a)) / 2h`.
///
/// 0.1 mm is far below the finest B-spline control spacing (≥ ~1 mm), so the truncation error
/// (∝ h²/δ²) stays around 1e-3 relative or less, and far above the residual of a converged
/// point-by-point inverse (≪ 1e-6 mm), so that residual does not show up as noise in F. The result
/// is exact (to rounding) for affine maps. Maps that know their Jacobian should override it.
pub const JACOBIAN_STEP_MM: f64 = 0.1;

/// A map of LPS points (mm) to LPS points (mm), e.g. the inverse registration transform.
pub trait PointMap: Sync {
    /// The image of point `p` (LPS mm).
    fn apply(&self, p: [f64; 3]) -> [f64; 3];

    /// The deformation gradient at `p`: `jacobian(p)[r][c] = ∂apply(p)_r / ∂p_c` (dimensionless).
    /// Default: central differences with step [`JACOBIAN_STEP_MM`].
    fn jacobian(&self, p: [f64; 3]) -> [[f64; 3]; 3] {
        let h = JACOBIAN_STEP_MM;
        let mut j = [[0.0; 3]; 3];
        for c in 0..3 {
            let (mut fwd, mut bwd) = (p, p);
            fwd[c] += h;
            bwd[c] -= h;
            let (a, b) = (self.apply(fwd), self.apply(bwd));
            for (r, row) in j.iter_mut().enumerate() {
                row[c] = (a[r] - b[r]) / (2.0 * h);
            }
        }
        j
    }
}

/// A [`PointMap`] from a closure (LPS mm → LPS mm); its Jacobian is the central-difference default.
#[derive(Debug, Clone, Copy)]
pub struct FnMap<F>(pub F);

impl<F> PointMap for FnMap<F>
where
    F: Fn([f64; 3]) -> [f64; 3] + Sync,
{
    fn apply(&self, p: [f64; 3]) -> [f64; 3] {
        (self.0)(p)
    }
}

/// The mesh moved by `map`: every node `x` goes to `map.apply(x)`; cells, sets, scalar and vector data
/// are copied unchanged; polyline vertices are moved too.
///
/// Direction arrays (`is_direction`, 3 components) are pushed forward, `v ↦ F·v / |F·v|`, with F the
/// Jacobian of `map` at the node's original position (point data), at the cell's node centroid (cell
/// data) or at the polyline's vertex centroid (polyline data). A vector that F maps to zero or to a
/// non-finite value is kept as it was; a direction array with other than 3 components is copied
/// unchanged. Cells that refer to a missing node keep their directions unchanged (run
/// [`Mesh::validate`] first to catch them).
pub fn morph(mesh: &Mesh, map: &impl PointMap) -> Mesh {
    let points: Vec<[f64; 3]> = mesh.points.par_iter().map(|&p| map.apply(p)).collect();
    let point_data =
        mesh.point_data.iter().map(|a| push_forward(a, map, |i| mesh.points.get(i).copied())).collect();
    let cell_data = mesh
        .cell_data
        .iter()
        .map(|a| {
            push_forward(a, map, |c| {
                let cell = mesh.cells.get(c)?;
                let pts: Option<Vec<[f64; 3]>> =
                    cell.nodes().iter().map(|&n| mesh.points.get(n as usize).copied()).collect();
                centroid(&pts?)
            })
        })
        .collect();
    let polylines = mesh.polylines.as_ref().map(|pl| {
        let mut out = pl.clone();
        out.points = pl.points.par_iter().map(|&p| map.apply(p)).collect();
        out.line_data = pl
            .line_data
            .iter()
            .map(|a| {
                push_forward(a, map, |l| {
                    let pts: Option<Vec<[f64; 3]>> =
                        pl.lines.get(l)?.iter().map(|&n| pl.points.get(n as usize).copied()).collect();
                    centroid(&pts?)
                })
            })
            .collect();
        out
    });
    Mesh {
        points,
        cells: mesh.cells.clone(),
        point_data,
        cell_data,
        node_sets: mesh.node_sets.clone(),
        element_sets: mesh.element_sets.clone(),
        polylines,
    }
}

/// Copy an array; a 3-component direction array has tuple `t` mapped by F at `where_(t)` (atlas mm).
fn push_forward<M, W>(a: &DataArray, map: &M, where_: W) -> DataArray
where
    M: PointMap + ?Sized,
    W: Fn(usize) -> Option<[f64; 3]> + Sync,
{
    if !a.is_direction || a.components != 3 {
        return a.clone();
    }
    let mut out = a.clone();
    out.values.par_chunks_exact_mut(3).enumerate().for_each(|(t, v)| {
        let Some(p) = where_(t) else { return };
        let f = map.jacobian(p);
        let w: [f64; 3] = std::array::from_fn(|r| f[r][0] * v[0] + f[r][1] * v[1] + f[r][2] * v[2]);
        let n = (w[0] * w[0] + w[1] * w[1] + w[2] * w[2]).sqrt();
        if n > 0.0 && n.is_finite() {
            for (x, y) in v.iter_mut().zip(w) {
                *x = y / n;
            }
        }
    });
    out
}

fn centroid(pts: &[[f64; 3]]) -> Option<[f64; 3]> {
    if pts.is_empty() {
        return None;
    }
    let n = pts.len() as f64;
    let s = pts.iter().fold([0.0; 3], |s, p| [s[0] + p[0], s[1] + p[1], s[2] + p[2]]);
    Some([s[0] / n, s[1] / n, s[2] / n])
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mesh::{Cell, CellKind, Polylines, ScalarType};

    /// A smooth non-linear map with a known Jacobian.
    fn curved(p: [f64; 3]) -> [f64; 3] {
        [p[0] + 0.05 * p[1] * p[1], 2.0 * p[1] + (0.1 * p[2]).sin(), p[2] - 0.02 * p[0] * p[1]]
    }

    fn curved_jacobian(p: [f64; 3]) -> [[f64; 3]; 3] {
        [[1.0, 0.1 * p[1], 0.0], [0.0, 2.0, 0.1 * (0.1 * p[2]).cos()], [-0.02 * p[1], -0.02 * p[0], 1.0]]
    }

    #[test]
    fn the_default_jacobian_is_the_analytic_one() {
        // Central differences with h = 0.1 mm: exact for the quadratic and bilinear terms, an error
        // of h²/6 · 0.1³ = 1.67e-6 for the sine term (measured 1.67e-6 at z = 0); anything else (a
        // sign, a missing 2h, another step) is off by far more than the 1e-5 allowed.
        for p in [[0.0, 0.0, 0.0], [3.0, -7.0, 11.0], [-20.0, 5.5, -2.5]] {
            let (j, want) = (FnMap(curved).jacobian(p), curved_jacobian(p));
            for r in 0..3 {
                for c in 0..3 {
                    assert!(
                        (j[r][c] - want[r][c]).abs() < 1e-5,
                        "at {p:?}: J[{r}][{c}] = {} ≠ {}",
                        j[r][c],
                        want[r][c]
                    );
                }
            }
        }
    }

    fn direction(name: &str, values: Vec<f64>) -> DataArray {
        DataArray {
            components: 3,
            is_direction: true,
            ..DataArray::scalars(name, values, ScalarType::Float64)
        }
    }

    fn unit(v: [f64; 3]) -> [f64; 3] {
        let n = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
        [v[0] / n, v[1] / n, v[2] / n]
    }

    fn pushed(p: [f64; 3], v: [f64; 3]) -> [f64; 3] {
        let f = curved_jacobian(p);
        unit(std::array::from_fn(|r| f[r][0] * v[0] + f[r][1] * v[1] + f[r][2] * v[2]))
    }

    /// Within the central differences' 1.67e-6 (see above) and far from any other direction.
    fn close(a: &[f64], b: &[f64]) -> bool {
        a.len() == b.len() && a.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-5)
    }

    fn tetra_mesh() -> Mesh {
        let points =
            vec![[1.0, 2.0, 3.0], [4.0, 2.0, 3.0], [1.0, 5.0, 3.0], [1.0, 2.0, 9.0], [7.0, 7.0, 7.0]];
        let mut m = Mesh {
            points,
            cells: vec![
                Cell::new(CellKind::Tetra, &[0, 1, 2, 3]).unwrap(),
                Cell::new(CellKind::Tetra, &[1, 2, 3, 4]).unwrap(),
            ],
            ..Default::default()
        };
        m.node_sets.insert("base".into(), vec![0, 1]);
        m.element_sets.insert("GGP_R".into(), vec![1]);
        m.point_data.push(direction(
            "node_fibre",
            [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [0.6, 0.8, 0.0], [0.0, 0.0, 0.0]].concat(),
        ));
        m.point_data.push(DataArray::scalars("id", vec![0.0, 1.0, 2.0, 3.0, 4.0], ScalarType::Int32));
        m.cell_data.push(direction("fibre", [[0.0, 1.0, 0.0], [0.0, 0.0, 1.0]].concat()));
        m.cell_data.push(DataArray {
            components: 3,
            ..DataArray::scalars("offset", vec![1.0, 1.0, 1.0, 2.0, 2.0, 2.0], ScalarType::Float64)
        });
        m.polylines = Some(Polylines {
            points: vec![[0.0, 1.0, 2.0], [2.0, 3.0, 4.0], [10.0, -4.0, 6.0]],
            lines: vec![vec![0, 1, 2]],
            line_data: vec![direction("line_fibre", vec![1.0, 0.0, 0.0])],
        });
        m
    }

    #[test]
    fn morph_moves_points_and_pushes_directions_forward_where_they_live() {
        let m = tetra_mesh();
        let out = morph(&m, &FnMap(curved));
        for (a, b) in m.points.iter().zip(&out.points) {
            assert_eq!(*b, curved(*a));
        }
        assert_eq!(
            (&out.cells, &out.node_sets, &out.element_sets),
            (&m.cells, &m.node_sets, &m.element_sets)
        );
        // Point directions: F at each node's atlas position; a vector F maps to zero (here the zero
        // vector) is kept as it was.
        let nf = &out.point_data[0];
        for (i, v) in m.point_data[0].values.chunks(3).enumerate().take(4) {
            let want = pushed(m.points[i], [v[0], v[1], v[2]]);
            assert!(
                close(&nf.values[3 * i..3 * i + 3], &want),
                "node {i}: {:?} ≠ {want:?}",
                &nf.values[3 * i..3 * i + 3]
            );
        }
        assert_eq!(&nf.values[12..15], &[0.0, 0.0, 0.0]);
        // Scalars and vectors that are not directions are copied.
        assert_eq!(out.point_data[1], m.point_data[1]);
        assert_eq!(out.cell_data[1], m.cell_data[1]);
        // Cell directions: F at the cell's node centroid (F varies over the mesh, so another point
        // would give another direction).
        let c1 = centroid(&[m.points[1], m.points[2], m.points[3], m.points[4]]).unwrap();
        assert_eq!(c1, [3.25, 4.0, 5.5]);
        let want = pushed(c1, [0.0, 0.0, 1.0]);
        assert!(
            close(&out.cell_data[0].values[3..6], &want),
            "{:?} ≠ {want:?}",
            &out.cell_data[0].values[3..6]
        );
        let at_node = pushed(m.points[1], [0.0, 0.0, 1.0]);
        assert!(!close(&at_node, &want), "the test cannot tell the centroid from a node");
        let c0 = centroid(&m.points[..4]).unwrap();
        assert!(close(&out.cell_data[0].values[..3], &pushed(c0, [0.0, 1.0, 0.0])));
        // Polylines: vertices moved, line directions at the vertex centroid [4, 0, 4].
        let pl = out.polylines.as_ref().unwrap();
        let src = m.polylines.as_ref().unwrap();
        assert_eq!(pl.points, src.points.iter().map(|&p| curved(p)).collect::<Vec<_>>());
        assert_eq!(pl.lines, src.lines);
        let want = pushed([4.0, 0.0, 4.0], [1.0, 0.0, 0.0]);
        assert!(close(&pl.line_data[0].values, &want), "{:?} ≠ {want:?}", pl.line_data[0].values);
    }

    #[test]
    fn directions_without_three_components_or_a_position_are_kept() {
        let mut m = tetra_mesh();
        m.cell_data[0].components = 2; // not a 3-vector: copied as it is
        m.cell_data[0].values.truncate(4);
        m.cells.push(Cell::new(CellKind::Tetra, &[0, 1, 2, 99]).unwrap()); // refers to a missing node
        m.cell_data.push(direction("fibre3", [[0.0, 1.0, 0.0], [0.0, 1.0, 0.0], [0.0, 1.0, 0.0]].concat()));
        let out = morph(&m, &FnMap(curved));
        assert_eq!(out.cell_data[0], m.cell_data[0]);
        let f = &out.cell_data[2].values;
        assert_eq!(&f[6..9], &[0.0, 1.0, 0.0], "a cell with a missing node keeps its direction");
        assert!(!close(&f[..3], &[0.0, 1.0, 0.0]), "the others are pushed forward");
        assert_eq!(centroid(&[]), None);
    }
}
