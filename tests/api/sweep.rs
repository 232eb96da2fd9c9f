//! The start-up sweep (issue 10, item 6): a restarted server removes scratch entries and blobs no
//! row points at that were last changed before its start less `sweep_min_age_seconds`, and keeps
//! every referenced blob however old, anything newer, and keys it does not recognise.

use std::path::Path;
use std::time::{Duration, SystemTime};

use crate::helpers::*;

const HOUR: Duration = Duration::from_secs(3600);

/// Write `path` (and its folders) with modification time `age` ago.
fn plant(path: &Path, age: Duration) {
    std::fs::create_dir_all(path.parent().unwrap()).unwrap();
    std::fs::write(path, b"leftover").unwrap();
    age_tree(path, age);
}

/// Set the modification time of a file, or of a folder and everything in it, to `age` ago.
fn age_tree(path: &Path, age: Duration) {
    if path.is_dir() {
        for e in std::fs::read_dir(path).unwrap() {
            age_tree(&e.unwrap().path(), age);
        }
    }
    let f = std::fs::File::open(path).unwrap();
    f.set_modified(SystemTime::now() - age).unwrap();
}

#[tokio::test]
async fn a_restart_sweeps_old_unreferenced_files_and_keeps_referenced_ones() {
    let dir = fresh_dir("sweep");
    let app = spawn_app_with(&dir, &[]).await;
    let subject = app.upload_nifti(&demo_inputs().join("subject.nii.gz")).await;
    let (s, job) = app.create_job(&demo_job(&subject)).await;
    assert_eq!(s, 202, "{job}");
    let id = job["id"].as_str().unwrap().to_string();
    let done = app.wait_state(&id, &["succeeded", "failed"], Duration::from_secs(300)).await;
    assert_eq!((done["state"].as_str(), done["attempts"].as_u64()), (Some("succeeded"), Some(1)), "{done}");
    let mesh = app.get(&format!("/v1/jobs/{id}/mesh")).await.bytes().await.unwrap();
    drop(app);

    // Everything the rows point at is made two hours old: references, not age, keep it.
    let blobs = dir.join("blobs");
    let referenced = app_files(&dir);
    age_tree(&blobs, 2 * HOUR);
    let tmp = dir.join("tmp");
    let gone = [
        tmp.join("old-upload/part-000001"),
        blobs.join("volumes/vol_orphan/image.nii.gz"),
        blobs.join(format!("results/{id}/a9/mesh.vtk")),
        blobs.join("results/job_gone/a1/quality.json"),
        blobs.join("atlases/local/atl_gone/image.nii"),
    ];
    let kept = [
        tmp.join("recent-upload/part-000001"),
        blobs.join("volumes/vol_recent/image.nii.gz"),
        blobs.join("elsewhere/keep.txt"),
    ];
    for p in &gone {
        plant(p, 2 * HOUR);
    }
    plant(&kept[0], Duration::from_secs(300));
    plant(&kept[1], Duration::from_secs(300));
    plant(&kept[2], 2 * HOUR);
    age_tree(&tmp.join("old-upload"), 2 * HOUR);

    let app = spawn_app_with(&dir, &[("ATLASMORPH_SWEEP_MIN_AGE_SECONDS", "3600")]).await;
    for p in &gone {
        assert!(!p.exists(), "{} was not swept", p.display());
    }
    for p in kept.iter().chain(&referenced) {
        assert!(p.exists(), "{} was swept", p.display());
    }
    // Folders left empty went with their files.
    for p in ["volumes/vol_orphan", "results/job_gone", "atlases/local/atl_gone", &format!("results/{id}/a9")]
    {
        assert!(!blobs.join(p).exists(), "{p} is still there");
    }
    assert!(!tmp.join("old-upload").exists());
    let log = std::fs::read_to_string(dir.join("server.log")).unwrap();
    assert!(log.contains("tmp_entries=1 blobs=4"), "no sweep report in {}", dir.join("server.log").display());

    // The job's results and the volume still serve.
    let again = app.get(&format!("/v1/jobs/{id}/mesh")).await;
    assert_eq!(again.status(), 200);
    assert_eq!(again.bytes().await.unwrap(), mesh);
    let (s, job) = app.create_job(&demo_job(&subject)).await;
    assert_eq!(s, 202, "{job}");
}

/// Every file under `blobs/` (what the rows of a fresh store with one job point at).
fn app_files(dir: &Path) -> Vec<std::path::PathBuf> {
    fn walk(d: &Path, out: &mut Vec<std::path::PathBuf>) {
        for e in std::fs::read_dir(d).unwrap().flatten() {
            let p = e.path();
            if p.is_dir() {
                walk(&p, out);
            } else {
                out.push(p);
            }
        }
    }
    let mut out = Vec::new();
    walk(&dir.join("blobs"), &mut out);
    assert!(out.len() > 5, "{out:?}");
    out
}
