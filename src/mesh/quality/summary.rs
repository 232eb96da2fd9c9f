//! The mesh summary of paper Tables 1–2: element counts, irregular elements, the quality histogram,
//! and min/mean/max figures with the ANSYS warning/error counts.

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::{cell_quality, check_mesh, ElementQuality, QualityError};
use crate::mesh::{CellKind, Mesh};
use crate::volume::normalize::percentile_of_sorted;

/// Bin edges of the Table 1 histogram. Bin `i` is `[edges[i], edges[i+1])`, except that the first
/// bin is open below (`< 0.03`, so it also holds irregular elements with JR or Q ≤ 0) and the last
/// is closed above (`≥ 0.8`, holding exactly-1 values), as in the reference.
pub const HISTOGRAM_EDGES: [f64; 7] = [0.0, 0.03, 0.2, 0.4, 0.6, 0.8, 1.0];

/// Warning and error tolerances of Table 2 (the paper's ANSYS settings).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct QualityTolerances {
    /// Aspect ratio warning tolerance (default 20).
    pub aspect_ratio_warning: f64,
    /// Aspect ratio error tolerance (default 1e6).
    pub aspect_ratio_error: f64,
    /// Maximum corner angle warning tolerance, degrees (default 165; ANSYS uses 155 for quads).
    pub corner_angle_warning_deg: f64,
    /// Maximum corner angle error tolerance, degrees (default 179.9).
    pub corner_angle_error_deg: f64,
}

impl Default for QualityTolerances {
    fn default() -> Self {
        Self {
            aspect_ratio_warning: 20.0,
            aspect_ratio_error: 1e6,
            corner_angle_warning_deg: 165.0,
            corner_angle_error_deg: 179.9,
        }
    }
}

impl QualityTolerances {
    /// Whether an aspect ratio is a Table 2 error (`> aspect_ratio_error`).
    #[inline]
    pub fn is_aspect_ratio_error(&self, v: f64) -> bool {
        v > self.aspect_ratio_error
    }

    /// Whether a maximum corner angle (degrees) is a Table 2 error (`> corner_angle_error_deg`).
    #[inline]
    pub fn is_corner_angle_error(&self, deg: f64) -> bool {
        deg > self.corner_angle_error_deg
    }

    /// Whether an element has any Table 2 error (aspect ratio or maximum corner angle).
    #[inline]
    pub fn is_table2_error(&self, e: &ElementQuality) -> bool {
        self.is_aspect_ratio_error(e.aspect_ratio) || self.is_corner_angle_error(e.max_corner_angle_deg)
    }
}

/// Number of elements of each kind.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct ElementCounts {
    /// All elements.
    pub total: usize,
    /// Tetrahedra.
    pub tetra: usize,
    /// Pyramids.
    pub pyramid: usize,
    /// Wedges.
    pub wedge: usize,
    /// Hexahedra.
    pub hexahedron: usize,
}

/// The Table 1 histogram.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Histogram {
    /// Bin edges, [`HISTOGRAM_EDGES`].
    pub edges: [f64; 7],
    /// Percentage of all elements in each of the 6 bins (sums to 100 unless the mesh is empty).
    pub percent: [f64; 6],
}

/// Minimum and mean of a per-element value.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct MinMean {
    /// Smallest value.
    pub min: f64,
    /// Arithmetic mean.
    pub mean: f64,
}

/// Maximum of a per-element value and how many elements exceed the warning / error tolerance.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ToleranceCounts {
    /// Largest value.
    pub max: f64,
    /// Elements with value > warning tolerance (errors are counted here too, as the reference does).
    pub warnings: usize,
    /// Elements with value > error tolerance.
    pub errors: usize,
}

/// Quality of a whole mesh (paper Tables 1–2). JSON keys are part of the interface.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct QualitySummary {
    /// Element counts per kind.
    pub elements: ElementCounts,
    /// Elements with a corner detJ ≤ 0 (tetrahedra: Q ≤ 0).
    pub irregular: usize,
    /// Table 1: share of all elements per quality bin, pooling JR (hexahedra, wedges, pyramids)
    /// and Q (tetrahedra) as the paper does.
    pub histogram: Histogram,
    /// Jacobian ratio over the hexahedra, wedges and pyramids (null if there are none).
    pub jacobian_ratio: Option<MinMean>,
    /// Q over the tetrahedra (null if there are none).
    pub tetra_q: Option<MinMean>,
    /// Aspect ratio (longest / shortest edge) over all elements (null for an empty mesh).
    pub aspect_ratio: Option<ToleranceCounts>,
    /// Maximum face-corner angle (degrees) over all elements (null for an empty mesh).
    pub max_corner_angle_deg: Option<ToleranceCounts>,
    /// Verdict scaled Jacobian over all elements (null for an empty mesh).
    pub scaled_jacobian: Option<MinMean>,
    /// Distribution of the Jacobian ratio over the hexahedra, wedges and pyramids (null if none).
    pub jacobian_ratio_distribution: Option<Distribution>,
    /// Distribution of Q over the tetrahedra (null if none).
    pub tetra_q_distribution: Option<Distribution>,
}

/// The Table 1 value below which the paper (after ANSYS' 1/30) calls an element unacceptably poor:
/// the first histogram edge above 0, [`HISTOGRAM_EDGES`]`[1]` = 0.03.
pub const POOR_QUALITY_THRESHOLD: f64 = HISTOGRAM_EDGES[1];

/// The distribution of a Table 1 value (JR or Q) over the elements it applies to: the figures that
/// make "the quality is preserved" comparable between an atlas and its morphed meshes.
/// Percentiles as everywhere in the project: [`percentile_of_sorted`] (numpy's "linear").
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Distribution {
    /// Number of elements.
    pub n: usize,
    /// Smallest value.
    pub min: f64,
    /// 1st percentile.
    pub p1: f64,
    /// 5th percentile.
    pub p5: f64,
    /// Median (50th percentile).
    pub median: f64,
    /// Arithmetic mean.
    pub mean: f64,
    /// Largest value.
    pub max: f64,
    /// Elements with a value ≤ 0 (irregular, or NaN).
    pub non_positive: usize,
    /// Elements with a value below [`POOR_QUALITY_THRESHOLD`] (0.03), the irregular ones included.
    pub below_poor: usize,
}

impl Distribution {
    /// The distribution of `values` (sorted in place); `None` when there are none. NaN sorts last
    /// and counts as non-positive and poor.
    pub fn of(values: &mut [f64]) -> Option<Self> {
        if values.is_empty() {
            return None;
        }
        values.sort_unstable_by(f64::total_cmp);
        let n = values.len();
        let pct = |p: f64| percentile_of_sorted(values, p).unwrap_or(f64::NAN);
        let bad = |v: f64, below: fn(f64) -> bool| below(v) || v.is_nan();
        Some(Self {
            n,
            min: values[0],
            p1: pct(1.0),
            p5: pct(5.0),
            median: pct(50.0),
            mean: values.iter().sum::<f64>() / n as f64,
            max: values[n - 1],
            non_positive: values.iter().filter(|&&v| bad(v, |v| v <= 0.0)).count(),
            below_poor: values.iter().filter(|&&v| bad(v, |v| v < POOR_QUALITY_THRESHOLD)).count(),
        })
    }
}

#[derive(Debug, Clone, Copy)]
struct MinMeanAcc {
    min: f64,
    sum: f64,
    n: usize,
}

impl Default for MinMeanAcc {
    fn default() -> Self {
        Self { min: f64::INFINITY, sum: 0.0, n: 0 }
    }
}

impl MinMeanAcc {
    #[inline]
    fn add(&mut self, v: f64) {
        self.min = self.min.min(v);
        self.sum += v;
        self.n += 1;
    }
    fn merge(self, o: Self) -> Self {
        Self { min: self.min.min(o.min), sum: self.sum + o.sum, n: self.n + o.n }
    }
    fn finish(self) -> Option<MinMean> {
        (self.n > 0).then(|| MinMean { min: self.min, mean: self.sum / self.n as f64 })
    }
}

#[derive(Debug, Clone, Copy)]
struct TolAcc {
    max: f64,
    warnings: usize,
    errors: usize,
    n: usize,
}

impl Default for TolAcc {
    fn default() -> Self {
        Self { max: f64::NEG_INFINITY, warnings: 0, errors: 0, n: 0 }
    }
}

impl TolAcc {
    #[inline]
    fn add(&mut self, v: f64, warn: f64, error: bool) {
        self.max = self.max.max(v);
        self.warnings += usize::from(v > warn);
        self.errors += usize::from(error);
        self.n += 1;
    }
    fn merge(self, o: Self) -> Self {
        Self {
            max: self.max.max(o.max),
            warnings: self.warnings + o.warnings,
            errors: self.errors + o.errors,
            n: self.n + o.n,
        }
    }
    fn finish(self) -> Option<ToleranceCounts> {
        (self.n > 0).then_some(ToleranceCounts {
            max: self.max,
            warnings: self.warnings,
            errors: self.errors,
        })
    }
}

/// Everything a summary needs, accumulated element by element (and merged across threads).
#[derive(Debug, Clone, Copy, Default)]
struct Acc {
    counts: [usize; 4],
    irregular: usize,
    bins: [usize; 6],
    jr: MinMeanAcc,
    q: MinMeanAcc,
    sj: MinMeanAcc,
    ar: TolAcc,
    angle: TolAcc,
}

/// Table 1 bin of a JR or Q value; NaN falls in the lowest bin.
#[inline]
fn bin_of(v: f64) -> usize {
    HISTOGRAM_EDGES[1..6].iter().take_while(|&&e| v >= e).count()
}

impl Acc {
    #[inline]
    fn add(&mut self, e: &ElementQuality, t: &QualityTolerances) {
        let k = match e.kind {
            CellKind::Tetra => 0,
            CellKind::Pyramid => 1,
            CellKind::Wedge => 2,
            CellKind::Hexahedron => 3,
        };
        self.counts[k] += 1;
        self.irregular += usize::from(e.irregular);
        self.bins[bin_of(e.table1_value())] += 1;
        match e.tetra_q {
            Some(q) => self.q.add(q),
            None => self.jr.add(e.jacobian_ratio),
        }
        self.sj.add(e.scaled_jacobian);
        self.ar.add(e.aspect_ratio, t.aspect_ratio_warning, t.is_aspect_ratio_error(e.aspect_ratio));
        let angle = e.max_corner_angle_deg;
        self.angle.add(angle, t.corner_angle_warning_deg, t.is_corner_angle_error(angle));
    }

    fn merge(mut self, o: Self) -> Self {
        for i in 0..4 {
            self.counts[i] += o.counts[i];
        }
        for i in 0..6 {
            self.bins[i] += o.bins[i];
        }
        Self {
            counts: self.counts,
            irregular: self.irregular + o.irregular,
            bins: self.bins,
            jr: self.jr.merge(o.jr),
            q: self.q.merge(o.q),
            sj: self.sj.merge(o.sj),
            ar: self.ar.merge(o.ar),
            angle: self.angle.merge(o.angle),
        }
    }

    fn finish(self) -> QualitySummary {
        let total: usize = self.counts.iter().sum();
        let percent = self.bins.map(|b| if total > 0 { 100.0 * b as f64 / total as f64 } else { 0.0 });
        QualitySummary {
            elements: ElementCounts {
                total,
                tetra: self.counts[0],
                pyramid: self.counts[1],
                wedge: self.counts[2],
                hexahedron: self.counts[3],
            },
            irregular: self.irregular,
            histogram: Histogram { edges: HISTOGRAM_EDGES, percent },
            jacobian_ratio: self.jr.finish(),
            tetra_q: self.q.finish(),
            aspect_ratio: self.ar.finish(),
            max_corner_angle_deg: self.angle.finish(),
            scaled_jacobian: self.sj.finish(),
            jacobian_ratio_distribution: None,
            tetra_q_distribution: None,
        }
    }
}

/// An [`Acc`] plus the Table 1 values themselves, for the percentiles of [`Distribution`].
#[derive(Debug, Clone, Default)]
struct Pool {
    acc: Acc,
    jr: Vec<f64>,
    q: Vec<f64>,
}

impl Pool {
    #[inline]
    fn add(&mut self, e: &ElementQuality, t: &QualityTolerances) {
        self.acc.add(e, t);
        match e.tetra_q {
            Some(q) => self.q.push(q),
            None => self.jr.push(e.jacobian_ratio),
        }
    }

    fn merge(mut self, mut o: Self) -> Self {
        self.jr.append(&mut o.jr);
        self.q.append(&mut o.q);
        Self { acc: self.acc.merge(o.acc), jr: self.jr, q: self.q }
    }

    fn finish(mut self) -> QualitySummary {
        let mut s = self.acc.finish();
        s.jacobian_ratio_distribution = Distribution::of(&mut self.jr);
        s.tetra_q_distribution = Distribution::of(&mut self.q);
        s
    }
}

/// Summary of a mesh with the paper's tolerances (parallel; stores one f64 per element for the
/// percentiles).
pub fn summarize(mesh: &Mesh) -> Result<QualitySummary, QualityError> {
    summarize_with(mesh, &QualityTolerances::default())
}

/// Summary of a mesh with the given tolerances.
pub fn summarize_with(mesh: &Mesh, tol: &QualityTolerances) -> Result<QualitySummary, QualityError> {
    check_mesh(mesh)?;
    let pool = mesh
        .cells
        .par_iter()
        .with_min_len(4096)
        .fold(Pool::default, |mut pool, c| {
            pool.add(&cell_quality(mesh, c), tol);
            pool
        })
        .reduce(Pool::default, Pool::merge);
    Ok(pool.finish())
}

/// Summary of already computed per-element records (same figures as [`summarize_with`]).
pub fn summary_of(records: &[ElementQuality], tol: &QualityTolerances) -> QualitySummary {
    records
        .par_iter()
        .with_min_len(4096)
        .fold(Pool::default, |mut pool, e| {
            pool.add(e, tol);
            pool
        })
        .reduce(Pool::default, Pool::merge)
        .finish()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mesh::Cell;

    #[test]
    fn bins_follow_the_reference_rules() {
        assert_eq!(bin_of(-1.0), 0);
        assert_eq!(bin_of(f64::NAN), 0);
        assert_eq!(bin_of(0.0299), 0);
        assert_eq!(bin_of(0.03), 1);
        assert_eq!(bin_of(0.2), 2);
        assert_eq!(bin_of(0.7999), 4);
        assert_eq!(bin_of(0.8), 5);
        assert_eq!(bin_of(1.0), 5);
    }

    #[test]
    fn summary_of_a_tiny_mixed_mesh_and_its_json_keys() {
        // A unit cube hex, a regular-ish wedge on top of it, and an inverted tet.
        let points = vec![
            [0.0, 0.0, 0.0],
            [1.0, 0.0, 0.0],
            [1.0, 1.0, 0.0],
            [0.0, 1.0, 0.0],
            [0.0, 0.0, 1.0],
            [1.0, 0.0, 1.0],
            [1.0, 1.0, 1.0],
            [0.0, 1.0, 1.0],
            [0.0, 0.0, 2.0],
            [1.0, 0.0, 2.0],
            [0.0, 1.0, 2.0],
        ];
        let mesh = Mesh {
            points,
            cells: vec![
                Cell::new(CellKind::Hexahedron, &[0, 1, 2, 3, 4, 5, 6, 7]).unwrap(),
                Cell::new(CellKind::Wedge, &[4, 5, 7, 8, 9, 10]).unwrap(),
                Cell::new(CellKind::Tetra, &[0, 3, 1, 4]).unwrap(),
            ],
            ..Default::default()
        };
        let s = summarize(&mesh).unwrap();
        assert_eq!(s.elements, ElementCounts { total: 3, tetra: 1, pyramid: 0, wedge: 1, hexahedron: 1 });
        assert_eq!(s.irregular, 1);
        let third = 100.0 / 3.0;
        assert_eq!(s.histogram.percent, [third, 0.0, 0.0, 0.0, 0.0, 2.0 * third]);
        assert_eq!(s.jacobian_ratio, Some(MinMean { min: 1.0, mean: 1.0 }));
        let q = s.tetra_q.unwrap();
        assert!(q.min < -0.7 && q.min == q.mean);
        let ar = s.aspect_ratio.unwrap();
        assert_eq!((ar.max, ar.warnings, ar.errors), (2f64.sqrt(), 0, 0));
        assert_eq!(s.max_corner_angle_deg.unwrap().warnings, 0);
        let v = serde_json::to_value(&s).unwrap();
        let keys: Vec<&str> = v.as_object().unwrap().keys().map(|k| k.as_str()).collect();
        let mut want = vec![
            "elements",
            "irregular",
            "histogram",
            "jacobian_ratio",
            "tetra_q",
            "aspect_ratio",
            "max_corner_angle_deg",
            "scaled_jacobian",
            "jacobian_ratio_distribution",
            "tetra_q_distribution",
        ];
        want.sort();
        let mut keys = keys;
        keys.sort();
        assert_eq!(keys, want);
        assert_eq!(v["histogram"]["edges"].as_array().unwrap().len(), 7);
        assert_eq!(v["elements"]["hexahedron"], 1);
        // JR over the hex and the wedge (both 1); Q of the one inverted tet.
        let jr = s.jacobian_ratio_distribution.unwrap();
        assert_eq!(
            (jr.n, jr.min, jr.p1, jr.median, jr.max, jr.non_positive, jr.below_poor),
            (2, 1.0, 1.0, 1.0, 1.0, 0, 0)
        );
        let qd = s.tetra_q_distribution.unwrap();
        assert_eq!((qd.n, qd.min, qd.mean, qd.non_positive, qd.below_poor), (1, q.min, q.min, 1, 1));
        // Same figures from stored records.
        let recs = super::super::element_qualities(&mesh).unwrap();
        assert_eq!(summary_of(&recs, &QualityTolerances::default()), s);
    }

    #[test]
    fn distribution_percentiles_interpolate_like_numpy() {
        // 0, 0.01, ..., 1.00 (101 values, shuffled by a stride): the p-th percentile is p/100 exactly.
        let mut v: Vec<f64> = (0..101).map(|i| ((i * 37) % 101) as f64 / 100.0).collect();
        let d = Distribution::of(&mut v).unwrap();
        assert_eq!((d.n, d.min, d.max), (101, 0.0, 1.0));
        assert!((d.p1 - 0.01).abs() < 1e-15 && (d.p5 - 0.05).abs() < 1e-15 && (d.median - 0.5).abs() < 1e-15);
        assert!((d.mean - 0.5).abs() < 1e-15);
        // ≤ 0: only 0.0; < 0.03: 0, 0.01, 0.02.
        assert_eq!((d.non_positive, d.below_poor), (1, 3));
        // Between ranks: [1, 2, 3, 10], p50 at index 1.5 -> 2.5; p5 at 0.15 -> 1.15.
        let d = Distribution::of(&mut [10.0, 3.0, 1.0, 2.0]).unwrap();
        assert_eq!(d.median, 2.5);
        assert!((d.p5 - 1.15).abs() < 1e-12, "{}", d.p5);
        assert_eq!(Distribution::of(&mut []), None);
    }

    #[test]
    fn empty_and_tet_free_meshes_give_nulls() {
        let s = summarize(&Mesh::default()).unwrap();
        assert_eq!(s.elements.total, 0);
        assert_eq!(s.histogram.percent, [0.0; 6]);
        let v = serde_json::to_value(&s).unwrap();
        for k in [
            "jacobian_ratio",
            "tetra_q",
            "aspect_ratio",
            "max_corner_angle_deg",
            "scaled_jacobian",
            "jacobian_ratio_distribution",
            "tetra_q_distribution",
        ] {
            assert!(v[k].is_null(), "{k}");
        }
    }

    /// Table 2 errors are strict (`>`) against either tolerance, and an element has one when either
    /// of its two figures has: the boundaries the repair step works to.
    #[test]
    fn a_table2_error_is_strictly_above_either_tolerance() {
        let t = QualityTolerances::default();
        assert!(
            !t.is_aspect_ratio_error(1e6)
                && t.is_aspect_ratio_error(1.000001e6)
                && !t.is_aspect_ratio_error(20.0)
        );
        assert!(
            !t.is_corner_angle_error(179.9)
                && t.is_corner_angle_error(179.91)
                && !t.is_corner_angle_error(165.0)
        );
        assert!(!t.is_table2_error(&element(1.0, 90.0)));
        assert!(t.is_table2_error(&element(2e6, 90.0)), "aspect ratio alone");
        assert!(t.is_table2_error(&element(1.0, 180.7)), "corner angle alone");
        assert!(t.is_table2_error(&element(2e6, 180.7)));
        assert!(!t.is_table2_error(&element(1e6, 179.9)), "both at their tolerance");
    }

    /// A regular hexahedron's record with the given Table 2 figures.
    fn element(aspect_ratio: f64, max_corner_angle_deg: f64) -> ElementQuality {
        ElementQuality {
            kind: CellKind::Hexahedron,
            min_corner_jacobian: 1.0,
            jacobian_ratio: 1.0,
            tetra_q: None,
            scaled_jacobian: 1.0,
            aspect_ratio,
            max_corner_angle_deg,
            min_corner_angle_deg: 90.0,
            irregular: false,
        }
    }

    /// Warnings are strict too: an element at the warning tolerance (aspect ratio 20, corner 165°) is
    /// not a warning, one above is; an error also counts as a warning (as the reference counts).
    #[test]
    fn a_warning_is_strictly_above_its_tolerance() {
        let records = [element(20.0, 165.0), element(20.5, 166.0), element(2e6, 180.7)];
        let s = summary_of(&records, &QualityTolerances::default());
        let (ar, angle) = (s.aspect_ratio.unwrap(), s.max_corner_angle_deg.unwrap());
        assert_eq!((ar.max, ar.warnings, ar.errors), (2e6, 2, 1));
        assert_eq!((angle.max, angle.warnings, angle.errors), (180.7, 2, 1));
    }
}
