//! The affine transform (subject LPS mm → atlas LPS mm) and its 12-parameter form about a centre.

use nalgebra::{Matrix3, Matrix4, Vector3};
use serde::{Deserialize, Serialize};

use super::AffineError;

/// Number of parameters of the full affine form.
pub const N_PARAMS: usize = 12;
/// Number of leading parameters that make a rigid transform (translation, rotation).
pub const N_RIGID: usize = 6;

/// An affine map `y = A·x + b` from a **subject** point `x` (LPS mm) to an **atlas** point `y`
/// (LPS mm). Resampling the atlas at `T(x)` for every subject voxel `x` gives the atlas on the subject
/// grid (`J ∘ T`).
///
/// Serialised as `{"matrix": [[..4], ..4]}`, the row-major homogeneous 4×4 matrix (last row
/// `0 0 0 1`), the same numbers as an ITK `AffineTransform` with zero centre in the LPS frame.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "MatrixRepr", into = "MatrixRepr")]
pub struct AffineTransform {
    a: Matrix3<f64>,
    b: Vector3<f64>,
}

#[derive(Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct MatrixRepr {
    matrix: [[f64; 4]; 4],
}

impl From<AffineTransform> for MatrixRepr {
    fn from(t: AffineTransform) -> Self {
        let m = t.matrix4();
        let mut matrix = [[0.0; 4]; 4];
        for (r, row) in matrix.iter_mut().enumerate() {
            for (c, v) in row.iter_mut().enumerate() {
                *v = m[(r, c)];
            }
        }
        Self { matrix }
    }
}

impl TryFrom<MatrixRepr> for AffineTransform {
    type Error = AffineError;
    fn try_from(r: MatrixRepr) -> Result<Self, AffineError> {
        AffineTransform::from_matrix4(&Matrix4::from_fn(|i, j| r.matrix[i][j]))
    }
}

impl Default for AffineTransform {
    fn default() -> Self {
        Self::identity()
    }
}

impl AffineTransform {
    /// The identity map.
    pub fn identity() -> Self {
        Self { a: Matrix3::identity(), b: Vector3::zeros() }
    }

    /// From the linear part `A` and translation `b` (mm): `y = A·x + b`. Values must be finite.
    pub fn new(a: Matrix3<f64>, b: Vector3<f64>) -> Result<Self, AffineError> {
        if a.iter().chain(b.iter()).any(|v| !v.is_finite()) {
            return Err(AffineError::BadMatrix("a matrix entry is not finite".into()));
        }
        Ok(Self { a, b })
    }

    /// A pure translation by `t` (mm).
    pub fn translation(t: [f64; 3]) -> Self {
        Self { a: Matrix3::identity(), b: Vector3::from(t) }
    }

    /// From a homogeneous 4×4 matrix (finite, last row `0 0 0 1`).
    pub fn from_matrix4(m: &Matrix4<f64>) -> Result<Self, AffineError> {
        let last = [m[(3, 0)], m[(3, 1)], m[(3, 2)], m[(3, 3)]];
        if last != [0.0, 0.0, 0.0, 1.0] {
            return Err(AffineError::BadMatrix(format!("last row must be 0 0 0 1, got {last:?}")));
        }
        Self::new(m.fixed_view::<3, 3>(0, 0).into_owned(), m.fixed_view::<3, 1>(0, 3).into_owned())
    }

    /// The homogeneous 4×4 matrix.
    pub fn matrix4(&self) -> Matrix4<f64> {
        let mut m = Matrix4::identity();
        m.fixed_view_mut::<3, 3>(0, 0).copy_from(&self.a);
        m.fixed_view_mut::<3, 1>(0, 3).copy_from(&self.b);
        m
    }

    /// The linear part `A` (unitless).
    pub fn linear(&self) -> Matrix3<f64> {
        self.a
    }

    /// The translation `b` (mm): the image of the LPS origin.
    pub fn offset(&self) -> Vector3<f64> {
        self.b
    }

    /// Map a subject point (LPS mm) to an atlas point (LPS mm).
    #[inline]
    pub fn apply(&self, p: [f64; 3]) -> [f64; 3] {
        (self.a * Vector3::from(p) + self.b).into()
    }

    /// `self ∘ inner`: the map that applies `inner` first, then `self`.
    pub fn compose(&self, inner: &AffineTransform) -> AffineTransform {
        Self { a: self.a * inner.a, b: self.a * inner.b + self.b }
    }

    /// The inverse map (atlas → subject); an error if `A` is singular.
    pub fn inverse(&self) -> Result<AffineTransform, AffineError> {
        let det = self.a.determinant();
        let scale = self.a.norm().powi(3).max(f64::MIN_POSITIVE);
        if det.is_nan() || det.abs() <= 1e-12 * scale {
            return Err(AffineError::NotInvertible { determinant: det });
        }
        let inv = self.a.try_inverse().ok_or(AffineError::NotInvertible { determinant: det })?;
        Ok(Self { a: inv, b: -(inv * self.b) })
    }

    /// Build from the 12 parameters `p` about a centre `c` (LPS mm):
    /// `T(x) = R·S·K·(x − c) + c + t` with
    ///
    /// | index | meaning | unit |
    /// |---|---|---|
    /// | 0–2 | translation `t` (LPS x, y, z) | mm |
    /// | 3–5 | rotation angles `α, β, γ` about x, y, z; `R = Rz(γ)·Ry(β)·Rx(α)` | rad |
    /// | 6–8 | scales `sx, sy, sz` along x, y, z (1 = no scaling, must be > 0) | unitless |
    /// | 9–11 | shears `kxy, kxz, kyz`: `K` is unit upper triangular with `K01, K02, K12` | unitless |
    ///
    /// The identity is `[0, 0, 0, 0, 0, 0, 1, 1, 1, 0, 0, 0]` (see [`identity_parameters`]); the first
    /// six alone make a rigid transform. `A = R·S·K` is the QR decomposition of the linear part, so
    /// every affine map with `det A > 0` has exactly one parameter vector (up to Euler-angle
    /// ambiguity at β = ±90°).
    pub fn from_parameters(p: &[f64; N_PARAMS], center: [f64; 3]) -> AffineTransform {
        let a = linear_from_parameters(p);
        let c = Vector3::from(center);
        let t = Vector3::new(p[0], p[1], p[2]);
        Self { a, b: c + t - a * c }
    }

    /// The 12 parameters about `center` (LPS mm), the inverse of [`Self::from_parameters`]. An error if
    /// the linear part is singular or a reflection (`det A ≤ 0`), which this form cannot express.
    pub fn to_parameters(&self, center: [f64; 3]) -> Result<[f64; N_PARAMS], AffineError> {
        let det = self.a.determinant();
        if det.is_nan() || det <= 0.0 {
            return Err(AffineError::NotRepresentable { determinant: det });
        }
        let qr = self.a.qr();
        let (mut q, mut u) = (qr.q(), qr.r());
        for i in 0..3 {
            if u[(i, i)] < 0.0 {
                // A = Q·U = (Q·D)·(D·U) with D = diag(±1): make U's diagonal positive.
                let col = -q.column(i);
                q.set_column(i, &col);
                let row = -u.row(i);
                u.set_row(i, &row);
            }
        }
        let c = Vector3::from(center);
        let t = self.b + self.a * c - c;
        let (alpha, beta, gamma) = euler_zyx(&q);
        let s = [u[(0, 0)], u[(1, 1)], u[(2, 2)]];
        Ok([
            t.x,
            t.y,
            t.z,
            alpha,
            beta,
            gamma,
            s[0],
            s[1],
            s[2],
            u[(0, 1)] / s[0],
            u[(0, 2)] / s[0],
            u[(1, 2)] / s[1],
        ])
    }

    /// Largest distance (mm) between the images of `points` under `self` and `other`.
    pub fn max_distance(&self, other: &AffineTransform, points: &[[f64; 3]]) -> f64 {
        points
            .iter()
            .map(|&p| {
                let (a, b) = (self.apply(p), other.apply(p));
                ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
            })
            .fold(0.0, f64::max)
    }
}

/// The parameter vector of the identity map: no translation, rotation or shear, unit scales.
pub fn identity_parameters() -> [f64; N_PARAMS] {
    [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0, 1.0, 1.0, 0.0, 0.0, 0.0]
}

/// `R·S·K` of the parameter vector (see [`AffineTransform::from_parameters`]).
pub(crate) fn linear_from_parameters(p: &[f64; N_PARAMS]) -> Matrix3<f64> {
    let (ca, sa) = (p[3].cos(), p[3].sin());
    let (cb, sb) = (p[4].cos(), p[4].sin());
    let (cg, sg) = (p[5].cos(), p[5].sin());
    let rx = Matrix3::new(1.0, 0.0, 0.0, 0.0, ca, -sa, 0.0, sa, ca);
    let ry = Matrix3::new(cb, 0.0, sb, 0.0, 1.0, 0.0, -sb, 0.0, cb);
    let rz = Matrix3::new(cg, -sg, 0.0, sg, cg, 0.0, 0.0, 0.0, 1.0);
    let s = Matrix3::from_diagonal(&Vector3::new(p[6], p[7], p[8]));
    let k = Matrix3::new(1.0, p[9], p[10], 0.0, 1.0, p[11], 0.0, 0.0, 1.0);
    rz * ry * rx * s * k
}

/// Euler angles (α, β, γ) of a rotation `R = Rz(γ)·Ry(β)·Rx(α)`.
fn euler_zyx(r: &Matrix3<f64>) -> (f64, f64, f64) {
    let beta = (-r[(2, 0)]).clamp(-1.0, 1.0).asin();
    let alpha = r[(2, 1)].atan2(r[(2, 2)]);
    let gamma = r[(1, 0)].atan2(r[(0, 0)]);
    (alpha, beta, gamma)
}

/// Derivatives of the linear part with respect to each parameter, by central differences of the
/// closed form (the map is analytic; a step of 1e-6 gives ~1e-10 accuracy). Translations do not
/// enter `A`, so their entries are zero.
pub(crate) fn linear_jacobian(p: &[f64; N_PARAMS]) -> [Matrix3<f64>; N_PARAMS] {
    let mut out = [Matrix3::zeros(); N_PARAMS];
    const H: f64 = 1e-6;
    for (j, d) in out.iter_mut().enumerate().skip(3) {
        let (mut lo, mut hi) = (*p, *p);
        lo[j] -= H;
        hi[j] += H;
        *d = (linear_from_parameters(&hi) - linear_from_parameters(&lo)) / (2.0 * H);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: [f64; 3], b: [f64; 3], tol: f64) -> bool {
        (0..3).all(|i| (a[i] - b[i]).abs() < tol)
    }

    #[test]
    fn parameters_round_trip_and_identity() {
        let c = [10.0, -20.0, 35.0];
        let id = AffineTransform::from_parameters(&identity_parameters(), c);
        assert!((id.matrix4() - Matrix4::identity()).abs().max() < 1e-15);
        let p = [3.0, -6.0, 1.5, 0.1, -0.14, 0.2, 1.1, 0.95, 1.05, 0.05, -0.03, 0.02];
        let t = AffineTransform::from_parameters(&p, c);
        let q = t.to_parameters(c).unwrap();
        for i in 0..N_PARAMS {
            assert!((p[i] - q[i]).abs() < 1e-12, "param {i}: {} vs {}", p[i], q[i]);
        }
        // The centre moves by exactly t.
        assert!(close(t.apply(c), [c[0] + 3.0, c[1] - 6.0, c[2] + 1.5], 1e-12));
        // A rotation about z by 90°: x axis → y axis.
        let mut r = identity_parameters();
        r[5] = std::f64::consts::FRAC_PI_2;
        let rz = AffineTransform::from_parameters(&r, [0.0; 3]);
        assert!(close(rz.apply([1.0, 0.0, 0.0]), [0.0, 1.0, 0.0], 1e-15));
        // A reflection has no parameters.
        let flip =
            AffineTransform::new(Matrix3::from_diagonal(&Vector3::new(-1.0, 1.0, 1.0)), Vector3::zeros());
        assert!(matches!(flip.unwrap().to_parameters(c), Err(AffineError::NotRepresentable { .. })));
    }

    #[test]
    fn compose_and_invert() {
        let p = [3.0, -6.0, 1.5, 0.1, -0.14, 0.2, 1.1, 0.95, 1.05, 0.05, -0.03, 0.02];
        let t = AffineTransform::from_parameters(&p, [1.0, 2.0, 3.0]);
        let u = AffineTransform::translation([5.0, 0.0, -1.0]);
        let x = [7.0, -3.0, 11.0];
        // compose applies the inner map first.
        let tu = t.compose(&u);
        assert!(close(tu.apply(x), t.apply(u.apply(x)), 1e-12));
        let inv = t.inverse().unwrap();
        assert!(close(inv.apply(t.apply(x)), x, 1e-12));
        assert!((t.compose(&inv).matrix4() - Matrix4::identity()).abs().max() < 1e-12);
        let singular = AffineTransform::new(Matrix3::zeros(), Vector3::zeros()).unwrap();
        assert!(matches!(singular.inverse(), Err(AffineError::NotInvertible { .. })));
    }

    #[test]
    fn serde_is_the_4x4_matrix_and_validates() {
        let t = AffineTransform::from_parameters(
            &[1.0, 2.0, 3.0, 0.1, 0.0, 0.0, 1.0, 1.0, 1.0, 0.0, 0.0, 0.0],
            [0.0; 3],
        );
        let s = serde_json::to_string(&t).unwrap();
        assert!(s.starts_with("{\"matrix\":[["), "{s}");
        let back: AffineTransform = serde_json::from_str(&s).unwrap();
        assert_eq!(back, t);
        let bad = r#"{"matrix":[[1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,1,1]]}"#;
        assert!(serde_json::from_str::<AffineTransform>(bad).is_err());
    }

    #[test]
    fn linear_jacobian_matches_a_known_derivative() {
        // d/dγ of Rz(γ) at 0 is [[0,−1,0],[1,0,0],[0,0,0]]; d/dsx of diag(s) is e_x e_xᵀ.
        let j = linear_jacobian(&identity_parameters());
        let want = Matrix3::new(0.0, -1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0);
        assert!((j[5] - want).abs().max() < 1e-9);
        assert!((j[6] - Matrix3::new(1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)).abs().max() < 1e-9);
        assert!(j[0].abs().max() == 0.0);
    }
}
