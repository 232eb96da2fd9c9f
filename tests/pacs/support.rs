//! Starting a server with a `[dicom]` section, running dcmtk, waiting for series.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::time::{Duration, Instant};

use serde_json::Value;

use crate::helpers::{fresh_dir, spawn_app_args, TestApp};

/// Our AE title in the tests.
pub const AE: &str = "ATLASMORPH";
/// The calling AE the tests send as.
pub const SENDER: &str = "STORESCU";

/// The path of a dcmtk tool, or `None` to skip (a failure under `CI=true`).
pub fn dcmtk(tool: &str) -> Option<PathBuf> {
    let found = std::env::var_os("PATH")
        .and_then(|p| std::env::split_paths(&p).map(|d| d.join(tool)).find(|f| f.is_file()));
    if found.is_none() {
        assert!(
            std::env::var("CI").as_deref() != Ok("true"),
            "{tool} (dcmtk) is not installed; .ci/run installs it"
        );
        eprintln!("skipped: {tool} (dcmtk) not installed");
    }
    found
}

/// A `[dicom]` section listening on a free port, closing series after `quiet` seconds, routing
/// MR series to the demo atlas, owned by the loopback tenant (so the tests see them unauthenticated).
pub fn dicom_config(quiet: u64, extra: &str) -> String {
    format!(
        r#"[dicom]
listen = "127.0.0.1:0"
ae_title = "{AE}"
allowed_calling_aes = ["{SENDER}", "ORTHANC"]
series_quiet_seconds = {quiet}
tenant = "local"
{extra}
[[dicom.routes]]
name = "mr-to-tongue"
modality = "MR"
atlas_id = "demo-tongue"
priority = "interactive"
"#
    )
}

/// A server with `config` as its configuration file.
pub async fn spawn_pacs(name: &str, config: &str) -> TestApp {
    let dir = fresh_dir(name);
    spawn_pacs_in(&dir, config).await
}

/// A server on `dir` with `config`.
pub async fn spawn_pacs_in(dir: &Path, config: &str) -> TestApp {
    let file = dir.join("atlasmorph.toml");
    std::fs::write(&file, config).unwrap();
    spawn_app_args(dir, &[], &["--config", file.to_str().unwrap()]).await
}

/// `host`, `port` of the app's DIMSE listener.
pub fn dimse(app: &TestApp) -> (String, String) {
    let addr = app.dicom_addr.clone().expect("the server said where DICOM listens");
    let (h, p) = addr.rsplit_once(':').unwrap();
    (h.to_string(), p.to_string())
}

/// Run a dcmtk tool against the app as `calling`, with `args` after the AE options.
pub fn run(tool: &Path, app: &TestApp, calling: &str, called: &str, args: &[&str]) -> Output {
    let (host, port) = dimse(app);
    Command::new(tool)
        .args(["-aet", calling, "-aec", called])
        .args(args)
        .args([host.as_str(), port.as_str()])
        .output()
        .expect("run dcmtk")
}

/// `storescu` of files or folders (folders scanned recursively).
pub fn storescu(tool: &Path, app: &TestApp, paths: &[&Path]) -> Output {
    let (host, port) = dimse(app);
    Command::new(tool)
        .args(["-aet", SENDER, "-aec", AE, "+sd", "+r"])
        .args([host.as_str(), port.as_str()])
        .args(paths)
        .output()
        .expect("run storescu")
}

/// The loopback tenant's received series (newest first).
pub async fn series(app: &TestApp) -> Vec<Value> {
    let r = app.get("/v1/dicom/series").await;
    assert_eq!(r.status(), 200);
    let v: Value = r.json().await.unwrap();
    v["series"].as_array().cloned().unwrap_or_default()
}

/// Wait until `n` revisions are received and none is open or closing.
pub async fn wait_series(app: &TestApp, n: usize, timeout: Duration) -> Vec<Value> {
    let t = Instant::now();
    loop {
        let s = series(app).await;
        let settled = s.iter().all(|x| x["state"] == "closed" || x["state"] == "failed");
        if s.len() >= n && settled {
            return s;
        }
        assert!(
            t.elapsed() < timeout,
            "series not settled: {s:?}; log {}",
            app.dir.join("server.log").display()
        );
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
}

/// The folder of a series in the shared data.
pub fn series_dir(name: &str) -> PathBuf {
    crate::helpers::data(&format!("dicom-series/{name}"))
}

/// The expected facts of the shared series (`series_expected.json`).
pub fn expected(name: &str) -> Value {
    let text = std::fs::read_to_string(crate::helpers::data("dicom-series/series_expected.json")).unwrap();
    let v: Value = serde_json::from_str(&text).unwrap();
    v[name].clone()
}

/// The `.dcm` files of a folder, sorted by name.
pub fn files(dir: &Path) -> Vec<PathBuf> {
    let mut f: Vec<PathBuf> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "dcm"))
        .collect();
    f.sort();
    f
}

/// Every patient attribute value the files carry (to check that no log line shows one).
pub fn patient_values(files: &[PathBuf]) -> Vec<String> {
    let mut out = Vec::new();
    for f in files {
        let id = atlasmorph::io::dicom::identity::read_identity(f).unwrap();
        for (tag, _, value) in id.patient_study.attributes {
            // The patient module and the accession number: values that identify a person.
            if ["00100010", "00100020", "00100030", "00080050"].contains(&tag.as_str()) && value.len() >= 4 {
                out.push(value);
            }
        }
    }
    out.sort();
    out.dedup();
    out
}

/// Assert that the server's log shows none of `values`.
pub fn log_has_none(app: &TestApp, values: &[String]) {
    let log = std::fs::read_to_string(app.dir.join("server.log")).unwrap();
    for v in values {
        assert!(!log.contains(v.as_str()), "the log shows a patient attribute value");
    }
}
