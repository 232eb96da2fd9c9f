//! The crash test (issue 10, item 6): the server is killed (`kill -9`) at every step of storing a
//! job's results — each file's fsync, rename and folder fsync, before and after the `succeeded`
//! update — and restarted. No job is ever `succeeded` with a missing or short result file: after
//! each restart the interrupted job runs again and succeeds, and every file of the attempt its row
//! names is complete (it parses to the end) and is what the download serves. A last restart's
//! start-up sweep leaves only that attempt's folder.
//!
//! The `stall_at:STEP` failpoint (debug builds only) stops the storing task at the step and logs
//! `failpoint reached: STEP`; the test then kills the process. It stops attempt 1 only (`/a1` in
//! the step), so the attempt after the restart runs through. Each server also finishes the job the
//! previous one was killed in (two workers, 2 s leases).

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use serde_json::Value;

use crate::helpers::*;
use atlasmorph::service::jobs::RESULT_FILES;

/// The result files of an attempt folder, in the order they are stored.
fn files_of(folder: &Path) -> Vec<String> {
    RESULT_FILES.iter().filter(|f| folder.join(f).exists()).map(|f| f.to_string()).collect()
}

/// Whether a result file is complete: it parses to its end.
fn complete(path: &Path) -> Result<(), String> {
    let name = path.file_name().unwrap().to_string_lossy().into_owned();
    let bytes = std::fs::read(path).map_err(|e| format!("{name}: {e}"))?;
    if name.ends_with(".json") {
        serde_json::from_slice::<Value>(&bytes).map(|_| ()).map_err(|e| format!("{name}: {e}"))
    } else if name.ends_with(".nii.gz") {
        atlasmorph::io::nifti::read_nifti(path).map(|_| ()).map_err(|e| format!("{name}: {e}"))
    } else if name.ends_with(".png") {
        // The IEND chunk (length 0, type, CRC) ends every PNG.
        let iend = [0, 0, 0, 0, b'I', b'E', b'N', b'D', 0xAE, 0x42, 0x60, 0x82];
        bytes.ends_with(&iend).then_some(()).ok_or_else(|| format!("{name}: no IEND at the end"))
    } else {
        let opts = atlasmorph::io::mesh_formats::ReadOptions::default();
        let m = atlasmorph::io::mesh_formats::read_mesh(path, &opts).map_err(|e| format!("{name}: {e}"))?;
        (!m.cells.is_empty()).then_some(()).ok_or_else(|| format!("{name}: no cells"))
    }
}

/// A job that ended: it succeeded, and every file of the reference set is complete in the folder
/// of the attempt its row names, and served.
async fn check(app: &TestApp, job: &Value, expected: &[String], step: &str) {
    let id = job["id"].as_str().unwrap();
    assert_eq!(job["state"], "succeeded", "after a kill at {step}: {job}");
    let attempt = job["attempts"].as_u64().unwrap();
    let folder = app.dir.join(format!("blobs/results/{id}/a{attempt}"));
    assert_eq!(files_of(&folder), expected, "after a kill at {step}: the files of {}", folder.display());
    for f in expected {
        if let Err(e) = complete(&folder.join(f)) {
            panic!("after a kill at {step}: {} is short: {e}", folder.display());
        }
    }
    let served = app.get(&format!("/v1/jobs/{id}/mesh")).await;
    assert_eq!(served.status(), 200, "after a kill at {step}");
    assert_eq!(served.bytes().await.unwrap().as_ref(), std::fs::read(folder.join("mesh.vtk")).unwrap());
}

/// Wait until the log says the job reached `step`.
async fn wait_for_step(log: &Path, point: &str) {
    let want = format!("failpoint reached: {point}");
    let t = Instant::now();
    while !std::fs::read_to_string(log).unwrap_or_default().contains(&want) {
        assert!(t.elapsed() < Duration::from_secs(300), "no '{want}' in {}", log.display());
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

const ENV: [(&str, &str); 3] = [
    ("ATLASMORPH_LEASE_SECONDS", "2"),
    ("ATLASMORPH_WORKERS", "2"),
    ("ATLASMORPH_SWEEP_MIN_AGE_SECONDS", "0"),
];

#[tokio::test]
async fn a_kill_9_at_any_step_of_storing_results_never_leaves_a_succeeded_job_with_a_missing_or_short_file() {
    let dir = fresh_dir("crash");
    let app = spawn_app_with(&dir, &ENV).await;
    let subject = app.upload_nifti(&demo_inputs().join("subject.nii.gz")).await;
    let body = demo_job(&subject);
    // The reference: an uninterrupted job, and the files it stores.
    let (s, job) = app.create_job(&body).await;
    assert_eq!(s, 202, "{job}");
    let id = job["id"].as_str().unwrap().to_string();
    let done = app.wait_state(&id, &["succeeded", "failed"], Duration::from_secs(300)).await;
    let expected = files_of(&dir.join(format!("blobs/results/{id}/a1")));
    assert!(expected.len() >= 8 && expected[0] == "mesh.vtk", "{expected:?}");
    check(&app, &done, &expected, "(no kill)").await;
    drop(app);

    let mut steps = vec![":begin".to_string()];
    for f in &expected {
        for sub in ["synced", "renamed", "done"] {
            steps.push(format!("/{f}:{sub}"));
        }
    }
    steps.push(":stored".into());
    steps.push(":finished".into());

    let log = dir.join("server.log");
    let mut killed: Option<(String, String)> = None;
    let mut jobs = vec![id];
    for step in &steps {
        let fp = format!("stall_at:/a1{step}");
        let mut env = ENV.to_vec();
        env.push(("ATLASMORPH_FAILPOINT", fp.as_str()));
        let app = spawn_app_with(&dir, &env).await;
        let (s, job) = app.create_job(&body).await;
        assert_eq!(s, 202, "{job}");
        let id = job["id"].as_str().unwrap().to_string();
        jobs.push(id.clone());
        // The job the previous server was killed in runs again here and must succeed whole.
        if let Some((prev, at)) = &killed {
            let j =
                app.wait_state(prev, &["succeeded", "failed", "cancelled"], Duration::from_secs(300)).await;
            check(&app, &j, &expected, at).await;
        }
        wait_for_step(&log, &format!("results/{id}/a1{step}")).await;
        // kill -9 (Child::kill sends SIGKILL), at the step.
        drop(app);
        killed = Some((id, step.clone()));
    }
    let app = spawn_app_with(&dir, &ENV).await;
    let (prev, at) = killed.unwrap();
    let j = app.wait_state(&prev, &["succeeded", "failed", "cancelled"], Duration::from_secs(300)).await;
    check(&app, &j, &expected, &at).await;
    drop(app);

    // A last start's sweep leaves only the folder of the attempt each job's row names.
    let app = spawn_app_with(&dir, &ENV).await;
    for id in &jobs {
        let j = app.job(id).await;
        let folders: Vec<PathBuf> = std::fs::read_dir(dir.join(format!("blobs/results/{id}")))
            .unwrap()
            .map(|e| e.unwrap().path())
            .collect();
        let want = dir.join(format!("blobs/results/{id}/a{}", j["attempts"]));
        assert_eq!(folders, [want], "{j}");
    }
}
