//! Service configuration: defaults ← `--config FILE` (TOML) ← environment (`ATLASMORPH_<KEY>`) ←
//! command-line flags. Every key is one flat field below; `atlasmorph serve --print-config` prints
//! the resolved values.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use super::batch_window::BatchWindow;
use super::pacs::config::DicomConfig;

/// Least `worker_poll_ms` (a busier poll is a load on the store, not a faster pick-up: queued jobs
/// wake workers at once).
pub const MIN_WORKER_POLL_MS: u64 = 100;
/// Most `worker_poll_ms` (one hour).
pub const MAX_WORKER_POLL_MS: u64 = 3_600_000;

/// The resolved configuration of `serve` / `worker`.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(default, deny_unknown_fields)]
pub struct Config {
    /// Address to listen on. A non-loopback address requires API tokens on every request.
    pub listen: String,
    /// A separate address for `/metrics` alone (no token asked there: bind it where only the
    /// scraper reaches, e.g. a pod-internal port). Set, `/metrics` is not served on `listen`.
    /// Empty: `/metrics` is served on `listen` and takes the token like the API.
    pub metrics_listen: String,
    /// Folder of the embedded store: `atlasmorph.db` (SQLite) and `blobs/`; with `blob_url`, the
    /// scratch space and the download cache only.
    pub data_dir: PathBuf,
    /// Where blobs live: empty for `DATA_DIR/blobs`, or `s3://bucket/prefix` (endpoint, region and
    /// credentials from the `AWS_*` variables: [`crate::service::store::s3`]).
    pub blob_url: String,
    /// Bytes the S3 download cache (`DATA_DIR/blob-cache`) may hold; the least recently used
    /// downloads are removed beyond it.
    pub blob_cache_bytes: u64,
    /// Job store URL: `sqlite://…` or `postgres://…`. Empty: `sqlite://DATA_DIR/atlasmorph.db`.
    pub database_url: String,
    /// Jobs run at the same time by this process (each uses every rayon thread); 0 for an API-only
    /// `serve` beside separate `worker` processes.
    pub workers: usize,
    /// Rayon threads for the numerical work (0: one per core).
    pub threads: usize,
    /// Scheduling priority (`nice`, 0–19) of the compute threads, below the HTTP threads.
    pub compute_nice: i32,
    /// Milliseconds a job's JSON may be served from memory (local changes invalidate it at once;
    /// changes by other processes show within this time). 0 disables the cache.
    pub job_cache_ms: u64,
    /// Largest request body (bytes).
    pub max_body_bytes: u64,
    /// Largest decompressed size of one upload (gzip NIfTI, zip of DICOM) (bytes).
    pub max_decompressed_bytes: u64,
    /// Most voxels of one image.
    pub max_voxels: u64,
    /// Memory (bytes) that decoding uploads may hold at once, across all requests: each upload
    /// reserves its estimate before decoding and waits (up to 60 s, then 503) while others hold it;
    /// one that needs more than all of it is refused (413 `too_large_to_decode`).
    pub max_ingest_memory_bytes: u64,
    /// Most elements of an atlas mesh.
    pub max_mesh_elements: u64,
    /// Most nodes of an atlas mesh.
    pub max_mesh_nodes: u64,
    /// Most entries of one zip upload.
    pub max_zip_entries: u64,
    /// Most control points of any level's B-spline grid of a job (checked at `POST /v1/jobs`).
    pub max_control_points: u64,
    /// Most estimated peak memory of one job (bytes); beyond it `POST /v1/jobs` answers 422
    /// `job_too_large` with the estimate.
    pub max_job_memory_bytes: u64,
    /// Seconds a job attempt may run before the worker stops it (`timed_out`, not retried); a job
    /// whose estimated run time is longer is refused at `POST /v1/jobs` (422 `job_too_large`).
    pub job_timeout_seconds: u64,
    /// Memory (bytes) the running jobs of one process may reserve together: a worker reserves a
    /// job's estimated peak memory before it computes and claims only jobs that fit what is free
    /// (others wait in the queue). 0: the machine's memory (or the cgroup's limit, when lower)
    /// minus 1 GiB, and in `serve` minus `max_ingest_memory_bytes` as well.
    pub job_memory_budget_bytes: u64,
    /// Most jobs waiting (queued) before `POST /v1/jobs` answers 429 `queue_full`.
    pub max_queued_jobs: u64,
    /// Most jobs one tenant may have waiting (queued) before `POST /v1/jobs` answers 429
    /// `tenant_quota`, so that one tenant cannot fill the whole queue.
    pub max_queued_jobs_per_tenant: u64,
    /// Seconds a worker's lease on a job lasts without a heartbeat.
    pub lease_seconds: u64,
    /// Milliseconds an idle worker waits at most before looking for a job again. A fallback: a
    /// queued job wakes workers at once (in-process, and across processes on PostgreSQL through
    /// LISTEN/NOTIFY), retries and expired leases when they are due. Separate processes on one
    /// SQLite file see each other's jobs within this time.
    pub worker_poll_ms: u64,
    /// Most times a job is started (crashes and transient failures count).
    pub max_attempts: u64,
    /// Require an API token even on a loopback address (then `/metrics` needs one too).
    pub require_auth: bool,
    /// Host names a loopback listen answers for besides `localhost`, `127.0.0.1` and `[::1]`
    /// (others get 421: a page on a rebound DNS name cannot reach the API).
    pub allowed_hosts: Vec<String>,
    /// Attempts to deliver a job's callback.
    pub callback_attempts: u64,
    /// Seconds before the first callback retry (doubles each time).
    pub callback_backoff_seconds: f64,
    /// Hosts a job's `callback_url` may name: names, `*.suffix` patterns or IP literals (in the
    /// environment: comma-separated). Empty: jobs with a `callback_url` are refused (422).
    pub callback_allowed_hosts: Vec<String>,
    /// Let callbacks reach loopback, link-local, private and shared addresses (a receiver on this
    /// machine or network); otherwise every resolved address is checked before each delivery.
    pub callback_allow_private_addresses: bool,
    /// Key of the `X-Atlasmorph-Signature` HMAC-SHA256 header on callbacks (empty: unsigned).
    pub callback_secret: String,
    /// PEM file of CA certificates that `https://` callback receivers may be signed by, besides
    /// the system's roots (an internal CA); empty: the system's roots only. Read at start-up.
    pub callback_ca_file: PathBuf,
    /// Connections served at once; further clients wait in the listen backlog until one closes.
    pub max_connections: u64,
    /// Seconds from the first byte of a request to the end of its head before the connection is
    /// closed (slow-header clients).
    pub header_read_timeout_seconds: u64,
    /// Seconds a connection with no request in progress stays open (from accept, or from the end
    /// of the previous response).
    pub idle_timeout_seconds: u64,
    /// Seconds a request body may take in all, from its head (408 `body_timeout` after it).
    pub body_deadline_seconds: u64,
    /// Longest gap (seconds) between two chunks of a request body (408 `body_timeout` after it).
    pub body_stall_timeout_seconds: u64,
    /// Job event streams (`GET /v1/jobs/{id}/events`) one tenant may hold open at once (beyond:
    /// 429 `too_many_streams`).
    pub max_sse_streams_per_tenant: u64,
    /// Seconds an event stream lives at most; it then ends with an `end` event (reconnect to
    /// continue).
    pub sse_max_seconds: u64,
    /// Seconds an event stream stays open while its job is waiting (queued); it then ends with an
    /// `end` event.
    pub sse_not_running_seconds: u64,
    /// Milliseconds between an event stream's store reads when nothing was announced in this
    /// process (changes made by separate `worker` processes show within this time).
    pub sse_poll_ms: u64,
    /// Bytes one tenant's volumes and atlases may hold in the blob store; an upload that would pass
    /// it gets 413 `storage_quota` (delete volumes to make room).
    pub max_stored_bytes_per_tenant: u64,
    /// Requests per second one tenant may make, sustained (a token bucket per tenant and API
    /// process); beyond it 429 `rate_limited` with `Retry-After`. 0 turns the limit off.
    pub tenant_requests_per_second: f64,
    /// Requests one tenant may make at once after being idle (the bucket's size).
    pub tenant_request_burst: u64,
    /// At start-up, remove scratch entries and blobs no row points at (crash leftovers).
    pub startup_sweep: bool,
    /// The start-up sweep removes only what was last changed this many seconds before the process
    /// started, so work of other processes sharing the folders is left alone.
    pub sweep_min_age_seconds: u64,
    /// Log as JSON lines instead of text.
    pub log_json: bool,
    /// Hours in which `batch` jobs may start, `HH:MM-HH:MM` in the server's local time or with a
    /// zone (`20:00-06:00`, `20:00-06:00 UTC`, `20:00-06:00 +01:00`); empty: any time.
    /// `interactive` jobs always start ([`crate::service::batch_window`]).
    pub batch_window: BatchWindow,
    /// Most items of one `POST /v1/batches`.
    pub max_batch_items: u64,
    /// Seconds a worker process given SIGTERM (or SIGINT) lets its running jobs go on; it claims
    /// nothing new, and jobs still running at the end are put back in the queue (their attempt not
    /// counted) for another worker. Then it exits 0.
    pub drain_seconds: u64,
    /// DICOM intake and export: the DIMSE listener, series completion, peers and routing rules
    /// (`[dicom]`; its scalar keys are also read from `ATLASMORPH_DICOM_<KEY>`).
    pub dicom: DicomConfig,
}

impl Default for Config {
    fn default() -> Self {
        Self {
            listen: "127.0.0.1:8080".into(),
            metrics_listen: String::new(),
            data_dir: PathBuf::from("atlasmorph-data"),
            blob_url: String::new(),
            blob_cache_bytes: 20 << 30,
            database_url: String::new(),
            workers: 1,
            threads: 0,
            compute_nice: 10,
            job_cache_ms: 250,
            max_body_bytes: 4 << 30,
            max_decompressed_bytes: 8 << 30,
            max_voxels: 1 << 28,
            max_ingest_memory_bytes: 4 << 30,
            max_mesh_elements: 5_000_000,
            max_mesh_nodes: 10_000_000,
            max_zip_entries: 100_000,
            max_control_points: 1_000_000,
            max_job_memory_bytes: 8 << 30,
            job_timeout_seconds: 3600,
            job_memory_budget_bytes: 0,
            max_queued_jobs: 10_000,
            max_queued_jobs_per_tenant: 2000,
            lease_seconds: 30,
            worker_poll_ms: 2000,
            max_attempts: 3,
            require_auth: false,
            allowed_hosts: Vec::new(),
            callback_attempts: 5,
            callback_backoff_seconds: 1.0,
            callback_allowed_hosts: Vec::new(),
            callback_allow_private_addresses: false,
            callback_secret: String::new(),
            callback_ca_file: PathBuf::new(),
            max_connections: 1024,
            header_read_timeout_seconds: 10,
            idle_timeout_seconds: 60,
            body_deadline_seconds: 3600,
            body_stall_timeout_seconds: 60,
            max_sse_streams_per_tenant: 8,
            sse_max_seconds: 3600,
            sse_not_running_seconds: 300,
            sse_poll_ms: 2000,
            max_stored_bytes_per_tenant: 100 << 30,
            tenant_requests_per_second: 50.0,
            tenant_request_burst: 500,
            startup_sweep: true,
            sweep_min_age_seconds: 600,
            log_json: false,
            batch_window: BatchWindow::ALWAYS,
            max_batch_items: 1000,
            drain_seconds: 60,
            dicom: DicomConfig::default(),
        }
    }
}

/// Why a configuration could not be built.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// The file could not be read.
    #[error("{path}: {source}")]
    Read { path: String, source: std::io::Error },
    /// The file, an environment variable or a flag holds a bad value.
    #[error("{0}")]
    Invalid(String),
}

impl Config {
    /// Defaults, then the TOML file (if any), then `ATLASMORPH_*` variables, then `overrides`
    /// (flag name → TOML value text).
    pub fn load(file: Option<&Path>, overrides: &[(&str, String)]) -> Result<Self, ConfigError> {
        let mut table = match toml::Value::try_from(Config::default()) {
            Ok(toml::Value::Table(t)) => t,
            _ => return Err(ConfigError::Invalid("default configuration does not serialise".into())),
        };
        if let Some(path) = file {
            let text = std::fs::read_to_string(path)
                .map_err(|source| ConfigError::Read { path: path.display().to_string(), source })?;
            let file_table: toml::Table =
                text.parse().map_err(|e| ConfigError::Invalid(format!("{}: {e}", path.display())))?;
            for (k, v) in file_table {
                if !table.contains_key(&k) {
                    return Err(ConfigError::Invalid(format!("{}: unknown key '{k}'", path.display())));
                }
                table.insert(k, v);
            }
        }
        let keys: Vec<String> = table.keys().cloned().collect();
        for k in keys {
            let var = format!("ATLASMORPH_{}", k.to_ascii_uppercase());
            if let Some(toml::Value::Table(section)) = table.get_mut(&k) {
                env_into_section(section, &var)?;
                continue;
            }
            if let Ok(text) = std::env::var(&var) {
                let v = parse_value(&table[&k], &text)
                    .map_err(|e| ConfigError::Invalid(format!("{var}: {e}")))?;
                table.insert(k, v);
            }
        }
        for (k, text) in overrides {
            let Some(old) = table.get(*k) else {
                return Err(ConfigError::Invalid(format!("unknown configuration key '{k}'")));
            };
            let v = parse_value(old, text).map_err(|e| ConfigError::Invalid(format!("--{k}: {e}")))?;
            table.insert(k.to_string(), v);
        }
        let config: Config = toml::Value::Table(table)
            .try_into()
            .map_err(|e: toml::de::Error| ConfigError::Invalid(e.to_string()))?;
        config.validate()?;
        Ok(config)
    }

    fn validate(&self) -> Result<(), ConfigError> {
        let bad = |m: &str| Err(ConfigError::Invalid(m.to_string()));
        if self.workers > 64 {
            return bad("workers must be at most 64 (each job already uses every core)");
        }
        if !(0..=19).contains(&self.compute_nice) {
            return bad("compute_nice must be 0 to 19");
        }
        if self.lease_seconds < 2 {
            return bad("lease_seconds must be at least 2");
        }
        if self.max_ingest_memory_bytes < 256 << 20 {
            return bad("max_ingest_memory_bytes must be at least 256 MiB (268435456)");
        }
        if self.job_timeout_seconds == 0 {
            return bad("job_timeout_seconds must be at least 1");
        }
        if self.max_attempts == 0 {
            return bad("max_attempts must be at least 1");
        }
        self.dicom.compile().map_err(|e| ConfigError::Invalid(e.to_string()))?;
        for (key, value) in [
            ("max_connections", self.max_connections),
            ("max_batch_items", self.max_batch_items),
            ("max_queued_jobs_per_tenant", self.max_queued_jobs_per_tenant),
            ("max_stored_bytes_per_tenant", self.max_stored_bytes_per_tenant),
            ("header_read_timeout_seconds", self.header_read_timeout_seconds),
            ("idle_timeout_seconds", self.idle_timeout_seconds),
            ("body_deadline_seconds", self.body_deadline_seconds),
            ("body_stall_timeout_seconds", self.body_stall_timeout_seconds),
            ("max_sse_streams_per_tenant", self.max_sse_streams_per_tenant),
            ("sse_max_seconds", self.sse_max_seconds),
            ("sse_not_running_seconds", self.sse_not_running_seconds),
        ] {
            if value == 0 {
                return Err(ConfigError::Invalid(format!("{key} must be at least 1")));
            }
        }
        if !(self.tenant_requests_per_second >= 0.0 && self.tenant_requests_per_second.is_finite()) {
            return bad("tenant_requests_per_second must be 0 (off) or a positive number");
        }
        if self.tenant_requests_per_second > 0.0 && self.tenant_request_burst == 0 {
            return bad("tenant_request_burst must be at least 1 while tenant_requests_per_second is set");
        }
        if self.sse_poll_ms < 50 {
            return bad("sse_poll_ms must be at least 50");
        }
        if !(MIN_WORKER_POLL_MS..=MAX_WORKER_POLL_MS).contains(&self.worker_poll_ms) {
            return Err(ConfigError::Invalid(format!(
                "worker_poll_ms must be {MIN_WORKER_POLL_MS} to {MAX_WORKER_POLL_MS}"
            )));
        }
        if !self.blob_url.is_empty() {
            crate::service::store::s3::S3Location::parse(&self.blob_url)
                .map_err(|e| ConfigError::Invalid(e.to_string()))?;
        }
        let Ok(listen) = self.listen.parse::<std::net::SocketAddr>() else {
            return bad("listen must be an address and port such as 127.0.0.1:8080");
        };
        if !self.metrics_listen.is_empty() {
            let Ok(metrics) = self.metrics_listen.parse::<std::net::SocketAddr>() else {
                return bad("metrics_listen must be empty or an address and port such as 127.0.0.1:9090");
            };
            if metrics.port() != 0 && metrics == listen {
                return bad(
                    "metrics_listen must differ from listen (leave it empty to serve /metrics there)",
                );
            }
        }
        Ok(())
    }

    /// The separate `/metrics` address, if one is set (checked by [`Config::load`]).
    pub fn metrics_addr(&self) -> Option<std::net::SocketAddr> {
        self.metrics_listen.parse().ok()
    }

    /// The job store URL.
    pub fn database_url(&self) -> String {
        if self.database_url.is_empty() {
            format!("sqlite://{}?mode=rwc", self.data_dir.join("atlasmorph.db").display())
        } else {
            self.database_url.clone()
        }
    }

    /// Whether the listen address is a loopback address.
    pub fn is_loopback(&self) -> bool {
        self.listen.parse::<std::net::SocketAddr>().map(|a| a.ip().is_loopback()).unwrap_or(false)
    }
}

/// Parse `text` as a value of the same type as `like` (strings are taken as they are).
/// `PREFIX_<KEY>` variables into a section's scalar and list keys (its arrays of tables, such as
/// `[[dicom.routes]]`, come from the file only).
fn env_into_section(section: &mut toml::Table, prefix: &str) -> Result<(), ConfigError> {
    let keys: Vec<String> = section.keys().cloned().collect();
    for k in keys {
        let var = format!("{prefix}_{}", k.to_ascii_uppercase());
        let Ok(text) = std::env::var(&var) else { continue };
        let old = &section[&k];
        let tables = matches!(old, toml::Value::Array(a) if a.iter().any(toml::Value::is_table))
            || matches!(old, toml::Value::Table(_));
        let v = if tables {
            Err("set in the configuration file only".to_string())
        } else {
            parse_value(old, &text)
        }
        .map_err(|e| ConfigError::Invalid(format!("{var}: {e}")))?;
        section.insert(k, v);
    }
    Ok(())
}

fn parse_value(like: &toml::Value, text: &str) -> Result<toml::Value, String> {
    use toml::Value;
    Ok(match like {
        Value::String(_) => Value::String(text.to_string()),
        Value::Integer(_) => {
            Value::Integer(text.trim().parse().map_err(|_| format!("'{text}' is not an integer"))?)
        }
        Value::Float(_) => {
            Value::Float(text.trim().parse().map_err(|_| format!("'{text}' is not a number"))?)
        }
        // A list: comma-separated strings.
        Value::Array(_) => Value::Array(
            text.split(',')
                .map(str::trim)
                .filter(|s| !s.is_empty())
                .map(|s| Value::String(s.into()))
                .collect(),
        ),
        Value::Boolean(_) => Value::Boolean(match text.trim() {
            "1" | "true" | "yes" => true,
            "0" | "false" | "no" => false,
            _ => return Err(format!("'{text}' is not true or false")),
        }),
        _ => return Err("unsupported type".into()),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn file_env_and_flags_layer_in_order() {
        let dir = std::env::temp_dir().join(format!("atlasmorph-config-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let f = dir.join("c.toml");
        std::fs::write(&f, "workers = 3\nmax_voxels = 1000\njob_cache_ms = 100\n").unwrap();
        // This is the only test of the crate that reads these variables (Config::load).
        let vars = [
            ("ATLASMORPH_MAX_VOXELS", "1500"),
            ("ATLASMORPH_JOB_CACHE_MS", "300"),
            ("ATLASMORPH_LEASE_SECONDS", "7"),
            ("ATLASMORPH_CALLBACK_ALLOWED_HOSTS", "a.example, *.b.example"),
        ];
        for (k, v) in vars {
            std::env::set_var(k, v);
        }
        let c = Config::load(Some(&f), &[("max_voxels", "2000".into())]);
        std::env::set_var("ATLASMORPH_REQUIRE_AUTH", "maybe");
        let bad = Config::load(Some(&f), &[]);
        for (k, _) in vars {
            std::env::remove_var(k);
        }
        std::env::remove_var("ATLASMORPH_REQUIRE_AUTH");
        let c = c.unwrap();
        // default ← file ← environment ← flag.
        assert_eq!(c.workers, 3, "file over default");
        assert_eq!(c.job_cache_ms, 300, "environment over file");
        assert_eq!(c.lease_seconds, 7, "environment over default");
        assert_eq!(c.max_voxels, 2000, "flag over environment and file");
        assert_eq!(c.callback_allowed_hosts, ["a.example", "*.b.example"]);
        let e = bad.unwrap_err().to_string();
        assert!(e.contains("ATLASMORPH_REQUIRE_AUTH") && e.contains("not true or false"), "{e}");
        // Cleared: the file and defaults again.
        let c = Config::load(Some(&f), &[]).unwrap();
        assert_eq!((c.job_cache_ms, c.lease_seconds, c.max_voxels), (100, 30, 1000));
        assert!(c.callback_allowed_hosts.is_empty());
        std::fs::write(&f, "wrkers = 3\n").unwrap();
        let e = Config::load(Some(&f), &[]).unwrap_err().to_string();
        assert!(e.contains("unknown key 'wrkers'"), "{e}");
        let e = Config::load(None, &[("workers", "many".into())]).unwrap_err().to_string();
        assert!(e.contains("not an integer"), "{e}");
        let e = Config::load(None, &[("lease_seconds", "1".into())]).unwrap_err().to_string();
        assert!(e.contains("at least 2"), "{e}");
        let e = Config::load(None, &[("metrics_listen", "9090".into())]).unwrap_err().to_string();
        assert!(e.contains("metrics_listen must be empty or an address"), "{e}");
        let same = [("listen", "127.0.0.1:8080".into()), ("metrics_listen", "127.0.0.1:8080".into())];
        let e = Config::load(None, &same).unwrap_err().to_string();
        assert!(e.contains("metrics_listen must differ from listen"), "{e}");
        let c = Config::load(None, &[("metrics_listen", "127.0.0.1:9090".into())]).unwrap();
        assert_eq!(c.metrics_addr(), Some("127.0.0.1:9090".parse().unwrap()));
        assert_eq!(Config::default().metrics_addr(), None);
    }
}
