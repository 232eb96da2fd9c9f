//! The start-up sweep: a process that starts removes what crashes left behind — entries of the
//! scratch folder (`tmp/`: spooled uploads, job work folders) and blobs that no row points at (a
//! crash between a blob's put and its row's commit, a volume whose row was deleted before its
//! files, the results of an attempt that did not end as the job's succeeded attempt), and then
//! blob folders left empty.
//!
//! Only what was last changed before `process start − sweep_min_age_seconds` is removed, never a
//! blob a row points at, and never the work folder of a job that is running in that attempt:
//! - blobs are listed *before* the rows are read, so a blob put after the listing is not seen,
//!   and a blob put (and stamped, see [`super::store::blob`]) after the cut-off is kept even if
//!   its row commits after the read;
//! - the minimum age (default 600 s) covers the work of other processes sharing the folders
//!   (several API pods or workers): an upload still being decoded, a put whose row has not
//!   committed yet.
//!
//! What the sweep does not recognise (other top-level folders, other key shapes) it leaves alone.
//! If the job store holds no row at all while the blob folder holds files, it removes nothing
//! (the data of another store, e.g. after switching `database_url`).

use std::path::Path;
use std::time::{Duration, SystemTime};

use super::store::{BlobEntry, BlobReferences, JobState, StoreError};
use super::AppState;

/// What a sweep removed.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct SweepReport {
    /// Entries of the scratch folder (files or whole folders).
    pub tmp_entries: u64,
    /// Blobs no row points at.
    pub blobs: u64,
    /// Bytes of those blobs.
    pub blob_bytes: u64,
    /// Empty blob folders (left by a crash between a put's folder and its file).
    pub folders: u64,
}

/// Whether no volume, job or uploaded (not built-in) atlas exists.
fn holds_nothing(refs: &BlobReferences) -> bool {
    refs.volume_keys.is_empty()
        && refs.jobs.is_empty()
        && refs.atlas_prefixes.iter().all(|p| p.starts_with("atlases/builtin/"))
}

/// Whether a blob key is one the rows do not point at. Keys of shapes the service does not write
/// are never orphans.
pub fn is_orphan(refs: &BlobReferences, key: &str) -> bool {
    let parts: Vec<&str> = key.split('/').collect();
    match parts.as_slice() {
        ["volumes", _, ..] => !refs.volume_keys.contains(key),
        ["atlases", dir, id, _file] => !refs.atlas_prefixes.contains(&format!("atlases/{dir}/{id}")),
        ["results", job, rest @ ..] if !rest.is_empty() => match refs.jobs.get(*job) {
            None => true,
            // Running or waiting to run again: every attempt's folder may still be in use.
            Some((JobState::Queued | JobState::Running, _)) => false,
            // Downloads serve the succeeded attempt's folder (or, for jobs stored before
            // attempt-scoped results, files directly under the job).
            Some((JobState::Succeeded, attempts)) => match rest {
                [folder, _, ..] => match folder.strip_prefix('a').and_then(|n| n.parse::<u64>().ok()) {
                    Some(n) => n != *attempts,
                    None => false,
                },
                _ => false,
            },
            // Failed or cancelled: no result of it is served.
            Some(_) => true,
        },
        _ => false,
    }
}

/// The newest modification time of a file or of anything in a folder.
fn newest(path: &Path) -> std::io::Result<SystemTime> {
    let meta = std::fs::symlink_metadata(path)?;
    let mut t = meta.modified()?;
    if meta.is_dir() {
        for e in std::fs::read_dir(path)? {
            t = t.max(newest(&e?.path())?);
        }
    }
    Ok(t)
}

/// `job-{id}-{attempt}`: the work folder of a job attempt.
fn job_work_folder(name: &str) -> Option<(&str, u64)> {
    let rest = name.strip_prefix("job-")?;
    let (id, attempt) = rest.rsplit_once('-')?;
    Some((id, attempt.parse().ok()?))
}

/// Remove the scratch entries older than `cutoff` that no running attempt uses.
fn sweep_tmp(dir: &Path, cutoff: SystemTime, refs: &BlobReferences) -> u64 {
    let Ok(entries) = std::fs::read_dir(dir) else { return 0 };
    let mut removed = 0;
    for e in entries.flatten() {
        let path = e.path();
        let name = e.file_name().to_string_lossy().into_owned();
        if let Some((id, attempt)) = job_work_folder(&name) {
            if refs.jobs.get(id) == Some(&(JobState::Running, attempt)) {
                continue;
            }
        }
        match newest(&path) {
            Ok(t) if t < cutoff => {}
            _ => continue,
        }
        let gone = if path.is_dir() { std::fs::remove_dir_all(&path) } else { std::fs::remove_file(&path) };
        match gone {
            Ok(()) => removed += 1,
            Err(e) => tracing::warn!(entry = %name, error = %e, "start-up sweep: scratch entry not removed"),
        }
    }
    removed
}

/// Sweep the stores of `state` for a process that started at `started`.
pub async fn startup_sweep(state: &AppState, started: SystemTime) -> Result<SweepReport, StoreError> {
    let min_age = Duration::from_secs(state.config.sweep_min_age_seconds);
    let cutoff = started.checked_sub(min_age).unwrap_or(SystemTime::UNIX_EPOCH);
    // Listed first, then the rows (see the module comment).
    let blobs: Vec<BlobEntry> = state.blobs.list().await?;
    let refs = state.repo.blob_references().await?;
    let mut report = SweepReport::default();
    let orphans: Vec<&BlobEntry> =
        blobs.iter().filter(|b| b.modified < cutoff && is_orphan(&refs, &b.key)).collect();
    if holds_nothing(&refs) && !orphans.is_empty() {
        tracing::warn!(
            blobs = orphans.len(),
            "start-up sweep skipped: the job store holds no rows but the blob folder holds files \
             (another store's data?)"
        );
    } else {
        for b in orphans {
            state.blobs.delete(&b.key).await?;
            report.blobs += 1;
            report.blob_bytes += b.len;
        }
    }
    report.folders = state.blobs.prune_empty_folders(cutoff).await?;
    let scratch = state.blobs.scratch();
    report.tmp_entries =
        tokio::task::spawn_blocking(move || sweep_tmp(&scratch, cutoff, &refs)).await.unwrap_or(0);
    tracing::info!(
        tmp_entries = report.tmp_entries,
        blobs = report.blobs,
        blob_bytes = report.blob_bytes,
        folders = report.folders,
        "start-up sweep done"
    );
    Ok(report)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn refs() -> BlobReferences {
        BlobReferences {
            volume_keys: ["volumes/vol_1/image.nii.gz".to_string()].into(),
            atlas_prefixes: ["atlases/builtin/demo-tongue".to_string(), "atlases/h_a/atl_1".to_string()]
                .into(),
            jobs: [
                ("job_ok".to_string(), (JobState::Succeeded, 2)),
                ("job_run".to_string(), (JobState::Running, 1)),
                ("job_bad".to_string(), (JobState::Failed, 3)),
            ]
            .into(),
        }
    }

    #[test]
    fn only_keys_no_row_points_at_are_orphans() {
        let r = refs();
        for kept in [
            "volumes/vol_1/image.nii.gz",
            "atlases/builtin/demo-tongue/image.nii",
            "atlases/h_a/atl_1/mesh.json",
            "results/job_ok/a2/mesh.vtk",
            "results/job_ok/a2/mesh.vtu",
            "results/job_ok/mesh.vtk",
            "results/job_run/a1/mesh.vtk",
            "results/job_run/a7/mesh.vtk",
            "other/anything",
            "volumes",
            "atlases/h_a/atl_1/deeper/file",
        ] {
            assert!(!is_orphan(&r, kept), "{kept}");
        }
        for orphan in [
            "volumes/vol_2/image.nii.gz",
            "volumes/vol_1/image.nii",
            "atlases/h_a/atl_2/image.nii",
            "results/job_ok/a1/mesh.vtk",
            "results/job_ok/a3/quality.json",
            "results/job_gone/a1/mesh.vtk",
            "results/job_bad/a3/mesh.vtk",
        ] {
            assert!(is_orphan(&r, orphan), "{orphan}");
        }
        assert!(!holds_nothing(&r));
        assert!(holds_nothing(&BlobReferences {
            atlas_prefixes: ["atlases/builtin/demo-tongue".to_string()].into(),
            ..Default::default()
        }));
    }

    #[test]
    fn job_work_folders_are_recognised() {
        assert_eq!(job_work_folder("job-job_abc-2"), Some(("job_abc", 2)));
        assert_eq!(job_work_folder("job-x-y"), None);
        assert_eq!(job_work_folder("3f2a9c"), None);
    }

    #[test]
    fn the_scratch_sweep_keeps_new_entries_and_running_attempts() {
        let dir = std::env::temp_dir().join(format!("atlasmorph-sweep-{}", uuid::Uuid::new_v4().simple()));
        for d in ["old-upload", "new-upload", "job-job_run-1", "job-job_run-0"] {
            std::fs::create_dir_all(dir.join(d)).unwrap();
            std::fs::write(dir.join(d).join("part"), b"x").unwrap();
        }
        std::fs::write(dir.join("stray"), b"x").unwrap();
        // Everything is new; the cut-off is after all but "new-upload"'s part.
        let cutoff = SystemTime::now() + Duration::from_secs(60);
        let late = std::fs::File::options().write(true).open(dir.join("new-upload/part")).unwrap();
        late.set_modified(cutoff + Duration::from_secs(1)).unwrap();
        assert_eq!(sweep_tmp(&dir, cutoff, &refs()), 3);
        let mut left: Vec<String> =
            std::fs::read_dir(&dir).unwrap().map(|e| e.unwrap().file_name().into_string().unwrap()).collect();
        left.sort();
        assert_eq!(left, ["job-job_run-1", "new-upload"]);
        let _ = std::fs::remove_dir_all(dir);
    }
}
