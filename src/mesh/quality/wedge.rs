//! Quality of the linear wedge / triangular prism (VTK_WEDGE): triangles 0-1-2 and 3-4-5 (3 above
//! 0, ...), and — VTK 9's convention, which its cell validator and Verdict use — the right-hand
//! normal of (0, 1, 2) points towards (3, 4, 5). (Older VTK documents and meshio state the opposite
//! order; such wedges come out inverted here, on purpose.) Coordinates LPS mm.
//!
//! Isoparametric map (VTK's parametric coordinates, `r, s, t ∈ [0, 1]`):
//! `N = {1 − r − s, r, s} × {1 − t, t}`, so at a bottom corner `∂x/∂(r, s, t)` is
//! `(p1 − p0, p2 − p0, p_{i+3} − p_i)` and at a top corner `(p4 − p3, p5 − p3, p_i − p_{i−3})`.

use super::geom::{det3, edge_ratio, jacobian_ratio, normalized_det, sub, CornerAngles, V3};
use super::ElementQuality;
use crate::mesh::CellKind;

/// The 9 edges: bottom triangle, top triangle, the 3 vertical edges.
pub const WEDGE_EDGES: [[usize; 2]; 9] =
    [[0, 1], [1, 2], [2, 0], [3, 4], [4, 5], [5, 3], [0, 3], [1, 4], [2, 5]];

/// Edge vectors Verdict uses at each corner `k`: `det = (b − k) · ((a − k) × (c − k))` for
/// `[k, a, b, c]`; positive for a VTK-9-oriented wedge.
const VERDICT_CORNERS: [[usize; 4]; 6] =
    [[0, 1, 3, 2], [1, 2, 4, 0], [2, 0, 5, 1], [3, 0, 4, 5], [4, 1, 5, 3], [5, 3, 4, 2]];

/// Corner Jacobian determinants `det ∂x/∂(r, s, t)` at the 6 nodes (mm³; with VTK's `[0, 1]`
/// parametric coordinates this is the determinant of the edge vectors, as Verdict's
/// `wedge_jacobian` uses). 1 for the right unit wedge.
pub fn wedge_corner_jacobians(p: &[V3; 6]) -> [f64; 6] {
    let (b1, b2) = (sub(p[1], p[0]), sub(p[2], p[0]));
    let (t1, t2) = (sub(p[4], p[3]), sub(p[5], p[3]));
    let mut out = [0.0; 6];
    for i in 0..3 {
        out[i] = det3(b1, b2, sub(p[i + 3], p[i]));
        out[i + 3] = det3(t1, t2, sub(p[i + 3], p[i]));
    }
    out
}

/// Jacobian ratio `JR = min / max` of [`wedge_corner_jacobians`] (paper Eq. 19; −1 when `max ≤ 0`,
/// clipped to `[-1, 1]`). 1 for any prism whose top is a translate of its base.
pub fn wedge_jacobian_ratio(p: &[V3; 6]) -> f64 {
    jacobian_ratio(&wedge_corner_jacobians(p))
}

/// Verdict's wedge Jacobian: the minimum corner determinant (mm³). Source: Verdict `wedge_jacobian`.
pub fn wedge_jacobian(p: &[V3; 6]) -> f64 {
    wedge_corner_jacobians(p).into_iter().fold(f64::INFINITY, f64::min)
}

/// Verdict's wedge scaled Jacobian: `2/√3 · min_k det_k / (|a||b||c|)` over the 6 corners with the
/// three edges meeting there. Normalised for the equilateral prism (= 1), so a right-angle prism
/// gives `√(2/3) ≈ 0.816` and a fully inverted one down to `−2/√3 ≈ −1.155`.
///
/// Source: Verdict `wedge_scaled_jacobian` (VTK 9.7). Deviation: a corner with a zero-length edge
/// counts as 0 (Verdict divides by zero there).
pub fn wedge_scaled_jacobian(p: &[V3; 6]) -> f64 {
    let m = VERDICT_CORNERS
        .iter()
        .map(|&[k, a, b, c]| {
            let (va, vb, vc) = (sub(p[a], p[k]), sub(p[b], p[k]), sub(p[c], p[k]));
            // Verdict: vb · (va × vc) = det(vb, va, vc) = -det(va, vb, vc)
            -normalized_det(va, vb, vc)
        })
        .fold(f64::INFINITY, f64::min);
    m * 2.0 / 3f64.sqrt()
}

/// ANSYS-style aspect ratio as the reference defines it: longest / shortest of the 9 edges
/// (`VERDICT_DBL_MAX` for a zero-length edge). Equals Verdict `wedge_edge_ratio`.
pub fn wedge_edge_ratio(p: &[V3; 6]) -> f64 {
    edge_ratio(p, &WEDGE_EDGES)
}

fn corner_angles(p: &[V3; 6]) -> CornerAngles {
    let mut a = CornerAngles::new();
    a.triangle(p[0], p[1], p[2]);
    a.triangle(p[3], p[4], p[5]);
    a.quad(p[0], p[1], p[4], p[3]);
    a.quad(p[1], p[2], p[5], p[4]);
    a.quad(p[2], p[0], p[3], p[5]);
    a
}

/// Maximum face-corner angle (degrees) over the 2 triangles and the 3 quads (quads signed in their
/// plane, so a re-entrant corner exceeds 180°; reference `corner_angles`).
pub fn wedge_max_corner_angle(p: &[V3; 6]) -> f64 {
    corner_angles(p).max_deg()
}

/// Minimum face-corner angle (degrees), same corners as [`wedge_max_corner_angle`].
pub fn wedge_min_corner_angle(p: &[V3; 6]) -> f64 {
    corner_angles(p).min_deg()
}

/// Every metric of one wedge (see [`ElementQuality`]); the Table 1 value is the Jacobian ratio.
pub fn wedge_quality(p: &[V3; 6]) -> ElementQuality {
    let dets = wedge_corner_jacobians(p);
    let angles = corner_angles(p);
    let jr = jacobian_ratio(&dets);
    ElementQuality {
        kind: CellKind::Wedge,
        min_corner_jacobian: dets.iter().copied().fold(f64::INFINITY, f64::min),
        jacobian_ratio: jr,
        tetra_q: None,
        scaled_jacobian: wedge_scaled_jacobian(p),
        aspect_ratio: wedge_edge_ratio(p),
        max_corner_angle_deg: angles.max_deg(),
        min_corner_angle_deg: angles.min_deg(),
        irregular: jr <= 0.0 || jr.is_nan(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mesh::quality::geom::VERDICT_DBL_MAX;
    use crate::mesh::quality::testutil::{assert_close, RTOL};

    fn prism(base: [V3; 3], top_shift: V3) -> [V3; 6] {
        let t = |v: V3| [v[0] + top_shift[0], v[1] + top_shift[1], v[2] + top_shift[2]];
        [base[0], base[1], base[2], t(base[0]), t(base[1]), t(base[2])]
    }

    #[test]
    fn known_values_table() {
        let right = [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]];
        let s3 = 3f64.sqrt();
        let equi = [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.5, s3 / 2.0, 0.0]];
        let unit = prism(right, [0.0, 0.0, 1.0]);
        let mut partly = unit;
        partly[3] = [0.0, 0.0, -0.5]; // node 3 pushed through the base: corners 0 and 3 negative
        #[allow(clippy::type_complexity)]
        let rows: [(&str, [V3; 6], f64, f64, f64, f64); 5] = [
            // name, points, JR, scaled Jacobian, edge ratio, max corner angle
            ("right unit", unit, 1.0, (2.0f64 / 3.0).sqrt(), 2f64.sqrt(), 90.0),
            ("equilateral", prism(equi, [0.0, 0.0, 1.0]), 1.0, 1.0, 1.0, 90.0),
            // top shifted by (0.5, 0, 1): constant detJ; every corner's vertical edge has length √1.25
            (
                "sheared",
                prism(equi, [0.5, 0.0, 1.0]),
                1.0,
                2.0 / 5f64.sqrt(),
                1.25f64.sqrt(),
                180.0 - 2f64.atan().to_degrees(),
            ),
            ("inverted", prism(right, [0.0, 0.0, -1.0]), -1.0, -2.0 / s3, 2f64.sqrt(), 90.0),
            ("flat", prism(right, [0.0, 0.0, 0.0]), -1.0, 0.0, VERDICT_DBL_MAX, 180.0),
        ];
        for (name, p, jr, sj, er, ang) in rows {
            assert_close(wedge_jacobian_ratio(&p), jr, RTOL, 1e-12, &format!("{name} JR"));
            assert_close(wedge_scaled_jacobian(&p), sj, RTOL, 1e-12, &format!("{name} SJ"));
            assert_close(wedge_edge_ratio(&p), er, RTOL, 1e-12, &format!("{name} edge ratio"));
            assert_close(wedge_max_corner_angle(&p), ang, RTOL, 1e-9, &format!("{name} max angle"));
            assert_eq!(wedge_quality(&p).irregular, jr <= 0.0, "{name} irregular");
        }
        // Partly inverted: corners 0 and 3 have detJ -0.5, the others 1; corner 0's edges are
        // orthogonal, so SJ reaches the floor -2/√3; the side quad 0-1-4-3 folds over (> 180°).
        assert_close(wedge_jacobian_ratio(&partly), -0.5, RTOL, 0.0, "partly JR");
        assert_close(wedge_scaled_jacobian(&partly), -2.0 / s3, RTOL, 0.0, "partly SJ");
        assert_close(wedge_edge_ratio(&partly), 13f64.sqrt(), RTOL, 0.0, "partly edge ratio");
        assert!(wedge_max_corner_angle(&partly) > 180.0);
        assert!(wedge_quality(&partly).irregular);
    }

    #[test]
    fn corner_jacobians_follow_the_isoparametric_map() {
        // A wedge whose top triangle is scaled by 0.5 about node 3's column: detJ varies linearly.
        let p = [
            [0.0, 0.0, 0.0],
            [2.0, 0.0, 0.0],
            [0.0, 2.0, 0.0],
            [0.0, 0.0, 1.0],
            [1.0, 0.0, 1.0],
            [0.0, 1.0, 1.0],
        ];
        // bottom: det(b1, b2, vertical) = 4·1 at node 0; at node 1 vertical = (-1, 0, 1): 4·1.
        // top: det(t1, t2, vertical) = 1·1.
        let d = wedge_corner_jacobians(&p);
        let want = [4.0, 4.0, 4.0, 1.0, 1.0, 1.0];
        for (g, w) in d.iter().zip(want) {
            assert_close(*g, w, RTOL, 0.0, "corner detJ");
        }
        assert_close(wedge_jacobian_ratio(&p), 0.25, RTOL, 0.0, "JR");
        assert_close(wedge_jacobian(&p), 1.0, RTOL, 0.0, "Verdict jacobian");
    }

    /// The smallest face corner, as `wedge_quality` reports it: 45° for the right unit prism (its
    /// triangles' acute corners), 60° for the equilateral one.
    #[test]
    fn min_corner_angles_of_known_wedges() {
        let right = [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]];
        let equi = [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.5, 3f64.sqrt() / 2.0, 0.0]];
        for (name, base, want) in [("right unit", right, 45.0), ("equilateral", equi, 60.0)] {
            let p = prism(base, [0.0, 0.0, 1.0]);
            assert_close(wedge_min_corner_angle(&p), want, RTOL, 1e-9, name);
            assert_eq!(wedge_quality(&p).min_corner_angle_deg, wedge_min_corner_angle(&p));
        }
    }
}
