//! `atlasmorph quality MESH [--json]`: the paper's mesh quality tables (Tables 1–2) for one mesh.

use std::fmt::Write as _;
use std::path::PathBuf;

use clap::Args;

use super::{print_json, CliError};
use crate::io::mesh_formats::{read_mesh, ReadOptions};
use crate::mesh::quality::{
    summarize_with, Distribution, QualityReport, QualitySummary, QualityTolerances, QualityVsAtlas,
    SideBySide, ToleranceCounts,
};

/// Arguments of `atlasmorph quality`.
#[derive(Debug, Args)]
pub struct QualityArgs {
    /// The mesh file (format by extension, e.g. `.vtk`); nodes in mm.
    pub mesh: PathBuf,
    /// The atlas the mesh was morphed from (same cells): print its figures next to the mesh's.
    #[arg(long)]
    pub atlas: Option<PathBuf>,
    /// Print the summary as one JSON object instead of the tables.
    #[arg(long)]
    pub json: bool,
}

/// Run the command.
pub fn run(args: QualityArgs) -> Result<(), CliError> {
    let mesh = read_mesh(&args.mesh, &ReadOptions::default()).map_err(CliError::input)?;
    let tol = QualityTolerances::default();
    let summary =
        summarize_with(&mesh, &tol).map_err(|e| CliError::input(format!("{}: {e}", args.mesh.display())))?;
    let atlas = match &args.atlas {
        Some(path) => {
            let a = read_mesh(path, &ReadOptions::default()).map_err(CliError::input)?;
            if a.cells != mesh.cells {
                return Err(CliError::input(format!(
                    "{}: not the atlas of {} (its cells differ)",
                    path.display(),
                    args.mesh.display()
                )));
            }
            Some(summarize_with(&a, &tol).map_err(|e| CliError::input(format!("{}: {e}", path.display())))?)
        }
        None => None,
    };
    let report = QualityReport::new(summary, atlas);
    if args.json {
        print_json(&serde_json::to_value(&report).map_err(CliError::internal)?)
    } else {
        print!("{}", tables(&args.mesh.display().to_string(), &report.summary, &tol));
        if let Some(v) = &report.vs_atlas {
            print!("\n{}", vs_atlas_table(v, &tol));
        }
        Ok(())
    }
}

fn opt(v: Option<f64>, digits: usize) -> String {
    v.map_or_else(|| "-".to_string(), |x| format!("{x:.digits$}"))
}

fn tolerance_row(out: &mut String, name: &str, t: &Option<ToleranceCounts>, total: usize) {
    let (w, e, pct, max) = match t {
        Some(t) => (
            t.warnings.to_string(),
            t.errors.to_string(),
            format!("{:.2}", 100.0 * t.warnings as f64 / total.max(1) as f64),
            format!("{:.4}", t.max),
        ),
        None => ("-".into(), "-".into(), "-".into(), "-".into()),
    };
    let _ = writeln!(out, "  {name:<22} {w:>9} {e:>9} {pct:>14} {max:>12}");
}

/// The text report: Table 1 (irregular elements, quality distribution), Table 2 (aspect ratio and
/// maximum corner angle warnings/errors), then the min/mean figures.
pub fn tables(name: &str, s: &QualitySummary, tol: &QualityTolerances) -> String {
    let e = &s.elements;
    let mut out = String::new();
    let _ = writeln!(out, "Mesh quality of {name}");
    let _ = writeln!(
        out,
        "elements: {} (tetra {}, pyramid {}, wedge {}, hexahedron {})\n",
        e.total, e.tetra, e.pyramid, e.wedge, e.hexahedron
    );
    let _ = writeln!(
        out,
        "Table 1. Mesh quality distribution: JR (pyramids, wedges, hexahedra) and Q (tetrahedra)"
    );
    let _ = writeln!(
        out,
        "  {:>13}  {:>8} {:>9} {:>8} {:>8} {:>8} {:>8}   (% of elements)",
        "# irregular", "< 0.03", "0.03-0.2", "0.2-0.4", "0.4-0.6", "0.6-0.8", "0.8-1"
    );
    let p = &s.histogram.percent;
    let _ = writeln!(
        out,
        "  {:>13}  {:>8.2} {:>9.2} {:>8.2} {:>8.2} {:>8.2} {:>8.2}\n",
        s.irregular, p[0], p[1], p[2], p[3], p[4], p[5]
    );
    let _ = writeln!(
        out,
        "Table 2. Aspect ratio (warning > {}, error > {:e}) and maximum corner angle (warning > {}°, error > {}°)",
        tol.aspect_ratio_warning, tol.aspect_ratio_error, tol.corner_angle_warning_deg, tol.corner_angle_error_deg
    );
    let _ =
        writeln!(out, "  {:<22} {:>9} {:>9} {:>14} {:>12}", "", "warnings", "errors", "warn+err (%)", "max");
    tolerance_row(&mut out, "aspect ratio", &s.aspect_ratio, e.total);
    tolerance_row(&mut out, "max corner angle (deg)", &s.max_corner_angle_deg, e.total);
    let _ = writeln!(out, "  (warnings count every element above the warning tolerance, errors included)\n");
    let mm = |m: &Option<crate::mesh::quality::MinMean>| {
        format!("min {:>8}  mean {:>8}", opt(m.map(|m| m.min), 4), opt(m.map(|m| m.mean), 4))
    };
    let _ = writeln!(out, "  Jacobian ratio (pyramid, wedge, hexahedron)  {}", mm(&s.jacobian_ratio));
    let _ = writeln!(out, "  Q (tetra)                                    {}", mm(&s.tetra_q));
    let _ = writeln!(out, "  scaled Jacobian (Verdict, all elements)      {}", mm(&s.scaled_jacobian));
    let _ = writeln!(out, "\n  distribution          {}", DISTRIBUTION_HEADER);
    let _ = writeln!(out, "  JR (pyr, wedge, hex)  {}", distribution_row(&s.jacobian_ratio_distribution));
    let _ = writeln!(out, "  Q (tetra)             {}", distribution_row(&s.tetra_q_distribution));
    out
}

const DISTRIBUTION_HEADER: &str = "       n      min       p1       p5   median     mean   < 0.03     ≤ 0";

fn distribution_row(d: &Option<Distribution>) -> String {
    match d {
        Some(d) => format!(
            "{:>8} {:>8.4} {:>8.4} {:>8.4} {:>8.4} {:>8.4} {:>8} {:>7}",
            d.n, d.min, d.p1, d.p5, d.median, d.mean, d.below_poor, d.non_positive
        ),
        None => format!("{:>8}", "-"),
    }
}

/// The morphed mesh next to its atlas: irregular elements, the JR and Q distributions, the Table 1
/// bins and the Table 2 error counts, atlas row above morphed row.
pub fn vs_atlas_table(v: &QualityVsAtlas, tol: &QualityTolerances) -> String {
    let mut out = String::new();
    let _ =
        writeln!(out, "Quality next to the atlas (paper: \"the quality of the mesh is almost maintained\")");
    let _ = writeln!(out, "  {:<30}{}", "JR (pyramid, wedge, hexahedron)", DISTRIBUTION_HEADER);
    for (name, d) in [("atlas", v.jacobian_ratio.atlas), ("morphed", v.jacobian_ratio.morphed)] {
        let _ = writeln!(out, "    {name:<28}{}", distribution_row(&d));
    }
    let _ = writeln!(out, "  {:<30}{}", "Q (tetra)", DISTRIBUTION_HEADER);
    for (name, d) in [("atlas", v.tetra_q.atlas), ("morphed", v.tetra_q.morphed)] {
        let _ = writeln!(out, "    {name:<28}{}", distribution_row(&d));
    }
    let _ = writeln!(
        out,
        "  Table 1 bins (% of elements)    < 0.03 0.03-0.2  0.2-0.4  0.4-0.6  0.6-0.8    0.8-1"
    );
    for (name, p) in [("atlas", v.histogram_percent.atlas), ("morphed", v.histogram_percent.morphed)] {
        let row: String = p.iter().map(|x| format!("{x:>9.2}")).collect();
        let _ = writeln!(out, "    {name:<27}{row}");
    }
    let pair = |s: SideBySide<usize>| format!("{:>9} {:>9}", s.atlas, s.morphed);
    let _ = writeln!(out, "  {:<30} {:>9} {:>9}", "", "atlas", "morphed");
    let _ = writeln!(out, "  {:<30} {}", "irregular elements", pair(v.irregular));
    let ar = format!("aspect-ratio errors (> {:e})", tol.aspect_ratio_error);
    let angle = format!("corner-angle errors (> {}°)", tol.corner_angle_error_deg);
    let _ = writeln!(out, "  {ar:<30} {}", pair(v.aspect_ratio_errors));
    let _ = writeln!(out, "  {angle:<30} {}", pair(v.corner_angle_errors));
    let deg = |d: Option<f64>| opt(d, 3);
    let m = v.max_corner_angle_deg;
    let _ = writeln!(out, "  {:<30} {:>9} {:>9}", "largest corner angle (deg)", deg(m.atlas), deg(m.morphed));
    let verdict = if v.fe_ready { "yes" } else { "NO" };
    let _ = writeln!(out, "  as FE-ready as the atlas (0 irregular, no more Table 2 errors): {verdict}");
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mesh::quality::summarize;
    use crate::mesh::{Cell, CellKind, Mesh};

    #[test]
    fn text_tables_show_the_figures() {
        let m = Mesh {
            points: vec![[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
            cells: vec![Cell::new(CellKind::Tetra, &[0, 1, 2, 3]).unwrap()],
            ..Default::default()
        };
        let s = summarize(&m).unwrap();
        let t = tables("one.vtk", &s, &QualityTolerances::default());
        assert!(t.contains("elements: 1 (tetra 1, pyramid 0, wedge 0, hexahedron 0)"), "{t}");
        // Q of the corner tet is 0.732: the 0.6-0.8 bin holds 100 %.
        assert!(t.contains("0.00     0.00   100.00     0.00"), "{t}");
        assert!(t.contains("Q (tetra)                                    min   0.7321"), "{t}");
        assert!(t.contains("Jacobian ratio (pyramid, wedge, hexahedron)  min        -"), "{t}");
    }
}
