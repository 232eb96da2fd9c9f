//! TLS for https callbacks: rustls with the *ring* provider (installed once as the process
//! default), verifying the receiver's certificate against the system's roots plus the CA
//! certificates of `callback_ca_file` ([`CallbackRoots`]), e.g. a hospital's internal CA.

use std::path::Path;
use std::sync::Arc;

use rustls::pki_types::pem::PemObject;
use rustls::pki_types::CertificateDer;

/// Why `callback_ca_file` cannot be used (the service does not start).
#[derive(Debug, thiserror::Error)]
pub enum CallbackTlsError {
    /// The file cannot be read.
    #[error("callback_ca_file {path}: {source}")]
    Read { path: String, source: std::io::Error },
    /// A PEM block does not decode.
    #[error("callback_ca_file {path}: not PEM certificates ({reason})")]
    Pem { path: String, reason: String },
    /// A certificate cannot serve as a trust anchor.
    #[error("callback_ca_file {path}: certificate {index} is not usable as a CA ({reason})")]
    BadCertificate { path: String, index: usize, reason: String },
    /// No `CERTIFICATE` block in the file.
    #[error("callback_ca_file {path}: no PEM certificate in it")]
    Empty { path: String },
}

/// The CA certificates https callbacks trust besides the system's roots.
#[derive(Debug, Clone, Default)]
pub struct CallbackRoots(Arc<Vec<reqwest::Certificate>>);

impl CallbackRoots {
    /// The certificates of a PEM file (an empty path: none). Each is checked as a trust anchor
    /// here, so a bad file stops the start instead of every delivery.
    pub fn load(path: &Path) -> Result<Self, CallbackTlsError> {
        if path.as_os_str().is_empty() {
            return Ok(Self::default());
        }
        let shown = path.display().to_string();
        let pem =
            std::fs::read(path).map_err(|source| CallbackTlsError::Read { path: shown.clone(), source })?;
        let mut anchors = rustls::RootCertStore::empty();
        let mut certs = Vec::new();
        for (index, der) in CertificateDer::pem_slice_iter(&pem).enumerate() {
            let der: CertificateDer<'static> =
                der.map_err(|e| CallbackTlsError::Pem { path: shown.clone(), reason: e.to_string() })?;
            let bad =
                |reason: String| CallbackTlsError::BadCertificate { path: shown.clone(), index, reason };
            anchors.add(der.clone()).map_err(|e| bad(e.to_string()))?;
            certs.push(reqwest::Certificate::from_der(&der).map_err(|e| bad(e.to_string()))?);
        }
        if certs.is_empty() {
            return Err(CallbackTlsError::Empty { path: shown });
        }
        Ok(Self(Arc::new(certs)))
    }

    /// How many certificates.
    pub fn len(&self) -> usize {
        self.0.len()
    }

    /// Whether there are none (the system's roots only).
    pub fn is_empty(&self) -> bool {
        self.0.is_empty()
    }

    /// A client builder trusting these roots besides the system's.
    pub fn apply(&self, builder: reqwest::ClientBuilder) -> reqwest::ClientBuilder {
        install_crypto_provider();
        if self.0.is_empty() {
            builder
        } else {
            builder.tls_certs_merge(self.0.iter().cloned())
        }
    }
}

/// Make *ring* the process's rustls provider (reqwest is built without one); later calls and a
/// provider installed by someone else are left as they are.
pub fn install_crypto_provider() {
    if rustls::crypto::CryptoProvider::get_default().is_none() {
        let _ = ring_provider().install_default();
    }
}

/// rustls's *ring* provider. rustls 0.23.48 deprecated it because *ring* has no post-quantum key
/// exchange (X25519MLKEM768); its classical X25519 / ECDHE suites are what a callback receiver
/// negotiates today, and the post-quantum provider (aws-lc-rs) needs cmake to build.
#[allow(deprecated)]
pub fn ring_provider() -> rustls::crypto::CryptoProvider {
    rustls::crypto::ring::default_provider()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bad_ca_files_are_refused_with_the_reason() {
        let dir = std::env::temp_dir().join(format!("atlasmorph-ca-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        assert!(CallbackRoots::load(Path::new("")).unwrap().is_empty());
        let missing = CallbackRoots::load(&dir.join("missing.pem")).unwrap_err();
        assert!(matches!(missing, CallbackTlsError::Read { .. }), "{missing}");
        let empty = dir.join("empty.pem");
        std::fs::write(&empty, "no certificates here\n").unwrap();
        let e = CallbackRoots::load(&empty).unwrap_err();
        assert!(matches!(e, CallbackTlsError::Empty { .. }), "{e}");
        let junk = dir.join("junk.pem");
        std::fs::write(&junk, "-----BEGIN CERTIFICATE-----\nAAAA\n-----END CERTIFICATE-----\n").unwrap();
        let e = CallbackRoots::load(&junk).unwrap_err();
        assert!(matches!(e, CallbackTlsError::BadCertificate { index: 0, .. }), "{e}");
    }
}
