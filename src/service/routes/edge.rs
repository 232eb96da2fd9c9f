//! Checks at the edge, before any route: on a loopback listen the `Host` header must name this
//! machine (`localhost`, `127.0.0.1`, `[::1]`) or one of `allowed_hosts`, so a page on a rebound DNS
//! name cannot talk to the API; and a request that changes something (not GET/HEAD/OPTIONS)
//! carrying a browser's `Origin` must come from the same origin (`Origin` host = `Host`), so a
//! foreign page cannot post forms or uploads to it. Clients that are not browsers send no `Origin`.

use axum::extract::{Request, State};
use axum::http::{header, Method};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};

use crate::service::error::ApiError;
use crate::service::AppState;

/// The middleware.
pub async fn guard(State(state): State<AppState>, req: Request, next: Next) -> Response {
    match check(&state, &req) {
        Ok(()) => next.run(req).await,
        Err(e) => e.into_response(),
    }
}

/// The middleware of the separate `metrics_listen` address: on loopback, the `Host` rule.
pub async fn metrics_guard(State(state): State<AppState>, req: Request, next: Next) -> Response {
    let host = host_of(&req);
    let loopback = state.config.metrics_addr().is_some_and(|a| a.ip().is_loopback());
    if loopback && !loopback_host_allowed(&host, &state.config.allowed_hosts) {
        return ApiError::UnknownHost(host.chars().take(100).collect()).into_response();
    }
    next.run(req).await
}

/// The request's `Host` (or its URI's authority), lower case.
fn host_of(req: &Request) -> String {
    req.headers()
        .get(header::HOST)
        .and_then(|v| v.to_str().ok())
        .map(str::to_string)
        .or_else(|| req.uri().authority().map(|a| a.to_string()))
        .unwrap_or_default()
        .to_ascii_lowercase()
}

fn check(state: &AppState, req: &Request) -> Result<(), ApiError> {
    let host = host_of(req);
    if state.config.is_loopback() && !loopback_host_allowed(&host, &state.config.allowed_hosts) {
        return Err(ApiError::UnknownHost(host.chars().take(100).collect()));
    }
    let changes = !matches!(*req.method(), Method::GET | Method::HEAD | Method::OPTIONS);
    if let (true, Some(origin)) = (changes, req.headers().get(header::ORIGIN)) {
        let origin = origin.to_str().unwrap_or("").to_ascii_lowercase();
        let authority = origin.strip_prefix("http://").or_else(|| origin.strip_prefix("https://"));
        if authority != Some(host.as_str()) {
            return Err(ApiError::CrossOrigin(origin.chars().take(100).collect()));
        }
    }
    Ok(())
}

/// The host name of a `Host` value (`name:port`, `[v6]:port`), lower case.
fn host_name(host: &str) -> &str {
    if let Some(rest) = host.strip_prefix('[') {
        return rest.split(']').next().unwrap_or("");
    }
    host.rsplit_once(':')
        .map_or(host, |(h, port)| if port.chars().all(|c| c.is_ascii_digit()) { h } else { host })
}

fn loopback_host_allowed(host: &str, extra: &[String]) -> bool {
    let name = host_name(host);
    matches!(name, "localhost" | "127.0.0.1" | "::1")
        || name.ends_with(".localhost")
        || extra.iter().any(|h| h.eq_ignore_ascii_case(name))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn host_names_and_the_loopback_rule() {
        assert_eq!(host_name("127.0.0.1:8080"), "127.0.0.1");
        assert_eq!(host_name("[::1]:8080"), "::1");
        assert_eq!(host_name("localhost"), "localhost");
        for ok in ["127.0.0.1:8080", "localhost:1", "[::1]:80", "app.localhost:3", "atlas.lan:8080"] {
            assert!(loopback_host_allowed(ok, &["atlas.lan".into()]), "{ok}");
        }
        for bad in ["evil.example:8080", "127.0.0.1.evil.example", "", "localhost.evil.example:80"] {
            assert!(!loopback_host_allowed(bad, &[]), "{bad}");
        }
    }
}
