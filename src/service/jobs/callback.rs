//! `callback_url`: when a job ends, its view is POSTed there as JSON, retried with exponential
//! back-off (`callback_attempts`, from `callback_backoff_seconds`). Delivery is at least once and
//! best effort: a process restart drops pending retries (the job itself is never affected).
//!
//! Each attempt re-checks the URL against the current [`CallbackPolicy`], resolves its host and
//! checks the addresses ([`CallbackUrl::resolve`]), then sends to the checked address with
//! redirects off. `https://` receivers are verified by rustls against the system's roots and
//! those of `callback_ca_file` ([`CallbackRoots`]). With `callback_secret` set, the request carries
//! `X-Atlasmorph-Signature: t=<unix seconds>,v1=<hex HMAC-SHA256(secret, "<t>.<body>")>`.

use std::time::Duration;

use sha2::{Digest, Sha256};

use super::callback_tls::CallbackRoots;
use super::callback_url::{CallbackPolicy, CallbackUrl};
use crate::service::auth::hex;
use crate::service::routes::jobs::JobView;
use crate::service::AppState;

/// The signature header.
pub const SIGNATURE_HEADER: &str = "x-atlasmorph-signature";

/// HMAC-SHA256 (RFC 2104) of `message` under `key`.
pub fn hmac_sha256(key: &[u8], message: &[u8]) -> [u8; 32] {
    const BLOCK: usize = 64;
    let mut k = [0u8; BLOCK];
    if key.len() > BLOCK {
        k[..32].copy_from_slice(&Sha256::digest(key));
    } else {
        k[..key.len()].copy_from_slice(key);
    }
    let pad = |byte: u8| k.map(|b| b ^ byte);
    let inner = Sha256::new().chain_update(pad(0x36)).chain_update(message).finalize();
    Sha256::new().chain_update(pad(0x5c)).chain_update(inner).finalize().into()
}

/// The signature header's value for `body` sent at `unix_seconds`.
pub fn signature(secret: &str, unix_seconds: u64, body: &[u8]) -> String {
    let mut message = format!("{unix_seconds}.").into_bytes();
    message.extend_from_slice(body);
    format!("t={unix_seconds},v1={}", hex(&hmac_sha256(secret.as_bytes(), &message)))
}

/// Deliver the callback of a job that has just ended (in the background), and its batch's when it
/// was the batch's last job to end.
pub async fn after_end(state: &AppState, id: &str) {
    let job = match state.repo.job_any_tenant(id).await {
        Ok(Some(j)) => j,
        _ => return,
    };
    if let Some(url) = job.spec.callback_url.clone() {
        if let Ok(body) = serde_json::to_vec(&JobView::of(&job)) {
            send(state, id.to_string(), url, body);
        }
    }
    if let Some((batch_id, _)) = &job.lineage.batch {
        after_batch_job_end(state, &job.tenant, batch_id).await;
    }
}

/// Mark and announce every batch whose jobs have all ended without a worker's end step marking it
/// ([`Repo::unmarked_ended_batches`](crate::service::store::Repo::unmarked_ended_batches)); run by
/// idle workers.
pub async fn sweep_ended_batches(state: &AppState) {
    match state.repo.unmarked_ended_batches().await {
        Ok(batches) => {
            for (tenant, id) in batches {
                after_batch_job_end(state, &tenant, &id).await;
            }
        }
        Err(e) => tracing::warn!(error = %e, "ended batches could not be read"),
    }
}

/// Send a batch's callback if its jobs have all ended and nobody has sent it yet.
pub async fn after_batch_job_end(state: &AppState, tenant: &str, batch_id: &str) {
    match state.repo.mark_batch_ended(batch_id).await {
        Ok(true) => {}
        Ok(false) => return,
        Err(e) => {
            tracing::warn!(batch = %batch_id, error = %e, "the end of a batch could not be checked");
            return;
        }
    }
    tracing::info!(batch = %batch_id, "batch ended");
    let view = match crate::service::routes::batches::BatchView::load(state, tenant, batch_id).await {
        Ok(Some(v)) => v,
        Ok(None) => return,
        Err(e) => {
            tracing::warn!(batch = %batch_id, error = %e, "the ended batch could not be read");
            return;
        }
    };
    if let (Some(url), Ok(body)) = (view.callback_url.clone(), serde_json::to_vec(&view)) {
        send(state, batch_id.to_string(), url, body);
    }
}

/// POST `body` to `url` in the background, retried with back-off; `id` names the job or batch in
/// the logs.
fn send(state: &AppState, id: String, url: String, body: Vec<u8>) {
    let (attempts, backoff) = (state.config.callback_attempts.max(1), state.config.callback_backoff_seconds);
    let policy = state.callback_policy();
    let secret = state.config.callback_secret.clone();
    let roots = state.callback_roots.clone();
    tokio::spawn(async move {
        let mut wait = backoff.max(0.0);
        for attempt in 1..=attempts {
            match deliver(&url, &policy, &roots, &secret, &body).await {
                Ok(status) if status.is_success() => {
                    tracing::info!(job = %id, attempt, "callback delivered");
                    metrics::counter!("atlasmorph_callbacks_total", "outcome" => "delivered").increment(1);
                    return;
                }
                Ok(status) => tracing::warn!(job = %id, attempt, %status, "callback refused"),
                Err(Refused::Policy(why)) => {
                    // Not retried: the next attempt would be refused the same way.
                    tracing::warn!(job = %id, error = %why, "callback not sent");
                    metrics::counter!("atlasmorph_callbacks_total", "outcome" => "blocked").increment(1);
                    return;
                }
                Err(Refused::Send(e)) => tracing::warn!(job = %id, attempt, error = %e, "callback failed"),
            }
            if attempt < attempts {
                tokio::time::sleep(Duration::from_secs_f64(wait)).await;
                wait *= 2.0;
            }
        }
        metrics::counter!("atlasmorph_callbacks_total", "outcome" => "abandoned").increment(1);
    });
}

enum Refused {
    Policy(super::callback_url::CallbackError),
    Send(String),
}

/// One attempt: check, resolve, send to the checked address without following redirects.
async fn deliver(
    url: &str,
    policy: &CallbackPolicy,
    roots: &CallbackRoots,
    secret: &str,
    body: &[u8],
) -> Result<reqwest::StatusCode, Refused> {
    let url = CallbackUrl::parse(url, policy).map_err(Refused::Policy)?;
    let addr = url.resolve(policy).await.map_err(Refused::Policy)?;
    let client = roots
        .apply(reqwest::Client::builder())
        .redirect(reqwest::redirect::Policy::none())
        .resolve(url.host(), addr)
        .timeout(Duration::from_secs(10))
        .build()
        .map_err(|e| Refused::Send(e.to_string()))?;
    let mut request = client
        .post(url.as_str())
        .header(reqwest::header::CONTENT_TYPE, "application/json")
        .body(body.to_vec());
    if !secret.is_empty() {
        let now = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_secs())
            .unwrap_or(0);
        request = request.header(SIGNATURE_HEADER, signature(secret, now, body));
    }
    request.send().await.map(|r| r.status()).map_err(|e| Refused::Send(e.to_string()))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// RFC 4231 test cases 1 and 6 (a key longer than the block).
    #[test]
    fn hmac_sha256_matches_rfc_4231() {
        assert_eq!(
            hex(&hmac_sha256(&[0x0b; 20], b"Hi There")),
            "b0344c61d8db38535ca8afceaf0bf12b881dc200c9833da726e9376c2e32cff7"
        );
        assert_eq!(
            hex(&hmac_sha256(&[0xaa; 131], b"Test Using Larger Than Block-Size Key - Hash Key First")),
            "60e431591ee0b67f0d8a26aacbf5b77f8e0bc6213728c5140546040f0ee37f54"
        );
    }
}
