//! The worker's job memory budget (issue 10, item 2): a job reserves its estimate before it runs,
//! jobs that do not fit what is free wait, and a job larger than the whole budget fails.

use std::time::Duration;

use serde_json::Value;

use crate::helpers::*;

/// Queue `n` quick demo jobs on a server without workers in `dir`; their ids and one job's
/// estimated memory (bytes; every one has the same).
async fn queue_jobs(dir: &std::path::Path, n: usize) -> (Vec<String>, u64) {
    let app = spawn_app_with(dir, &[("ATLASMORPH_WORKERS", "0")]).await;
    let s = app.upload_nifti(&demo_inputs().join("subject.nii.gz")).await;
    let mut ids = Vec::new();
    let mut bytes = Vec::new();
    for _ in 0..n {
        let (status, job) = app.create_job(&demo_job(&s)).await;
        assert_eq!(status, 202, "{job}");
        ids.push(job["id"].as_str().unwrap().to_string());
        bytes.push(job["estimate"]["memory_bytes"].as_u64().unwrap());
    }
    assert!(bytes.iter().all(|&b| b == bytes[0] && b > 0), "{bytes:?}");
    (ids, bytes[0])
}

/// Run the queued jobs of `dir` on a server of 2 workers with a job budget of `budget` bytes, each
/// job held 1.5 s before it computes; the jobs when all have ended.
async fn run_with_budget(dir: &std::path::Path, ids: &[String], budget: u64) -> Vec<Value> {
    let budget = budget.to_string();
    let env = [
        ("ATLASMORPH_WORKERS", "2"),
        ("ATLASMORPH_JOB_MEMORY_BUDGET_BYTES", budget.as_str()),
        ("ATLASMORPH_FAILPOINT", "delay_ms:1500"),
    ];
    let app = spawn_app_with(dir, &env).await;
    let mut done = Vec::new();
    for id in ids {
        done.push(app.wait_state(id, &["succeeded", "failed", "cancelled"], Duration::from_secs(240)).await);
    }
    done
}

/// (started, finished) of a job, RFC 3339 strings with milliseconds (they sort as times).
fn span(j: &Value) -> (String, String) {
    (j["started_at"].as_str().unwrap().to_string(), j["finished_at"].as_str().unwrap().to_string())
}

#[tokio::test]
async fn a_worker_budget_smaller_than_two_jobs_runs_them_one_after_another() {
    let dir = fresh_dir("budget-serial");
    let (ids, bytes) = queue_jobs(&dir, 2).await;
    // Room for one and a half jobs: the second waits for the first's reservation.
    let done = run_with_budget(&dir, &ids, bytes + bytes / 2).await;
    for j in &done {
        assert_eq!(j["state"], "succeeded", "{j}");
    }
    let (a, b) = (span(&done[0]), span(&done[1]));
    let (first, second) = if a.0 <= b.0 { (a, b) } else { (b, a) };
    assert!(
        second.0 >= first.1,
        "the second job started at {} before the first ended at {}",
        second.0,
        first.1
    );

    // Room for both (two workers): they run at the same time.
    let dir = fresh_dir("budget-parallel");
    let (ids, bytes) = queue_jobs(&dir, 2).await;
    let done = run_with_budget(&dir, &ids, 2 * bytes + (4 << 20)).await;
    let (a, b) = (span(&done[0]), span(&done[1]));
    assert!(a.0 < b.1 && b.0 < a.1, "with room for both they did not overlap: {a:?} {b:?}");
}

#[tokio::test]
async fn a_job_larger_than_the_whole_worker_budget_fails_saying_so() {
    let dir = fresh_dir("budget-over");
    let (ids, bytes) = queue_jobs(&dir, 1).await;
    let done = run_with_budget(&dir, &ids, bytes / 2).await;
    let j = &done[0];
    assert_eq!(
        (j["state"].as_str(), j["error"]["code"].as_str()),
        (Some("failed"), Some("over_worker_budget")),
        "{j}"
    );
    assert!(j["error"]["message"].as_str().unwrap().contains("job_memory_budget_bytes"), "{j}");
    assert_eq!(j["attempts"], 1, "{j}");
}

/// A queued job estimated at `mib` MiB (0: stored without an estimate).
fn estimated(id: &str, created_ms: i64, mib: u64) -> atlasmorph::service::store::JobRecord {
    let mut j = queued_record(id, "t", atlasmorph::service::store::Priority::Interactive, created_ms);
    j.estimate.memory_bytes = mib << 20;
    j
}

async fn claims_pass_over_jobs_that_do_not_fit(url: &str) {
    use atlasmorph::service::store::{sql::SqlRepo, MemoryFit, Repo};
    let repo = SqlRepo::connect(url).await.unwrap();
    for (id, at, mib) in [("big", 1000, 600), ("small", 2000, 100), ("unknown", 3000, 0)] {
        repo.insert_job(&estimated(id, at, mib), 1000).await.unwrap();
    }
    // 200 MiB free; a job without an estimate counts as 500 MiB: only "small" fits, though
    // "big" is older.
    let fit = MemoryFit { free_bytes: 200 << 20, unknown_bytes: 500 << 20 };
    let claimed = repo.claim_fitting("w", 10_000, 60_000, fit, true).await.unwrap().job.unwrap();
    assert_eq!((claimed.id.as_str(), claimed.estimate.memory_bytes), ("small", 100 << 20), "({url})");
    assert!(repo.claim_fitting("w", 10_000, 60_000, fit, true).await.unwrap().job.is_none(), "({url})");
    // With 550 MiB free the job without an estimate fits (500 MiB), "big" still does not.
    let fit = MemoryFit { free_bytes: 550 << 20, ..fit };
    assert_eq!(repo.claim_fitting("w", 10_000, 60_000, fit, true).await.unwrap().job.unwrap().id, "unknown");
    assert_eq!(repo.claim("w", 10_000, 60_000).await.unwrap().unwrap().id, "big", "({url})");
}

#[tokio::test]
async fn claims_pass_over_jobs_that_do_not_fit_on_sqlite() {
    let dir = fresh_dir("fit-sqlite");
    claims_pass_over_jobs_that_do_not_fit(&format!("sqlite://{}?mode=rwc", dir.join("q.db").display())).await;
}

#[tokio::test]
async fn claims_pass_over_jobs_that_do_not_fit_on_postgres() {
    claims_pass_over_jobs_that_do_not_fit(&crate::postgres::fresh_database().await).await;
}
