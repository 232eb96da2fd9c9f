//! Tokens and tenants: a tenant never sees another's volumes, atlases or jobs.

use std::time::Duration;

use serde_json::{json, Value};

use crate::helpers::*;

#[tokio::test]
async fn tenants_are_isolated_and_tokens_required() {
    let dir = fresh_dir("tenants");
    let ta = create_token(&dir, "hospital-a");
    let tb = create_token(&dir, "hospital-b");
    let mut app = spawn_app_with(
        &dir,
        &[("ATLASMORPH_REQUIRE_AUTH", "true"), ("ATLASMORPH_FAILPOINT", "delay_ms:60000")],
    )
    .await;

    let (s, c) = problem(app.get("/v1/atlases").await).await;
    assert_eq!((s, c.as_str()), (401, "unauthorized"));
    app.token = Some("am_wrong".into());
    let (s, c) = problem(app.get("/v1/atlases").await).await;
    assert_eq!((s, c.as_str()), (401, "unauthorized"));
    // Tokens are stored hashed.
    let db = std::fs::read(dir.join("atlasmorph.db")).unwrap();
    assert!(!db.windows(ta.len()).any(|w| w == ta.as_bytes()), "a token is stored in clear");

    app.token = Some(ta.clone());
    let v = app.upload_nifti(&demo_inputs().join("subject.nii.gz")).await;
    let vid = v["id"].as_str().unwrap().to_string();
    let (s, job) = app.create_job(&json!({"atlas_id": "demo-tongue", "subject_volume_id": vid})).await;
    assert_eq!(s, 202);
    let jid = job["id"].as_str().unwrap().to_string();

    app.token = Some(tb.clone());
    for path in [
        format!("/v1/volumes/{vid}"),
        format!("/v1/jobs/{jid}"),
        format!("/v1/jobs/{jid}/quality"),
        format!("/v1/jobs/{jid}/events"),
    ] {
        let (s, c) = problem(app.get(&path).await).await;
        assert_eq!((s, c.as_str()), (404, "not_found"), "{path}");
    }
    let (s, _) = problem(app.post_json(&format!("/v1/jobs/{jid}/cancel"), &json!({})).await).await;
    assert_eq!(s, 404);
    let (s, _) = problem(app.delete(&format!("/v1/volumes/{vid}")).await).await;
    assert_eq!(s, 404);
    let (s, _) = problem(
        app.post_json("/v1/jobs", &json!({"atlas_id": "demo-tongue", "subject_volume_id": vid})).await,
    )
    .await;
    assert_eq!(s, 404);
    let list: Value = app.get("/v1/jobs").await.json().await.unwrap();
    assert!(list["jobs"].as_array().unwrap().is_empty());
    // Both see the built-in atlas.
    let atlases: Value = app.get("/v1/atlases").await.json().await.unwrap();
    assert_eq!(atlases["atlases"][0]["id"], "demo-tongue");

    app.token = Some(ta);
    let j = app.wait_state(&jid, &["running", "queued"], Duration::from_secs(10)).await;
    assert_eq!(j["id"], jid.as_str());
}

#[tokio::test]
async fn a_public_address_needs_tokens_to_start() {
    let dir = fresh_dir("public");
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_atlasmorph"))
        .args(["serve", "--listen", "0.0.0.0:0", "--data-dir"])
        .arg(&dir)
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("requires API tokens"), "{err}");
}
