//! Outbound callbacks (issue 10, item 3): an allow-list, internal addresses refused unless allowed,
//! no redirects, an HMAC-SHA256 signature.

use std::sync::{Arc, Mutex};
use std::time::Duration;

use axum::http::{HeaderMap, StatusCode};
use serde_json::{json, Value};
use sha2::{Digest, Sha256};

use crate::helpers::*;

/// What a receiver got: (path, signature header, body, when).
type Got = (String, Option<String>, Vec<u8>, std::time::Instant);

/// Every request a receiver got, in order.
#[derive(Clone, Default)]
struct Hits(Arc<Mutex<Vec<Got>>>);

impl Hits {
    fn all(&self) -> Vec<Got> {
        self.0.lock().unwrap().clone()
    }

    fn paths(&self) -> Vec<String> {
        self.all().into_iter().map(|g| g.0).collect()
    }
}

/// A receiver's app, recording every request: `/hook` answers 200, `/redirect` answers 307 to
/// `/stolen`, `/flaky/N` answers 503 to its first N requests and 200 after.
fn receiver_app(hits: Hits) -> axum::Router {
    use axum::response::IntoResponse;
    axum::Router::new().fallback(move |uri: axum::http::Uri, headers: HeaderMap, body: axum::body::Bytes| {
        let h = hits.clone();
        async move {
            let path = uri.path().to_string();
            let sig = headers.get("x-atlasmorph-signature").and_then(|v| v.to_str().ok()).map(String::from);
            let earlier = {
                let mut all = h.0.lock().unwrap();
                let earlier = all.iter().filter(|g| g.0 == path).count();
                all.push((path.clone(), sig, body.to_vec(), std::time::Instant::now()));
                earlier
            };
            if path == "/redirect" {
                (StatusCode::TEMPORARY_REDIRECT, [("location", "/stolen")]).into_response()
            } else if let Some(n) = path.strip_prefix("/flaky/").and_then(|n| n.parse::<usize>().ok()) {
                if earlier < n {
                    StatusCode::SERVICE_UNAVAILABLE.into_response()
                } else {
                    "ok".into_response()
                }
            } else {
                "ok".into_response()
            }
        }
    })
}

/// A plain-http receiver on loopback ([`receiver_app`]).
async fn receiver() -> (u16, Hits) {
    let hits = Hits::default();
    let app = receiver_app(hits.clone());
    let l = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let port = l.local_addr().unwrap().port();
    tokio::spawn(async move { axum::serve(l, app).await.unwrap() });
    (port, hits)
}

/// A certificate authority made for one test, and a server certificate for 127.0.0.1 it signs.
struct TestPki {
    /// The CA certificate (PEM), what a client is told to trust.
    ca_pem: String,
    /// The server certificate chain and key.
    chain: Vec<rustls::pki_types::CertificateDer<'static>>,
    key: rustls::pki_types::PrivateKeyDer<'static>,
}

fn test_pki(name: &str) -> TestPki {
    use rcgen::{
        BasicConstraints, CertificateParams, CertifiedIssuer, DnType, IsCa, KeyPair, KeyUsagePurpose,
    };
    let mut ca = CertificateParams::new(Vec::<String>::new()).unwrap();
    ca.is_ca = IsCa::Ca(BasicConstraints::Unconstrained);
    ca.distinguished_name.push(DnType::CommonName, format!("{name} test CA"));
    ca.key_usages =
        vec![KeyUsagePurpose::KeyCertSign, KeyUsagePurpose::CrlSign, KeyUsagePurpose::DigitalSignature];
    let ca = CertifiedIssuer::self_signed(ca, KeyPair::generate().unwrap()).unwrap();
    let leaf_key = KeyPair::generate().unwrap();
    let mut leaf = CertificateParams::new(vec!["127.0.0.1".to_string(), "localhost".to_string()]).unwrap();
    leaf.distinguished_name.push(DnType::CommonName, "127.0.0.1");
    let leaf = leaf.signed_by(&leaf_key, &*ca).unwrap();
    TestPki {
        ca_pem: ca.pem(),
        chain: vec![leaf.der().clone(), ca.der().clone()],
        key: rustls::pki_types::PrivateKeyDer::Pkcs8(leaf_key.serialize_der().into()),
    }
}

/// An https receiver on loopback ([`receiver_app`]) presenting `pki`'s server certificate; also
/// counts TLS handshakes that failed (a client that did not trust it).
async fn tls_receiver(pki: &TestPki) -> (u16, Hits, Arc<std::sync::atomic::AtomicUsize>) {
    use hyper_util::rt::TokioIo;
    let provider = Arc::new(atlasmorph::service::jobs::callback_tls::ring_provider());
    let config = rustls::ServerConfig::builder_with_provider(provider)
        .with_safe_default_protocol_versions()
        .unwrap()
        .with_no_client_auth()
        .with_single_cert(pki.chain.clone(), pki.key.clone_key())
        .unwrap();
    let acceptor = tokio_rustls::TlsAcceptor::from(Arc::new(config));
    let hits = Hits::default();
    let refused = Arc::new(std::sync::atomic::AtomicUsize::new(0));
    let app = receiver_app(hits.clone());
    let l = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let port = l.local_addr().unwrap().port();
    let r = refused.clone();
    tokio::spawn(async move {
        loop {
            let Ok((tcp, _)) = l.accept().await else { return };
            let (acceptor, app, r) = (acceptor.clone(), app.clone(), r.clone());
            tokio::spawn(async move {
                let Ok(tls) = acceptor.accept(tcp).await else {
                    r.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
                    return;
                };
                let service = hyper_util::service::TowerToHyperService::new(app);
                let _ = hyper::server::conn::http1::Builder::new()
                    .serve_connection(TokioIo::new(tls), service)
                    .await;
            });
        }
    });
    (port, hits, refused)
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
    let (port, got) = receiver().await;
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
        ("ftp://hooks.example.org/".to_string(), "must be an http:// or https:// URL"),
        (format!("https://127.0.0.1:{port}/hook"), "internal address (127.0.0.1)"),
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
    wait_callbacks(&app, "blocked", 1).await;
    assert!(got.all().is_empty(), "the receiver on loopback was reached: {:?}", got.paths());
}

#[tokio::test]
async fn an_allowed_callback_is_signed_and_redirects_are_not_followed() {
    let (port, got) = receiver().await;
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
    wait_callbacks(&app, "delivered", 1).await;
    let hits = got.all();
    assert_eq!(got.paths(), ["/hook"], "one delivery");
    let (_, sig, body, _) = &hits[0];
    let sent: Value = serde_json::from_slice(body).unwrap();
    assert_eq!(sent["id"], job["id"]);
    assert_eq!(sent["state"], "succeeded");
    let sig = sig.as_deref().expect("signature header");
    let (t, v1) = sig.split_once(",v1=").unwrap();
    let t = t.strip_prefix("t=").unwrap();
    let mut msg = format!("{t}.").into_bytes();
    msg.extend_from_slice(body);
    assert_eq!(v1, hmac(b"s3cret", &msg), "{sig}");

    // A 307 answer is not followed to /stolen (and with one attempt, not retried).
    let (s, _) = job_with(&app, &v, &format!("http://127.0.0.1:{port}/redirect")).await;
    assert_eq!(s, 202);
    wait_callbacks(&app, "abandoned", 1).await;
    assert_eq!(got.paths(), ["/hook", "/redirect"], "the redirect was followed or retried");
}

#[tokio::test]
async fn a_failing_receiver_is_retried_with_back_off_until_the_attempts_run_out() {
    let (port, got) = receiver().await;
    let dir = fresh_dir("callbacks-retry");
    let app = spawn_app_with(
        &dir,
        &[
            ("ATLASMORPH_CALLBACK_ALLOWED_HOSTS", "127.0.0.1"),
            ("ATLASMORPH_CALLBACK_ALLOW_PRIVATE_ADDRESSES", "true"),
            ("ATLASMORPH_CALLBACK_ATTEMPTS", "3"),
            ("ATLASMORPH_CALLBACK_BACKOFF_SECONDS", "0.3"),
        ],
    )
    .await;
    let v = app.upload_nifti(&demo_inputs().join("subject.nii.gz")).await;
    // Fails twice, then takes it: the third attempt delivers.
    let (s, job) = job_with(&app, &v, &format!("http://127.0.0.1:{port}/flaky/2")).await;
    assert_eq!(s, 202, "{job}");
    wait_callbacks(&app, "delivered", 1).await;
    let hits = got.all();
    assert_eq!(got.paths(), ["/flaky/2"; 3]);
    assert!(hits.iter().all(|h| h.2 == hits[0].2), "the retries sent another body");
    let sent: Value = serde_json::from_slice(&hits[0].2).unwrap();
    assert_eq!((sent["id"].as_str(), sent["state"].as_str()), (job["id"].as_str(), Some("succeeded")));
    // The back-off doubles: at least 0.3 s, then 0.6 s between the attempts.
    let gaps: Vec<f64> = hits.windows(2).map(|w| (w[1].3 - w[0].3).as_secs_f64()).collect();
    assert!(gaps[0] >= 0.29 && gaps[1] >= 0.59, "gaps {gaps:?}");

    // Always failing: three attempts, then abandoned (and nothing more).
    let (s, _) = job_with(&app, &v, &format!("http://127.0.0.1:{port}/flaky/99")).await;
    assert_eq!(s, 202);
    wait_callbacks(&app, "abandoned", 1).await;
    let paths = got.paths();
    assert_eq!(&paths[3..], ["/flaky/99"; 3], "{paths:?}");
    let metrics = app.get("/metrics").await.text().await.unwrap();
    assert!(metrics.contains("atlasmorph_callbacks_total{outcome=\"delivered\"} 1\n"), "{metrics}");
}

#[tokio::test]
async fn https_callbacks_are_verified_against_the_configured_ca() {
    // One receiver whose certificate chains to the CA in callback_ca_file, one signed by a CA the
    // server was not told about.
    let trusted = test_pki("trusted");
    let stranger = test_pki("stranger");
    let (good_port, good, good_refused) = tls_receiver(&trusted).await;
    let (bad_port, bad, bad_refused) = tls_receiver(&stranger).await;
    let dir = fresh_dir("callbacks-https");
    let ca_file = dir.join("callback-ca.pem");
    std::fs::write(&ca_file, &trusted.ca_pem).unwrap();
    let app = spawn_app_with(
        &dir,
        &[
            ("ATLASMORPH_CALLBACK_ALLOWED_HOSTS", "127.0.0.1"),
            ("ATLASMORPH_CALLBACK_ALLOW_PRIVATE_ADDRESSES", "true"),
            ("ATLASMORPH_CALLBACK_CA_FILE", ca_file.to_str().unwrap()),
            ("ATLASMORPH_CALLBACK_SECRET", "s3cret"),
            ("ATLASMORPH_CALLBACK_ATTEMPTS", "1"),
        ],
    )
    .await;
    let v = app.upload_nifti(&demo_inputs().join("subject.nii.gz")).await;
    let (s, job) = job_with(&app, &v, &format!("https://127.0.0.1:{good_port}/hook")).await;
    assert_eq!(s, 202, "{job}");
    wait_callbacks(&app, "delivered", 1).await;
    assert_eq!(good.paths(), ["/hook"], "one delivery over TLS");
    let (_, sig, body, _) = &good.all()[0];
    let sent: Value = serde_json::from_slice(body).unwrap();
    assert_eq!((sent["id"].as_str(), sent["state"].as_str()), (job["id"].as_str(), Some("succeeded")));
    let (t, v1) = sig.as_deref().expect("signature header").split_once(",v1=").unwrap();
    let mut msg = format!("{}.", t.strip_prefix("t=").unwrap()).into_bytes();
    msg.extend_from_slice(body);
    assert_eq!(v1, hmac(b"s3cret", &msg));
    assert_eq!(good_refused.load(std::sync::atomic::Ordering::SeqCst), 0);

    // The stranger's certificate is refused in the handshake: no request reaches it.
    let (s, _) = job_with(&app, &v, &format!("https://127.0.0.1:{bad_port}/hook")).await;
    assert_eq!(s, 202);
    wait_callbacks(&app, "abandoned", 1).await;
    assert!(bad.all().is_empty(), "a receiver with an untrusted certificate got {:?}", bad.paths());
    // The receiver may note the client's alert just after the client gave up.
    let t = std::time::Instant::now();
    while bad_refused.load(std::sync::atomic::Ordering::SeqCst) == 0 && t.elapsed() < Duration::from_secs(20)
    {
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    assert_eq!(bad_refused.load(std::sync::atomic::Ordering::SeqCst), 1, "one failed handshake");

    // A server with an unusable CA file does not start, and says why.
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_atlasmorph"))
        .args(["serve", "--listen", "127.0.0.1:0", "--data-dir"])
        .arg(fresh_dir("callbacks-bad-ca"))
        .env("ATLASMORPH_CALLBACK_CA_FILE", dir.join("server.log"))
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && stderr.contains("no PEM certificate"), "{stderr}");
}
