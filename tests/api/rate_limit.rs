//! Per-tenant request rate limit (issue 10, item 4): a tenant over its rate gets 429
//! `rate_limited` (problem+json, `Retry-After`) on every route that takes its token, while other
//! tenants and the unauthenticated operations are not affected.

use std::time::Duration;

use serde_json::{json, Value};

use crate::helpers::*;

#[tokio::test]
async fn a_tenant_over_its_rate_gets_429_with_retry_after_and_others_are_not_affected() {
    let dir = fresh_dir("rate-limit");
    let ta = create_token(&dir, "hospital-a");
    let tb = create_token(&dir, "hospital-b");
    // A burst of 3, then one request every 2 s.
    let mut app = spawn_app_with(
        &dir,
        &[
            ("ATLASMORPH_WORKERS", "0"),
            ("ATLASMORPH_REQUIRE_AUTH", "true"),
            ("ATLASMORPH_TENANT_REQUESTS_PER_SECOND", "0.5"),
            ("ATLASMORPH_TENANT_REQUEST_BURST", "3"),
        ],
    )
    .await;
    app.token = Some(ta.clone());
    for i in 0..3 {
        let r = app.get("/v1/jobs").await;
        assert_eq!(r.status(), 200, "request {i} of the burst");
    }
    let r = app.get("/v1/jobs").await;
    let retry_after: u64 =
        r.headers().get("retry-after").and_then(|v| v.to_str().ok()).and_then(|v| v.parse().ok()).unwrap();
    assert_eq!(r.headers().get("content-type").unwrap(), "application/problem+json");
    let body: Value = r.json().await.unwrap();
    assert_eq!((body["status"].as_u64(), body["code"].as_str()), (Some(429), Some("rate_limited")), "{body}");
    let detail = body["detail"].as_str().unwrap();
    assert!(detail.contains("tenant_requests_per_second = 0.5"), "{detail}");
    assert!(detail.contains("tenant_request_burst = 3"), "{detail}");
    // The next token is 2 s away (less the few ms the requests took): announced as 2 s.
    assert_eq!(retry_after, 2, "{body}");

    // Every route that takes the token counts: a job post and an upload are refused too.
    let (s, c) = problem(app.post_json("/v1/jobs", &json!({"atlas_id": "demo-tongue"})).await).await;
    assert_eq!((s, c.as_str()), (429, "rate_limited"));
    let (s, c) = problem(app.post_bytes("/v1/volumes", "application/octet-stream", vec![0; 10]).await).await;
    assert_eq!((s, c.as_str()), (429, "rate_limited"));

    // Another tenant has its own bucket; unauthenticated operations take none.
    app.token = Some(tb);
    for _ in 0..3 {
        assert_eq!(app.get("/v1/atlases").await.status(), 200);
    }
    for _ in 0..20 {
        assert_eq!(app.client.get(app.url("/healthz")).send().await.unwrap().status(), 200);
    }

    // After Retry-After, the first tenant is served again.
    tokio::time::sleep(Duration::from_secs(retry_after)).await;
    app.token = Some(ta);
    assert_eq!(app.get("/v1/jobs").await.status(), 200);
}
