//! `atlasmorph overlap A B [--label L] [--json]`: Dice, overlap (Jaccard), Hausdorff and mean
//! absolute surface distance (mm) of two masks on one grid (paper Eqs. 13–18).

use std::path::PathBuf;

use clap::Args;
use serde_json::json;

use super::{print_json, CliError};
use crate::io::open_image;
use crate::mesh::overlap::{overlap, MaskRule, OverlapReport};

/// Arguments of `atlasmorph overlap`.
#[derive(Debug, Args)]
pub struct OverlapArgs {
    /// First mask (NIfTI or DICOM); e.g. the warped atlas mask.
    pub a: PathBuf,
    /// Second mask, on the same grid; e.g. the subject's manual segmentation.
    pub b: PathBuf,
    /// Compare the voxels equal to this label (after rounding) instead of the voxels > 0.5.
    #[arg(long)]
    pub label: Option<i64>,
    /// Print one JSON object (`dice`, `overlap`, `hausdorff_mm`, `mean_surface_mm`, volumes in mm³;
    /// distances are `null` when a mask is empty) instead of text.
    #[arg(long)]
    pub json: bool,
}

/// Run the command.
pub fn run(args: OverlapArgs) -> Result<(), CliError> {
    let read = |p: &PathBuf| {
        open_image(p, None)
            .map(|img| img.into_volume())
            .map_err(|e| CliError::input(format!("{}: {e}", p.display())))
    };
    let (a, b) = (read(&args.a)?, read(&args.b)?);
    let rule = args.label.map_or(MaskRule::Threshold, MaskRule::Label);
    let r = overlap(&a, &b, rule).map_err(CliError::input)?;
    if args.json {
        print_json(&report_json(&r))
    } else {
        print_text(&r);
        Ok(())
    }
}

/// The `overlap --json` object.
pub fn report_json(r: &OverlapReport) -> serde_json::Value {
    json!({
        "dice": r.dice,
        "overlap": r.overlap,
        "hausdorff_mm": r.hausdorff_mm,
        "mean_surface_mm": r.mean_surface_mm,
        "volume_a_mm3": r.volume_a_mm3,
        "volume_b_mm3": r.volume_b_mm3,
    })
}

fn print_text(r: &OverlapReport) {
    let mm = |v: Option<f64>| v.map_or("undefined (empty mask)".to_string(), |v| format!("{v:.3} mm"));
    println!("dice             {:.6}", r.dice);
    println!("overlap          {:.6}", r.overlap);
    println!("hausdorff        {}", mm(r.hausdorff_mm));
    println!("mean surface     {}", mm(r.mean_surface_mm));
    println!("volume A         {:.3} mm3", r.volume_a_mm3);
    println!("volume B         {:.3} mm3", r.volume_b_mm3);
}
