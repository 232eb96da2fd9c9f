//! The outer surface of a mesh: the faces that belong to exactly one cell, oriented outward (away
//! from their cell's centroid) and split into triangles. What an STL of the morphed mesh holds
//! (a viewer shows it as the subject's organ surface).

use std::collections::HashMap;

use super::Mesh;

/// One triangle (three points, counter-clockwise seen from outside).
pub type Triangle = [[f64; 3]; 3];

fn sub(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

fn cross(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
}

fn dot(a: [f64; 3], b: [f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

/// The outward triangles of the mesh's boundary faces (a quad gives two).
pub fn outer_triangles(mesh: &Mesh) -> Vec<Triangle> {
    // Each face by its sorted nodes → (count, the first cell's face in its own order, that cell).
    let mut faces: HashMap<Vec<u32>, (u32, Vec<u32>, usize)> = HashMap::new();
    for (ci, cell) in mesh.cells.iter().enumerate() {
        for f in cell.kind.faces() {
            let nodes: Vec<u32> = f.iter().map(|&i| cell.nodes()[i]).collect();
            let mut key = nodes.clone();
            key.sort_unstable();
            faces.entry(key).and_modify(|e| e.0 += 1).or_insert((1, nodes, ci));
        }
    }
    let mut boundary: Vec<(Vec<u32>, usize)> =
        faces.into_values().filter(|(n, _, _)| *n == 1).map(|(_, nodes, ci)| (nodes, ci)).collect();
    // A stable order (the map's is not): by the face's nodes.
    boundary.sort_unstable();
    let p = |i: u32| mesh.points[i as usize];
    let mut out = Vec::with_capacity(boundary.len() * 2);
    for (mut nodes, ci) in boundary {
        let cell = &mesh.cells[ci];
        let n = cell.nodes().len() as f64;
        let centroid = cell.nodes().iter().fold([0.0; 3], |c, &i| {
            let q = p(i);
            [c[0] + q[0] / n, c[1] + q[1] / n, c[2] + q[2] / n]
        });
        // Newell's normal of the (possibly non-planar) face, and its centre.
        let mut normal = [0.0; 3];
        let mut centre = [0.0; 3];
        for (k, &a) in nodes.iter().enumerate() {
            let (pa, pb) = (p(a), p(nodes[(k + 1) % nodes.len()]));
            let c = cross(pa, pb);
            normal = [normal[0] + c[0], normal[1] + c[1], normal[2] + c[2]];
            centre = [0, 1, 2].map(|r| centre[r] + pa[r] / nodes.len() as f64);
        }
        if dot(normal, sub(centre, centroid)) < 0.0 {
            nodes.reverse();
        }
        for k in 1..nodes.len() - 1 {
            out.push([p(nodes[0]), p(nodes[k]), p(nodes[k + 1])]);
        }
    }
    out
}

/// The area of a triangle.
pub fn area(t: &Triangle) -> f64 {
    let c = cross(sub(t[1], t[0]), sub(t[2], t[0]));
    0.5 * dot(c, c).sqrt()
}

/// The volume a closed, outward-oriented triangle surface encloses (divergence theorem; negative
/// when the triangles face inward).
pub fn enclosed_volume(triangles: &[Triangle]) -> f64 {
    triangles.iter().map(|t| dot(t[0], cross(t[1], t[2])) / 6.0).sum()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mesh::{Cell, CellKind};

    fn mesh(points: Vec<[f64; 3]>, cells: Vec<Cell>) -> Mesh {
        Mesh { points, cells, ..Default::default() }
    }

    #[test]
    fn two_unit_cubes_have_ten_outer_quads_facing_out() {
        // Two hexahedra sharing a face: 10 outer quads (the shared one is inside), 20 triangles,
        // area 10, volume 2; one cube's nodes in a mirrored order must face out all the same.
        let mut points = Vec::new();
        for x in 0..3 {
            for y in 0..2 {
                for z in 0..2 {
                    points.push([x as f64, y as f64, z as f64]);
                }
            }
        }
        let id = |x: u32, y: u32, z: u32| x * 4 + y * 2 + z;
        let hex = |x: u32| {
            Cell::new(
                CellKind::Hexahedron,
                &[
                    id(x, 0, 0),
                    id(x + 1, 0, 0),
                    id(x + 1, 1, 0),
                    id(x, 1, 0),
                    id(x, 0, 1),
                    id(x + 1, 0, 1),
                    id(x + 1, 1, 1),
                    id(x, 1, 1),
                ],
            )
            .unwrap()
        };
        let mirrored = Cell::new(
            CellKind::Hexahedron,
            &[
                id(2, 0, 0),
                id(1, 0, 0),
                id(1, 1, 0),
                id(2, 1, 0),
                id(2, 0, 1),
                id(1, 0, 1),
                id(1, 1, 1),
                id(2, 1, 1),
            ],
        )
        .unwrap();
        for cells in [vec![hex(0), hex(1)], vec![hex(0), mirrored]] {
            let t = outer_triangles(&mesh(points.clone(), cells));
            assert_eq!(t.len(), 20);
            assert!((t.iter().map(area).sum::<f64>() - 10.0).abs() < 1e-12);
            assert!((enclosed_volume(&t) - 2.0).abs() < 1e-12, "{}", enclosed_volume(&t));
        }
    }

    #[test]
    fn a_tetrahedron_is_its_own_surface() {
        let points = vec![[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
        let t = outer_triangles(&mesh(points, vec![Cell::new(CellKind::Tetra, &[0, 1, 2, 3]).unwrap()]));
        assert_eq!(t.len(), 4);
        assert!((enclosed_volume(&t) - 1.0 / 6.0).abs() < 1e-12);
    }
}
