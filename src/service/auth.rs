//! API tokens and tenants. A token is `am_` + 32 random hex digits, shown once and stored as its
//! SHA-256. Every volume, atlas and job belongs to the tenant of the token that made it; a tenant
//! never sees another's (404). On a loopback address without `require_auth`, requests without a
//! token act as the tenant `local`. A token may carry an expiry (`token create --expires-in`) and
//! can be revoked (`token revoke`); either way it gets 401 from then on (each request reads the
//! token's row, so a revocation holds at once in every process).

use axum::extract::FromRequestParts;
use axum::http::request::Parts;
use sha2::{Digest, Sha256};

use super::error::ApiError;
use super::store::{now_ms, rfc3339, TokenRecord};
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
    let record = state.repo.token(&token_hash(token.trim())).await?;
    live_tenant(record, now_ms())
}

/// The tenant of a stored token that is neither revoked nor expired at `now`.
fn live_tenant(record: Option<TokenRecord>, now: i64) -> Result<Tenant, ApiError> {
    let Some(t) = record else {
        return Err(ApiError::Unauthorized("unknown API token".into()));
    };
    if t.revoked_ms.is_some() {
        return Err(ApiError::Unauthorized("this API token was revoked; ask for a new one".into()));
    }
    match t.expires_ms {
        Some(end) if end <= now => Err(ApiError::Unauthorized(format!(
            "this API token expired at {}; ask for a new one",
            rfc3339(end)
        ))),
        _ => Ok(Tenant(t.tenant)),
    }
}

/// How long a new token lives (`atlasmorph token create --expires-in`): a whole number and a unit,
/// `s`, `m`, `h` or `d` (`90d`, `12h`), from 1 s to [`TokenLifetime::MAX_DAYS`] days.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TokenLifetime(std::time::Duration);

impl TokenLifetime {
    /// The longest lifetime (ten years).
    pub const MAX_DAYS: u64 = 3650;

    /// The lifetime.
    pub fn duration(self) -> std::time::Duration {
        self.0
    }
}

impl std::str::FromStr for TokenLifetime {
    type Err = String;

    fn from_str(text: &str) -> Result<Self, Self::Err> {
        let bad = || format!("'{text}' is not a lifetime such as 90d, 12h, 30m or 3600s");
        let t = text.trim();
        let unit = t.chars().last().ok_or_else(bad)?;
        let seconds_per = match unit {
            's' => 1,
            'm' => 60,
            'h' => 3600,
            'd' => 86_400,
            _ => return Err(bad()),
        };
        let n: u64 = t[..t.len() - 1].parse().map_err(|_| bad())?;
        let secs = n.checked_mul(seconds_per).ok_or_else(bad)?;
        if secs == 0 {
            return Err(format!("'{text}': a token must live at least 1 s"));
        }
        if secs > Self::MAX_DAYS * 86_400 {
            return Err(format!("'{text}': a token may live at most {} days", Self::MAX_DAYS));
        }
        Ok(Self(std::time::Duration::from_secs(secs)))
    }
}

/// A token as the command line takes it: `am_` and 32 lower-case hex digits.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TokenText(String);

impl TokenText {
    /// Its hash as stored.
    pub fn hash(&self) -> String {
        token_hash(&self.0)
    }
}

impl std::str::FromStr for TokenText {
    type Err = String;

    fn from_str(text: &str) -> Result<Self, Self::Err> {
        let t = text.trim();
        match t.strip_prefix("am_") {
            Some(hex)
                if hex.len() == 32 && hex.chars().all(|c| c.is_ascii_digit() || ('a'..='f').contains(&c)) =>
            {
                Ok(Self(t.to_string()))
            }
            _ => Err("a token is 'am_' and 32 hex digits, as 'atlasmorph token create' printed it".into()),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn record(expires_ms: Option<i64>, revoked_ms: Option<i64>) -> Option<TokenRecord> {
        Some(TokenRecord { tenant: "t".into(), name: String::new(), expires_ms, revoked_ms })
    }

    #[test]
    fn revoked_and_expired_tokens_are_refused_saying_why() {
        assert_eq!(live_tenant(record(None, None), 5).unwrap(), Tenant("t".into()));
        assert_eq!(live_tenant(record(Some(6), None), 5).unwrap(), Tenant("t".into()));
        let why = |r, now| live_tenant(r, now).unwrap_err().to_string();
        assert!(why(record(Some(5), None), 5).contains("expired at 1970-01-01T00:00:00.005Z"));
        assert!(why(record(None, Some(1)), 5).contains("revoked"));
        assert!(why(record(Some(9), Some(1)), 5).contains("revoked"));
        assert_eq!(why(None, 5), "unknown API token");
    }

    #[test]
    fn lifetimes_and_token_texts_parse_or_say_what_is_wrong() {
        let secs = |t: &str| t.parse::<TokenLifetime>().map(|l| l.duration().as_secs());
        assert_eq!(secs("90d"), Ok(90 * 86_400));
        assert_eq!(secs("12h"), Ok(43_200));
        assert_eq!(secs("30m"), Ok(1800));
        assert_eq!(secs("2s"), Ok(2));
        for bad in ["", "d", "0s", "5", "5w", "-1d", "1.5h", "3651d", "99999999999999999999d"] {
            assert!(secs(bad).is_err(), "{bad}");
        }
        assert!("am_0123456789abcdef0123456789abcdef".parse::<TokenText>().is_ok());
        for bad in ["am_0123", "0123456789abcdef0123456789abcdef", "am_0123456789ABCDEF0123456789abcdef"] {
            assert!(bad.parse::<TokenText>().is_err(), "{bad}");
        }
    }
}
