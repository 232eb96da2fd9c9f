//! A batch's report: one row per item with the figures a research group compares across subjects
//! (mesh quality before and after repair, mask overlap, run time), and a summary (means over the
//! succeeded items, the worst item of each figure).

use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

use super::batches::BatchView;
use crate::service::store::{JobRecord, JobState};

/// `csv` or `json`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ReportFormat {
    /// Comma-separated, one header line, one line per item.
    Csv,
    /// The rows and a summary.
    Json,
}

/// The figures of a job's stored summary that the report shows (the rest is ignored).
#[derive(Debug, Default, Deserialize)]
struct Figures {
    irregular_before_repair: Option<u64>,
    quality: Option<QualityFigures>,
    overlap: Option<OverlapFigures>,
}

#[derive(Debug, Default, Deserialize)]
struct QualityFigures {
    irregular: Option<u64>,
    jacobian_ratio: Option<MinMean>,
    scaled_jacobian: Option<MinMean>,
}

#[derive(Debug, Default, Deserialize)]
struct MinMean {
    min: f64,
    mean: f64,
}

#[derive(Debug, Default, Deserialize)]
struct OverlapFigures {
    dice: Option<f64>,
    hausdorff_mm: Option<f64>,
}

/// One item of a batch.
#[derive(Debug, Clone, Serialize, ToSchema, PartialEq)]
pub struct ReportRow {
    /// Place in the batch (0-based).
    pub item: u64,
    /// The item's job.
    pub job_id: String,
    /// The item's label.
    pub label: Option<String>,
    /// The subject volume.
    pub subject_volume_id: String,
    /// The job's state.
    pub state: JobState,
    /// Why it failed (a stable code), or its last transient failure.
    pub error_code: Option<String>,
    /// Nodes of the morphed mesh (the atlas's).
    pub nodes: Option<u64>,
    /// Elements with a corner det J ≤ 0 before repair.
    pub irregular_before_repair: Option<u64>,
    /// The same after repair.
    pub irregular_after_repair: Option<u64>,
    /// Smallest Jacobian ratio (hexahedra, wedges, pyramids).
    pub jacobian_ratio_min: Option<f64>,
    /// Mean Jacobian ratio.
    pub jacobian_ratio_mean: Option<f64>,
    /// Smallest scaled Jacobian over all elements.
    pub scaled_jacobian_min: Option<f64>,
    /// Dice of the warped atlas mask and the subject mask (items with a mask).
    pub dice: Option<f64>,
    /// Hausdorff distance of the two masks' surfaces (mm).
    pub hausdorff_mm: Option<f64>,
    /// Seconds of the last attempt.
    pub run_seconds: Option<f64>,
}

impl ReportRow {
    fn of(j: &JobRecord, nodes: Option<u64>) -> Self {
        let figures: Figures =
            j.summary.as_ref().and_then(|s| Figures::deserialize(s).ok()).unwrap_or_default();
        let quality = figures.quality.unwrap_or_default();
        let overlap = figures.overlap.unwrap_or_default();
        let run_seconds = match (j.started_ms, j.finished_ms) {
            (Some(s), Some(f)) => Some((f - s).max(0) as f64 / 1000.0),
            _ => None,
        };
        ReportRow {
            item: j.lineage.batch.as_ref().map_or(0, |(_, i)| *i),
            job_id: j.id.clone(),
            label: j.spec.label.clone(),
            subject_volume_id: j.spec.subject_volume_id.clone(),
            state: j.state,
            error_code: j.error.as_ref().map(|e| e.code.clone()),
            nodes: nodes.filter(|_| j.state == JobState::Succeeded),
            irregular_before_repair: figures.irregular_before_repair,
            irregular_after_repair: quality.irregular,
            jacobian_ratio_min: quality.jacobian_ratio.as_ref().map(|m| m.min),
            jacobian_ratio_mean: quality.jacobian_ratio.as_ref().map(|m| m.mean),
            scaled_jacobian_min: quality.scaled_jacobian.as_ref().map(|m| m.min),
            dice: overlap.dice,
            hausdorff_mm: overlap.hausdorff_mm,
            run_seconds,
        }
    }
}

/// One figure over the succeeded items: its mean and its worst item.
#[derive(Debug, Clone, Serialize, ToSchema, PartialEq)]
pub struct FigureSummary {
    /// Items that have the figure.
    pub n: usize,
    /// Mean over them.
    pub mean: f64,
    /// The worst value (the largest for counts, distances and times, the smallest for quality
    /// and overlap).
    pub worst: f64,
    /// The job of the worst value.
    pub worst_job_id: String,
}

/// The summary of a report.
#[derive(Debug, Clone, Serialize, ToSchema, PartialEq)]
pub struct ReportSummary {
    /// Irregular elements after repair.
    pub irregular_after_repair: Option<FigureSummary>,
    /// Smallest Jacobian ratio.
    pub jacobian_ratio_min: Option<FigureSummary>,
    /// Smallest scaled Jacobian.
    pub scaled_jacobian_min: Option<FigureSummary>,
    /// Dice.
    pub dice: Option<FigureSummary>,
    /// Hausdorff distance (mm).
    pub hausdorff_mm: Option<FigureSummary>,
    /// Run seconds.
    pub run_seconds: Option<FigureSummary>,
}

/// A batch's report.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct BatchReport {
    /// The batch.
    pub batch: BatchView,
    /// One row per item, in item order.
    pub rows: Vec<ReportRow>,
    /// Means and worst cases over the succeeded items.
    pub summary: ReportSummary,
}

/// Which end of a figure is worse.
#[derive(Clone, Copy)]
enum Worse {
    Higher,
    Lower,
}

fn summarise(
    rows: &[ReportRow],
    figure: impl Fn(&ReportRow) -> Option<f64>,
    worse: Worse,
) -> Option<FigureSummary> {
    let values: Vec<(f64, &str)> = rows
        .iter()
        .filter(|r| r.state == JobState::Succeeded)
        .filter_map(|r| Some((figure(r)?, r.job_id.as_str())))
        .filter(|(v, _)| v.is_finite())
        .collect();
    let n = values.len();
    let mean = values.iter().map(|(v, _)| v).sum::<f64>() / n.max(1) as f64;
    let pick = |a: &&(f64, &str), b: &&(f64, &str)| match worse {
        Worse::Higher => a.0.total_cmp(&b.0),
        Worse::Lower => b.0.total_cmp(&a.0),
    };
    let (worst, id) = values.iter().max_by(pick)?;
    Some(FigureSummary { n, mean, worst: *worst, worst_job_id: id.to_string() })
}

impl BatchReport {
    /// The report of a batch's jobs (in item order); `nodes`: the atlas mesh's node count.
    pub fn of(batch: BatchView, jobs: &[JobRecord], nodes: Option<u64>) -> Self {
        let rows: Vec<ReportRow> = jobs.iter().map(|j| ReportRow::of(j, nodes)).collect();
        let summary = ReportSummary {
            irregular_after_repair: summarise(
                &rows,
                |r| r.irregular_after_repair.map(|n| n as f64),
                Worse::Higher,
            ),
            jacobian_ratio_min: summarise(&rows, |r| r.jacobian_ratio_min, Worse::Lower),
            scaled_jacobian_min: summarise(&rows, |r| r.scaled_jacobian_min, Worse::Lower),
            dice: summarise(&rows, |r| r.dice, Worse::Lower),
            hausdorff_mm: summarise(&rows, |r| r.hausdorff_mm, Worse::Higher),
            run_seconds: summarise(&rows, |r| r.run_seconds, Worse::Higher),
        };
        BatchReport { batch, rows, summary }
    }

    /// The rows as CSV (RFC 4180: a header line, CRLF line ends, fields with commas, quotes or
    /// line breaks quoted).
    pub fn to_csv(&self) -> String {
        let mut out = String::from(
            "item,job_id,label,subject_volume_id,state,error_code,nodes,irregular_before_repair,\
             irregular_after_repair,jacobian_ratio_min,jacobian_ratio_mean,scaled_jacobian_min,dice,\
             hausdorff_mm,run_seconds\r\n",
        );
        let num = |v: Option<f64>| v.map(|x| format!("{x}")).unwrap_or_default();
        let int = |v: Option<u64>| v.map(|x| x.to_string()).unwrap_or_default();
        for r in &self.rows {
            let fields = [
                r.item.to_string(),
                csv_field(&r.job_id),
                csv_field(r.label.as_deref().unwrap_or("")),
                csv_field(&r.subject_volume_id),
                r.state.as_str().to_string(),
                csv_field(r.error_code.as_deref().unwrap_or("")),
                int(r.nodes),
                int(r.irregular_before_repair),
                int(r.irregular_after_repair),
                num(r.jacobian_ratio_min),
                num(r.jacobian_ratio_mean),
                num(r.scaled_jacobian_min),
                num(r.dice),
                num(r.hausdorff_mm),
                num(r.run_seconds),
            ];
            out.push_str(&fields.join(","));
            out.push_str("\r\n");
        }
        out
    }
}

/// One CSV field: quoted (quotes doubled) when it holds a comma, a quote or a line break. A field
/// that a spreadsheet would run as a formula (`=`, `+`, `-`, `@` first) gets a leading `'`.
fn csv_field(s: &str) -> String {
    let s = if s.starts_with(['=', '+', '-', '@']) { format!("'{s}") } else { s.to_string() };
    if s.contains([',', '"', '\r', '\n']) {
        format!("\"{}\"", s.replace('"', "\"\""))
    } else {
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn csv_fields_are_quoted_and_formulas_defused() {
        assert_eq!(csv_field("plain"), "plain");
        assert_eq!(csv_field("a,b"), "\"a,b\"");
        assert_eq!(csv_field("say \"hi\""), "\"say \"\"hi\"\"\"");
        assert_eq!(csv_field("=HYPERLINK(\"x\")"), "\"'=HYPERLINK(\"\"x\"\")\"");
        assert_eq!(csv_field("line\nbreak"), "\"line\nbreak\"");
    }

    #[test]
    fn figures_are_read_from_a_stored_summary() {
        let summary = serde_json::json!({
            "irregular_before_repair": 3,
            "quality": {"irregular": 0, "jacobian_ratio": {"min": 0.25, "mean": 0.9},
                        "scaled_jacobian": {"min": 0.125, "mean": 0.8}, "tetra_q": null},
            "overlap": {"dice": 0.97, "overlap": 0.9, "hausdorff_mm": 2.5, "mean_surface_mm": 0.4,
                        "volume_a_mm3": 1.0, "volume_b_mm3": 1.0},
            "timings": [["affine", 1.0]]
        });
        let f = Figures::deserialize(&summary).unwrap();
        let q = f.quality.unwrap();
        assert_eq!((f.irregular_before_repair, q.irregular), (Some(3), Some(0)));
        assert_eq!((q.jacobian_ratio.as_ref().unwrap().min, q.scaled_jacobian.unwrap().min), (0.25, 0.125));
        assert_eq!(f.overlap.unwrap().hausdorff_mm, Some(2.5));
    }
}
