//! `callback_url`: when a job ends, its view is POSTed there as JSON, retried with exponential
//! back-off (`callback_attempts`, from `callback_backoff_seconds`). Delivery is at least once and
//! best effort: a process restart drops pending retries (the job itself is never affected).

use std::time::Duration;

use crate::service::routes::jobs::JobView;
use crate::service::AppState;

/// Deliver the callback of a job that has just ended (in the background).
pub async fn after_end(state: &AppState, id: &str) {
    let job = match state.repo.job_any_tenant(id).await {
        Ok(Some(j)) => j,
        _ => return,
    };
    let Some(url) = job.spec.callback_url.clone() else { return };
    let body = JobView::of(&job);
    let (client, attempts, backoff) =
        (state.http.clone(), state.config.callback_attempts.max(1), state.config.callback_backoff_seconds);
    let id = id.to_string();
    tokio::spawn(async move {
        let mut wait = backoff.max(0.0);
        for attempt in 1..=attempts {
            let sent = client.post(&url).json(&body).timeout(Duration::from_secs(10)).send().await;
            match sent {
                Ok(r) if r.status().is_success() => {
                    tracing::info!(job = %id, attempt, "callback delivered");
                    metrics::counter!("atlasmorph_callbacks_total", "outcome" => "delivered").increment(1);
                    return;
                }
                Ok(r) => tracing::warn!(job = %id, attempt, status = %r.status(), "callback refused"),
                Err(e) => tracing::warn!(job = %id, attempt, error = %e, "callback failed"),
            }
            if attempt < attempts {
                tokio::time::sleep(Duration::from_secs_f64(wait)).await;
                wait *= 2.0;
            }
        }
        metrics::counter!("atlasmorph_callbacks_total", "outcome" => "abandoned").increment(1);
    });
}
