//! Durability (issue 10, item 6): results are stored per attempt, and only the current lease
//! holder's completion counts, so a worker that lost its lease neither overwrites the new owner's
//! results nor completes the job.

use std::time::{Duration, Instant};

use serde_json::json;

use crate::helpers::*;
use atlasmorph::service::store::sql::SqlRepo;
use atlasmorph::service::store::{Finish, JobRecord, JobState, Priority, Repo};

fn queued_job(id: &str) -> JobRecord {
    queued_record(id, "t", Priority::Interactive, 1000)
}

#[tokio::test]
async fn only_the_current_lease_holder_can_complete_a_job() {
    let dir = fresh_dir("lease-holder");
    let repo = SqlRepo::connect(&format!("sqlite://{}?mode=rwc", dir.join("s.db").display())).await.unwrap();
    repo.insert_job(&queued_job("job_1"), 10).await.unwrap();
    let first = repo.claim("w/claim-1", 10_000, 1_000).await.unwrap().unwrap();
    assert_eq!(first.attempts, 1);
    // The lease runs out; another claim takes the job as attempt 2.
    let second = repo.claim("w/claim-2", 12_000, 60_000).await.unwrap().unwrap();
    assert_eq!((second.id.as_str(), second.attempts), ("job_1", 2));
    let done = Finish::Succeeded(json!({"by": "attempt 1"}));
    assert!(
        !repo.finish("job_1", "w/claim-1", &done, 13_000).await.unwrap(),
        "a lost lease completed the job"
    );
    let j = repo.job("t", "job_1").await.unwrap().unwrap();
    assert_eq!((j.state, j.lease_owner.as_deref()), (JobState::Running, Some("w/claim-2")));
    let done = Finish::Succeeded(json!({"by": "attempt 2"}));
    assert!(repo.finish("job_1", "w/claim-2", &done, 14_000).await.unwrap());
    let j = repo.job("t", "job_1").await.unwrap().unwrap();
    assert_eq!((j.state, j.attempts), (JobState::Succeeded, 2));
    assert_eq!(j.summary.unwrap()["by"], "attempt 2");
}

#[tokio::test]
async fn a_worker_that_lost_its_lease_leaves_the_new_owners_results_alone() {
    let dir = fresh_dir("lease-loss");
    // Attempt 1 sends no heartbeats for 4 s: its 2 s lease expires and the second worker runs the
    // job as attempt 2 while attempt 1 carries on and tries to store its results.
    let app = spawn_app_with(
        &dir,
        &[
            ("ATLASMORPH_FAILPOINT", "lose_lease"),
            ("ATLASMORPH_LEASE_SECONDS", "2"),
            // No polling to speak of: the second worker wakes when attempt 1's lease runs out.
            ("ATLASMORPH_WORKER_POLL_MS", "60000"),
            ("ATLASMORPH_WORKERS", "2"),
        ],
    )
    .await;
    let subject = app.upload_nifti(&demo_inputs().join("subject.nii.gz")).await;
    let (status, job) = app.create_job(&demo_job(&subject)).await;
    assert_eq!(status, 202, "{job}");
    let id = job["id"].as_str().unwrap().to_string();
    let done = app.wait_state(&id, &["succeeded", "failed", "cancelled"], Duration::from_secs(300)).await;
    assert_eq!((done["state"].as_str(), done["attempts"].as_u64()), (Some("succeeded"), Some(2)), "{done}");

    // Wait for attempt 1 to end: its completion is refused and its own results removed.
    let results = dir.join("blobs/results").join(&id);
    let log = dir.join("server.log");
    let t = Instant::now();
    loop {
        let text = std::fs::read_to_string(&log).unwrap_or_default();
        if text.contains("lease lost before the end was recorded") && !results.join("a1").exists() {
            break;
        }
        assert!(t.elapsed() < Duration::from_secs(300), "attempt 1 never ended; see {}", log.display());
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
    let folders: Vec<String> = std::fs::read_dir(&results)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    assert_eq!(folders, ["a2"], "result folders of job {id}");
    let served = app.get(&format!("/v1/jobs/{id}/mesh")).await;
    assert_eq!(served.status(), 200);
    let served = served.bytes().await.unwrap();
    assert_eq!(served.as_ref(), std::fs::read(results.join("a2/mesh.vtk")).unwrap().as_slice());
}
