//! Post-morph repair to an FE-ready mesh: when morphing leaves irregular elements (a corner
//! detJ ≤ 0, DESIGN §5) or paper Table 2 errors its atlas did not have (a maximum corner angle
//! above 179.9°: a concave or folded face), move as few nodes as possible, each by as little as
//! possible, until every element is regular and no such error is left.
//!
//! Method. Every node `n` may move inside a ball around its morphed position whose radius is
//! `max_move_fraction ×` its shortest incident edge (measured before repair), and for a node on the
//! boundary surface (a face of one cell only) in phase 2 at most `max_surface_move_mm`: surface nodes
//! carry the fit to the image, interior ones do not. Each move is found by a compass search of one
//! node (14 directions, halving steps) and then shrunk back towards its start by bisection to the
//! shortest move that still meets its goal.
//!
//! 1. **Irregular elements.** Each element gets a scale-free regularity `m_e = min corner detJ / L̄³`
//!    (L̄ its mean edge length; `m_e > 0` exactly when the element is regular; 1 for the unit cube,
//!    0.71 for the regular tetrahedron). For every irregular element each of its nodes is tried: the
//!    search improves, lexicographically, (regular incident elements given a Table 2 error they did
//!    not have — corner angle above max(before, the target angle below) or aspect ratio above
//!    max(before, 1e6) —, irregular incident elements, regular ones given a new Table 2 warning —
//!    above max(before, 165°) or max(before, 20) —, then larger min `m_e`); the goal is none of the
//!    three and every incident element regular with `min m_e ≥ min(target_regularity, what the
//!    regular ones had)`. The node whose move meets the goal with the shortest distance is moved; if
//!    none can, the best improving move is kept (it may trade a neighbour's new warning for an
//!    inversion fixed, never a new error) and the next sweep continues from there.
//! 2. **Corner-angle errors.** The targets are the elements whose maximum corner angle (as
//!    [`crate::mesh::quality`] defines it) exceeds the error tolerance (179.9°) and that were not
//!    errors in the atlas ([`repair_morphed`]; [`repair`] targets all). Around a moving node, every
//!    element keeps limits fixed when its problem is set up: `m_e ≥ min(target_regularity, m_e
//!    before)` (so nothing turns irregular), aspect ratio ≤ max(before, the warning tolerance 20),
//!    and, for the elements that are not targets, maximum corner angle ≤ max(before, the warning
//!    tolerance 165°) — a move never gives a neighbour a new Table 2 warning or error. The search
//!    minimises (broken limits, the largest excess of a target's maximum corner angle over
//!    `179.9° − corner_angle_margin_deg`); the goal is no broken limit and no excess. Interior nodes
//!    of the element are tried first; its surface nodes only when no interior node meets the goal.
//!    Aspect-ratio errors (> 1e6) are counted but not targeted: a move bounded by 0.3 × the shortest
//!    edge changes an edge ratio by a factor of at most (1 + 0.6)/(1 − 0.6) = 4, and the limits above
//!    keep the repair from creating one.
//!
//! Each phase sweeps over its elements until none is left, a sweep changes nothing, or `max_sweeps`
//! is reached. Then every moved node, largest move first, goes back to its morphed position if
//! that does not add a defect (irregular, or a targeted Table 2 error) around it, else is pulled back
//! as far as its elements stay as good as they are. The final counts are recomputed from scratch, so
//! a failure is always reported (`repaired = false`). A mesh without defects is left untouched. The
//! repair is sequential and deterministic.

mod inversion;
mod local;
mod table2;
mod undo;

use serde::{Deserialize, Serialize};

pub use local::regularity;

use super::quality::{check_mesh, QualityError, QualityTolerances};
use super::{Mesh, MeshError};
use local::{dist, shortest_edges, Incidence, V3};
use table2::{figures, Table2Setup};

/// Parameters of [`repair`].
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct RepairParams {
    /// Largest distance a node may move from its morphed position, as a fraction of its shortest
    /// incident edge (measured before repair). Default 0.3.
    pub max_move_fraction: f64,
    /// Number of sweeps over the defective elements, per phase. Default 10.
    pub max_sweeps: usize,
    /// Regularity `min detJ / L̄³` an element around a moved node should reach (a margin against
    /// round-off; limited to what the element had before). Default 0.01.
    pub target_regularity: f64,
    /// A corner-angle error is repaired to at most the error tolerance (179.9°) minus this margin
    /// (degrees), so that it stays clear of the tolerance after rounding and small later changes.
    /// Default 0.5 (target 179.4°).
    pub corner_angle_margin_deg: f64,
    /// Largest move of a boundary-surface node in the corner-angle phase (mm), on top of the
    /// fraction bound; 0 keeps the surface fixed there. Default 0.5 mm.
    pub max_surface_move_mm: f64,
}

impl Default for RepairParams {
    fn default() -> Self {
        Self {
            max_move_fraction: 0.3,
            max_sweeps: 10,
            target_regularity: 0.01,
            corner_angle_margin_deg: 0.5,
            max_surface_move_mm: 0.5,
        }
    }
}

/// What [`repair`] did. Error counts are over all elements, with the tolerances of
/// [`QualityTolerances::default`] (the quality summary's).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct RepairReport {
    /// Irregular elements before repair.
    pub irregular_before: usize,
    /// Irregular elements after repair (recounted from scratch).
    pub irregular_after: usize,
    /// Elements with a maximum corner angle above the error tolerance (179.9°), before repair.
    pub corner_angle_errors_before: usize,
    /// The same after repair.
    pub corner_angle_errors_after: usize,
    /// Elements with an aspect ratio above the error tolerance (1e6), before repair.
    pub aspect_ratio_errors_before: usize,
    /// The same after repair.
    pub aspect_ratio_errors_after: usize,
    /// Elements whose Table 2 errors the atlas already had (left as they are, never made worse).
    pub exempt: usize,
    /// Nodes whose position changed.
    pub nodes_moved: usize,
    /// Of them, nodes on the boundary surface.
    pub surface_nodes_moved: usize,
    /// Largest node displacement (mm).
    pub max_move_mm: f64,
    /// Mean displacement of the moved nodes (mm; 0 when none moved).
    pub mean_move_mm: f64,
    /// Largest displacement of a surface node (mm).
    pub max_surface_move_mm: f64,
    /// Every element is regular afterwards and none has a Table 2 error that is not exempt.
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
    /// The atlas given to [`repair_morphed`] does not have the mesh's cells.
    #[error("the atlas has {atlas_cells} cells and the mesh {mesh_cells}; they differ from cell {first_difference} on")]
    AtlasMismatch {
        /// Cells of the atlas.
        atlas_cells: usize,
        /// Cells of the mesh.
        mesh_cells: usize,
        /// First cell whose kind or nodes differ.
        first_difference: usize,
    },
}

impl From<QualityError> for RepairError {
    fn from(QualityError::Mesh(e): QualityError) -> Self {
        RepairError::Mesh(e)
    }
}

fn check_params(p: &RepairParams) -> Result<(), RepairError> {
    let bad = |name, value, why| Err(RepairError::Param { name, value, why });
    if !(p.max_move_fraction > 0.0 && p.max_move_fraction <= 1.0) {
        return bad("max_move_fraction", p.max_move_fraction, "must be in (0, 1]");
    }
    if !(p.target_regularity >= 0.0 && p.target_regularity.is_finite()) {
        return bad("target_regularity", p.target_regularity, "must be finite and ≥ 0");
    }
    let tol = QualityTolerances::default();
    let margin = p.corner_angle_margin_deg;
    if !(margin >= 0.0 && margin < tol.corner_angle_error_deg - tol.corner_angle_warning_deg) {
        return bad(
            "corner_angle_margin_deg",
            margin,
            "must be ≥ 0 and below the error − warning tolerance (14.9°)",
        );
    }
    if !(p.max_surface_move_mm >= 0.0 && p.max_surface_move_mm.is_finite()) {
        return bad("max_surface_move_mm", p.max_surface_move_mm, "must be finite and ≥ 0");
    }
    Ok(())
}

/// Defect counts of the mesh at `points`.
#[derive(Debug, Clone, Copy, Default)]
struct Counts {
    irregular: usize,
    corner_angle: usize,
    aspect_ratio: usize,
    /// Elements that are irregular or have a Table 2 error and are not exempt.
    defects: usize,
}

impl Counts {
    fn of(mesh: &Mesh, points: &[V3], exempt: &[bool], tol: &QualityTolerances) -> Self {
        use rayon::prelude::*;
        mesh.cells
            .par_iter()
            .zip(exempt)
            .with_min_len(1024)
            .map(|(c, &exempt)| {
                let f = figures(points, c);
                let (angle, ar) = (tol.is_corner_angle_error(f.angle), tol.is_aspect_ratio_error(f.ar));
                Counts {
                    irregular: usize::from(f.irregular),
                    corner_angle: usize::from(angle),
                    aspect_ratio: usize::from(ar),
                    defects: usize::from(f.irregular || (!exempt && (angle || ar))),
                }
            })
            .reduce(Counts::default, |a, b| Counts {
                irregular: a.irregular + b.irregular,
                corner_angle: a.corner_angle + b.corner_angle,
                aspect_ratio: a.aspect_ratio + b.aspect_ratio,
                defects: a.defects + b.defects,
            })
    }
}

/// Repair the irregular elements and the Table 2 corner-angle errors of a (morphed) mesh in place
/// by moving few nodes a little (see the module docs). Moves nothing when there is no such
/// element. Never hides a failure: the report's counts are recounted over the whole mesh.
pub fn repair(mesh: &mut Mesh, params: &RepairParams) -> Result<RepairReport, RepairError> {
    let exempt = vec![false; mesh.cells.len()];
    repair_with(mesh, &exempt, params)
}

/// [`repair`] for a mesh morphed from `atlas` (same cells, node for node): the Table 2 errors the
/// atlas already had in the same elements are not targets (they are left as they are and never
/// made worse), so the morphed mesh ends with no more Table 2 errors than its atlas when the repair
/// succeeds.
pub fn repair_morphed(
    mesh: &mut Mesh,
    atlas: &Mesh,
    params: &RepairParams,
) -> Result<RepairReport, RepairError> {
    check_mesh(atlas)?;
    if atlas.cells != mesh.cells {
        let first_difference = atlas
            .cells
            .iter()
            .zip(&mesh.cells)
            .position(|(a, b)| a != b)
            .unwrap_or(atlas.cells.len().min(mesh.cells.len()));
        return Err(RepairError::AtlasMismatch {
            atlas_cells: atlas.cells.len(),
            mesh_cells: mesh.cells.len(),
            first_difference,
        });
    }
    let tol = QualityTolerances::default();
    let exempt: Vec<bool> = atlas
        .cells
        .iter()
        .map(|c| {
            let f = figures(&atlas.points, c);
            tol.is_corner_angle_error(f.angle) || tol.is_aspect_ratio_error(f.ar)
        })
        .collect();
    repair_with(mesh, &exempt, params)
}

fn repair_with(mesh: &mut Mesh, exempt: &[bool], params: &RepairParams) -> Result<RepairReport, RepairError> {
    check_params(params)?;
    check_mesh(mesh)?;
    let tol = QualityTolerances::default();
    let original = mesh.points.clone();
    let mut points = mesh.points.clone();
    let before = Counts::of(mesh, &points, exempt, &tol);
    let boundary = mesh.boundary_nodes();
    if before.defects > 0 {
        let inc = Incidence::new(mesh);
        let radius: Vec<f64> =
            shortest_edges(mesh, &points).iter().map(|l| params.max_move_fraction * l).collect();
        let surface_radius: Vec<f64> = radius
            .iter()
            .zip(&boundary)
            .map(|(&r, &b)| if b { r.min(params.max_surface_move_mm) } else { r })
            .collect();
        let setup = Table2Setup {
            mesh,
            inc: &inc,
            tol,
            exempt,
            boundary: &boundary,
            radius: &surface_radius,
            target_deg: tol.corner_angle_error_deg - params.corner_angle_margin_deg,
            target_regularity: params.target_regularity,
        };
        if before.irregular > 0 {
            inversion::repair_inversions(&setup, &mut points, &original, &radius, params);
        }
        setup.repair(&mut points, &original, params.max_sweeps);
        undo::undo_useless_moves(&setup, &mut points, &original);
    }
    let after = Counts::of(mesh, &points, exempt, &tol);
    let moves: Vec<(f64, bool)> = original
        .iter()
        .zip(&points)
        .zip(&boundary)
        .map(|((a, b), &s)| (dist(*a, *b), s))
        .filter(|&(d, _)| d > 0.0)
        .collect();
    let nodes_moved = moves.len();
    let max_move_mm = moves.iter().map(|m| m.0).fold(0.0, f64::max);
    let mean_move_mm =
        if nodes_moved > 0 { moves.iter().map(|m| m.0).sum::<f64>() / nodes_moved as f64 } else { 0.0 };
    mesh.points = points;
    Ok(RepairReport {
        irregular_before: before.irregular,
        irregular_after: after.irregular,
        corner_angle_errors_before: before.corner_angle,
        corner_angle_errors_after: after.corner_angle,
        aspect_ratio_errors_before: before.aspect_ratio,
        aspect_ratio_errors_after: after.aspect_ratio,
        exempt: exempt.iter().filter(|&&e| e).count(),
        nodes_moved,
        surface_nodes_moved: moves.iter().filter(|m| m.1).count(),
        max_move_mm,
        mean_move_mm,
        max_surface_move_mm: moves.iter().filter(|m| m.1).map(|m| m.0).fold(0.0, f64::max),
        repaired: after.defects == 0,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mesh::{Cell, CellKind};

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
                corner_angle_errors_before: 0,
                corner_angle_errors_after: 0,
                aspect_ratio_errors_before: 0,
                aspect_ratio_errors_after: 0,
                exempt: 0,
                nodes_moved: 0,
                surface_nodes_moved: 0,
                max_move_mm: 0.0,
                mean_move_mm: 0.0,
                max_surface_move_mm: 0.0,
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

    /// The unit cube with node 6 lifted and pulled in to (0.4, 0.4, 1.25): still regular (corner
    /// detJ 0.05 at node 6, 0.4 at nodes 5 and 7), but the top face 4-5-6-7 folds along its diagonal
    /// 5-7, and its corner at node 6, signed in the plane of the face normal (−0.25, −0.25, 0.8), is
    /// 180° + atan(0.0400 / 0.4175) = 185.47° (re-entrant): a Table 2 error.
    fn concave_top_hex() -> Mesh {
        let mut m = unit_hex();
        m.points[6] = [0.4, 0.4, 1.25];
        m
    }

    fn max_angle(m: &Mesh) -> f64 {
        crate::mesh::quality::element_quality(m.cells[0].kind, &m.cell_points(&m.cells[0]))
            .max_corner_angle_deg
    }

    #[test]
    fn a_concave_face_is_repaired_below_the_error_tolerance_by_one_bounded_move() {
        let mut m = concave_top_hex();
        let q = crate::mesh::quality::element_quality(CellKind::Hexahedron, &m.cell_points(&m.cells[0]));
        assert!(!q.irregular && (q.max_corner_angle_deg - 185.475).abs() < 1e-3, "{q:?}");
        let r = repair(&mut m, &RepairParams::default()).unwrap();
        assert_eq!((r.irregular_before, r.irregular_after), (0, 0), "{r:?}");
        assert_eq!((r.corner_angle_errors_before, r.corner_angle_errors_after), (1, 0), "{r:?}");
        assert!(r.repaired && r.exempt == 0);
        // One node, node 6 (every node of a lone hexahedron is on the surface), inside its ball:
        // 0.3 × its shortest edge |6-5| = √0.5825 mm (the 0.5 mm surface cap does not bind).
        assert_eq!((r.nodes_moved, r.surface_nodes_moved), (1, 1), "{r:?}");
        let bound = 0.3 * 0.5825f64.sqrt();
        assert!(r.max_move_mm > 0.0 && r.max_move_mm <= bound + 1e-12, "{r:?}");
        assert_eq!((r.mean_move_mm, r.max_surface_move_mm), (r.max_move_mm, r.max_move_mm));
        let moved = dist(m.points[6], [0.4, 0.4, 1.25]);
        assert_eq!(moved, r.max_move_mm);
        for (i, q) in m.points.iter().enumerate().filter(|(i, _)| *i != 6) {
            assert_eq!(*q, unit_hex().points[i], "node {i} untouched");
        }
        // Repaired to the target 179.4° (the shortest move meeting it, to bisection precision).
        let a = max_angle(&m);
        assert!(a <= 179.4 && a > 179.3, "max corner angle {a}");
        assert!(regularity(CellKind::Hexahedron, &m.cell_points(&m.cells[0])) >= 0.01);
        // Deterministic: the same input gives the same output, bit for bit.
        let mut again = concave_top_hex();
        assert_eq!(repair(&mut again, &RepairParams::default()).unwrap(), r);
        assert_eq!(again, m);
    }

    #[test]
    fn a_frozen_surface_leaves_a_surface_error_reported_not_hidden() {
        let mut m = concave_top_hex();
        let before = m.clone();
        let p = RepairParams { max_surface_move_mm: 0.0, ..Default::default() };
        let r = repair(&mut m, &p).unwrap();
        assert_eq!((r.corner_angle_errors_before, r.corner_angle_errors_after), (1, 1), "{r:?}");
        assert!(!r.repaired && r.nodes_moved == 0, "{r:?}");
        assert_eq!(m, before);
    }

    #[test]
    fn an_error_the_atlas_had_is_left_alone() {
        let atlas = concave_top_hex();
        let mut m = atlas.clone();
        let r = repair_morphed(&mut m, &atlas, &RepairParams::default()).unwrap();
        assert_eq!((r.exempt, r.corner_angle_errors_before, r.corner_angle_errors_after), (1, 1, 1), "{r:?}");
        assert!(r.repaired && r.nodes_moved == 0, "{r:?}");
        assert_eq!(m, atlas);
        let other = two_cubes();
        assert_eq!(
            repair_morphed(&mut m, &other, &RepairParams::default()),
            Err(RepairError::AtlasMismatch { atlas_cells: 2, mesh_cells: 1, first_difference: 0 })
        );
    }

    #[test]
    fn bad_parameters_are_errors() {
        let mut m = two_cubes();
        let p = RepairParams { max_move_fraction: 0.0, ..Default::default() };
        assert!(matches!(repair(&mut m, &p), Err(RepairError::Param { .. })));
        for p in [
            RepairParams { corner_angle_margin_deg: -0.1, ..Default::default() },
            RepairParams { corner_angle_margin_deg: 15.0, ..Default::default() },
            RepairParams { max_surface_move_mm: f64::NAN, ..Default::default() },
        ] {
            assert!(matches!(repair(&mut m, &p), Err(RepairError::Param { .. })), "{p:?}");
        }
    }
}
