//! DICOM uploads: a zip of a series and multipart parts give the geometry pydicom/SimpleITK report.

use std::io::Write;

use reqwest::multipart::Form;
use serde_json::Value;

use crate::helpers::*;

fn expected(series: &str) -> Value {
    let text = std::fs::read_to_string(data("dicom-series/series_expected.json")).unwrap();
    let v: Value = serde_json::from_str(&text).unwrap();
    v[series].clone()
}

fn files(series: &str) -> Vec<(String, Vec<u8>)> {
    let mut out: Vec<_> = std::fs::read_dir(data(&format!("dicom-series/{series}")))
        .unwrap()
        .flatten()
        .map(|e| (e.file_name().to_string_lossy().into_owned(), std::fs::read(e.path()).unwrap()))
        .collect();
    out.sort();
    out
}

fn check(v: &Value, exp: &Value) {
    let shape: Vec<u64> = v["shape"].as_array().unwrap().iter().map(|x| x.as_u64().unwrap()).collect();
    let want: Vec<u64> =
        exp["stacked_shape_ijk"].as_array().unwrap().iter().map(|x| x.as_u64().unwrap()).collect();
    assert_eq!(shape, want);
    assert_eq!(v["modality"], exp["modality"]);
    assert_eq!(v["format"], "dicom");
    for r in 0..4 {
        for c in 0..4 {
            let got = v["affine_lps"][r][c].as_f64().unwrap();
            let want = exp["affine_lps_ijk_to_xyz"][r][c].as_f64().unwrap();
            assert!((got - want).abs() < 1e-5, "affine[{r}][{c}] {got} vs {want}");
        }
    }
}

#[tokio::test]
async fn a_zip_of_a_dicom_series() {
    let app = spawn_app().await;
    let mut w = zip::ZipWriter::new(std::io::Cursor::new(Vec::new()));
    for (name, bytes) in files("mr_siemens_t1_sag_35sl") {
        w.start_file(format!("series/{name}"), zip::write::SimpleFileOptions::default()).unwrap();
        w.write_all(&bytes).unwrap();
    }
    let zip = w.finish().unwrap().into_inner();
    let r = app.post_bytes("/v1/volumes", "application/zip", zip).await;
    assert_eq!(r.status(), 201, "{}", r.text().await.unwrap());
    let v: Value = r.json().await.unwrap();
    assert_eq!(v["volumes"].as_array().unwrap().len(), 1);
    check(&v["volumes"][0], &expected("mr_siemens_t1_sag_35sl"));
}

#[tokio::test]
async fn multipart_dicom_files_and_two_series_in_one_upload() {
    let app = spawn_app().await;
    let mut form = Form::new();
    for (name, bytes) in files("ct_philips_neck_10sl") {
        form = form.part("file", part(bytes, &name));
    }
    let r = app.post_form("/v1/volumes", form).await;
    assert_eq!(r.status(), 201, "{}", r.text().await.unwrap());
    let v: Value = r.json().await.unwrap();
    check(&v["volumes"][0], &expected("ct_philips_neck_10sl"));

    // Both series at once: one volume each.
    let mut form = Form::new();
    for s in ["ct_philips_neck_10sl", "mr_siemens_t1_sag_35sl"] {
        for (name, bytes) in files(s) {
            form = form.part("file", part(bytes, &name));
        }
    }
    let r = app.post_form("/v1/volumes", form).await;
    assert_eq!(r.status(), 201);
    let v: Value = r.json().await.unwrap();
    let vols = v["volumes"].as_array().unwrap();
    assert_eq!(vols.len(), 2);
    let mut modalities: Vec<&str> = vols.iter().map(|x| x["modality"].as_str().unwrap()).collect();
    modalities.sort();
    assert_eq!(modalities, ["CT", "MR"]);
}

#[tokio::test]
async fn a_multipart_nifti_matches_the_octet_stream_upload() {
    let app = spawn_app().await;
    let path = demo_inputs().join("subject.nii.gz");
    let a = app.upload_nifti(&path).await;
    let form = Form::new().part("file", part(std::fs::read(&path).unwrap(), "subject.nii.gz"));
    let r = app.post_form("/v1/volumes", form).await;
    assert_eq!(r.status(), 201);
    let b: Value = r.json().await.unwrap();
    let b = &b["volumes"][0];
    for k in ["shape", "spacing", "affine_lps", "sha256", "bytes", "format"] {
        assert_eq!(a[k], b[k], "{k}");
    }
    use sha2::Digest;
    let want = sha2::Sha256::digest(std::fs::read(&path).unwrap());
    assert_eq!(a["sha256"], want.iter().map(|x| format!("{x:02x}")).collect::<String>());
}
