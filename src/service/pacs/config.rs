//! The `[dicom]` section of the configuration: the DIMSE listener, the series quiet period, the
//! peers results go to and the routing rules (see `docs/dicom-conformance.md`).

use regex::Regex;
use serde::{Deserialize, Serialize};

use crate::registration::params::Preset;
use crate::service::store::{Priority, SeriesArrival};

/// Default association idle timeout (seconds without a PDU from the peer).
pub const DEFAULT_ASSOCIATION_IDLE_SECONDS: u64 = 60;
/// Default most associations served at once.
pub const DEFAULT_MAX_ASSOCIATIONS: u64 = 16;
/// Default largest P-DATA PDU we receive (bytes).
pub const DEFAULT_MAX_PDU_BYTES: u32 = 16_384;
/// Smallest and largest `max_pdu_bytes` accepted.
pub const PDU_BYTES_RANGE: std::ops::RangeInclusive<u32> = 4096..=(1 << 24);
/// Most characters of an AE title (PS3.5: AE, 16 characters).
pub const MAX_AE_TITLE_CHARS: usize = 16;

/// `[dicom]`.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct DicomConfig {
    /// DIMSE listen address (`host:port`); empty: no listener.
    pub listen: String,
    /// Our AE title: the called AE title an association must name.
    pub ae_title: String,
    /// Calling AE titles accepted; empty: any.
    pub allowed_calling_aes: Vec<String>,
    /// Seconds without a new instance after which a series is closed and made a volume.
    pub series_quiet_seconds: u64,
    /// Hours a series (its spooled instances, and its volume when no rule matched) is kept after
    /// its last revision closed.
    pub series_retention_hours: u64,
    /// Owner of what arrives by DIMSE (STOW-RS: the request's tenant).
    pub tenant: String,
    /// Largest P-DATA PDU we receive (bytes).
    pub max_pdu_bytes: u32,
    /// Seconds an association may stay without a PDU before it is aborted.
    pub association_idle_seconds: u64,
    /// Most associations served at once; more are rejected (transient, local limit exceeded).
    pub max_associations: u64,
    /// Where results can be sent.
    pub peers: Vec<Peer>,
    /// Rules that turn a received series into a job; the first that matches is taken.
    pub routes: Vec<Route>,
}

impl Default for DicomConfig {
    fn default() -> Self {
        Self {
            listen: String::new(),
            ae_title: "ATLASMORPH".into(),
            allowed_calling_aes: Vec::new(),
            series_quiet_seconds: 10,
            series_retention_hours: 72,
            tenant: "pacs".into(),
            max_pdu_bytes: DEFAULT_MAX_PDU_BYTES,
            association_idle_seconds: DEFAULT_ASSOCIATION_IDLE_SECONDS,
            max_associations: DEFAULT_MAX_ASSOCIATIONS,
            peers: Vec::new(),
            routes: Vec::new(),
        }
    }
}

/// `[[dicom.peers]]`: a PACS (or any DICOM node) we send to or fetch from.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq, Default)]
#[serde(default, deny_unknown_fields)]
pub struct Peer {
    /// The name jobs and requests use.
    pub name: String,
    /// Its AE title (DIMSE side).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub ae_title: Option<String>,
    /// Its host (DIMSE side).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub host: Option<String>,
    /// Its port (DIMSE side).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub port: Option<u16>,
    /// Its DICOMweb base URL, e.g. `http://pacs:8042/dicom-web/`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub dicomweb_url: Option<String>,
}

/// `[[dicom.routes]]`: what a series must be to become a job, and the job it becomes.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq, Default)]
#[serde(default, deny_unknown_fields)]
pub struct Route {
    /// Shown on the job's `source`.
    pub name: String,
    /// Calling AE title, exactly (DIMSE arrivals only).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub calling_ae: Option<String>,
    /// Modality, exactly (case-insensitive).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub modality: Option<String>,
    /// BodyPartExamined, exactly (case-insensitive).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub body_part: Option<String>,
    /// A regular expression SeriesDescription must match (anywhere; anchor it with `^…$`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub series_description: Option<String>,
    /// A regular expression ProtocolName must match (anywhere).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub protocol_name: Option<String>,
    /// The atlas the job registers (the tenant's, or a built-in one).
    pub atlas_id: String,
    /// The preset (default: the atlas's).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub preset: Option<Preset>,
    /// The job's priority (default `batch`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub priority: Option<Priority>,
    /// Peers the results are sent to.
    pub send_results_to: Vec<String>,
}

/// A route with its expressions compiled.
#[derive(Debug, Clone)]
pub struct CompiledRoute {
    /// The rule as configured.
    pub rule: Route,
    series_description: Option<Regex>,
    protocol_name: Option<Regex>,
}

impl CompiledRoute {
    /// Whether a series that arrived so matches.
    pub fn matches(&self, arrival: &SeriesArrival) -> bool {
        let a = &arrival.attributes;
        let same = |want: &Option<String>, got: &str| {
            want.as_ref().is_none_or(|w| w.eq_ignore_ascii_case(got.trim()))
        };
        let calling =
            self.rule.calling_ae.as_ref().is_none_or(|w| arrival.calling_ae.as_deref() == Some(w.as_str()));
        let re = |r: &Option<Regex>, got: &str| r.as_ref().is_none_or(|r| r.is_match(got));
        calling
            && same(&self.rule.modality, &a.modality)
            && same(&self.rule.body_part, &a.body_part)
            && re(&self.series_description, &a.series_description)
            && re(&self.protocol_name, &a.protocol_name)
    }
}

/// Why `[dicom]` is unusable.
#[derive(Debug, thiserror::Error, PartialEq)]
#[error("[dicom] {0}")]
pub struct DicomConfigError(pub String);

/// Whether `ae` is a usable AE title: 1–16 characters of printable ASCII without a backslash,
/// not only spaces.
pub fn is_valid_ae_title(ae: &str) -> bool {
    let n = ae.chars().count();
    (1..=MAX_AE_TITLE_CHARS).contains(&n)
        && ae.bytes().all(|b| (0x20..0x7f).contains(&b) && b != b'\\')
        && !ae.trim().is_empty()
}

impl DicomConfig {
    /// Check every rule and compile the routes.
    pub fn compile(&self) -> Result<Vec<CompiledRoute>, DicomConfigError> {
        let bad = |m: String| Err(DicomConfigError(m));
        if !self.listen.is_empty() && self.listen.parse::<std::net::SocketAddr>().is_err() {
            return bad(format!("listen '{}' is not host:port (an IP address and a port)", self.listen));
        }
        if !is_valid_ae_title(&self.ae_title) {
            return bad(format!(
                "ae_title '{}' is not an AE title of 1–{MAX_AE_TITLE_CHARS} characters",
                self.ae_title
            ));
        }
        if let Some(ae) = self.allowed_calling_aes.iter().find(|a| !is_valid_ae_title(a)) {
            return bad(format!("allowed_calling_aes: '{ae}' is not an AE title"));
        }
        if self.series_quiet_seconds == 0 || self.series_quiet_seconds > 86_400 {
            return bad("series_quiet_seconds must be 1 to 86400".into());
        }
        if self.series_retention_hours == 0 {
            return bad("series_retention_hours must be at least 1".into());
        }
        if self.tenant.is_empty() {
            return bad("tenant must not be empty".into());
        }
        if !PDU_BYTES_RANGE.contains(&self.max_pdu_bytes) {
            return bad(format!(
                "max_pdu_bytes must be {} to {}",
                PDU_BYTES_RANGE.start(),
                PDU_BYTES_RANGE.end()
            ));
        }
        if self.association_idle_seconds == 0 || self.max_associations == 0 {
            return bad("association_idle_seconds and max_associations must be at least 1".into());
        }
        let mut names = std::collections::HashSet::new();
        for p in &self.peers {
            if p.name.is_empty() || !names.insert(p.name.as_str()) {
                return bad(format!("peers: name '{}' is empty or used twice", p.name));
            }
            let dimse = [p.ae_title.is_some(), p.host.is_some(), p.port.is_some()];
            if dimse.iter().any(|x| *x) && !dimse.iter().all(|x| *x) {
                return bad(format!("peers.{}: ae_title, host and port go together", p.name));
            }
            if p.ae_title.as_deref().is_some_and(|a| !is_valid_ae_title(a)) {
                return bad(format!("peers.{}: ae_title is not an AE title", p.name));
            }
            if let Some(url) = &p.dicomweb_url {
                if !(url.starts_with("http://") || url.starts_with("https://")) {
                    return bad(format!("peers.{}: dicomweb_url must be an http(s) URL", p.name));
                }
            }
            if p.host.is_none() && p.dicomweb_url.is_none() {
                return bad(format!("peers.{}: give ae_title/host/port, dicomweb_url, or both", p.name));
            }
        }
        let mut routes = Vec::with_capacity(self.routes.len());
        for r in &self.routes {
            if r.name.is_empty() || r.atlas_id.is_empty() {
                return bad("routes: every route needs a name and an atlas_id".into());
            }
            if let Some(p) = r.send_results_to.iter().find(|p| !names.contains(p.as_str())) {
                return bad(format!("routes.{}: send_results_to names no peer '{p}'", r.name));
            }
            let compile = |what: &str, re: &Option<String>| -> Result<Option<Regex>, DicomConfigError> {
                re.as_deref()
                    .map(|text| {
                        regex::RegexBuilder::new(text)
                            .size_limit(1 << 20)
                            .build()
                            .map_err(|e| DicomConfigError(format!("routes.{}.{what}: {e}", r.name)))
                    })
                    .transpose()
            };
            routes.push(CompiledRoute {
                series_description: compile("series_description", &r.series_description)?,
                protocol_name: compile("protocol_name", &r.protocol_name)?,
                rule: r.clone(),
            });
        }
        Ok(routes)
    }

    /// The named peer.
    pub fn peer(&self, name: &str) -> Option<&Peer> {
        self.peers.iter().find(|p| p.name == name)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::io::dicom::identity::SeriesAttributes;
    use crate::service::store::Via;

    fn arrival(calling: Option<&str>, modality: &str, description: &str) -> SeriesArrival {
        SeriesArrival {
            via: if calling.is_some() { Via::Dimse } else { Via::Stow },
            calling_ae: calling.map(Into::into),
            study_instance_uid: "1.2.3".into(),
            attributes: SeriesAttributes {
                modality: modality.into(),
                series_description: description.into(),
                body_part: "HEAD".into(),
                ..Default::default()
            },
            patient_study: Default::default(),
        }
    }

    #[test]
    fn routes_match_on_every_attribute_given() {
        let config = DicomConfig {
            routes: vec![Route {
                name: "t".into(),
                calling_ae: Some("ORTHANC".into()),
                modality: Some("mr".into()),
                series_description: Some("(?i)tongue|t2".into()),
                atlas_id: "demo-tongue".into(),
                ..Default::default()
            }],
            ..Default::default()
        };
        let route = &config.compile().unwrap()[0];
        assert!(route.matches(&arrival(Some("ORTHANC"), "MR", "sag T2 tongue")));
        assert!(!route.matches(&arrival(Some("OTHER"), "MR", "sag T2 tongue")), "calling AE");
        assert!(!route.matches(&arrival(None, "MR", "sag T2 tongue")), "STOW has no calling AE");
        assert!(!route.matches(&arrival(Some("ORTHANC"), "CT", "sag T2 tongue")), "modality");
        assert!(!route.matches(&arrival(Some("ORTHANC"), "MR", "localizer")), "description");
    }

    #[test]
    fn bad_sections_name_what_is_wrong() {
        let with = |f: &dyn Fn(&mut DicomConfig)| {
            let mut c = DicomConfig::default();
            f(&mut c);
            c.compile().map(|_| ()).unwrap_err().0
        };
        assert!(with(&|c| c.ae_title = "A".repeat(17)).contains("ae_title"));
        assert!(with(&|c| c.listen = "nowhere".into()).contains("listen"));
        assert!(with(&|c| c.max_pdu_bytes = 100).contains("max_pdu_bytes"));
        assert!(with(&|c| c.series_quiet_seconds = 0).contains("series_quiet_seconds"));
        assert!(with(
            &|c| c.peers = vec![Peer { name: "p".into(), host: Some("h".into()), ..Default::default() }]
        )
        .contains("go together"));
        assert!(with(&|c| c.routes = vec![Route {
            name: "r".into(),
            atlas_id: "a".into(),
            series_description: Some("(".into()),
            ..Default::default()
        }])
        .contains("routes.r.series_description"));
        assert!(with(&|c| c.routes = vec![Route {
            name: "r".into(),
            atlas_id: "a".into(),
            send_results_to: vec!["nobody".into()],
            ..Default::default()
        }])
        .contains("no peer 'nobody'"));
        assert!(DicomConfig::default().compile().unwrap().is_empty());
    }
}
