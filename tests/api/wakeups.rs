//! Waking idle workers (issue 10, item 5): a queued job is claimed at once, not at the next poll —
//! in the same process on SQLite, in a separate `worker` process on PostgreSQL (LISTEN/NOTIFY) —
//! and a retry is claimed when its back-off ends; on PostgreSQL an API process's event stream
//! follows a separate worker's changes. Every process here polls every 60 s (`worker_poll_ms`,
//! `sse_poll_ms`) and every wait allows 20 s, so only a wake-up can meet it.

use std::path::Path;
use std::time::{Duration, Instant};

use serde_json::Value;

use crate::helpers::*;
use crate::postgres::fresh_database;

/// The fallback poll of every worker here.
const POLL_MS: &str = "60000";

/// How long a claim may take: well under [`POLL_MS`].
const CLAIM_WITHIN: Duration = Duration::from_secs(20);

/// The line a worker logs each time it runs out of jobs.
const IDLE: &str = "worker idle, waiting for a job";

/// Wait until the log holds `n` lines containing `needle`.
async fn wait_log_count(path: &Path, needle: &str, n: usize) {
    let t = Instant::now();
    loop {
        let text = std::fs::read_to_string(path).unwrap_or_default();
        if text.lines().filter(|l| l.contains(needle)).count() >= n {
            return;
        }
        assert!(t.elapsed() < Duration::from_secs(120), "no {n} × {needle:?} in {}:\n{text}", path.display());
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

/// Poll the job until `pred` holds (at most `timeout`).
async fn wait_job(
    app: &TestApp,
    id: &str,
    timeout: Duration,
    what: &str,
    pred: impl Fn(&Value) -> bool,
) -> Value {
    let t = Instant::now();
    loop {
        let j = app.job(id).await;
        if pred(&j) {
            return j;
        }
        assert!(t.elapsed() < timeout, "job {id}: not {what} within {timeout:?}: {j}");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

fn claimed(j: &Value) -> bool {
    j["state"] != "queued"
}

#[tokio::test]
async fn a_job_posted_to_the_api_wakes_a_separate_worker_process_on_postgres() {
    let url = fresh_database().await;
    let dir = fresh_dir("wake-pg");
    let app = spawn_app_with(
        &dir,
        &[
            ("ATLASMORPH_DATABASE_URL", url.as_str()),
            ("ATLASMORPH_WORKERS", "0"),
            ("ATLASMORPH_SSE_POLL_MS", POLL_MS),
        ],
    )
    .await;
    let s = app.upload_nifti(&demo_inputs().join("subject.nii.gz")).await;
    let log = dir.join("worker.log");
    let mut worker = std::process::Command::new(env!("CARGO_BIN_EXE_atlasmorph"))
        .args(["worker", "--threads", "2", "--data-dir"])
        .arg(&dir)
        .env("ATLASMORPH_DATABASE_URL", &url)
        .env("ATLASMORPH_WORKER_POLL_MS", POLL_MS)
        .env("RUST_LOG", "info,sqlx=warn")
        .stdout(std::process::Stdio::null())
        .stderr(std::fs::File::create(&log).unwrap())
        .spawn()
        .unwrap();
    // Two jobs, each posted while the worker waits (it logged going idle).
    for round in 1..=2 {
        wait_log_count(&log, IDLE, round).await;
        let (status, job) = app.create_job(&demo_job(&s)).await;
        assert_eq!(status, 202, "{job}");
        let id = job["id"].as_str().unwrap();
        let events = app.get(&format!("/v1/jobs/{id}/events")).await;
        assert_eq!(events.status(), 200);
        let events = tokio::spawn(events.text());
        wait_job(&app, id, CLAIM_WITHIN, "claimed", claimed).await;
        let done = app.wait_state(id, &["succeeded", "failed"], Duration::from_secs(300)).await;
        assert_eq!(done["state"], "succeeded", "{done}");
        // The API's stream saw the worker's changes as they happened and ended with the job.
        let text = tokio::time::timeout(CLAIM_WITHIN, events)
            .await
            .expect("the event stream did not end with its job")
            .unwrap()
            .unwrap();
        let states: Vec<&str> = text
            .lines()
            .filter_map(|l| l.strip_prefix("data: "))
            .filter_map(|d| d.split("\"state\":\"").nth(1)?.split('"').next())
            .collect();
        // (The first event may already be `running`: the worker can claim before the stream's
        // first read.)
        assert!(matches!(states.first(), Some(&"queued" | &"running")), "{text}");
        assert_eq!(states.last(), Some(&"succeeded"), "{text}");
        assert!(states.contains(&"running"), "no running event: {text}");
        assert!(!text.contains("event: end"), "the stream ended early: {text}");
        let text = std::fs::read_to_string(&log).unwrap();
        assert!(
            text.lines().any(|l| l.contains("job started") && l.contains(id)),
            "the worker did not run it: {text}"
        );
    }
    worker.kill().unwrap();
    worker.wait().unwrap();
    let text = std::fs::read_to_string(&log).unwrap();
    assert!(text.contains("listening for queued jobs"), "{text}");
    let server = std::fs::read_to_string(dir.join("server.log")).unwrap();
    assert!(!server.contains("job started"), "the API process ran a job: {server}");
}

#[tokio::test]
async fn a_queued_job_and_its_retry_wake_the_worker_on_sqlite() {
    let dir = fresh_dir("wake-sqlite");
    // Attempt 1 fails transiently: the retry is due 2 s later (the back-off), not at the poll.
    let app = spawn_app_with(
        &dir,
        &[("ATLASMORPH_WORKER_POLL_MS", POLL_MS), ("ATLASMORPH_FAILPOINT", "transient_once")],
    )
    .await;
    let s = app.upload_nifti(&demo_inputs().join("subject.nii.gz")).await;
    let log = dir.join("server.log");
    wait_log_count(&log, IDLE, 1).await;
    let (status, job) = app.create_job(&demo_job(&s)).await;
    assert_eq!(status, 202, "{job}");
    let id = job["id"].as_str().unwrap();
    // Attempt 1 runs for milliseconds: seen as its attempt count (queued again, with its error).
    wait_job(&app, id, CLAIM_WITHIN, "claimed", |j| j["attempts"].as_u64() >= Some(1)).await;
    let second =
        wait_job(&app, id, CLAIM_WITHIN, "claimed again", |j| j["attempts"] == 2 && claimed(j)).await;
    assert_ne!(second["state"], "failed", "{second}");
    let done = app.wait_state(id, &["succeeded", "failed"], Duration::from_secs(300)).await;
    assert_eq!((done["state"].as_str(), done["attempts"].as_u64()), (Some("succeeded"), Some(2)), "{done}");
}
