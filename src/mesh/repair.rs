//! Post-morph repair: when morphing leaves irregular elements (a corner detJ ≤ 0, DESIGN §5), move
//! as few nodes as possible, each by as little as possible, until every element is regular.
//!
//! Method. Each element gets a scale-free regularity `m_e = min corner detJ / L̄³` (L̄ its mean edge
//! length; `m_e > 0` exactly when the element is regular; 1 for the unit cube, 0.71 for the regular
//! tetrahedron). For every irregular element, each of its nodes is tried in turn: a compass search
//! (14 directions, halving steps) moves the node inside a ball of radius `max_move_fraction × its
//! shortest incident edge` (measured before repair) to improve, lexicographically, (fewer irregular
//! incident elements, larger min `m_e` over the incident elements); the move is then shrunk back
//! towards the start by bisection to the shortest one that still meets the goal (all incident
//! elements regular with `min m_e ≥ min(target_regularity, what the regular ones had)`). The node
//! whose move meets the goal with the shortest distance is moved; if none can, the best improving
//! move is kept and the next sweep continues from there. Sweeps repeat until no element is
//! irregular, nothing improves, or `max_sweeps` is reached. The final count is recomputed from
//! scratch, so a failure is always reported (`repaired = false`, `irregular_after > 0`).

use serde::{Deserialize, Serialize};

use super::quality::{
    hexahedron_corner_jacobians, pyramid_corner_jacobians, tetra_jacobian, wedge_corner_jacobians,
    HEXAHEDRON_EDGES, PYRAMID_EDGES, TETRA_EDGES, WEDGE_EDGES,
};
use super::{Cell, CellKind, Mesh, MeshError};

/// Parameters of [`repair`].
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct RepairParams {
    /// Largest distance a node may move from its morphed position, as a fraction of its shortest
    /// incident edge (measured before repair). Default 0.3.
    pub max_move_fraction: f64,
    /// Number of sweeps over the irregular elements. Default 10.
    pub max_sweeps: usize,
    /// Regularity `min detJ / L̄³` an element around a moved node should reach (a margin against
    /// round-off; limited to what the node's already-regular neighbours had). Default 0.01.
    pub target_regularity: f64,
}

impl Default for RepairParams {
    fn default() -> Self {
        Self { max_move_fraction: 0.3, max_sweeps: 10, target_regularity: 0.01 }
    }
}

/// What [`repair`] did.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct RepairReport {
    /// Irregular elements before repair.
    pub irregular_before: usize,
    /// Irregular elements after repair (recounted from scratch).
    pub irregular_after: usize,
    /// Nodes whose position changed.
    pub nodes_moved: usize,
    /// Largest node displacement (mm).
    pub max_move_mm: f64,
    /// Mean displacement of the moved nodes (mm; 0 when none moved).
    pub mean_move_mm: f64,
    /// Whether every element is regular afterwards.
    pub repaired: bool,
}

/// Errors of [`repair`].
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum RepairError {
    /// The mesh refers to missing nodes or has non-finite coordinates.
    #[error("cannot repair mesh: {0}")]
    Mesh(#[from] MeshError),
    /// A parameter is out of range.
    #[error("invalid repair parameter {name} = {value}: {why}")]
    Param {
        /// Field of [`RepairParams`].
        name: &'static str,
        /// The value given.
        value: f64,
        /// The allowed range.
        why: &'static str,
    },
}

type V3 = [f64; 3];

fn edges_of(kind: CellKind) -> &'static [[usize; 2]] {
    match kind {
        CellKind::Tetra => &TETRA_EDGES,
        CellKind::Pyramid => &PYRAMID_EDGES,
        CellKind::Wedge => &WEDGE_EDGES,
        CellKind::Hexahedron => &HEXAHEDRON_EDGES,
    }
}

fn dist(a: V3, b: V3) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}

/// Scale-free regularity `min corner detJ / L̄³` of a cell: > 0 exactly when the cell is regular in
/// the sense of [`crate::mesh::quality`] (corner detJ with the pyramid apex rule; a tetrahedron's
/// constant detJ, whose sign is that of Q). A cell collapsed to a point gives 0.
pub fn regularity(kind: CellKind, p: &[V3; 8]) -> f64 {
    let min_det = match kind {
        CellKind::Tetra => tetra_jacobian(&[p[0], p[1], p[2], p[3]]),
        CellKind::Pyramid => min(&pyramid_corner_jacobians(&[p[0], p[1], p[2], p[3], p[4]])),
        CellKind::Wedge => min(&wedge_corner_jacobians(&[p[0], p[1], p[2], p[3], p[4], p[5]])),
        CellKind::Hexahedron => min(&hexahedron_corner_jacobians(p)),
    };
    let edges = edges_of(kind);
    let mean = edges.iter().map(|&[a, b]| dist(p[a], p[b])).sum::<f64>() / edges.len() as f64;
    if mean > 0.0 {
        min_det / (mean * mean * mean)
    } else {
        0.0
    }
}

fn min(v: &[f64]) -> f64 {
    v.iter().copied().fold(f64::INFINITY, f64::min)
}

fn cell_regularity(points: &[V3], cell: &Cell) -> f64 {
    let mut p = [[0.0; 3]; 8];
    for (o, &n) in p.iter_mut().zip(cell.nodes()) {
        *o = points[n as usize];
    }
    regularity(cell.kind, &p)
}

/// Node → incident cells, compressed rows.
struct Incidence {
    start: Vec<usize>,
    cells: Vec<u32>,
}

impl Incidence {
    fn new(mesh: &Mesh) -> Self {
        let n = mesh.points.len();
        let mut count = vec![0usize; n + 1];
        for c in &mesh.cells {
            for &v in c.nodes() {
                count[v as usize + 1] += 1;
            }
        }
        for i in 0..n {
            count[i + 1] += count[i];
        }
        let mut fill = count.clone();
        let mut cells = vec![0u32; count[n]];
        for (ci, c) in mesh.cells.iter().enumerate() {
            for &v in c.nodes() {
                cells[fill[v as usize]] = ci as u32;
                fill[v as usize] += 1;
            }
        }
        Self { start: count, cells }
    }

    fn of(&self, node: usize) -> &[u32] {
        &self.cells[self.start[node]..self.start[node + 1]]
    }
}

/// Score of a node position: (−number of irregular incident cells, min regularity over them).
#[derive(Debug, Clone, Copy, PartialEq)]
struct Score {
    irregular: usize,
    min_reg: f64,
}

impl Score {
    fn better_than(&self, o: &Score) -> bool {
        self.irregular < o.irregular || (self.irregular == o.irregular && self.min_reg > o.min_reg)
    }
}

/// The local problem of one node: its incident cells and its allowed ball.
struct NodeProblem<'a> {
    mesh: &'a Mesh,
    incident: &'a [u32],
    node: usize,
    origin: V3,
    radius: f64,
}

impl NodeProblem<'_> {
    fn score(&self, points: &mut [V3], x: V3) -> Score {
        let keep = points[self.node];
        points[self.node] = x;
        let mut s = Score { irregular: 0, min_reg: f64::INFINITY };
        for &c in self.incident {
            let r = cell_regularity(points, &self.mesh.cells[c as usize]);
            s.irregular += usize::from(r <= 0.0 || r.is_nan());
            s.min_reg = s.min_reg.min(r);
        }
        points[self.node] = keep;
        s
    }

    fn inside(&self, x: V3) -> bool {
        dist(x, self.origin) <= self.radius * (1.0 + 1e-12)
    }

    /// Compass search from the current position; returns the best position found.
    fn search(&self, points: &mut [V3], goal: &dyn Fn(&Score) -> bool) -> (V3, Score) {
        const DIRS: [[f64; 3]; 14] = {
            let d = 0.577_350_269_189_625_8; // 1/√3
            [
                [1.0, 0.0, 0.0],
                [-1.0, 0.0, 0.0],
                [0.0, 1.0, 0.0],
                [0.0, -1.0, 0.0],
                [0.0, 0.0, 1.0],
                [0.0, 0.0, -1.0],
                [d, d, d],
                [d, d, -d],
                [d, -d, d],
                [d, -d, -d],
                [-d, d, d],
                [-d, d, -d],
                [-d, -d, d],
                [-d, -d, -d],
            ]
        };
        let mut x = points[self.node];
        let mut best = self.score(points, x);
        let mut step = self.radius / 2.0;
        let min_step = self.radius / 512.0;
        let mut evals = 0usize;
        while step >= min_step && evals < 4000 && !goal(&best) {
            let mut moved = false;
            for d in DIRS {
                let y = [x[0] + step * d[0], x[1] + step * d[1], x[2] + step * d[2]];
                if !self.inside(y) {
                    continue;
                }
                evals += 1;
                let s = self.score(points, y);
                if s.better_than(&best) {
                    best = s;
                    x = y;
                    moved = true;
                    break;
                }
            }
            if !moved {
                step *= 0.5;
            }
        }
        (x, best)
    }

    /// Shortest move along `start → x` that still meets the goal (bisection on the fraction).
    fn shrink(&self, points: &mut [V3], start: V3, x: V3, goal: &dyn Fn(&Score) -> bool) -> (V3, Score) {
        let at = |t: f64| {
            [
                start[0] + t * (x[0] - start[0]),
                start[1] + t * (x[1] - start[1]),
                start[2] + t * (x[2] - start[2]),
            ]
        };
        let (mut lo, mut hi) = (0.0, 1.0);
        for _ in 0..40 {
            let mid = 0.5 * (lo + hi);
            if goal(&self.score(points, at(mid))) {
                hi = mid;
            } else {
                lo = mid;
            }
        }
        let y = at(hi);
        let s = self.score(points, y);
        if goal(&s) {
            (y, s)
        } else {
            (x, self.score(points, x))
        }
    }
}

fn count_irregular(mesh: &Mesh, points: &[V3]) -> Vec<u32> {
    use rayon::prelude::*;
    mesh.cells
        .par_iter()
        .enumerate()
        .with_min_len(1024)
        .filter(|(_, c)| {
            let r = cell_regularity(points, c);
            r <= 0.0 || r.is_nan()
        })
        .map(|(i, _)| i as u32)
        .collect()
}

/// Repair the irregular elements of a (morphed) mesh in place by moving few nodes a little (see
/// the module docs). Moves nothing when no element is irregular. Never hides a failure: the report's
/// `irregular_after` is recounted over the whole mesh.
pub fn repair(mesh: &mut Mesh, params: &RepairParams) -> Result<RepairReport, RepairError> {
    if !(params.max_move_fraction > 0.0 && params.max_move_fraction <= 1.0) {
        return Err(RepairError::Param {
            name: "max_move_fraction",
            value: params.max_move_fraction,
            why: "must be in (0, 1]",
        });
    }
    if !(params.target_regularity >= 0.0 && params.target_regularity.is_finite()) {
        return Err(RepairError::Param {
            name: "target_regularity",
            value: params.target_regularity,
            why: "must be finite and ≥ 0",
        });
    }
    super::quality::check_mesh(mesh).map_err(|super::quality::QualityError::Mesh(e)| RepairError::Mesh(e))?;
    let original = mesh.points.clone();
    let mut points = mesh.points.clone();
    let irregular = count_irregular(mesh, &points);
    let irregular_before = irregular.len();
    if irregular_before > 0 {
        let inc = Incidence::new(mesh);
        // Shortest incident edge of every node, before repair.
        let mut shortest = vec![f64::INFINITY; points.len()];
        for c in &mesh.cells {
            let nodes = c.nodes();
            for &[a, b] in edges_of(c.kind) {
                let (na, nb) = (nodes[a] as usize, nodes[b] as usize);
                let l = dist(points[na], points[nb]);
                shortest[na] = shortest[na].min(l);
                shortest[nb] = shortest[nb].min(l);
            }
        }
        let mut todo = irregular;
        for _sweep in 0..params.max_sweeps {
            let mut progress = false;
            for &cell in &todo {
                let c = mesh.cells[cell as usize];
                if cell_regularity(&points, &c) > 0.0 {
                    continue; // fixed by an earlier move
                }
                if let Some((node, x)) =
                    best_node_move(mesh, &inc, &mut points, &original, &shortest, &c, params)
                {
                    points[node] = x;
                    progress = true;
                }
            }
            todo = count_irregular(mesh, &points);
            if todo.is_empty() || !progress {
                break;
            }
        }
        undo_useless_moves(mesh, &inc, &mut points, &original, params);
    }
    let irregular_after = count_irregular(mesh, &points).len();
    let moves: Vec<f64> =
        original.iter().zip(&points).map(|(a, b)| dist(*a, *b)).filter(|&d| d > 0.0).collect();
    let nodes_moved = moves.len();
    let max_move_mm = moves.iter().copied().fold(0.0, f64::max);
    let mean_move_mm = if nodes_moved > 0 { moves.iter().sum::<f64>() / nodes_moved as f64 } else { 0.0 };
    mesh.points = points;
    Ok(RepairReport {
        irregular_before,
        irregular_after,
        nodes_moved,
        max_move_mm,
        mean_move_mm,
        repaired: irregular_after == 0,
    })
}

/// Take back what the sweeps did not need: each moved node (largest move first) returns to its
/// original position if that does not raise the number of irregular cells around it, else is
/// pulled back towards it as far as its cells stay as regular as they are (bisection). So a failed
/// attempt leaves no stray moves, and a two-node fix keeps only what it needs.
fn undo_useless_moves(
    mesh: &Mesh,
    inc: &Incidence,
    points: &mut [V3],
    original: &[V3],
    params: &RepairParams,
) {
    let mut moved: Vec<(f64, usize)> = (0..points.len())
        .filter_map(|i| {
            let d = dist(points[i], original[i]);
            (d > 0.0).then_some((d, i))
        })
        .collect();
    moved.sort_by(|a, b| b.0.total_cmp(&a.0).then(a.1.cmp(&b.1)));
    for (_, node) in moved {
        let problem =
            NodeProblem { mesh, incident: inc.of(node), node, origin: original[node], radius: f64::INFINITY };
        let now = problem.score(points, points[node]);
        let back = problem.score(points, original[node]);
        if back.irregular <= now.irregular {
            points[node] = original[node];
            continue;
        }
        let want = params.target_regularity.min(now.min_reg);
        let goal = move |s: &Score| s.irregular <= now.irregular && s.min_reg >= want;
        let (x, _) = problem.shrink(points, original[node], points[node], &goal);
        points[node] = x;
    }
}

/// For one irregular cell, the node and new position that best repairs it: among the nodes whose
/// move meets the goal, the shortest move; else the most improving move; `None` if nothing helps.
fn best_node_move(
    mesh: &Mesh,
    inc: &Incidence,
    points: &mut [V3],
    original: &[V3],
    shortest: &[f64],
    cell: &Cell,
    params: &RepairParams,
) -> Option<(usize, V3)> {
    // (meets goal, distance from the current position, score, node, position)
    let mut best: Option<(bool, f64, Score, usize, V3)> = None;
    for &v in cell.nodes() {
        let node = v as usize;
        let incident = inc.of(node);
        let problem = NodeProblem {
            mesh,
            incident,
            node,
            origin: original[node],
            radius: params.max_move_fraction * shortest[node],
        };
        if problem.radius <= 0.0 || problem.radius.is_nan() {
            continue;
        }
        let start = points[node];
        let before = problem.score(points, start);
        // Goal: every incident cell regular, and no worse than min(target, what the regular ones had).
        let reg_floor = incident
            .iter()
            .map(|&c| cell_regularity(points, &mesh.cells[c as usize]))
            .filter(|&r| r > 0.0)
            .fold(f64::INFINITY, f64::min);
        let want = params.target_regularity.min(reg_floor);
        let goal = move |s: &Score| s.irregular == 0 && s.min_reg >= want && s.min_reg > 0.0;
        let (x, s) = problem.search(points, &goal);
        if !s.better_than(&before) {
            continue;
        }
        let (x, s) = if goal(&s) { problem.shrink(points, start, x, &goal) } else { (x, s) };
        let cand = (goal(&s), dist(start, x), s, node, x);
        let replace = match &best {
            None => true,
            Some(b) => match (cand.0, b.0) {
                (true, false) => true,
                (false, true) => false,
                (true, true) => cand.1 < b.1,
                (false, false) => cand.2.better_than(&b.2),
            },
        };
        if replace {
            best = Some(cand);
        }
    }
    best.map(|(_, _, _, node, x)| (node, x))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn two_cubes() -> Mesh {
        // Two unit cubes side by side in x sharing the face x = 1.
        let mut points = Vec::new();
        for z in 0..2 {
            for y in 0..2 {
                for x in 0..3 {
                    points.push([x as f64, y as f64, z as f64]);
                }
            }
        }
        let id = |x: u32, y: u32, z: u32| z * 6 + y * 3 + x;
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
        Mesh { points, cells: vec![hex(0), hex(1)], ..Default::default() }
    }

    #[test]
    fn regular_mesh_is_left_alone() {
        let mut m = two_cubes();
        let before = m.clone();
        let r = repair(&mut m, &RepairParams::default()).unwrap();
        assert_eq!(
            r,
            RepairReport {
                irregular_before: 0,
                irregular_after: 0,
                nodes_moved: 0,
                max_move_mm: 0.0,
                mean_move_mm: 0.0,
                repaired: true
            }
        );
        assert_eq!(m, before);
    }

    fn unit_hex() -> Mesh {
        let points = vec![
            [0.0, 0.0, 0.0],
            [1.0, 0.0, 0.0],
            [1.0, 1.0, 0.0],
            [0.0, 1.0, 0.0],
            [0.0, 0.0, 1.0],
            [1.0, 0.0, 1.0],
            [1.0, 1.0, 1.0],
            [0.0, 1.0, 1.0],
        ];
        Mesh {
            points,
            cells: vec![Cell::new(CellKind::Hexahedron, &[0, 1, 2, 3, 4, 5, 6, 7]).unwrap()],
            ..Default::default()
        }
    }

    #[test]
    fn a_dart_top_face_is_fixed_by_moving_its_reentrant_node() {
        // Node 6 pulled across the top diagonal 5-7 to (0.4, 0.4, 1): the top face becomes a dart
        // and the corner detJ at node 6 is -0.2. Node 6 must move at least 0.1·√2 back; its
        // shortest edge is |6-5| = √0.52, so the bound is 0.3·√0.52 ≈ 0.216 and one move suffices.
        let mut m = unit_hex();
        m.points[6] = [0.4, 0.4, 1.0];
        let r = repair(&mut m, &RepairParams::default()).unwrap();
        assert_eq!((r.irregular_before, r.irregular_after, r.nodes_moved), (1, 0, 1), "{r:?}");
        assert!(r.repaired);
        assert!(r.max_move_mm >= 0.1 * 2f64.sqrt() && r.max_move_mm <= 0.3 * 0.52f64.sqrt() + 1e-12, "{r:?}");
        assert_eq!(r.mean_move_mm, r.max_move_mm);
        let p = m.points[6];
        assert!(p[0] + p[1] > 1.0, "node 6 is back on the convex side: {p:?}");
        for (i, q) in m.points.iter().enumerate().filter(|(i, _)| *i != 6) {
            assert_eq!(*q, unit_hex().points[i], "node {i} untouched");
        }
        let q = crate::mesh::quality::hexahedron_corner_jacobians(&m.cell_points(&m.cells[0]));
        assert!(q.iter().all(|&d| d > 0.0), "{q:?}");
    }

    #[test]
    fn an_unrepairable_inversion_is_reported_not_hidden() {
        // The shared top node (1,1,1) pushed through the bottom to (1, 1, -0.1): its edge to (1,1,0)
        // is 0.1 mm, so neither it nor (1,1,0) may move more than 0.03 mm — not enough, and moving
        // the other nodes (up to 0.3 mm) cannot undo the fold.
        let mut m = two_cubes();
        assert_eq!(m.points[10], [1.0, 1.0, 1.0]);
        m.points[10] = [1.0, 1.0, -0.1];
        let before = m.clone();
        let r = repair(&mut m, &RepairParams::default()).unwrap();
        assert_eq!(r.irregular_before, 2);
        assert!(!r.repaired && r.irregular_after == 2, "{r:?}");
        // Moves that did not make any element regular are taken back.
        assert_eq!((r.nodes_moved, r.max_move_mm), (0, 0.0), "{r:?}");
        assert_eq!(m, before);
    }

    #[test]
    fn bad_parameters_are_errors() {
        let mut m = two_cubes();
        let p = RepairParams { max_move_fraction: 0.0, ..Default::default() };
        assert!(matches!(repair(&mut m, &p), Err(RepairError::Param { .. })));
    }
}
