//! `atlasmorph register`: register an atlas onto a subject, morph the atlas mesh into the subject's
//! space, score and repair it, and write every result into `--out`.

use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicBool;

use clap::{Args, ValueEnum};

use super::CliError;
use crate::io::mesh_formats::{read_mesh, ReadOptions};
use crate::io::open_image;
pub use crate::registration::params::apply_override;
use crate::registration::params::{Preset, RegistrationParams};
use crate::volume::Volume;
use crate::workflow::{run_job, JobInputs, JobOptions};

/// The frame a mesh file's coordinates are in.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum MeshFrame {
    /// LPS millimetres (DICOM / ITK), the atlas image's world frame.
    Lps,
    /// RAS millimetres (NIfTI / nibabel / Slicer): x and y are negated on import.
    Ras,
}

/// Arguments of `atlasmorph register`.
#[derive(Debug, Args)]
pub struct RegisterArgs {
    /// Atlas image (anything `inspect` reads).
    #[arg(long)]
    pub atlas_image: PathBuf,
    /// Atlas FE mesh (VTK legacy, VTU, … by extension), in the atlas image's world frame.
    #[arg(long)]
    pub atlas_mesh: PathBuf,
    /// Frame of the atlas mesh coordinates.
    #[arg(long, value_enum, default_value = "lps")]
    pub mesh_frame: MeshFrame,
    /// Atlas mask (optional).
    #[arg(long)]
    pub atlas_mask: Option<PathBuf>,
    /// Subject image.
    #[arg(long)]
    pub subject: PathBuf,
    /// Subject mask (optional; with the atlas mask gives overlap.json).
    #[arg(long)]
    pub subject_mask: Option<PathBuf>,
    /// Parameter preset.
    #[arg(long, value_enum, default_value = "tongue")]
    pub preset: Preset,
    /// JSON file overriding parameters of the preset (partial: only the fields given change).
    #[arg(long)]
    pub params: Option<PathBuf>,
    /// Output folder (created).
    #[arg(long)]
    pub out: PathBuf,
    /// Rayon threads (default: all cores).
    #[arg(long)]
    pub threads: Option<usize>,
    /// Do not repair irregular elements of the morphed mesh.
    #[arg(long)]
    pub no_repair: bool,
}

/// Run the command.
pub fn run(args: RegisterArgs) -> Result<(), CliError> {
    super::init_threads(args.threads)?;
    let params = load_params(args.preset, args.params.as_deref())?;
    let image = |p: &Path| -> Result<Volume, CliError> {
        Ok(open_image(p, None).map_err(CliError::input)?.into_volume())
    };
    let atlas_image = image(&args.atlas_image)?;
    let subject = image(&args.subject)?;
    let atlas_mask = args.atlas_mask.as_deref().map(image).transpose()?;
    let subject_mask = args.subject_mask.as_deref().map(image).transpose()?;
    let mut mesh = read_mesh(&args.atlas_mesh, &ReadOptions::default()).map_err(CliError::input)?;
    if args.mesh_frame == MeshFrame::Ras {
        mesh.ras_to_lps();
    }
    let inputs = JobInputs {
        atlas_image: &atlas_image,
        atlas_mesh: &mesh,
        atlas_mask: atlas_mask.as_ref(),
        subject_image: &subject,
        subject_mask: subject_mask.as_ref(),
    };
    let options = JobOptions { repair: !args.no_repair, ..JobOptions::default() };
    let cancel = AtomicBool::new(false);
    let progress = |s: &crate::registration::pipeline::ProgressStep| {
        eprintln!(
            "[{:>5.1}%] {} stage {} level {} cycle {}",
            100.0 * s.fraction,
            s.stage,
            s.ffd_stage,
            s.level,
            s.cycle
        );
    };
    let (summary, _, _) =
        run_job(&inputs, &params, &options, &args.out, &progress, &cancel).map_err(CliError::input)?;
    let v = &summary.quality_vs_atlas;
    let jr = |d: Option<crate::mesh::quality::Distribution>| {
        d.map_or("-".into(), |d| format!("{:.4}/{:.4}", d.min, d.p5))
    };
    eprintln!(
        "quality vs atlas: JR min/p5 {} (atlas {}), Table 2 errors {} (atlas {}); {}",
        jr(v.jacobian_ratio.morphed),
        jr(v.jacobian_ratio.atlas),
        v.aspect_ratio_errors.morphed + v.corner_angle_errors.morphed,
        v.aspect_ratio_errors.atlas + v.corner_angle_errors.atlas,
        if v.fe_ready { "as FE-ready as the atlas" } else { "NOT as FE-ready as the atlas" }
    );
    let total: f64 = summary.timings.iter().map(|(_, s)| s).sum();
    eprintln!(
        "done in {total:.2} s: det ∇T min {}, irregular before repair {}, after {}; results in {}",
        summary.jacobian.min,
        summary.irregular_before_repair,
        summary.quality.irregular,
        args.out.display()
    );
    Ok(())
}

/// The preset's parameters with a partial JSON override applied (objects merge field by field;
/// `stages` merges element by element).
pub fn load_params(preset: Preset, file: Option<&Path>) -> Result<RegistrationParams, CliError> {
    let mut params = RegistrationParams::preset(preset);
    if let Some(path) = file {
        let text =
            std::fs::read_to_string(path).map_err(|e| CliError::input(format!("{}: {e}", path.display())))?;
        let patch: serde_json::Value =
            serde_json::from_str(&text).map_err(|e| CliError::input(format!("{}: {e}", path.display())))?;
        params = apply_override(&params, &patch)
            .map_err(|e| CliError::input(format!("{}: {e}", path.display())))?;
    }
    params.validate().map_err(CliError::input)?;
    Ok(params)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::registration::params::FfdStageParams;

    #[test]
    fn partial_override_changes_only_the_given_fields() {
        let mut base = RegistrationParams::lung();
        base.stages.push(FfdStageParams { initial_spacing_mm: 25.0, ..FfdStageParams::default() });
        let patch = serde_json::json!({"stages": [{"lambda": 0.123}, {}]});
        let p = apply_override(&base, &patch).unwrap();
        assert_eq!(p.stages[0].lambda, 0.123);
        assert_eq!(p.stages[0].initial_spacing_mm, 60.0);
        assert_eq!(p.stages[1], base.stages[1]);
        let bad = apply_override(&base, &serde_json::json!({"stages": [{"lamda": 1}]})).unwrap_err();
        assert!(bad.contains("lamda"), "{bad}");
        let one = apply_override(&base, &serde_json::json!({"stages": [{"levels": 1}]})).unwrap();
        assert_eq!(one.stages.len(), 1);
    }
}
