//! The PostgreSQL job store (127.0.0.1:5432, trust auth; `.ci/run` starts it): the whole job flow
//! on it, and concurrent claims that never hand one job to two workers (`FOR UPDATE SKIP LOCKED`).

use std::time::Duration;

use serde_json::json;

use crate::helpers::*;
use atlasmorph::service::store::sql::SqlRepo;
use atlasmorph::service::store::{JobRecord, JobState, Priority, Repo};

#[path = "../support/fresh_database.rs"]
mod support;
pub use support::fresh_database;

fn job(i: usize) -> JobRecord {
    let priority = if i % 2 == 0 { Priority::Batch } else { Priority::Interactive };
    queued_record(&format!("job_{i:04}"), "t", priority, 1000 + i as i64)
}

async fn concurrent_claims(url: &str) {
    let repo = std::sync::Arc::new(SqlRepo::connect(url).await.unwrap());
    for i in 0..40 {
        repo.insert_job(&job(i), 1000).await.unwrap();
    }
    let mut handles = Vec::new();
    for w in 0..4 {
        let repo = repo.clone();
        handles.push(tokio::spawn(async move {
            let mut got = Vec::new();
            while let Some(j) = repo.claim(&format!("w{w}"), 10_000, 60_000).await.unwrap() {
                got.push(j.id);
            }
            got
        }));
    }
    let mut all = Vec::new();
    for h in handles {
        let got = h.await.unwrap();
        // Each worker's claims follow the queue order: interactive (odd) jobs before batch (even)
        // ones, older first. A job a worker skipped because another held its row lock was claimed
        // by that other worker, so no later claim of this worker can be ahead of an earlier one.
        let keys: Vec<(bool, usize)> = got
            .iter()
            .map(|id| {
                let i: usize = id.strip_prefix("job_").unwrap().parse().unwrap();
                (i % 2 == 0, i)
            })
            .collect();
        assert!(
            keys.windows(2).all(|w| w[0] < w[1]),
            "a worker's claims are out of queue order: {got:?} ({url})"
        );
        all.extend(got);
    }
    let n = all.len();
    all.sort();
    all.dedup();
    assert_eq!((n, all.len()), (40, 40), "a job was claimed twice or not at all ({url})");
    let counts = repo.job_counts().await.unwrap();
    assert!(counts.contains(&(JobState::Running, 40)), "{counts:?}");
}

#[tokio::test]
async fn concurrent_claims_on_postgres_and_sqlite() {
    concurrent_claims(&fresh_database().await).await;
    let dir = fresh_dir("claims");
    concurrent_claims(&format!("sqlite://{}?mode=rwc", dir.join("q.db").display())).await;
}

#[tokio::test]
async fn claims_follow_priority_then_age_and_expired_leases_return() {
    let repo = SqlRepo::connect(&fresh_database().await).await.unwrap();
    for i in 0..4 {
        repo.insert_job(&job(i), 1000).await.unwrap();
    }
    let order: Vec<String> = {
        let mut v = Vec::new();
        while let Some(j) = repo.claim("w", 10_000, 1_000).await.unwrap() {
            v.push(j.id);
            if v.len() == 4 {
                break;
            }
        }
        v
    };
    assert_eq!(order, ["job_0001", "job_0003", "job_0000", "job_0002"]);
    // Leases expired at 11 000: the next claim takes a job again, attempt 2.
    let again = repo.claim("w2", 20_000, 1_000).await.unwrap().unwrap();
    assert_eq!(again.attempts, 2);
    assert!(
        !repo.finish(&again.id, "w", &atlasmorph::service::store::Finish::Cancelled, 20_001).await.unwrap(),
        "an old lease holder ended the job"
    );
}

#[tokio::test]
async fn the_service_runs_a_job_on_postgres() {
    let url = fresh_database().await;
    let dir = fresh_dir("pg");
    let app = spawn_app_with(&dir, &[("ATLASMORPH_DATABASE_URL", url.as_str())]).await;
    let v = app.upload_nifti(&demo_inputs().join("subject.nii.gz")).await;
    let (s, j) = app
        .create_job(
            &json!({"atlas_id": "demo-tongue", "subject_volume_id": v["id"], "params": quick_params()}),
        )
        .await;
    assert_eq!(s, 202, "{j}");
    let done =
        app.wait_state(j["id"].as_str().unwrap(), &["succeeded", "failed"], Duration::from_secs(300)).await;
    assert_eq!(done["state"], "succeeded", "{done}");
    assert!(!dir.join("atlasmorph.db").exists(), "SQLite was used");
}
