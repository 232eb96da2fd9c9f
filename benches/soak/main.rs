//! The soak client (issue 10, item 9; `benches/soak/README.md`): `--clients` clients against a
//! running `atlasmorph serve` for `--seconds`, mixing polls, listings, uploads (each deleted
//! again), bad requests and a few clients that keep jobs running. It samples the server's memory
//! from `/proc/PID/status` and prints latency percentiles per kind of request, status counts and
//! errors; `--json FILE` writes the same figures. Not a test: it asserts nothing.

use std::collections::BTreeMap;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use serde_json::{json, Value};

/// Clients that keep one job each in flight (post, poll until it ends, download the mesh).
const JOB_CLIENTS: usize = 4;
/// Think time between two requests of a client (ms, uniform).
const THINK_MS: (u64, u64) = (20, 180);
/// A request taking longer than this counts as a transport error.
const REQUEST_TIMEOUT: Duration = Duration::from_secs(60);

struct Args {
    base: String,
    clients: usize,
    seconds: u64,
    subject: std::path::PathBuf,
    pid: u32,
    json: Option<std::path::PathBuf>,
}

fn args() -> Args {
    let mut a = Args {
        base: String::new(),
        clients: 100,
        seconds: 600,
        subject: Default::default(),
        pid: 0,
        json: None,
    };
    let mut it = std::env::args().skip(1);
    while let Some(k) = it.next() {
        let v = it.next().unwrap_or_else(|| panic!("{k} needs a value"));
        match k.as_str() {
            "--base" => a.base = v,
            "--clients" => a.clients = v.parse().expect("--clients N"),
            "--seconds" => a.seconds = v.parse().expect("--seconds S"),
            "--subject" => a.subject = v.into(),
            "--pid" => a.pid = v.parse().expect("--pid PID"),
            "--json" => a.json = Some(v.into()),
            _ => panic!("unknown argument {k}"),
        }
    }
    assert!(
        !a.base.is_empty() && a.pid > 0,
        "usage: soak --base URL --pid PID --subject FILE [--clients N] [--seconds S] [--json FILE]"
    );
    a
}

/// What one kind of request saw.
#[derive(Default)]
struct Kind {
    /// Latency of every answered request (µs).
    micros: Vec<u64>,
    statuses: BTreeMap<u16, u64>,
    /// No answer: connection refused or reset, or [`REQUEST_TIMEOUT`].
    transport_errors: u64,
    /// Answered, but not with a status this request should get.
    unexpected: u64,
}

#[derive(Default)]
struct Stats(BTreeMap<&'static str, Kind>);

impl Stats {
    fn record(
        &mut self,
        kind: &'static str,
        took: Duration,
        result: &Result<u16, String>,
        expect: fn(u16) -> bool,
    ) {
        let k = self.0.entry(kind).or_default();
        match result {
            Ok(s) => {
                k.micros.push(took.as_micros() as u64);
                *k.statuses.entry(*s).or_default() += 1;
                if !expect(*s) {
                    k.unexpected += 1;
                }
            }
            Err(_) => k.transport_errors += 1,
        }
    }

    fn merge(&mut self, other: Stats) {
        for (name, k) in other.0 {
            let mine = self.0.entry(name).or_default();
            mine.micros.extend(k.micros);
            for (s, n) in k.statuses {
                *mine.statuses.entry(s).or_default() += n;
            }
            mine.transport_errors += k.transport_errors;
            mine.unexpected += k.unexpected;
        }
    }
}

fn percentile(sorted: &[u64], p: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let i = ((p / 100.0) * (sorted.len() - 1) as f64).round() as usize;
    sorted[i] as f64 / 1000.0
}

/// A small deterministic generator per client (xorshift64*).
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545_F491_4F6C_DD1D)
    }
    fn below(&mut self, n: u64) -> u64 {
        self.next() % n.max(1)
    }
}

fn ok2xx(s: u16) -> bool {
    (200..300).contains(&s)
}
fn is4xx(s: u16) -> bool {
    (400..500).contains(&s)
}

struct Shared {
    base: String,
    client: reqwest::Client,
    subject: Vec<u8>,
    jobs: Mutex<Vec<String>>,
    stop: AtomicBool,
}

/// Send and time one request; the status, or why there was none.
async fn send(r: reqwest::RequestBuilder) -> (Duration, Result<u16, String>, Option<Value>) {
    let t = Instant::now();
    match r.send().await {
        Ok(resp) => {
            let s = resp.status().as_u16();
            // Read the whole body: its time is part of the latency.
            let body = resp.bytes().await;
            let took = t.elapsed();
            match body {
                Ok(b) => (took, Ok(s), serde_json::from_slice(&b).ok()),
                Err(e) => (took, Err(e.to_string()), None),
            }
        }
        Err(e) => (t.elapsed(), Err(e.to_string()), None),
    }
}

/// The 234-byte DICOM file whose (0042,0011) element claims 4 GiB (the attack).
fn dicom_bomb() -> Vec<u8> {
    let uid = b"1.2.840.10008.1.2.1\0";
    let mut b = vec![0u8; 128];
    b.extend_from_slice(b"DICM");
    b.extend_from_slice(&[0x02, 0x00, 0x00, 0x00, b'U', b'L', 4, 0]);
    b.extend_from_slice(&(8 + uid.len() as u32).to_le_bytes());
    b.extend_from_slice(&[0x02, 0x00, 0x10, 0x00, b'U', b'I']);
    b.extend_from_slice(&(uid.len() as u16).to_le_bytes());
    b.extend_from_slice(uid);
    b.extend_from_slice(&[0x42, 0x00, 0x11, 0x00, b'O', b'B', 0, 0]);
    b.extend_from_slice(&0xFFFF_FFF0u32.to_le_bytes());
    b.resize(234, 0x20);
    b
}

async fn upload(sh: &Shared, stats: &mut Stats) -> Option<String> {
    let r = sh
        .client
        .post(format!("{}/v1/volumes", sh.base))
        .header("content-type", "application/octet-stream")
        .body(sh.subject.clone());
    let (took, res, body) = send(r).await;
    stats.record("upload", took, &res, |s| s == 201);
    body.and_then(|b| b["volumes"][0]["id"].as_str().map(String::from))
}

/// One client that keeps a job running: upload a subject, then post, poll, download, repeat.
async fn job_client(sh: Arc<Shared>, mut rng: Rng) -> Stats {
    let mut stats = Stats::default();
    let mut volume = None;
    while !sh.stop.load(Ordering::Relaxed) {
        if volume.is_none() {
            volume = upload(&sh, &mut stats).await;
            if volume.is_none() {
                tokio::time::sleep(Duration::from_secs(1)).await;
                continue;
            }
        }
        let job = json!({"atlas_id": "demo-tongue", "subject_volume_id": volume});
        let (took, res, body) = send(sh.client.post(format!("{}/v1/jobs", sh.base)).json(&job)).await;
        stats.record("job_post", took, &res, |s| s == 202);
        let Some(id) = body.and_then(|b| b["id"].as_str().map(String::from)) else {
            tokio::time::sleep(Duration::from_secs(1)).await;
            continue;
        };
        sh.jobs.lock().unwrap().push(id.clone());
        loop {
            tokio::time::sleep(Duration::from_millis(500 + rng.below(500))).await;
            let (took, res, body) = send(sh.client.get(format!("{}/v1/jobs/{id}", sh.base))).await;
            stats.record("job_poll", took, &res, |s| s == 200);
            let state = body.as_ref().and_then(|b| b["state"].as_str().map(String::from)).unwrap_or_default();
            if ["succeeded", "failed", "cancelled"].contains(&state.as_str()) {
                let name: &'static str = match state.as_str() {
                    "succeeded" => "jobs_succeeded",
                    "failed" => "jobs_failed",
                    _ => "jobs_cancelled",
                };
                *stats.0.entry(name).or_default().statuses.entry(0).or_default() += 1;
                if state == "succeeded" {
                    let (took, res, _) = send(sh.client.get(format!("{}/v1/jobs/{id}/mesh", sh.base))).await;
                    stats.record("download", took, &res, |s| s == 200);
                }
                break;
            }
            if sh.stop.load(Ordering::Relaxed) {
                break;
            }
        }
    }
    stats
}

/// One of the other clients: polls, listings, uploads and deletions, bad requests.
async fn mixed_client(sh: Arc<Shared>, mut rng: Rng) -> Stats {
    let mut stats = Stats::default();
    let bomb = dicom_bomb();
    let b = &sh.base;
    while !sh.stop.load(Ordering::Relaxed) {
        tokio::time::sleep(Duration::from_millis(THINK_MS.0 + rng.below(THINK_MS.1 - THINK_MS.0))).await;
        let roll = rng.below(100);
        if roll < 55 {
            let id = {
                let jobs = sh.jobs.lock().unwrap();
                (!jobs.is_empty()).then(|| jobs[rng.below(jobs.len() as u64) as usize].clone())
            };
            let url = match id {
                Some(id) => format!("{b}/v1/jobs/{id}"),
                None => format!("{b}/v1/jobs?limit=20"),
            };
            let (took, res, _) = send(sh.client.get(url)).await;
            stats.record("poll", took, &res, |s| s == 200);
        } else if roll < 65 {
            let (took, res, _) = send(sh.client.get(format!("{b}/v1/jobs?limit=50"))).await;
            stats.record("list", took, &res, |s| s == 200);
        } else if roll < 73 {
            if let Some(v) = upload(&sh, &mut stats).await {
                let (took, res, _) = send(sh.client.delete(format!("{b}/v1/volumes/{v}"))).await;
                stats.record("delete", took, &res, ok2xx);
            }
        } else if roll < 95 {
            let r = match rng.below(8) {
                // A web page's text/plain job post (415).
                0 => sh.client.post(format!("{b}/v1/jobs")).header("content-type", "text/plain").body("{}"),
                // A foreign page's cross-origin post (403).
                1 => sh
                    .client
                    .post(format!("{b}/v1/jobs"))
                    .header("origin", "http://evil.example")
                    .json(&json!({})),
                // Parameters past the limits (422).
                2 => sh
                    .client
                    .post(format!("{b}/v1/jobs"))
                    .json(&json!({"atlas_id": "demo-tongue", "subject_volume_id": "nope",
                    "params": {"stages": [{"initial_spacing_mm": 1, "levels": 8, "cycles": 50}]}})),
                // Broken JSON (400).
                3 => sh
                    .client
                    .post(format!("{b}/v1/jobs"))
                    .header("content-type", "application/json")
                    .body("{\"atlas_id\":"),
                // The DICOM length bomb (422).
                4 => sh
                    .client
                    .post(format!("{b}/v1/volumes"))
                    .header("content-type", "application/dicom")
                    .body(bomb.clone()),
                // Not an image (422).
                5 => sh
                    .client
                    .post(format!("{b}/v1/volumes"))
                    .header("content-type", "application/octet-stream")
                    .body(vec![7u8; 4096]),
                // Unknown job and unknown route (404).
                6 => sh.client.get(format!("{b}/v1/jobs/job_does_not_exist")),
                _ => sh.client.get(format!("{b}/v1/nothing-here")),
            };
            let (took, res, _) = send(r).await;
            stats.record("bad_request", took, &res, is4xx);
        } else {
            let (took, res, _) = send(sh.client.get(format!("{b}/readyz"))).await;
            stats.record("readyz", took, &res, |s| s == 200);
        }
    }
    stats
}

/// The server's allocator figures from `/metrics` (in use, free in its heaps; MB), NaN if absent.
async fn heap_mb(sh: &Shared) -> (f64, f64) {
    let text = match sh.client.get(format!("{}/metrics", sh.base)).send().await {
        Ok(r) => r.text().await.unwrap_or_default(),
        Err(_) => String::new(),
    };
    let gauge = |name: &str| {
        text.lines()
            .find_map(|l| l.strip_prefix(name)?.trim().parse::<f64>().ok())
            .map_or(f64::NAN, |b| b / 1e6)
    };
    (gauge("atlasmorph_heap_in_use_bytes "), gauge("atlasmorph_heap_free_bytes "))
}

fn status_kb(pid: u32, key: &str) -> Option<u64> {
    let text = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    text.lines().find(|l| l.starts_with(key))?.split_whitespace().nth(1)?.parse().ok()
}

#[tokio::main(flavor = "multi_thread", worker_threads = 2)]
async fn main() {
    let a = args();
    // reqwest is built with rustls and no provider of its own (`rustls-no-provider`).
    atlasmorph::service::jobs::callback_tls::install_crypto_provider();
    let sh = Arc::new(Shared {
        base: a.base.trim_end_matches('/').to_string(),
        client: reqwest::Client::builder()
            .timeout(REQUEST_TIMEOUT)
            .pool_max_idle_per_host(a.clients)
            .build()
            .unwrap(),
        subject: std::fs::read(&a.subject).expect("--subject file"),
        jobs: Mutex::new(Vec::new()),
        stop: AtomicBool::new(false),
    });
    let rss_start = status_kb(a.pid, "VmRSS:").unwrap_or(0);
    // Memory every second; a line a minute.
    let sampler = {
        let (pid, sh) = (a.pid, sh.clone());
        tokio::spawn(async move {
            let t = Instant::now();
            let mut peak = 0u64;
            let mut minutes = Vec::new();
            while !sh.stop.load(Ordering::Relaxed) {
                tokio::time::sleep(Duration::from_secs(1)).await;
                let rss = status_kb(pid, "VmRSS:").unwrap_or(0);
                peak = peak.max(rss);
                let m = t.elapsed().as_secs() / 60;
                if m as usize > minutes.len() {
                    let heap = heap_mb(&sh).await;
                    minutes.push(json!({"rss_kb": rss, "heap_in_use_mb": heap.0, "heap_free_mb": heap.1}));
                    eprintln!(
                        "soak: minute {m}: server RSS {} MB, allocator in use {:.0} MB, free in its heaps {:.0} MB",
                        rss / 1024, heap.0, heap.1
                    );
                }
            }
            (peak, minutes)
        })
    };
    let started = Instant::now();
    let mut tasks = Vec::new();
    for i in 0..a.clients {
        let (sh, rng) =
            (sh.clone(), Rng(0x9E37_79B9_7F4A_7C15 ^ (i as u64 + 1).wrapping_mul(0xBF58_476D_1CE4_E5B9)));
        tasks.push(if i < JOB_CLIENTS {
            tokio::spawn(job_client(sh, rng))
        } else {
            tokio::spawn(mixed_client(sh, rng))
        });
    }
    tokio::time::sleep(Duration::from_secs(a.seconds)).await;
    sh.stop.store(true, Ordering::Relaxed);
    let mut stats = Stats::default();
    for t in tasks {
        stats.merge(t.await.unwrap());
    }
    let elapsed = started.elapsed().as_secs_f64();
    let (rss_peak, minutes) = sampler.await.unwrap();
    let hwm = status_kb(a.pid, "VmHWM:").unwrap_or(0);
    let rss_end = status_kb(a.pid, "VmRSS:").unwrap_or(0);

    println!("soak: {} clients, {elapsed:.0} s against {}", a.clients, sh.base);
    println!(
        "{:<14} {:>8} {:>9} {:>9} {:>9} {:>7} {:>10}  statuses",
        "kind", "answered", "p50 ms", "p99 ms", "max ms", "no-ans", "unexpected"
    );
    let mut all = Vec::new();
    let mut report = serde_json::Map::new();
    let (mut transport, mut unexpected, mut server_errors) = (0, 0, 0);
    for (name, k) in &mut stats.0 {
        if name.starts_with("jobs_") {
            continue;
        }
        k.micros.sort_unstable();
        all.extend_from_slice(&k.micros);
        let statuses: Vec<String> = k.statuses.iter().map(|(s, n)| format!("{s}×{n}")).collect();
        println!(
            "{name:<14} {:>8} {:>9.1} {:>9.1} {:>9.1} {:>7} {:>10}  {}",
            k.micros.len(),
            percentile(&k.micros, 50.0),
            percentile(&k.micros, 99.0),
            percentile(&k.micros, 100.0),
            k.transport_errors,
            k.unexpected,
            statuses.join(" ")
        );
        transport += k.transport_errors;
        unexpected += k.unexpected;
        server_errors += k.statuses.iter().filter(|(s, _)| **s >= 500).map(|(_, n)| n).sum::<u64>();
        report.insert(name.to_string(), json!({
            "answered": k.micros.len(), "p50_ms": percentile(&k.micros, 50.0), "p99_ms": percentile(&k.micros, 99.0),
            "max_ms": percentile(&k.micros, 100.0), "transport_errors": k.transport_errors, "unexpected": k.unexpected,
            "statuses": k.statuses.iter().map(|(s, n)| (s.to_string(), json!(n))).collect::<serde_json::Map<_, _>>(),
        }));
    }
    all.sort_unstable();
    let jobs = |n: &str| stats.0.get(n).map(|k| k.statuses.values().sum::<u64>()).unwrap_or(0);
    println!(
        "all requests: {} answered, p50 {:.1} ms, p99 {:.1} ms; {transport} without an answer, {unexpected} with an unexpected status ({server_errors} × 5xx)",
        all.len(),
        percentile(&all, 50.0),
        percentile(&all, 99.0)
    );
    println!(
        "jobs: {} succeeded, {} failed, {} cancelled",
        jobs("jobs_succeeded"),
        jobs("jobs_failed"),
        jobs("jobs_cancelled")
    );
    println!(
        "server memory: RSS {} MB at the start, peak {} MB (1 s samples), {} MB at the end; VmHWM {} MB; per minute (RSS / allocator in use / free in its heaps, MB): {}",
        rss_start / 1024, rss_peak / 1024, rss_end / 1024, hwm / 1024,
        minutes.iter().map(|m| format!("{}/{:.0}/{:.0}", m["rss_kb"].as_u64().unwrap_or(0) / 1024,
            m["heap_in_use_mb"].as_f64().unwrap_or(f64::NAN), m["heap_free_mb"].as_f64().unwrap_or(f64::NAN)))
            .collect::<Vec<_>>().join(", ")
    );
    if let Some(path) = a.json {
        let doc = json!({
            "clients": a.clients, "seconds": elapsed, "kinds": report,
            "all": {"answered": all.len(), "p50_ms": percentile(&all, 50.0), "p99_ms": percentile(&all, 99.0),
                    "transport_errors": transport, "unexpected": unexpected, "server_errors": server_errors},
            "jobs": {"succeeded": jobs("jobs_succeeded"), "failed": jobs("jobs_failed"), "cancelled": jobs("jobs_cancelled")},
            "rss_kb": {"start": rss_start, "peak_sampled": rss_peak, "end": rss_end, "hwm": hwm, "per_minute": minutes},
        });
        std::fs::write(path, serde_json::to_string_pretty(&doc).unwrap()).unwrap();
    }
}
