//! `atlasmorph bench`: per-stage figures of the registration on the synthetic tongue-sized case
//! (256×256×32 subject at 1×1×5 mm against a 256×256×25 atlas at 1×1×4 mm) and, when the shared
//! data is present, on the lung CT pair. Figures, not assertions.

use std::sync::atomic::AtomicBool;
use std::time::Instant;

use clap::Args;

use super::CliError;
use crate::phantom;
use crate::registration::params::RegistrationParams;
use crate::registration::pipeline::{register, Registration};

/// Arguments of `atlasmorph bench`.
#[derive(Debug, Args)]
pub struct BenchArgs {
    /// Rayon threads (default: all cores).
    #[arg(long)]
    pub threads: Option<usize>,
    /// Print the per-cycle table too.
    #[arg(long)]
    pub cycles: bool,
}

/// Run the command.
pub fn run(args: BenchArgs) -> Result<(), CliError> {
    super::init_threads(args.threads)?;
    println!("atlasmorph bench — {} rayon threads", rayon::current_num_threads());
    let t = Instant::now();
    let pair = phantom::tongue_sized_pair();
    println!("synthetic tongue-sized pair built in {:.2} s", t.elapsed().as_secs_f64());
    let params = RegistrationParams::tongue();
    let cancel = AtomicBool::new(false);
    let t = Instant::now();
    let reg = register(&pair.subject, &pair.atlas, &params, &|_| {}, &cancel).map_err(CliError::internal)?;
    let total = t.elapsed().as_secs_f64();
    print_registration(
        "tongue-sized (256×256×32 @ 1×1×5 mm vs 256×256×25 @ 1×1×4 mm)",
        &reg,
        total,
        args.cycles,
    );
    // Node error: atlas points inside the tongue move to S(y).
    let t = Instant::now();
    let (mut err, mut n, mut worst) = (0.0, 0usize, 0.0f64);
    for x in (-30..=40).step_by(5) {
        for y in (-36..=16).step_by(5) {
            for z in (-26..=16).step_by(5) {
                let a = [x as f64, y as f64, z as f64];
                if let Some(inv) = reg.transform.inverse(a) {
                    let s = pair.truth.apply(a);
                    err += ((inv.point[0] - s[0]).powi(2)
                        + (inv.point[1] - s[1]).powi(2)
                        + (inv.point[2] - s[2]).powi(2))
                    .sqrt();
                    worst = worst.max(inv.residual_mm);
                    n += 1;
                }
            }
        }
    }
    println!(
        "  point inversion: {n} points in {:.3} s, mean error vs truth {:.3} mm, worst residual {worst:.2e} mm",
        t.elapsed().as_secs_f64(),
        err / n.max(1) as f64
    );
    let t = Instant::now();
    let (dense, check) = reg.dense_on(&pair.subject.geometry, 2000);
    let check_err = check.error_mm;
    let dense_s = t.elapsed().as_secs_f64();
    let j = dense.jacobian_stats();
    let te = Instant::now();
    let exact = crate::registration::transform::DenseTransform::new(&reg.transform, &pair.subject.geometry);
    let exact_s = te.elapsed().as_secs_f64();
    let diffs: Vec<f64> = exact
        .displacement
        .iter()
        .zip(&dense.displacement)
        .map(|(a, b)| (0..3).map(|r| (a[r] - b[r]).abs() as f64).fold(0.0, f64::max))
        .collect();
    let mean_diff = diffs.iter().sum::<f64>() / diffs.len().max(1) as f64;
    let over = diffs.iter().filter(|d| **d > 0.1).count();
    println!("  exact dense T on the subject grid: {exact_s:.2} s; dense vs exact: mean {mean_diff:.5} mm, {over} voxels > 0.1 mm");
    println!(
        "  dense T on the subject grid {dense_s:.2} s (vs exact at checked voxels ≤ {check_err:.2e} mm); det ∇T min {:.3}, max {:.3}, ≤0: {} of {} ({:.2} s)",
        j.min,
        j.max,
        j.non_positive,
        j.count,
        t.elapsed().as_secs_f64()
    );
    lung_pair(args.cycles)
}

/// The lung CT pair of `../shared/data/lung-ct-pair` (fixed = baseline, moving = follow-up), when
/// present: register with the lung preset and report Dice of the warped follow-up lung mask.
fn lung_pair(cycles: bool) -> Result<(), CliError> {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/data/lung-ct-pair");
    let load = |n: &str| crate::io::nifti::read_nifti(&dir.join(n)).map(|i| i.into_volume());
    let (Ok(fixed), Ok(moving), Ok(fm), Ok(mm)) = (
        load("lung_baseline_ct.nii.gz"),
        load("lung_followup_ct.nii.gz"),
        load("lung_baseline_lungmask.nii.gz"),
        load("lung_followup_lungmask.nii.gz"),
    ) else {
        println!("lung pair: not found under {} (skipped)", dir.display());
        return Ok(());
    };
    let cancel = AtomicBool::new(false);
    let t = Instant::now();
    let reg = register(&fixed, &moving, &RegistrationParams::lung(), &|_| {}, &cancel)
        .map_err(CliError::internal)?;
    let total = t.elapsed().as_secs_f64();
    print_registration("lung CT pair (115×157×129 @ 1.37×1.37×2.5 mm)", &reg, total, cycles);
    let t = Instant::now();
    let (dense, check) = reg.dense_on(&fixed.geometry, 2000);
    let err = check.error_mm;
    let warped = dense.warp(&mm, crate::volume::Interpolation::Nearest);
    let o = crate::mesh::overlap::overlap(&warped, &fm, crate::mesh::overlap::MaskRule::Threshold)
        .map_err(CliError::internal)?;
    let j = dense.jacobian_stats();
    println!(
        "  lung Dice {:.4} (dense outputs {:.2} s, dense vs exact ≤ {err:.4} mm); det ∇T min {:.3}, ≤0: {}",
        o.dice,
        t.elapsed().as_secs_f64(),
        j.min,
        j.non_positive
    );
    Ok(())
}

fn print_registration(name: &str, reg: &Registration, total: f64, cycles: bool) {
    println!("{name}: register {total:.2} s");
    for (stage, s) in &reg.timings {
        println!("  {stage:<10} {s:>8.3} s");
    }
    let mut levels: Vec<(usize, usize, f64, f64, f64, f64, usize)> = Vec::new();
    for c in &reg.cycles {
        match levels.last_mut() {
            Some(l) if l.0 == c.ffd_stage && l.1 == c.level => {
                l.3 += c.unary_seconds;
                l.4 += c.solver_seconds;
                l.5 += c.seconds;
            }
            _ => levels.push((
                c.ffd_stage,
                c.level,
                c.spacing_mm,
                c.unary_seconds,
                c.solver_seconds,
                c.seconds,
                c.control_points,
            )),
        }
    }
    println!(
        "  {:<6} {:<6} {:>8} {:>8} {:>9} {:>9} {:>9}",
        "stage", "level", "δ mm", "cps", "unary s", "solver s", "total s"
    );
    for (s, l, d, u, so, t, n) in levels {
        println!("  {s:<6} {l:<6} {d:>8.2} {n:>8} {u:>9.3} {so:>9.3} {t:>9.3}");
    }
    if cycles {
        println!(
            "  {:<4} {:<4} {:<4} {:>12} {:>12} {:>12} {:>8}",
            "st", "lev", "cyc", "E(0)", "E", "bound", "solver"
        );
        for c in &reg.cycles {
            let b = c.lower_bound.map_or("-".to_string(), |b| format!("{b:.5}"));
            println!(
                "  {:<4} {:<4} {:<4} {:>12.5} {:>12.5} {:>12} {:>8}",
                c.ffd_stage, c.level, c.cycle, c.energy_zero, c.energy, b, c.solver
            );
        }
    }
}
