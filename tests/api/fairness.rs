//! Fairness (issue 10, item 5): claims go round-robin across tenants within a priority, so one
//! tenant's backlog does not starve another tenant's job, on SQLite and PostgreSQL; priority still
//! comes first.

use crate::helpers::*;
use crate::postgres::fresh_database;
use atlasmorph::service::store::sql::SqlRepo;
use atlasmorph::service::store::{Priority, Repo};

/// The tenant of each claim, in order, until the queue is empty.
async fn claim_order(repo: &SqlRepo) -> Vec<String> {
    let mut order = Vec::new();
    let mut now = 100_000;
    while let Some(j) = repo.claim("w", now, 600_000).await.unwrap() {
        order.push(j.id);
        now += 10;
    }
    order
}

async fn one_backlog_does_not_starve_another_tenant(url: &str) {
    let repo = SqlRepo::connect(url).await.unwrap();
    // Tenant "big" queued 20 jobs before "small" and "other" queued one each.
    for i in 0..20 {
        let j = queued_record(&format!("big_{i:02}"), "big", Priority::Interactive, 1000 + i);
        repo.insert_job(&j, 1000).await.unwrap();
    }
    repo.insert_job(&queued_record("small_00", "small", Priority::Interactive, 5000), 1000).await.unwrap();
    repo.insert_job(&queued_record("other_00", "other", Priority::Interactive, 6000), 1000).await.unwrap();
    // A batch job of a tenant never served still waits for every interactive job.
    repo.insert_job(&queued_record("batch_00", "batch", Priority::Batch, 0), 1000).await.unwrap();
    let order = claim_order(&repo).await;
    assert_eq!(order.len(), 23, "{order:?} ({url})");
    // Round-robin: big, small, other, then big's backlog in age order; then the batch job.
    assert_eq!(&order[..4], ["big_00", "small_00", "other_00", "big_01"], "({url})");
    let rest: Vec<String> = (2..20).map(|i| format!("big_{i:02}")).collect();
    assert_eq!(&order[4..22], rest.as_slice(), "({url})");
    assert_eq!(order[22], "batch_00", "({url})");

    // Later a new job of "small" is taken before "big"'s next, though "big"'s is older.
    repo.insert_job(&queued_record("big_20", "big", Priority::Interactive, 7000), 1000).await.unwrap();
    repo.insert_job(&queued_record("small_01", "small", Priority::Interactive, 8000), 1000).await.unwrap();
    assert_eq!(claim_order(&repo).await, ["small_01", "big_20"], "({url})");
}

#[tokio::test]
async fn one_tenants_20_queued_jobs_do_not_starve_another_tenants_job_on_sqlite() {
    let dir = fresh_dir("fair-sqlite");
    one_backlog_does_not_starve_another_tenant(&format!("sqlite://{}?mode=rwc", dir.join("q.db").display()))
        .await;
}

#[tokio::test]
async fn one_tenants_20_queued_jobs_do_not_starve_another_tenants_job_on_postgres() {
    one_backlog_does_not_starve_another_tenant(&fresh_database().await).await;
}
