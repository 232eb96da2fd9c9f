//! Quality of the linear tetrahedron (VTK_TETRA): nodes 0-3, the right-hand normal of (0, 1, 2)
//! points towards node 3 (positive volume). Coordinates LPS mm.

use super::geom::{
    cross, det3, edge_ratio, fix_range, jacobian_ratio, nan_min, norm, norm2, sub, CornerAngles, V3,
    VERDICT_DBL_MAX, VERDICT_DBL_MIN,
};
use super::ElementQuality;
use crate::mesh::CellKind;

/// The 6 edges (node pairs), in Verdict's order.
pub const TETRA_EDGES: [[usize; 2]; 6] = [[0, 1], [1, 2], [2, 0], [0, 3], [1, 3], [2, 3]];

/// The 4 triangular faces, VTK order (outward normals for a positive tetrahedron).
pub const TETRA_FACES: [[usize; 3]; 4] = [[0, 1, 3], [1, 2, 3], [2, 0, 3], [0, 2, 1]];

/// Jacobian `det[p1 − p0, p2 − p0, p3 − p0]` (mm³) = 6 × signed volume. A linear tetrahedron has the
/// same Jacobian at every node, so this is its corner detJ (edge-vector convention).
///
/// Source: Verdict `tet_jacobian` (Stimpson et al., *The Verdict Geometric Quality Library*,
/// SAND2007-1751, §6.10).
pub fn tetra_jacobian(p: &[V3; 4]) -> f64 {
    det3(sub(p[1], p[0]), sub(p[2], p[0]), sub(p[3], p[0]))
}

/// Signed volume (mm³): `tetra_jacobian / 6`, negative when inverted.
pub fn tetra_volume(p: &[V3; 4]) -> f64 {
    tetra_jacobian(p) / 6.0
}

/// Sum of the four face areas (mm²).
fn face_area_sum(p: &[V3; 4]) -> f64 {
    TETRA_FACES.iter().map(|&[a, b, c]| 0.5 * norm(cross(sub(p[b], p[a]), sub(p[c], p[a])))).sum()
}

fn longest_edge2(p: &[V3; 4]) -> f64 {
    TETRA_EDGES.iter().map(|&[a, b]| norm2(sub(p[b], p[a]))).fold(0.0, f64::max)
}

/// The paper's tetrahedron quality `Q = 2·√6·R_in / L_max` (Bijar et al., "Mesh Quality Assessment",
/// after refs. 18, 21), with `R_in = 3V / S` the inscribed-sphere radius (V the **signed** volume,
/// S the sum of the face areas) and `L_max` the longest edge.
///
/// `Q = 1` for the regular tetrahedron, `0 < Q < 1` otherwise, `Q ≤ 0` for flat or inverted ones
/// (reference `jr` definition). `Q = 1 / tetra_aspect_ratio` for a positive tetrahedron. A
/// tetrahedron collapsed to a point (S = 0 or L_max = 0) gives 0.
pub fn tetra_q(p: &[V3; 4]) -> f64 {
    let s = face_area_sum(p);
    let l = longest_edge2(p).sqrt();
    if !(s > 0.0 && l > 0.0) {
        return 0.0;
    }
    // 2√6 · (3 · det/6) / S / L = √6 · det / (S · L)
    6f64.sqrt() * tetra_jacobian(p) / (s * l)
}

/// Verdict's tetrahedron aspect ratio `L_max / (2·√6·R_in)` (with |V|): 1 for the regular
/// tetrahedron, growing without bound as it flattens; `VERDICT_DBL_MAX` when `|det| < 1e-30`.
///
/// Source: Verdict `tet_aspect_ratio` (SAND2007-1751 §6.2; P. Pébay's definition).
pub fn tetra_aspect_ratio(p: &[V3; 4]) -> f64 {
    let det = tetra_jacobian(p);
    if det.abs() < VERDICT_DBL_MIN {
        return VERDICT_DBL_MAX;
    }
    // √6/12 · L_max · (2S) / |det|
    fix_range(6f64.sqrt() / 12.0 * longest_edge2(p).sqrt() * 2.0 * face_area_sum(p) / det.abs())
}

/// Verdict's scaled Jacobian `√2 · det / max_k(product of the three edge lengths at node k)`:
/// 1 for the regular tetrahedron, 0 when flat, negative when inverted, in `[-1, 1]`.
///
/// Source: Verdict `tet_scaled_jacobian` (SAND2007-1751 §6.11). Deviation: a tetrahedron with every
/// length product `< 1e-30` (collapsed) gives 0 here, where Verdict returns `VERDICT_DBL_MAX`.
pub fn tetra_scaled_jacobian(p: &[V3; 4]) -> f64 {
    let l = TETRA_EDGES.map(|[a, b]| norm2(sub(p[b], p[a])));
    // Edges at node 0: 0,2,3; node 1: 0,1,4; node 2: 1,2,5; node 3: 3,4,5.
    let prods = [l[0] * l[2] * l[3], l[0] * l[1] * l[4], l[1] * l[2] * l[5], l[3] * l[4] * l[5]];
    let jac = tetra_jacobian(p);
    let lp = prods.iter().copied().fold(0.0, f64::max).sqrt().max(jac.abs());
    if lp < VERDICT_DBL_MIN {
        return 0.0;
    }
    2f64.sqrt() * jac / lp
}

/// ANSYS-style aspect ratio as the reference defines it (`edge_ratio_np`): longest / shortest of
/// the 6 edges; `VERDICT_DBL_MAX` for a zero-length edge. Equals Verdict `tet_edge_ratio`.
pub fn tetra_edge_ratio(p: &[V3; 4]) -> f64 {
    edge_ratio(p, &TETRA_EDGES)
}

fn corner_angles(p: &[V3; 4]) -> CornerAngles {
    let mut a = CornerAngles::new();
    for &[i, j, k] in &TETRA_FACES {
        a.triangle(p[i], p[j], p[k]);
    }
    a
}

/// Maximum face-corner angle (degrees) over the 12 corners of the 4 triangular faces (reference
/// `corner_angles`: `arccos` of the normalised edge dot product; a zero-length edge gives 180°).
pub fn tetra_max_corner_angle(p: &[V3; 4]) -> f64 {
    corner_angles(p).max_deg()
}

/// Minimum face-corner angle (degrees), same corners as [`tetra_max_corner_angle`].
pub fn tetra_min_corner_angle(p: &[V3; 4]) -> f64 {
    corner_angles(p).min_deg()
}

/// Interior dihedral angles (degrees) at the 6 edges, in [`TETRA_EDGES`] order: the angle between
/// the projections of the two opposite nodes onto the plane normal to the edge (reference
/// `tet_dihedral`; this is the true dihedral angle, unlike Verdict's `tet_minimum_angle`).
pub fn tetra_dihedral_angles(p: &[V3; 4]) -> [f64; 6] {
    TETRA_EDGES.map(|[a, b]| {
        let (k, l) = match (a.min(b), a.max(b)) {
            (0, 1) => (2, 3),
            (1, 2) => (0, 3),
            (0, 2) => (1, 3),
            (0, 3) => (1, 2),
            (1, 3) => (0, 2),
            _ => (0, 1), // (2, 3)
        };
        let e = sub(p[b], p[a]);
        let e2 = norm2(e);
        let proj = |q: V3| {
            let w = sub(q, p[a]);
            if e2 > 0.0 {
                let t = super::geom::dot(w, e) / e2;
                sub(w, super::geom::scale(e, t))
            } else {
                w
            }
        };
        let (u, v) = (proj(p[k]), proj(p[l]));
        norm(cross(u, v)).atan2(super::geom::dot(u, v)).to_degrees()
    })
}

/// Every metric of one tetrahedron (see [`ElementQuality`]). The Table 1 value is [`tetra_q`];
/// the Jacobian ratio of a linear tetrahedron is 1 (or −1 when inverted or flat), as the paper notes.
pub fn tetra_quality(p: &[V3; 4]) -> ElementQuality {
    // One set of edge vectors for every metric (the same floating-point operations, hence the same
    // values, as the separate functions above).
    let e = TETRA_EDGES.map(|[a, b]| sub(p[b], p[a]));
    let l = e.map(norm2);
    let neg = |v: V3| [-v[0], -v[1], -v[2]];
    let jac = det3(e[0], neg(e[2]), e[3]);
    let s = [cross(e[0], e[3]), cross(e[1], e[4]), cross(e[2], e[5]), cross(neg(e[2]), e[0])]
        .iter()
        .map(|c| 0.5 * norm(*c))
        .sum::<f64>();
    let (lo, hi) = l.iter().fold((f64::INFINITY, 0.0f64), |(lo, hi), &x| (nan_min(lo, x), hi.max(x)));
    let lmax = hi.sqrt();
    let q = if s > 0.0 && lmax > 0.0 { 6f64.sqrt() * jac / (s * lmax) } else { 0.0 };
    let prods = [l[0] * l[2] * l[3], l[0] * l[1] * l[4], l[1] * l[2] * l[5], l[3] * l[4] * l[5]];
    let lp = prods.iter().copied().fold(0.0, f64::max).sqrt().max(jac.abs());
    let sj = if lp < VERDICT_DBL_MIN { 0.0 } else { 2f64.sqrt() * jac / lp };
    let er = if lo >= VERDICT_DBL_MIN { fix_range((hi / lo).sqrt()) } else { VERDICT_DBL_MAX };
    // Face corners as (edge, negated) pairs, faces in TETRA_FACES order.
    const CORNERS: [[(usize, bool); 2]; 12] = [
        [(0, false), (3, false)],
        [(4, false), (0, true)],
        [(3, true), (4, true)],
        [(1, false), (4, false)],
        [(5, false), (1, true)],
        [(4, true), (5, true)],
        [(2, false), (5, false)],
        [(3, false), (2, true)],
        [(5, true), (3, true)],
        [(2, true), (0, false)],
        [(1, true), (2, false)],
        [(0, true), (1, false)],
    ];
    let mut angles = CornerAngles::new();
    let pick = |(i, n): (usize, bool)| if n { neg(e[i]) } else { e[i] };
    for [a, b] in CORNERS {
        angles.triangle_corner(pick(a), pick(b), l[a.0], l[b.0]);
    }
    ElementQuality {
        kind: CellKind::Tetra,
        min_corner_jacobian: jac,
        jacobian_ratio: jacobian_ratio(&[jac]),
        tetra_q: Some(q),
        scaled_jacobian: sj,
        aspect_ratio: er,
        max_corner_angle_deg: angles.max_deg(),
        min_corner_angle_deg: angles.min_deg(),
        irregular: q <= 0.0 || q.is_nan(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mesh::quality::testutil::{assert_close, RTOL};

    fn regular() -> [V3; 4] {
        let s = 3f64.sqrt();
        [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.5, s / 2.0, 0.0], [0.5, s / 6.0, (2.0f64 / 3.0).sqrt()]]
    }

    fn corner() -> [V3; 4] {
        [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]
    }

    #[test]
    fn known_values_table() {
        let r = regular();
        let c = corner();
        let mut inv = r;
        inv.swap(1, 2);
        let mut flat = r;
        flat[3][2] = 0.0;
        let sliver = [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [1.0, 1.0, 0.0], [0.0, 1.0, 1e-3]];
        let two_v_reg = (2.0f64).sqrt() / 2.0; // det of the unit regular tet = 6 · √2/12
        #[allow(clippy::type_complexity)]
        let rows: [(&str, [V3; 4], f64, f64, f64, f64, f64); 4] = [
            // name, points, jacobian, Q, scaled Jacobian, edge ratio, max corner angle
            ("regular", r, two_v_reg, 1.0, 1.0, 1.0, 60.0),
            // right-corner tet: R_in = 1/(3+√3), L_max = √2
            (
                "corner",
                c,
                1.0,
                2.0 * 6f64.sqrt() / (3.0 + 3f64.sqrt()) / 2f64.sqrt(),
                2f64.sqrt() / 2.0,
                2f64.sqrt(),
                90.0,
            ),
            ("inverted", inv, -two_v_reg, -1.0, -1.0, 1.0, 60.0),
            ("flat", flat, 0.0, 0.0, 0.0, 3f64.sqrt(), 120.0),
        ];
        for (name, p, jac, q, sj, er, ang) in rows {
            assert_close(tetra_jacobian(&p), jac, RTOL, 1e-12, &format!("{name} jacobian"));
            assert_close(tetra_q(&p), q, RTOL, 1e-12, &format!("{name} Q"));
            assert_close(tetra_scaled_jacobian(&p), sj, RTOL, 1e-12, &format!("{name} scaled Jacobian"));
            assert_close(tetra_edge_ratio(&p), er, RTOL, 1e-12, &format!("{name} edge ratio"));
            assert_close(tetra_max_corner_angle(&p), ang, RTOL, 1e-9, &format!("{name} max angle"));
        }
        // The sliver: nearly flat, Q tiny but positive, Verdict aspect ratio = 1/Q.
        let q = tetra_q(&sliver);
        assert!(q > 0.0 && q < 0.01, "{q}");
        assert_close(tetra_aspect_ratio(&sliver), 1.0 / q, RTOL, 0.0, "sliver aspect ratio");
        assert_eq!(tetra_aspect_ratio(&flat), VERDICT_DBL_MAX);
        assert!(tetra_quality(&flat).irregular && tetra_quality(&inv).irregular);
        assert!(!tetra_quality(&sliver).irregular && !tetra_quality(&r).irregular);
    }

    #[test]
    fn q_is_one_over_verdict_aspect_ratio_and_invariant() {
        // Sheared / stretched tets: Q · AR = 1, and Q is invariant under rotation, translation, scale.
        let shapes: [[V3; 4]; 3] = [
            [[0.0, 0.0, 0.0], [3.0, 0.0, 0.0], [0.2, 1.0, 0.0], [0.5, 0.3, 0.4]],
            [[1.0, 2.0, 3.0], [1.5, 2.1, 3.0], [1.1, 2.9, 3.2], [1.3, 2.4, 4.7]],
            corner(),
        ];
        for p in shapes {
            let q = tetra_q(&p);
            assert_close(q * tetra_aspect_ratio(&p), 1.0, 1e-13, 0.0, "Q·AR");
            let (c, s) = (0.3f64.cos(), 0.3f64.sin());
            let moved =
                p.map(|v| [2.0 * (c * v[0] - s * v[1]) + 7.0, 2.0 * (s * v[0] + c * v[1]) - 1.0, 2.0 * v[2]]);
            assert_close(tetra_q(&moved), q, 1e-12, 0.0, "Q invariance");
            assert_close(
                tetra_scaled_jacobian(&moved),
                tetra_scaled_jacobian(&p),
                1e-12,
                0.0,
                "SJ invariance",
            );
        }
    }

    #[test]
    fn fused_record_equals_the_separate_functions() {
        let mut seed = 7u64;
        let mut rnd = || {
            seed = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            (seed >> 11) as f64 / (1u64 << 53) as f64 * 4.0 - 2.0
        };
        let mut shapes: Vec<[V3; 4]> = vec![regular(), corner()];
        for _ in 0..200 {
            shapes.push(std::array::from_fn(|_| [rnd(), rnd(), rnd()]));
        }
        let mut flat = regular();
        flat[3][2] = 0.0;
        shapes.push(flat);
        shapes.push([[0.0; 3]; 4]);
        for p in shapes {
            let e = tetra_quality(&p);
            assert_eq!(e.min_corner_jacobian, tetra_jacobian(&p));
            assert_eq!(e.tetra_q, Some(tetra_q(&p)));
            assert_eq!(e.scaled_jacobian, tetra_scaled_jacobian(&p));
            assert_eq!(e.aspect_ratio, tetra_edge_ratio(&p));
            assert_eq!(e.max_corner_angle_deg, tetra_max_corner_angle(&p));
            assert_eq!(e.min_corner_angle_deg, tetra_min_corner_angle(&p));
        }
    }

    #[test]
    fn dihedral_angles_of_known_tets() {
        let reg = tetra_dihedral_angles(&regular());
        for d in reg {
            assert_close(d, (1.0f64 / 3.0).acos().to_degrees(), 1e-12, 0.0, "regular dihedral");
        }
        // Corner tet: 90° at the three edges through node 0, arccos(1/√3) at the other three.
        let c = tetra_dihedral_angles(&corner());
        let other = (1.0 / 3f64.sqrt()).acos().to_degrees();
        let want = [90.0, other, 90.0, 90.0, other, other];
        for (g, w) in c.iter().zip(want) {
            assert_close(*g, w, 1e-12, 1e-12, "corner dihedral");
        }
    }

    /// Verdict's cut-off for a flat tetrahedron is strict: at `|det| = 1e-30` exactly the aspect ratio
    /// is still computed (√6/12 · √2 · 2 · 1 / 1e-30 = 1e30/√3, below the 1e30 cap); only below it is
    /// the answer the cap itself.
    #[test]
    fn the_flat_tetrahedron_cut_off_is_strict_at_verdicts_minimum() {
        let at = |h: f64| [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, h]];
        assert_eq!(tetra_jacobian(&at(VERDICT_DBL_MIN)), VERDICT_DBL_MIN);
        assert_close(
            tetra_aspect_ratio(&at(VERDICT_DBL_MIN)),
            1e30 / 3f64.sqrt(),
            1e-12,
            0.0,
            "at the cut-off",
        );
        assert_eq!(tetra_aspect_ratio(&at(0.5 * VERDICT_DBL_MIN)), VERDICT_DBL_MAX);
    }

    /// Signed volume: 1/6 for the unit corner tetrahedron, 8/6 at twice its size, negative inverted.
    #[test]
    fn tetra_volume_is_the_signed_sixth_of_the_jacobian() {
        let unit = [[0.0; 3], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
        assert_close(tetra_volume(&unit), 1.0 / 6.0, RTOL, 0.0, "unit");
        assert_close(tetra_volume(&unit.map(|p| p.map(|v| 2.0 * v))), 8.0 / 6.0, RTOL, 0.0, "doubled");
        assert_close(tetra_volume(&[unit[0], unit[2], unit[1], unit[3]]), -1.0 / 6.0, RTOL, 0.0, "inverted");
    }

    /// A tetrahedron on a line (every face of zero area, its longest edge not) has Q = 0, not 0/0;
    /// so has one collapsed to a point.
    #[test]
    fn a_tetrahedron_on_a_line_has_zero_quality() {
        let line = [[0.0; 3], [1.0, 0.0, 0.0], [2.0, 0.0, 0.0], [3.0, 0.0, 0.0]];
        assert_eq!(tetra_q(&line), 0.0);
        assert_eq!(tetra_quality(&line).tetra_q, Some(0.0));
        assert_eq!(tetra_q(&[[1.0; 3]; 4]), 0.0);
    }

    /// At a zero-length edge the dihedral angle is the angle between the two other nodes, seen from
    /// the collapsed edge (nothing to project out), not 0/0.
    #[test]
    fn the_dihedral_angle_at_a_collapsed_edge_is_the_angle_between_its_opposite_nodes() {
        let collapsed = [[0.0; 3], [0.0; 3], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]];
        assert_close(tetra_dihedral_angles(&collapsed)[0], 90.0, RTOL, 1e-12, "edge 0-1");
    }

    /// A node at NaN makes the aspect ratio unbounded, in `tetra_quality` as in `tetra_edge_ratio`
    /// (`f64::min` would drop the NaN edges and rate the others).
    #[test]
    fn a_nan_node_gives_an_unbounded_aspect_ratio() {
        let p = [[0.0; 3], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, f64::NAN]];
        assert_eq!(tetra_edge_ratio(&p), VERDICT_DBL_MAX);
        assert_eq!(tetra_quality(&p).aspect_ratio, VERDICT_DBL_MAX);
        assert!(tetra_quality(&p).irregular);
    }

    /// Verdict's collapsed cut-off is strict: a sliver whose largest edge-length product is exactly
    /// `VERDICT_DBL_MIN²` (three 1e-10 mm edges at its apex, the base 1e-19 mm across) still has its
    /// scaled Jacobian, in `tetra_quality` as in `tetra_scaled_jacobian`; at half its size it is 0.
    #[test]
    fn the_scaled_jacobian_cut_off_is_strict_at_verdicts_minimum() {
        let (d, e) = (1e-10, 1e-19);
        let sliver = [[d, 0.0, 0.0], [d, 0.0, e], [d, e, 0.0], [0.0; 3]];
        let want = 2f64.sqrt() * tetra_jacobian(&sliver) / VERDICT_DBL_MIN;
        assert!(want > 0.0, "{want}");
        assert_eq!(tetra_scaled_jacobian(&sliver), want);
        assert_eq!(tetra_quality(&sliver).scaled_jacobian, want);
        let half = sliver.map(|p| p.map(|v| 0.5 * v));
        assert_eq!(tetra_scaled_jacobian(&half), 0.0);
        assert_eq!(tetra_quality(&half).scaled_jacobian, 0.0);
    }
}
