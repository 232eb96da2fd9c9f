//! Results back into the PACS: for a succeeded job with `send_results_to`, each named peer gets,
//! in the source study, an **Encapsulated STL** of the morphed mesh's outer surface (a new M3D
//! series, the source's frame of reference) and a **Secondary Capture** of each preview (a new OT
//! series). One `dicom_exports` row per job and peer, retried with back-off until delivered: a PACS
//! that is down receives the results once it is back. The objects' UIDs are made from the export's
//! id, so a resend after a partial delivery replaces what arrived instead of adding to it.

use std::time::Duration;

use tokio::sync::watch;

use super::send::{send, Outgoing};
use crate::io::dicom::derived::{
    encapsulated_stl, secondary_capture, uid_for, DerivedSeries, ENCAPSULATED_STL, SECONDARY_CAPTURE,
};
use crate::io::mesh_formats::stl::stl_binary;
use crate::mesh::surface::outer_triangles;
use crate::service::jobs::execute::result_prefix;
use crate::service::store::{now_ms, rfc3339, ExportEnd, ExportRecord, JobRecord};
use crate::service::AppState;

/// How often due exports are looked for.
pub const POLL: Duration = Duration::from_secs(1);
/// A claim older than this (ms) is taken again: the process sending it died.
pub const STALE_CLAIM_MS: i64 = 10 * 60 * 1000;
/// The first retry's delay (ms); each further one doubles, up to [`MAX_BACKOFF_MS`].
pub const FIRST_BACKOFF_MS: i64 = 2_000;
/// The longest delay between two attempts (ms).
pub const MAX_BACKOFF_MS: i64 = 10 * 60 * 1000;
/// The previews sent as Secondary Captures, in instance order.
pub const PREVIEWS: [&str; 3] = ["sagittal", "coronal", "axial"];
/// The series numbers of the derived series (surface, previews).
pub const SERIES_NUMBERS: (u32, u32) = (9901, 9902);

/// The delay before attempt `attempts + 1` after `attempts` failed ones.
pub fn backoff_ms(attempts: u64) -> i64 {
    let shift = attempts.saturating_sub(1).min(20) as u32;
    FIRST_BACKOFF_MS.saturating_mul(1 << shift).min(MAX_BACKOFF_MS)
}

/// Why the objects of an export could not be made (retried: the job's files may be on their way).
#[derive(Debug, thiserror::Error)]
#[error("{0}")]
pub struct ExportError(String);

fn fail(e: impl std::fmt::Display) -> ExportError {
    ExportError(e.to_string())
}

/// Send due exports until `stop` turns true.
pub fn spawn(state: AppState, mut stop: watch::Receiver<bool>) -> tokio::task::JoinHandle<()> {
    tokio::spawn(async move {
        loop {
            match state.repo.claim_due_exports(now_ms(), now_ms() - STALE_CLAIM_MS).await {
                Ok(due) => {
                    for e in due {
                        let end = attempt(&state, &e).await;
                        match &end {
                            ExportEnd::Sent(n) => {
                                tracing::info!(export = %e.id, job = %e.job_id, peer = %e.peer, instances = n, "results sent")
                            }
                            ExportEnd::Retry { error, next_ms } => tracing::warn!(
                                export = %e.id, job = %e.job_id, peer = %e.peer, attempt = e.attempts, error = %error,
                                retry_at = %rfc3339(*next_ms), "results not sent"
                            ),
                        }
                        if let Err(err) = state.repo.end_export(&e.id, &end, now_ms()).await {
                            tracing::warn!(export = %e.id, error = %err, "export end not recorded");
                        }
                    }
                }
                Err(e) => tracing::warn!(error = %e, "claiming exports failed"),
            }
            tokio::select! {
                _ = tokio::time::sleep(POLL) => {}
                _ = stop.wait_for(|s| *s) => return,
            }
        }
    })
}

/// One attempt at an export.
pub async fn attempt(state: &AppState, e: &ExportRecord) -> ExportEnd {
    let result = async {
        let peer = state
            .intake
            .config
            .peer(&e.peer)
            .ok_or_else(|| fail(format!("no peer '{}' is configured", e.peer)))?;
        let job = state
            .repo
            .job(&e.tenant, &e.job_id)
            .await
            .map_err(fail)?
            .ok_or_else(|| fail("the job is gone"))?;
        let (study, objects) = objects(state, e, &job).await?;
        send(peer, &state.intake.config.ae_title, &study, &objects).await.map_err(fail)?;
        Ok::<u64, ExportError>(objects.len() as u64)
    }
    .await;
    match result {
        Ok(n) => ExportEnd::Sent(n),
        Err(err) => ExportEnd::Retry { next_ms: now_ms() + backoff_ms(e.attempts), error: err.0 },
    }
}

/// The export's objects and the study they go into.
async fn objects(
    state: &AppState,
    e: &ExportRecord,
    job: &JobRecord,
) -> Result<(String, Vec<Outgoing>), ExportError> {
    let source = job.spec.source.as_ref().ok_or_else(|| fail("the job has no DICOM source"))?;
    let series = state
        .repo
        .series(&job.tenant, &source.series_id)
        .await
        .map_err(fail)?
        .ok_or_else(|| fail(format!("the source series {} is no longer kept", source.series_id)))?;
    let prefix = result_prefix(&job.id, job.attempts);
    let mesh_path = state
        .blobs
        .local_path(&format!("{prefix}/mesh.vtk"))
        .await
        .map_err(fail)?
        .ok_or_else(|| fail("the job's mesh is not stored"))?;
    let mut previews = Vec::new();
    for plane in PREVIEWS {
        if let Some(p) =
            state.blobs.local_path(&format!("{prefix}/preview_{plane}.png")).await.map_err(fail)?
        {
            previews.push(p);
        }
    }
    let export_id = e.id.clone();
    let arrival = series.arrival.clone();
    let now = rfc3339(now_ms());
    tokio::task::spawn_blocking(move || {
        let mesh = crate::io::mesh_formats::read_mesh(&mesh_path, &Default::default()).map_err(fail)?;
        let stl = stl_binary(&outer_triangles(&mesh), "atlasmorph: morphed mesh outer surface, LPS mm");
        let date: String = now.chars().filter(char::is_ascii_digit).take(8).collect();
        let time: String = now.chars().filter(char::is_ascii_digit).skip(8).take(6).collect();
        let frame = if arrival.attributes.frame_of_reference_uid.is_empty() {
            uid_for(&format!("{export_id}/frame"))
        } else {
            arrival.attributes.frame_of_reference_uid.clone()
        };
        let series_of = |role: &str, number: u32, description: &str| DerivedSeries {
            patient_study: &arrival.patient_study,
            frame_of_reference_uid: frame.clone(),
            series_instance_uid: uid_for(&format!("{export_id}/{role}")),
            series_number: number,
            series_description: description.to_string(),
            content_date: date.clone(),
            content_time: time.clone(),
        };
        let surface = series_of("surface-series", SERIES_NUMBERS.0, "atlasmorph FE mesh surface");
        let stl_uid = uid_for(&format!("{export_id}/surface"));
        let mut out = vec![Outgoing {
            sop_class_uid: ENCAPSULATED_STL.into(),
            sop_instance_uid: stl_uid.clone(),
            bytes: encapsulated_stl(&surface, &stl, "Morphed FE mesh, outer surface", &stl_uid)
                .map_err(fail)?,
        }];
        let shots = series_of("preview-series", SERIES_NUMBERS.1, "atlasmorph previews");
        for (n, p) in previews.iter().enumerate() {
            let img = image::open(p).map_err(fail)?.to_rgb8();
            let (w, h) =
                (u16::try_from(img.width()).map_err(fail)?, u16::try_from(img.height()).map_err(fail)?);
            let uid = uid_for(&format!("{export_id}/preview-{n}"));
            out.push(Outgoing {
                sop_class_uid: SECONDARY_CAPTURE.into(),
                sop_instance_uid: uid.clone(),
                bytes: secondary_capture(&shots, img.as_raw(), (w, h), (n + 1) as u32, &uid).map_err(fail)?,
            });
        }
        Ok((arrival.study_instance_uid.clone(), out))
    })
    .await
    .map_err(fail)?
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn back_off_doubles_up_to_its_ceiling() {
        assert_eq!(backoff_ms(1), 2_000);
        assert_eq!(backoff_ms(2), 4_000);
        assert_eq!(backoff_ms(5), 32_000);
        assert_eq!(backoff_ms(40), MAX_BACKOFF_MS);
    }
}
