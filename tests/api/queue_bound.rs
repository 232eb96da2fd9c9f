//! Fairness (issue 10, item 5): the queue bound and the per-tenant quota are checked atomically
//! with the insert, so concurrent inserts never overshoot them, on both stores; over HTTP a tenant
//! at its quota gets 429 `tenant_quota` naming the limit while other tenants still queue jobs.

use std::sync::Arc;

use serde_json::Value;

use crate::helpers::*;
use crate::postgres::fresh_database;
use atlasmorph::service::store::sql::SqlRepo;
use atlasmorph::service::store::{Inserted, JobRecord, JobState, Priority, QueueLimits, Repo};

fn queued_job(tenant: &str, i: usize) -> JobRecord {
    queued_record(&format!("job_{tenant}_{i:04}"), tenant, Priority::Interactive, 1000 + i as i64)
}

/// Insert `n` jobs of `tenant` at once; how many were created, refused as queue full and refused
/// as over the tenant's quota.
async fn insert_at_once(
    repo: &Arc<SqlRepo>,
    tenant: &str,
    n: usize,
    limits: QueueLimits,
) -> (usize, usize, usize) {
    let tasks: Vec<_> = (0..n)
        .map(|i| {
            let repo = repo.clone();
            let job = queued_job(tenant, i);
            tokio::spawn(async move { repo.insert_job_limited(&job, limits).await })
        })
        .collect();
    let (mut created, mut full, mut quota) = (0, 0, 0);
    for t in tasks {
        match t.await.unwrap().unwrap() {
            Inserted::Created(_) => created += 1,
            Inserted::QueueFull => full += 1,
            Inserted::TenantQuota => quota += 1,
            Inserted::Existing(j) => panic!("no idempotency key was given, yet {} existed", j.id),
        }
    }
    (created, full, quota)
}

async fn queued_count(repo: &SqlRepo) -> u64 {
    repo.job_counts().await.unwrap().into_iter().find(|(s, _)| *s == JobState::Queued).unwrap().1
}

async fn bounds_hold_under_concurrent_inserts(url: &str) {
    let repo = Arc::new(SqlRepo::connect(url).await.unwrap());
    // The global bound: 40 inserts at once into a queue of 10.
    let wide = QueueLimits { max_queued: 10, max_queued_per_tenant: 1000 };
    assert_eq!(insert_at_once(&repo, "a", 40, wide).await, (10, 30, 0));
    assert_eq!(queued_count(&repo).await, 10);

    // The per-tenant quota: 30 inserts of tenant b at once with 3 allowed; c is not affected.
    let per_tenant = QueueLimits { max_queued: 1000, max_queued_per_tenant: 3 };
    assert_eq!(insert_at_once(&repo, "b", 30, per_tenant).await, (3, 0, 27));
    assert_eq!(insert_at_once(&repo, "c", 2, per_tenant).await, (2, 0, 0));
    assert_eq!(queued_count(&repo).await, 15);
}

#[tokio::test]
async fn the_queue_bound_and_tenant_quota_hold_under_concurrent_inserts_on_sqlite() {
    let dir = fresh_dir("queue-bound-sqlite");
    bounds_hold_under_concurrent_inserts(&format!("sqlite://{}?mode=rwc", dir.join("q.db").display())).await;
}

#[tokio::test]
async fn the_queue_bound_and_tenant_quota_hold_under_concurrent_inserts_on_postgres() {
    bounds_hold_under_concurrent_inserts(&fresh_database().await).await;
}

/// `n` POST /v1/jobs at once on a server whose queue holds `bound` jobs (no workers, so none
/// leaves the queue): exactly `bound` are queued, every other answer is 429 `queue_full`
/// (problem+json), and the queue holds `bound` jobs afterwards.
async fn parallel_posts_stop_at_the_bound(dir: &std::path::Path, database_url: Option<&str>) {
    const BOUND: usize = 5;
    const REQUESTS: usize = 40;
    let bound = BOUND.to_string();
    let mut env = vec![("ATLASMORPH_WORKERS", "0"), ("ATLASMORPH_MAX_QUEUED_JOBS", bound.as_str())];
    if let Some(url) = database_url {
        env.push(("ATLASMORPH_DATABASE_URL", url));
    }
    let app = spawn_app_with(dir, &env).await;
    let subject = app.upload_nifti(&demo_inputs().join("subject.nii.gz")).await;
    let body = demo_job(&subject);
    let tasks: Vec<_> = (0..REQUESTS)
        .map(|_| {
            let (client, url, body) = (app.client.clone(), app.url("/v1/jobs"), body.clone());
            tokio::spawn(async move { client.post(url).json(&body).send().await.unwrap() })
        })
        .collect();
    let (mut accepted, mut refused) = (0, 0);
    for t in tasks {
        let r = t.await.unwrap();
        match r.status().as_u16() {
            202 => accepted += 1,
            429 => {
                assert_eq!(problem(r).await, (429, "queue_full".to_string()));
                refused += 1;
            }
            other => panic!("POST /v1/jobs answered {other}: {}", r.text().await.unwrap_or_default()),
        }
    }
    assert_eq!((accepted, refused), (BOUND, REQUESTS - BOUND));
    let list: Value = app.get("/v1/jobs?state=queued&limit=200").await.json().await.unwrap();
    assert_eq!(list["jobs"].as_array().map(Vec::len), Some(BOUND), "{list}");
}

#[tokio::test]
async fn parallel_job_posts_never_queue_more_than_the_bound_on_sqlite() {
    parallel_posts_stop_at_the_bound(&fresh_dir("parallel-posts-sqlite"), None).await;
}

#[tokio::test]
async fn parallel_job_posts_never_queue_more_than_the_bound_on_postgres() {
    let url = fresh_database().await;
    parallel_posts_stop_at_the_bound(&fresh_dir("parallel-posts-pg"), Some(&url)).await;
}

#[tokio::test]
async fn a_tenant_at_its_quota_gets_429_naming_the_limit_and_others_still_queue() {
    let dir = fresh_dir("tenant-quota");
    let ta = create_token(&dir, "hospital-a");
    let tb = create_token(&dir, "hospital-b");
    // No workers: jobs stay queued.
    let mut app = spawn_app_with(
        &dir,
        &[
            ("ATLASMORPH_WORKERS", "0"),
            ("ATLASMORPH_MAX_QUEUED_JOBS_PER_TENANT", "2"),
            ("ATLASMORPH_REQUIRE_AUTH", "true"),
        ],
    )
    .await;
    app.token = Some(ta);
    let sa = app.upload_nifti(&demo_inputs().join("subject.nii.gz")).await;
    for _ in 0..2 {
        let (status, body) = app.create_job(&demo_job(&sa)).await;
        assert_eq!(status, 202, "{body}");
    }
    let r = app.post_json("/v1/jobs", &demo_job(&sa)).await;
    assert_eq!(r.headers().get("retry-after").and_then(|v| v.to_str().ok()), Some("30"));
    let ct = r.headers().get("content-type").and_then(|v| v.to_str().ok()).unwrap_or("").to_string();
    let body: Value = r.json().await.unwrap();
    assert_eq!(ct, "application/problem+json");
    assert_eq!((body["status"].as_u64(), body["code"].as_str()), (Some(429), Some("tenant_quota")), "{body}");
    assert!(body["detail"].as_str().unwrap().contains("max_queued_jobs_per_tenant = 2"), "{body}");

    app.token = Some(tb);
    let sb = app.upload_nifti(&demo_inputs().join("subject.nii.gz")).await;
    let (status, body) = app.create_job(&demo_job(&sb)).await;
    assert_eq!(status, 202, "another tenant was refused: {body}");
}
