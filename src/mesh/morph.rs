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
