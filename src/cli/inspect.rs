//! `atlasmorph inspect PATH... [--json]`: geometry and statistics of volumes.

use std::path::PathBuf;

use clap::Args;
use serde_json::json;

use super::{print_json, CliError};
use crate::io::{open_image, ImageSource, LoadedImage};
use crate::volume::matrix4_rows;

/// Arguments of `atlasmorph inspect`.
#[derive(Debug, Args)]
pub struct InspectArgs {
    /// NIfTI files, DICOM files, folders of DICOM files, DICOMDIRs or zips; one volume per path.
    #[arg(required = true)]
    pub paths: Vec<PathBuf>,
    /// Print one JSON object per volume (one per line) instead of text.
    #[arg(long)]
    pub json: bool,
    /// With several series under one path, the SeriesInstanceUID to use.
    #[arg(long)]
    pub series: Option<String>,
}

/// Run the command.
pub fn run(args: InspectArgs) -> Result<(), CliError> {
    for path in &args.paths {
        let img = open_image(path, args.series.as_deref()).map_err(CliError::input)?;
        let report = describe(&img);
        if args.json {
            print_json(&report)?;
        } else {
            print_text(path, &report);
        }
    }
    Ok(())
}

/// The `inspect --json` object of one image.
pub fn describe(img: &LoadedImage) -> serde_json::Value {
    let g = &img.volume().geometry;
    let (min, max, mean) = img.stats();
    let mut v = json!({
        "shape": img.shape,
        "spacing": g.spacing,
        "origin_lps": g.origin,
        "direction_lps": g.direction,
        "affine_lps": matrix4_rows(&g.affine_lps()),
        "affine_ras": matrix4_rows(&g.affine_ras()),
        "dtype": img.dtype,
        "min": min,
        "max": max,
        "mean": mean,
    });
    let extra = match &img.source {
        ImageSource::Nifti { version, files } => json!({
            "source": "nifti",
            "nifti_version": version,
            "files": files.iter().map(|f| f.display().to_string()).collect::<Vec<_>>(),
        }),
        ImageSource::Dicom { series_instance_uid, modality, files } => json!({
            "source": "dicom",
            "series_instance_uid": series_instance_uid,
            "modality": modality,
            "files": files.iter().map(|f| f.display().to_string()).collect::<Vec<_>>(),
        }),
    };
    if let (Some(o), serde_json::Value::Object(e)) = (v.as_object_mut(), extra) {
        o.extend(e);
    }
    v
}

fn print_text(path: &std::path::Path, r: &serde_json::Value) {
    println!("{}", path.display());
    for key in ["source", "modality", "series_instance_uid", "shape", "dtype", "spacing", "origin_lps"] {
        if let Some(v) = r.get(key) {
            println!("  {key:<20} {v}");
        }
    }
    if let Some(rows) = r.get("affine_lps").and_then(|a| a.as_array()) {
        println!("  affine_lps");
        for row in rows {
            println!("    {row}");
        }
    }
    println!("  min / max / mean     {} / {} / {}", r["min"], r["max"], r["mean"]);
}
