//! The S3 blob store (issue 12, item 3) against moto's S3 server started on loopback: the
//! `BlobStore` contract (multipart upload of a file larger than several parts, listing, streaming,
//! ranged download into the cache, prefix delete, unsafe keys) and a whole job whose volume and
//! results live in the bucket only. With `CI=true` a missing moto fails instead of skipping.

use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use sha2::{Digest, Sha256};
use tokio::io::AsyncReadExt;

use crate::helpers::*;
use atlasmorph::service::store::s3::{S3Blobs, PART_BYTES};
use atlasmorph::service::store::BlobStore;

/// `moto_server`: `ATLASMORPH_MOTO_SERVER`, else `target/s3/bin/moto_server` (the venv `.ci/run`
/// makes from `tests/fixtures/s3-requirements.txt`).
fn moto_binary() -> Option<PathBuf> {
    let p = std::env::var_os("ATLASMORPH_MOTO_SERVER").map(PathBuf::from).unwrap_or_else(|| {
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("target/s3/bin/moto_server")
    });
    if p.exists() {
        return Some(p);
    }
    assert!(std::env::var("CI").as_deref() != Ok("true"), "no moto_server at {} (run .ci/run)", p.display());
    eprintln!("skipped: no moto_server at {} (run .ci/run, or set ATLASMORPH_MOTO_SERVER)", p.display());
    None
}

/// A moto S3 server on a loopback port with one empty bucket.
pub struct Moto {
    child: Child,
    /// `http://127.0.0.1:PORT`.
    pub endpoint: String,
    /// The bucket.
    pub bucket: String,
}

impl Drop for Moto {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

impl Moto {
    /// Start one, or `None` (skipped) when moto is not installed outside CI.
    pub async fn start() -> Option<Moto> {
        let bin = moto_binary()?;
        let port = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
        let child = Command::new(bin)
            .args(["-H", "127.0.0.1", "-p", &port.to_string()])
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .expect("start moto_server");
        let endpoint = format!("http://127.0.0.1:{port}");
        let bucket = format!("atlasmorph-{}", &uuid::Uuid::new_v4().simple().to_string()[..12]);
        let moto = Moto { child, endpoint, bucket };
        let client = http_client(reqwest::Client::builder());
        let t = Instant::now();
        // CreateBucket (moto does not check signatures).
        loop {
            if let Ok(r) = client.put(format!("{}/{}", moto.endpoint, moto.bucket)).send().await {
                assert!(r.status().is_success(), "CreateBucket: {}", r.status());
                break;
            }
            assert!(t.elapsed() < Duration::from_secs(60), "moto_server did not start");
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
        Some(moto)
    }

    /// The `AWS_*` variables that point a client at this server.
    pub fn env(&self) -> Vec<(&'static str, String)> {
        vec![
            ("AWS_ENDPOINT_URL", self.endpoint.clone()),
            ("AWS_ALLOW_HTTP", "true".into()),
            ("AWS_REGION", "us-east-1".into()),
            ("AWS_ACCESS_KEY_ID", "testing".into()),
            ("AWS_SECRET_ACCESS_KEY", "testing".into()),
        ]
    }

    /// An S3 blob store on this server, read from this process (settings, not the environment).
    pub fn blobs(&self, url: &str, dir: &std::path::Path) -> S3Blobs {
        let env = self.env();
        let lower: Vec<(String, &str)> =
            env.iter().map(|(k, v)| (k.to_ascii_lowercase(), v.as_str())).collect();
        let settings: Vec<(&str, &str)> = lower.iter().map(|(k, v)| (k.as_str(), *v)).collect();
        S3Blobs::open_with(url, dir, 1 << 30, &settings).unwrap()
    }

    /// `s3://bucket/prefix`.
    pub fn url(&self, prefix: &str) -> String {
        format!("s3://{}/{prefix}", self.bucket)
    }
}

/// Deterministic bytes (not compressible to nothing, not all equal).
fn pattern(n: usize) -> Vec<u8> {
    let mut x: u32 = 0x9e37_79b9;
    (0..n)
        .map(|_| {
            x ^= x << 13;
            x ^= x >> 17;
            x ^= x << 5;
            x as u8
        })
        .collect()
}

#[tokio::test]
async fn the_s3_store_keeps_the_blob_store_contract() {
    let Some(moto) = Moto::start().await else { return };
    let dir = fresh_dir("s3-contract");
    let blobs = moto.blobs(&moto.url("site/a"), &dir);
    // 2.5 parts: a multipart upload of three parts, the last one short.
    let bytes = pattern(PART_BYTES * 5 / 2);
    let src = blobs.scratch().join("upload.bin");
    std::fs::write(&src, &bytes).unwrap();
    blobs.put_file("volumes/v1/image.nii", &src).await.unwrap();
    assert!(!src.exists(), "the store did not take the file");
    let small = blobs.scratch().join("small.json");
    std::fs::write(&small, b"{}").unwrap();
    blobs.put_file("results/j1/a1/quality.json", &small).await.unwrap();

    let mut listed: Vec<(String, u64)> =
        blobs.list().await.unwrap().into_iter().map(|e| (e.key, e.len)).collect();
    listed.sort();
    assert_eq!(
        listed,
        [
            ("results/j1/a1/quality.json".to_string(), 2),
            ("volumes/v1/image.nii".to_string(), bytes.len() as u64)
        ]
    );
    let (len, mut reader) = blobs.open("volumes/v1/image.nii").await.unwrap().unwrap();
    let mut got = Vec::new();
    reader.read_to_end(&mut got).await.unwrap();
    assert_eq!((len as usize, Sha256::digest(&got)), (bytes.len(), Sha256::digest(&bytes)));
    // Ranged download into the cache; a second call uses the cached file.
    let p = blobs.local_path("volumes/v1/image.nii").await.unwrap().unwrap();
    assert!(p.starts_with(dir.join("blob-cache")));
    assert_eq!(Sha256::digest(std::fs::read(&p).unwrap()), Sha256::digest(&bytes));
    assert_eq!(blobs.local_path("volumes/v1/image.nii").await.unwrap(), Some(p));
    assert!(blobs.open("volumes/none").await.unwrap().is_none());
    assert!(blobs.local_path("volumes/none").await.unwrap().is_none());
    for bad in ["../x", "a//b", "", "a/./b", "a\\b"] {
        assert!(blobs.open(bad).await.is_err(), "{bad:?}");
    }
    blobs.delete_prefix("results/j1").await.unwrap();
    blobs.delete("volumes/none").await.unwrap();
    let keys: Vec<String> = blobs.list().await.unwrap().into_iter().map(|e| e.key).collect();
    assert_eq!(keys, ["volumes/v1/image.nii"]);
    // Another prefix of the same bucket sees none of it.
    let other = moto.blobs(&moto.url("site/b"), &dir);
    assert!(other.list().await.unwrap().is_empty());
}

#[tokio::test]
async fn a_job_on_the_s3_store_keeps_its_volume_and_results_in_the_bucket_only() {
    let Some(moto) = Moto::start().await else { return };
    let env = moto.env();
    let url = moto.url("svc");
    let mut vars: Vec<(&str, &str)> = env.iter().map(|(k, v)| (*k, v.as_str())).collect();
    vars.push(("ATLASMORPH_BLOB_URL", &url));
    let dir = fresh_dir("s3-job");
    let app = spawn_app_with(&dir, &vars).await;
    let v = app.upload_nifti(&demo_inputs().join("subject.nii.gz")).await;
    let (s, j) = app.create_job(&demo_job(&v)).await;
    assert_eq!(s, 202, "{j}");
    let done =
        app.wait_state(j["id"].as_str().unwrap(), &["succeeded", "failed"], Duration::from_secs(300)).await;
    assert_eq!(done["state"], "succeeded", "{done}");
    let mesh = app.get(&format!("/v1/jobs/{}/mesh?format=vtk", j["id"].as_str().unwrap())).await;
    assert_eq!(mesh.status(), 200);
    let mesh = mesh.bytes().await.unwrap();
    assert!(mesh.starts_with(b"# vtk DataFile"));
    assert!(!dir.join("blobs").exists(), "the local blob folder was used");
    // The bucket holds the volume and the results, and the mesh served is the stored one.
    let blobs = moto.blobs(&url, &fresh_dir("s3-job-reader"));
    let keys: Vec<String> = blobs.list().await.unwrap().into_iter().map(|e| e.key).collect();
    let vid = v["id"].as_str().unwrap();
    assert!(keys.iter().any(|k| k.starts_with(&format!("volumes/{vid}"))), "{keys:?}");
    let stored =
        keys.iter().find(|k| k.ends_with("/mesh.vtk")).unwrap_or_else(|| panic!("no mesh in {keys:?}"));
    let (_, mut r) = blobs.open(stored).await.unwrap().unwrap();
    let mut got = Vec::new();
    r.read_to_end(&mut got).await.unwrap();
    assert_eq!(got, mesh.to_vec());
}
