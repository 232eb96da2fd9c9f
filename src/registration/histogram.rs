//! The joint intensity histogram of the fixed image and the warped atlas: one definition for the
//! mutual-information unary ([`super::unary::PointwiseMi`]) and the outlier detection
//! ([`super::outliers`]).
//!
//! Intensities are on the non-rigid stages' normalised scale (p1 → 0, p99 → 1). Each axis spans an
//! [`IntensityRange`]: [0, 1] for the MI unary (values outside fall into the end bins), or an image's
//! whole range where the brightest or darkest percent matters (a lesion can be twice as bright as
//! anything the atlas has). The counts are Parzen-smoothed with a `[1 2 1] / 4` kernel along both
//! axes and start from a small floor, so no bin is empty.

/// Bins per axis.
pub const BINS: usize = 32;
/// Count every bin starts from (keeps logarithms and ratios finite).
const FLOOR: f64 = 1e-3;

/// The intensities one histogram axis spans: `BINS` equal bins from `lo` to `hi`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct IntensityRange {
    lo: f32,
    hi: f32,
}

impl IntensityRange {
    /// The normalised scale's [0, 1].
    pub const UNIT: IntensityRange = IntensityRange { lo: 0.0, hi: 1.0 };

    /// From the smallest to the largest finite value (the unit range when there is none or all
    /// values are equal).
    pub fn of(v: &[f32]) -> Self {
        let (lo, hi) = v
            .iter()
            .filter(|x| x.is_finite())
            .fold((f32::INFINITY, f32::NEG_INFINITY), |(lo, hi), &x| (lo.min(x), hi.max(x)));
        if hi > lo {
            Self { lo, hi }
        } else {
            Self::UNIT
        }
    }

    /// The bin of a value (clamped to the range; non-finite values → bin 0).
    #[inline]
    pub fn bin(&self, v: f32) -> usize {
        let t = (v - self.lo) / (self.hi - self.lo);
        let t = if t.is_finite() { t.clamp(0.0, 1.0) } else { 0.0 };
        ((t * BINS as f32) as usize).min(BINS - 1)
    }
}

/// Smoothed joint counts `h[i · BINS + j]`, `i` the fixed intensity's bin, `j` the warped atlas'.
#[derive(Debug, Clone)]
pub struct JointHistogram {
    counts: Vec<f64>,
    ranges: [IntensityRange; 2],
}

impl JointHistogram {
    /// Count the pairs of the two images (same grid, same length) over `[fixed, warped]` ranges.
    pub fn estimate(fixed: &[f32], warped: &[f32], ranges: [IntensityRange; 2]) -> Self {
        let b = BINS;
        let mut h = vec![FLOOR; b * b];
        for (&a, &c) in fixed.iter().zip(warped) {
            h[ranges[0].bin(a) * b + ranges[1].bin(c)] += 1.0;
        }
        let h = smooth(&smooth(&h, true), false);
        Self { counts: h, ranges }
    }

    /// The index `i · BINS + j` of a fixed / warped intensity pair in the per-pair tables.
    #[inline]
    pub fn pair(&self, fixed: f32, warped: f32) -> usize {
        self.ranges[0].bin(fixed) * BINS + self.ranges[1].bin(warped)
    }

    /// Smoothed count of a bin pair.
    #[inline]
    pub fn count(&self, fixed_bin: usize, warped_bin: usize) -> f64 {
        self.counts[fixed_bin * BINS + warped_bin]
    }

    /// `−log p(i, j) / (p(i) p(j))` for every bin pair, `[i · BINS + j]`.
    pub fn pointwise_mi(&self) -> Vec<f64> {
        let b = BINS;
        let h = &self.counts;
        let total: f64 = h.iter().sum();
        let px: Vec<f64> = (0..b).map(|x| (0..b).map(|y| h[x * b + y]).sum::<f64>() / total).collect();
        let py: Vec<f64> = (0..b).map(|y| (0..b).map(|x| h[x * b + y]).sum::<f64>() / total).collect();
        (0..b * b).map(|t| -((h[t] / total) / (px[t / b] * py[t % b])).ln()).collect()
    }

    /// For every bin pair, `p(i | j) / max_i' p(i' | j)`: how likely the fixed intensity is, given
    /// the warped atlas', relative to the most likely one (1 at the mode, → 0 for pairs never seen).
    pub fn relative_conditional(&self) -> Vec<f64> {
        let b = BINS;
        let h = &self.counts;
        let mode: Vec<f64> = (0..b).map(|y| (0..b).map(|x| h[x * b + y]).fold(0.0, f64::max)).collect();
        (0..b * b).map(|t| h[t] / mode[t % b]).collect()
    }
}

/// One `[1 2 1] / 4` pass along one axis; at the edges the missing neighbour is the bin itself.
fn smooth(h: &[f64], along_x: bool) -> Vec<f64> {
    let b = BINS;
    let mut o = vec![0.0; b * b];
    for x in 0..b {
        for y in 0..b {
            let get = |dx: isize, dy: isize| {
                let (xx, yy) = (x as isize + dx, y as isize + dy);
                if xx < 0 || yy < 0 || xx >= b as isize || yy >= b as isize {
                    h[x * b + y]
                } else {
                    h[xx as usize * b + yy as usize]
                }
            };
            o[x * b + y] = if along_x {
                0.25 * get(-1, 0) + 0.5 * get(0, 0) + 0.25 * get(1, 0)
            } else {
                0.25 * get(0, -1) + 0.5 * get(0, 0) + 0.25 * get(0, 1)
            };
        }
    }
    o
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bins_cover_the_range_and_clamp_outside() {
        let bin = |v| IntensityRange::UNIT.bin(v);
        assert_eq!(bin(0.0), 0);
        assert_eq!(bin(-3.0), 0);
        assert_eq!(bin(f32::NAN), 0);
        assert_eq!(bin(0.5), BINS / 2);
        assert_eq!(bin(0.999), BINS - 1);
        assert_eq!(bin(1.0), BINS - 1);
        assert_eq!(bin(7.0), BINS - 1);
        let r = IntensityRange::of(&[0.5, f32::NAN, -1.0, 3.0, f32::INFINITY]);
        assert_eq!(r, IntensityRange { lo: -1.0, hi: 3.0 });
        assert_eq!((r.bin(-1.0), r.bin(0.999), r.bin(1.0), r.bin(3.0)), (0, 15, 16, BINS - 1));
        assert_eq!(IntensityRange::of(&[2.0, 2.0]), IntensityRange::UNIT);
    }

    #[test]
    fn smoothing_keeps_the_total_count() {
        let fixed: Vec<f32> = (0..1000).map(|t| (t % 97) as f32 / 97.0).collect();
        let warped: Vec<f32> = (0..1000).map(|t| (t % 89) as f32 / 89.0).collect();
        let h = JointHistogram::estimate(&fixed, &warped, [IntensityRange::UNIT; 2]);
        let total: f64 = h.counts.iter().sum();
        assert!((total - (1000.0 + FLOOR * (BINS * BINS) as f64)).abs() < 1e-9, "{total}");
    }

    #[test]
    fn the_relative_conditional_is_one_at_the_mode_and_small_for_an_unseen_pair() {
        // Warped 0.2 always meets fixed 0.7, warped 0.8 meets fixed 0.3 (a contrast inversion).
        let mut fixed = vec![0.7f32; 500];
        fixed.extend(vec![0.3f32; 500]);
        let mut warped = vec![0.2f32; 500];
        warped.extend(vec![0.8f32; 500]);
        let h = JointHistogram::estimate(&fixed, &warped, [IntensityRange::UNIT; 2]);
        let r = h.relative_conditional();
        assert!((r[h.pair(0.7, 0.2)] - 1.0).abs() < 1e-12);
        assert!((r[h.pair(0.3, 0.8)] - 1.0).abs() < 1e-12);
        // Fixed 0.3 given warped 0.2 was never seen: only the floor's share.
        assert!(r[h.pair(0.3, 0.2)] < 1e-5);
        // One bin off the mode keeps the smoothing kernel's share along the fixed axis (2/4 → 1/4).
        assert!((r[h.pair(0.7 + 1.0 / BINS as f32, 0.2)] - 0.5).abs() < 1e-3);
    }
}
