//! Bad input gets the right status and code, and leaves the store as it was.

use std::io::Write;

use reqwest::multipart::Form;
use serde_json::json;

use crate::helpers::*;

fn gzip(bytes: &[u8]) -> Vec<u8> {
    let mut e = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::fast());
    e.write_all(bytes).unwrap();
    e.finish().unwrap()
}

/// A NIfTI-1 header (348 bytes + 4 extension bytes) for an int16 grid.
fn nifti_header(dims: [i16; 3]) -> Vec<u8> {
    let mut h = vec![0u8; 352];
    h[0..4].copy_from_slice(&348i32.to_le_bytes());
    let dim = [3i16, dims[0], dims[1], dims[2], 1, 1, 1, 1];
    for (i, d) in dim.iter().enumerate() {
        h[40 + 2 * i..42 + 2 * i].copy_from_slice(&d.to_le_bytes());
    }
    h[70..72].copy_from_slice(&4i16.to_le_bytes()); // datatype int16
    h[72..74].copy_from_slice(&16i16.to_le_bytes()); // bitpix
    for (i, p) in [1.0f32, 1.0, 1.0, 1.0].iter().enumerate() {
        h[76 + 4 * i..80 + 4 * i].copy_from_slice(&p.to_le_bytes());
    }
    h[108..112].copy_from_slice(&352f32.to_le_bytes()); // vox_offset
    h[344..348].copy_from_slice(b"n+1\0");
    h
}

fn zip_with(names: &[&str]) -> Vec<u8> {
    let mut w = zip::ZipWriter::new(std::io::Cursor::new(Vec::new()));
    for n in names {
        w.start_file(*n, zip::write::SimpleFileOptions::default()).unwrap();
        w.write_all(b"not dicom").unwrap();
    }
    w.finish().unwrap().into_inner()
}

#[tokio::test]
async fn bad_uploads_get_their_codes_and_change_nothing() {
    let dir = fresh_dir("errors");
    let app = spawn_app_with(
        &dir,
        &[("ATLASMORPH_MAX_BODY_BYTES", "3000000"), ("ATLASMORPH_MAX_DECOMPRESSED_BYTES", "10000000")],
    )
    .await;
    let before = app.stored_files();

    // A truncated NIfTI: the header promises 20×20×20 int16, half of it is there.
    let mut truncated = nifti_header([20, 20, 20]);
    truncated.extend(vec![0u8; 8000]);
    let cases: Vec<(&str, &str, Vec<u8>, u16, &str)> = vec![
        ("truncated nifti", "application/octet-stream", truncated.clone(), 422, "invalid_nifti"),
        (
            "truncated gzip nifti",
            "application/gzip",
            {
                let g = gzip(&truncated);
                g[..g.len() / 2].to_vec()
            },
            422,
            "invalid_nifti",
        ),
        ("wrong content type", "text/plain", b"hello".to_vec(), 415, "unsupported_media_type"),
        ("no content type", "", b"hello".to_vec(), 415, "unsupported_media_type"),
        ("over-limit body", "application/octet-stream", vec![0u8; 3_000_001], 413, "body_too_large"),
        // 1000×1000×100 int16 zeros: 200 MB inflated from a ~200 KB body.
        (
            "gzip bomb",
            "application/gzip",
            {
                let mut b = nifti_header([1000, 1000, 100]);
                b.extend(vec![0u8; 200_000_000]);
                gzip(&b)
            },
            413,
            "decompressed_too_large",
        ),
        (
            "zip with ../ entries",
            "application/zip",
            zip_with(&["ok.dcm", "../../evil.dcm"]),
            422,
            "unsafe_zip_entry",
        ),
        (
            "zip with an absolute entry",
            "application/zip",
            zip_with(&["/etc/evil.dcm"]),
            422,
            "unsafe_zip_entry",
        ),
        (
            "not an image",
            "application/octet-stream",
            b"definitely not an image".to_vec(),
            422,
            "invalid_dicom",
        ),
        ("empty body", "application/octet-stream", Vec::new(), 422, "invalid_dicom"),
    ];
    for (what, ct, body, status, code) in cases {
        let (s, c) = problem(app.post_bytes("/v1/volumes", ct, body).await).await;
        assert_eq!((s, c.as_str()), (status, code), "{what}");
    }

    // Multipart: a part with another name, and no part at all.
    let form = Form::new().part("image", part(b"x".to_vec(), "x.nii"));
    let (s, c) = problem(app.post_form("/v1/volumes", form).await).await;
    assert_eq!((s, c.as_str()), (400, "invalid_request"));
    // Atlas: a mesh that does not parse, a missing part, an unknown parameter.
    let subject = std::fs::read(demo_inputs().join("subject.nii.gz")).unwrap();
    let form = Form::new()
        .part("image", part(subject.clone(), "a.nii.gz"))
        .part("mesh", part(b"# vtk DataFile\ngarbage".to_vec(), "m.vtk"));
    let (s, c) = problem(app.post_form("/v1/atlases", form).await).await;
    assert_eq!((s, c.as_str()), (422, "invalid_mesh"));
    let form = Form::new().part("image", part(subject.clone(), "a.nii.gz"));
    let (s, c) = problem(app.post_form("/v1/atlases", form).await).await;
    assert_eq!((s, c.as_str()), (400, "invalid_request"));
    let mesh = std::fs::read(demo_inputs().join("atlas_mesh.vtk")).unwrap();
    let form =
        Form::new().part("image", part(subject.clone(), "a.nii.gz")).part("mesh", part(mesh, "m.vtk")).part(
            "metadata",
            part(serde_json::to_vec(&json!({"params": {"stages": [{"lamda": 1}]}})).unwrap(), "m.json"),
        );
    let (s, c) = problem(app.post_form("/v1/atlases", form).await).await;
    assert_eq!((s, c.as_str()), (422, "invalid_params"));
    let (s, c) = problem(app.post_bytes("/v1/atlases", "application/zip", vec![1, 2, 3]).await).await;
    assert_eq!((s, c.as_str()), (415, "unsupported_media_type"));

    assert_eq!(app.stored_files(), before, "a rejected upload left files behind");
}

#[tokio::test]
async fn unknown_ids_and_bad_job_requests() {
    let app = spawn_app().await;
    for path in [
        "/v1/volumes/vol_nope",
        "/v1/atlases/atl_nope",
        "/v1/jobs/job_nope",
        "/v1/jobs/job_nope/mesh",
        "/v1/nothing",
    ] {
        let (s, _) = problem(app.get(path).await).await;
        assert_eq!(s, 404, "{path}");
    }
    let (s, c) = problem(app.delete("/v1/volumes/vol_nope").await).await;
    assert_eq!((s, c.as_str()), (404, "not_found"));
    let (s, c) = problem(
        app.post_json("/v1/jobs", &json!({"atlas_id": "demo-tongue", "subject_volume_id": "vol_nope"})).await,
    )
    .await;
    assert_eq!((s, c.as_str()), (404, "not_found"));
    let (s, c) = problem(
        app.post_json("/v1/jobs", &json!({"atlas_id": "nope", "subject_volume_id": "vol_nope"})).await,
    )
    .await;
    assert_eq!((s, c.as_str()), (404, "not_found"));
    let (s, c) = problem(app.post_bytes("/v1/jobs", "application/json", b"{not json".to_vec()).await).await;
    assert_eq!((s, c.as_str()), (400, "invalid_request"));
    let big = format!("{{\"atlas_id\": \"{}\"}}", "x".repeat(3 << 20));
    let (s, c) = problem(app.post_bytes("/v1/jobs", "application/json", big.into_bytes()).await).await;
    assert_eq!((s, c.as_str()), (413, "body_too_large"));
    let (s, c) = problem(app.post_json("/v1/jobs", &json!({"atlas_id": "demo-tongue"})).await).await;
    assert_eq!((s, c.as_str()), (400, "invalid_request"));

    let v = app.upload_nifti(&demo_inputs().join("subject.nii.gz")).await;
    let bad = [
        json!({"atlas_id": "demo-tongue", "subject_volume_id": v["id"], "params": {"stages": [{"levels": 0}]}}),
        json!({"atlas_id": "demo-tongue", "subject_volume_id": v["id"], "params": {"nonsense": 1}}),
        json!({"atlas_id": "demo-tongue", "subject_volume_id": v["id"], "callback_url": "ftp://x"}),
    ];
    for b in bad {
        let (s, c) = problem(app.post_json("/v1/jobs", &b).await).await;
        assert_eq!((s, c.as_str()), (422, "invalid_params"), "{b}");
    }
    let list: serde_json::Value = app.get("/v1/jobs").await.json().await.unwrap();
    assert!(list["jobs"].as_array().unwrap().is_empty());
    // A volume can be deleted, then it is gone.
    let id = v["id"].as_str().unwrap();
    assert_eq!(app.delete(&format!("/v1/volumes/{id}")).await.status(), 204);
    assert_eq!(app.get(&format!("/v1/volumes/{id}")).await.status(), 404);
}
