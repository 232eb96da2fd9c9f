//! Quality of the linear hexahedron (VTK_HEXAHEDRON): bottom quad 0-1-2-3 whose right-hand normal
//! points to the top quad 4-5-6-7 (4 above 0, ...). Trilinear isoparametric map on `[-1, 1]³`.
//! Coordinates LPS mm.

use super::geom::{
    add, det3, edge_ratio, jacobian_ratio, normalized_det, sub, CornerAngles, V3, VERDICT_DBL_MAX,
};
use super::ElementQuality;
use crate::mesh::CellKind;

/// The 12 edges (bottom, top, vertical), Verdict's order.
pub const HEXAHEDRON_EDGES: [[usize; 2]; 12] =
    [[0, 1], [1, 2], [2, 3], [3, 0], [4, 5], [5, 6], [6, 7], [7, 4], [0, 4], [1, 5], [2, 6], [3, 7]];

/// The 6 quad faces, VTK order.
pub const HEXAHEDRON_FACES: [[usize; 4]; 6] =
    [[0, 4, 7, 3], [1, 2, 6, 5], [0, 1, 5, 4], [3, 7, 6, 2], [0, 3, 2, 1], [4, 5, 6, 7]];

/// The right-handed edge frame `[k, a, b, c]` at each corner: `∂x/∂(ξ, η, ζ) ∝ (a − k, b − k, c − k)`
/// up to the signs that make it right-handed (Verdict's `hex_nodal_jacobians` / `hex_jacobian`).
const CORNERS: [[usize; 4]; 8] = [
    [0, 1, 3, 4],
    [1, 2, 0, 5],
    [2, 3, 1, 6],
    [3, 0, 2, 7],
    [4, 7, 5, 0],
    [5, 4, 6, 1],
    [6, 5, 7, 2],
    [7, 6, 4, 3],
];

#[inline(always)]
fn frame(p: &[V3; 8], [k, a, b, c]: [usize; 4]) -> (V3, V3, V3) {
    (sub(p[a], p[k]), sub(p[b], p[k]), sub(p[c], p[k]))
}

/// Corner Jacobian determinants at the 8 nodes (mm³, edge-vector convention): the determinant of the
/// three edge vectors at the corner, = 8 × `det ∂x/∂(ξ, η, ζ)` of the trilinear map on `[-1, 1]³`
/// there. Source: Verdict `hex_nodal_jacobians` (the same values its `hex_nodal_jacobian_ratio`
/// uses). 1 for the unit cube.
pub fn hexahedron_corner_jacobians(p: &[V3; 8]) -> [f64; 8] {
    CORNERS.map(|c| {
        let (a, b, d) = frame(p, c);
        det3(a, b, d)
    })
}

/// Jacobian ratio `JR = min / max` of [`hexahedron_corner_jacobians`] (paper Eq. 19, ANSYS' corner
/// Jacobian ratio): in `(0, 1]` for a regular hexahedron, 1 for any parallelepiped. When
/// `max ≤ 0` it is −1 (Verdict `hex_nodal_jacobian_ratio` returns `−VERDICT_DBL_MAX` there); the
/// ratio is clipped to `[-1, 1]` (reference `jr`).
pub fn hexahedron_jacobian_ratio(p: &[V3; 8]) -> f64 {
    jacobian_ratio(&hexahedron_corner_jacobians(p))
}

/// The principal axes `(ξ, η, ζ)` through the centre: sums of the 4 edges in each direction
/// (Verdict `calc_hex_efg`), i.e. 4 × `∂x/∂(ξ, η, ζ)` at the centre.
fn principal_axes(p: &[V3; 8]) -> (V3, V3, V3) {
    let s = |i: [usize; 4]| add(add(p[i[0]], p[i[1]]), add(p[i[2]], p[i[3]]));
    (
        sub(s([1, 2, 5, 6]), s([0, 3, 4, 7])),
        sub(s([2, 3, 6, 7]), s([0, 1, 4, 5])),
        sub(s([4, 5, 6, 7]), s([0, 1, 2, 3])),
    )
}

/// Verdict's hexahedron Jacobian: the minimum of the 8 corner determinants and the centre one
/// (principal axes / 4 each), mm³. Source: Verdict `hex_jacobian`.
pub fn hexahedron_jacobian(p: &[V3; 8]) -> f64 {
    let (x, y, z) = principal_axes(p);
    let centre = det3(x, y, z) / 64.0;
    hexahedron_corner_jacobians(p).into_iter().fold(centre, f64::min)
}

/// Verdict's hexahedron scaled Jacobian: `min det(a, b, c) / (|a||b||c|)` over the 8 corner edge
/// frames and the centre's principal axes; in `[-1, 1]`, 1 for any box.
///
/// Source: Verdict `hex_scaled_jacobian` (Knupp, *Achieving finite element mesh quality via
/// optimization of the Jacobian matrix norm and associated quantities*, IJNME 48, 2000).
/// Deviation: a corner with a zero-length edge counts as 0, where Verdict returns `VERDICT_DBL_MAX`
/// for the whole element (which would make a collapsed hexahedron look perfect).
pub fn hexahedron_scaled_jacobian(p: &[V3; 8]) -> f64 {
    let (x, y, z) = principal_axes(p);
    let mut m = normalized_det(x, y, z);
    for c in CORNERS {
        let (a, b, d) = frame(p, c);
        m = m.min(normalized_det(a, b, d));
    }
    m.clamp(-VERDICT_DBL_MAX, VERDICT_DBL_MAX)
}

/// ANSYS-style aspect ratio as the reference defines it (`edge_ratio_np`): longest / shortest of the
/// 12 edges (`VERDICT_DBL_MAX` for a zero-length edge). Not Verdict `hex_edge_ratio`, which in
/// VTK 9.7 takes its maximum over only 6 of the 12 edges (reference `verdict_notes`).
pub fn hexahedron_edge_ratio(p: &[V3; 8]) -> f64 {
    edge_ratio(p, &HEXAHEDRON_EDGES)
}

fn corner_angles(p: &[V3; 8]) -> CornerAngles {
    let mut a = CornerAngles::new();
    for [i, j, k, l] in HEXAHEDRON_FACES {
        a.quad(p[i], p[j], p[k], p[l]);
    }
    a
}

/// Maximum face-corner angle (degrees) over the 24 corners of the 6 quads, each signed in its
/// quad's plane (normal `(p2 − p0) × (p3 − p1)`), so a re-entrant corner exceeds 180° (reference
/// `corner_angles`; ANSYS also checks internal sections, not done here).
pub fn hexahedron_max_corner_angle(p: &[V3; 8]) -> f64 {
    corner_angles(p).max_deg()
}

/// Minimum face-corner angle (degrees), same corners as [`hexahedron_max_corner_angle`].
pub fn hexahedron_min_corner_angle(p: &[V3; 8]) -> f64 {
    corner_angles(p).min_deg()
}

/// Every metric of one hexahedron (see [`ElementQuality`]); the Table 1 value is the Jacobian ratio.
pub fn hexahedron_quality(p: &[V3; 8]) -> ElementQuality {
    let dets = hexahedron_corner_jacobians(p);
    let angles = corner_angles(p);
    let jr = jacobian_ratio(&dets);
    ElementQuality {
        kind: CellKind::Hexahedron,
        min_corner_jacobian: dets.iter().copied().fold(f64::INFINITY, f64::min),
        jacobian_ratio: jr,
        tetra_q: None,
        scaled_jacobian: hexahedron_scaled_jacobian(p),
        aspect_ratio: hexahedron_edge_ratio(p),
        max_corner_angle_deg: angles.max_deg(),
        min_corner_angle_deg: angles.min_deg(),
        irregular: jr <= 0.0 || jr.is_nan(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mesh::quality::testutil::{assert_close, RTOL};

    /// Box `[0,a]×[0,b]×[0,c]` in VTK order.
    fn cuboid(a: f64, b: f64, c: f64) -> [V3; 8] {
        [
            [0.0, 0.0, 0.0],
            [a, 0.0, 0.0],
            [a, b, 0.0],
            [0.0, b, 0.0],
            [0.0, 0.0, c],
            [a, 0.0, c],
            [a, b, c],
            [0.0, b, c],
        ]
    }

    #[test]
    fn known_values_table() {
        let cube = cuboid(1.0, 1.0, 1.0);
        let mut sheared = cube;
        for v in &mut sheared[4..] {
            v[0] += 1.0; // top shifted by 1 in x: a parallelepiped, 45° shear
        }
        let mut frustum = cube; // top face shrunk to [0.25, 0.75]²
        for v in &mut frustum[4..] {
            v[0] = 0.25 + 0.5 * v[0];
            v[1] = 0.25 + 0.5 * v[1];
        }
        let mut inverted = cube;
        for v in &mut inverted[4..] {
            v[2] = -1.0;
        }
        let mut flat = cube;
        for v in &mut flat[4..] {
            v[2] = 0.0;
        }
        let mut partly = cube;
        partly[6] = [1.0, 1.0, -0.5]; // node 6 pushed through the bottom
        let s1125 = 1.125f64.sqrt();
        #[allow(clippy::type_complexity)]
        let rows: [(&str, [V3; 8], f64, f64, f64, f64); 6] = [
            // name, points, JR, scaled Jacobian, edge ratio, max corner angle
            ("cube", cube, 1.0, 1.0, 1.0, 90.0),
            ("box 1x2x3", cuboid(1.0, 2.0, 3.0), 1.0, 1.0, 3.0, 90.0),
            ("sheared 45°", sheared, 1.0, 0.5f64.sqrt(), 2f64.sqrt(), 135.0),
            // bottom corners det 1, top corners 0.25; every corner frame has one slanted edge of
            // length √1.125; the side trapezoids have corners 180° − arccos(0.25/√1.125)
            ("frustum", frustum, 0.25, 1.0 / s1125, 2.0 * s1125, 180.0 - (0.25 / s1125).acos().to_degrees()),
            ("inverted", inverted, -1.0, -1.0, 1.0, 90.0),
            ("flat", flat, -1.0, 0.0, VERDICT_DBL_MAX, 180.0),
        ];
        for (name, p, jr, sj, er, ang) in rows {
            assert_close(hexahedron_jacobian_ratio(&p), jr, RTOL, 1e-12, &format!("{name} JR"));
            assert_close(hexahedron_edge_ratio(&p), er, RTOL, 1e-12, &format!("{name} edge ratio"));
            assert_close(hexahedron_scaled_jacobian(&p), sj, RTOL, 1e-12, &format!("{name} SJ"));
            assert_close(hexahedron_max_corner_angle(&p), ang, RTOL, 1e-9, &format!("{name} angle"));
            assert_eq!(hexahedron_quality(&p).irregular, jr <= 0.0, "{name} irregular");
        }
        // Partly inverted: corners 2 and 6 have det −0.5, the rest +1. Corner 2's frame
        // (p3−p2, p1−p2, p6−p2) is orthogonal, so the scaled Jacobian reaches −1; the longest edges
        // are 5-6 and 6-7 (√3.25), the shortest 2-6 (0.5); the folded side faces have a re-entrant
        // corner.
        assert_close(hexahedron_jacobian_ratio(&partly), -0.5, RTOL, 0.0, "partly JR");
        assert_close(hexahedron_scaled_jacobian(&partly), -1.0, RTOL, 0.0, "partly SJ");
        assert_close(hexahedron_edge_ratio(&partly), 13f64.sqrt(), RTOL, 0.0, "partly edge ratio");
        assert!(hexahedron_quality(&partly).irregular);
        assert!(hexahedron_max_corner_angle(&partly) > 180.0);
    }

    #[test]
    fn corner_jacobians_and_verdict_jacobian() {
        let d = hexahedron_corner_jacobians(&cuboid(1.0, 2.0, 3.0));
        for v in d {
            assert_close(v, 6.0, RTOL, 0.0, "box corner det = volume (edge vectors)");
        }
        let mut partly = cuboid(1.0, 1.0, 1.0);
        partly[6] = [1.0, 1.0, -0.5];
        let d = hexahedron_corner_jacobians(&partly);
        let want = [1.0, 1.0, -0.5, 1.0, 1.0, 1.0, -0.5, 1.0];
        for (g, w) in d.iter().zip(want) {
            assert_close(*g, w, RTOL, 1e-15, "partly corner det");
        }
        assert_close(hexahedron_jacobian(&partly), -0.5, RTOL, 0.0, "Verdict jacobian");
        // The trilinear detJ at a corner of [-1,1]³ is det/8: for the cube 1/8, so the cube's
        // reference-element volume 8 · 1/8 = 1 matches its volume.
        assert_close(hexahedron_jacobian(&cuboid(2.0, 2.0, 2.0)), 8.0, RTOL, 0.0, "2-cube");
    }

    /// The smallest face corner, as `hexahedron_quality` reports it: 90° for a box, 45° for the 45°
    /// shear (its sheared faces are 45°/135° parallelograms).
    #[test]
    fn min_corner_angles_of_known_hexahedra() {
        let mut sheared = cuboid(1.0, 1.0, 1.0);
        for v in &mut sheared[4..] {
            v[0] += 1.0;
        }
        for (name, p, want) in [("box 1x2x3", cuboid(1.0, 2.0, 3.0), 90.0), ("sheared 45°", sheared, 45.0)] {
            assert_close(hexahedron_min_corner_angle(&p), want, RTOL, 1e-9, name);
            assert_eq!(hexahedron_quality(&p).min_corner_angle_deg, hexahedron_min_corner_angle(&p));
        }
    }
}
