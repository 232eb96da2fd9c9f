//! Typed helpers: start a server, upload, create jobs, wait for them.

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::Mutex;
use std::time::{Duration, Instant};

use reqwest::multipart::{Form, Part};
use serde_json::{json, Value};

/// The shared test data.
pub fn data(rel: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/data").join(rel)
}

/// The demo inputs (atlas image, mask, mesh, subject, subject mask), written once per test run.
pub fn demo_inputs() -> PathBuf {
    static LOCK: Mutex<()> = Mutex::new(());
    let _g = LOCK.lock().unwrap_or_else(|e| e.into_inner());
    let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join("api-demo-inputs");
    if !dir.join("atlas_mesh.vtk").exists() {
        let st = Command::new(env!("CARGO_BIN_EXE_atlasmorph"))
            .args(["demo", "--inputs-only", "--out"])
            .arg(&dir)
            .stdout(Stdio::null())
            .status()
            .expect("run demo");
        assert!(st.success());
    }
    dir
}

/// Parameters that keep test jobs short: one FFD level of few cycles.
/// A job of the built-in demo atlas on `subject` (a volume's JSON) with [`quick_params`].
pub fn demo_job(subject: &Value) -> Value {
    json!({"atlas_id": "demo-tongue", "subject_volume_id": subject["id"], "params": quick_params()})
}

pub fn quick_params() -> Value {
    json!({"stages": [{"levels": 2, "cycles": 2}]})
}

/// A client from `builder`. reqwest is built with rustls and no crypto provider of its own (the
/// service installs *ring*, `callback_tls`), so every client needs the provider installed first,
/// even for plain http.
pub fn http_client(builder: reqwest::ClientBuilder) -> reqwest::Client {
    atlasmorph::service::jobs::callback_tls::install_crypto_provider();
    builder.build().unwrap()
}

/// A fresh data folder.
pub fn fresh_dir(name: &str) -> PathBuf {
    let dir = Path::new(env!("CARGO_TARGET_TMPDIR"))
        .join("api")
        .join(format!("{name}-{}", uuid::Uuid::new_v4().simple()));
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// A running server.
pub struct TestApp {
    /// `http://127.0.0.1:PORT`.
    pub base: String,
    /// `http://127.0.0.1:PORT/metrics` of the separate metrics listener (`metrics_listen`).
    pub metrics_url: Option<String>,
    /// `127.0.0.1:PORT` of the DIMSE listener (`[dicom] listen`; read by tests/pacs).
    #[allow(dead_code)]
    pub dicom_addr: Option<String>,
    /// Its data folder.
    pub dir: PathBuf,
    /// The process.
    pub child: Child,
    /// HTTP client.
    pub client: reqwest::Client,
    /// Token sent with every request.
    pub token: Option<String>,
}

impl Drop for TestApp {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// Start a server with a fresh data folder.
pub async fn spawn_app() -> TestApp {
    spawn_app_with(&fresh_dir("app"), &[]).await
}

/// Start a server on `dir` with extra environment (`ATLASMORPH_*` keys, failpoints).
pub async fn spawn_app_with(dir: &Path, env: &[(&str, &str)]) -> TestApp {
    spawn_app_args(dir, env, &[]).await
}

/// Start a server on `dir` with extra environment and `serve` arguments (e.g. `--config FILE`).
pub async fn spawn_app_args(dir: &Path, env: &[(&str, &str)], args: &[&str]) -> TestApp {
    let log = std::fs::OpenOptions::new().create(true).append(true).open(dir.join("server.log")).unwrap();
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_atlasmorph"));
    cmd.args(["serve", "--listen", "127.0.0.1:0", "--threads", "2", "--data-dir"])
        .arg(dir)
        .args(args)
        .env("RUST_LOG", "info,sqlx=warn")
        .stdout(Stdio::piped())
        .stderr(log);
    for (k, v) in env {
        cmd.env(k, v);
    }
    let mut child = cmd.spawn().expect("start server");
    let stdout = child.stdout.take().unwrap();
    // `atlasmorph metrics on …` (with `metrics_listen`) comes before `atlasmorph listening on …`.
    let lines = tokio::task::spawn_blocking(move || {
        let mut reader = BufReader::new(stdout);
        let mut lines = Vec::new();
        loop {
            let mut line = String::new();
            if reader.read_line(&mut line)? == 0 || line.starts_with("atlasmorph listening on ") {
                lines.push(line);
                return Ok::<_, std::io::Error>(lines);
            }
            lines.push(line);
        }
    })
    .await
    .unwrap()
    .unwrap();
    let line = lines.last().cloned().unwrap_or_default();
    let base = line
        .trim()
        .strip_prefix("atlasmorph listening on ")
        .unwrap_or_else(|| panic!("server said {lines:?}"))
        .to_string();
    let metrics_url =
        lines.iter().find_map(|l| l.trim().strip_prefix("atlasmorph metrics on ").map(String::from));
    let dicom_addr =
        lines.iter().find_map(|l| l.trim().strip_prefix("atlasmorph dicom on ").map(String::from));
    let app = TestApp {
        base,
        metrics_url,
        dicom_addr,
        dir: dir.to_path_buf(),
        child,
        client: http_client(reqwest::Client::builder()),
        token: None,
    };
    app.wait_ready().await;
    app
}

impl TestApp {
    /// A URL on the server.
    pub fn url(&self, path: &str) -> String {
        format!("{}{path}", self.base)
    }

    fn auth(&self, r: reqwest::RequestBuilder) -> reqwest::RequestBuilder {
        match &self.token {
            Some(t) => r.bearer_auth(t),
            None => r,
        }
    }

    /// GET.
    pub async fn get(&self, path: &str) -> reqwest::Response {
        self.auth(self.client.get(self.url(path))).send().await.unwrap()
    }

    /// POST JSON.
    pub async fn post_json(&self, path: &str, body: &Value) -> reqwest::Response {
        self.auth(self.client.post(self.url(path))).json(body).send().await.unwrap()
    }

    /// POST JSON with an `Idempotency-Key` (if given).
    pub async fn auth_post(&self, path: &str, body: &Value, key: Option<&str>) -> reqwest::Response {
        let mut r = self.auth(self.client.post(self.url(path))).json(body);
        if let Some(k) = key {
            r = r.header("idempotency-key", k);
        }
        r.send().await.unwrap()
    }

    /// POST a body with a content type.
    pub async fn post_bytes(&self, path: &str, content_type: &str, body: Vec<u8>) -> reqwest::Response {
        self.auth(self.client.post(self.url(path)).header("content-type", content_type).body(body))
            .send()
            .await
            .unwrap()
    }

    /// POST a multipart form.
    pub async fn post_form(&self, path: &str, form: Form) -> reqwest::Response {
        self.auth(self.client.post(self.url(path))).multipart(form).send().await.unwrap()
    }

    /// DELETE.
    pub async fn delete(&self, path: &str) -> reqwest::Response {
        self.auth(self.client.delete(self.url(path))).send().await.unwrap()
    }

    /// Wait for `/readyz`.
    pub async fn wait_ready(&self) {
        let t = Instant::now();
        loop {
            if let Ok(r) = self.client.get(self.url("/readyz")).send().await {
                if r.status() == 200 {
                    return;
                }
            }
            assert!(
                t.elapsed() < Duration::from_secs(120),
                "server not ready; see {}",
                self.dir.join("server.log").display()
            );
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
    }

    /// Upload a NIfTI file; the one volume's JSON.
    pub async fn upload_nifti(&self, path: &Path) -> Value {
        let r =
            self.post_bytes("/v1/volumes", "application/octet-stream", std::fs::read(path).unwrap()).await;
        assert_eq!(r.status(), 201, "{}", r.text().await.unwrap());
        let v: Value = r.json().await.unwrap();
        v["volumes"][0].clone()
    }

    /// Create a job; (status, body).
    pub async fn create_job(&self, body: &Value) -> (u16, Value) {
        let r = self.post_json("/v1/jobs", body).await;
        let s = r.status().as_u16();
        (s, r.json().await.unwrap_or(Value::Null))
    }

    /// The job's JSON.
    pub async fn job(&self, id: &str) -> Value {
        self.get(&format!("/v1/jobs/{id}")).await.json().await.unwrap()
    }

    /// Poll until the job is in one of `states`.
    pub async fn wait_state(&self, id: &str, states: &[&str], timeout: Duration) -> Value {
        let t = Instant::now();
        loop {
            let j = self.job(id).await;
            if states.contains(&j["state"].as_str().unwrap_or("")) {
                return j;
            }
            assert!(
                t.elapsed() < timeout,
                "job {id} still {j}; log {}",
                self.dir.join("server.log").display()
            );
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
    }

    /// Every file under the data folder's `blobs/` and `tmp/` (to check nothing changed).
    pub fn stored_files(&self) -> Vec<PathBuf> {
        fn walk(d: &Path, out: &mut Vec<PathBuf>) {
            if let Ok(rd) = std::fs::read_dir(d) {
                for e in rd.flatten() {
                    let p = e.path();
                    if p.is_dir() {
                        walk(&p, out);
                    }
                    out.push(p);
                }
            }
        }
        let mut out = Vec::new();
        walk(&self.dir.join("blobs"), &mut out);
        walk(&self.dir.join("tmp"), &mut out);
        out.sort();
        out
    }
}

/// A multipart part from bytes.
pub fn part(bytes: Vec<u8>, name: &str) -> Part {
    Part::bytes(bytes).file_name(name.to_string())
}

/// Create an API token for a tenant in a data folder (before the server starts).
pub fn create_token(dir: &Path, tenant: &str) -> String {
    let out = Command::new(env!("CARGO_BIN_EXE_atlasmorph"))
        .args(["token", "create", "--tenant", tenant, "--data-dir"])
        .arg(dir)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    String::from_utf8(out.stdout).unwrap().trim().to_string()
}

/// The problem+json of a response, checked for its content type; (status, code).
pub async fn problem(r: reqwest::Response) -> (u16, String) {
    let s = r.status().as_u16();
    let ct = r.headers().get("content-type").and_then(|v| v.to_str().ok()).unwrap_or("").to_string();
    let body: Value = r.json().await.unwrap_or(Value::Null);
    assert_eq!(ct, "application/problem+json", "{body}");
    assert_eq!(body["status"], s, "{body}");
    assert!(!body["detail"].as_str().unwrap_or("").is_empty(), "{body}");
    (s, body["code"].as_str().unwrap_or("").to_string())
}

/// Wait until the server has counted `n` callbacks ending with `outcome` (delivered, blocked,
/// abandoned): then no attempt of those callbacks is still under way.
pub async fn wait_callbacks(app: &TestApp, outcome: &str, n: usize) {
    let want = format!("atlasmorph_callbacks_total{{outcome=\"{outcome}\"}} {n}\n");
    let t = Instant::now();
    loop {
        let metrics = app.get("/metrics").await.text().await.unwrap();
        if metrics.contains(&want) {
            return;
        }
        assert!(t.elapsed() < Duration::from_secs(180), "no {want:?} in {metrics}");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

/// A queued job record for the store tests: tenant `tenant`, the tongue preset, created at
/// `created_ms`.
pub fn queued_record(
    id: &str,
    tenant: &str,
    priority: atlasmorph::service::store::Priority,
    created_ms: i64,
) -> atlasmorph::service::store::JobRecord {
    use atlasmorph::registration::params::{Preset, RegistrationParams};
    use atlasmorph::service::store::{JobRecord, JobSpec, Progress};
    let spec = JobSpec::new("a", "v", Preset::Tongue, RegistrationParams::tongue());
    let job = JobRecord::queued(id.into(), tenant.into(), priority, spec, created_ms, 3);
    JobRecord { progress: Progress::default(), ..job }
}
