//! `atlasmorph demo [--out DIR]`: the main job on the embedded default, with a known answer.

use std::path::PathBuf;
use std::sync::atomic::AtomicBool;
use std::time::Instant;

use clap::Args;

use super::CliError;
use crate::demo::{demo_atlas, demo_subject, demo_truth, TONGUE_MUSCLES_JSON};
use crate::io::nifti::{write_volume, NiftiDtype};
use crate::mesh::quality::QualitySummary;
use crate::preview::{preview_png, Plane};
use crate::registration::params::Preset;
use crate::workflow::{run_job, JobInputs, JobOptions};

/// Arguments of `atlasmorph demo`.
#[derive(Debug, Args)]
pub struct DemoArgs {
    /// Output folder (created).
    #[arg(long, default_value = "demo-out")]
    pub out: PathBuf,
    /// Rayon threads (default: all cores).
    #[arg(long)]
    pub threads: Option<usize>,
    /// JSON file overriding parameters of the tongue preset (partial).
    #[arg(long)]
    pub params: Option<PathBuf>,
    /// Write only the inputs (atlas image and mask, subject and subject mask, muscles) and stop.
    #[arg(long)]
    pub inputs_only: bool,
}

/// Run the command.
pub fn run(args: DemoArgs) -> Result<(), CliError> {
    super::init_threads(args.threads)?;
    let t = Instant::now();
    let atlas = demo_atlas().map_err(CliError::internal)?;
    let mut mesh = atlas.mesh.clone();
    std::fs::create_dir_all(&args.out)
        .map_err(|e| CliError::input(format!("{}: {e}", args.out.display())))?;
    let muscles = args.out.join("tongue_muscles.json");
    std::fs::write(&muscles, TONGUE_MUSCLES_JSON).map_err(CliError::internal)?;
    crate::io::mesh_formats::muscles::attach_muscles(&mut mesh, &muscles).map_err(CliError::internal)?;
    // The FE boundary node sets (mandible contact, base), derived on the atlas and carried by morphing.
    crate::fe::boundary::ensure_fixed_node_sets(&mut mesh, &crate::fe::Axes::default(), &Default::default());
    let truth = demo_truth(&atlas);
    let (subject, subject_mask) = demo_subject(&atlas, &truth);
    let setup_s = t.elapsed().as_secs_f64();
    for (name, v) in [
        ("atlas_image", &atlas.image),
        ("atlas_mask", &atlas.mask),
        ("subject", &subject),
        ("subject_mask", &subject_mask),
    ] {
        let dtype = if name.ends_with("mask") { NiftiDtype::UInt8 } else { NiftiDtype::Float32 };
        write_volume(&args.out.join(format!("{name}.nii.gz")), v, dtype).map_err(CliError::internal)?;
    }
    if args.inputs_only {
        crate::io::mesh_formats::write_mesh(&args.out.join("atlas_mesh.vtk"), &mesh)
            .map_err(CliError::internal)?;
        println!("demo inputs written to {}", args.out.display());
        return Ok(());
    }
    println!(
        "atlasmorph demo — demo-tongue atlas ({} nodes, {} hexahedra, {} muscles), synthetic subject",
        mesh.points.len(),
        mesh.cells.len(),
        mesh.element_sets.len()
    );
    println!("  atlas   {:?} voxels at {:?} mm", atlas.image.geometry.shape, atlas.image.geometry.spacing);
    println!(
        "  subject {:?} voxels at {:?} mm (another scanner: scale, bias field, noise)",
        subject.geometry.shape, subject.geometry.spacing
    );
    let inputs = JobInputs {
        atlas_image: &atlas.image,
        atlas_mesh: &mesh,
        atlas_mask: Some(&atlas.mask),
        subject_image: &subject,
        subject_mask: Some(&subject_mask),
    };
    let params = super::register::load_params(Preset::Tongue, args.params.as_deref())?;
    let cancel = AtomicBool::new(false);
    let t = Instant::now();
    let (summary, morphed, transform) =
        run_job(&inputs, &params, &JobOptions::default(), &args.out, &|_| {}, &cancel)
            .map_err(CliError::internal)?;
    let job_s = t.elapsed().as_secs_f64();

    // Node error against the known deformation.
    let err = |f: &dyn Fn(usize) -> [f64; 3]| {
        let (mut sum, mut max) = (0.0f64, 0.0f64);
        for (n, y) in mesh.points.iter().enumerate() {
            let want = truth.apply(*y);
            let got = f(n);
            let d =
                ((got[0] - want[0]).powi(2) + (got[1] - want[1]).powi(2) + (got[2] - want[2]).powi(2)).sqrt();
            sum += d;
            max = max.max(d);
        }
        (sum / mesh.points.len().max(1) as f64, max)
    };
    let affine_only =
        crate::registration::transform::Transform { affine: transform.affine, elementary: Vec::new() };
    let (e0, m0) = err(&|n| mesh.points[n]);
    let (ea, ma) = err(&|n| affine_only.inverse(mesh.points[n]).map_or(mesh.points[n], |r| r.point));
    let (e1, m1) = err(&|n| morphed.points[n]);
    println!("\nnode error against the known deformation (mm):     mean     max");
    println!("  atlas mesh as it is                              {e0:>7.3} {m0:>7.3}");
    println!("  after the affine stage                           {ea:>7.3} {ma:>7.3}");
    println!("  after affine + MRF B-spline FFD (+ repair)       {e1:>7.3} {m1:>7.3}");
    if let Some(o) = &summary.overlap {
        println!("warped atlas mask vs subject mask: Dice {:.4}, overlap {:.4}, Hausdorff {} mm, mean surface {} mm",
            o.dice, o.overlap, o.hausdorff_mm.map_or("-".into(), |v| format!("{v:.2}")), o.mean_surface_mm.map_or("-".into(), |v| format!("{v:.3}")));
    }
    println!("det ∇T on the subject grid: min {:.3}, max {:.3}, voxels ≤ 0: {}; worst inversion residual {:.1e} mm",
        summary.jacobian.min, summary.jacobian.max,
        summary.jacobian.non_positive_voxels, summary.worst_inversion_residual_mm);
    match &summary.repair {
        Some(r) => println!("repair: {}", super::repair::describe(r)),
        None => println!("repair: not needed (no irregular element and no Table 2 error after morphing)"),
    }
    print_quality(&summary.quality);
    let tol = crate::mesh::quality::QualityTolerances::default();
    print!("\n{}", super::quality::vs_atlas_table(&summary.quality_vs_atlas, &tol));
    println!("\ntimings (s): set-up {setup_s:.2}, job {job_s:.2}");
    for (k, v) in &summary.timings {
        println!("  {k:<20} {v:>7.3}");
    }
    let warped_mask = crate::io::nifti::read_nifti(&args.out.join("warped_atlas_mask.nii.gz"))
        .ok()
        .map(crate::io::LoadedImage::into_volume);
    for plane in [Plane::Sagittal, Plane::Coronal, Plane::Axial] {
        let png = preview_png(&subject, &morphed, warped_mask.as_ref(), plane).map_err(CliError::internal)?;
        let name = format!("preview_{}.png", format!("{plane:?}").to_lowercase());
        std::fs::write(args.out.join(&name), png).map_err(CliError::internal)?;
    }
    println!("\nresults in {}: mesh.vtk, registration.json, quality.json, overlap.json, warped_atlas*.nii.gz, displacement.nii.gz, previews", args.out.display());
    Ok(())
}

/// Paper Table 1 (quality bins) and Table 2 (ANSYS-style checks) of a mesh.
pub fn print_quality(q: &QualitySummary) {
    let e = &q.elements;
    println!(
        "\nmesh quality (paper Table 1): {} elements ({} hex, {} wedge, {} pyramid, {} tetra), {} irregular",
        e.total, e.hexahedron, e.wedge, e.pyramid, e.tetra, q.irregular
    );
    let edges = q.histogram.edges;
    let header: Vec<String> = (0..6).map(|b| format!("{}–{}", edges[b], edges[b + 1])).collect();
    println!("  JR/Q bin   {}", header.iter().map(|h| format!("{h:>9}")).collect::<String>());
    println!("  % elements {}", q.histogram.percent.iter().map(|p| format!("{p:>9.2}")).collect::<String>());
    if let Some(jr) = &q.jacobian_ratio {
        println!("  Jacobian ratio: min {:.4}, mean {:.4}", jr.min, jr.mean);
    }
    if let Some(s) = &q.scaled_jacobian {
        println!("  scaled Jacobian: min {:.4}, mean {:.4}", s.min, s.mean);
    }
    if let (Some(a), Some(c)) = (&q.aspect_ratio, &q.max_corner_angle_deg) {
        println!("mesh checks (paper Table 2): aspect ratio max {:.2} ({} warnings > 20, {} errors > 1e6); max corner angle {:.1}° ({} warnings > 165°, {} errors > 179.9°)",
            a.max, a.warnings, a.errors, c.max, c.warnings, c.errors);
    }
}
