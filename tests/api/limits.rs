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

#[tokio::test]
async fn a_job_over_the_memory_limit_gets_job_too_large_with_its_estimate() {
    let dir = fresh_dir("job-too-large");
    // 1 MiB per job: even the quick parameters on the demo subject need more.
    let app = spawn_app_with(&dir, &[("ATLASMORPH_MAX_JOB_MEMORY_BYTES", "1048576")]).await;
    let v = app.upload_nifti(&demo_inputs().join("subject.nii.gz")).await;
    let r = app
        .post_json(
            "/v1/jobs",
            &json!({"atlas_id": "demo-tongue", "subject_volume_id": v["id"], "params": quick_params()}),
        )
        .await;
    let body = problem_body(r).await;
    assert_eq!(
        (body["status"].as_u64(), body["code"].as_str()),
        (Some(422), Some("job_too_large")),
        "{body}"
    );
    let detail = body["detail"].as_str().unwrap();
    assert!(detail.contains("MiB of memory at its peak") && detail.contains("limit of 1 MiB"), "{detail}");
}

#[tokio::test]
async fn a_job_past_its_time_limit_fails_timed_out() {
    let dir = fresh_dir("timeout");
    let app = spawn_app_with(
        &dir,
        &[("ATLASMORPH_JOB_TIMEOUT_SECONDS", "1"), ("ATLASMORPH_FAILPOINT", "delay_ms:60000")],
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
    // The failpoint would wait 60 s; the time limit ends it after 1 s, and it is not retried.
    let done = app.wait_state(id, &["failed", "succeeded", "cancelled"], Duration::from_secs(30)).await;
    assert_eq!(done["state"], "failed", "{done}");
    assert_eq!(done["error"]["code"], "timed_out", "{done}");
    assert_eq!(done["attempts"], 1, "{done}");
    assert!(done["error"]["message"].as_str().unwrap().contains("limit of 1 s"), "{done}");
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
