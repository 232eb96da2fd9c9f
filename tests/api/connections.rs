//! Connection edges (issue 10, item 4): header-read and idle timeouts, the connection cap, the
//! total request-body deadline, and bounded job event streams (per-tenant cap, end of stream for
//! a job that stays queued). Raw TCP where the point is what a misbehaving client does.

use std::time::Duration;

use serde_json::Value;
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::TcpStream;

use crate::helpers::*;

/// Generous bound on waits that must end because the server acts (never a speed assertion).
const SERVER_ACTS_WITHIN: Duration = Duration::from_secs(30);

fn addr(app: &TestApp) -> String {
    app.base.trim_start_matches("http://").to_string()
}

/// Read until the server closes the connection; the bytes it sent.
async fn read_to_close(s: &mut TcpStream) -> Vec<u8> {
    let mut out = Vec::new();
    let r = tokio::time::timeout(SERVER_ACTS_WITHIN, async {
        let mut buf = [0u8; 4096];
        loop {
            match s.read(&mut buf).await {
                Ok(0) | Err(_) => break,
                Ok(n) => out.extend_from_slice(&buf[..n]),
            }
        }
    })
    .await;
    assert!(r.is_ok(), "the server kept the connection open; it sent {:?}", String::from_utf8_lossy(&out));
    out
}

/// Status and JSON body of a raw HTTP/1.1 response.
fn parse_response(raw: &[u8]) -> (u16, Value) {
    let text = String::from_utf8_lossy(raw);
    let status = text.split(' ').nth(1).and_then(|s| s.parse().ok()).unwrap_or(0);
    let body = text.split_once("\r\n\r\n").map(|(_, b)| b).unwrap_or("");
    // A chunked body: take the JSON object inside.
    let json = match (body.find('{'), body.rfind('}')) {
        (Some(a), Some(b)) if b > a => serde_json::from_str(&body[a..=b]).unwrap_or(Value::Null),
        _ => Value::Null,
    };
    (status, json)
}

#[tokio::test]
async fn slow_headers_and_idle_connections_are_closed() {
    let dir = fresh_dir("conn-timeouts");
    let app = spawn_app_with(
        &dir,
        &[("ATLASMORPH_HEADER_READ_TIMEOUT_SECONDS", "1"), ("ATLASMORPH_IDLE_TIMEOUT_SECONDS", "2")],
    )
    .await;

    // A slowloris client: a header line every 200 ms, never the blank line that ends the head.
    let mut slow = TcpStream::connect(addr(&app)).await.unwrap();
    slow.write_all(b"GET /healthz HTTP/1.1\r\nHost: 127.0.0.1\r\n").await.unwrap();
    let dripped = tokio::time::timeout(SERVER_ACTS_WITHIN, async {
        let mut lines = 0u32;
        loop {
            tokio::time::sleep(Duration::from_millis(200)).await;
            if slow.write_all(b"X-Slow: 1\r\n").await.is_err() {
                return lines;
            }
            let mut probe = [0u8; 1];
            if let Ok(Ok(0)) = tokio::time::timeout(Duration::from_millis(1), slow.read(&mut probe)).await {
                return lines;
            }
            lines += 1;
        }
    })
    .await;
    let lines = dripped.expect("a head that never ends was not cut off");
    assert!(lines >= 1, "the connection was closed before the head had time to arrive");

    // A silent connection is closed without an answer.
    let mut silent = TcpStream::connect(addr(&app)).await.unwrap();
    assert!(read_to_close(&mut silent).await.is_empty());

    // A kept-alive connection: its request is answered, then it is closed once idle.
    let mut kept = TcpStream::connect(addr(&app)).await.unwrap();
    kept.write_all(b"GET /healthz HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n").await.unwrap();
    let raw = read_to_close(&mut kept).await;
    let (status, _) = parse_response(&raw);
    assert_eq!(status, 200, "{}", String::from_utf8_lossy(&raw));

    // Ordinary clients are unaffected.
    assert_eq!(unpooled_client().get(app.url("/healthz")).send().await.unwrap().status(), 200);
}

/// A connection the server is serving and keeps busy: an upload whose body never comes (the
/// `100 Continue` shows the handler is reading it).
async fn busy_connection(app: &TestApp) -> TcpStream {
    let mut s = TcpStream::connect(addr(app)).await.unwrap();
    s.write_all(
        b"POST /v1/volumes HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: application/octet-stream\r\n\
          Content-Length: 1000\r\nExpect: 100-continue\r\n\r\n",
    )
    .await
    .unwrap();
    let mut buf = [0u8; 64];
    let n = tokio::time::timeout(SERVER_ACTS_WITHIN, s.read(&mut buf))
        .await
        .expect("the connection was never served")
        .unwrap();
    assert!(String::from_utf8_lossy(&buf[..n]).starts_with("HTTP/1.1 100"), "{:?}", &buf[..n]);
    s
}

fn unpooled_client() -> reqwest::Client {
    http_client(reqwest::Client::builder().pool_max_idle_per_host(0))
}

#[tokio::test]
async fn connections_beyond_the_cap_wait_for_a_free_one() {
    let dir = fresh_dir("conn-cap");
    // Idle connections (the readiness probe's) close after 1 s; busy ones have no timer.
    let app = spawn_app_with(
        &dir,
        &[("ATLASMORPH_MAX_CONNECTIONS", "2"), ("ATLASMORPH_IDLE_TIMEOUT_SECONDS", "1")],
    )
    .await;
    let first = busy_connection(&app).await;
    let _second = busy_connection(&app).await;
    // A third client is not served while both are open...
    let third = tokio::spawn({
        let url = app.url("/healthz");
        async move { unpooled_client().get(url).send().await.map(|r| r.status().as_u16()) }
    });
    tokio::time::sleep(Duration::from_millis(500)).await;
    assert!(!third.is_finished(), "a third connection was served while two were open");
    // ...and is once one closes.
    drop(first);
    let status = tokio::time::timeout(SERVER_ACTS_WITHIN, third).await.expect("never served").unwrap();
    assert_eq!(status.unwrap(), 200);
}

#[tokio::test]
async fn a_body_that_trickles_in_past_the_deadline_gets_408() {
    let dir = fresh_dir("conn-body-deadline");
    let app = spawn_app_with(
        &dir,
        &[("ATLASMORPH_BODY_DEADLINE_SECONDS", "2"), ("ATLASMORPH_BODY_STALL_TIMEOUT_SECONDS", "60")],
    )
    .await;
    let s = TcpStream::connect(addr(&app)).await.unwrap();
    let (mut rd, mut wr) = s.into_split();
    wr.write_all(
        b"POST /v1/volumes HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: application/octet-stream\r\n\
          Content-Length: 10000000\r\n\r\n",
    )
    .await
    .unwrap();
    // 100 bytes every 100 ms: never a stall, but it would take well over the 2 s deadline.
    let writer = tokio::spawn(async move {
        for _ in 0..100_000 {
            if wr.write_all(&[0u8; 100]).await.is_err() {
                return;
            }
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
    });
    let mut raw = Vec::new();
    let read = tokio::time::timeout(SERVER_ACTS_WITHIN, async {
        let mut buf = [0u8; 4096];
        while !String::from_utf8_lossy(&raw).contains('}') {
            match rd.read(&mut buf).await {
                Ok(0) | Err(_) => break,
                Ok(n) => raw.extend_from_slice(&buf[..n]),
            }
        }
    })
    .await;
    writer.abort();
    assert!(read.is_ok(), "no answer to a body past its deadline");
    let (status, body) = parse_response(&raw);
    assert_eq!(
        (status, body["code"].as_str()),
        (408, Some("body_timeout")),
        "{}",
        String::from_utf8_lossy(&raw)
    );
    assert!(body["detail"].as_str().unwrap().contains("body_deadline_seconds"), "{body}");
}

#[tokio::test]
async fn event_streams_are_capped_per_tenant_and_end_for_a_job_that_stays_queued() {
    let dir = fresh_dir("conn-sse");
    // No workers: the job stays queued.
    let app = spawn_app_with(
        &dir,
        &[
            ("ATLASMORPH_WORKERS", "0"),
            ("ATLASMORPH_MAX_SSE_STREAMS_PER_TENANT", "2"),
            ("ATLASMORPH_SSE_NOT_RUNNING_SECONDS", "2"),
        ],
    )
    .await;
    let subject = app.upload_nifti(&demo_inputs().join("subject.nii.gz")).await;
    let (status, job) = app.create_job(&demo_job(&subject)).await;
    assert_eq!(status, 202, "{job}");
    let path = format!("/v1/jobs/{}/events", job["id"].as_str().unwrap());

    let first = app.get(&path).await;
    let second = app.get(&path).await;
    assert_eq!((first.status().as_u16(), second.status().as_u16()), (200, 200));
    let third = app.get(&path).await;
    assert_eq!(third.headers().get("retry-after").map(|v| v.to_str().unwrap().to_string()), Some("5".into()));
    let body: Value = third.json().await.unwrap();
    assert_eq!(
        (body["status"].as_u64(), body["code"].as_str()),
        (Some(429), Some("too_many_streams")),
        "{body}"
    );
    assert!(body["detail"].as_str().unwrap().contains("max_sse_streams_per_tenant"), "{body}");

    // Both streams end by themselves: the queued event, then `end` with the reason.
    for stream in [first, second] {
        let text = tokio::time::timeout(SERVER_ACTS_WITHIN, stream.text())
            .await
            .expect("the stream of a queued job never ended")
            .unwrap();
        let events: Vec<&str> = text.lines().filter_map(|l| l.strip_prefix("event: ")).collect();
        assert_eq!(events, ["job", "end"], "{text}");
        assert!(text.contains("\"state\":\"queued\""), "{text}");
        assert!(text.contains("data: {\"reason\":\"not_running\"}"), "{text}");
    }
    // The slots are free again.
    assert_eq!(app.get(&path).await.status(), 200);
}
