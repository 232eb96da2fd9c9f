//! A worker fleet on PostgreSQL (issue 12, items 4 and 6), all real processes: an API process
//! (`serve --workers 0`) and `atlasmorph worker` processes sharing the database, and the blobs in
//! S3 (moto on loopback; each process with a data folder of its own) or in one shared folder.
//! A batch of 20 survives a worker killed with SIGKILL mid-job (every job succeeds exactly once and
//! every result is readable from S3); SIGTERM drains (a running job ends, or goes back to the queue
//! when `drain_seconds` is over, and the process exits 0).

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use serde_json::{json, Value};

use crate::helpers::*;
use crate::postgres::fresh_database;
use crate::s3::Moto;
use atlasmorph::service::store::BlobStore;

/// A lease short enough that a killed worker's job is taken again within seconds.
const LEASE_SECONDS: &str = "3";

/// An `atlasmorph worker` process.
struct Worker {
    child: Child,
    log: PathBuf,
}

impl Drop for Worker {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

impl Worker {
    fn start(dir: &Path, url: &str, name: &str, drain_seconds: u64) -> Worker {
        Self::start_with(dir, url, name, drain_seconds, &[])
    }

    /// A worker with extra environment (the S3 settings); `dir` holds its log.
    fn start_with(dir: &Path, url: &str, name: &str, drain_seconds: u64, env: &[(&str, &str)]) -> Worker {
        let log = dir.join(format!("{name}.log"));
        let file = std::fs::File::create(&log).unwrap();
        let mut cmd = Command::new(env!("CARGO_BIN_EXE_atlasmorph"));
        cmd.args(["worker", "--concurrency", "1", "--threads", "1", "--data-dir"])
            .arg(dir)
            .args(["--database-url", url, "--drain-seconds", &drain_seconds.to_string()])
            .env("ATLASMORPH_LEASE_SECONDS", LEASE_SECONDS)
            // Each process sweeps at start; leave the others' fresh files alone.
            .env("ATLASMORPH_STARTUP_SWEEP", "false")
            .env("RUST_LOG", "info,sqlx=warn")
            .stdout(Stdio::null())
            .stderr(file);
        for (k, v) in env {
            cmd.env(k, v);
        }
        Worker { child: cmd.spawn().expect("start worker"), log }
    }

    fn log_text(&self) -> String {
        std::fs::read_to_string(&self.log).unwrap_or_default()
    }

    /// Wait until the log has a line with every one of `words`; that line.
    async fn wait_log(&self, words: &[&str], timeout: Duration) -> String {
        let t = Instant::now();
        loop {
            if let Some(l) = self.log_text().lines().find(|l| words.iter().all(|w| l.contains(w))) {
                return l.to_string();
            }
            assert!(t.elapsed() < timeout, "no {words:?} in {}:\n{}", self.log.display(), self.log_text());
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
    }

    fn signal(&self, sig: libc::c_int) {
        // SAFETY: a plain kill(2) on our own child's pid.
        assert_eq!(unsafe { libc::kill(self.child.id() as libc::pid_t, sig) }, 0);
    }

    /// Wait for the process to exit; its exit code.
    async fn wait_exit(&mut self, timeout: Duration) -> Option<i32> {
        let t = Instant::now();
        loop {
            if let Some(status) = self.child.try_wait().unwrap() {
                return status.code();
            }
            assert!(t.elapsed() < timeout, "worker still running; log:\n{}", self.log_text());
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
    }
}

/// The job id in a worker's `job started` log line.
fn job_in(line: &str) -> String {
    let at = line.find("job_").expect("a job id in the line");
    line[at..].chars().take_while(|c| c.is_ascii_alphanumeric() || *c == '_').collect()
}

async fn api(dir: &Path, url: &str) -> TestApp {
    api_with(dir, url, &[]).await
}

async fn api_with(dir: &Path, url: &str, env: &[(&str, &str)]) -> TestApp {
    let mut vars = vec![
        ("ATLASMORPH_DATABASE_URL", url),
        ("ATLASMORPH_WORKERS", "0"),
        ("ATLASMORPH_LEASE_SECONDS", LEASE_SECONDS),
    ];
    vars.extend_from_slice(env);
    spawn_app_with(dir, &vars).await
}

async fn wait_batch_end(app: &TestApp, id: &str, timeout: Duration) -> Value {
    let t = Instant::now();
    loop {
        let b: Value = app.get(&format!("/v1/batches/{id}")).await.json().await.unwrap();
        if b["ended"] == true {
            return b;
        }
        assert!(t.elapsed() < timeout, "batch {id} still {b}");
        tokio::time::sleep(Duration::from_millis(250)).await;
    }
}

#[tokio::test]
async fn a_batch_of_20_on_two_workers_survives_a_sigkill_and_every_job_succeeds_once() {
    let Some(moto) = Moto::start().await else { return };
    let blob_url = moto.url("fleet");
    let s3_env = moto.env();
    let mut env: Vec<(&str, &str)> = s3_env.iter().map(|(k, v)| (*k, v.as_str())).collect();
    env.push(("ATLASMORPH_BLOB_URL", &blob_url));
    let url = fresh_database().await;
    let dir = fresh_dir("fleet");
    let app = api_with(&dir, &url, &env).await;
    let v = app.upload_nifti(&demo_inputs().join("subject.nii.gz")).await;
    let items: Vec<Value> =
        (0..20).map(|i| json!({"subject_volume_id": v["id"], "label": format!("s{i}")})).collect();
    let (s, b) = {
        let r = app
            .post_json(
                "/v1/batches",
                &json!({"atlas_id": "demo-tongue", "params": quick_params(), "items": items}),
            )
            .await;
        (r.status().as_u16(), r.json::<Value>().await.unwrap())
    };
    assert_eq!(s, 202, "{b}");
    let id = b["id"].as_str().unwrap().to_string();

    // No shared folder: each worker has its own, the blobs are in S3.
    let (dir_a, dir_b) = (dir.join("a"), dir.join("b"));
    std::fs::create_dir_all(&dir_a).unwrap();
    std::fs::create_dir_all(&dir_b).unwrap();
    let mut a = Worker::start_with(&dir_a, &url, "worker-a", 60, &env);
    let b_worker = Worker::start_with(&dir_b, &url, "worker-b", 60, &env);
    // Kill A in the middle of its first job.
    let started = a.wait_log(&["job started"], Duration::from_secs(120)).await;
    let killed_job = job_in(&started);
    tokio::time::sleep(Duration::from_millis(300)).await;
    a.signal(libc::SIGKILL);
    assert_eq!(a.wait_exit(Duration::from_secs(10)).await, None, "not ended by a signal");

    let done = wait_batch_end(&app, &id, Duration::from_secs(900)).await;
    assert_eq!(done["counts"]["succeeded"], 20, "{done}");
    let jobs: Vec<Value> = {
        let mut v = Vec::new();
        for j in done["job_ids"].as_array().unwrap() {
            v.push(app.job(j.as_str().unwrap()).await);
        }
        v
    };
    // Every job ended once, by the one worker alive (A ended none: it was killed in its first).
    let b_log = b_worker.log_text();
    for j in &jobs {
        let jid = j["id"].as_str().unwrap();
        let ends = b_log.lines().filter(|l| l.contains("job ended") && l.contains(jid)).count();
        assert_eq!(ends, 1, "job {jid} ended {ends} times by worker B");
        assert!(!a.log_text().lines().any(|l| l.contains("job ended") && l.contains(jid)));
        let attempts = j["attempts"].as_u64().unwrap();
        assert_eq!(attempts, if jid == killed_job { 2 } else { 1 }, "{j}");
        // Its results are readable, from S3 (no process has a blobs folder).
        let r = app.get(&format!("/v1/jobs/{jid}/mesh?format=vtk")).await;
        assert_eq!(r.status(), 200, "job {jid}");
        assert!(r.bytes().await.unwrap().starts_with(b"# vtk DataFile"));
    }
    for d in [&dir, &dir_a, &dir_b] {
        assert!(!d.join("blobs").exists(), "{} has a blobs folder", d.display());
    }
    let stored = moto.blobs(&blob_url, &dir.join("reader"));
    let keys: Vec<String> = stored.list().await.unwrap().into_iter().map(|e| e.key).collect();
    for j in &jobs {
        let jid = j["id"].as_str().unwrap();
        let meshes =
            keys.iter().filter(|k| k.starts_with(&format!("results/{jid}/")) && k.ends_with("/mesh.vtk"));
        assert_eq!(meshes.count(), 1, "job {jid}: {keys:?}");
    }
    let report: Value = app.get(&format!("/v1/batches/{id}/report?format=json")).await.json().await.unwrap();
    let rows = report["rows"].as_array().unwrap();
    assert_eq!(rows.len(), 20);
    for (row, j) in rows.iter().zip(&jobs) {
        assert_eq!((&row["job_id"], &row["label"], &row["state"]), (&j["id"], &j["label"], &j["state"]));
    }
}

#[tokio::test]
async fn sigterm_lets_a_running_job_end_or_puts_it_back_after_drain_seconds() {
    let url = fresh_database().await;
    let dir = fresh_dir("fleet-drain");
    let app = api(&dir, &url).await;
    let v = app.upload_nifti(&demo_inputs().join("subject.nii.gz")).await;

    // Drain time enough: the running job ends, nothing else is claimed, exit 0.
    let mut w = Worker::start(&dir, &url, "worker-patient", 600);
    let (s, first) = app.create_job(&demo_job(&v)).await;
    assert_eq!(s, 202, "{first}");
    let (_, second) = app.create_job(&demo_job(&v)).await;
    let line = w.wait_log(&["job started"], Duration::from_secs(120)).await;
    let running = job_in(&line);
    w.signal(libc::SIGTERM);
    assert_eq!(w.wait_exit(Duration::from_secs(300)).await, Some(0));
    assert_eq!(app.job(&running).await["state"], "succeeded");
    let other = if running == first["id"] { &second } else { &first };
    let other = app.job(other["id"].as_str().unwrap()).await;
    assert_eq!((other["state"].as_str(), other["attempts"].as_u64()), (Some("queued"), Some(0)), "{other}");

    // Drain time over: the job goes back to the queue, its attempt not counted, exit 0; another
    // worker then runs it. The job is long (3 levels of 20 cycles): it is still running after 1 s.
    let oid = other["id"].as_str().unwrap();
    assert_eq!(app.post_json(&format!("/v1/jobs/{oid}/cancel"), &json!({})).await.status(), 202);
    let long_params = json!({"stages": [{"levels": 3, "cycles": 20}]});
    let (s, long) = app
        .create_job(&json!({"atlas_id": "demo-tongue", "subject_volume_id": v["id"], "params": long_params}))
        .await;
    assert_eq!(s, 202, "{long}");
    let lid = long["id"].as_str().unwrap();
    let mut hasty = Worker::start(&dir, &url, "worker-hasty", 1);
    let line = hasty.wait_log(&["job started"], Duration::from_secs(120)).await;
    assert_eq!(job_in(&line), lid);
    hasty.signal(libc::SIGTERM);
    let t = Instant::now();
    assert_eq!(hasty.wait_exit(Duration::from_secs(60)).await, Some(0));
    assert!(t.elapsed() < Duration::from_secs(30), "drain took {:?}", t.elapsed());
    hasty.wait_log(&["job put back in the queue", lid], Duration::from_secs(1)).await;
    let back = app.job(lid).await;
    assert_eq!((back["state"].as_str(), back["attempts"].as_u64()), (Some("queued"), Some(0)), "{back}");
    w = Worker::start(&dir, &url, "worker-next", 60);
    let j = app.wait_state(lid, &["succeeded", "failed"], Duration::from_secs(600)).await;
    assert_eq!((j["state"].as_str(), j["attempts"].as_u64()), (Some("succeeded"), Some(1)), "{j}");
    drop(w);
}
