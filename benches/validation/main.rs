//! Writes the validation set (see `generator.rs` and `README.md` beside this file).
//!
//! ```sh
//! cargo run --release --example validation -- generate --out target/validation [--cases a,b] [--small N]
//! cargo run --release --example validation -- list
//! ```
//!
//! Layout: `OUT/atlas/{atlas_image,atlas_mask}.nii.gz, atlas_mesh.vtk, atlas_nodes.csv` and
//! `OUT/cases/NAME/{subject,subject_mask}.nii.gz, truth_nodes.csv, case.json`.

#[path = "generator.rs"]
mod generator;

use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

use atlasmorph::demo::{atlas_with_margin, TONGUE_MUSCLES_JSON};
use atlasmorph::io::nifti::{write_volume, NiftiDtype};

fn main() {
    if let Err(e) = run() {
        eprintln!("validation: {e}");
        std::process::exit(2);
    }
}

type Error = Box<dyn std::error::Error>;

fn run() -> Result<(), Error> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let usage = "usage: validation generate --out DIR [--cases a,b] [--small N] | validation list | \
                 validation diagnose --set DIR --case NAME [--params P.json]";
    match args.first().map(String::as_str) {
        Some("list") => {
            for c in generator::cases() {
                println!("{}", c.name);
            }
            Ok(())
        }
        Some("generate") => {
            let mut out = None;
            let mut only: Option<Vec<String>> = None;
            let mut small = 1usize;
            let mut it = args[1..].iter();
            while let Some(a) = it.next() {
                let mut value = || it.next().cloned().ok_or_else(|| format!("{a} needs a value; {usage}"));
                match a.as_str() {
                    "--out" => out = Some(PathBuf::from(value()?)),
                    "--cases" => only = Some(value()?.split(',').map(str::to_string).collect()),
                    "--small" => {
                        small =
                            value()?.parse().map_err(|_| format!("--small takes a whole number; {usage}"))?
                    }
                    other => return Err(format!("unknown argument {other}; {usage}").into()),
                }
            }
            let out = out.ok_or(usage)?;
            generate(&out, only.as_deref(), small)
        }
        Some("diagnose") => {
            let (mut set, mut case, mut params) = (None, None, None);
            let mut it = args[1..].iter();
            while let Some(a) = it.next() {
                let mut value = || it.next().cloned().ok_or_else(|| format!("{a} needs a value; {usage}"));
                match a.as_str() {
                    "--set" => set = Some(PathBuf::from(value()?)),
                    "--case" => case = Some(value()?),
                    "--params" => params = Some(PathBuf::from(value()?)),
                    other => return Err(format!("unknown argument {other}; {usage}").into()),
                }
            }
            diagnose(&set.ok_or(usage)?, &case.ok_or(usage)?, params.as_deref())
        }
        _ => Err(usage.into()),
    }
}

/// Register one generated case and print the node error of the transform after the affine stage and
/// after every cycle (the transform truncated there), against the case's truth.
fn diagnose(set: &Path, case: &str, params: Option<&Path>) -> Result<(), Error> {
    use atlasmorph::io::mesh_formats::{read_mesh, ReadOptions};
    use atlasmorph::io::nifti::read_nifti;
    use atlasmorph::registration::params::{apply_override, RegistrationParams};
    use atlasmorph::registration::transform::Transform;
    let atlas = read_nifti(&set.join("atlas/atlas_image.nii.gz"))?.into_volume();
    let mesh = read_mesh(&set.join("atlas/atlas_mesh.vtk"), &ReadOptions::default())?;
    let dir = set.join("cases").join(case);
    let subject = read_nifti(&dir.join("subject.nii.gz"))?.into_volume();
    let truth: Vec<[f64; 3]> = std::fs::read_to_string(dir.join("truth_nodes.csv"))?
        .lines()
        .skip(1)
        .map(|l| {
            let v: Vec<f64> = l.split(',').map(|x| x.parse().unwrap_or(f64::NAN)).collect();
            [v[0], v[1], v[2]]
        })
        .collect();
    let mut p = RegistrationParams::tongue();
    if let Some(path) = params {
        p = apply_override(&p, &serde_json::from_str(&std::fs::read_to_string(path)?)?)?;
    }
    let cancel = std::sync::atomic::AtomicBool::new(false);
    let t = Instant::now();
    let region = mesh.bounds().map(|(lo, hi)| atlasmorph::registration::pipeline::AtlasRegion { lo, hi });
    let reg =
        atlasmorph::registration::pipeline::register_region(&subject, &atlas, region, &p, &|_| {}, &cancel)?;
    let secs = t.elapsed().as_secs_f64();
    let errors = |t: &Transform| {
        let d: Vec<f64> = mesh
            .points
            .iter()
            .zip(&truth)
            .map(|(y, x)| {
                let q = t.inverse(*y).map_or(*y, |r| r.point);
                ((q[0] - x[0]).powi(2) + (q[1] - x[1]).powi(2) + (q[2] - x[2]).powi(2)).sqrt()
            })
            .collect();
        let rms = (d.iter().map(|v| v * v).sum::<f64>() / d.len() as f64).sqrt();
        (rms, d.iter().copied().fold(0.0, f64::max))
    };
    let mut prefix = Transform { affine: reg.transform.affine, elementary: vec![] };
    let (r, m) = errors(&prefix);
    println!("{case}: registered in {secs:.2} s");
    println!("  affine                         node RMS {r:.3} max {m:.3} mm");
    // A refinement replaces its level's last labelled transform: that cycle's report has no
    // transform of its own left (the refinement's report, next, has it).
    let refined = |n: usize| {
        reg.cycles.get(n + 1).is_some_and(|r| {
            let c = &reg.cycles[n];
            (r.ffd_stage, r.level, r.cycle) == (c.ffd_stage, c.level, c.cycle + 1)
                && r.solver.starts_with("continuous refinement")
        })
    };
    let reports = reg.cycles.iter().enumerate().filter(|(n, _)| !refined(*n)).map(|(_, c)| c);
    for (c, e) in reports.zip(&reg.transform.elementary) {
        prefix.elementary.push(e.clone());
        let (r, m) = errors(&prefix);
        println!(
            "  level {} (δ {:>4.1}) cycle {} {:<12} node RMS {r:.3} max {m:.3} mm  (max control {:.2} mm, outliers {:.2} %, E0 {:.4} E {:.4})",
            c.level,
            c.spacing_mm,
            c.cycle,
            c.solver.split(' ').next().unwrap_or(""),
            e.max_coefficient(),
            100.0 * c.outlier_fraction,
            c.energy_zero,
            c.energy
        );
    }
    Ok(())
}

fn generate(out: &Path, only: Option<&[String]>, small: usize) -> Result<(), Error> {
    let specs: Vec<_> = generator::cases()
        .into_iter()
        .filter(|c| only.is_none_or(|o| o.iter().any(|n| n == c.name)))
        .map(|c| c.small(small))
        .collect();
    if let Some(o) = only {
        let known: Vec<_> = generator::cases().iter().map(|c| c.name).collect();
        if let Some(bad) = o.iter().find(|n| !known.contains(&n.as_str())) {
            return Err(format!("no case named {bad} (see `validation list`)").into());
        }
    }
    let t = Instant::now();
    let (atlas, anatomy) = atlas_with_margin(generator::ATLAS_MARGIN_MM)?;
    let mut mesh = atlas.mesh.clone();
    let adir = out.join("atlas");
    std::fs::create_dir_all(&adir)?;
    let muscles = adir.join("tongue_muscles.json");
    std::fs::write(&muscles, TONGUE_MUSCLES_JSON)?;
    atlasmorph::io::mesh_formats::muscles::attach_muscles(&mut mesh, &muscles)?;
    write_volume(&adir.join("atlas_image.nii.gz"), &atlas.image, NiftiDtype::Float32)?;
    write_volume(&adir.join("atlas_mask.nii.gz"), &atlas.mask, NiftiDtype::UInt8)?;
    atlasmorph::io::mesh_formats::write_mesh(&adir.join("atlas_mesh.vtk"), &mesh)?;
    write_points(&adir.join("atlas_nodes.csv"), &mesh.points)?;
    eprintln!("atlas written to {} ({:.1} s)", adir.display(), t.elapsed().as_secs_f64());
    for spec in &specs {
        let t = Instant::now();
        let case = generator::generate(spec, &atlas, &anatomy);
        let dir = out.join("cases").join(spec.name);
        std::fs::create_dir_all(&dir)?;
        write_volume(&dir.join("subject.nii.gz"), &case.subject, NiftiDtype::Float32)?;
        write_volume(&dir.join("subject_mask.nii.gz"), &case.mask, NiftiDtype::UInt8)?;
        write_points(&dir.join("truth_nodes.csv"), &case.truth_nodes)?;
        let g = &case.subject.geometry;
        let json = serde_json::json!({
            "name": spec.name,
            "seed": spec.seed,
            "shape": g.shape,
            "spacing_mm": g.spacing,
            "direction": g.direction,
            "orientation": spec.orientation.name(),
            "lesion": spec.lesion,
            "fine_detail": spec.fine_detail,
            "small_factor": small,
            "stats": case.stats,
        });
        std::fs::write(dir.join("case.json"), serde_json::to_string_pretty(&json)?)?;
        let s = &case.stats;
        eprintln!(
            "{:<32} {:?} {:?} mm: mean node displacement {:.2} mm (non-rigid {:.2}, max {:.2}), min det {:.2} ({:.1} s)",
            spec.name,
            g.shape,
            g.spacing,
            s.mean_node_displacement_mm,
            s.mean_nonrigid_displacement_mm,
            s.max_nonrigid_displacement_mm,
            s.min_det_nonrigid,
            t.elapsed().as_secs_f64()
        );
    }
    Ok(())
}

fn write_points(path: &Path, points: &[[f64; 3]]) -> Result<(), Error> {
    let mut f = std::io::BufWriter::new(std::fs::File::create(path)?);
    writeln!(f, "x,y,z")?;
    for p in points {
        writeln!(f, "{:.6},{:.6},{:.6}", p[0], p[1], p[2])?;
    }
    f.flush()?;
    Ok(())
}
