//! Bounded jobs (issue 10, item 2) and errors without internals (item 7).

use std::time::Duration;

use serde_json::{json, Value};

use crate::helpers::*;

async fn problem_body(r: reqwest::Response) -> Value {
    assert_eq!(
        r.headers().get("content-type").and_then(|v| v.to_str().ok()),
        Some("application/problem+json")
    );
    r.json().await.unwrap()
}

#[tokio::test]
async fn oversized_job_parameters_are_refused_naming_the_limit() {
    let app = spawn_app().await;
    let v = app.upload_nifti(&demo_inputs().join("subject.nii.gz")).await;
    let job =
        |params: Value| json!({"atlas_id": "demo-tongue", "subject_volume_id": v["id"], "params": params});
    let cases = [
        // The request: 1 mm, 8 levels, 50 cycles (accepted with 202 before).
        (
            json!({"stages": [{"initial_spacing_mm": 1, "levels": 8, "cycles": 50}]}),
            "levels: at most 6 (got 8)",
        ),
        (json!({"stages": [{"cycles": 50}]}), "cycles: at most 20 (got 50)"),
        (json!({"stages": [{"initial_spacing_mm": 4, "levels": 3}]}), "finest control-point spacing is 1 mm"),
        (json!({"solver": {"icm_sweeps": 1_000_000_000u64}}), "icm_sweeps: at most 100"),
        (json!({"solver": {"line_rounds": 1_000_000_000u64}}), "line_rounds: at most 100"),
        (json!({"stages": [{}, {}, {}, {}, {}]}), "at most 4 stages"),
    ];
    for (params, want) in cases {
        let body = problem_body(app.post_json("/v1/jobs", &job(params.clone())).await).await;
        assert_eq!(
            (body["status"].as_u64(), body["code"].as_str()),
            (Some(422), Some("invalid_params")),
            "{params}"
        );
        let detail = body["detail"].as_str().unwrap();
        assert!(detail.contains(want), "{params}: {detail}");
    }
    let list: Value = app.get("/v1/jobs").await.json().await.unwrap();
    assert!(list["jobs"].as_array().unwrap().is_empty(), "{list}");
}

/// Post the quick demo job on `app` (a server without workers); the response.
async fn post_quick_job(app: &TestApp, subject: &Value) -> reqwest::Response {
    app.post_json(
        "/v1/jobs",
        &json!({"atlas_id": "demo-tongue", "subject_volume_id": subject["id"], "params": quick_params()}),
    )
    .await
}

#[tokio::test]
async fn a_job_over_the_memory_limit_gets_job_too_large_with_its_estimate() {
    let dir = fresh_dir("job-too-large");
    // Within the limits: accepted, with its estimate in the job.
    let app = spawn_app_with(&dir, &[("ATLASMORPH_WORKERS", "0")]).await;
    let v = app.upload_nifti(&demo_inputs().join("subject.nii.gz")).await;
    let r = post_quick_job(&app, &v).await;
    assert_eq!(r.status(), 202);
    let job: Value = r.json().await.unwrap();
    let (bytes, seconds) =
        (job["estimate"]["memory_bytes"].as_u64().unwrap(), job["estimate"]["seconds"].as_u64().unwrap());
    assert!(bytes > 64 << 20 && seconds >= 1, "{job}");
    assert_eq!(app.job(job["id"].as_str().unwrap()).await["estimate"], job["estimate"]);
    drop(app);
    // One byte less memory per job than that job's estimate: refused, with the same estimate.
    let limit = (bytes - 1).to_string();
    let env = [("ATLASMORPH_WORKERS", "0"), ("ATLASMORPH_MAX_JOB_MEMORY_BYTES", limit.as_str())];
    let app = spawn_app_with(&dir, &env).await;
    let body = problem_body(post_quick_job(&app, &v).await).await;
    assert_eq!(
        (body["status"].as_u64(), body["code"].as_str()),
        (Some(422), Some("job_too_large")),
        "{body}"
    );
    assert_eq!(body["estimate"], job["estimate"], "{body}");
    let detail = body["detail"].as_str().unwrap();
    let mib = format!("about {} MiB of memory at its peak and about {seconds} s", bytes >> 20);
    assert!(detail.contains(&mib) && detail.contains("max_job_memory_bytes"), "{detail}");
    drop(app);
    // A time limit shorter than the estimate: refused too.
    let limit = (seconds - 1).max(1).to_string();
    let env = [("ATLASMORPH_WORKERS", "0"), ("ATLASMORPH_JOB_TIMEOUT_SECONDS", limit.as_str())];
    let app = spawn_app_with(&dir, &env).await;
    let body = problem_body(post_quick_job(&app, &v).await).await;
    assert_eq!(
        (body["code"].as_str(), &body["estimate"]),
        (Some("job_too_large"), &job["estimate"]),
        "{body}"
    );
    assert!(body["detail"].as_str().unwrap().contains(&format!("{limit} s (job_timeout_seconds)")), "{body}");
    // Other errors carry no estimate.
    let r = app.post_json("/v1/jobs", &json!({"atlas_id": "nope", "subject_volume_id": v["id"]})).await;
    assert!(problem_body(r).await.get("estimate").is_none());
}

#[tokio::test]
async fn a_job_past_its_time_limit_fails_timed_out() {
    let dir = fresh_dir("timeout");
    // The time limit must pass the job's estimate to be accepted (the quick demo job's is below
    // 10 s); the failure point makes it run for 60 s.
    let app = spawn_app_with(
        &dir,
        &[("ATLASMORPH_JOB_TIMEOUT_SECONDS", "10"), ("ATLASMORPH_FAILPOINT", "delay_ms:60000")],
    )
    .await;
    let v = app.upload_nifti(&demo_inputs().join("subject.nii.gz")).await;
    let (s, job) = app
        .create_job(
            &json!({"atlas_id": "demo-tongue", "subject_volume_id": v["id"], "params": quick_params()}),
        )
        .await;
    assert_eq!(s, 202, "{job}");
    let id = job["id"].as_str().unwrap();
    // The failpoint would wait 60 s; the time limit ends it after 10 s, and it is not retried.
    let done = app.wait_state(id, &["failed", "succeeded", "cancelled"], Duration::from_secs(45)).await;
    assert_eq!(done["state"], "failed", "{done}");
    assert_eq!(done["error"]["code"], "timed_out", "{done}");
    assert_eq!(done["attempts"], 1, "{done}");
    assert!(done["error"]["message"].as_str().unwrap().contains("limit of 10 s"), "{done}");
}

#[tokio::test]
async fn no_problem_detail_names_a_server_path() {
    let app = spawn_app().await;
    let data_dir = std::fs::canonicalize(&app.dir).unwrap().display().to_string();
    let mut bodies = vec![
        ("octet-stream junk", "application/octet-stream", b"definitely not an image".to_vec()),
        ("application/dicom junk", "application/dicom", b"not dicom either".to_vec()),
        ("empty", "application/octet-stream", Vec::new()),
    ];
    // A DICM file whose element claims more than the file holds: its label is a scratch file.
    let mut dicm = vec![0u8; 128];
    dicm.extend_from_slice(b"DICM");
    dicm.extend_from_slice(&[0x02, 0x00, 0x00, 0x00, b'U', b'L', 4, 0, 28, 0, 0, 0]);
    dicm.extend_from_slice(&[0x02, 0x00, 0x10, 0x00, b'U', b'I', 20, 0]);
    dicm.extend_from_slice(b"1.2.840.10008.1.2.1\0");
    dicm.extend_from_slice(&[0x10, 0x00, 0x10, 0x00, b'P', b'N', 200, 0, b'A', b'B']);
    bodies.push(("overlong element", "application/dicom", dicm));
    for (what, ct, body) in bodies {
        let r = app.post_bytes("/v1/volumes", ct, body).await;
        let p = problem_body(r).await;
        let detail = p["detail"].as_str().unwrap();
        assert_eq!(p["status"], 422, "{what}: {p}");
        for bad in [data_dir.as_str(), app.dir.to_str().unwrap(), "/tmp/", "/scratch", "blobs/"] {
            assert!(!detail.contains(bad), "{what}: detail names a server path: {detail}");
        }
    }
}
