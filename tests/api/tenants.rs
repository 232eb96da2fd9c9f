//! Tokens and tenants: a tenant never sees another's volumes, atlases or jobs.

use std::time::Duration;

use serde_json::{json, Value};
use sha2::Digest;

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
    // Tokens are stored hashed: the token table (read through SQLite, so rows still in the WAL count)
    // holds exactly the two SHA-256 digests, and no file of the store holds a token in clear.
    {
        use sqlx::{Connection, Row};
        let url = format!("sqlite://{}?mode=ro", dir.join("atlasmorph.db").display());
        let mut conn = sqlx::SqliteConnection::connect(&url).await.unwrap();
        let rows = sqlx::query("SELECT hash, tenant FROM tokens ORDER BY tenant")
            .fetch_all(&mut conn)
            .await
            .unwrap();
        let rows: Vec<(String, String)> =
            rows.iter().map(|r| (r.get::<String, _>("hash"), r.get::<String, _>("tenant"))).collect();
        let want = |t: &str| format!("{:x}", sha2::Sha256::digest(t.as_bytes()));
        assert_eq!(
            rows,
            [(want(&ta), "hospital-a".to_string()), (want(&tb), "hospital-b".to_string())],
            "the token table"
        );
        conn.close().await.unwrap();
        for name in ["atlasmorph.db", "atlasmorph.db-wal", "atlasmorph.db-shm"] {
            let bytes = std::fs::read(dir.join(name)).unwrap_or_default();
            for t in [&ta, &tb] {
                assert!(!bytes.windows(t.len()).any(|w| w == t.as_bytes()), "a token is in clear in {name}");
            }
        }
    }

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
