//! Black-box tests of `atlasmorph serve`: each test starts the real binary on port 0 with its own
//! data folder and talks HTTP to it (zero2prod's `spawn_app`).

mod helpers;

mod batches;
mod callbacks;
mod connections;
mod crash;
mod durability;
mod edges;
mod errors;
mod fairness;
mod fleet;
mod flow;
mod job_budget;
mod jobs;
mod limits;
mod memory;
mod postgres;
mod queue_bound;
mod rate_limit;
mod s3;
mod storage_quota;
mod sweep;
mod tenants;
mod tokens;
mod uploads;
mod wakeups;
