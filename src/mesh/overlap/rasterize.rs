//! Rasterising a mesh into a mask on a voxel grid (any spacing, origin and direction, LPS mm).
//!
//! A voxel is 1 when its centre lies inside (or on the boundary of, within a tolerance of 1e-9 voxel)
//! any cell, else 0. Each cell is split into tetrahedra by a rule that depends only on the cell's faces,
//! so neighbouring cells split their shared face the same way and leave no gaps or slivers even when a
//! quadrilateral face is not planar (strongly distorted hexahedra are normal in morphed meshes):
//! every quadrilateral face is fanned into 4 triangles around its centroid, every triangle face is
//! kept, and each face triangle is joined to the cell centroid. A hexahedron gives 24 tetrahedra, a
//! wedge 14, a pyramid 8, a tetrahedron itself.
//!
//! Work is binned by k-slab: each tetrahedron (in continuous voxel-index space, where the affine grid
//! map keeps it a tetrahedron) is listed in the slabs its bounding box crosses, then slabs are filled
//! in parallel. Memory is the mask plus the tetrahedra.

use rayon::prelude::*;

use crate::mesh::{CellKind, Mesh};
use crate::volume::{Geometry, Volume};

/// Inclusion tolerance in barycentric coordinates (voxel centres on a face count as inside).
const INSIDE_TOL: f64 = 1e-9;

/// Quadrilateral faces of a hexahedron (VTK node order).
const HEX_QUADS: [[usize; 4]; 6] =
    [[0, 3, 2, 1], [4, 5, 6, 7], [0, 1, 5, 4], [1, 2, 6, 5], [2, 3, 7, 6], [3, 0, 4, 7]];
/// Faces of a wedge: two triangles, three quadrilaterals.
const WEDGE_TRIS: [[usize; 3]; 2] = [[0, 1, 2], [3, 5, 4]];
const WEDGE_QUADS: [[usize; 4]; 3] = [[0, 3, 4, 1], [1, 4, 5, 2], [2, 5, 3, 0]];
/// Faces of a pyramid: the base quadrilateral and four triangles to the apex.
const PYRAMID_QUAD: [[usize; 4]; 1] = [[0, 3, 2, 1]];
const PYRAMID_TRIS: [[usize; 3]; 4] = [[0, 1, 4], [1, 2, 4], [2, 3, 4], [3, 0, 4]];

/// A mask (1 inside, 0 outside) of `mesh` on the grid `geometry`: a voxel is 1 when its centre is
/// inside any cell (see the module docs for how cells are split). Cells that refer to a missing node
/// or have a non-finite coordinate are skipped (run [`Mesh::validate`] first to catch them).
pub fn rasterize_mesh(mesh: &Mesh, geometry: &Geometry) -> Volume {
    let to_index = geometry.world_to_index_map();
    let tets: Vec<Tet> = mesh
        .cells
        .par_iter()
        .flat_map_iter(|cell| {
            let mut pts = [[0.0; 3]; 8];
            let nodes = cell.nodes();
            let mut ok = true;
            for (p, &n) in pts.iter_mut().zip(nodes) {
                match mesh.points.get(n as usize) {
                    Some(&w) if w.iter().all(|v| v.is_finite()) => *p = to_index.apply(w),
                    _ => ok = false,
                }
            }
            let mut out = Vec::new();
            if ok {
                split_cell(cell.kind, &pts[..nodes.len()], |t| {
                    if let Some(t) = Tet::new(t, geometry.shape) {
                        out.push(t);
                    }
                });
            }
            out
        })
        .collect();

    let [nx, ny, nz] = geometry.shape;
    let mut bins: Vec<Vec<u32>> = vec![Vec::new(); nz];
    for (ti, t) in tets.iter().enumerate() {
        for bin in &mut bins[t.lo[2]..=t.hi[2]] {
            bin.push(ti as u32);
        }
    }
    let mut vol = Volume::zeros(geometry.clone());
    vol.as_mut_slice().par_chunks_mut(nx * ny).zip(bins.par_iter()).enumerate().for_each(
        |(k, (slab, bin))| {
            for &ti in bin {
                let t = &tets[ti as usize];
                for j in t.lo[1]..=t.hi[1] {
                    for i in t.lo[0]..=t.hi[0] {
                        let cell = &mut slab[i + nx * j];
                        if *cell == 0.0 && t.contains([i as f64, j as f64, k as f64]) {
                            *cell = 1.0;
                        }
                    }
                }
            }
        },
    );
    vol
}

/// Split a cell (its node positions in kind order) into tetrahedra, calling `emit` for each.
fn split_cell(kind: CellKind, p: &[[f64; 3]], mut emit: impl FnMut([[f64; 3]; 4])) {
    if kind == CellKind::Tetra {
        if let [a, b, c, d] = *p {
            emit([a, b, c, d]);
        }
        return;
    }
    let (tris, quads): (&[[usize; 3]], &[[usize; 4]]) = match kind {
        CellKind::Hexahedron => (&[], &HEX_QUADS),
        CellKind::Wedge => (&WEDGE_TRIS, &WEDGE_QUADS),
        CellKind::Pyramid => (&PYRAMID_TRIS, &PYRAMID_QUAD),
        CellKind::Tetra => return,
    };
    if p.len() != kind.num_nodes() {
        return;
    }
    let centre = mean(p.iter());
    for t in tris {
        emit([p[t[0]], p[t[1]], p[t[2]], centre]);
    }
    for q in quads {
        let fc = mean(q.iter().map(|&n| &p[n]));
        for e in 0..4 {
            emit([p[q[e]], p[q[(e + 1) % 4]], fc, centre]);
        }
    }
}

fn mean<'a>(pts: impl Iterator<Item = &'a [f64; 3]>) -> [f64; 3] {
    let (mut s, mut n) = ([0.0; 3], 0.0);
    for p in pts {
        for a in 0..3 {
            s[a] += p[a];
        }
        n += 1.0;
    }
    [s[0] / n, s[1] / n, s[2] / n]
}

/// A tetrahedron in continuous voxel-index space, ready for point tests.
struct Tet {
    v0: [f64; 3],
    /// Inverse of the edge matrix `[v1−v0, v2−v0, v3−v0]` (rows), giving barycentric λ1..λ3.
    inv: [[f64; 3]; 3],
    /// Inclusive voxel index range covered by the bounding box, clamped to the grid.
    lo: [usize; 3],
    hi: [usize; 3],
}

impl Tet {
    /// `None` when degenerate (zero volume) or entirely outside the grid.
    fn new(v: [[f64; 3]; 4], shape: [usize; 3]) -> Option<Self> {
        if v.as_flattened().iter().any(|x| !x.is_finite()) {
            return None;
        }
        let e = |n: usize| [v[n][0] - v[0][0], v[n][1] - v[0][1], v[n][2] - v[0][2]];
        let m = nalgebra::Matrix3::from_columns(&[e(1).into(), e(2).into(), e(3).into()]);
        if m.determinant().abs() < 1e-12 {
            return None;
        }
        let inv = m.try_inverse()?;
        let mut lo = [0usize; 3];
        let mut hi = [0usize; 3];
        for a in 0..3 {
            let mn = v.iter().map(|p| p[a]).fold(f64::INFINITY, f64::min);
            let mx = v.iter().map(|p| p[a]).fold(f64::NEG_INFINITY, f64::max);
            let first = (mn - INSIDE_TOL).ceil().max(0.0);
            let last = (mx + INSIDE_TOL).floor().min(shape[a] as f64 - 1.0);
            if first > last {
                return None;
            }
            lo[a] = first as usize;
            hi[a] = last as usize;
        }
        let mut rows = [[0.0; 3]; 3];
        for (r, row) in rows.iter_mut().enumerate() {
            for (c, x) in row.iter_mut().enumerate() {
                *x = inv[(r, c)];
            }
        }
        Some(Self { v0: v[0], inv: rows, lo, hi })
    }

    #[inline]
    fn contains(&self, p: [f64; 3]) -> bool {
        let r = [p[0] - self.v0[0], p[1] - self.v0[1], p[2] - self.v0[2]];
        let l = |row: &[f64; 3]| row[0] * r[0] + row[1] * r[1] + row[2] * r[2];
        let (a, b, c) = (l(&self.inv[0]), l(&self.inv[1]), l(&self.inv[2]));
        a >= -INSIDE_TOL && b >= -INSIDE_TOL && c >= -INSIDE_TOL && a + b + c <= 1.0 + INSIDE_TOL
    }
}
