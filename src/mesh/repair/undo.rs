//! The last step of the repair: take back what the phases did not need.

use super::local::{dist, is_irregular, NodeSearch, Score, V3};
use super::table2::{figures, Table2Setup};

/// The cells around a node: irregular ones, defects (irregular, or a Table 2 error the atlas did not
/// have), their min regularity, and the largest maximum corner angle of the cells that are not
/// exempt. Irregular cells count first: a move that traded an inversion for a corner-angle error is
/// not undone.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Around {
    irregular: usize,
    defects: usize,
    min_reg: f64,
    max_angle: f64,
}

impl Score for Around {
    fn better_than(&self, o: &Self) -> bool {
        let (a, b) = ((self.irregular, self.defects), (o.irregular, o.defects));
        a < b || (a == b && self.min_reg > o.min_reg)
    }
}

fn around(setup: &Table2Setup, incident: &[u32], points: &[V3]) -> Around {
    let mut s = Around { irregular: 0, defects: 0, min_reg: f64::INFINITY, max_angle: f64::NEG_INFINITY };
    for &c in incident {
        let f = figures(points, &setup.mesh.cells[c as usize]);
        let exempt = setup.exempt[c as usize];
        let table2 = setup.tol.is_corner_angle_error(f.angle) || setup.tol.is_aspect_ratio_error(f.ar);
        s.irregular += usize::from(is_irregular(f.reg));
        s.defects += usize::from(is_irregular(f.reg) || (!exempt && table2));
        s.min_reg = s.min_reg.min(f.reg);
        if !exempt {
            s.max_angle = s.max_angle.max(f.angle);
        }
    }
    s
}

/// Each moved node, largest move first, returns to its position before repair if that raises
/// neither the number of irregular nor that of defective cells around it; else it is pulled back towards it (bisection) as
/// far as its cells stay as good as they are: no more defects, min regularity ≥ min(target, now),
/// and no corner angle of a cell that is not exempt above max(now, target angle). So a failed
/// attempt leaves no stray moves, and a two-node fix keeps only what it needs.
pub(super) fn undo_useless_moves(setup: &Table2Setup, points: &mut [V3], original: &[V3]) {
    let mut moved: Vec<(f64, usize)> = (0..points.len())
        .filter_map(|i| {
            let d = dist(points[i], original[i]);
            (d > 0.0).then_some((d, i))
        })
        .collect();
    moved.sort_by(|a, b| b.0.total_cmp(&a.0).then(a.1.cmp(&b.1)));
    for (_, node) in moved {
        let incident = setup.inc.of(node);
        let score = |p: &[V3]| around(setup, incident, p);
        let search = NodeSearch { node, origin: original[node], radius: f64::INFINITY, score: &score };
        let now = score(points);
        let back = search.at(points, original[node]);
        if back.irregular <= now.irregular && back.defects <= now.defects {
            points[node] = original[node];
            continue;
        }
        let want_reg = setup.target_regularity.min(now.min_reg);
        let angle_cap = now.max_angle.max(setup.target_deg);
        let goal = move |s: &Around| {
            s.irregular <= now.irregular
                && s.defects <= now.defects
                && s.min_reg >= want_reg
                && s.max_angle <= angle_cap
        };
        let (x, _) = search.shrink(points, original[node], points[node], &goal);
        points[node] = x;
    }
}
