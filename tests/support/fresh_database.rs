//! A fresh PostgreSQL database for a test or a benchmark, on the server of
//! `ATLASMORPH_TEST_POSTGRES` (default `postgres://postgres@127.0.0.1:5432/test`: 127.0.0.1:5432,
//! trust auth; `.ci/run` starts it). Included by path (`#[path]`) where it is needed: the API
//! tests, the deployment tests and the fleet benchmark.

/// Create a database with a new name; its URL.
pub async fn fresh_database() -> String {
    use sqlx::Connection;
    let admin = std::env::var("ATLASMORPH_TEST_POSTGRES")
        .unwrap_or_else(|_| "postgres://postgres@127.0.0.1:5432/test".into());
    let mut conn = sqlx::PgConnection::connect(&admin)
        .await
        .expect("PostgreSQL on 127.0.0.1:5432 (run .ci/run, which starts it)");
    let name = format!("atlasmorph_{}", uuid::Uuid::new_v4().simple());
    sqlx::query(sqlx::AssertSqlSafe(format!("CREATE DATABASE {name}"))).execute(&mut conn).await.unwrap();
    format!("{}/{name}", admin.rsplit_once('/').unwrap().0)
}
