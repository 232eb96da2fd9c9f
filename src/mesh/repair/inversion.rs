//! Phase 1 of the repair: irregular elements (a corner detJ ≤ 0) made regular by moving single
//! nodes, one at a time (see the module docs of [`super`]).

use super::local::{cell_regularity, is_irregular, Candidate, NodeSearch, Score, V3};
use super::table2::{figures, Table2Setup};
use super::RepairParams;
use crate::mesh::{Cell, Mesh};

/// Score of a node position, lexicographic: regular cells around it given a Table 2 error they did
/// not have (`hard`), irregular cells, regular cells given a Table 2 warning they did not have
/// (`soft`), then the min regularity over the cells (larger is better). In the [`Priority::Inversions`]
/// pass irregular cells come first: an inverted element is fatal to an FE solver, a new
/// corner-angle error is left for phase 2 to mend.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(super) struct Regularity {
    pub hard: usize,
    pub irregular: usize,
    pub soft: usize,
    pub min_reg: f64,
    pub priority: Priority,
}

/// Which a move may trade for the other: the first pass never gives a regular cell a new Table 2
/// error; the second, for the cells the first left irregular, may.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum Priority {
    NoNewErrors,
    Inversions,
}

impl Score for Regularity {
    fn better_than(&self, o: &Self) -> bool {
        let key = |r: &Self| match r.priority {
            Priority::NoNewErrors => (r.hard, r.irregular, r.soft),
            Priority::Inversions => (r.irregular, r.hard, r.soft),
        };
        let (a, b) = (key(self), key(o));
        a < b || (a == b && self.min_reg > o.min_reg)
    }
}

/// The Table 2 caps of one cell that was regular when a node's problem was set up: (angle, aspect
/// ratio) at the error level (the target angle) and at the warning level, never below what it had.
#[derive(Debug, Clone, Copy)]
struct Caps {
    cell: u32,
    hard: (f64, f64),
    soft: (f64, f64),
}

fn caps_of(setup: &Table2Setup, incident: &[u32], points: &[V3]) -> Vec<Caps> {
    let t = &setup.tol;
    incident
        .iter()
        .filter_map(|&cell| {
            let f = figures(points, &setup.mesh.cells[cell as usize]);
            (!is_irregular(f.reg)).then_some(Caps {
                cell,
                hard: (f.angle.max(setup.target_deg), f.ar.max(t.aspect_ratio_error)),
                soft: (f.angle.max(t.corner_angle_warning_deg), f.ar.max(t.aspect_ratio_warning)),
            })
        })
        .collect()
}

/// The score of the cells `incident` in `points`, `caps` those that were regular.
fn regularity_of(
    setup: &Table2Setup,
    incident: &[u32],
    caps: &[Caps],
    points: &[V3],
    priority: Priority,
) -> Regularity {
    let mut s = Regularity { hard: 0, irregular: 0, soft: 0, min_reg: f64::INFINITY, priority };
    for &c in incident {
        let r = cell_regularity(points, &setup.mesh.cells[c as usize]);
        s.irregular += usize::from(is_irregular(r));
        s.min_reg = s.min_reg.min(r);
    }
    for c in caps {
        let f = figures(points, &setup.mesh.cells[c.cell as usize]);
        let over = |(angle, ar): (f64, f64)| usize::from(!(f.angle <= angle && f.ar <= ar));
        s.hard += over(c.hard);
        s.soft += over(c.soft);
    }
    s
}

/// The irregular cells of the mesh, ascending.
pub(super) fn irregular_cells(mesh: &Mesh, points: &[V3]) -> Vec<u32> {
    use rayon::prelude::*;
    mesh.cells
        .par_iter()
        .enumerate()
        .with_min_len(1024)
        .filter(|(_, c)| is_irregular(cell_regularity(points, c)))
        .map(|(i, _)| i as u32)
        .collect()
}

/// Sweep over the irregular cells (at most `max_sweeps` times), moving for each the node that best
/// repairs it, until none is irregular or a sweep changes nothing; moves that would give a regular
/// cell a new Table 2 error are taken only in a second round of sweeps, for the cells the first left
/// irregular. `radius[n]` bounds node `n`'s distance from `original[n]`.
pub(super) fn repair_inversions(
    setup: &Table2Setup,
    points: &mut [V3],
    original: &[V3],
    radius: &[f64],
    params: &RepairParams,
) {
    for priority in [Priority::NoNewErrors, Priority::Inversions] {
        sweep_inversions(setup, points, original, radius, params, priority);
    }
}

fn sweep_inversions(
    setup: &Table2Setup,
    points: &mut [V3],
    original: &[V3],
    radius: &[f64],
    params: &RepairParams,
    priority: Priority,
) {
    let mesh = setup.mesh;
    let mut todo = irregular_cells(mesh, points);
    for _sweep in 0..params.max_sweeps {
        if todo.is_empty() {
            break;
        }
        let mut progress = false;
        for &cell in &todo {
            let c = mesh.cells[cell as usize];
            if !is_irregular(cell_regularity(points, &c)) {
                continue; // fixed by an earlier move
            }
            if let Some((node, x)) = best_node_move(setup, points, original, radius, &c, params, priority) {
                points[node] = x;
                progress = true;
            }
        }
        todo = irregular_cells(mesh, points);
        if !progress {
            break;
        }
    }
}

/// For one irregular cell, the node and new position that best repairs it: among the nodes whose
/// move meets the goal (every incident cell regular, with min regularity ≥ min(target, what the
/// regular ones had), and no new Table 2 error or warning around it), the shortest move; else the
/// most improving move (never one that gives a cell a new error); `None` if nothing helps.
fn best_node_move(
    setup: &Table2Setup,
    points: &mut [V3],
    original: &[V3],
    radius: &[f64],
    cell: &Cell,
    params: &RepairParams,
    priority: Priority,
) -> Option<(usize, V3)> {
    let mut best: Option<Candidate<Regularity>> = None;
    for &v in cell.nodes() {
        let node = v as usize;
        let incident = setup.inc.of(node);
        let caps = caps_of(setup, incident, points);
        let score = |p: &[V3]| regularity_of(setup, incident, &caps, p, priority);
        let search = NodeSearch { node, origin: original[node], radius: radius[node], score: &score };
        let reg_floor = incident
            .iter()
            .map(|&c| cell_regularity(points, &setup.mesh.cells[c as usize]))
            .filter(|&r| r > 0.0)
            .fold(f64::INFINITY, f64::min);
        let want = params.target_regularity.min(reg_floor);
        let goal = move |s: &Regularity| {
            s.hard == 0 && s.irregular == 0 && s.soft == 0 && s.min_reg >= want && s.min_reg > 0.0
        };
        if let Some(cand) = search.best_move(points, &goal) {
            cand.keep_if_preferred(&mut best);
        }
    }
    best.map(|c| (c.node, c.x))
}
