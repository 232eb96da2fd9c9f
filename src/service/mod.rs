//! The service (DESIGN §7): an axum HTTP API and in-process job workers sharing a job store
//! ([`store::Repo`]) and a blob store ([`store::BlobStore`]). Embedded default: SQLite +
//! a local folder, nothing to install; PostgreSQL through `--database-url`, with any number of
//! `atlasmorph worker` processes beside the API.
//!
//! The numerical core never sees any of this: workers call [`crate::workflow::run_job`] on the
//! rayon pool through `spawn_blocking`, so HTTP stays responsive while every core computes.

pub mod auth;
pub mod batch_window;
pub mod budget;
pub mod builtin;
pub mod cache;
pub mod config;
pub mod error;
pub mod events;
pub mod failpoint;
pub mod http;
pub mod ingest;
pub mod job_limits;
pub mod jobs;
pub mod openapi;
pub mod pacs;
pub mod priority;
pub mod process_memory;
pub mod rate_limit;
pub mod routes;
pub mod store;
pub mod sweep;
pub mod upload;
pub mod wakeup;

use std::collections::HashMap;
use std::net::SocketAddr;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, OnceLock};

use metrics_exporter_prometheus::{PrometheusBuilder, PrometheusHandle};
use tokio::net::TcpListener;
use tokio::sync::{watch, Notify};

pub use config::Config;
use store::{blob::LocalBlobs, s3::S3Blobs, sql::SqlRepo, BlobStore, Repo};

/// What every handler and worker shares.
#[derive(Clone)]
pub struct AppState {
    /// The configuration.
    pub config: Arc<Config>,
    /// Metadata store.
    pub repo: Arc<dyn Repo>,
    /// Byte store.
    pub blobs: Arc<dyn BlobStore>,
    /// Cancel flags of the jobs running in this process.
    pub cancels: Arc<Mutex<HashMap<String, Arc<AtomicBool>>>>,
    /// Wakes a waiting worker when a job is queued (in this process, or on PostgreSQL in any:
    /// [`wakeup::listen`]).
    pub job_notify: Arc<Notify>,
    /// Metrics renderer.
    pub metrics: PrometheusHandle,
    /// The built-in atlas is ready.
    pub ready: Arc<AtomicBool>,
    /// Requests need a token.
    pub require_auth: bool,
    /// Recent job JSON for polling clients.
    pub job_cache: Arc<cache::JobCache>,
    /// Memory that decoding uploads may hold at once (`max_ingest_memory_bytes`).
    pub ingest_budget: budget::MemoryBudget,
    /// Memory that this process's running jobs may reserve together (`job_memory_budget_bytes`).
    pub job_budget: budget::MemoryBudget,
    /// Taken by a worker from reading the free job budget to reserving its claimed job's share,
    /// so that two workers of this process cannot both claim against the same free bytes.
    pub claim_lock: Arc<tokio::sync::Mutex<()>>,
    /// Open job event streams per tenant (`max_sse_streams_per_tenant`).
    pub sse_slots: Arc<events::StreamSlots>,
    /// Requests per tenant (`tenant_requests_per_second`, `tenant_request_burst`).
    pub rate_limiter: Arc<rate_limit::TenantRateLimiter>,
    /// CA certificates https callbacks trust besides the system's (`callback_ca_file`).
    pub callback_roots: jobs::callback_tls::CallbackRoots,
    /// Set when a drain's `drain_seconds` are over: running jobs stop and go back to the queue.
    pub releasing: Arc<AtomicBool>,
    /// DICOM intake: this node's spool and the routing rules (`[dicom]`).
    pub intake: Arc<pacs::Intake>,
}

impl AppState {
    /// Where callbacks may go, from the configuration.
    pub fn callback_policy(&self) -> jobs::callback_url::CallbackPolicy {
        jobs::callback_url::CallbackPolicy {
            allowed_hosts: self
                .config
                .callback_allowed_hosts
                .iter()
                .map(|h| h.trim().to_ascii_lowercase())
                .collect(),
            allow_private_addresses: self.config.callback_allow_private_addresses,
        }
    }

    /// Per-job limits from the configuration.
    pub fn job_limits(&self) -> job_limits::JobLimits {
        job_limits::JobLimits {
            max_control_points: self.config.max_control_points,
            max_job_memory_bytes: self.config.max_job_memory_bytes,
            max_job_seconds: self.config.job_timeout_seconds,
        }
    }

    /// Upload limits from the configuration.
    pub fn limits(&self) -> ingest::Limits {
        ingest::Limits {
            max_decompressed_bytes: self.config.max_decompressed_bytes,
            max_voxels: self.config.max_voxels,
            max_zip_entries: self.config.max_zip_entries,
        }
    }
}

/// Why the service could not start.
#[derive(Debug, thiserror::Error)]
pub enum ServiceError {
    /// A store could not be opened.
    #[error(transparent)]
    Store(#[from] store::StoreError),
    /// The address could not be bound.
    #[error("cannot listen on {addr}: {source}")]
    Bind { addr: String, source: std::io::Error },
    /// Serving failed.
    #[error("server: {0}")]
    Serve(std::io::Error),
    /// A non-loopback address without tokens.
    #[error("{0}")]
    Insecure(String),
    /// `callback_ca_file` is unusable.
    #[error(transparent)]
    CallbackTls(#[from] jobs::callback_tls::CallbackTlsError),
    /// The DICOM intake could not be set up.
    #[error(transparent)]
    Intake(#[from] pacs::IntakeError),
}

fn prometheus() -> PrometheusHandle {
    static HANDLE: OnceLock<PrometheusHandle> = OnceLock::new();
    HANDLE
        .get_or_init(|| {
            let builder = PrometheusBuilder::new()
                .set_buckets(&[
                    0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0, 60.0,
                    300.0,
                ])
                .unwrap_or_else(|_| PrometheusBuilder::new());
            match builder.install_recorder() {
                Ok(h) => h,
                // A recorder is already installed (another server in this process): render our own.
                Err(_) => PrometheusBuilder::new().build_recorder().handle(),
            }
        })
        .clone()
}

/// Open the stores of a configuration (creating the data folder).
pub async fn open_state(config: Config) -> Result<AppState, ServiceError> {
    std::fs::create_dir_all(&config.data_dir)
        .map_err(|e| store::StoreError::Blob { key: config.data_dir.display().to_string(), source: e })?;
    let callback_roots = jobs::callback_tls::CallbackRoots::load(&config.callback_ca_file)?;
    let intake = Arc::new(pacs::Intake::open(&config.data_dir, &config.dicom)?);
    let repo = SqlRepo::connect(&config.database_url()).await?;
    let blobs: Arc<dyn BlobStore> = if config.blob_url.is_empty() {
        Arc::new(LocalBlobs::open(&config.data_dir)?)
    } else {
        Arc::new(S3Blobs::open(&config.blob_url, &config.data_dir, config.blob_cache_bytes)?)
    };
    let require_auth = config.require_auth || !config.is_loopback();
    let config_cache_ms = config.job_cache_ms;
    let ingest_budget = budget::MemoryBudget::new(config.max_ingest_memory_bytes);
    // Uploads may decode in this process too (`serve`); `run_workers` gives its jobs that share.
    let job_budget = budget::MemoryBudget::new(budget::job_budget_bytes(
        config.job_memory_budget_bytes,
        config.max_ingest_memory_bytes,
    ));
    let sse_slots = Arc::new(events::StreamSlots::new(config.max_sse_streams_per_tenant));
    let rate_limiter = Arc::new(rate_limit::TenantRateLimiter::new(rate_limit::RateLimit {
        per_second: config.tenant_requests_per_second,
        burst: config.tenant_request_burst,
    }));
    Ok(AppState {
        config: Arc::new(config),
        repo: Arc::new(repo),
        blobs,
        cancels: Arc::default(),
        job_notify: Arc::new(Notify::new()),
        metrics: prometheus(),
        ready: Arc::new(AtomicBool::new(false)),
        require_auth,
        job_cache: Arc::new(cache::JobCache::new(config_cache_ms)),
        ingest_budget,
        job_budget,
        claim_lock: Arc::default(),
        releasing: Arc::default(),
        sse_slots,
        rate_limiter,
        callback_roots,
        intake,
    })
}

/// The API server with its workers, bound but not yet serving (tests read the port first).
pub struct Application {
    listener: TcpListener,
    /// The separate `/metrics` listener (`metrics_listen`).
    metrics_listener: Option<TcpListener>,
    /// The DIMSE listener (`[dicom] listen`).
    dicom_listener: Option<TcpListener>,
    state: AppState,
    workers: usize,
}

impl Application {
    /// Open the stores, bind the address (port 0 picks one) and check the security rule.
    pub async fn build(config: Config) -> Result<Self, ServiceError> {
        let started = std::time::SystemTime::now();
        let workers = config.workers;
        let state = open_state(config).await?;
        sweep_at_start(&state, started).await;
        if !state.config.is_loopback() && !state.repo.has_tokens(store::now_ms()).await? {
            return Err(ServiceError::Insecure(format!(
                "listening on {} (not loopback) requires API tokens; create one with \
                 'atlasmorph token create --tenant NAME' first",
                state.config.listen
            )));
        }
        let addr = state.config.listen.clone();
        let listener = TcpListener::bind(&addr)
            .await
            .map_err(|source| ServiceError::Bind { addr: addr.clone(), source })?;
        let metrics_listener = match state.config.metrics_addr() {
            Some(m) => Some(
                TcpListener::bind(m)
                    .await
                    .map_err(|source| ServiceError::Bind { addr: m.to_string(), source })?,
            ),
            None => None,
        };
        let dicom_listener = pacs::dimse::bind(&state)
            .await
            .map_err(|source| ServiceError::Bind { addr: state.config.dicom.listen.clone(), source })?;
        Ok(Self { listener, metrics_listener, dicom_listener, state, workers })
    }

    /// The bound address of the DIMSE listener, if `[dicom] listen` is set.
    pub fn dicom_addr(&self) -> Option<std::io::Result<SocketAddr>> {
        self.dicom_listener.as_ref().map(TcpListener::local_addr)
    }

    /// The bound address.
    pub fn local_addr(&self) -> std::io::Result<SocketAddr> {
        self.listener.local_addr()
    }

    /// The bound address of the separate `/metrics` listener, if `metrics_listen` is set.
    pub fn metrics_addr(&self) -> Option<std::io::Result<SocketAddr>> {
        self.metrics_listener.as_ref().map(TcpListener::local_addr)
    }

    /// Serve until SIGINT / SIGTERM, then drain the workers ([`jobs::drain`]).
    pub async fn run(self) -> Result<(), ServiceError> {
        let (tx, rx) = watch::channel(false);
        let state = self.state.clone();
        tokio::spawn(async move {
            if let Err(e) = builtin::ensure_demo_atlas(&state).await {
                tracing::error!(error = %e, "the built-in atlas could not be prepared");
            }
        });
        let limits = http::ConnLimits::of(&self.state.config);
        let metrics_server = self.metrics_listener.map(|l| {
            let app = routes::metrics_router(self.state.clone());
            let mut stop = rx.clone();
            tokio::spawn(http::serve(l, app, limits, async move {
                let _ = stop.wait_for(|stopping| *stopping).await;
            }))
        });
        let listener = wakeup::listen(
            &self.state.config.database_url(),
            self.state.job_notify.clone(),
            self.state.job_cache.clone(),
        )
        .await?;
        let completion = pacs::completion::spawn(self.state.clone(), rx.clone());
        let exporter = pacs::export::spawn(self.state.clone(), rx.clone());
        let dimse = self.dicom_listener.map(|l| {
            tracing::info!(addr = ?l.local_addr().ok(), ae_title = %self.state.config.dicom.ae_title, "DICOM listening");
            pacs::dimse::spawn(self.state.clone(), l, rx.clone())
        });
        let workers = jobs::spawn_workers(&self.state, self.workers, rx);
        let app = routes::router(self.state.clone());
        http::serve(self.listener, app, limits, async move {
            shutdown_signal().await;
            let _ = tx.send(true);
        })
        .await
        .map_err(ServiceError::Serve)?;
        jobs::drain(&self.state, workers).await;
        let _ = completion.await;
        let _ = exporter.await;
        if let Some(d) = dimse {
            let _ = d.await;
        }
        if let Some(w) = listener {
            w.abort();
        }
        if let Some(m) = metrics_server {
            let _ = m.await;
        }
        Ok(())
    }
}

/// Run workers only (no HTTP), e.g. one `atlasmorph worker` per Kubernetes pod beside the API.
pub async fn run_workers(config: Config) -> Result<(), ServiceError> {
    let started = std::time::SystemTime::now();
    let n = config.workers.max(1);
    let mut state = open_state(config).await?;
    // No uploads decode in a worker process: its jobs may have the ingest budget's share too.
    state.job_budget =
        budget::MemoryBudget::new(budget::job_budget_bytes(state.config.job_memory_budget_bytes, 0));
    sweep_at_start(&state, started).await;
    state.ready.store(true, Ordering::Relaxed);
    let (tx, rx) = watch::channel(false);
    // A worker's own metrics (jobs, stage times) are only visible through a `metrics_listen`.
    let metrics_server = match state.config.metrics_addr() {
        Some(m) => {
            let l = TcpListener::bind(m)
                .await
                .map_err(|source| ServiceError::Bind { addr: m.to_string(), source })?;
            tracing::info!(addr = %l.local_addr().map_err(ServiceError::Serve)?, "metrics listening");
            let (app, limits, mut stop) =
                (routes::metrics_router(state.clone()), http::ConnLimits::of(&state.config), rx.clone());
            Some(tokio::spawn(http::serve(l, app, limits, async move {
                let _ = stop.wait_for(|stopping| *stopping).await;
            })))
        }
        None => None,
    };
    let listener =
        wakeup::listen(&state.config.database_url(), state.job_notify.clone(), state.job_cache.clone())
            .await?;
    let handles = jobs::spawn_workers(&state, n, rx);
    shutdown_signal().await;
    tracing::info!(drain_seconds = state.config.drain_seconds, "stopping: no new jobs, draining");
    let _ = tx.send(true);
    jobs::drain(&state, handles).await;
    if let Some(l) = listener {
        l.abort();
    }
    if let Some(m) = metrics_server {
        let _ = m.await;
    }
    Ok(())
}

/// The start-up sweep ([`sweep::startup_sweep`]), unless `startup_sweep` is off; a failure is
/// logged, not fatal (what it would remove is harmless, only unreachable).
async fn sweep_at_start(state: &AppState, started: std::time::SystemTime) {
    if state.config.startup_sweep {
        if let Err(e) = sweep::startup_sweep(state, started).await {
            tracing::warn!(error = %e, "start-up sweep failed");
        }
    }
}

async fn shutdown_signal() {
    let ctrl_c = async {
        let _ = tokio::signal::ctrl_c().await;
    };
    #[cfg(unix)]
    let term = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(_) => std::future::pending::<()>().await,
        }
    };
    #[cfg(not(unix))]
    let term = std::future::pending::<()>();
    tokio::select! { _ = ctrl_c => {}, _ = term => {} }
}
