//! Batches (issue 12, items 1–2): one job per item recorded in one transaction; counts, progress
//! and the report agree with the jobs; the batch callback fires once; `not_before`, the batch
//! window, cancel and retry.

use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use serde_json::{json, Value};

use crate::helpers::*;

/// Every body a receiver got.
#[derive(Clone, Default)]
struct Bodies(Arc<Mutex<Vec<Value>>>);

async fn receiver() -> (u16, Bodies) {
    let got = Bodies::default();
    let g = got.clone();
    let app = axum::Router::new().fallback(move |body: axum::body::Bytes| {
        let g = g.clone();
        async move {
            g.0.lock().unwrap().push(serde_json::from_slice(&body).unwrap_or(Value::Null));
            "ok"
        }
    });
    let l = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let port = l.local_addr().unwrap().port();
    tokio::spawn(async move { axum::serve(l, app).await.unwrap() });
    (port, got)
}

/// Poll a batch until every item has ended.
async fn wait_batch(app: &TestApp, id: &str, timeout: Duration) -> Value {
    let t = Instant::now();
    loop {
        let b: Value = app.get(&format!("/v1/batches/{id}")).await.json().await.unwrap();
        if b["ended"] == true {
            return b;
        }
        assert!(t.elapsed() < timeout, "batch {id} still {b}; log {}", app.dir.join("server.log").display());
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
}

async fn post_batch(app: &TestApp, body: &Value) -> (u16, Value) {
    let r = app.post_json("/v1/batches", body).await;
    let s = r.status().as_u16();
    (s, r.json().await.unwrap_or(Value::Null))
}

/// The number of jobs the tenant has.
async fn job_count(app: &TestApp) -> usize {
    let page: Value = app.get("/v1/jobs?limit=200").await.json().await.unwrap();
    page["jobs"].as_array().unwrap().len()
}

#[tokio::test]
async fn a_batch_runs_every_item_and_its_report_matches_the_jobs() {
    let (port, got) = receiver().await;
    let dir = fresh_dir("batch");
    let app = spawn_app_with(
        &dir,
        &[
            ("ATLASMORPH_CALLBACK_ALLOWED_HOSTS", "127.0.0.1"),
            ("ATLASMORPH_CALLBACK_ALLOW_PRIVATE_ADDRESSES", "true"),
        ],
    )
    .await;
    let subject = app.upload_nifti(&demo_inputs().join("subject.nii.gz")).await;
    let mask = app.upload_nifti(&demo_inputs().join("subject_mask.nii.gz")).await;
    let body = json!({
        "atlas_id": "demo-tongue", "params": quick_params(), "label": "night 1",
        "callback_url": format!("http://127.0.0.1:{port}/batch"),
        "items": [
            {"subject_volume_id": subject["id"], "label": "s0"},
            {"subject_volume_id": subject["id"], "subject_mask_volume_id": mask["id"], "label": "s1, masked"},
            {"subject_volume_id": subject["id"]},
        ]
    });
    let r = app.post_json("/v1/batches", &body).await;
    assert_eq!(r.status(), 202);
    let location = r.headers()["location"].to_str().unwrap().to_string();
    let b: Value = r.json().await.unwrap();
    assert_eq!(location, format!("/v1/batches/{}", b["id"].as_str().unwrap()));
    assert_eq!((b["items"].as_u64(), b["priority"].as_str()), (Some(3), Some("batch")));
    assert_eq!(b["counts"]["queued"].as_u64().unwrap() + b["counts"]["running"].as_u64().unwrap(), 3, "{b}");
    let id = b["id"].as_str().unwrap().to_string();

    let done = wait_batch(&app, &id, Duration::from_secs(600)).await;
    assert_eq!(
        done["counts"],
        json!({"queued": 0, "running": 0, "succeeded": 3, "failed": 0, "cancelled": 0})
    );
    assert_eq!(done["progress"], 1.0);
    assert_eq!(done["eta_seconds"], 0.0);
    let job_ids: Vec<String> =
        done["job_ids"].as_array().unwrap().iter().map(|v| v.as_str().unwrap().to_string()).collect();
    assert_eq!(job_ids.len(), 3);
    let mut jobs = Vec::new();
    for (i, jid) in job_ids.iter().enumerate() {
        let j = app.job(jid).await;
        assert_eq!((j["batch_id"].as_str(), j["batch_item"].as_u64()), (Some(id.as_str()), Some(i as u64)));
        assert_eq!(j["priority"], "batch");
        jobs.push(j);
    }
    let run_seconds: Vec<f64> = jobs.iter().map(|j| j["timings"]["run_seconds"].as_f64().unwrap()).collect();
    let mean = run_seconds.iter().sum::<f64>() / 3.0;
    assert!((done["mean_job_seconds"].as_f64().unwrap() - mean).abs() < 1e-3, "{done} vs {run_seconds:?}");

    // The JSON report: one row per item, figures equal to the jobs' own.
    let report: Value = app.get(&format!("/v1/batches/{id}/report?format=json")).await.json().await.unwrap();
    let rows = report["rows"].as_array().unwrap();
    assert_eq!(rows.len(), 3);
    let atlas: Value = app.get("/v1/atlases/demo-tongue").await.json().await.unwrap();
    for (i, (row, j)) in rows.iter().zip(&jobs).enumerate() {
        let q = &j["summary"]["quality"];
        assert_eq!(row["item"], i);
        assert_eq!(row["job_id"], j["id"]);
        assert_eq!(row["state"], "succeeded");
        assert_eq!(row["nodes"], atlas["nodes"]);
        assert_eq!(row["irregular_before_repair"], j["summary"]["irregular_before_repair"]);
        assert_eq!(row["irregular_after_repair"], q["irregular"]);
        assert_eq!(row["jacobian_ratio_min"], q["jacobian_ratio"]["min"]);
        assert_eq!(row["jacobian_ratio_mean"], q["jacobian_ratio"]["mean"]);
        assert_eq!(row["scaled_jacobian_min"], q["scaled_jacobian"]["min"]);
        assert_eq!(row["run_seconds"].as_f64().unwrap(), run_seconds[i]);
    }
    // Only the masked item has overlap figures, and they are the job's /overlap.
    assert!(rows[0]["dice"].is_null() && rows[2]["hausdorff_mm"].is_null());
    let overlap: Value = app.get(&format!("/v1/jobs/{}/overlap", job_ids[1])).await.json().await.unwrap();
    assert_eq!(rows[1]["dice"], overlap["dice"]);
    assert_eq!(rows[1]["hausdorff_mm"], overlap["hausdorff_mm"]);
    assert!(overlap["dice"].as_f64().unwrap() > 0.8, "{overlap}");
    // Summary: the means and worst items of the rows.
    let s = &report["summary"];
    let jr: Vec<f64> = rows.iter().map(|r| r["jacobian_ratio_min"].as_f64().unwrap()).collect();
    let worst = jr.iter().cloned().fold(f64::INFINITY, f64::min);
    assert_eq!(s["jacobian_ratio_min"]["n"], 3);
    assert!((s["jacobian_ratio_min"]["mean"].as_f64().unwrap() - jr.iter().sum::<f64>() / 3.0).abs() < 1e-12);
    assert_eq!(s["jacobian_ratio_min"]["worst"].as_f64().unwrap(), worst);
    let worst_row = rows.iter().find(|r| r["job_id"] == s["jacobian_ratio_min"]["worst_job_id"]).unwrap();
    assert_eq!(worst_row["jacobian_ratio_min"].as_f64().unwrap(), worst);
    assert_eq!((s["dice"]["n"].as_u64(), s["dice"]["worst"].clone()), (Some(1), overlap["dice"].clone()));
    let slowest = run_seconds.iter().cloned().fold(0.0, f64::max);
    assert_eq!(s["run_seconds"]["worst"].as_f64().unwrap(), slowest);

    // The CSV report: the same rows, RFC 4180 quoting.
    let r = app.get(&format!("/v1/batches/{id}/report")).await;
    assert_eq!(r.status(), 200);
    assert!(r.headers()["content-type"].to_str().unwrap().starts_with("text/csv"));
    let csv = r.text().await.unwrap();
    let lines: Vec<&str> = csv.split("\r\n").filter(|l| !l.is_empty()).collect();
    assert_eq!(lines.len(), 4, "{csv}");
    assert!(lines[0].starts_with("item,job_id,label,subject_volume_id,state,error_code,nodes,"));
    assert!(lines[2].starts_with(&format!("1,{},\"s1, masked\",", job_ids[1])), "{}", lines[2]);
    let dice_csv = lines[2].rsplit(',').nth(2).unwrap();
    assert_eq!(dice_csv.parse::<f64>().unwrap(), overlap["dice"].as_f64().unwrap());

    // The batch callback: once, with the ended batch.
    wait_callbacks(&app, "delivered", 1).await;
    tokio::time::sleep(Duration::from_millis(500)).await;
    let bodies = got.0.lock().unwrap().clone();
    assert_eq!(bodies.len(), 1, "{bodies:?}");
    assert_eq!((bodies[0]["id"].as_str(), bodies[0]["ended"].as_bool()), (Some(id.as_str()), Some(true)));
    assert_eq!(bodies[0]["counts"]["succeeded"], 3);

    // Listed, newest first, with counts.
    let list: Value = app.get("/v1/batches").await.json().await.unwrap();
    assert_eq!(list["batches"][0]["id"], json!(id));
    assert_eq!(list["batches"][0]["counts"]["succeeded"], 3);
    assert!(list["batches"][0]["job_ids"].is_null());
    // Cancelling an ended batch: 409.
    let r = app.post_json(&format!("/v1/batches/{id}/cancel"), &json!({})).await;
    assert_eq!(problem(r).await, (409, "conflict".into()));
}

#[tokio::test]
async fn a_bad_item_or_a_full_quota_records_nothing_and_keys_make_posts_idempotent() {
    let dir = fresh_dir("batch-refused");
    let app = spawn_app_with(
        &dir,
        &[
            ("ATLASMORPH_MAX_BATCH_ITEMS", "3"),
            ("ATLASMORPH_MAX_QUEUED_JOBS_PER_TENANT", "4"),
            ("ATLASMORPH_WORKERS", "0"),
        ],
    )
    .await;
    let v = app.upload_nifti(&demo_inputs().join("subject.nii.gz")).await;
    let item = json!({"subject_volume_id": v["id"]});
    let batch =
        |items: Vec<Value>| json!({"atlas_id": "demo-tongue", "params": quick_params(), "items": items});

    let (s, b) = post_batch(&app, &batch(vec![])).await;
    assert_eq!((s, b["code"].as_str()), (422, Some("invalid_params")), "{b}");
    let (s, b) = post_batch(&app, &batch(vec![item.clone(); 4])).await;
    assert_eq!(s, 422, "{b}");
    assert!(b["detail"].as_str().unwrap().contains("max_batch_items"), "{b}");
    let unknown = json!({"subject_volume_id": "vol_missing"});
    let (s, b) = post_batch(&app, &batch(vec![item.clone(), item.clone(), unknown])).await;
    assert_eq!((s, b["code"].as_str()), (404, Some("not_found")), "{b}");
    assert!(b["detail"].as_str().unwrap().starts_with("items[2]: "), "{b}");
    let bad_label = json!({"subject_volume_id": v["id"], "label": "x".repeat(201)});
    let (s, b) = post_batch(&app, &batch(vec![item.clone(), bad_label])).await;
    assert_eq!(s, 422, "{b}");
    assert!(b["detail"].as_str().unwrap().contains(": items[1]: label must be at most 200"), "{b}");
    let (s, b) =
        post_batch(&app, &json!({"atlas_id": "demo-tongue", "items": [item], "not_before": "soon"})).await;
    assert_eq!(s, 422, "{b}");
    assert_eq!(job_count(&app).await, 0, "a refused batch left jobs");

    // Three queued jobs fit the quota of 4; a second batch of 3 does not, and leaves nothing.
    let r = app.auth_post("/v1/batches", &batch(vec![item.clone(); 3]), Some("night-1")).await;
    assert_eq!(r.status(), 202);
    let first: Value = r.json().await.unwrap();
    let (s, b) = post_batch(&app, &batch(vec![item.clone(); 3])).await;
    assert_eq!((s, b["code"].as_str()), (429, Some("tenant_quota")), "{b}");
    assert_eq!(job_count(&app).await, 3);
    // The same key and body: the same batch, no new jobs; another body: 409.
    let again: Value = app
        .auth_post("/v1/batches", &batch(vec![item.clone(); 3]), Some("night-1"))
        .await
        .json()
        .await
        .unwrap();
    assert_eq!(again["id"], first["id"]);
    assert_eq!(job_count(&app).await, 3);
    let r = app.auth_post("/v1/batches", &batch(vec![item.clone(); 2]), Some("night-1")).await;
    assert_eq!(problem(r).await, (409, "conflict".into()));
    let list: Value = app.get("/v1/batches").await.json().await.unwrap();
    assert_eq!(list["batches"].as_array().unwrap().len(), 1);

    // Cancel: every queued item at once.
    let id = first["id"].as_str().unwrap();
    let r = app.post_json(&format!("/v1/batches/{id}/cancel"), &json!({})).await;
    assert_eq!(r.status(), 202);
    let b: Value = r.json().await.unwrap();
    assert_eq!(b["counts"]["cancelled"], 3, "{b}");
    assert_eq!(b["ended"], true);
    let (s, _) = (app.get("/v1/batches/batch_nope").await.status(), ());
    assert_eq!(s, 404);
}

#[tokio::test]
async fn not_before_and_the_batch_window_hold_jobs_and_retry_makes_a_linked_job() {
    // A window that is closed now: it opens two hours from now (UTC) for one hour.
    let now_min =
        (std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap().as_secs() / 60) as i64;
    let at = |m: i64| format!("{:02}:{:02}", (m / 60) % 24, m % 60);
    let window = format!("{}-{} UTC", at((now_min + 120) % 1440), at((now_min + 180) % 1440));
    let dir = fresh_dir("batch-window");
    let app = spawn_app_with(&dir, &[("ATLASMORPH_BATCH_WINDOW", window.as_str())]).await;
    let v = app.upload_nifti(&demo_inputs().join("subject.nii.gz")).await;

    // A batch item waits for the window while an interactive job runs to its end.
    let (s, b) = post_batch(
        &app,
        &json!({"atlas_id": "demo-tongue", "params": quick_params(), "items": [{"subject_volume_id": v["id"]}]}),
    )
    .await;
    assert_eq!(s, 202, "{b}");
    let (s, j) = app.create_job(&demo_job(&v)).await;
    assert_eq!(s, 202, "{j}");
    let done =
        app.wait_state(j["id"].as_str().unwrap(), &["succeeded", "failed"], Duration::from_secs(300)).await;
    assert_eq!(done["state"], "succeeded", "{done}");
    let batch_job = b["job_ids"][0].as_str().unwrap().to_string();
    assert_eq!(app.job(&batch_job).await["state"], "queued");
    let metrics = app.get("/metrics").await.text().await.unwrap();
    assert!(metrics.contains("atlasmorph_batch_window_open 0\n"), "{metrics}");
    assert!(metrics.contains("atlasmorph_queue_depth_by_priority{priority=\"batch\"} 1\n"), "{metrics}");

    // An interactive job with not_before an hour ahead stays queued, and says until when.
    let mut later = demo_job(&v);
    later["not_before"] = json!("2999-01-01T00:00:00+01:00");
    let (s, l) = app.create_job(&later).await;
    assert_eq!(s, 202, "{l}");
    assert_eq!(l["not_before"], "2998-12-31T23:00:00.000Z");
    tokio::time::sleep(Duration::from_secs(3)).await;
    assert_eq!(app.job(l["id"].as_str().unwrap()).await["state"], "queued");

    // Retry: only failed or cancelled jobs; the new job names the old one and runs.
    let r = app.post_json(&format!("/v1/jobs/{}/retry", j["id"].as_str().unwrap()), &json!({})).await;
    assert_eq!(problem(r).await, (409, "conflict".into()));
    let lid = l["id"].as_str().unwrap();
    assert_eq!(app.post_json(&format!("/v1/jobs/{lid}/cancel"), &json!({})).await.status(), 202);
    let r = app.post_json(&format!("/v1/jobs/{lid}/retry"), &json!({})).await;
    assert_eq!(r.status(), 202);
    let retried: Value = r.json().await.unwrap();
    assert_eq!(retried["retry_of"], json!(lid));
    assert_ne!(retried["id"], json!(lid));
    assert!(retried["not_before"].is_null(), "a retry starts at once: {retried}");
    let done = app
        .wait_state(retried["id"].as_str().unwrap(), &["succeeded", "failed"], Duration::from_secs(300))
        .await;
    assert_eq!(done["state"], "succeeded", "{done}");
    // The batch item is still waiting for its window.
    assert_eq!(app.job(&batch_job).await["state"], "queued");
}

#[tokio::test]
async fn a_batch_with_not_before_in_the_future_stays_queued_and_then_runs() {
    let dir = fresh_dir("batch-later");
    let app = spawn_app_with(&dir, &[]).await;
    let v = app.upload_nifti(&demo_inputs().join("subject.nii.gz")).await;
    let now_ms =
        std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap().as_millis() as i64;
    let start_ms = now_ms + 4000;
    let not_before = atlasmorph::service::store::rfc3339(start_ms);
    let body = json!({"atlas_id": "demo-tongue", "params": quick_params(), "not_before": not_before,
                      "items": [{"subject_volume_id": v["id"]}, {"subject_volume_id": v["id"]}]});
    let (s, b) = post_batch(&app, &body).await;
    assert_eq!(s, 202, "{b}");
    assert_eq!(b["not_before"], json!(not_before));
    let id = b["id"].as_str().unwrap();
    tokio::time::sleep(Duration::from_secs(2)).await;
    let waiting: Value = app.get(&format!("/v1/batches/{id}")).await.json().await.unwrap();
    assert_eq!(waiting["counts"]["queued"], 2, "{waiting}");
    let done = wait_batch(&app, id, Duration::from_secs(300)).await;
    assert_eq!(done["counts"]["succeeded"], 2, "{done}");
    for j in done["job_ids"].as_array().unwrap() {
        let j = app.job(j.as_str().unwrap()).await;
        let started = atlasmorph::service::store::parse_rfc3339(j["started_at"].as_str().unwrap()).unwrap();
        assert!(started >= start_ms, "started {} before not_before {not_before}", j["started_at"]);
    }
}

/// A batch whose last job fails by an expired lease (the claim fails it, no worker's end step runs)
/// is still found ended, and is marked (its callback sent) once: on SQLite and PostgreSQL.
#[tokio::test]
async fn a_batch_whose_last_job_fails_by_an_expired_lease_is_found_ended_and_marked_once() {
    use atlasmorph::registration::params::{Preset, RegistrationParams};
    use atlasmorph::service::store::sql::SqlRepo;
    use atlasmorph::service::store::{
        BatchInserted, BatchRecord, BatchSpec, JobRecord, JobSpec, JobState, Lineage, Priority, QueueLimits,
        Repo,
    };
    let sqlite = format!("sqlite://{}?mode=rwc", fresh_dir("batch-expired").join("q.db").display());
    for url in [crate::postgres::fresh_database().await, sqlite] {
        let repo = SqlRepo::connect(&url).await.unwrap();
        let spec = BatchSpec {
            atlas_id: "a".into(),
            priority: Priority::Batch,
            not_before_ms: 0,
            label: None,
            callback_url: None,
        };
        let batch = BatchRecord {
            id: "batch_x".into(),
            tenant: "t".into(),
            spec,
            items: 1,
            idempotency_key: None,
            request_hash: String::new(),
            created_ms: 0,
        };
        let job_spec = JobSpec::new("a", "v", Preset::Tongue, RegistrationParams::tongue());
        let job = JobRecord {
            lineage: Lineage { batch: Some(("batch_x".into(), 0)), retry_of: None },
            ..JobRecord::queued("job_x".into(), "t".into(), Priority::Batch, job_spec, 1000, 1)
        };
        assert_eq!(
            repo.insert_batch(&batch, &[job], QueueLimits::UNBOUNDED).await.unwrap(),
            BatchInserted::Created
        );
        assert!(repo.claim("w", 10_000, 1_000).await.unwrap().is_some());
        assert!(repo.unmarked_ended_batches().await.unwrap().is_empty(), "running, not ended ({url})");
        // The lease ran out at 11 000 with no attempt left: ended (once) for its callbacks, and a
        // claim finds nothing to run.
        assert!(repo.end_expired(10_500).await.unwrap().is_empty(), "ended before its lease ran out");
        assert_eq!(repo.end_expired(20_000).await.unwrap(), ["job_x"]);
        assert!(repo.end_expired(20_000).await.unwrap().is_empty());
        assert!(repo.claim("w2", 20_000, 1_000).await.unwrap().is_none());
        assert_eq!(repo.job("t", "job_x").await.unwrap().unwrap().state, JobState::Failed);
        assert_eq!(repo.unmarked_ended_batches().await.unwrap(), [("t".to_string(), "batch_x".to_string())]);
        assert!(repo.mark_batch_ended("batch_x").await.unwrap());
        assert!(!repo.mark_batch_ended("batch_x").await.unwrap(), "marked twice ({url})");
        assert!(repo.unmarked_ended_batches().await.unwrap().is_empty());
    }
}
