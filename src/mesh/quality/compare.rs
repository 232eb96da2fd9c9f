//! The paper's claim that morphing preserves the element quality ("the quality of the mesh is almost
//! maintained", its Tables 1–2), as figures: a morphed mesh's Table 1 distributions and Table 2
//! error counts next to its atlas's.

use serde::{Deserialize, Serialize};

use super::summary::{Distribution, QualitySummary, ToleranceCounts};

/// One figure of the atlas and the same figure of the morphed mesh.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SideBySide<T> {
    /// The atlas' value.
    pub atlas: T,
    /// The morphed mesh's value.
    pub morphed: T,
}

impl<T> SideBySide<T> {
    fn of<S>(atlas: &S, morphed: &S, f: impl Fn(&S) -> T) -> Self {
        Self { atlas: f(atlas), morphed: f(morphed) }
    }
}

/// A morphed mesh's quality next to its atlas's (both from [`super::summarize`] with the same
/// tolerances). JSON keys are part of the interface.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct QualityVsAtlas {
    /// Irregular elements (any corner detJ ≤ 0; tetrahedra Q ≤ 0).
    pub irregular: SideBySide<usize>,
    /// Table 1: share of the elements per JR/Q bin (%), bins of [`super::HISTOGRAM_EDGES`].
    pub histogram_percent: SideBySide<[f64; 6]>,
    /// Jacobian ratio distribution over the hexahedra, wedges and pyramids.
    pub jacobian_ratio: SideBySide<Option<Distribution>>,
    /// Q distribution over the tetrahedra.
    pub tetra_q: SideBySide<Option<Distribution>>,
    /// Table 2: aspect-ratio errors.
    pub aspect_ratio_errors: SideBySide<usize>,
    /// Table 2: maximum-corner-angle errors.
    pub corner_angle_errors: SideBySide<usize>,
    /// Largest maximum corner angle over the elements (degrees).
    pub max_corner_angle_deg: SideBySide<Option<f64>>,
    /// The morphed mesh is as FE-ready as its atlas: no irregular element, and no more aspect-ratio
    /// errors and no more corner-angle errors than the atlas.
    pub fe_ready: bool,
}

impl QualityVsAtlas {
    /// The comparison of a morphed mesh's summary with its atlas's.
    pub fn of(atlas: &QualitySummary, morphed: &QualitySummary) -> Self {
        let errors = |t: &Option<ToleranceCounts>| t.map_or(0, |t| t.errors);
        let aspect_ratio_errors = SideBySide::of(atlas, morphed, |s| errors(&s.aspect_ratio));
        let corner_angle_errors = SideBySide::of(atlas, morphed, |s| errors(&s.max_corner_angle_deg));
        let fe_ready = morphed.irregular == 0
            && aspect_ratio_errors.morphed <= aspect_ratio_errors.atlas
            && corner_angle_errors.morphed <= corner_angle_errors.atlas;
        Self {
            irregular: SideBySide::of(atlas, morphed, |s| s.irregular),
            histogram_percent: SideBySide::of(atlas, morphed, |s| s.histogram.percent),
            jacobian_ratio: SideBySide::of(atlas, morphed, |s| s.jacobian_ratio_distribution),
            tetra_q: SideBySide::of(atlas, morphed, |s| s.tetra_q_distribution),
            aspect_ratio_errors,
            corner_angle_errors,
            max_corner_angle_deg: SideBySide::of(atlas, morphed, |s| s.max_corner_angle_deg.map(|t| t.max)),
            fe_ready,
        }
    }
}

/// A mesh's quality report: its [`QualitySummary`] (whose keys stay at the top level, as
/// `atlasmorph quality --json` prints them) and, for a morphed mesh, its atlas' summary and the
/// comparison. This is `quality.json` of a job.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct QualityReport {
    /// The mesh's own figures.
    #[serde(flatten)]
    pub summary: QualitySummary,
    /// The atlas' figures, when the mesh is a morphed atlas.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub atlas: Option<QualitySummary>,
    /// The mesh next to its atlas, when the atlas is known.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub vs_atlas: Option<QualityVsAtlas>,
}

impl QualityReport {
    /// The report of a mesh, compared with its atlas when given.
    pub fn new(summary: QualitySummary, atlas: Option<QualitySummary>) -> Self {
        let vs_atlas = atlas.as_ref().map(|a| QualityVsAtlas::of(a, &summary));
        Self { summary, atlas, vs_atlas }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mesh::quality::summarize;
    use crate::mesh::Mesh;

    #[test]
    fn a_flattened_summary_keeps_its_keys_and_compares() {
        let atlas = Mesh::hex_box([2, 1, 1], [1.0, 1.0, 1.0]);
        let mut morphed = atlas.clone();
        // Pull the shared top-front node inwards: the two hexahedra lose JR, nothing inverts.
        morphed.points[7][2] = 0.8;
        let (a, m) = (summarize(&atlas).unwrap(), summarize(&morphed).unwrap());
        let r = QualityReport::new(m.clone(), Some(a.clone()));
        let v = r.vs_atlas.as_ref().unwrap();
        assert_eq!(v.irregular, SideBySide { atlas: 0, morphed: 0 });
        let jr = v.jacobian_ratio;
        assert_eq!(jr.atlas.unwrap().min, 1.0);
        assert!(jr.morphed.unwrap().min < 1.0 && jr.morphed.unwrap().n == 2);
        assert_eq!(v.corner_angle_errors, SideBySide { atlas: 0, morphed: 0 });
        assert!(v.fe_ready);
        let json = serde_json::to_value(&r).unwrap();
        let plain = serde_json::to_value(&m).unwrap();
        for (k, val) in plain.as_object().unwrap() {
            assert_eq!(&json[k], val, "{k} at the top level");
        }
        assert!(json["atlas"].is_object() && json["vs_atlas"]["fe_ready"] == true);
        let back: QualityReport = serde_json::from_value(json).unwrap();
        assert_eq!((back.summary.elements, back.vs_atlas.unwrap().fe_ready), (m.elements, true));
        // Without an atlas: exactly the summary's JSON.
        assert_eq!(serde_json::to_value(QualityReport::new(m, None)).unwrap(), plain);
    }

    /// FE-ready needs all three: no irregular element, and neither Table 2 error count above the
    /// atlas's (as many is ready); an absent count is no error.
    #[test]
    fn fe_ready_fails_on_any_one_of_its_conditions() {
        let base = summarize(&Mesh::hex_box([2, 1, 1], [1.0, 1.0, 1.0])).unwrap();
        let counts = |errors| Some(ToleranceCounts { max: 1.0, warnings: errors, errors });
        let with = |irregular, aspect_ratio, corner_angle| QualitySummary {
            irregular,
            aspect_ratio: counts(aspect_ratio),
            max_corner_angle_deg: counts(corner_angle),
            ..base.clone()
        };
        let atlas = with(0, 2, 3);
        let ready = |m: &QualitySummary| QualityVsAtlas::of(&atlas, m).fe_ready;
        assert!(ready(&with(0, 2, 3)), "as many errors as the atlas");
        assert!(ready(&with(0, 1, 0)));
        assert!(!ready(&with(1, 0, 0)), "an irregular element");
        assert!(!ready(&with(0, 3, 0)), "one more aspect-ratio error");
        assert!(!ready(&with(0, 0, 4)), "one more corner-angle error");
        let none = QualitySummary { aspect_ratio: None, max_corner_angle_deg: None, ..base.clone() };
        let v = QualityVsAtlas::of(&atlas, &none);
        assert_eq!(v.aspect_ratio_errors, SideBySide { atlas: 2, morphed: 0 });
        assert_eq!(v.corner_angle_errors, SideBySide { atlas: 3, morphed: 0 });
        assert!(v.fe_ready);
    }
}
