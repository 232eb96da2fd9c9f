//! Outbound callbacks (issue 10, item 3): an allow-list, internal addresses refused unless allowed,
//! no redirects, an HMAC-SHA256 signature.

use std::time::Duration;

use axum::http::{HeaderMap, StatusCode};
use serde_json::{json, Value};
use sha2::{Digest, Sha256};

use crate::helpers::*;

/// What a receiver got: (path, signature header, body).
type Got = (String, Option<String>, Vec<u8>);

/// A receiver on loopback: `/hook` answers 200, `/redirect` answers 307 to `/stolen`.
async fn receiver() -> (u16, tokio::sync::mpsc::UnboundedReceiver<Got>) {
    let (tx, rx) = tokio::sync::mpsc::unbounded_channel();
    let record = move |path: &'static str| {
        let tx = tx.clone();
        move |headers: HeaderMap, body: axum::body::Bytes| {
            let tx = tx.clone();
            async move {
                let sig =
                    headers.get("x-atlasmorph-signature").and_then(|v| v.to_str().ok()).map(String::from);
                let _ = tx.send((path.to_string(), sig, body.to_vec()));
                if path == "/redirect" {
                    (StatusCode::TEMPORARY_REDIRECT, [("location", "/stolen")]).into_response()
                } else {
                    "ok".into_response()
                }
            }
        }
    };
    use axum::response::IntoResponse;
    let app = axum::Router::new()
        .route("/hook", axum::routing::post(record("/hook")))
        .route("/redirect", axum::routing::post(record("/redirect")))
        .route("/stolen", axum::routing::post(record("/stolen")));
    let l = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let port = l.local_addr().unwrap().port();
    tokio::spawn(async move { axum::serve(l, app).await.unwrap() });
    (port, rx)
}

fn hmac(key: &[u8], msg: &[u8]) -> String {
    let mut k = [0u8; 64];
    k[..key.len()].copy_from_slice(key);
    let inner = Sha256::new().chain_update(k.map(|b| b ^ 0x36)).chain_update(msg).finalize();
    let outer = Sha256::new().chain_update(k.map(|b| b ^ 0x5c)).chain_update(inner).finalize();
    outer.iter().map(|b| format!("{b:02x}")).collect()
}

async fn job_with(app: &TestApp, volume: &Value, url: &str) -> (u16, Value) {
    app.create_job(&json!({
        "atlas_id": "demo-tongue", "subject_volume_id": volume["id"], "params": quick_params(), "callback_url": url,
    }))
    .await
}

#[tokio::test]
async fn without_an_allow_list_callbacks_are_refused_saying_so() {
    let app = spawn_app().await;
    let v = app.upload_nifti(&demo_inputs().join("subject.nii.gz")).await;
    let (s, body) = job_with(&app, &v, "http://hooks.example.org/done").await;
    assert_eq!((s, body["code"].as_str()), (422, Some("invalid_params")), "{body}");
    assert!(body["detail"].as_str().unwrap().contains("callback_allowed_hosts is empty"), "{body}");
}

#[tokio::test]
async fn internal_and_unlisted_hosts_are_refused() {
    let (port, mut got) = receiver().await;
    let dir = fresh_dir("callbacks-blocked");
    // localhost and the metadata address are listed, but internal addresses are not allowed.
    let app = spawn_app_with(
        &dir,
        &[("ATLASMORPH_CALLBACK_ALLOWED_HOSTS", "localhost,127.0.0.1,169.254.169.254,hooks.example.org")],
    )
    .await;
    let v = app.upload_nifti(&demo_inputs().join("subject.nii.gz")).await;
    for (url, want) in [
        (format!("http://127.0.0.1:{port}/hook"), "internal address (127.0.0.1)"),
        ("http://169.254.169.254/latest/meta-data/".to_string(), "internal address (169.254.169.254)"),
        ("http://[::1]/hook".to_string(), "not in this server's callback_allowed_hosts"),
        ("http://cluster-svc.default.svc/hook".to_string(), "not in this server's callback_allowed_hosts"),
        ("https://hooks.example.org/".to_string(), "must be an http:// URL"),
    ] {
        let (s, body) = job_with(&app, &v, &url).await;
        assert_eq!((s, body["code"].as_str()), (422, Some("invalid_params")), "{url}: {body}");
        assert!(body["detail"].as_str().unwrap().contains(want), "{url}: {body}");
    }
    // A name is checked when it resolves: localhost is accepted at POST, refused at delivery.
    let (s, job) = job_with(&app, &v, &format!("http://localhost:{port}/hook")).await;
    assert_eq!(s, 202, "{job}");
    let id = job["id"].as_str().unwrap();
    app.wait_state(id, &["succeeded", "failed"], Duration::from_secs(120)).await;
    let t = std::time::Instant::now();
    loop {
        let metrics = app.get("/metrics").await.text().await.unwrap();
        if metrics.contains("atlasmorph_callbacks_total{outcome=\"blocked\"} 1") {
            break;
        }
        assert!(t.elapsed() < Duration::from_secs(20), "{metrics}");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    assert!(got.try_recv().is_err(), "the receiver on loopback was reached");
}

#[tokio::test]
async fn an_allowed_callback_is_signed_and_redirects_are_not_followed() {
    let (port, mut got) = receiver().await;
    let dir = fresh_dir("callbacks-signed");
    let app = spawn_app_with(
        &dir,
        &[
            ("ATLASMORPH_CALLBACK_ALLOWED_HOSTS", "127.0.0.1"),
            ("ATLASMORPH_CALLBACK_ALLOW_PRIVATE_ADDRESSES", "true"),
            ("ATLASMORPH_CALLBACK_SECRET", "s3cret"),
            ("ATLASMORPH_CALLBACK_ATTEMPTS", "1"),
        ],
    )
    .await;
    let v = app.upload_nifti(&demo_inputs().join("subject.nii.gz")).await;
    let (s, job) = job_with(&app, &v, &format!("http://127.0.0.1:{port}/hook")).await;
    assert_eq!(s, 202, "{job}");
    let (path, sig, body) =
        tokio::time::timeout(Duration::from_secs(120), got.recv()).await.unwrap().unwrap();
    assert_eq!(path, "/hook");
    let sent: Value = serde_json::from_slice(&body).unwrap();
    assert_eq!(sent["id"], job["id"]);
    let sig = sig.expect("signature header");
    let (t, v1) = sig.split_once(",v1=").unwrap();
    let t = t.strip_prefix("t=").unwrap();
    let mut msg = format!("{t}.").into_bytes();
    msg.extend_from_slice(&body);
    assert_eq!(v1, hmac(b"s3cret", &msg), "{sig}");

    // A 307 answer is not followed to /stolen.
    let (s, _) = job_with(&app, &v, &format!("http://127.0.0.1:{port}/redirect")).await;
    assert_eq!(s, 202);
    let (path, _, _) = tokio::time::timeout(Duration::from_secs(120), got.recv()).await.unwrap().unwrap();
    assert_eq!(path, "/redirect");
    tokio::time::sleep(Duration::from_millis(500)).await;
    assert!(got.try_recv().is_err(), "the redirect was followed");
}
