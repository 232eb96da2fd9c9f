//! The fixed node sets of the tongue model, derived from the mesh geometry (paper: "the nodes located
//! in the front (which should be in contact with the mandible) and at the bottom of the tongue are
//! fixed").
//!
//! The rule, on the boundary surface (faces of exactly one cell), with each boundary node's outward
//! normal `n` (the area-weighted sum of its boundary faces' unit normals, each oriented away from its
//! cell's centroid) and its height `h` above the lowest node along [`Axes::superior`], `H` the mesh's
//! height:
//!
//! - [`MANDIBLE`]: `n · anterior ≥ cos 60°` and `h ≤ 0.5 H` — the front-facing lower surface, where the
//!   genioglossus and geniohyoid insert on the mandible;
//! - [`BASE`]: `n · (−superior) ≥ cos 60°` and `h ≤ 0.2 H` — the bottom.
//!
//! On the atlas of `assets/tongue` this gives 86 mandible nodes, which contain all 59 of ArtiSynth's
//! jaw-attachment nodes (`jaw`), and 89 base nodes, 40 of ArtiSynth's 56 hyoid-attachment nodes
//! among them; the two sets share 3 nodes (172 fixed in all). The sets are computed once on the
//! atlas and then carried by node index through morphing, like every node set.

use std::collections::HashMap;

use super::{cell_centroid, cross, dot, sub, unit, Axes};
use crate::mesh::Mesh;

/// Name of the mandible-contact node set.
pub const MANDIBLE: &str = "mandible";
/// Name of the base (bottom) node set.
pub const BASE: &str = "base";

/// The thresholds of the rule in the module documentation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BoundaryParams {
    /// Least cosine between a node's outward normal and the facing direction (0.5 = within 60°).
    pub facing_cos: f64,
    /// Mandible nodes lie at most this fraction of the height above the lowest node.
    pub mandible_height_fraction: f64,
    /// Base nodes lie at most this fraction of the height above the lowest node.
    pub base_height_fraction: f64,
}

impl Default for BoundaryParams {
    fn default() -> Self {
        Self { facing_cos: 0.5, mandible_height_fraction: 0.5, base_height_fraction: 0.2 }
    }
}

/// The outward normal (area-weighted, unnormalised) of every boundary node; other nodes are absent.
pub fn boundary_normals(mesh: &Mesh) -> HashMap<u32, [f64; 3]> {
    // Sorted node list of a face -> (count, area vector pointing away from its first cell).
    let mut seen: HashMap<Vec<u32>, (u32, Vec<u32>, [f64; 3])> = HashMap::new();
    for cell in &mesh.cells {
        let c = cell_centroid(mesh, cell);
        for f in cell.kind.faces() {
            let nodes: Vec<u32> = f.iter().map(|&i| cell.nodes()[i]).collect();
            let p: Vec<[f64; 3]> = nodes.iter().map(|&n| mesh.points[n as usize]).collect();
            let mut a = if p.len() == 4 {
                cross(sub(p[2], p[0]), sub(p[3], p[1]))
            } else {
                cross(sub(p[1], p[0]), sub(p[2], p[0]))
            };
            let fc = p.iter().fold([0.0; 3], |s, q| [s[0] + q[0], s[1] + q[1], s[2] + q[2]]);
            let fc = fc.map(|v| v / p.len() as f64);
            if dot(a, sub(fc, c)) < 0.0 {
                a = a.map(|v| -v);
            }
            let mut key = nodes.clone();
            key.sort_unstable();
            seen.entry(key).and_modify(|e| e.0 += 1).or_insert((1, nodes, a));
        }
    }
    let mut out: HashMap<u32, [f64; 3]> = HashMap::new();
    for (count, nodes, a) in seen.into_values() {
        if count != 1 {
            continue;
        }
        let Some(u) = unit(a) else { continue };
        let w = dot(a, a).sqrt();
        for n in nodes {
            let e = out.entry(n).or_insert([0.0; 3]);
            for (x, v) in e.iter_mut().zip(u) {
                *x += w * v;
            }
        }
    }
    out
}

/// The mandible-contact and base node sets (0-based, ascending) by the rule of the module documentation.
pub fn fixed_node_sets(mesh: &Mesh, axes: &Axes, p: &BoundaryParams) -> (Vec<u32>, Vec<u32>) {
    let heights: Vec<f64> = mesh.points.iter().map(|q| dot(*q, axes.superior)).collect();
    let lo = heights.iter().copied().fold(f64::INFINITY, f64::min);
    let hi = heights.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    let h = hi - lo;
    let down = axes.superior.map(|v| -v);
    let (mut mandible, mut base) = (Vec::new(), Vec::new());
    for (n, normal) in boundary_normals(mesh) {
        let Some(u) = unit(normal) else { continue };
        let z = heights[n as usize] - lo;
        if dot(u, axes.anterior) >= p.facing_cos && z <= p.mandible_height_fraction * h {
            mandible.push(n);
        }
        if dot(u, down) >= p.facing_cos && z <= p.base_height_fraction * h {
            base.push(n);
        }
    }
    mandible.sort_unstable();
    base.sort_unstable();
    (mandible, base)
}

/// Add the [`MANDIBLE`] and [`BASE`] node sets to a mesh that has neither (an atlas); a mesh that has
/// them (a morphed atlas) keeps its own. Returns whether they were derived here.
pub fn ensure_fixed_node_sets(mesh: &mut Mesh, axes: &Axes, p: &BoundaryParams) -> bool {
    if mesh.node_sets.contains_key(MANDIBLE) || mesh.node_sets.contains_key(BASE) {
        return false;
    }
    let (m, b) = fixed_node_sets(mesh, axes, p);
    mesh.node_sets.insert(MANDIBLE.to_string(), m);
    mesh.node_sets.insert(BASE.to_string(), b);
    true
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A 2×2×2 block of unit hexahedra: 27 nodes, 26 on the boundary.
    fn block() -> Mesh {
        Mesh::hex_box([2, 2, 2], [1.0; 3])
    }

    #[test]
    fn a_block_has_its_front_lower_half_and_bottom_fixed() {
        let m = block();
        let normals = boundary_normals(&m);
        assert_eq!(normals.len(), 26);
        assert!(!normals.contains_key(&13), "the centre node is interior");
        // The middle of the bottom face: normal straight down.
        let u = unit(normals[&4]).unwrap();
        assert!((u[2] + 1.0).abs() < 1e-12, "{u:?}");
        let (mandible, base) = fixed_node_sets(&m, &Axes::default(), &BoundaryParams::default());
        // Front = x = 0 (anterior −x), at most half the height: the face's nodes at z 0 and 1; corner
        // and edge normals are 54.7° and 45° from −x, within the 60° of the rule.
        assert_eq!(mandible, vec![0, 3, 6, 9, 12, 15]);
        // Bottom nodes (z = 0): all 9.
        assert_eq!(base, (0..9).collect::<Vec<u32>>());
    }
}
