//! The label set of one MRF cycle (paper "MRF-Based Optimization"): the quantised control-point
//! displacements `Θ = {d¹, …, dᴸ}`.
//!
//! The paper samples "the displacements along the coordinate axes … by a factor of n, from 0 to 0.4
//! times the current control point spacing", giving `6n + 1` labels: the zero vector plus `n` steps
//! along each of the six axis directions. The axes are those of the **control grid**, which are the
//! subject image's voxel axes ([`LabelSet::along_axes`]; the registration uses these, so that a label
//! is a whole-axis offset on the working grid and its unary is a 1-D interpolation), or the world
//! (LPS) axes ([`LabelSet::axis_aligned`], the same for an axis-aligned subject). Either way a label
//! is a displacement in millimetres in the LPS frame of the B-spline control-point displacements.
//!
//! ```
//! use atlasmorph::registration::labels::LabelSet;
//! let labels = LabelSet::axis_aligned(5, 8.0).unwrap(); // n = 5 steps, up to 8 mm
//! assert_eq!(labels.len(), 31);
//! assert_eq!(labels.vector(0), Some([0.0, 0.0, 0.0]));
//! assert_eq!(labels.vector(labels.label_of(1, false, 5).unwrap() as usize), Some([0.0, -8.0, 0.0]));
//! ```

/// Largest number of labels a labelling can use: labels are stored as `u16`.
pub const MAX_LABELS: usize = u16::MAX as usize + 1;

/// Errors building a label set.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum LabelError {
    /// `n` (steps per axis direction) is zero or gives more labels than a `u16` can index.
    #[error("label set: {n} steps per direction gives {} labels; need 1 ≤ n and 6n + 1 ≤ {MAX_LABELS}", 6 * n + 1)]
    Steps {
        /// The requested number of steps.
        n: usize,
    },
    /// A maximum displacement is negative, NaN or infinite.
    #[error("label set: maximum displacement along axis {axis} is {value} mm; it must be finite and ≥ 0")]
    MaxDisplacement {
        /// World axis (0 = x, 1 = y, 2 = z).
        axis: usize,
        /// The offending value (mm).
        value: f64,
    },
}

/// Maximum displacement per world axis (mm), for [`LabelSet::axis_aligned`]; built from one `f64`
/// (the same on every axis) or from `[f64; 3]` (x, y, z).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MaxDisplacement(pub [f64; 3]);

impl From<f64> for MaxDisplacement {
    fn from(v: f64) -> Self {
        Self([v; 3])
    }
}

impl From<[f64; 3]> for MaxDisplacement {
    fn from(v: [f64; 3]) -> Self {
        Self(v)
    }
}

/// The displacement vectors (mm, LPS) that the labels of one cycle stand for.
///
/// Label order: label 0 is the zero vector; then, for each direction in the order +x, −x, +y, −y,
/// +z, −z, the `n` steps `max·k/n` for `k = 1..=n`. So label `1 + (2·axis + s)·n + (k − 1)` is
/// `k/n · max[axis]` along `axis` with sign `+` for `s = 0`, `−` for `s = 1`.
#[derive(Debug, Clone, PartialEq)]
pub struct LabelSet {
    steps: usize,
    max_mm: [f64; 3],
    vectors: Vec<[f64; 3]>,
}

impl LabelSet {
    /// The paper's `6n + 1` axis-aligned displacements: zero, and `n` equal steps up to `max_mm`
    /// (mm) along each of the six world (LPS) axis directions.
    pub fn axis_aligned(n: usize, max_mm: impl Into<MaxDisplacement>) -> Result<Self, LabelError> {
        Self::along_axes(n, max_mm, [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    }

    /// The `6n + 1` displacements along the columns of `axes` (row-major, unit columns: a grid's
    /// direction matrix): zero, and `n` equal steps up to `max_mm[a]` along ± column `a`.
    pub fn along_axes(
        n: usize,
        max_mm: impl Into<MaxDisplacement>,
        axes: [[f64; 3]; 3],
    ) -> Result<Self, LabelError> {
        let MaxDisplacement(max_mm) = max_mm.into();
        if n == 0 || n > (MAX_LABELS - 1) / 6 {
            return Err(LabelError::Steps { n });
        }
        for (axis, &value) in max_mm.iter().enumerate() {
            if !(value.is_finite() && value >= 0.0) {
                return Err(LabelError::MaxDisplacement { axis, value });
            }
        }
        let mut vectors = Vec::with_capacity(6 * n + 1);
        vectors.push([0.0; 3]);
        for axis in 0..3 {
            for sign in [1.0, -1.0] {
                for k in 1..=n {
                    let m = sign * max_mm[axis] * k as f64 / n as f64;
                    vectors.push([axes[0][axis] * m, axes[1][axis] * m, axes[2][axis] * m]);
                }
            }
        }
        Ok(Self { steps: n, max_mm, vectors })
    }

    /// Number of labels (`6n + 1`).
    pub fn len(&self) -> usize {
        self.vectors.len()
    }

    /// Never true: a label set always holds the zero label.
    pub fn is_empty(&self) -> bool {
        self.vectors.is_empty()
    }

    /// Steps per axis direction (`n`).
    pub fn steps(&self) -> usize {
        self.steps
    }

    /// Maximum displacement per label axis (mm).
    pub fn max_mm(&self) -> [f64; 3] {
        self.max_mm
    }

    /// All displacement vectors (mm, LPS), indexed by label.
    pub fn vectors(&self) -> &[[f64; 3]] {
        &self.vectors
    }

    /// The displacement (mm, LPS) of `label`, or `None` when it is out of range.
    pub fn vector(&self, label: usize) -> Option<[f64; 3]> {
        self.vectors.get(label).copied()
    }

    /// The label of step `k` (1..=n) along label `axis` (0, 1, 2: x, y, z for world axes), in the positive
    /// direction when `positive`; `None` when `axis` or `k` is out of range.
    pub fn label_of(&self, axis: usize, positive: bool, k: usize) -> Option<u16> {
        if axis > 2 || k == 0 || k > self.steps {
            return None;
        }
        let dir = 2 * axis + usize::from(!positive);
        u16::try_from(1 + dir * self.steps + (k - 1)).ok()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn paper_label_set_has_31_vectors_in_documented_order() {
        let l = LabelSet::axis_aligned(5, [10.0, 5.0, 2.5]).unwrap();
        assert_eq!(l.len(), 31);
        assert_eq!(l.vectors()[0], [0.0, 0.0, 0.0]);
        // +x steps 2, 4, …, 10 mm
        for k in 1..=5 {
            assert_eq!(l.vectors()[k], [2.0 * k as f64, 0.0, 0.0]);
            assert_eq!(l.vectors()[5 + k], [-2.0 * k as f64, 0.0, 0.0]);
            assert_eq!(l.vectors()[10 + k], [0.0, k as f64, 0.0]);
            assert_eq!(l.vectors()[15 + k], [0.0, -(k as f64), 0.0]);
            assert_eq!(l.vectors()[20 + k], [0.0, 0.0, 0.5 * k as f64]);
            assert_eq!(l.vectors()[25 + k], [0.0, 0.0, -0.5 * k as f64]);
        }
    }

    #[test]
    fn label_of_agrees_with_vectors() {
        let l = LabelSet::axis_aligned(3, 6.0).unwrap();
        for axis in 0..3 {
            for positive in [true, false] {
                for k in 1..=3 {
                    let lab = l.label_of(axis, positive, k).unwrap() as usize;
                    let v = l.vector(lab).unwrap();
                    let want = if positive { 2.0 * k as f64 } else { -2.0 * k as f64 };
                    for (c, &vc) in v.iter().enumerate() {
                        assert_eq!(vc, if c == axis { want } else { 0.0 });
                    }
                }
            }
        }
        assert_eq!(l.label_of(3, true, 1), None);
        assert_eq!(l.label_of(0, true, 0), None);
        assert_eq!(l.label_of(0, true, 4), None);
        assert_eq!(l.vector(19), None);
    }

    #[test]
    fn every_nonzero_vector_is_on_one_axis_and_within_max() {
        let max = [7.0, 3.0, 1.0];
        let l = LabelSet::axis_aligned(4, max).unwrap();
        let mut distinct = l.vectors().to_vec();
        distinct.sort_by(|a, b| a.partial_cmp(b).unwrap());
        distinct.dedup();
        assert_eq!(distinct.len(), 25);
        for v in &l.vectors()[1..] {
            let nonzero: Vec<usize> = (0..3).filter(|&c| v[c] != 0.0).collect();
            assert_eq!(nonzero.len(), 1);
            let c = nonzero[0];
            assert!(v[c].abs() <= max[c] + 1e-12);
        }
    }

    #[test]
    fn labels_along_grid_axes_follow_the_direction_columns() {
        let (c, s) = (30f64.to_radians().cos(), 30f64.to_radians().sin());
        let axes = [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]];
        let l = LabelSet::along_axes(2, 4.0, axes).unwrap();
        assert_eq!(l.len(), 13);
        let v = l.vector(l.label_of(1, false, 2).unwrap() as usize).unwrap(); // −4 mm along column 1
        for (got, want) in v.iter().zip([4.0 * s, -4.0 * c, 0.0]) {
            assert!((got - want).abs() < 1e-12, "{v:?}");
        }
    }

    #[test]
    fn bad_parameters_are_errors() {
        assert_eq!(LabelSet::axis_aligned(0, 1.0), Err(LabelError::Steps { n: 0 }));
        assert_eq!(LabelSet::axis_aligned(10923, 1.0), Err(LabelError::Steps { n: 10923 }));
        assert!(LabelSet::axis_aligned(10922, 1.0).is_ok());
        assert_eq!(
            LabelSet::axis_aligned(5, [1.0, -1.0, 1.0]),
            Err(LabelError::MaxDisplacement { axis: 1, value: -1.0 })
        );
        assert!(LabelSet::axis_aligned(5, [1.0, 1.0, f64::NAN]).is_err());
        assert!(LabelSet::axis_aligned(5, f64::INFINITY).is_err());
    }
}
