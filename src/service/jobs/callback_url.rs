//! Where a job's callback may go: [`CallbackUrl`] is an `http://` or `https://` URL whose host is in
//! `callback_allowed_hosts`, parsed once at `POST /v1/jobs`. Before each delivery its host is
//! resolved and every address is checked against the loopback, link-local, private, shared
//! (CGNAT), unspecified, multicast and broadcast ranges, unless `callback_allow_private_addresses`.
//! The request then goes to the address that was checked, so a DNS answer cannot change between
//! check and use. Redirects are never followed.

use std::net::{IpAddr, SocketAddr};

/// The configured rules.
#[derive(Debug, Clone, Default)]
pub struct CallbackPolicy {
    /// Hosts callbacks may go to, lower case: a name (`hooks.example.org`), a `*.` suffix pattern
    /// (`*.example.org`), or an IP literal. Empty: callbacks are refused.
    pub allowed_hosts: Vec<String>,
    /// Allow addresses in internal ranges (a receiver on this machine or network).
    pub allow_private_addresses: bool,
}

/// A callback URL that passed [`CallbackPolicy`] at parse time.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct CallbackUrl {
    url: reqwest::Url,
    host: String,
    port: u16,
}

/// Why a callback URL is refused.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum CallbackError {
    /// The server takes no callbacks.
    #[error(
        "callbacks are disabled on this server (its callback_allowed_hosts is empty); omit callback_url"
    )]
    Disabled,
    /// Not a URL this server sends to.
    #[error(
        "callback_url must be an http:// or https:// URL of at most 2000 characters without user or \
         password"
    )]
    Malformed,
    /// The host is not allowed.
    #[error("callback_url host '{0}' is not in this server's callback_allowed_hosts")]
    HostNotAllowed(String),
    /// The host is, or resolves to, an internal address.
    #[error("callback_url host '{host}' is an internal address ({addr}); callbacks to loopback, link-local and private ranges are refused")]
    InternalAddress { host: String, addr: IpAddr },
    /// The host does not resolve.
    #[error("callback_url host '{0}' does not resolve")]
    Unresolved(String),
}

impl CallbackPolicy {
    fn allows_host(&self, host: &str) -> bool {
        self.allowed_hosts.iter().any(|pattern| match pattern.strip_prefix("*.") {
            Some(suffix) => host.len() > suffix.len() + 1 && host.ends_with(&format!(".{suffix}")),
            None => pattern == host,
        })
    }
}

impl CallbackUrl {
    /// Parse and check a URL against `policy` (an IP literal host is checked against the internal
    /// ranges here; a name is checked when it is resolved, before each delivery).
    pub fn parse(text: &str, policy: &CallbackPolicy) -> Result<Self, CallbackError> {
        if policy.allowed_hosts.is_empty() {
            return Err(CallbackError::Disabled);
        }
        if text.len() > 2000 {
            return Err(CallbackError::Malformed);
        }
        let url = reqwest::Url::parse(text).map_err(|_| CallbackError::Malformed)?;
        if !matches!(url.scheme(), "http" | "https") || !url.username().is_empty() || url.password().is_some()
        {
            return Err(CallbackError::Malformed);
        }
        let raw = url.host_str().ok_or(CallbackError::Malformed)?;
        let raw = raw.strip_prefix('[').and_then(|h| h.strip_suffix(']')).unwrap_or(raw);
        let host = match raw.parse::<IpAddr>() {
            Ok(addr) => addr.to_string(),
            Err(_) => raw.to_ascii_lowercase(),
        };
        if !policy.allows_host(&host) {
            return Err(CallbackError::HostNotAllowed(host.chars().take(200).collect()));
        }
        if let Ok(addr) = host.parse::<IpAddr>() {
            check_address(&host, addr, policy)?;
        }
        let port = url.port_or_known_default().unwrap_or(80);
        Ok(Self { url, host, port })
    }

    /// The URL as text.
    pub fn as_str(&self) -> &str {
        self.url.as_str()
    }

    /// The host (lower case; IP literals without brackets).
    pub fn host(&self) -> &str {
        &self.host
    }

    /// Resolve the host and check every address it has; the first one to send to.
    pub async fn resolve(&self, policy: &CallbackPolicy) -> Result<SocketAddr, CallbackError> {
        let addrs: Vec<SocketAddr> = tokio::net::lookup_host((self.host.as_str(), self.port))
            .await
            .map_err(|_| CallbackError::Unresolved(self.host.clone()))?
            .collect();
        for a in &addrs {
            check_address(&self.host, a.ip(), policy)?;
        }
        addrs.first().copied().ok_or_else(|| CallbackError::Unresolved(self.host.clone()))
    }
}

fn check_address(host: &str, addr: IpAddr, policy: &CallbackPolicy) -> Result<(), CallbackError> {
    if is_internal(addr) && !policy.allow_private_addresses {
        return Err(CallbackError::InternalAddress { host: host.to_string(), addr });
    }
    Ok(())
}

/// Whether an address is in a range a callback must not reach from outside: loopback, link-local
/// (cloud metadata at 169.254.169.254), private (RFC 1918, IPv6 ULA), shared (100.64/10),
/// unspecified, multicast, broadcast, documentation-free "this network" (0/8); IPv4-mapped IPv6
/// addresses are judged by their IPv4 address.
pub fn is_internal(addr: IpAddr) -> bool {
    match addr {
        IpAddr::V4(a) => {
            let o = a.octets();
            a.is_loopback()
                || a.is_private()
                || a.is_link_local()
                || a.is_unspecified()
                || a.is_multicast()
                || a.is_broadcast()
                || o[0] == 0
                || (o[0] == 100 && (o[1] & 0xC0) == 64)
        }
        IpAddr::V6(a) => {
            if let Some(v4) = a.to_ipv4_mapped() {
                return is_internal(IpAddr::V4(v4));
            }
            let s = a.segments();
            a.is_loopback()
                || a.is_unspecified()
                || a.is_multicast()
                || (s[0] & 0xFE00) == 0xFC00
                || (s[0] & 0xFFC0) == 0xFE80
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn policy(hosts: &[&str]) -> CallbackPolicy {
        CallbackPolicy {
            allowed_hosts: hosts.iter().map(|h| h.to_string()).collect(),
            allow_private_addresses: false,
        }
    }

    #[test]
    fn urls_are_checked_against_the_allow_list_and_internal_ranges() {
        let p = policy(&["hooks.example.org", "*.corp.example", "169.254.169.254", "93.184.216.34"]);
        assert_eq!(
            CallbackUrl::parse("http://x.org/", &CallbackPolicy::default()),
            Err(CallbackError::Disabled)
        );
        assert!(CallbackUrl::parse("http://HOOKS.example.org:8080/a?b", &p).is_ok());
        assert!(CallbackUrl::parse("http://a.corp.example/", &p).is_ok());
        assert_eq!(
            CallbackUrl::parse("http://corp.example/", &p),
            Err(CallbackError::HostNotAllowed("corp.example".into()))
        );
        let https = CallbackUrl::parse("https://hooks.example.org/", &p).unwrap();
        assert_eq!((https.host(), https.port), ("hooks.example.org", 443));
        assert!(matches!(
            CallbackUrl::parse("https://169.254.169.254/", &p),
            Err(CallbackError::InternalAddress { .. })
        ));
        assert_eq!(CallbackUrl::parse("http://u:pw@hooks.example.org/", &p), Err(CallbackError::Malformed));
        assert_eq!(CallbackUrl::parse("ftp://hooks.example.org/", &p), Err(CallbackError::Malformed));
        assert!(matches!(
            CallbackUrl::parse("http://169.254.169.254/latest/meta-data", &p),
            Err(CallbackError::InternalAddress { .. })
        ));
        assert!(CallbackUrl::parse("http://93.184.216.34/", &p).is_ok());
        let open = CallbackPolicy { allow_private_addresses: true, ..p };
        assert!(CallbackUrl::parse("http://169.254.169.254/", &open).is_ok());
    }

    #[test]
    fn internal_ranges() {
        for a in [
            "127.0.0.1",
            "10.1.2.3",
            "172.16.0.1",
            "172.31.255.255",
            "192.168.1.1",
            "169.254.169.254",
            "100.64.0.1",
            "0.0.0.0",
            "0.1.2.3",
            "224.0.0.1",
            "255.255.255.255",
            "::1",
            "::",
            "fc00::1",
            "fd12::1",
            "fe80::1",
            "::ffff:127.0.0.1",
            "::ffff:10.0.0.1",
        ] {
            assert!(is_internal(a.parse().unwrap()), "{a}");
        }
        for a in
            ["93.184.216.34", "172.32.0.1", "100.128.0.1", "8.8.8.8", "2606:4700::1111", "::ffff:8.8.8.8"]
        {
            assert!(!is_internal(a.parse().unwrap()), "{a}");
        }
    }
}
