//! Browser and network edges (issue 10, item 4): content types, DNS rebinding, cross-origin
//! posts, `/metrics` behind the token or on its own `metrics_listen`, `Bearer` in any case.

use reqwest::multipart::Form;
use serde_json::json;

use crate::helpers::*;

#[tokio::test]
async fn a_foreign_page_cannot_create_jobs_or_upload() {
    let app = spawn_app().await;
    let v = app.upload_nifti(&demo_inputs().join("subject.nii.gz")).await;
    let body = serde_json::to_vec(&json!({"atlas_id": "demo-tongue", "subject_volume_id": v["id"]})).unwrap();
    let post = |ct: &str, host: Option<&str>, origin: Option<&str>| {
        let mut r = app.client.post(app.url("/v1/jobs")).header("content-type", ct).body(body.clone());
        if let Some(h) = host {
            r = r.header("host", h);
        }
        if let Some(o) = origin {
            r = r.header("origin", o);
        }
        r.send()
    };
    // The attack: text/plain with a foreign Origin and Host (a rebound DNS name).
    let r = post("text/plain", Some("evil.example:8080"), Some("http://evil.example:8080")).await.unwrap();
    assert_eq!(problem(r).await, (421, "unknown_host".into()));
    // The right Host but a foreign Origin (a page posting to http://127.0.0.1:PORT).
    let host = app.base.strip_prefix("http://").unwrap().to_string();
    let r = post("application/json", None, Some("http://evil.example")).await.unwrap();
    assert_eq!(problem(r).await, (403, "cross_origin".into()));
    let form = Form::new().part("file", part(b"x".to_vec(), "x.dcm"));
    let r = app
        .client
        .post(app.url("/v1/volumes"))
        .header("origin", "null")
        .multipart(form)
        .send()
        .await
        .unwrap();
    assert_eq!(problem(r).await, (403, "cross_origin".into()));
    // No Origin (not a browser) but not JSON.
    let r = post("text/plain", None, None).await.unwrap();
    assert_eq!(problem(r).await, (415, "unsupported_media_type".into()));
    let list: serde_json::Value = app.get("/v1/jobs").await.json().await.unwrap();
    assert!(list["jobs"].as_array().unwrap().is_empty(), "{list}");
    // Same origin, JSON: accepted.
    let r = post("application/json", None, Some(&format!("http://{host}"))).await.unwrap();
    assert_eq!(r.status(), 202);
    let job: serde_json::Value = r.json().await.unwrap();
    // Cancel takes no body or JSON; text/plain is refused.
    let url = app.url(&format!("/v1/jobs/{}/cancel", job["id"].as_str().unwrap()));
    let r = app.client.post(&url).header("content-type", "text/plain").body("x").send().await.unwrap();
    assert_eq!(problem(r).await, (415, "unsupported_media_type".into()));
    let r = app.client.post(&url).send().await.unwrap();
    assert_eq!(r.status(), 202);
    // GETs from anywhere on this machine still work (the docs page, probes).
    assert_eq!(
        app.client.get(app.url("/healthz")).header("host", "localhost").send().await.unwrap().status(),
        200
    );
}

#[tokio::test]
async fn metrics_need_the_token_with_require_auth_and_bearer_is_case_insensitive() {
    let dir = fresh_dir("edges-auth");
    let token = create_token(&dir, "clinic");
    let app = spawn_app_with(&dir, &[("ATLASMORPH_REQUIRE_AUTH", "true")]).await;
    let (s, code) = problem(app.get("/metrics").await).await;
    assert_eq!((s, code.as_str()), (401, "unauthorized"));
    for scheme in ["Bearer", "bearer", "BEARER"] {
        let r = app
            .client
            .get(app.url("/metrics"))
            .header("authorization", format!("{scheme} {token}"))
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), 200, "{scheme}");
    }
    let r = app
        .client
        .get(app.url("/v1/jobs"))
        .header("authorization", format!("bearer {token}"))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    // Probes stay open.
    assert_eq!(app.get("/readyz").await.status(), 200);
    assert_eq!(app.get("/healthz").await.status(), 200);
}

#[tokio::test]
async fn a_separate_metrics_listen_serves_metrics_without_a_token_and_the_api_port_does_not() {
    let dir = fresh_dir("edges-metrics-listen");
    let token = create_token(&dir, "clinic");
    let mut app = spawn_app_with(
        &dir,
        &[("ATLASMORPH_REQUIRE_AUTH", "true"), ("ATLASMORPH_METRICS_LISTEN", "127.0.0.1:0")],
    )
    .await;
    let metrics_url = app.metrics_url.clone().expect("the server names its metrics address");
    assert!(
        metrics_url.starts_with("http://127.0.0.1:") && metrics_url.ends_with("/metrics"),
        "{metrics_url}"
    );
    assert_ne!(metrics_url, app.url("/metrics"));

    // The API port: no /metrics, with or without the token; the API itself works with it.
    assert_eq!(problem(app.get("/metrics").await).await, (404, "no_route".into()));
    assert_eq!(problem(app.get("/v1/jobs").await).await, (401, "unauthorized".into()));
    app.token = Some(token);
    assert_eq!(problem(app.get("/metrics").await).await, (404, "no_route".into()));
    assert_eq!(app.get("/v1/jobs").await.status(), 200);

    // The metrics port: /metrics without a token, the API's request counted; nothing else.
    let r = app.client.get(&metrics_url).send().await.unwrap();
    assert_eq!(r.status(), 200);
    assert!(r.headers()["content-type"].to_str().unwrap().starts_with("text/plain"));
    let text = r.text().await.unwrap();
    assert!(text.contains("atlasmorph_queue_depth 0\n"), "{text}");
    // The server's memory: resident bytes (a running server holds at least a few MB) and the
    // allocator's figures, which glibc reports.
    let gauge = |name: &str| -> f64 {
        let line = text.lines().find(|l| l.starts_with(name)).unwrap_or_else(|| panic!("{name}: {text}"));
        line[name.len()..].trim().parse().unwrap()
    };
    let resident = gauge("atlasmorph_process_resident_bytes ");
    assert!(resident > 4e6, "{resident}");
    if cfg!(all(target_os = "linux", target_env = "gnu")) {
        let in_use = gauge("atlasmorph_heap_in_use_bytes ");
        assert!(in_use > 1e5, "{in_use}");
        assert!(gauge("atlasmorph_heap_free_bytes ") >= 0.0);
    }
    assert!(
        text.lines().any(|l| l.starts_with("atlasmorph_http_request_duration_seconds_count")
            && l.contains("route=\"/v1/jobs\"")
            && l.contains("status=\"200\"")),
        "{text}"
    );
    let origin = metrics_url.trim_end_matches("/metrics");
    for path in ["/v1/jobs", "/healthz", "/openapi.json"] {
        let r = app.client.get(format!("{origin}{path}")).send().await.unwrap();
        assert_eq!(problem(r).await, (404, "no_route".into()), "{path}");
    }
    // A rebound DNS name cannot read it either.
    let r = app.client.get(&metrics_url).header("host", "evil.example").send().await.unwrap();
    assert_eq!(problem(r).await, (421, "unknown_host".into()));

    // A bad address, or the API's own, stops the start with one line.
    for (value, want) in
        [("9090", "metrics_listen must be empty or an address"), ("127.0.0.1:18080", "must differ")]
    {
        let out = std::process::Command::new(env!("CARGO_BIN_EXE_atlasmorph"))
            .args(["serve", "--listen", "127.0.0.1:18080", "--data-dir"])
            .arg(fresh_dir("edges-metrics-bad"))
            .env("ATLASMORPH_METRICS_LISTEN", value)
            .output()
            .unwrap();
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{value}: {stderr}");
        assert!(stderr.contains(want), "{value}: {stderr}");
    }
}
