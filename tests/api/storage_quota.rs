//! The per-tenant quota of stored bytes (issue 10, item 5): it holds under concurrent inserts on
//! SQLite and PostgreSQL, and over HTTP an upload past it gets 413 `storage_quota` naming the
//! setting, leaves nothing behind, and does not affect other tenants.

use std::sync::Arc;

use serde_json::Value;

use crate::helpers::*;
use crate::postgres::fresh_database;
use atlasmorph::service::store::sql::SqlRepo;
use atlasmorph::service::store::{Repo, Stored, VolumeInfo, VolumeRecord};

fn volume(tenant: &str, i: usize, bytes: u64) -> VolumeRecord {
    let id = format!("vol_{tenant}_{i}");
    VolumeRecord {
        info: VolumeInfo {
            id: id.clone(),
            shape: vec![1, 1, 1],
            spacing: [1.0; 3],
            affine_lps: [[0.0; 4]; 4],
            modality: None,
            series_instance_uid: None,
            format: "nifti".into(),
            sha256: String::new(),
            bytes,
            created_at: String::new(),
        },
        tenant: tenant.into(),
        blob_key: format!("volumes/{id}/image.nii"),
        stored_bytes: bytes,
    }
}

async fn byte_quota_holds_under_concurrent_inserts(url: &str) {
    let repo = Arc::new(SqlRepo::connect(url).await.unwrap());
    // 12 volumes of 100 bytes at once under a quota of 450: exactly 4 fit.
    let tasks: Vec<_> = (0..12)
        .map(|i| {
            let repo = repo.clone();
            tokio::spawn(async move { repo.insert_volume(&volume("a", i, 100), 450).await.unwrap() })
        })
        .collect();
    let mut recorded = 0;
    for t in tasks {
        match t.await.unwrap() {
            Stored::Recorded => recorded += 1,
            Stored::OverQuota { used } => assert!(used <= 450 && used > 350, "used {used}"),
        }
    }
    assert_eq!(recorded, 4, "({url})");
    assert_eq!(repo.stored_bytes("a").await.unwrap(), 400);
    // Another tenant has its own quota; a deletion makes room.
    assert_eq!(repo.insert_volume(&volume("b", 0, 450), 450).await.unwrap(), Stored::Recorded);
    assert_eq!(
        repo.insert_volume(&volume("a", 99, 100), 450).await.unwrap(),
        Stored::OverQuota { used: 400 }
    );
    let mut deleted = false;
    for i in 0..12 {
        if repo.delete_volume("a", &format!("vol_a_{i}")).await.unwrap() {
            deleted = true;
            break;
        }
    }
    assert!(deleted, "no volume of a to delete");
    assert_eq!(repo.insert_volume(&volume("a", 99, 100), 450).await.unwrap(), Stored::Recorded);
}

#[tokio::test]
async fn the_stored_bytes_quota_holds_under_concurrent_inserts_on_sqlite_and_postgres() {
    let dir = fresh_dir("bytes-sqlite");
    byte_quota_holds_under_concurrent_inserts(&format!("sqlite://{}?mode=rwc", dir.join("q.db").display()))
        .await;
    byte_quota_holds_under_concurrent_inserts(&fresh_database().await).await;
}

#[tokio::test]
async fn an_upload_past_the_tenants_stored_bytes_gets_413_naming_the_setting() {
    let subject = demo_inputs().join("subject.nii.gz");
    let size = std::fs::metadata(&subject).unwrap().len();
    let dir = fresh_dir("storage-quota");
    let ta = create_token(&dir, "hospital-a");
    let tb = create_token(&dir, "hospital-b");
    // Room for one subject, not two.
    let quota = (size * 3 / 2).to_string();
    let mut app = spawn_app_with(
        &dir,
        &[
            ("ATLASMORPH_WORKERS", "0"),
            ("ATLASMORPH_REQUIRE_AUTH", "true"),
            ("ATLASMORPH_MAX_STORED_BYTES_PER_TENANT", quota.as_str()),
        ],
    )
    .await;
    app.token = Some(ta.clone());
    let first = app.upload_nifti(&subject).await;
    let stored_before = app.stored_files();
    let r = app.post_bytes("/v1/volumes", "application/octet-stream", std::fs::read(&subject).unwrap()).await;
    assert_eq!(r.headers().get("content-type").unwrap(), "application/problem+json");
    let body: Value = r.json().await.unwrap();
    assert_eq!(
        (body["status"].as_u64(), body["code"].as_str()),
        (Some(413), Some("storage_quota")),
        "{body}"
    );
    let detail = body["detail"].as_str().unwrap();
    assert!(detail.contains(&format!("max_stored_bytes_per_tenant = {quota}")), "{detail}");
    assert!(detail.contains(&format!("stores {size} bytes")), "{detail}");
    // Nothing of the refused upload stays behind.
    assert_eq!(app.stored_files(), stored_before);

    // Another tenant is not affected.
    app.token = Some(tb);
    app.upload_nifti(&subject).await;

    // Deleting the first volume makes room again.
    app.token = Some(ta);
    assert_eq!(app.delete(&format!("/v1/volumes/{}", first["id"].as_str().unwrap())).await.status(), 204);
    app.upload_nifti(&subject).await;
}
