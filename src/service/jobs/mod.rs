//! The job runner: workers claim jobs from the [`Repo`](super::store::Repo) under a lease kept
//! alive by heartbeats, run the pipeline ([`crate::workflow::run_job`]) on the rayon pool behind a
//! panic boundary, store every result, and only then mark the job `succeeded`.
//!
//! Errors are *permanent* (bad input, a registration that cannot run, a panic: the job fails) or
//! *transient* (storage and I/O: the job is queued again with back-off until its attempts run out).
//! A worker that dies leaves its lease to expire; the next claim takes the job again.
//!
//! **Memory: estimate and reserve.** Every job carries its estimated peak memory
//! ([`crate::service::job_limits::cost_model`], computed at `POST /v1/jobs`, an upper bound of
//! the peak RSS measured on the calibration runs). The workers of a process share one budget
//! (`job_memory_budget_bytes`, by default the machine's or cgroup's memory less 1 GiB and, in
//! `serve`, less the ingest budget). Under [`AppState::claim_lock`] a worker reads what is free,
//! claims only a job whose estimate fits it (larger ones stay queued for a later claim, here or
//! in another process) and reserves the estimate; the reservation is given back when the job
//! ends, and waiting workers are woken. So the jobs running in a process together hold at most
//! the budget, and as long as each estimate is an upper bound, a job cannot exhaust the memory
//! that other tenants' running jobs rely on: an allocation failure needs one job to pass its own
//! estimate. A job larger than the whole budget is claimed only by an idle worker with nothing
//! reserved and fails `over_worker_budget` at once.
//!
//! Not covered: this is not a child process. A job whose real use passes its estimate (a bug in
//! the model, an input the model does not describe) can still make the allocator abort, or the
//! kernel's OOM killer end, the whole process with every job in it; uploads decoding in `serve`
//! are held to their own budget (`max_ingest_memory_bytes`), not this one; and other processes on
//! the machine are not counted. Jobs are claimed by fit, so a large job can wait while smaller ones
//! behind it run.

pub mod callback;
pub mod callback_tls;
pub mod callback_url;
pub mod execute;
pub mod failure;

pub use execute::{result_prefix, RESULT_FILES};

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

use tokio::sync::watch;

use super::budget::Reservation;
use super::store::{now_ms, Finish, Heartbeat, JobFailure, JobRecord, MemoryFit, Progress, StoreError};
use super::AppState;
use failure::JobFailureCode;

/// Start `n` workers; they stop claiming when `shutdown` turns true and end after their running
/// job ([`drain`]).
pub fn spawn_workers(
    state: &AppState,
    n: usize,
    shutdown: watch::Receiver<bool>,
) -> Vec<tokio::task::JoinHandle<()>> {
    let (budget, per_job) = (state.job_budget.limit(), state.config.max_job_memory_bytes);
    if n > 0 && budget < per_job {
        tracing::warn!(
            job_memory_budget_bytes = budget,
            max_job_memory_bytes = per_job,
            "the job budget is smaller than max_job_memory_bytes: jobs estimated above it fail \
             over_worker_budget here"
        );
    }
    (0..n)
        .map(|i| {
            let state = state.clone();
            let shutdown = shutdown.clone();
            let id = format!("{}-{}-w{i}", hostname(), std::process::id());
            tokio::spawn(async move { worker_loop(state, id, shutdown).await })
        })
        .collect()
}

fn hostname() -> String {
    std::fs::read_to_string("/etc/hostname").map(|s| s.trim().to_string()).unwrap_or_else(|_| "host".into())
}

async fn worker_loop(state: AppState, worker: String, mut shutdown: watch::Receiver<bool>) {
    let lease_ms = state.config.lease_seconds as i64 * 1000;
    let poll = Duration::from_millis(state.config.worker_poll_ms);
    tracing::info!(%worker, "worker started");
    let mut idle = false;
    loop {
        if *shutdown.borrow() {
            break;
        }
        // One lease-owner name per claim: a finish or heartbeat from an earlier claim of the same
        // worker (a lease it lost) can never pass for the current one.
        let claimant = format!("{worker}/{}", uuid::Uuid::new_v4().simple());
        match claim_within_budget(&state, &claimant, lease_ms).await {
            Ok(Some((job, reserved))) => {
                idle = false;
                // Its lease is a new due time: an idle worker of this process wakes to note it.
                state.job_notify.notify_one();
                match reserved {
                    Some(reservation) => {
                        run_one(&state, &claimant, job).await;
                        drop(reservation);
                        record_reserved(&state);
                        // Memory was given back: every waiting worker looks for a job that fits
                        // (and the next one to wait, if none is waiting yet).
                        state.job_notify.notify_waiters();
                        state.job_notify.notify_one();
                    }
                    None => refuse_over_budget(&state, &claimant, &job).await,
                }
            }
            Ok(None) => {
                if !idle {
                    tracing::info!(%worker, "worker idle, waiting for a job");
                    idle = true;
                }
                // Batches whose last job ended without an end step here (an expired lease with no
                // attempts left is failed by the claim itself): their callback goes now.
                callback::sweep_ended_batches(&state).await;
                // Announced jobs wake it at once (a notification sent after the claim above is
                // kept by the `Notify`); time-due ones when they are due; the poll is a fallback.
                let now = now_ms();
                let window = state.config.batch_window;
                let due = state.repo.next_due(now, window.is_open(now)).await.unwrap_or_else(|e| {
                    tracing::warn!(error = %e, "reading the next due job failed");
                    None
                });
                // A closed batch window opens: batch jobs become claimable then.
                let due = match (due, window.next_open(now)) {
                    (Some(a), Some(b)) => Some(a.min(b)),
                    (a, b) => a.or(b),
                };
                tokio::select! {
                    _ = state.job_notify.notified() => {}
                    _ = tokio::time::sleep(super::wakeup::idle_wait(now, due, poll)) => {}
                    _ = shutdown.changed() => {}
                }
            }
            Err(e) => {
                tracing::error!(error = %e, "claiming a job failed");
                tokio::time::sleep(Duration::from_secs(1)).await;
            }
        }
    }
    tracing::info!(%worker, "worker stopped");
}

/// Wait for the workers of a stopping process (their loops claim nothing more): up to
/// `drain_seconds` for the running jobs to end, then stop those still running and put them back in
/// the queue for another worker ([`Repo::release`](super::store::Repo::release)).
pub async fn drain(state: &AppState, workers: Vec<tokio::task::JoinHandle<()>>) {
    let mut all = futures_util::future::join_all(workers);
    let limit = Duration::from_secs(state.config.drain_seconds);
    if tokio::time::timeout(limit, &mut all).await.is_ok() {
        tracing::info!("drained: every running job ended");
        return;
    }
    let running: Vec<String> = state.cancels.lock().map(|m| m.keys().cloned().collect()).unwrap_or_default();
    tracing::warn!(
        jobs = running.len(),
        "drain time over: stopping the running jobs and queueing them again"
    );
    state.releasing.store(true, Ordering::Relaxed);
    if let Ok(m) = state.cancels.lock() {
        for flag in m.values() {
            flag.store(true, Ordering::Relaxed);
        }
    }
    all.await;
}

/// Give a stopped job back to the queue (a drain's end); its results so far are dropped.
async fn release(state: &AppState, worker: &str, job: &JobRecord) {
    // First: the next attempt has this attempt's number again, so its results go to the same place.
    if let Err(e) = state.blobs.delete_prefix(&execute::result_prefix(&job.id, job.attempts)).await {
        tracing::warn!(job = %job.id, error = %e, "results of a released attempt not removed");
    }
    match state.repo.release(&job.id, worker, now_ms()).await {
        Ok(Some(after)) => {
            tracing::info!(job = %job.id, "job put back in the queue (or cancelled, if that was asked)");
            // A cancellation that was asked ends the job here: its callbacks go.
            if after.is_terminal() {
                callback::after_end(state, &job.id).await;
            }
        }
        Ok(None) => tracing::warn!(job = %job.id, "lease lost before the job could be put back"),
        Err(e) => tracing::error!(job = %job.id, error = %e, "job not put back; its lease will expire"),
    }
    state.job_cache.invalidate(&job.id);
}

/// Claim a job whose estimated memory fits this process's free job budget and reserve it, under
/// the claim lock. With nothing reserved any job is claimed; one larger than the whole budget comes
/// back without a reservation.
async fn claim_within_budget(
    state: &AppState,
    claimant: &str,
    lease_ms: i64,
) -> Result<Option<(JobRecord, Option<Reservation>)>, StoreError> {
    let _turn = state.claim_lock.lock().await;
    let budget = &state.job_budget;
    let free_bytes = if budget.is_idle() { u64::MAX } else { budget.available() };
    let fit = MemoryFit { free_bytes, unknown_bytes: state.config.max_job_memory_bytes };
    let now = now_ms();
    let batch_open = state.config.batch_window.is_open(now);
    let claim = state.repo.claim_fitting(claimant, now, lease_ms, fit, batch_open).await?;
    // Jobs whose worker stopped answering and that cannot run again were ended by the claim:
    // their callbacks go now.
    for id in &claim.ended {
        tracing::warn!(job = %id, "lease expired with no attempt left (or cancelled): job ended");
        state.job_cache.invalidate(id);
        callback::after_end(state, id).await;
    }
    let Some(job) = claim.job else {
        return Ok(None);
    };
    // Under the lock reservations only shrink, so what fitted the free bytes is still free.
    let reserved = budget.try_reserve(fit.need(&job));
    record_reserved(state);
    Ok(Some((job, reserved)))
}

/// The `atlasmorph_job_memory_reserved_bytes` gauge: what this process's running jobs reserve.
fn record_reserved(state: &AppState) {
    let b = &state.job_budget;
    metrics::gauge!("atlasmorph_job_memory_reserved_bytes")
        .set(b.limit().saturating_sub(b.available()) as f64);
}

/// End a claimed job whose estimate is more than the whole job budget of this process.
async fn refuse_over_budget(state: &AppState, claimant: &str, job: &JobRecord) {
    let need = MemoryFit { free_bytes: 0, unknown_bytes: state.config.max_job_memory_bytes }.need(job);
    tracing::warn!(job = %job.id, need, budget = state.job_budget.limit(), "job larger than the job budget");
    let finish = Finish::Failed(JobFailureCode::OverWorkerBudget.failure(format!(
        "the job's estimated peak memory ({} MiB) is more than this worker's whole job budget \
         ({} MiB, job_memory_budget_bytes)",
        need >> 20,
        state.job_budget.limit() >> 20
    )));
    match state.repo.finish(&job.id, claimant, &finish, now_ms()).await {
        Ok(_) => callback::after_end(state, &job.id).await,
        Err(e) => tracing::error!(job = %job.id, error = %e, "the end of the job was not recorded"),
    }
    state.job_cache.invalidate(&job.id);
}

/// Run one claimed job to its end.
async fn run_one(state: &AppState, worker: &str, job: JobRecord) {
    let id = job.id.clone();
    tracing::info!(job = %id, attempt = job.attempts, "job started");
    metrics::counter!("atlasmorph_jobs_started_total").increment(1);
    let cancel = Arc::new(AtomicBool::new(job.cancel_requested));
    let lost = Arc::new(AtomicBool::new(false));
    state.cancels.lock().map(|mut m| m.insert(id.clone(), cancel.clone())).ok();
    state.job_cache.invalidate(&id);

    // Heartbeats: extend the lease; pick up cancellation from other processes; notice a lost lease.
    let hb = {
        let (repo, id, worker) = (state.repo.clone(), id.clone(), worker.to_string());
        let (cancel, lost) = (cancel.clone(), lost.clone());
        let lease_ms = state.config.lease_seconds as i64 * 1000;
        let silent = execute::suppress_heartbeats(job.attempts);
        tokio::spawn(async move {
            let every = Duration::from_millis((lease_ms / 3).max(200) as u64);
            loop {
                tokio::time::sleep(every).await;
                if silent {
                    continue;
                }
                match repo.heartbeat(&id, &worker, now_ms() + lease_ms).await {
                    Ok(Heartbeat::Held { cancel_requested }) => {
                        if cancel_requested {
                            cancel.store(true, Ordering::Relaxed);
                        }
                    }
                    Ok(Heartbeat::Lost) => {
                        tracing::warn!(job = %id, "lease lost; abandoning the job");
                        lost.store(true, Ordering::Relaxed);
                        cancel.store(true, Ordering::Relaxed);
                        break;
                    }
                    Err(e) => tracing::warn!(job = %id, error = %e, "heartbeat failed"),
                }
            }
        })
    };

    // Progress: the pipeline reports from rayon threads; the latest step is written to the store.
    let (tx, mut rx) =
        tokio::sync::watch::channel(Progress { stage: "loading".into(), ..Progress::default() });
    let writer = {
        let (repo, id, worker) = (state.repo.clone(), id.clone(), worker.to_string());
        let cache = state.job_cache.clone();
        tokio::spawn(async move {
            loop {
                let p = rx.borrow_and_update().clone();
                if let Err(e) = repo.set_progress(&id, &worker, &p).await {
                    tracing::warn!(job = %id, error = %e, "progress not recorded");
                }
                cache.invalidate(&id);
                if rx.changed().await.is_err() {
                    break;
                }
                tokio::time::sleep(Duration::from_millis(100)).await;
            }
        })
    };

    let started = std::time::Instant::now();
    let finish = execute::execute(state, &job, cancel.clone(), tx).await;
    let _ = writer.await;
    hb.abort();
    state.cancels.lock().map(|mut m| m.remove(&id)).ok();
    if lost.load(Ordering::Relaxed) {
        return;
    }
    if state.releasing.load(Ordering::Relaxed) && !matches!(finish, Finish::Succeeded(_)) {
        release(state, worker, &job).await;
        return;
    }
    let finish = match finish {
        Finish::Retry { failure, .. } if job.attempts >= job.max_attempts => Finish::Failed(JobFailure {
            code: failure.code,
            message: format!("{} (after {} attempts)", failure.message, job.attempts),
        }),
        other => other,
    };
    let ended = state.repo.finish(&id, worker, &finish, now_ms()).await;
    state.job_cache.invalidate(&id);
    match ended {
        Ok(true) => {
            if matches!(finish, Finish::Succeeded(_)) && !job.spec.send_results_to.is_empty() {
                if let Err(e) =
                    state.repo.queue_exports(&id, &job.tenant, &job.spec.send_results_to, now_ms()).await
                {
                    tracing::error!(job = %id, error = %e, "the job's results were not queued for its peers");
                }
            }
            if matches!(finish, Finish::Succeeded(_)) {
                crate::service::failpoint::stall_at(&format!(
                    "{}:finished",
                    execute::result_prefix(&id, job.attempts)
                ))
                .await;
            }
            let name = match &finish {
                Finish::Succeeded(_) => "succeeded",
                Finish::Failed(_) => "failed",
                Finish::Cancelled => "cancelled",
                Finish::Retry { .. } => "retry",
            };
            tracing::info!(job = %id, outcome = name, seconds = started.elapsed().as_secs_f64(), "job ended");
            metrics::counter!("atlasmorph_jobs_finished_total", "outcome" => name).increment(1);
            metrics::histogram!("atlasmorph_job_seconds", "outcome" => name)
                .record(started.elapsed().as_secs_f64());
            if let Finish::Succeeded(summary) = &finish {
                for pair in summary.get("timings").and_then(|t| t.as_array()).into_iter().flatten() {
                    if let (Some(stage), Some(secs)) =
                        (pair.get(0).and_then(|v| v.as_str()), pair.get(1).and_then(|v| v.as_f64()))
                    {
                        metrics::histogram!("atlasmorph_stage_seconds", "stage" => stage.to_string())
                            .record(secs);
                    }
                }
            }
            if matches!(finish, Finish::Retry { .. }) {
                state.job_notify.notify_one();
            } else {
                callback::after_end(state, &id).await;
            }
        }
        Ok(false) => {
            tracing::warn!(job = %id, attempt = job.attempts, "lease lost before the end was recorded");
            // This attempt's results are nobody's: the job belongs to another attempt now.
            let prefix = execute::result_prefix(&id, job.attempts);
            if let Err(e) = state.blobs.delete_prefix(&prefix).await {
                tracing::warn!(job = %id, error = %e, "results of a lost attempt not removed");
            }
        }
        Err(e) => {
            tracing::error!(job = %id, error = %e, "the end of the job was not recorded; it will run again")
        }
    }
}
