//! Memory-bounded ingestion (issue 10, item 1): each attack gets a 4xx and the server's peak RSS
//! (`VmHWM` in `/proc/PID/status`) grows by less than 256 MB.

use std::io::Write;

use reqwest::multipart::Form;

use crate::helpers::*;

/// Peak resident memory of a process (bytes), from `VmHWM`.
fn peak_rss(pid: u32) -> u64 {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap();
    let line = status.lines().find(|l| l.starts_with("VmHWM:")).unwrap();
    line.split_whitespace().nth(1).unwrap().parse::<u64>().unwrap() * 1024
}

/// Growth allowed by the "done when".
const MAX_GROWTH: u64 = 256 << 20;

/// A Part 10 file: preamble, `DICM`, a meta group naming `ts`, then `dataset`.
fn part10(ts: &str, dataset: &[u8]) -> Vec<u8> {
    let mut uid = ts.as_bytes().to_vec();
    if uid.len() % 2 == 1 {
        uid.push(0);
    }
    let mut b = vec![0u8; 128];
    b.extend_from_slice(b"DICM");
    b.extend_from_slice(&[0x02, 0x00, 0x00, 0x00, b'U', b'L', 4, 0]);
    b.extend_from_slice(&(8 + uid.len() as u32).to_le_bytes());
    b.extend_from_slice(&[0x02, 0x00, 0x10, 0x00, b'U', b'I']);
    b.extend_from_slice(&(uid.len() as u16).to_le_bytes());
    b.extend_from_slice(&uid);
    b.extend_from_slice(dataset);
    b
}

/// The file: 234 bytes whose (0042,0011) OB element claims 4 GiB − 16.
fn claims_4gib() -> Vec<u8> {
    let mut el = vec![0x42, 0x00, 0x11, 0x00, b'O', b'B', 0, 0];
    el.extend_from_slice(&0xFFFF_FFF0u32.to_le_bytes());
    let mut f = part10("1.2.840.10008.1.2.1", &el);
    f.resize(234, 0x20);
    f
}

fn zip_of(entries: &[(&str, &[u8])]) -> Vec<u8> {
    let mut w = zip::ZipWriter::new(std::io::Cursor::new(Vec::new()));
    let opts = zip::write::SimpleFileOptions::default().compression_method(zip::CompressionMethod::Deflated);
    for (name, bytes) in entries {
        w.start_file(*name, opts).unwrap();
        w.write_all(bytes).unwrap();
    }
    w.finish().unwrap().into_inner()
}

/// Raw deflate of `n` zero bytes (written in 1 MiB pieces).
fn deflated_zeros(n: usize) -> Vec<u8> {
    let mut e = flate2::write::DeflateEncoder::new(Vec::new(), flate2::Compression::best());
    let block = vec![0u8; 1 << 20];
    for _ in 0..n / block.len() {
        e.write_all(&block).unwrap();
    }
    e.finish().unwrap()
}

async fn expect_4xx(what: &str, r: reqwest::Response, status: u16, code: &str) {
    let s = r.status().as_u16();
    let body: serde_json::Value = r.json().await.unwrap();
    eprintln!("{what}: {s} {}", body["detail"]);
    assert_eq!((s, body["code"].as_str().unwrap_or("")), (status, code), "{what}: {body}");
}

#[tokio::test]
async fn dicom_length_bombs_get_4xx_without_growing_memory() {
    let app = spawn_app().await;
    let pid = app.child.id();
    let before = peak_rss(pid);
    let bomb = claims_4gib();
    assert_eq!(bomb.len(), 234);

    // One file, as application/dicom.
    let r = app.post_bytes("/v1/volumes", "application/dicom", bomb.clone()).await;
    expect_4xx("single file", r, 422, "invalid_dicom").await;
    // Sixteen such parts in one multipart request.
    let mut form = Form::new();
    for i in 0..16 {
        form = form.part("file", part(bomb.clone(), &format!("bomb-{i}.dcm")));
    }
    let r = app.post_form("/v1/volumes", form).await;
    expect_4xx("16 multipart parts", r, 422, "invalid_dicom").await;
    // A zip entry.
    let r = app.post_bytes("/v1/volumes", "application/zip", zip_of(&[("a/bomb.dcm", &bomb)])).await;
    expect_4xx("zip entry", r, 422, "invalid_dicom").await;
    // A zip entry with the DICM magic and 600 MB of zeros (used to be held in memory).
    let mut big = part10("1.2.840.10008.1.2.1", &[]);
    big.resize(600 << 20, 0);
    let r = app.post_bytes("/v1/volumes", "application/zip", zip_of(&[("big.dcm", &big)])).await;
    drop(big);
    expect_4xx("600 MB zip entry", r, 422, "invalid_dicom").await;
    // Deflated transfer syntax whose data set inflates to 1 GiB of zeros (a 1 MB file).
    let bomb = part10("1.2.840.10008.1.2.1.99", &deflated_zeros(1 << 30));
    assert!(bomb.len() < 4 << 20, "{}", bomb.len());
    let r = app.post_bytes("/v1/volumes", "application/dicom", bomb).await;
    expect_4xx("deflate bomb", r, 422, "invalid_dicom").await;

    let growth = peak_rss(pid).saturating_sub(before);
    eprintln!("peak RSS {} MB before, grew by {} MB", before >> 20, growth >> 20);
    assert!(growth < MAX_GROWTH, "peak RSS grew by {} MB", growth >> 20);
    // The server is still fine.
    assert_eq!(app.get("/healthz").await.status(), 200);
}

#[tokio::test]
async fn an_upload_needing_more_than_the_ingest_budget_is_refused_before_decoding() {
    // 256 MiB of budget; a 1-file DICOM series claiming 8192 × 8192 × 1 × 16 bit (64 Mi samples):
    // the f32 volume alone is 256 MiB, so the estimate exceeds the budget.
    let dir = fresh_dir("budget");
    let app = spawn_app_with(&dir, &[("ATLASMORPH_MAX_INGEST_MEMORY_BYTES", "268435456")]).await;
    let mut ds = Vec::new();
    let mut el = |tag: (u16, u16), vr: &[u8; 2], v: &[u8]| {
        ds.extend_from_slice(&tag.0.to_le_bytes());
        ds.extend_from_slice(&tag.1.to_le_bytes());
        ds.extend_from_slice(vr);
        ds.extend_from_slice(&(v.len() as u16).to_le_bytes());
        ds.extend_from_slice(v);
    };
    el((0x0008, 0x0016), b"UI", b"1.2.840.10008.5.1.4.1.1.2\0");
    el((0x0008, 0x0018), b"UI", b"1.2.3.4.5.6\0");
    el((0x0008, 0x0060), b"CS", b"CT");
    el((0x0020, 0x000E), b"UI", b"1.2.3.4.5.7\0");
    el((0x0020, 0x0032), b"DS", b"0\\0\\0 ");
    el((0x0020, 0x0037), b"DS", b"1\\0\\0\\0\\1\\0 ");
    el((0x0028, 0x0002), b"US", &1u16.to_le_bytes());
    el((0x0028, 0x0004), b"CS", b"MONOCHROME2 ");
    el((0x0028, 0x0010), b"US", &8192u16.to_le_bytes());
    el((0x0028, 0x0011), b"US", &8192u16.to_le_bytes());
    el((0x0028, 0x0030), b"DS", b"1\\1 ");
    el((0x0028, 0x0100), b"US", &16u16.to_le_bytes());
    el((0x0028, 0x0101), b"US", &16u16.to_le_bytes());
    el((0x0028, 0x0102), b"US", &15u16.to_le_bytes());
    el((0x0028, 0x0103), b"US", &0u16.to_le_bytes());
    // Pixel Data of 4 bytes: the decoder would fail, but the budget check comes first.
    ds.extend_from_slice(&[0xE0, 0x7F, 0x10, 0x00, b'O', b'W', 0, 0, 4, 0, 0, 0, 1, 2, 3, 4]);
    let file = part10("1.2.840.10008.1.2.1", &ds);
    let r = app.post_bytes("/v1/volumes", "application/dicom", file).await;
    let body: serde_json::Value = r.json().await.unwrap();
    assert_eq!(body["status"], 413, "{body}");
    assert_eq!(body["code"], "too_large_to_decode", "{body}");
    let detail = body["detail"].as_str().unwrap();
    assert!(detail.contains("ingest budget of 268435456 bytes"), "{detail}");
}

#[tokio::test]
async fn an_atlas_mesh_over_the_node_limit_is_refused() {
    let dir = fresh_dir("mesh-limit");
    let app = spawn_app_with(&dir, &[("ATLASMORPH_MAX_MESH_NODES", "100")]).await;
    let inputs = demo_inputs();
    // The demo mesh's POINTS line declares 946 nodes: the reader stops there.
    let mesh = std::fs::read(inputs.join("atlas_mesh.vtk")).unwrap();
    let form = Form::new()
        .part("image", part(std::fs::read(inputs.join("atlas_image.nii.gz")).unwrap(), "a.nii.gz"))
        .part("mesh", part(mesh, "m.vtk"));
    let r = app.post_form("/v1/atlases", form).await;
    let body: serde_json::Value = r.json().await.unwrap();
    assert_eq!(
        (body["status"].as_u64(), body["code"].as_str()),
        (Some(422), Some("mesh_too_large")),
        "{body}"
    );
    assert!(body["detail"].as_str().unwrap().contains("946 nodes, more than the limit of 100"), "{body}");
}
