//! Small vector helpers and the pieces every element kind shares: edge ratio, Jacobian ratio and
//! face-corner angles. Coordinates are LPS mm; angles are degrees.

/// A 3-vector (mm).
pub(crate) type V3 = [f64; 3];

/// Verdict's `VERDICT_DBL_MAX` (1e30): the value Verdict returns for "unbounded" metrics (e.g. the
/// edge ratio of an element with a zero-length edge). Kept so such values stay finite in JSON.
pub const VERDICT_DBL_MAX: f64 = 1.0e30;

/// Verdict's `VERDICT_DBL_MIN` (1e-30): below it a length or determinant counts as zero.
pub const VERDICT_DBL_MIN: f64 = 1.0e-30;

#[inline(always)]
pub(crate) fn sub(a: V3, b: V3) -> V3 {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

#[inline(always)]
pub(crate) fn add(a: V3, b: V3) -> V3 {
    [a[0] + b[0], a[1] + b[1], a[2] + b[2]]
}

#[inline(always)]
pub(crate) fn scale(a: V3, s: f64) -> V3 {
    [a[0] * s, a[1] * s, a[2] * s]
}

#[inline(always)]
pub(crate) fn dot(a: V3, b: V3) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

#[inline(always)]
pub(crate) fn cross(a: V3, b: V3) -> V3 {
    [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
}

#[inline(always)]
pub(crate) fn norm2(a: V3) -> f64 {
    dot(a, a)
}

#[inline(always)]
pub(crate) fn norm(a: V3) -> f64 {
    dot(a, a).sqrt()
}

/// `det[a b c] = a · (b × c)`.
#[inline(always)]
pub(crate) fn det3(a: V3, b: V3, c: V3) -> f64 {
    dot(a, cross(b, c))
}

/// Clamp to Verdict's range `[-VERDICT_DBL_MAX, VERDICT_DBL_MAX]`; NaN becomes `VERDICT_DBL_MAX`
/// (as Verdict's `fix_range`).
#[inline]
pub(crate) fn fix_range(v: f64) -> f64 {
    if v.is_nan() {
        VERDICT_DBL_MAX
    } else {
        v.clamp(-VERDICT_DBL_MAX, VERDICT_DBL_MAX)
    }
}

/// Normalised corner determinant `det[a b c] / (|a| |b| |c|)` (the scaled Jacobian of one corner):
/// 1 for three orthogonal right-handed edges. A corner with a zero-length edge gives 0 — Verdict
/// returns `VERDICT_DBL_MAX` there, which would make a collapsed element look perfect.
#[inline]
pub(crate) fn normalized_det(a: V3, b: V3, c: V3) -> f64 {
    let l = (norm2(a) * norm2(b) * norm2(c)).sqrt();
    if l <= VERDICT_DBL_MIN {
        0.0
    } else {
        det3(a, b, c) / l
    }
}

/// Jacobian ratio `JR = min_n detJ(n) / max_n detJ(n)` over the sampling points (paper Eq. 19).
///
/// Following the reference (`quality_reference.json`, key `jr`): if `max ≤ 0` the element is
/// entirely inverted (or flat) and `JR = -1`; otherwise the ratio is clipped to `[-1, 1]`, which only
/// matters when `min < -max`. A NaN determinant gives NaN (never taken as regular).
#[inline]
pub(crate) fn jacobian_ratio(dets: &[f64]) -> f64 {
    let mut lo = f64::INFINITY;
    let mut hi = f64::NEG_INFINITY;
    for &d in dets {
        if d.is_nan() {
            return f64::NAN;
        }
        lo = lo.min(d);
        hi = hi.max(d);
    }
    if hi <= 0.0 {
        -1.0
    } else {
        (lo / hi).clamp(-1.0, 1.0)
    }
}

/// Edge ratio `L_max / L_min` over the listed edges (node index pairs); `VERDICT_DBL_MAX` when the
/// shortest edge has (numerically) zero length, as Verdict's `*_edge_ratio`.
#[inline]
pub(crate) fn edge_ratio(p: &[V3], edges: &[[usize; 2]]) -> f64 {
    let mut lo = f64::INFINITY;
    let mut hi = 0.0f64;
    for &[a, b] in edges {
        let l2 = norm2(sub(p[b], p[a]));
        lo = nan_min(lo, l2);
        hi = hi.max(l2);
    }
    if lo < VERDICT_DBL_MIN || lo.is_nan() {
        return VERDICT_DBL_MAX;
    }
    fix_range((hi / lo).sqrt())
}

/// Running extremes of face-corner angles without a trigonometric call per corner.
///
/// A corner angle is `atan2(y, x)` mapped to `[0°, 360°)`; it is tracked by a key that is monotone
/// in the angle (`1 − cos` for `y ≥ 0`, `3 + cos` for `y < 0`, with `cos = x / √(x² + y²)`), and
/// only the extreme corners are converted to degrees at the end.
#[derive(Debug, Clone, Copy)]
pub(crate) struct CornerAngles {
    max_key: f64,
    max_xy: (f64, f64),
    min_key: f64,
    min_xy: (f64, f64),
}

/// `(x, y)` of a 180° corner: what a zero-length edge gives (reference `corner_angles`).
const STRAIGHT: (f64, f64) = (-1.0, 0.0);

impl CornerAngles {
    pub(crate) fn new() -> Self {
        Self { max_key: -1.0, max_xy: (1.0, 0.0), min_key: 5.0, min_xy: (1.0, 0.0) }
    }

    /// Record a corner with `x = r cos θ`, `r > 0` known; `y(·)` gives `r sin θ` and is only
    /// evaluated when the corner is a new extreme (a cross product saved on most triangle corners).
    #[inline(always)]
    fn push_with(&mut self, x: f64, r: f64, positive: bool, y: impl Fn() -> f64) {
        let c = x / r;
        let key = if positive { 1.0 - c } else { 3.0 + c };
        if key > self.max_key {
            self.max_key = key;
            self.max_xy = (x, y());
        }
        if key < self.min_key {
            self.min_key = key;
            self.min_xy = (x, y());
        }
    }

    #[inline(always)]
    fn push(&mut self, x: f64, y: f64) {
        let r = (x * x + y * y).sqrt();
        if r > 0.0 {
            self.push_with(x, r, y >= 0.0, || y);
        } else {
            self.push_with(1.0, 1.0, true, || 0.0);
        }
    }

    /// The three interior angles of triangle `(a, b, c)`: `arccos` of the normalised dot product of
    /// the two edges at each corner, in `[0°, 180°]`; a zero-length edge gives 180°.
    #[inline]
    pub(crate) fn triangle(&mut self, a: V3, b: V3, c: V3) {
        let pts = [a, b, c];
        for i in 0..3 {
            let u = sub(pts[(i + 1) % 3], pts[i]);
            let v = sub(pts[(i + 2) % 3], pts[i]);
            self.triangle_corner(u, v, norm2(u), norm2(v));
        }
    }

    /// One triangle corner between edge vectors `u` and `v` with squared lengths `lu2`, `lv2`.
    #[inline(always)]
    pub(crate) fn triangle_corner(&mut self, u: V3, v: V3, lu2: f64, lv2: f64) {
        let l2 = lu2 * lv2;
        if l2 == 0.0 {
            self.push(STRAIGHT.0, STRAIGHT.1);
        } else {
            // |u·v|² + |u×v|² = |u|²|v|²: the key needs no cross product.
            self.push_with(dot(u, v), l2.sqrt(), true, || norm(cross(u, v)));
        }
    }

    /// The four interior angles of quad `(a, b, c, d)`, signed in the plane of the quad normal
    /// `n = (c − a) × (d − b)`: `atan2((u × v) · n̂, u · v)` with `u` to the next and `v` to the previous
    /// corner, mapped to `[0°, 360°)`, so a re-entrant corner gives more than 180° (reference
    /// `corner_angles`). A zero-length edge gives 180°.
    #[inline]
    pub(crate) fn quad(&mut self, a: V3, b: V3, c: V3, d: V3) {
        let pts = [a, b, c, d];
        let n = cross(sub(c, a), sub(d, b));
        let nl = norm(n);
        let n = if nl > 0.0 { scale(n, 1.0 / nl) } else { n };
        for i in 0..4 {
            let u = sub(pts[(i + 1) % 4], pts[i]);
            let v = sub(pts[(i + 3) % 4], pts[i]);
            if norm2(u) == 0.0 || norm2(v) == 0.0 {
                self.push(STRAIGHT.0, STRAIGHT.1);
            } else {
                self.push(dot(u, v), dot(cross(u, v), n));
            }
        }
    }

    fn degrees((x, y): (f64, f64)) -> f64 {
        let a = y.atan2(x).to_degrees();
        if a < 0.0 {
            a + 360.0
        } else {
            a
        }
    }

    /// Largest corner angle seen (degrees).
    pub(crate) fn max_deg(&self) -> f64 {
        Self::degrees(self.max_xy)
    }

    /// Smallest corner angle seen (degrees).
    pub(crate) fn min_deg(&self) -> f64 {
        Self::degrees(self.min_xy)
    }
}

/// The first `N` points of a cell's point buffer.
#[inline(always)]
pub(crate) fn take<const N: usize>(p: &[V3; 8]) -> [V3; N] {
    std::array::from_fn(|i| p[i])
}

/// The smaller of two values, NaN when either is (`f64::min` returns the other one): an edge with a
/// NaN node makes the shortest edge NaN, so the edge ratio is `VERDICT_DBL_MAX`, not the others' ratio.
#[inline(always)]
pub(crate) fn nan_min(a: f64, b: f64) -> f64 {
    if a.is_nan() || b.is_nan() {
        f64::NAN
    } else {
        a.min(b)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn corner_angle_keys_are_monotone_and_exact() {
        // A square, a triangle with a 120° corner, and a dart (re-entrant quad).
        let mut a = CornerAngles::new();
        a.quad([0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [1.0, 1.0, 0.0], [0.0, 1.0, 0.0]);
        assert!((a.max_deg() - 90.0).abs() < 1e-12 && (a.min_deg() - 90.0).abs() < 1e-12);
        let mut t = CornerAngles::new();
        let s = 3f64.sqrt() / 2.0;
        t.triangle([0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [-0.5, s, 0.0]);
        assert!((t.max_deg() - 120.0).abs() < 1e-12, "{}", t.max_deg());
        assert!((t.min_deg() - 30.0).abs() < 1e-12, "{}", t.min_deg());
        // Dart: corner 2 pushed inside the triangle of the others, re-entrant angle
        // 360° − arccos(−0.6); the sharpest corner is at node 1, atan(1/3).
        let mut d = CornerAngles::new();
        d.quad([0.0, 0.0, 0.0], [2.0, 0.0, 0.0], [0.5, 0.5, 0.0], [0.0, 2.0, 0.0]);
        let reentrant = 360.0 - (-0.6f64).acos().to_degrees();
        assert!((d.max_deg() - reentrant).abs() < 1e-12, "{}", d.max_deg());
        assert!((d.min_deg() - (1.0f64 / 3.0).atan().to_degrees()).abs() < 1e-12, "{}", d.min_deg());
        // A zero-length edge counts as a straight (180°) corner.
        let mut z = CornerAngles::new();
        z.triangle([0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [1.0, 0.0, 0.0]);
        assert!((z.max_deg() - 180.0).abs() < 1e-12);
    }

    #[test]
    fn jacobian_ratio_rules() {
        assert_eq!(jacobian_ratio(&[2.0, 4.0]), 0.5);
        assert_eq!(jacobian_ratio(&[-1.0, 4.0]), -0.25);
        assert_eq!(jacobian_ratio(&[-8.0, 4.0]), -1.0); // clipped
        assert_eq!(jacobian_ratio(&[-8.0, 0.0]), -1.0); // max <= 0
        assert_eq!(jacobian_ratio(&[-8.0, -1.0]), -1.0);
        assert!(jacobian_ratio(&[f64::NAN, 1.0]).is_nan());
    }

    /// Verdict's zero-length cut-off is strict: an edge with `|e|² = VERDICT_DBL_MIN` exactly (1e-15 mm
    /// long) still gives its ratio; a shorter one gives `VERDICT_DBL_MAX`, not the ratio (2e15 here).
    #[test]
    fn the_edge_ratio_cut_off_is_strict_at_verdicts_minimum() {
        let edges = [[0, 1], [0, 2]];
        let at = [[0.0; 3], [1e-15, 0.0, 0.0], [0.0, 1.0, 0.0]];
        assert_eq!(norm2(at[1]), VERDICT_DBL_MIN);
        assert!((edge_ratio(&at, &edges) / 1e15 - 1.0).abs() < 1e-12, "{}", edge_ratio(&at, &edges));
        let below = [[0.0; 3], [0.5e-15, 0.0, 0.0], [0.0, 1.0, 0.0]];
        assert_eq!(edge_ratio(&below, &edges), VERDICT_DBL_MAX);
        let nan = [[0.0; 3], [f64::NAN, 0.0, 0.0], [0.0, 1.0, 0.0]];
        assert_eq!(edge_ratio(&nan, &edges), VERDICT_DBL_MAX);
    }

    /// Re-entrant corners (`y < 0`) are ordered by their angle too, and a corner with `x = y = 0`
    /// counts as `atan2(0, 0)` = 0°.
    #[test]
    fn reentrant_corners_order_by_angle_and_a_null_corner_is_zero_degrees() {
        let mut c = CornerAngles::new();
        for a in [200.0f64, 250.0, 230.0] {
            c.push(a.to_radians().cos(), a.to_radians().sin());
        }
        assert!((c.max_deg() - 250.0).abs() < 1e-9, "{}", c.max_deg());
        assert!((c.min_deg() - 200.0).abs() < 1e-9, "{}", c.min_deg());
        let mut z = CornerAngles::new();
        z.push(0.0, 1.0);
        z.push(0.0, 0.0);
        assert_eq!((z.min_deg(), z.max_deg()), (0.0, 90.0));
    }

    /// A quad with no normal (its four corners on a line) has straight and null corners: 180° and 0°.
    #[test]
    fn a_quad_on_a_line_has_straight_and_null_corners() {
        let mut c = CornerAngles::new();
        c.quad([0.0; 3], [1.0, 0.0, 0.0], [2.0, 0.0, 0.0], [3.0, 0.0, 0.0]);
        assert_eq!((c.min_deg(), c.max_deg()), (0.0, 180.0));
    }
}
