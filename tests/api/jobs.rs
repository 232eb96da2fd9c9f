//! The job queue: cancellation, a killed server, panics, transient failures, the queue bound,
//! idempotency.

use std::time::{Duration, Instant};

use serde_json::{json, Value};

use crate::helpers::*;

async fn subject(app: &TestApp) -> Value {
    app.upload_nifti(&demo_inputs().join("subject.nii.gz")).await
}

#[tokio::test]
async fn cancelling_a_running_job_stops_it_and_a_queued_one_at_once() {
    let dir = fresh_dir("cancel");
    let app = spawn_app_with(&dir, &[("ATLASMORPH_FAILPOINT", "delay_ms:60000")]).await;
    let s = subject(&app).await;
    let (_, running) = app.create_job(&demo_job(&s)).await;
    let (_, queued) = app.create_job(&demo_job(&s)).await;
    let rid = running["id"].as_str().unwrap();
    let qid = queued["id"].as_str().unwrap();
    app.wait_state(rid, &["running"], Duration::from_secs(30)).await;

    let r = app.post_json(&format!("/v1/jobs/{qid}/cancel"), &json!({})).await;
    assert_eq!(r.status(), 202);
    let v: Value = r.json().await.unwrap();
    assert_eq!(v["state"], "cancelled");

    let r = app.post_json(&format!("/v1/jobs/{rid}/cancel"), &json!({})).await;
    assert_eq!(r.status(), 202);
    // The job would sleep 60 s: ending well before proves the flag reached it.
    let done = app.wait_state(rid, &["cancelled", "failed", "succeeded"], Duration::from_secs(30)).await;
    assert_eq!(done["state"], "cancelled", "{done}");
    let (s, code) = problem(app.post_json(&format!("/v1/jobs/{rid}/cancel"), &json!({})).await).await;
    assert_eq!((s, code.as_str()), (409, "conflict"));
    let (s, code) = problem(app.get(&format!("/v1/jobs/{rid}/mesh")).await).await;
    assert_eq!((s, code.as_str()), (409, "job_not_finished"));
}

/// The held cycle of [`cancelling_during_registration_stops_within_a_cycle`].
const HELD_CYCLE: u64 = 3;

#[tokio::test]
async fn cancelling_during_registration_stops_within_a_cycle() {
    // One FFD level of many cycles, no refinement: every cycle costs about the same.
    let params = json!({"stages": [{"levels": 1, "cycles": 8, "initial_spacing_mm": 10.0, "refine": {"iterations": 0}}]});
    // A cycle's time, measured: the same job run to its end on a server without the failure point.
    let cycle_s = {
        let app = spawn_app().await;
        let s = subject(&app).await;
        let (_, job) = app
            .create_job(&json!({"atlas_id": "demo-tongue", "subject_volume_id": s["id"], "params": params}))
            .await;
        let id = job["id"].as_str().unwrap();
        let done = app.wait_state(id, &["succeeded", "failed"], Duration::from_secs(240)).await;
        assert_eq!(done["state"], "succeeded", "{done}");
        let reg: Value = app.get(&format!("/v1/jobs/{id}/registration")).await.json().await.unwrap();
        let seconds: Vec<f64> =
            reg["cycles"].as_array().unwrap().iter().map(|c| c["seconds"].as_f64().unwrap()).collect();
        assert_eq!(seconds.len(), 8, "{reg}");
        seconds.iter().copied().fold(0.0, f64::max)
    };
    // The failure point holds cycle 3 after its progress report (past its cancel check) until the
    // job is cancelled: the cancel lands at a known point, however fast the job.
    let dir = fresh_dir("cancel-cycle");
    let fp = format!("hold_cycle:{HELD_CYCLE}");
    let app = spawn_app_with(&dir, &[("ATLASMORPH_FAILPOINT", fp.as_str())]).await;
    let s = subject(&app).await;
    let (_, job) = app
        .create_job(&json!({"atlas_id": "demo-tongue", "subject_volume_id": s["id"], "params": params}))
        .await;
    let id = job["id"].as_str().unwrap();
    let t = Instant::now();
    loop {
        let j = app.job(id).await;
        assert!(j["state"] == "queued" || j["state"] == "running", "{j}");
        if j["progress"]["stage"] == "ffd" && j["progress"]["cycle"] == HELD_CYCLE {
            break;
        }
        assert!(t.elapsed() < Duration::from_secs(240), "{j}");
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    // Held: it does not move on by itself.
    tokio::time::sleep(Duration::from_secs_f64((3.0 * cycle_s).max(0.3))).await;
    assert_eq!(app.job(id).await["progress"]["cycle"], HELD_CYCLE);
    let cancelled_at = Instant::now();
    let r = app.post_json(&format!("/v1/jobs/{id}/cancel"), &json!({})).await;
    assert_eq!(r.status(), 202);
    let done = loop {
        let j = app.job(id).await;
        if j["state"] != "running" {
            break j;
        }
        assert!(cancelled_at.elapsed() < Duration::from_secs(60), "{j}");
        tokio::time::sleep(Duration::from_millis(10)).await;
    };
    let latency = cancelled_at.elapsed().as_secs_f64();
    assert_eq!(done["state"], "cancelled", "{done}");
    // The held cycle runs to its end and the next one's cancel check stops the job: no later
    // cycle is ever reported.
    assert_eq!(done["progress"]["cycle"], HELD_CYCLE, "{done}");
    // One cycle (the slowest measured, doubled for the shared machine) plus the fixed cost of
    // ending a job: the cancel request, the end row, the 10 ms polls. Measured: cycles of
    // 0.03–0.05 s, latencies of 0.04–0.07 s.
    eprintln!("slowest cycle {cycle_s:.3} s, cancel latency {latency:.3} s");
    assert!(latency <= 2.0 * cycle_s + 0.5, "stopping took {latency:.2} s, a cycle {cycle_s:.2} s");
}

#[tokio::test]
async fn a_job_survives_a_killed_server_and_finishes_exactly_once() {
    let dir = fresh_dir("restart");
    let env = [("ATLASMORPH_LEASE_SECONDS", "2")];
    let mut first = spawn_app_with(&dir, &[env[0], ("ATLASMORPH_FAILPOINT", "delay_ms:600000")]).await;
    let s = subject(&first).await;
    let (status, job) = first.create_job(&demo_job(&s)).await;
    assert_eq!(status, 202);
    let id = job["id"].as_str().unwrap().to_string();
    first.wait_state(&id, &["running"], Duration::from_secs(30)).await;
    first.child.kill().unwrap();
    first.child.wait().unwrap();
    drop(first);

    let second = spawn_app_with(&dir, &env).await;
    let done = second.wait_state(&id, &["succeeded", "failed"], Duration::from_secs(300)).await;
    assert_eq!(done["state"], "succeeded", "{done}");
    assert_eq!(done["attempts"], 2, "{done}");
    let list: Value = second.get("/v1/jobs").await.json().await.unwrap();
    assert_eq!(list["jobs"].as_array().unwrap().len(), 1);
    let r = second.get(&format!("/v1/jobs/{id}/quality")).await;
    assert_eq!(r.status(), 200);
}

#[tokio::test]
async fn a_panic_fails_the_job_not_the_server() {
    let dir = fresh_dir("panic");
    let app = spawn_app_with(&dir, &[("ATLASMORPH_FAILPOINT", "panic")]).await;
    let s = subject(&app).await;
    let (_, job) = app.create_job(&demo_job(&s)).await;
    let id = job["id"].as_str().unwrap();
    let done = app.wait_state(id, &["failed", "succeeded"], Duration::from_secs(60)).await;
    assert_eq!(done["state"], "failed");
    assert_eq!(done["error"]["code"], "internal_panic");
    assert_eq!(done["attempts"], 1);
    assert_eq!(app.get("/healthz").await.status(), 200);
    let (_, next) = app.create_job(&demo_job(&s)).await;
    assert_eq!(next["state"], "queued");
}

#[tokio::test]
async fn a_transient_failure_is_retried() {
    let dir = fresh_dir("transient");
    let app = spawn_app_with(&dir, &[("ATLASMORPH_FAILPOINT", "transient_once")]).await;
    let s = subject(&app).await;
    let (_, job) = app.create_job(&demo_job(&s)).await;
    let id = job["id"].as_str().unwrap();
    let done = app.wait_state(id, &["failed", "succeeded"], Duration::from_secs(300)).await;
    assert_eq!(done["state"], "succeeded", "{done}");
    assert_eq!(done["attempts"], 2);
}

#[tokio::test]
async fn a_full_queue_answers_429_and_keys_make_retries_safe() {
    let dir = fresh_dir("queue");
    let app = spawn_app_with(
        &dir,
        &[("ATLASMORPH_MAX_QUEUED_JOBS", "1"), ("ATLASMORPH_FAILPOINT", "delay_ms:60000")],
    )
    .await;
    let s = subject(&app).await;
    let (_, first) = app.create_job(&demo_job(&s)).await;
    app.wait_state(first["id"].as_str().unwrap(), &["running"], Duration::from_secs(30)).await;

    let keyed = |key: &str, body: &Value| {
        app.client.post(app.url("/v1/jobs")).header("Idempotency-Key", key).json(body).send()
    };
    let a = keyed("k1", &demo_job(&s)).await.unwrap();
    assert_eq!(a.status(), 202);
    let a: Value = a.json().await.unwrap();
    let b: Value = keyed("k1", &demo_job(&s)).await.unwrap().json().await.unwrap();
    assert_eq!(a["id"], b["id"], "the retry made a second job");

    let full = app.post_json("/v1/jobs", &demo_job(&s)).await;
    assert_eq!(full.headers()["retry-after"], "30");
    let (st, code) = problem(full).await;
    assert_eq!((st, code.as_str()), (429, "queue_full"));

    let mut other = demo_job(&s);
    other["label"] = json!("different");
    let (st, code) = problem(keyed("k1", &other).await.unwrap()).await;
    assert_eq!((st, code.as_str()), (409, "conflict"));
    let list: Value = app.get("/v1/jobs").await.json().await.unwrap();
    assert_eq!(list["jobs"].as_array().unwrap().len(), 2);
}

#[tokio::test]
async fn jobs_list_pages_and_filters() {
    let dir = fresh_dir("pages");
    let app = spawn_app_with(&dir, &[("ATLASMORPH_FAILPOINT", "delay_ms:60000")]).await;
    let s = subject(&app).await;
    let mut ids = Vec::new();
    for _ in 0..5 {
        let (_, j) = app.create_job(&demo_job(&s)).await;
        ids.push(j["id"].as_str().unwrap().to_string());
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
    let mut seen = Vec::new();
    let mut cursor = String::new();
    loop {
        let q = if cursor.is_empty() {
            "/v1/jobs?limit=2".to_string()
        } else {
            format!("/v1/jobs?limit=2&cursor={cursor}")
        };
        let page: Value = app.get(&q).await.json().await.unwrap();
        seen.extend(page["jobs"].as_array().unwrap().iter().map(|j| j["id"].as_str().unwrap().to_string()));
        match page["next_cursor"].as_str() {
            Some(c) => cursor = c.to_string(),
            None => break,
        }
    }
    ids.reverse();
    assert_eq!(seen, ids);
    let (s, code) = problem(app.get("/v1/jobs?state=sleeping").await).await;
    assert_eq!((s, code.as_str()), (400, "invalid_request"));
    let (s, code) = problem(app.get("/v1/jobs?limit=0").await).await;
    assert_eq!((s, code.as_str()), (400, "invalid_request"));
}

#[tokio::test]
async fn a_job_out_of_attempts_fails_saying_so() {
    let dir = fresh_dir("attempts");
    let app =
        spawn_app_with(&dir, &[("ATLASMORPH_FAILPOINT", "transient_once"), ("ATLASMORPH_MAX_ATTEMPTS", "1")])
            .await;
    let s = subject(&app).await;
    let (_, job) = app.create_job(&demo_job(&s)).await;
    let id = job["id"].as_str().unwrap();
    let done = app.wait_state(id, &["failed", "succeeded"], Duration::from_secs(120)).await;
    // The transient failure that `a_transient_failure_is_retried` survives ends this job.
    assert_eq!(done["state"], "failed", "{done}");
    assert_eq!(done["attempts"], 1, "{done}");
    assert_eq!(done["error"]["code"], "injected", "{done}");
    let message = done["error"]["message"].as_str().unwrap();
    assert!(message.contains("(after 1 attempts)"), "{message}");
}

#[tokio::test]
async fn heartbeats_keep_a_job_longer_than_its_lease_on_one_attempt() {
    let dir = fresh_dir("lease");
    // A 2 s lease and a job that waits 6 s before computing: three leases long.
    let app =
        spawn_app_with(&dir, &[("ATLASMORPH_LEASE_SECONDS", "2"), ("ATLASMORPH_FAILPOINT", "delay_ms:6000")])
            .await;
    let s = subject(&app).await;
    let (_, job) = app.create_job(&demo_job(&s)).await;
    let id = job["id"].as_str().unwrap();
    let done = app.wait_state(id, &["failed", "succeeded"], Duration::from_secs(300)).await;
    assert_eq!(done["state"], "succeeded", "{done}");
    assert_eq!(done["attempts"], 1, "the lease lapsed and the job ran again: {done}");
    let ran = done["timings"]["run_seconds"].as_f64().unwrap();
    assert!(ran >= 6.0, "the job ran {ran} s, not longer than its lease");
}

#[tokio::test]
async fn a_separate_worker_process_runs_the_jobs() {
    let dir = fresh_dir("worker");
    // The API alone; a `worker` process on the same data folder (SQLite and blobs) runs the jobs.
    let app = spawn_app_with(&dir, &[("ATLASMORPH_WORKERS", "0")]).await;
    let log = std::fs::File::create(dir.join("worker.log")).unwrap();
    let mut worker = std::process::Command::new(env!("CARGO_BIN_EXE_atlasmorph"))
        .args(["worker", "--threads", "2", "--data-dir"])
        .arg(&dir)
        .env("RUST_LOG", "info,sqlx=warn")
        .stdout(std::process::Stdio::null())
        .stderr(log)
        .spawn()
        .unwrap();
    let s = subject(&app).await;
    let (_, job) = app.create_job(&demo_job(&s)).await;
    let id = job["id"].as_str().unwrap();
    let done = app.wait_state(id, &["failed", "succeeded"], Duration::from_secs(300)).await;
    worker.kill().unwrap();
    worker.wait().unwrap();
    assert_eq!(done["state"], "succeeded", "{done}");
    let text = std::fs::read_to_string(dir.join("worker.log")).unwrap();
    assert!(text.contains("job ended") && text.contains(id), "the worker did not run it: {text}");
    let server = std::fs::read_to_string(dir.join("server.log")).unwrap();
    assert!(!server.contains("job started"), "the API process ran it: {server}");
    assert_eq!(app.get(&format!("/v1/jobs/{id}/mesh")).await.status(), 200);
}
