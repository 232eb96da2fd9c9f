//! One attempt of a job: fetch its inputs from the stores, run the pipeline on the compute pool
//! behind a panic boundary, write the previews, store the results.

use std::panic::AssertUnwindSafe;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

use tokio::sync::watch;

use super::failure::JobFailureCode;
use crate::fe::package::{model_zip_name, write_model_zip, FeModelJob, SIMULATION_FILE};
use crate::io::mesh_formats::muscles::read_muscle_file;
use crate::io::mesh_formats::{read_mesh, ReadOptions};
use crate::io::open_image;
use crate::preview::{preview_png, Plane};
use crate::registration::pipeline::{ProgressStep, RegistrationError};
use crate::service::failpoint::stall_at;
use crate::service::store::{Finish, JobRecord, Progress};
use crate::service::AppState;
use crate::workflow::{run_job, JobError, JobInputs, JobOptions};

/// The folder of one attempt's results: `results/{job}/a{attempt}`. A worker that lost its lease
/// writes only under its own attempt, so it cannot touch the files of the attempt that owns the job
/// now; the job's row (its `attempts` when it `succeeded`) names the folder that counts.
pub fn result_prefix(job_id: &str, attempt: u64) -> String {
    format!("results/{job_id}/a{attempt}")
}

/// Files a succeeded job stores under [`result_prefix`].
pub const RESULT_FILES: [&str; 14] = [
    "mesh.vtk",
    "registration.json",
    "quality.json",
    "transform.json",
    "warped_atlas.nii.gz",
    "displacement.nii.gz",
    "warped_atlas_mask.nii.gz",
    "overlap.json",
    "preview_sagittal.png",
    "preview_coronal.png",
    "preview_axial.png",
    "fe_model_calculix.zip",
    "fe_model_febio.zip",
    crate::fe::package::SIMULATION_FILE,
];

/// How this attempt of `job` ends with `code` (retried or not, as the table says).
fn fail(job: &JobRecord, code: JobFailureCode, message: impl std::fmt::Display) -> Finish {
    code.finish(job.attempts, message)
}

/// The inputs as local files.
struct Paths {
    atlas_image: PathBuf,
    atlas_mesh: PathBuf,
    atlas_mask: Option<PathBuf>,
    /// The atlas' muscle file, when it has one and the job makes an FE model.
    atlas_muscles: Option<PathBuf>,
    subject: PathBuf,
    subject_mask: Option<PathBuf>,
}

async fn locate(state: &AppState, job: &JobRecord) -> Result<Paths, Finish> {
    let spec = &job.spec;
    let store = |e: crate::service::store::StoreError| fail(job, JobFailureCode::StoreUnavailable, e);
    let atlas = state.repo.atlas(&job.tenant, &spec.atlas_id).await.map_err(store)?.ok_or_else(|| {
        fail(job, JobFailureCode::InputMissing, format!("atlas '{}' no longer exists", spec.atlas_id))
    })?;
    let volume = |id: String| async move {
        let v = state.repo.volume(&job.tenant, &id).await.map_err(store)?.ok_or_else(|| {
            fail(job, JobFailureCode::InputMissing, format!("volume '{id}' no longer exists"))
        })?;
        blob(state, job, &v.blob_key).await
    };
    let subject = volume(spec.subject_volume_id.clone()).await?;
    let subject_mask = match &spec.subject_mask_volume_id {
        Some(id) => Some(volume(id.clone()).await?),
        None => None,
    };
    let atlas_mask =
        if atlas.info.has_mask { Some(blob(state, job, &atlas.mask_key()).await?) } else { None };
    let atlas_muscles = match spec.fe_model.is_some() && atlas.info.has_fibres {
        true => Some(blob(state, job, &atlas.muscles_key()).await?),
        false => None,
    };
    Ok(Paths {
        atlas_image: blob(state, job, &atlas.image_key()).await?,
        atlas_mesh: blob(state, job, &atlas.mesh_key()).await?,
        atlas_mask,
        atlas_muscles,
        subject,
        subject_mask,
    })
}

async fn blob(state: &AppState, job: &JobRecord, key: &str) -> Result<PathBuf, Finish> {
    match state.blobs.local_path(key).await {
        Ok(Some(p)) => Ok(p),
        Ok(None) => Err(fail(job, JobFailureCode::InputMissing, format!("stored input {key} is missing"))),
        Err(e) => Err(fail(job, JobFailureCode::StoreUnavailable, e)),
    }
}

/// The test failure point of this process ([`crate::service::failpoint`]).
fn failpoint() -> Option<String> {
    crate::service::failpoint::active()
}

/// Whether this attempt is to stop sending heartbeats (test failpoint `lose_lease`: attempt 1 runs
/// 4 s without them, so its lease expires and another worker takes the job).
pub(super) fn suppress_heartbeats(attempt: u64) -> bool {
    attempt == 1 && failpoint().as_deref() == Some("lose_lease")
}

/// Run one attempt; the returned [`Finish`] says how the job ends (or is retried).
pub async fn execute(
    state: &AppState,
    job: &JobRecord,
    cancel: Arc<AtomicBool>,
    progress: watch::Sender<Progress>,
) -> Finish {
    let paths = match locate(state, job).await {
        Ok(p) => p,
        Err(f) => return f,
    };
    let fp = failpoint();
    if fp.as_deref() == Some("transient_once") && job.attempts == 1 {
        return fail(job, JobFailureCode::Injected, "injected transient failure");
    }
    let work = state.blobs.scratch().join(format!("job-{}-{}", job.id, job.attempts));
    let params = job.spec.params.clone();
    let fe_model = job.spec.fe_model.clone();
    let (work2, cancel2, attempt) = (work.clone(), cancel.clone(), job.attempts);
    // A dedicated thread at the compute priority (rayon's threads have it too), off the runtime.
    let nice = state.config.compute_nice;
    let (tx, rx) = tokio::sync::oneshot::channel();
    let spawned = std::thread::Builder::new().name(format!("job-{}", job.id)).spawn(move || {
        crate::service::priority::lower_current_thread(nice);
        let r = std::panic::catch_unwind(AssertUnwindSafe(|| {
            let job = JobWork { params: &params, fe_model: fe_model.as_ref(), work: &work2, attempt };
            compute(&paths, &job, &cancel2, &progress, fp.as_deref())
        }));
        // The images, caches and fields of the job are freed by now: give their pages back.
        crate::service::process_memory::release_free_memory();
        let _ = tx.send(r);
    });
    if let Err(e) = spawned {
        return fail(job, JobFailureCode::NoThread, e);
    }
    // The time limit: past it the cancel flag stops the computation (within one MRF cycle).
    let limit = std::time::Duration::from_secs(state.config.job_timeout_seconds);
    let mut rx = rx;
    let computed = match tokio::time::timeout(limit, &mut rx).await {
        Ok(r) => r,
        Err(_) => {
            cancel.store(true, Ordering::Relaxed);
            let _ = rx.await;
            let _ = tokio::fs::remove_dir_all(&work).await;
            tracing::warn!(job = %job.id, seconds = limit.as_secs(), "job stopped at its time limit");
            return fail(
                job,
                JobFailureCode::TimedOut,
                format!("the job ran longer than the limit of {} s and was stopped", limit.as_secs()),
            );
        }
    };
    let finish = match computed {
        Ok(Ok(Ok(summary))) => store_results(state, job, &work, summary).await,
        Ok(Ok(Err(f))) => f,
        Ok(Err(panic)) => {
            let what = panic
                .downcast_ref::<&str>()
                .map(|s| s.to_string())
                .or_else(|| panic.downcast_ref::<String>().cloned())
                .unwrap_or_else(|| "unknown".into());
            tracing::error!(job = %job.id, panic = %what, "job panicked");
            fail(
                job,
                JobFailureCode::InternalPanic,
                "the computation failed on an internal error (logged); the job was stopped",
            )
        }
        Err(_) => fail(job, JobFailureCode::InternalPanic, "the computation thread ended without an answer"),
    };
    let _ = tokio::fs::remove_dir_all(&work).await;
    if cancel.load(Ordering::Relaxed) && !matches!(finish, Finish::Succeeded(_)) {
        return Finish::Cancelled;
    }
    finish
}

/// What one attempt computes, and where.
struct JobWork<'a> {
    params: &'a crate::registration::params::RegistrationParams,
    fe_model: Option<&'a FeModelJob>,
    work: &'a Path,
    attempt: u64,
}

fn compute(
    paths: &Paths,
    job: &JobWork,
    cancel: &AtomicBool,
    progress: &watch::Sender<Progress>,
    fp: Option<&str>,
) -> Result<serde_json::Value, Finish> {
    let (params, work, attempt) = (job.params, job.work, job.attempt);
    let fail = |code: JobFailureCode, message: &dyn std::fmt::Display| code.finish(attempt, message);
    let input =
        |what: &str, e: &dyn std::fmt::Display| fail(JobFailureCode::InvalidInput, &format!("{what}: {e}"));
    let delay_ms = match fp {
        Some("lose_lease") if attempt == 1 => Some(4000),
        _ => fp.and_then(|f| f.strip_prefix("delay_ms:")).and_then(|v| v.parse::<u64>().ok()),
    };
    if let Some(ms) = delay_ms {
        let until = std::time::Instant::now() + std::time::Duration::from_millis(ms);
        while std::time::Instant::now() < until && !cancel.load(Ordering::Relaxed) {
            std::thread::sleep(std::time::Duration::from_millis(20));
        }
    }
    if fp == Some("panic") {
        panic!("injected panic");
    }
    let image =
        |p: &Path, what: &str| open_image(p, None).map(|i| i.into_volume()).map_err(|e| input(what, &e));
    let atlas_image = image(&paths.atlas_image, "atlas image")?;
    let atlas_mask = paths.atlas_mask.as_deref().map(|p| image(p, "atlas mask")).transpose()?;
    let subject = image(&paths.subject, "subject volume")?;
    let subject_mask = paths.subject_mask.as_deref().map(|p| image(p, "subject mask")).transpose()?;
    let mesh = read_mesh(&paths.atlas_mesh, &ReadOptions::default()).map_err(|e| input("atlas mesh", &e))?;
    let inputs = JobInputs {
        atlas_image: &atlas_image,
        atlas_mesh: &mesh,
        atlas_mask: atlas_mask.as_ref(),
        subject_image: &subject,
        subject_mask: subject_mask.as_ref(),
    };
    let hold = fp.and_then(|f| f.strip_prefix("hold_cycle:")).and_then(|v| v.parse::<usize>().ok());
    let report = |s: &ProgressStep| {
        progress.send_replace(Progress {
            stage: s.stage.to_string(),
            level: s.level,
            cycle: s.cycle,
            fraction: 0.05 + 0.85 * s.fraction.clamp(0.0, 1.0),
        });
        let first_level = s.stage == "ffd" && s.ffd_stage == 0 && s.level == 0 && s.fraction < 1.0;
        if first_level && hold == Some(s.cycle) {
            hold_until_cancelled(s.cycle, cancel);
        }
    };
    let (summary, morphed, _) = run_job(&inputs, params, &JobOptions::default(), work, &report, cancel)
        .map_err(|e| match e {
            JobError::Registration(RegistrationError::Cancelled) => Finish::Cancelled,
            JobError::Registration(RegistrationError::Params(m)) => fail(JobFailureCode::InvalidParams, &m),
            JobError::Registration(e) => fail(JobFailureCode::RegistrationFailed, &e),
            e @ (JobError::Quality(_) | JobError::Repair(_) | JobError::Overlap(_)) => {
                fail(JobFailureCode::MeshQualityFailed, &e)
            }
            other => fail(JobFailureCode::WriteFailed, &other),
        })?;
    progress.send_replace(Progress { stage: "storing".into(), level: 0, cycle: 0, fraction: 0.95 });
    let warped_mask = crate::io::nifti::read_nifti(&work.join("warped_atlas_mask.nii.gz"))
        .ok()
        .map(crate::io::LoadedImage::into_volume);
    for plane in [Plane::Sagittal, Plane::Coronal, Plane::Axial] {
        let name = format!(
            "preview_{}.png",
            serde_json::to_value(plane).ok().and_then(|v| v.as_str().map(String::from)).unwrap_or_default()
        );
        if let Ok(png) = preview_png(&subject, &morphed, warped_mask.as_ref(), plane) {
            std::fs::write(work.join(name), png).map_err(|e| fail(JobFailureCode::WriteFailed, &e))?;
        }
    }
    let simulation = match job.fe_model {
        Some(model) => {
            let muscles = paths
                .atlas_muscles
                .as_deref()
                .map(|p| read_muscle_file(p).map_err(|e| input("atlas muscles", &e)))
                .transpose()?;
            fe_model_step(model, &morphed, muscles.as_ref(), work, progress)
                .map_err(|e| fail(JobFailureCode::FeModelFailed, &e))?
        }
        None => None,
    };
    let mut v = serde_json::to_value(&summary).unwrap_or_default();
    if let Some(o) = v.as_object_mut() {
        // The per-cycle list is in registration.json; the job view stays small.
        o.remove("cycles");
        o.remove("params");
        if let Some(s) = simulation {
            o.insert("simulation".into(), serde_json::to_value(s).unwrap_or_default());
        }
    }
    Ok(v)
}

/// The job's FE model (`fe_model` option): the zip of its folder, solved first when asked.
fn fe_model_step(
    model: &FeModelJob,
    morphed: &crate::mesh::Mesh,
    muscles: Option<&crate::io::mesh_formats::muscles::MuscleFile>,
    work: &Path,
    progress: &watch::Sender<Progress>,
) -> Result<Option<crate::fe::run::SolveSummary>, crate::fe::FeError> {
    let stage = if model.simulate { "simulate" } else { "fe_model" };
    progress.send_replace(Progress { stage: stage.into(), level: 0, cycle: 0, fraction: 0.9 });
    let ccx = crate::fe::run::find_ccx();
    let zip = work.join(model_zip_name(model.solver));
    let solved = write_model_zip(&work.join("fe_model"), morphed, model, muscles, ccx.as_deref(), &zip)?;
    if let Some(s) = &solved {
        let p = work.join(SIMULATION_FILE);
        let text = serde_json::to_vec_pretty(s).unwrap_or_default();
        std::fs::write(&p, text).map_err(|e| crate::fe::FeError::io(&p, e))?;
    }
    Ok(solved)
}

/// Test failure point `hold_cycle:N`: cycle N of the first level waits, after its progress report
/// (so after the pipeline's cancel check), until the job is cancelled; then the cycle runs.
fn hold_until_cancelled(cycle: usize, cancel: &AtomicBool) {
    tracing::warn!("failpoint reached: hold_cycle:{cycle}");
    while !cancel.load(Ordering::Relaxed) {
        std::thread::sleep(std::time::Duration::from_millis(5));
    }
}

async fn store_results(state: &AppState, job: &JobRecord, work: &Path, summary: serde_json::Value) -> Finish {
    let prefix = result_prefix(&job.id, job.attempts);
    stall_at(&format!("{prefix}:begin")).await;
    if let Err(e) = state.blobs.delete_prefix(&prefix).await {
        return fail(job, JobFailureCode::StoreUnavailable, e);
    }
    for name in RESULT_FILES {
        let p = work.join(name);
        if !p.exists() {
            continue;
        }
        if let Err(e) = state.blobs.put_file(&format!("{prefix}/{name}"), &p).await {
            return fail(job, JobFailureCode::StoreUnavailable, e);
        }
    }
    stall_at(&format!("{prefix}:stored")).await;
    Finish::Succeeded(summary)
}
