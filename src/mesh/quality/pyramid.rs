//! Quality of the linear pyramid (VTK_PYRAMID): base quad 0-1-2-3 whose right-hand normal points
//! to the apex 4. Coordinates LPS mm.
//!
//! # The apex rule
//! A pyramid is the degenerate hexahedron `x(ξ, η, ζ) = (1 − ζ)/2 · B(ξ, η) + (1 + ζ)/2 · A` on
//! `[-1, 1]³` (B the bilinear base, A the apex). Its Jacobian determinant is
//! `detJ = ((1 − ζ)/2)² · f(ξ, η)` with `f = det(∂B/∂ξ, ∂B/∂η, (A − B)/2)`, which vanishes at the apex
//! for every shape. Following ANSYS ("base corner nodes and near apex node, apex factored so that a
//! pyramid with all edges equal gives JR = 1") and the reference (`jr_sampling_points`), the five
//! sampling points are `f` at the four base corners (= detJ there) and `f` at `(ξ, η) = (0, 0)` — the
//! apex value with the vanishing factor divided out.

use super::geom::{add, det3, edge_ratio, jacobian_ratio, scale, sub, CornerAngles, V3};
use super::tetra::{tetra_jacobian, tetra_scaled_jacobian};
use super::ElementQuality;
use crate::mesh::CellKind;

/// The 8 edges (4 base, then the 4 to the apex), Verdict's order.
pub const PYRAMID_EDGES: [[usize; 2]; 8] = [[0, 1], [1, 2], [2, 3], [3, 0], [0, 4], [1, 4], [2, 4], [3, 4]];

/// The 4 tetrahedra Verdict splits a pyramid into (`make_pyramid_tets`).
const VERDICT_TETS: [[usize; 4]; 4] = [[0, 1, 2, 4], [0, 2, 3, 4], [0, 1, 3, 4], [1, 2, 3, 4]];

/// Corner Jacobian determinants (mm³, edge-vector convention: 8 × the isoparametric `f` above):
/// `[0..4]` at the base corners, `det(p_{i+1} − p_i, p_{i−1} − p_i, p4 − p_i)`; `[4]` the apex rule,
/// `det(u/2, v/2, p4 − c)` with `u = p1 + p2 − p0 − p3`, `v = p2 + p3 − p0 − p1` (the base's ξ and η
/// directions at its centre) and `c` the base centroid. For a square base of side a and height h all
/// five equal `a²h`.
pub fn pyramid_corner_jacobians(p: &[V3; 5]) -> [f64; 5] {
    let mut out = [0.0; 5];
    for (i, o) in out.iter_mut().take(4).enumerate() {
        let (next, prev) = ((i + 1) % 4, (i + 3) % 4);
        *o = det3(sub(p[next], p[i]), sub(p[prev], p[i]), sub(p[4], p[i]));
    }
    let u = sub(add(p[1], p[2]), add(p[0], p[3]));
    let v = sub(add(p[2], p[3]), add(p[0], p[1]));
    let c = scale(add(add(p[0], p[1]), add(p[2], p[3])), 0.25);
    out[4] = det3(scale(u, 0.5), scale(v, 0.5), sub(p[4], c));
    out
}

/// Jacobian ratio `JR = min / max` of [`pyramid_corner_jacobians`] (paper Eq. 19; −1 when
/// `max ≤ 0`, clipped to `[-1, 1]`). 1 for the pyramid with all edges equal.
pub fn pyramid_jacobian_ratio(p: &[V3; 5]) -> f64 {
    jacobian_ratio(&pyramid_corner_jacobians(p))
}

/// Verdict's pyramid Jacobian: the minimum [`tetra_jacobian`] of the four tetrahedra
/// (0,1,2,4), (0,2,3,4), (0,1,3,4), (1,2,3,4) (mm³). Source: Verdict `pyramid_jacobian`.
pub fn pyramid_jacobian(p: &[V3; 5]) -> f64 {
    VERDICT_TETS.iter().map(|t| tetra_jacobian(&t.map(|i| p[i]))).fold(f64::INFINITY, f64::min)
}

/// Verdict's pyramid scaled Jacobian: `m = √2 · min_k SJ(tet_k)` over the four tetrahedra of
/// [`pyramid_jacobian`]; `0` if `min ≤ 0` (Verdict never returns a negative value here), `m` if
/// `m < 1`, else `2 − m`. 1 for the pyramid with all edges equal.
///
/// Source: Verdict `pyramid_scaled_jacobian` (VTK 9.7's Verdict).
pub fn pyramid_scaled_jacobian(p: &[V3; 5]) -> f64 {
    let m =
        VERDICT_TETS.iter().map(|t| tetra_scaled_jacobian(&t.map(|i| p[i]))).fold(f64::INFINITY, f64::min);
    if m <= 0.0 || m.is_nan() {
        return 0.0;
    }
    let m = m * 2.0f64.sqrt();
    if m < 1.0 {
        m
    } else {
        2.0 - m
    }
}

/// ANSYS-style aspect ratio as the reference defines it: longest / shortest of the 8 edges
/// (`VERDICT_DBL_MAX` for a zero-length edge). Verdict has no pyramid aspect ratio.
pub fn pyramid_edge_ratio(p: &[V3; 5]) -> f64 {
    edge_ratio(p, &PYRAMID_EDGES)
}

fn corner_angles(p: &[V3; 5]) -> CornerAngles {
    let mut a = CornerAngles::new();
    a.quad(p[0], p[1], p[2], p[3]);
    for i in 0..4 {
        a.triangle(p[i], p[(i + 1) % 4], p[4]);
    }
    a
}

/// Maximum face-corner angle (degrees) over the base quad (signed in its plane, so a re-entrant
/// corner exceeds 180°) and the 4 triangles (reference `corner_angles`).
pub fn pyramid_max_corner_angle(p: &[V3; 5]) -> f64 {
    corner_angles(p).max_deg()
}

/// Minimum face-corner angle (degrees), same corners as [`pyramid_max_corner_angle`].
pub fn pyramid_min_corner_angle(p: &[V3; 5]) -> f64 {
    corner_angles(p).min_deg()
}

/// Every metric of one pyramid (see [`ElementQuality`]); the Table 1 value is the Jacobian ratio.
pub fn pyramid_quality(p: &[V3; 5]) -> ElementQuality {
    let dets = pyramid_corner_jacobians(p);
    let angles = corner_angles(p);
    let jr = jacobian_ratio(&dets);
    ElementQuality {
        kind: CellKind::Pyramid,
        min_corner_jacobian: dets.iter().copied().fold(f64::INFINITY, f64::min),
        jacobian_ratio: jr,
        tetra_q: None,
        scaled_jacobian: pyramid_scaled_jacobian(p),
        aspect_ratio: pyramid_edge_ratio(p),
        max_corner_angle_deg: angles.max_deg(),
        min_corner_angle_deg: angles.min_deg(),
        irregular: jr <= 0.0 || jr.is_nan(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mesh::quality::testutil::{assert_close, RTOL};

    /// Square base of side 2 centred at the origin, apex at height h.
    fn square(h: f64) -> [V3; 5] {
        [[-1.0, -1.0, 0.0], [1.0, -1.0, 0.0], [1.0, 1.0, 0.0], [-1.0, 1.0, 0.0], [0.0, 0.0, h]]
    }

    #[test]
    fn known_values_table() {
        let s2 = 2f64.sqrt();
        let regular = square(s2); // all 8 edges of length 2
        let tall = square(4.0);
        let mut sheared = square(s2);
        sheared[4] = [1.0, 1.0, s2]; // apex above corner 2
        let flat = square(0.0);
        let inverted = square(-s2);
        // Base corner 2 pulled beyond the diagonal: the base becomes a dart (re-entrant corner).
        let mut dart = square(1.0);
        dart[2] = [-0.5, -0.5, 0.0];
        #[allow(clippy::type_complexity)]
        let rows: [(&str, [V3; 5], f64, f64, f64, f64); 5] = [
            // name, points, JR, scaled Jacobian, edge ratio, max corner angle
            ("regular", regular, 1.0, 1.0, 1.0, 90.0),
            // tall: every sample is 4h; all four sub-tets have SJ √2·16/18^1.5
            ("tall", tall, 1.0, 32.0 / 18f64.powf(1.5), 18f64.sqrt() / 2.0, 90.0),
            // apex over corner 2: base is planar so every sample is still 4h (JR = 1), but the
            // worst sub-tet (0,1,3,4) has SJ = √2·4√2/√360, so the pyramid value is 4/(3√5)
            ("sheared", sheared, 1.0, 4.0 / (3.0 * 5f64.sqrt()), 5f64.sqrt(), 90.0),
            // apex in the base plane: all samples 0 -> JR = -1; SJ clamped to 0
            ("flat", flat, -1.0, 0.0, s2, 90.0),
            ("inverted", inverted, -1.0, 0.0, 1.0, 90.0),
        ];
        for (name, p, jr, sj, er, ang) in rows {
            assert_close(pyramid_jacobian_ratio(&p), jr, RTOL, 1e-12, &format!("{name} JR"));
            assert_close(pyramid_scaled_jacobian(&p), sj, RTOL, 1e-12, &format!("{name} SJ"));
            assert_close(pyramid_edge_ratio(&p), er, RTOL, 1e-12, &format!("{name} edge ratio"));
            assert_close(pyramid_max_corner_angle(&p), ang, RTOL, 1e-9, &format!("{name} max angle"));
        }
        assert!(pyramid_quality(&flat).irregular && pyramid_quality(&inverted).irregular);
        assert!(!pyramid_quality(&sheared).irregular && !pyramid_quality(&tall).irregular);
        assert!(pyramid_max_corner_angle(&dart) > 180.0);
        assert!(pyramid_quality(&dart).irregular, "a dart base has a negative base-corner detJ");
    }

    #[test]
    fn corner_jacobians_of_square_pyramid() {
        let h = 0.7;
        let d = pyramid_corner_jacobians(&square(h));
        for v in d {
            assert_close(v, 4.0 * h, RTOL, 0.0, "a²h");
        }
        // Verdict's Jacobian: each of the four sub-tetrahedra has det 2·2·h = 4h.
        assert_close(pyramid_jacobian(&square(h)), 4.0 * h, RTOL, 0.0, "Verdict jacobian");
    }

    /// The smallest face corner, as `pyramid_quality` reports it: 60° for the pyramid with all edges
    /// equal (equilateral sides), the apex angle `2 asin(1/√18)` of the tall one's sides (base 2, sides √18).
    #[test]
    fn min_corner_angles_of_known_pyramids() {
        let apex = 2.0 * (1.0 / 18f64.sqrt()).asin().to_degrees();
        for (name, p, want) in [("regular", square(2f64.sqrt()), 60.0), ("tall", square(4.0), apex)] {
            assert_close(pyramid_min_corner_angle(&p), want, RTOL, 1e-9, name);
            assert_eq!(pyramid_quality(&p).min_corner_angle_deg, pyramid_min_corner_angle(&p));
        }
    }
}
