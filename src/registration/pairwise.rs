//! The pairwise (regularisation) potential of the registration MRF, paper Eq. 10:
//!
//! ```text
//! V_pq(l_p, l_q) = λ · |(R(p) + d_lp) − (R(q) + d_lq)| = λ · |r_pq + d_lp − d_lq|
//! ```
//!
//! where `d_l` are the label displacements (mm, LPS), `R(p)` the current displacement projected on
//! control point `p` (Eq. 11) and `r_pq = R(p) − R(q)` is given per edge. The Euclidean norm makes
//! this a metric-like term, but not a metric over labels when `r ≠ 0` (`V(a, a) = λ|r| ≠ 0`), so
//! expansion moves on it can be non-submodular.
//!
//! The min-sum messages `min_b h[b] + λ|c + d_a − d_b|` are computed by the SIMD kernel of
//! [`crate::registration::mrf`]'s Euclidean min-convolution (`O(L²)`, AVX2 when the CPU has it).

use super::labels::LabelSet;
use super::mrf::euclidean::Points;
use super::mrf::Pairwise;

/// Errors building the pairwise term.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum PairwiseError {
    /// λ is negative, NaN or infinite.
    #[error("pairwise term: λ = {0}; it must be finite and ≥ 0")]
    Lambda(f64),
    /// A label vector or edge offset is NaN or infinite.
    #[error("pairwise term: {what} {index} = {value:?} mm is not finite")]
    NotFinite {
        /// `"label"` or `"edge offset"`.
        what: &'static str,
        /// Its index.
        index: usize,
        /// The vector (mm).
        value: [f64; 3],
    },
    /// No labels, or more than `u16` labels.
    #[error("pairwise term: {0} labels; need 1 ..= 65536")]
    LabelCount(usize),
}

/// The paper's pairwise term `λ |r_pq + d_lp − d_lq|` (Eq. 10), per edge `[p, q]` of the problem.
#[derive(Debug, Clone, PartialEq)]
pub struct DisplacementPairwise {
    /// Weight λ (energy per mm).
    lambda: f32,
    /// Label displacements (mm, LPS).
    labels: Vec<[f32; 3]>,
    /// `r_pq = R(p) − R(q)` per edge (mm, LPS).
    edge_offsets: Vec<[f32; 3]>,
    /// `λ · d_l` for the message kernel.
    points: Points,
}

impl DisplacementPairwise {
    /// The term for weight `lambda` (≥ 0, energy per mm), label vectors `labels` (mm) and per-edge
    /// offsets `edge_offsets[e] = R(p) − R(q)` (mm) for edge `e = [p, q]`.
    pub fn new(lambda: f64, labels: &[[f64; 3]], edge_offsets: &[[f64; 3]]) -> Result<Self, PairwiseError> {
        if !(lambda.is_finite() && lambda >= 0.0) {
            return Err(PairwiseError::Lambda(lambda));
        }
        if labels.is_empty() || labels.len() > u16::MAX as usize + 1 {
            return Err(PairwiseError::LabelCount(labels.len()));
        }
        let check = |what, v: &[[f64; 3]]| {
            v.iter()
                .position(|d| !d.iter().all(|c| c.is_finite()))
                .map_or(Ok(()), |index| Err(PairwiseError::NotFinite { what, index, value: v[index] }))
        };
        check("label", labels)?;
        check("edge offset", edge_offsets)?;
        // Values finite in f64 may still overflow f32.
        if !(lambda as f32).is_finite() {
            return Err(PairwiseError::Lambda(lambda));
        }
        let to32 = |d: &[f64; 3]| [d[0] as f32, d[1] as f32, d[2] as f32];
        let check32 = |what, v: &[[f64; 3]]| {
            let bad =
                |d: &[f64; 3]| to32(d).iter().any(|c| !c.is_finite() || (lambda as f32 * c).is_infinite());
            v.iter()
                .position(bad)
                .map_or(Ok(()), |index| Err(PairwiseError::NotFinite { what, index, value: v[index] }))
        };
        check32("label", labels)?;
        check32("edge offset", edge_offsets)?;
        let labels: Vec<[f32; 3]> = labels.iter().map(to32).collect();
        Ok(Self {
            lambda: lambda as f32,
            points: Points::new(&labels, lambda as f32),
            labels,
            edge_offsets: edge_offsets.iter().map(to32).collect(),
        })
    }

    /// The term on a [`LabelSet`].
    pub fn from_label_set(
        lambda: f64,
        labels: &LabelSet,
        edge_offsets: &[[f64; 3]],
    ) -> Result<Self, PairwiseError> {
        Self::new(lambda, labels.vectors(), edge_offsets)
    }

    /// λ (energy per mm).
    pub fn lambda(&self) -> f32 {
        self.lambda
    }

    /// Label displacements (mm).
    pub fn labels(&self) -> &[[f32; 3]] {
        &self.labels
    }

    /// Per-edge offsets `R(p) − R(q)` (mm).
    pub fn edge_offsets(&self) -> &[[f32; 3]] {
        &self.edge_offsets
    }

    /// The message kernel on one edge: `c = r` for messages to the first node, `−r` to the second.
    fn kernel(&self, edge: usize, h: &[f32], out: &mut [f32], arg: Option<&mut [u16]>, from_first: bool) {
        let r = self.edge_offsets[edge];
        let l = self.lambda;
        let c = if from_first { [-l * r[0], -l * r[1], -l * r[2]] } else { [l * r[0], l * r[1], l * r[2]] };
        self.points.min_conv(c, h, out, arg);
    }
}

impl Pairwise for DisplacementPairwise {
    #[inline]
    fn cost(&self, edge: usize, lp: usize, lq: usize) -> f32 {
        let r = self.edge_offsets[edge];
        let (a, b) = (self.labels[lp], self.labels[lq]);
        let ex = r[0] + a[0] - b[0];
        let ey = r[1] + a[1] - b[1];
        let ez = r[2] + a[2] - b[2];
        self.lambda * (ex * ex + ey * ey + ez * ez).sqrt()
    }

    fn n_edges(&self) -> Option<usize> {
        Some(self.edge_offsets.len())
    }

    fn n_labels(&self) -> Option<usize> {
        Some(self.labels.len())
    }

    fn min_sum(&self, edge: usize, h: &[f32], out: &mut [f32], from_first: bool) {
        self.kernel(edge, h, out, None, from_first);
    }

    fn min_sum_argmin(&self, edge: usize, h: &[f32], out: &mut [f32], arg: &mut [u16], from_first: bool) {
        self.kernel(edge, h, out, Some(arg), from_first);
    }

    fn add_cost_row(&self, edge: usize, other: usize, this_is_first: bool, out: &mut [f32]) {
        // this first: λ|r + d_k − d_o|; this second: λ|r + d_o − d_k| = λ|−r + d_k − d_o|.
        let r = self.edge_offsets[edge];
        let l = if this_is_first { self.lambda } else { -self.lambda };
        self.points.add_row([l * r[0], l * r[1], l * r[2]], other, out);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::registration::mrf::TablePairwise;

    fn lcg(s: &mut u64) -> f64 {
        *s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        ((*s >> 11) as f64) / ((1u64 << 53) as f64)
    }

    #[test]
    fn cost_is_lambda_times_norm_of_offset_plus_label_difference() {
        let labels = LabelSet::axis_aligned(2, 4.0).unwrap(); // ±2, ±4 mm
        let pw =
            DisplacementPairwise::from_label_set(0.5, &labels, &[[1.0, 0.0, 0.0], [0.0, 3.0, 0.0]]).unwrap();
        let px2 = labels.label_of(0, true, 1).unwrap() as usize; // +2 mm x
        let nx2 = labels.label_of(0, false, 1).unwrap() as usize; // −2 mm x
        let py4 = labels.label_of(1, true, 2).unwrap() as usize; // +4 mm y
                                                                 // edge 0: r = (1,0,0); labels (+2x, −2x): |(1+2+2, 0, 0)| = 5
        assert_eq!(pw.cost(0, px2, nx2), 2.5);
        // V(a, a) = λ|r|
        assert_eq!(pw.cost(0, py4, py4), 0.5);
        // edge 1: r = (0,3,0); labels (0, +4y): |(0, −1, 0)| = 1; (+4y, 0): 7
        assert_eq!(pw.cost(1, 0, py4), 0.5);
        assert_eq!(pw.cost(1, py4, 0), 3.5);
        // 3-4-5: r = (0,3,0), lp = +4... use labels (−2x... ) |(−2−... )|
        assert!((pw.cost(1, nx2, 0) - 0.5 * (4.0f32 + 9.0).sqrt()).abs() < 1e-6);
    }

    #[test]
    fn fast_messages_match_the_generic_definition() {
        let mut s = 3u64;
        for n_steps in [1usize, 2, 5, 12] {
            let labels = LabelSet::axis_aligned(n_steps, [6.0, 4.0, 2.5]).unwrap();
            let n = labels.len();
            let offsets: Vec<[f64; 3]> = (0..4)
                .map(|_| [lcg(&mut s) * 8.0 - 4.0, lcg(&mut s) * 8.0 - 4.0, lcg(&mut s) * 2.0 - 1.0])
                .collect();
            let pw = DisplacementPairwise::from_label_set(0.7, &labels, &offsets).unwrap();
            // The same costs as a table, per edge, through the generic default methods.
            for (e, _) in offsets.iter().enumerate() {
                let table: Vec<f32> = (0..n * n).map(|i| pw.cost(e, i / n, i % n)).collect();
                let generic = TablePairwise::new(n, table).unwrap();
                let h: Vec<f32> = (0..n).map(|_| (lcg(&mut s) * 10.0) as f32).collect();
                for from_first in [true, false] {
                    let (mut o1, mut o2) = (vec![0.0; n], vec![0.0; n]);
                    let (mut a1, mut a2) = (vec![0u16; n], vec![0u16; n]);
                    pw.min_sum_argmin(e, &h, &mut o1, &mut a1, from_first);
                    generic.min_sum_argmin(0, &h, &mut o2, &mut a2, from_first);
                    for i in 0..n {
                        assert!(
                            (o1[i] - o2[i]).abs() <= 1e-5 * (1.0 + o2[i].abs()),
                            "{} vs {}",
                            o1[i],
                            o2[i]
                        );
                        // The fast argmin attains the minimum (ties may pick another label).
                        let b = a1[i] as usize;
                        let attained =
                            if from_first { h[b] + pw.cost(e, b, i) } else { pw.cost(e, i, b) + h[b] };
                        assert!((attained - o2[i]).abs() <= 1e-5 * (1.0 + o2[i].abs()));
                    }
                    pw.min_sum(e, &h, &mut o1, from_first);
                    for i in 0..n {
                        assert!((o1[i] - o2[i]).abs() <= 1e-5 * (1.0 + o2[i].abs()));
                    }
                    // Cost rows: this node first (row over lp) or second (row over lq).
                    let other = (e * 7) % n;
                    let mut row = h.clone();
                    pw.add_cost_row(e, other, from_first, &mut row);
                    for k in 0..n {
                        let c = if from_first { pw.cost(e, k, other) } else { pw.cost(e, other, k) };
                        assert!((row[k] - (h[k] + c)).abs() <= 1e-5 * (1.0 + row[k].abs()));
                    }
                }
            }
        }
    }

    #[test]
    fn bad_parameters_are_errors() {
        let l = [[0.0; 3]];
        assert_eq!(DisplacementPairwise::new(-1.0, &l, &[]), Err(PairwiseError::Lambda(-1.0)));
        assert_eq!(DisplacementPairwise::new(1.0, &[], &[]), Err(PairwiseError::LabelCount(0)));
        assert!(matches!(
            DisplacementPairwise::new(1.0, &l, &[[0.0, f64::NAN, 0.0]]),
            Err(PairwiseError::NotFinite { what: "edge offset", index: 0, .. })
        ));
        // Finite in f64, not in f32.
        assert!(DisplacementPairwise::new(1.0, &l, &[[0.0, 1e300, 0.0]]).is_err());
        assert!(DisplacementPairwise::new(1e300, &l, &[]).is_err());
    }
}
