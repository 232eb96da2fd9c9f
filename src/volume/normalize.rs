//! Intensity normalisation: robust percentile scaling and histogram matching.
//!
//! MR intensities have no unit (DESIGN §3.4): before SAD/SSD both images are put on a common scale.
//!
//! * [`normalize_percentiles`] maps the `low` percentile of an image to 0 and the `high` one to 1
//!   (defaults p1 → 0, p99 → 1) by one affine map of the intensities. With `clamp` (the default) the
//!   result is cut to [0, 1], so outliers (metal, the −2048 padding outside a CT's reconstruction
//!   circle, a hot vessel) cannot dominate a metric; without it the same linear map is applied to
//!   every voxel and values outside [0, 1] are kept.
//! * [`match_histogram`] maps the intensities of one image so that its quantiles inside a mask match
//!   those of a reference image inside the reference's mask: a monotone, piecewise-linear map
//!   through matched quantiles, extrapolated linearly beyond the outermost ones (as ITK's
//!   `HistogramMatchingImageFilter`). Pass masks of the overlap region to match only where the two
//!   images see the same anatomy.
//!
//! Percentiles are those of numpy's default ("linear"): for `n` sorted values `v`, percentile `p` is
//! `v` at fractional rank `p/100·(n − 1)`, linearly interpolated. A mask is a volume on the same
//! grid (same shape) whose voxels `> 0.5` are foreground; non-finite voxel values are ignored.

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::Volume;

/// Errors of intensity normalisation.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum NormalizeError {
    /// A mask is not on the grid of the image it selects from.
    #[error("mask shape {mask:?} differs from the image shape {image:?}")]
    MaskShape {
        /// Shape of the mask (voxels).
        mask: [usize; 3],
        /// Shape of the image (voxels).
        image: [usize; 3],
    },
    /// No finite voxel inside the mask.
    #[error("no finite voxel inside the {which} mask")]
    Empty {
        /// Which image ("image", "source" or "reference").
        which: &'static str,
    },
    /// All selected voxels have the same value: there is no scale to normalise.
    #[error("the {which} image is flat inside its mask (every voxel is {value})")]
    Flat {
        /// Which image.
        which: &'static str,
        /// The single value.
        value: f64,
    },
    /// A parameter is out of range.
    #[error("invalid normalisation parameter: {0}")]
    BadParameter(String),
}

/// Parameters of [`normalize_percentiles`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct NormalizeParams {
    /// Percentile (0–100) mapped to 0. Default 1.
    pub low_percentile: f64,
    /// Percentile (0–100, above `low_percentile`) mapped to 1. Default 99.
    pub high_percentile: f64,
    /// Cut the result to [0, 1] (default true); false keeps the linear map everywhere.
    pub clamp: bool,
}

impl Default for NormalizeParams {
    fn default() -> Self {
        Self { low_percentile: 1.0, high_percentile: 99.0, clamp: true }
    }
}

/// What [`normalize_percentiles`] did: `out = (in − low_value) / (high_value − low_value)`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct NormalizeInfo {
    /// Input intensity mapped to 0.
    pub low_value: f64,
    /// Input intensity mapped to 1.
    pub high_value: f64,
    /// True when the two percentiles coincided (an image that is mostly one value) and the full
    /// foreground range min..max was used instead.
    pub used_full_range: bool,
}

/// Parameters of [`match_histogram`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct HistogramMatchParams {
    /// Number of matched quantiles (≥ 2), evenly spaced in percentile from `low_percentile` to
    /// `high_percentile`. Default 64.
    pub match_points: usize,
    /// Lowest matched percentile (0–100). Default 1: the extremes are noisy.
    pub low_percentile: f64,
    /// Highest matched percentile (0–100). Default 99.
    pub high_percentile: f64,
}

impl Default for HistogramMatchParams {
    fn default() -> Self {
        Self { match_points: 64, low_percentile: 1.0, high_percentile: 99.0 }
    }
}

/// Finite voxel values of `v` inside `mask` (all finite values without a mask), sorted ascending.
pub fn sorted_foreground(v: &Volume, mask: Option<&Volume>) -> Result<Vec<f32>, NormalizeError> {
    let mut vals = foreground(v, mask)?;
    vals.par_sort_unstable_by(f32::total_cmp);
    Ok(vals)
}

/// Percentile `p` (0–100) of ascending `sorted` values, numpy "linear" definition (the value at
/// fractional rank `p/100 · (n − 1)`, interpolated between its two neighbours; at a whole rank the
/// value itself, whatever its neighbour); `None` if empty. The one percentile of the project: image
/// intensities (`f32`) and mesh quality distributions (`f64`).
pub fn percentile_of_sorted<T: Copy + Into<f64>>(sorted: &[T], p: f64) -> Option<f64> {
    let n = sorted.len();
    if n == 0 {
        return None;
    }
    let rank = (p.clamp(0.0, 100.0) / 100.0) * (n - 1) as f64;
    let lo = rank.floor() as usize;
    let hi = (lo + 1).min(n - 1);
    let f = rank - lo as f64;
    let a: f64 = sorted[lo].into();
    if f == 0.0 {
        return Some(a);
    }
    Some(a * (1.0 - f) + sorted[hi].into() * f)
}

fn check_percentiles(low: f64, high: f64) -> Result<(), NormalizeError> {
    if !(low.is_finite() && high.is_finite() && (0.0..=100.0).contains(&low) && (0.0..=100.0).contains(&high))
        || low >= high
    {
        return Err(NormalizeError::BadParameter(format!(
            "percentiles must satisfy 0 <= low < high <= 100, got low {low}, high {high}"
        )));
    }
    Ok(())
}

/// Percentiles `ps` (0–100, any order) of unsorted `values`, numpy "linear" definition, by
/// selection (O(n) per percentile instead of a full sort); `values` is reordered. `None` if empty.
pub fn percentiles_unsorted(values: &mut [f32], ps: &[f64]) -> Option<Vec<f64>> {
    let n = values.len();
    if n == 0 {
        return None;
    }
    let out = ps
        .iter()
        .map(|&p| {
            let rank = (p.clamp(0.0, 100.0) / 100.0) * (n - 1) as f64;
            let lo = rank.floor() as usize;
            let f = rank - lo as f64;
            let (_, &mut a, right) = values.select_nth_unstable_by(lo, f32::total_cmp);
            // The next order statistic is the smallest value to the right of the selected one.
            let b = right.iter().copied().min_by(f32::total_cmp).unwrap_or(a);
            a as f64 * (1.0 - f) + b as f64 * f
        })
        .collect();
    Some(out)
}

/// Finite voxel values of `v` inside `mask` (all finite values without a mask), in memory order.
fn foreground(v: &Volume, mask: Option<&Volume>) -> Result<Vec<f32>, NormalizeError> {
    let data = v.as_slice();
    match mask {
        Some(m) => {
            if m.geometry.shape != v.geometry.shape {
                return Err(NormalizeError::MaskShape { mask: m.geometry.shape, image: v.geometry.shape });
            }
            Ok(data
                .iter()
                .zip(m.as_slice())
                .filter(|(x, &w)| w > 0.5 && x.is_finite())
                .map(|(x, _)| *x)
                .collect())
        }
        None => Ok(data.iter().copied().filter(|x| x.is_finite()).collect()),
    }
}

/// The intensity pair (low, high) that [`normalize_percentiles`] maps to (0, 1), without applying it.
pub fn percentile_range(
    v: &Volume,
    mask: Option<&Volume>,
    params: &NormalizeParams,
) -> Result<NormalizeInfo, NormalizeError> {
    check_percentiles(params.low_percentile, params.high_percentile)?;
    let mut vals = foreground(v, mask)?;
    let Some(q) = percentiles_unsorted(&mut vals, &[params.low_percentile, params.high_percentile]) else {
        return Err(NormalizeError::Empty { which: "image" });
    };
    let (lo, hi) = (q[0], q[1]);
    if hi > lo {
        return Ok(NormalizeInfo { low_value: lo, high_value: hi, used_full_range: false });
    }
    let min = vals.iter().copied().fold(f32::INFINITY, f32::min) as f64;
    let max = vals.iter().copied().fold(f32::NEG_INFINITY, f32::max) as f64;
    if max > min {
        Ok(NormalizeInfo { low_value: min, high_value: max, used_full_range: true })
    } else {
        Err(NormalizeError::Flat { which: "image", value: min })
    }
}

/// A mask (1 / 0) of the voxels where both `a` and `b` — two volumes on the same grid — are finite:
/// the overlap of a subject and an atlas resampled onto it with a NaN background. Use it as both
/// masks of [`match_histogram`] to match intensities only where the two images see the same region.
pub fn finite_overlap_mask(a: &Volume, b: &Volume) -> Result<Volume, NormalizeError> {
    if a.geometry.shape != b.geometry.shape {
        return Err(NormalizeError::MaskShape { mask: b.geometry.shape, image: a.geometry.shape });
    }
    let mut out = Volume::zeros(a.geometry.clone());
    out.as_mut_slice().par_iter_mut().zip(a.as_slice().par_iter().zip(b.as_slice())).for_each(
        |(m, (x, y))| {
            *m = if x.is_finite() && y.is_finite() { 1.0 } else { 0.0 };
        },
    );
    Ok(out)
}

/// Map the `low` percentile to 0 and the `high` percentile to 1 (statistics inside `mask`, applied to
/// every voxel), clamped to [0, 1] when `params.clamp`. If the two percentiles coincide (e.g. a
/// mostly empty image) the foreground min..max is used instead, as [`NormalizeInfo`] reports.
pub fn normalize_percentiles(
    v: &Volume,
    mask: Option<&Volume>,
    params: &NormalizeParams,
) -> Result<(Volume, NormalizeInfo), NormalizeError> {
    let info = percentile_range(v, mask, params)?;
    let scale = 1.0 / (info.high_value - info.low_value);
    let (lo, clamp) = (info.low_value, params.clamp);
    let mut out = v.clone();
    out.as_mut_slice().par_iter_mut().for_each(|x| {
        let y = (*x as f64 - lo) * scale;
        *x = if clamp { y.clamp(0.0, 1.0) as f32 } else { y as f32 };
    });
    Ok((out, info))
}

/// A monotone piecewise-linear intensity map through matched quantiles, extrapolated beyond the
/// outermost points with the slopes of the end segments.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct IntensityMap {
    /// Source intensities, strictly increasing.
    pub from: Vec<f64>,
    /// Reference intensities matched to `from`, non-decreasing.
    pub to: Vec<f64>,
}

impl IntensityMap {
    /// Map one intensity.
    pub fn apply(&self, x: f64) -> f64 {
        let (f, t) = (&self.from, &self.to);
        let n = f.len();
        // `n >= 2` by construction; `seg` is the segment index whose line is used.
        let seg = match f.partition_point(|&v| v <= x) {
            0 => 0,
            p if p >= n => n - 2,
            p => p - 1,
        };
        let slope = (t[seg + 1] - t[seg]) / (f[seg + 1] - f[seg]);
        t[seg] + slope * (x - f[seg])
    }
}

/// Build the quantile map that makes `source`'s intensities inside `source_mask` follow the
/// distribution of `reference` inside `reference_mask`.
pub fn histogram_match_map(
    source: &Volume,
    source_mask: Option<&Volume>,
    reference: &Volume,
    reference_mask: Option<&Volume>,
    params: &HistogramMatchParams,
) -> Result<IntensityMap, NormalizeError> {
    check_percentiles(params.low_percentile, params.high_percentile)?;
    if params.match_points < 2 {
        return Err(NormalizeError::BadParameter(format!(
            "match_points must be at least 2, got {}",
            params.match_points
        )));
    }
    let src = sorted_foreground(source, source_mask)?;
    let rf = sorted_foreground(reference, reference_mask)?;
    if src.is_empty() {
        return Err(NormalizeError::Empty { which: "source" });
    }
    if rf.is_empty() {
        return Err(NormalizeError::Empty { which: "reference" });
    }
    let q = params.match_points;
    let mut from: Vec<f64> = Vec::with_capacity(q);
    let mut to: Vec<f64> = Vec::with_capacity(q);
    let mut tied = 1.0;
    for n in 0..q {
        let p = params.low_percentile
            + (params.high_percentile - params.low_percentile) * n as f64 / (q - 1) as f64;
        let (Some(x), Some(y)) = (percentile_of_sorted(&src, p), percentile_of_sorted(&rf, p)) else {
            continue;
        };
        // Plateaus of the source (many equal voxels) give repeated quantiles: merge them, matching
        // the mean of the reference quantiles, so `from` is strictly increasing.
        match from.last() {
            Some(&last) if x <= last => {
                let k = to.len() - 1;
                to[k] = (to[k] * tied + y) / (tied + 1.0);
                tied += 1.0;
            }
            _ => {
                from.push(x);
                to.push(y);
                tied = 1.0;
            }
        }
    }
    if from.len() < 2 {
        return Err(NormalizeError::Flat { which: "source", value: src[0] as f64 });
    }
    Ok(IntensityMap { from, to })
}

/// Histogram matching: `source` with its intensities mapped by [`histogram_match_map`] (statistics
/// inside the masks, the map applied to every voxel). Geometry is unchanged.
pub fn match_histogram(
    source: &Volume,
    source_mask: Option<&Volume>,
    reference: &Volume,
    reference_mask: Option<&Volume>,
    params: &HistogramMatchParams,
) -> Result<Volume, NormalizeError> {
    let map = histogram_match_map(source, source_mask, reference, reference_mask, params)?;
    let mut out = source.clone();
    out.as_mut_slice().par_iter_mut().for_each(|x| {
        if x.is_finite() {
            *x = map.apply(*x as f64) as f32;
        }
    });
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::volume::Geometry;

    /// Values 0, 1, …, 100 (101 voxels) in a scrambled order.
    fn ramp101() -> Volume {
        let g = Geometry::new([101, 1, 1], [1.0; 3], [0.0; 3]).unwrap();
        Volume::from_fn(g, |i, _, _| ((i * 37) % 101) as f32)
    }

    #[test]
    fn percentiles_follow_numpy_linear() {
        let s = sorted_foreground(&ramp101(), None).unwrap();
        assert_eq!(percentile_of_sorted(&s, 1.0), Some(1.0));
        assert_eq!(percentile_of_sorted(&s, 99.0), Some(99.0));
        assert_eq!(percentile_of_sorted(&s, 50.5), Some(50.5));
        // numpy.percentile([0, 10, 20, 30], 40) = 12.0
        let g = Geometry::new([4, 1, 1], [1.0; 3], [0.0; 3]).unwrap();
        let v = Volume::from_vec(g, vec![30.0, 0.0, 20.0, 10.0]).unwrap();
        let s = sorted_foreground(&v, None).unwrap();
        assert!((percentile_of_sorted(&s, 40.0).unwrap() - 12.0).abs() < 1e-12);
        assert_eq!(percentile_of_sorted::<f32>(&[], 40.0), None);
    }

    #[test]
    fn selection_percentiles_equal_sorted_percentiles() {
        let g = Geometry::new([37, 11, 3], [1.0; 3], [0.0; 3]).unwrap();
        let v = Volume::from_fn(g, |i, j, k| (((i * 7919 + j * 104_729 + k * 13) % 1009) as f32).sqrt());
        let sorted = sorted_foreground(&v, None).unwrap();
        let mut vals = v.as_slice().to_vec();
        let ps = [0.0, 1.0, 12.34, 50.0, 99.0, 100.0];
        let got = percentiles_unsorted(&mut vals, &ps).unwrap();
        for (p, g) in ps.iter().zip(&got) {
            assert_eq!(*g, percentile_of_sorted(&sorted, *p).unwrap(), "p{p}");
        }
        assert_eq!(percentiles_unsorted(&mut [], &[50.0]), None);
    }

    #[test]
    fn overlap_mask_is_where_both_are_finite() {
        let g = Geometry::new([4, 1, 1], [1.0; 3], [0.0; 3]).unwrap();
        let a = Volume::from_vec(g.clone(), vec![1.0, f32::NAN, 3.0, 4.0]).unwrap();
        let b = Volume::from_vec(g, vec![1.0, 2.0, f32::NAN, 0.0]).unwrap();
        assert_eq!(finite_overlap_mask(&a, &b).unwrap().as_slice(), &[1.0, 0.0, 0.0, 1.0]);
    }

    #[test]
    fn percentile_normalisation_maps_p1_p99_to_unit_range() {
        let v = ramp101();
        let (out, info) = normalize_percentiles(&v, None, &NormalizeParams::default()).unwrap();
        assert_eq!((info.low_value, info.high_value, info.used_full_range), (1.0, 99.0, false));
        for (x, y) in v.as_slice().iter().zip(out.as_slice()) {
            let want = ((*x as f64 - 1.0) / 98.0).clamp(0.0, 1.0);
            assert!((*y as f64 - want).abs() < 1e-6);
        }
        // Unclamped: the same line, 0 → −1/98 and 100 → 99/98.
        let p = NormalizeParams { clamp: false, ..Default::default() };
        let (out, _) = normalize_percentiles(&v, None, &p).unwrap();
        let lo = out.as_slice().iter().cloned().fold(f32::INFINITY, f32::min);
        let hi = out.as_slice().iter().cloned().fold(f32::NEG_INFINITY, f32::max);
        assert!((lo as f64 + 1.0 / 98.0).abs() < 1e-6 && (hi as f64 - 99.0 / 98.0).abs() < 1e-6);
    }

    #[test]
    fn mask_selects_statistics_and_flat_images_are_reported() {
        let v = ramp101();
        // Foreground = values 50..=100 (51 voxels): p0 = 50, p100 = 100.
        let mask =
            Volume::from_fn(v.geometry.clone(), |i, _, _| if (i * 37) % 101 >= 50 { 1.0 } else { 0.0 });
        let p = NormalizeParams { low_percentile: 0.0, high_percentile: 100.0, clamp: false };
        let (out, info) = normalize_percentiles(&v, Some(&mask), &p).unwrap();
        assert_eq!((info.low_value, info.high_value), (50.0, 100.0));
        // Applied to every voxel, including the background: 0 → −1.
        let idx0 = (0..101).find(|i| (i * 37) % 101 == 0).unwrap();
        assert!((out.data[[idx0, 0, 0]] + 1.0).abs() < 1e-6);
        // 99.8% zeros: p1 = p99 = 0, so the full range 0..7 is used.
        let g = Geometry::new([1000, 1, 1], [1.0; 3], [0.0; 3]).unwrap();
        let sparse = Volume::from_fn(g.clone(), |i, _, _| {
            if i == 3 {
                7.0
            } else if i == 4 {
                5.0
            } else {
                0.0
            }
        });
        let info = percentile_range(&sparse, None, &NormalizeParams::default()).unwrap();
        assert_eq!((info.low_value, info.high_value, info.used_full_range), (0.0, 7.0, true));
        let flat = Volume::from_fn(g.clone(), |_, _, _| 3.0);
        assert_eq!(
            normalize_percentiles(&flat, None, &NormalizeParams::default()).unwrap_err(),
            NormalizeError::Flat { which: "image", value: 3.0 }
        );
        let empty = Volume::zeros(g.clone());
        assert_eq!(
            percentile_range(&flat, Some(&empty), &NormalizeParams::default()).unwrap_err(),
            NormalizeError::Empty { which: "image" }
        );
        let other = Volume::zeros(Geometry::new([10, 10, 1], [1.0; 3], [0.0; 3]).unwrap());
        assert!(matches!(
            percentile_range(&flat, Some(&other), &NormalizeParams::default()),
            Err(NormalizeError::MaskShape { .. })
        ));
        let bad = NormalizeParams { low_percentile: 60.0, high_percentile: 40.0, clamp: true };
        assert!(matches!(percentile_range(&flat, None, &bad), Err(NormalizeError::BadParameter(_))));
    }

    #[test]
    fn histogram_matching_inverts_an_affine_intensity_change() {
        // source = 3·ref + 20 voxel by voxel; matching must give back ref exactly (its quantiles are
        // an affine image of the reference quantiles), also outside the matched percentiles
        // (the end segments extrapolate the same line).
        let g = Geometry::new([20, 20, 3], [1.0; 3], [0.0; 3]).unwrap();
        let reference = Volume::from_fn(g.clone(), |i, j, k| ((i * i + 3 * j + 7 * k) % 97) as f32 * 0.5);
        let mut source = reference.clone();
        source.as_mut_slice().iter_mut().for_each(|x| *x = 3.0 * *x + 20.0);
        let out = match_histogram(&source, None, &reference, None, &HistogramMatchParams::default()).unwrap();
        for (a, b) in out.as_slice().iter().zip(reference.as_slice()) {
            assert!((a - b).abs() < 1e-3, "{a} vs {b}");
        }
    }

    #[test]
    fn histogram_matching_inside_masks_and_monotone_nonlinear() {
        // Reference: uniform 0..1 ramp on the left half (mask), garbage on the right.
        // Source: the square of a 0..1 ramp, masked on its right half. Matching maps x → √x there.
        let g = Geometry::new([200, 1, 1], [1.0; 3], [0.0; 3]).unwrap();
        let reference = Volume::from_fn(g.clone(), |i, _, _| if i < 100 { i as f32 / 99.0 } else { 500.0 });
        let rmask = Volume::from_fn(g.clone(), |i, _, _| (i < 100) as u8 as f32);
        let source =
            Volume::from_fn(
                g.clone(),
                |i, _, _| if i >= 100 { ((i - 100) as f32 / 99.0).powi(2) } else { -9.0 },
            );
        let smask = Volume::from_fn(g.clone(), |i, _, _| (i >= 100) as u8 as f32);
        let p = HistogramMatchParams { match_points: 101, low_percentile: 0.0, high_percentile: 100.0 };
        let out = match_histogram(&source, Some(&smask), &reference, Some(&rmask), &p).unwrap();
        for i in 100..200 {
            let want = (i - 100) as f32 / 99.0;
            assert!((out.data[[i, 0, 0]] - want).abs() < 2e-2, "{i}: {} vs {want}", out.data[[i, 0, 0]]);
        }
        // The map is monotone and through the end points.
        let map = histogram_match_map(&source, Some(&smask), &reference, Some(&rmask), &p).unwrap();
        assert!(map.from.windows(2).all(|w| w[0] < w[1]) && map.to.windows(2).all(|w| w[0] <= w[1]));
        assert!((map.apply(0.0)).abs() < 1e-9 && (map.apply(1.0) - 1.0).abs() < 1e-6);
        // A flat source cannot be matched.
        let flat = Volume::from_fn(g.clone(), |_, _, _| 2.0);
        assert!(matches!(
            match_histogram(&flat, None, &reference, None, &p),
            Err(NormalizeError::Flat { .. })
        ));
    }

    #[test]
    fn intensity_map_extrapolates_with_end_slopes() {
        let m = IntensityMap { from: vec![0.0, 1.0, 3.0], to: vec![10.0, 20.0, 24.0] };
        assert_eq!(m.apply(-1.0), 0.0);
        assert_eq!(m.apply(0.5), 15.0);
        assert_eq!(m.apply(2.0), 22.0);
        assert_eq!(m.apply(5.0), 28.0);
    }
}
