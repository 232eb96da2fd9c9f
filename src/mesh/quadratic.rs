//! Quadratic (serendipity) counterparts of the linear cells: one midside node on every edge, at the
//! edge's midpoint (straight edges, so the geometry is the linear mesh's), shared by the cells that
//! share the edge. The node order of each quadratic cell is Abaqus' (and CalculiX's), which is the
//! order of the corner nodes as the cells hold them followed by the midside nodes in the edge order
//! of [`QUADRATIC_EDGES`]:
//!
//! | linear | quadratic | midside nodes (corners, 0-based) |
//! |---|---|---|
//! | tetrahedron | 10 nodes (`C3D10`) | 0-1, 1-2, 2-0, 0-3, 1-3, 2-3 |
//! | wedge | 15 nodes (`C3D15`) | 0-1, 1-2, 2-0, 3-4, 4-5, 5-3, 0-3, 1-4, 2-5 |
//! | hexahedron | 20 nodes (`C3D20`) | 0-1, 1-2, 2-3, 3-0, 4-5, 5-6, 6-7, 7-4, 0-4, 1-5, 2-6, 3-7 |
//! | pyramid | collapsed 20-node hexahedron | corners `0, 1, 2, 3, 4, 4, 4, 4`, the hexahedron's edges, the apex for the collapsed top edges |
//!
//! Quadratic elements are what a quasi-incompressible solid needs: the fully integrated linear
//! elements lock volumetrically (see [`crate::fe::calculix`]).

use std::collections::HashMap;

use super::{CellKind, Mesh};

const TETRA_EDGES: [(usize, usize); 6] = [(0, 1), (1, 2), (2, 0), (0, 3), (1, 3), (2, 3)];
const WEDGE_EDGES: [(usize, usize); 9] =
    [(0, 1), (1, 2), (2, 0), (3, 4), (4, 5), (5, 3), (0, 3), (1, 4), (2, 5)];
const HEX_EDGES: [(usize, usize); 12] =
    [(0, 1), (1, 2), (2, 3), (3, 0), (4, 5), (5, 6), (6, 7), (7, 4), (0, 4), (1, 5), (2, 6), (3, 7)];

/// The edges (pairs of positions in the corner list) whose midside nodes follow the corners.
pub const fn quadratic_edges(kind: CellKind) -> &'static [(usize, usize)] {
    match kind {
        CellKind::Tetra => &TETRA_EDGES,
        CellKind::Wedge => &WEDGE_EDGES,
        CellKind::Hexahedron | CellKind::Pyramid => &HEX_EDGES,
    }
}

/// A pyramid's nodes as a hexahedron whose top face is collapsed onto the apex: `0, 1, 2, 3, 4, 4, 4, 4`
/// (for solvers without a pyramid element, linear or quadratic).
pub fn collapsed_pyramid(nodes: &[u32]) -> [u32; 8] {
    [nodes[0], nodes[1], nodes[2], nodes[3], nodes[4], nodes[4], nodes[4], nodes[4]]
}

/// The corner list of a cell as its quadratic element takes it: the cell's nodes, a pyramid's
/// collapsed ([`collapsed_pyramid`]).
fn corners(kind: CellKind, nodes: &[u32]) -> Vec<u32> {
    match kind {
        CellKind::Pyramid => collapsed_pyramid(nodes).to_vec(),
        _ => nodes.to_vec(),
    }
}

/// A mesh's quadratic elements.
#[derive(Debug, Clone, PartialEq)]
pub struct QuadraticCells {
    /// The corner pair of each midside node; midside node `k` is node `mesh.points.len() + k`.
    pub midside: Vec<(u32, u32)>,
    /// The node list of each cell (in the mesh's cell order): corners, then midside nodes.
    pub cells: Vec<Vec<u32>>,
}

impl QuadraticCells {
    /// The quadratic elements of `mesh`, midside nodes numbered in the order the cells first use
    /// their edges.
    pub fn of(mesh: &Mesh) -> Self {
        let base = mesh.points.len() as u32;
        let mut index: HashMap<(u32, u32), u32> = HashMap::new();
        let mut midside = Vec::new();
        let cells = mesh
            .cells
            .iter()
            .map(|c| {
                let mut nodes = corners(c.kind, c.nodes());
                for &(a, b) in quadratic_edges(c.kind) {
                    let (p, q) = (nodes[a], nodes[b]);
                    let m = if p == q {
                        p
                    } else {
                        let key = (p.min(q), p.max(q));
                        *index.entry(key).or_insert_with(|| {
                            midside.push(key);
                            base + midside.len() as u32 - 1
                        })
                    };
                    nodes.push(m);
                }
                nodes
            })
            .collect();
        Self { midside, cells }
    }

    /// The midside node positions (mm), in midside order.
    pub fn midside_points(&self, mesh: &Mesh) -> Vec<[f64; 3]> {
        self.midside
            .iter()
            .map(|&(a, b)| {
                let (p, q) = (mesh.points[a as usize], mesh.points[b as usize]);
                [0.5 * (p[0] + q[0]), 0.5 * (p[1] + q[1]), 0.5 * (p[2] + q[2])]
            })
            .collect()
    }

    /// A node set (ascending 0-based corner nodes) with the midside nodes of the edges whose two ends
    /// are both in it: a fixed face stays fixed along its edges.
    pub fn extend_node_set(&self, mesh: &Mesh, set: &[u32]) -> Vec<u32> {
        let mut member = vec![false; mesh.points.len()];
        for &n in set {
            if let Some(m) = member.get_mut(n as usize) {
                *m = true;
            }
        }
        let base = mesh.points.len() as u32;
        let mut out = set.to_vec();
        out.extend(
            self.midside
                .iter()
                .enumerate()
                .filter(|(_, &(a, b))| member[a as usize] && member[b as usize])
                .map(|(k, _)| base + k as u32),
        );
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mesh::Cell;

    #[test]
    fn shared_edges_share_midside_nodes_and_pyramids_collapse() {
        // Two hexahedra sharing a face: 12 + 12 − 4 = 20 edges.
        let m = Mesh::hex_box([2, 1, 1], [1.0; 3]);
        let q = QuadraticCells::of(&m);
        assert_eq!(q.midside.len(), 20);
        assert!(q.cells.iter().all(|c| c.len() == 20));
        let pts = q.midside_points(&m);
        // The first midside node is the midpoint of the first cell's edge 0-1.
        let (a, b) = (m.points[m.cells[0].nodes()[0] as usize], m.points[m.cells[0].nodes()[1] as usize]);
        assert_eq!(pts[0], [0.5 * (a[0] + b[0]), 0.5 * (a[1] + b[1]), 0.5 * (a[2] + b[2])]);
        assert_eq!(q.cells[0][8], m.points.len() as u32);
        // The bottom face (z = 0) of both cells: 6 corners, 7 edges.
        let bottom: Vec<u32> =
            (0..m.points.len() as u32).filter(|&n| m.points[n as usize][2] == 0.0).collect();
        assert_eq!(q.extend_node_set(&m, &bottom).len(), 6 + 7);

        let p = Mesh {
            points: vec![[0.0; 3], [1.0, 0.0, 0.0], [1.0, 1.0, 0.0], [0.0, 1.0, 0.0], [0.5, 0.5, 1.0]],
            cells: vec![Cell::new(CellKind::Pyramid, &[0, 1, 2, 3, 4]).unwrap()],
            ..Default::default()
        };
        let q = QuadraticCells::of(&p);
        // 4 base edges and 4 slanted edges; the 4 collapsed top edges are the apex.
        assert_eq!(q.midside.len(), 8);
        assert_eq!(&q.cells[0][..8], &[0, 1, 2, 3, 4, 4, 4, 4]);
        assert_eq!(&q.cells[0][12..16], &[4, 4, 4, 4]);
        assert_eq!(q.midside[q.cells[0][16] as usize - 5], (0, 4));
    }
}
