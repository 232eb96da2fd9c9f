//! API tokens and tenants. A token is `am_` + 32 random hex digits, shown once and stored as its
//! SHA-256. Every volume, atlas and job belongs to the tenant of the token that made it; a tenant
//! never sees another's (404). On a loopback address without `require_auth`, requests without a
//! token act as the tenant `local`.

use axum::extract::FromRequestParts;
use axum::http::request::Parts;
use sha2::{Digest, Sha256};

use super::error::ApiError;
use super::AppState;

/// The tenant a request acts for.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Tenant(pub String);

/// The tenant of requests without a token on a loopback address.
pub const LOCAL_TENANT: &str = "local";

/// Hex SHA-256 of a token.
pub fn token_hash(token: &str) -> String {
    hex(&Sha256::digest(token.as_bytes()))
}

/// Lower-case hex of bytes.
pub fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

/// A new random token.
pub fn new_token() -> String {
    format!("am_{}", uuid::Uuid::new_v4().simple())
}

impl FromRequestParts<AppState> for Tenant {
    type Rejection = ApiError;

    /// The tenant of the request's token, after its request is counted against the tenant's rate
    /// limit (429 `rate_limited` when over it).
    async fn from_request_parts(parts: &mut Parts, state: &AppState) -> Result<Self, Self::Rejection> {
        let tenant = authenticate(parts, state).await?;
        if let Err(l) = state.rate_limiter.check(&tenant.0) {
            let limit = state.rate_limiter.limit();
            metrics::counter!("atlasmorph_rate_limited_total").increment(1);
            return Err(ApiError::RateLimited {
                per_second: limit.per_second,
                burst: limit.burst,
                retry_after_s: l.retry_after_s,
            });
        }
        Ok(tenant)
    }
}

/// The tenant of the request's token (or `local`), without the rate limit.
async fn authenticate(parts: &Parts, state: &AppState) -> Result<Tenant, ApiError> {
    let Some(v) = parts.headers.get(axum::http::header::AUTHORIZATION) else {
        if state.require_auth {
            return Err(ApiError::Unauthorized(
                "this server requires an API token: send 'Authorization: Bearer <token>' (create one with \
                 'atlasmorph token create')"
                    .into(),
            ));
        }
        return Ok(Tenant(LOCAL_TENANT.into()));
    };
    let text = v.to_str().unwrap_or("").trim();
    // The scheme is case-insensitive (RFC 9110 §11.1).
    let token = match text.split_once(' ') {
        Some((scheme, token)) if scheme.eq_ignore_ascii_case("bearer") => token,
        _ => return Err(ApiError::Unauthorized("the Authorization header must be 'Bearer <token>'".into())),
    };
    match state.repo.tenant_for_token(&token_hash(token.trim())).await? {
        Some(t) => Ok(Tenant(t)),
        None => Err(ApiError::Unauthorized("unknown API token".into())),
    }
}
