//! STOW-RS over HTTP: a multipart/related body built here, the dicom+json answers checked.

use std::path::PathBuf;
use std::time::Duration;

use serde_json::Value;

use crate::helpers::TestApp;
use crate::support::*;

const BOUNDARY: &str = "atlasmorph-test-boundary";

fn related(parts: &[Vec<u8>]) -> Vec<u8> {
    let mut body = Vec::new();
    for p in parts {
        body.extend_from_slice(format!("--{BOUNDARY}\r\nContent-Type: application/dicom\r\n\r\n").as_bytes());
        body.extend_from_slice(p);
        body.extend_from_slice(b"\r\n");
    }
    body.extend_from_slice(format!("--{BOUNDARY}--\r\n").as_bytes());
    body
}

async fn stow(app: &TestApp, path: &str, content_type: &str, body: Vec<u8>) -> (u16, Value) {
    let r = app.post_bytes(path, content_type, body).await;
    let status = r.status().as_u16();
    let ct = r.headers().get("content-type").and_then(|v| v.to_str().ok()).unwrap_or("").to_string();
    let v: Value = r.json().await.unwrap_or(Value::Null);
    if status == 200 || status == 202 || status == 409 {
        assert_eq!(ct, "application/dicom+json", "{v}");
    } else {
        assert_eq!(ct, "application/problem+json", "{v}");
    }
    (status, v)
}

fn content_type() -> String {
    format!("multipart/related; type=\"application/dicom\"; boundary={BOUNDARY}")
}

fn items(v: &Value, tag: &str) -> Vec<Value> {
    v[tag]["Value"].as_array().cloned().unwrap_or_default()
}

fn read_all(files: &[PathBuf]) -> Vec<Vec<u8>> {
    files.iter().map(|f| std::fs::read(f).unwrap()).collect()
}

#[tokio::test]
async fn stow_rs_stores_one_referenced_item_per_instance_and_reports_failures() {
    let app = spawn_pacs("stow", &dicom_config(2, "")).await;
    let ct = files(&series_dir("ct_philips_neck_10sl"));
    let (s, v) = stow(&app, "/dicomweb/studies", &content_type(), related(&read_all(&ct))).await;
    assert_eq!(s, 200, "{v}");
    let referenced = items(&v, "00081199");
    assert_eq!(referenced.len(), 10, "{v}");
    let mut uids: Vec<String> =
        referenced.iter().map(|i| i["00081155"]["Value"][0].as_str().unwrap().to_string()).collect();
    uids.sort();
    uids.dedup();
    assert_eq!(uids.len(), 10, "one item per instance");
    assert!(referenced.iter().all(|i| i["00081150"]["Value"][0] == "1.2.840.10008.5.1.4.1.1.2"));
    assert!(v.get("00081198").is_none(), "{v}");

    // The series becomes a volume like a C-STORE'd one.
    let series = wait_series(&app, 1, Duration::from_secs(60)).await;
    assert_eq!(series[0]["via"], "stow");
    assert_eq!(series[0]["instances"], 10);
    assert!(series[0]["calling_ae"].is_null());

    // The study in the path must be every instance's: none is → 409 with each failed.
    let mr = files(&series_dir("mr_siemens_t1_sag_35sl"));
    let ct_study = atlasmorph::io::dicom::identity::read_identity(&ct[0]).unwrap().study_instance_uid;
    let (s, v) =
        stow(&app, &format!("/dicomweb/studies/{ct_study}"), &content_type(), related(&read_all(&mr[..2])))
            .await;
    assert_eq!(s, 409, "{v}");
    let failed = items(&v, "00081198");
    assert_eq!(failed.len(), 2, "{v}");
    assert!(failed.iter().all(|f| f["00081197"]["Value"][0] == 0xA900), "{v}");
    // Some of the study, some not → 202.
    let mixed = read_all(&[ct[0].clone(), mr[0].clone()]);
    let (s, v) = stow(&app, &format!("/dicomweb/studies/{ct_study}"), &content_type(), related(&mixed)).await;
    assert_eq!(s, 202, "{v}");
    assert_eq!(items(&v, "00081199").len(), 1, "{v}");
    assert_eq!(items(&v, "00081198").len(), 1, "{v}");
    // Not DICOM → cannot understand (0xC000).
    let (s, v) = stow(&app, "/dicomweb/studies", &content_type(), related(&[b"not dicom".to_vec()])).await;
    assert_eq!(s, 409, "{v}");
    assert_eq!(items(&v, "00081198")[0]["00081197"]["Value"][0], 0xC000, "{v}");
}

#[tokio::test]
async fn stow_rs_refuses_other_media_types_and_malformed_bodies() {
    let app = spawn_pacs("stow-bad", &dicom_config(2, "")).await;
    let (s, v) = stow(&app, "/dicomweb/studies", "application/dicom", b"x".to_vec()).await;
    assert_eq!(s, 415, "{v}");
    let (s, v) = stow(
        &app,
        "/dicomweb/studies",
        "multipart/related; type=\"application/dicom+xml\"; boundary=b",
        b"x".to_vec(),
    )
    .await;
    assert_eq!(s, 415, "{v}");
    let (s, v) =
        stow(&app, "/dicomweb/studies", "multipart/related; type=\"application/dicom\"", b"x".to_vec()).await;
    assert_eq!(s, 400, "no boundary: {v}");
    let (s, v) = stow(&app, "/dicomweb/studies", &content_type(), b"--nope\r\n".to_vec()).await;
    assert_eq!(s, 400, "malformed: {v}");
    let (s, v) = stow(&app, "/dicomweb/studies/1..2", &content_type(), related(&[])).await;
    assert_eq!(s, 400, "a study that is not a UID: {v}");
    assert!(series(&app).await.is_empty());
}

#[tokio::test]
async fn stow_rs_bodies_over_the_limit_are_413() {
    let dir = crate::helpers::fresh_dir("stow-limit");
    let config = format!("max_body_bytes = 200000\n{}", dicom_config(2, ""));
    let app = spawn_pacs_in(&dir, &config).await;
    let ct = files(&series_dir("ct_philips_neck_10sl"));
    let (s, v) = stow(&app, "/dicomweb/studies", &content_type(), related(&read_all(&ct[..2]))).await;
    assert_eq!(s, 413, "{v}");
    assert!(series(&app).await.is_empty(), "nothing of an over-limit body is kept");
}
