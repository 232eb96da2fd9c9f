//! Phase 2 of the repair: maximum-corner-angle errors (paper Table 2, > 179.9°) brought back below
//! the target angle by moving single nodes, each inside its ball and never making a cell around it
//! worse (see the module docs of [`super`]).

use super::local::{cell_points, is_irregular, regularity, Candidate, Incidence, NodeSearch, Score, V3};
use crate::mesh::quality::{element_quality, QualityTolerances};
use crate::mesh::{Cell, Mesh};

/// What phase 2 works with.
pub(super) struct Table2Setup<'a> {
    pub mesh: &'a Mesh,
    pub inc: &'a Incidence,
    /// The Table 2 tolerances (the same as the quality summary's).
    pub tol: QualityTolerances,
    /// Cells whose Table 2 errors the atlas already had: never targets, never made worse.
    pub exempt: &'a [bool],
    /// Nodes on the boundary surface: tried only when no interior node of the cell can fix it.
    pub boundary: &'a [bool],
    /// Ball radius of each node around its position before repair (mm).
    pub radius: &'a [f64],
    /// A repaired cell's maximum corner angle must reach this (degrees, below the error tolerance).
    pub target_deg: f64,
    /// Regularity floor of every cell around a moved node: min(this, what the cell had).
    pub target_regularity: f64,
}

/// The figures of a cell that phase 2 watches.
#[derive(Debug, Clone, Copy)]
pub(super) struct CellFigures {
    /// `min corner detJ / L̄³` (see [`regularity`]).
    pub reg: f64,
    /// Maximum face-corner angle (degrees), as [`crate::mesh::quality`] defines it.
    pub angle: f64,
    /// Aspect ratio (longest / shortest edge).
    pub ar: f64,
    /// Irregular as [`crate::mesh::quality`] counts it (any corner detJ ≤ 0; tetrahedra Q ≤ 0).
    pub irregular: bool,
}

pub(super) fn figures(points: &[V3], cell: &Cell) -> CellFigures {
    let p = cell_points(points, cell);
    let q = element_quality(cell.kind, &p);
    CellFigures {
        reg: regularity(cell.kind, &p),
        angle: q.max_corner_angle_deg,
        ar: q.aspect_ratio,
        irregular: q.irregular,
    }
}

/// What a cell around a moving node must keep, fixed when the node's problem is set up: its
/// regularity at least `reg_floor`, its aspect ratio at most `ar_cap`, and — unless it is a target,
/// whose angle is the objective — its maximum corner angle at most `angle_cap`.
#[derive(Debug, Clone, Copy)]
struct Limits {
    cell: u32,
    target: bool,
    reg_floor: f64,
    angle_cap: f64,
    ar_cap: f64,
}

/// Score of a node position: (cells breaking their [`Limits`], largest excess of a target's maximum
/// corner angle over the target angle in degrees), both to be minimised in that order.
#[derive(Debug, Clone, Copy, PartialEq)]
struct FeScore {
    violations: usize,
    excess_deg: f64,
}

impl Score for FeScore {
    fn better_than(&self, o: &Self) -> bool {
        self.violations < o.violations || (self.violations == o.violations && self.excess_deg < o.excess_deg)
    }
}

impl Table2Setup<'_> {
    /// Whether a cell is a target: a corner-angle error the atlas did not have.
    pub(super) fn is_target(&self, cell: usize, f: &CellFigures) -> bool {
        !self.exempt[cell] && self.tol.is_corner_angle_error(f.angle)
    }

    /// The target cells of the mesh, ascending.
    pub(super) fn targets(&self, points: &[V3]) -> Vec<u32> {
        use rayon::prelude::*;
        let cells = &self.mesh.cells;
        (0..cells.len() as u32)
            .into_par_iter()
            .with_min_len(1024)
            .filter(|&c| self.is_target(c as usize, &figures(points, &cells[c as usize])))
            .collect()
    }

    fn limits(&self, node: usize, points: &[V3]) -> Vec<Limits> {
        let t = &self.tol;
        self.inc
            .of(node)
            .iter()
            .map(|&cell| {
                let f = figures(points, &self.mesh.cells[cell as usize]);
                let target = self.is_target(cell as usize, &f);
                Limits {
                    cell,
                    target,
                    reg_floor: if is_irregular(f.reg) { f.reg } else { self.target_regularity.min(f.reg) },
                    angle_cap: if target { f64::INFINITY } else { f.angle.max(t.corner_angle_warning_deg) },
                    ar_cap: f.ar.max(t.aspect_ratio_warning),
                }
            })
            .collect()
    }

    fn score(&self, limits: &[Limits], points: &[V3]) -> FeScore {
        let mut s = FeScore { violations: 0, excess_deg: 0.0 };
        for l in limits {
            let f = figures(points, &self.mesh.cells[l.cell as usize]);
            let bad = !(f.reg >= l.reg_floor && f.ar <= l.ar_cap && (l.target || f.angle <= l.angle_cap));
            s.violations += usize::from(bad);
            if l.target {
                s.excess_deg = s.excess_deg.max((f.angle - self.target_deg).max(0.0));
            }
        }
        s
    }

    /// Sweep over the target cells (at most `max_sweeps` times), moving for each the node that best
    /// fixes it, until none is left or a sweep changes nothing.
    pub(super) fn repair(&self, points: &mut [V3], original: &[V3], max_sweeps: usize) {
        let mut todo = self.targets(points);
        for _sweep in 0..max_sweeps {
            if todo.is_empty() {
                break;
            }
            let mut progress = false;
            for &cell in &todo {
                let c = self.mesh.cells[cell as usize];
                if !self.is_target(cell as usize, &figures(points, &c)) {
                    continue; // fixed by an earlier move
                }
                if let Some((node, x)) = self.best_node_move(points, original, &c) {
                    points[node] = x;
                    progress = true;
                }
            }
            todo = self.targets(points);
            if !progress {
                break;
            }
        }
    }

    /// For one target cell, the node and position that best fix it. Interior nodes first: if one
    /// meets the goal (no limit broken, every target around it at or below the target angle), the
    /// shortest such move; only then boundary nodes, likewise; else the most improving move of any
    /// node (an interior one on ties); `None` if nothing improves.
    fn best_node_move(&self, points: &mut [V3], original: &[V3], cell: &Cell) -> Option<(usize, V3)> {
        let mut best: Option<Candidate<FeScore>> = None;
        for on_boundary in [false, true] {
            if best.as_ref().is_some_and(|b| b.meets_goal) {
                break; // an interior node meets the goal: leave the surface where it is
            }
            for &v in cell.nodes().iter().filter(|&&v| self.boundary[v as usize] == on_boundary) {
                let node = v as usize;
                if let Some(cand) = self.node_move(points, original, node) {
                    cand.keep_if_preferred(&mut best);
                }
            }
        }
        best.map(|c| (c.node, c.x))
    }

    /// The best move of one node towards no broken limit and no target above the target angle, or
    /// `None` when no position in its ball improves on where it is.
    fn node_move(&self, points: &mut [V3], original: &[V3], node: usize) -> Option<Candidate<FeScore>> {
        let radius = self.radius[node];
        if radius <= 0.0 || radius.is_nan() {
            return None; // before the limits are worked out
        }
        let limits = self.limits(node, points);
        let score = |p: &[V3]| self.score(&limits, p);
        let search = NodeSearch { node, origin: original[node], radius, score: &score };
        search.best_move(points, &|s: &FeScore| s.violations == 0 && s.excess_deg == 0.0)
    }
}
