//! What the repair phases share: node → cell incidence, the scale-free regularity of a cell, and the
//! bounded search for a better position of one node (compass search, then the shortest move along
//! the way that still meets the goal).

use crate::mesh::quality::{
    hexahedron_corner_jacobians, pyramid_corner_jacobians, tetra_jacobian, wedge_corner_jacobians,
    HEXAHEDRON_EDGES, PYRAMID_EDGES, TETRA_EDGES, WEDGE_EDGES,
};
use crate::mesh::{Cell, CellKind, Mesh};

pub(super) type V3 = [f64; 3];

/// Smallest compass step as a fraction of the ball radius (the step halves from half the radius).
const MIN_STEP_FRACTION: f64 = 1.0 / 512.0;
/// Most score evaluations of one compass search.
const MAX_EVALUATIONS: usize = 4000;
/// Bisection steps when shrinking a move (2⁻⁴⁰ of the move).
const SHRINK_STEPS: usize = 40;

pub(super) fn edges_of(kind: CellKind) -> &'static [[usize; 2]] {
    match kind {
        CellKind::Tetra => &TETRA_EDGES,
        CellKind::Pyramid => &PYRAMID_EDGES,
        CellKind::Wedge => &WEDGE_EDGES,
        CellKind::Hexahedron => &HEXAHEDRON_EDGES,
    }
}

pub(super) fn dist(a: V3, b: V3) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}

fn min(v: &[f64]) -> f64 {
    v.iter().copied().fold(f64::INFINITY, f64::min)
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

/// The positions of a cell's nodes in `points`.
pub(super) fn cell_points(points: &[V3], cell: &Cell) -> [V3; 8] {
    let mut p = [[0.0; 3]; 8];
    for (o, &n) in p.iter_mut().zip(cell.nodes()) {
        *o = points[n as usize];
    }
    p
}

pub(super) fn cell_regularity(points: &[V3], cell: &Cell) -> f64 {
    regularity(cell.kind, &cell_points(points, cell))
}

/// Whether a regularity value means "irregular" (≤ 0, or NaN).
pub(super) fn is_irregular(r: f64) -> bool {
    r <= 0.0 || r.is_nan()
}

/// Node → incident cells, compressed rows.
pub(super) struct Incidence {
    start: Vec<usize>,
    cells: Vec<u32>,
}

impl Incidence {
    pub(super) fn new(mesh: &Mesh) -> Self {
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

    pub(super) fn of(&self, node: usize) -> &[u32] {
        &self.cells[self.start[node]..self.start[node + 1]]
    }
}

/// Shortest incident edge of every node (mm), in the given positions.
pub(super) fn shortest_edges(mesh: &Mesh, points: &[V3]) -> Vec<f64> {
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
    shortest
}

/// A score of a node position, ordered by `better_than`.
pub(super) trait Score: Copy {
    /// Strictly better than `other`.
    fn better_than(&self, other: &Self) -> bool;
}

/// The local problem of one node: where it may go (a ball around its position before repair) and
/// how a position scores (`score` sees the positions with the node already placed).
pub(super) struct NodeSearch<'a, S> {
    pub node: usize,
    pub origin: V3,
    pub radius: f64,
    pub score: &'a dyn Fn(&[V3]) -> S,
}

/// A node's move for one target cell, as the phases compare them.
#[derive(Debug, Clone, Copy)]
pub(super) struct Candidate<S> {
    /// The move meets the phase's goal (it is then the shortest found that does).
    pub meets_goal: bool,
    /// Distance from the node's current position.
    pub distance: f64,
    pub score: S,
    pub node: usize,
    pub x: V3,
}

impl<S: Score> Candidate<S> {
    /// Preferred to `other`: a move that meets the goal to one that does not; of two that do, the
    /// shorter; of two that do not, the better score.
    fn preferred_to(&self, other: &Self) -> bool {
        match (self.meets_goal, other.meets_goal) {
            (true, false) => true,
            (false, true) => false,
            (true, true) => self.distance < other.distance,
            (false, false) => self.score.better_than(&other.score),
        }
    }

    /// `best` becomes `self` when there is none yet or `self` is preferred to it.
    pub(super) fn keep_if_preferred(self, best: &mut Option<Self>) {
        if best.as_ref().is_none_or(|b| self.preferred_to(b)) {
            *best = Some(self);
        }
    }
}

impl<S: Score> NodeSearch<'_, S> {
    /// The node's best move towards `goal`: the compass search's position, pulled back to the
    /// shortest move that still meets `goal` when it does; `None` when the node may not move (a
    /// ball of radius 0) or no position improves on where it is.
    pub(super) fn best_move(&self, points: &mut [V3], goal: &dyn Fn(&S) -> bool) -> Option<Candidate<S>> {
        if self.radius <= 0.0 || self.radius.is_nan() {
            return None;
        }
        let start = points[self.node];
        let before = self.at(points, start);
        let (x, s) = self.search(points, goal);
        if !s.better_than(&before) {
            return None;
        }
        let (x, s) = if goal(&s) { self.shrink(points, start, x, goal) } else { (x, s) };
        Some(Candidate { meets_goal: goal(&s), distance: dist(start, x), score: s, node: self.node, x })
    }

    /// The score with the node at `x` (the node is put back afterwards).
    pub(super) fn at(&self, points: &mut [V3], x: V3) -> S {
        let keep = points[self.node];
        points[self.node] = x;
        let s = (self.score)(points);
        points[self.node] = keep;
        s
    }

    fn inside(&self, x: V3) -> bool {
        dist(x, self.origin) <= self.radius * (1.0 + 1e-12)
    }

    /// Compass search (14 directions: the axes and the cube diagonals; first improvement, halving
    /// steps) from the node's current position inside its ball, until `goal` holds or the step is
    /// below 1/512 of the radius. Returns the best position found and its score.
    pub(super) fn search(&self, points: &mut [V3], goal: &dyn Fn(&S) -> bool) -> (V3, S) {
        const D: f64 = 0.577_350_269_189_625_8; // 1/√3
        const DIRS: [[f64; 3]; 14] = [
            [1.0, 0.0, 0.0],
            [-1.0, 0.0, 0.0],
            [0.0, 1.0, 0.0],
            [0.0, -1.0, 0.0],
            [0.0, 0.0, 1.0],
            [0.0, 0.0, -1.0],
            [D, D, D],
            [D, D, -D],
            [D, -D, D],
            [D, -D, -D],
            [-D, D, D],
            [-D, D, -D],
            [-D, -D, D],
            [-D, -D, -D],
        ];
        let mut x = points[self.node];
        let mut best = self.at(points, x);
        let mut step = self.radius / 2.0;
        let mut evals = 0usize;
        while step >= self.radius * MIN_STEP_FRACTION && evals < MAX_EVALUATIONS && !goal(&best) {
            let mut moved = false;
            for d in DIRS {
                let y = [x[0] + step * d[0], x[1] + step * d[1], x[2] + step * d[2]];
                if !self.inside(y) {
                    continue;
                }
                evals += 1;
                let s = self.at(points, y);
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

    /// The shortest move along `start → x` that still meets the goal (bisection on the fraction);
    /// `x` itself when no shorter one is found to meet it.
    pub(super) fn shrink(&self, points: &mut [V3], start: V3, x: V3, goal: &dyn Fn(&S) -> bool) -> (V3, S) {
        let at = |t: f64| {
            [
                start[0] + t * (x[0] - start[0]),
                start[1] + t * (x[1] - start[1]),
                start[2] + t * (x[2] - start[2]),
            ]
        };
        let (mut lo, mut hi) = (0.0, 1.0);
        for _ in 0..SHRINK_STEPS {
            let mid = 0.5 * (lo + hi);
            if goal(&self.at(points, at(mid))) {
                hi = mid;
            } else {
                lo = mid;
            }
        }
        let y = at(hi);
        let s = self.at(points, y);
        if goal(&s) {
            (y, s)
        } else {
            (x, self.at(points, x))
        }
    }
}
