//! Fleet benchmarks (issue 12, item 7; `benches/fleet/README.md`). Not a test: it asserts nothing.
//!
//! - `claim-latency [--queued N] [--claims M] [--claimers K]`: a fresh PostgreSQL database
//!   (`ATLASMORPH_TEST_POSTGRES`, default `postgres://postgres@127.0.0.1:5432/test`) with N queued
//!   jobs (default 10 000, from 50 tenants, both priorities), then M claims (default 1000) by K
//!   concurrent claimers (default 1; each claim is the store's own `claim_fitting`, with its
//!   expired-lease updates and tenant turn); prints p50, p99 and max in ms.
//! - `blob --bytes N --dir DIR [--s3 s3://bucket/prefix]`: puts a file of N bytes into the store and
//!   reads it back to a local file (`local_path`), timing each; the local folder store when `--s3`
//!   is absent, else the S3 store configured from the `AWS_*` variables.

use std::time::{Duration, Instant};

use atlasmorph::registration::params::{Preset, RegistrationParams};
use atlasmorph::service::store::blob::LocalBlobs;
use atlasmorph::service::store::s3::S3Blobs;
use atlasmorph::service::store::sql::SqlRepo;

#[path = "../../tests/support/fresh_database.rs"]
mod support;
use atlasmorph::service::store::{
    BatchRecord, BatchSpec, BlobStore, JobRecord, JobSpec, Lineage, MemoryFit, Priority, QueueLimits, Repo,
};
use support::fresh_database;

fn flag<T: std::str::FromStr>(args: &[String], name: &str, default: T) -> T {
    args.iter()
        .position(|a| a == name)
        .and_then(|i| args.get(i + 1))
        .map(|v| v.parse().unwrap_or_else(|_| panic!("{name}: bad value {v}")))
        .unwrap_or(default)
}

fn job(i: usize, batch: &str) -> JobRecord {
    let priority = if i % 4 == 0 { Priority::Interactive } else { Priority::Batch };
    let spec = JobSpec::new("demo-tongue", &format!("vol_{i}"), Preset::Tongue, RegistrationParams::tongue());
    let job =
        JobRecord::queued(format!("job_{i:06}"), format!("t{}", i % 50), priority, spec, 1_000 + i as i64, 3);
    JobRecord { lineage: Lineage { batch: Some((batch.to_string(), i as u64)), retry_of: None }, ..job }
}

fn percentile(sorted: &[f64], p: f64) -> f64 {
    let i = ((sorted.len() - 1) as f64 * p).round() as usize;
    sorted[i]
}

async fn claim_latency(args: &[String]) {
    let (queued, claims, claimers) = (
        flag(args, "--queued", 10_000usize),
        flag(args, "--claims", 1000usize),
        flag(args, "--claimers", 1usize),
    );
    let repo = std::sync::Arc::new(SqlRepo::connect(&fresh_database().await).await.unwrap());
    let jobs: Vec<JobRecord> = (0..queued).map(|i| job(i, "batch_bench")).collect();
    let batch = BatchRecord {
        id: "batch_bench".into(),
        tenant: "t0".into(),
        spec: BatchSpec {
            atlas_id: "demo-tongue".into(),
            priority: Priority::Batch,
            not_before_ms: 0,
            label: None,
            callback_url: None,
        },
        items: queued as u64,
        idempotency_key: None,
        request_hash: String::new(),
        created_ms: 0,
    };
    let t = Instant::now();
    repo.insert_batch(&batch, &jobs, QueueLimits::UNBOUNDED).await.unwrap();
    println!("inserted {queued} queued jobs in one transaction: {:.2} s", t.elapsed().as_secs_f64());
    let per = claims.div_ceil(claimers);
    let mut tasks = Vec::new();
    for c in 0..claimers {
        let repo = repo.clone();
        tasks.push(tokio::spawn(async move {
            let mut ms = Vec::with_capacity(per);
            for k in 0..per {
                let t = Instant::now();
                let now = 10_000_000 + (c * per + k) as i64;
                let got = repo
                    .claim_fitting(&format!("w{c}"), now, 3_600_000, MemoryFit::ANY, true)
                    .await
                    .unwrap()
                    .job;
                ms.push(t.elapsed().as_secs_f64() * 1000.0);
                assert!(got.is_some(), "the queue ran dry");
            }
            ms
        }));
    }
    let mut all = Vec::new();
    for t in tasks {
        all.extend(t.await.unwrap());
    }
    all.sort_by(f64::total_cmp);
    println!(
        "claim latency, {} claims by {claimers} claimer(s) from {queued} queued jobs: p50 {:.2} ms, p99 {:.2} ms, max {:.2} ms",
        all.len(),
        percentile(&all, 0.5),
        percentile(&all, 0.99),
        all.last().unwrap()
    );
}

async fn blob(args: &[String]) {
    let bytes: u64 = flag(args, "--bytes", 500_000_000u64);
    let dir = std::path::PathBuf::from(flag(args, "--dir", String::from("target/fleet-bench")));
    let s3: String = flag(args, "--s3", String::new());
    std::fs::create_dir_all(&dir).unwrap();
    let store: Box<dyn BlobStore> = if s3.is_empty() {
        Box::new(LocalBlobs::open(&dir).unwrap())
    } else {
        Box::new(S3Blobs::open(&s3, &dir, u64::MAX).unwrap())
    };
    let src = store.scratch().join("bench.bin");
    {
        use std::io::Write;
        let mut f = std::io::BufWriter::new(std::fs::File::create(&src).unwrap());
        let mut x: u64 = 0x9e37_79b9_7f4a_7c15;
        let mut buf = vec![0u8; 1 << 20];
        let mut left = bytes;
        while left > 0 {
            for b in buf.chunks_mut(8) {
                x ^= x << 13;
                x ^= x >> 7;
                x ^= x << 17;
                b.copy_from_slice(&x.to_le_bytes()[..b.len()]);
            }
            let n = left.min(buf.len() as u64) as usize;
            f.write_all(&buf[..n]).unwrap();
            left -= n as u64;
        }
    }
    let key = format!("bench/{}/blob.bin", uuid::Uuid::new_v4().simple());
    let t = Instant::now();
    store.put_file(&key, &src).await.unwrap();
    let up = t.elapsed();
    let t = Instant::now();
    let p = store.local_path(&key).await.unwrap().expect("the blob");
    let down = t.elapsed();
    assert_eq!(std::fs::metadata(&p).unwrap().len(), bytes);
    let mbps = |d: Duration| bytes as f64 / 1e6 / d.as_secs_f64();
    println!(
        "{} {bytes} bytes: upload {:.2} s ({:.0} MB/s), download to a local file {:.2} s ({:.0} MB/s)",
        if s3.is_empty() { "local folder" } else { "S3" },
        up.as_secs_f64(),
        mbps(up),
        down.as_secs_f64(),
        mbps(down)
    );
    store.delete_prefix(key.rsplit_once('/').unwrap().0).await.unwrap();
}

#[tokio::main]
async fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    match args.first().map(String::as_str) {
        Some("claim-latency") => claim_latency(&args).await,
        Some("blob") => blob(&args).await,
        _ => {
            eprintln!("usage: fleet claim-latency [--queued N] [--claims M] [--claimers K] | blob --bytes N --dir DIR [--s3 URL]");
            std::process::exit(2);
        }
    }
}
