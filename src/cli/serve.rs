//! `atlasmorph serve`, `atlasmorph worker`, `atlasmorph token create|list|revoke`, `atlasmorph openapi`.

use std::io::Write;
use std::path::PathBuf;

use clap::{Args, Subcommand};

use super::CliError;
use crate::service::auth::{TokenLifetime, TokenText};
use crate::service::config::Config;
use crate::service::store::{now_ms, rfc3339, TokenSelector};

/// Hex digits of a token's SHA-256 that `token list` shows as its id.
const TOKEN_ID_HEX: usize = 12;

/// Flags shared by `serve` and `worker` (each overrides the key of the same name).
#[derive(Debug, Args)]
pub struct ServiceArgs {
    /// Address to listen on (key `listen`; default 127.0.0.1:8080).
    #[arg(long)]
    pub listen: Option<String>,
    /// Data folder: SQLite file and blobs (key `data_dir`).
    #[arg(long)]
    pub data_dir: Option<PathBuf>,
    /// Job store URL, `sqlite://…` or `postgres://…` (key `database_url`).
    #[arg(long)]
    pub database_url: Option<String>,
    /// Blob store: `s3://bucket/prefix` (credentials and endpoint from `AWS_*`; key `blob_url`);
    /// default the data folder's `blobs/`.
    #[arg(long)]
    pub blob_url: Option<String>,
    /// Jobs run at once in this process (key `workers`; default 1).
    #[arg(long, visible_alias = "concurrency")]
    pub workers: Option<usize>,
    /// Seconds a stopping process lets its running jobs go on before it queues them again (key
    /// `drain_seconds`; default 60).
    #[arg(long)]
    pub drain_seconds: Option<u64>,
    /// Rayon threads (key `threads`; default all cores).
    #[arg(long)]
    pub threads: Option<usize>,
    /// TOML configuration file (every key is documented in the README).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Print the resolved configuration as TOML and exit.
    #[arg(long)]
    pub print_config: bool,
}

impl ServiceArgs {
    fn resolve(&self) -> Result<Config, CliError> {
        let mut o: Vec<(&str, String)> = Vec::new();
        if let Some(v) = &self.listen {
            o.push(("listen", v.clone()));
        }
        if let Some(v) = &self.data_dir {
            o.push(("data_dir", v.display().to_string()));
        }
        if let Some(v) = &self.database_url {
            o.push(("database_url", v.clone()));
        }
        if let Some(v) = &self.blob_url {
            o.push(("blob_url", v.clone()));
        }
        if let Some(v) = self.workers {
            o.push(("workers", v.to_string()));
        }
        if let Some(v) = self.threads {
            o.push(("threads", v.to_string()));
        }
        if let Some(v) = self.drain_seconds {
            o.push(("drain_seconds", v.to_string()));
        }
        Config::load(self.config.as_deref(), &o).map_err(CliError::input)
    }
}

/// Token commands.
#[derive(Debug, Subcommand)]
pub enum TokenCommand {
    /// Create an API token for a tenant; prints it once (only its SHA-256 is stored).
    Create {
        /// Tenant the token acts for.
        #[arg(long)]
        tenant: String,
        /// A name to recognise the token by (and to revoke it by).
        #[arg(long, default_value = "")]
        name: String,
        /// How long the token works: a number and s, m, h or d (`90d`); default: until revoked.
        #[arg(long)]
        expires_in: Option<TokenLifetime>,
        /// Store flags.
        #[command(flatten)]
        service: ServiceArgs,
    },
    /// List tokens (all, or a tenant's): tenant, name, id (the first 12 hex digits of the token's
    /// SHA-256; the token itself is not stored), created, expires, state (live, expired, revoked).
    List {
        /// Only this tenant's tokens.
        #[arg(long)]
        tenant: Option<String>,
        /// Store flags.
        #[command(flatten)]
        service: ServiceArgs,
    },
    /// Revoke tokens: the one given, or every token of a tenant (or those with a name); requests
    /// with them get 401 from then on.
    #[command(group(clap::ArgGroup::new("which").required(true).args(["token", "tenant"])))]
    Revoke {
        /// The token to revoke.
        #[arg(long)]
        token: Option<TokenText>,
        /// Revoke every live token of this tenant.
        #[arg(long)]
        tenant: Option<String>,
        /// With --tenant: only the tokens created with this name.
        #[arg(long, requires = "tenant")]
        name: Option<String>,
        /// Store flags.
        #[command(flatten)]
        service: ServiceArgs,
    },
}

fn init_logging(json: bool) {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info,sqlx=warn,tower_http=warn"));
    use std::io::IsTerminal;
    let b = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_ansi(std::io::stderr().is_terminal());
    let _ = if json { b.json().try_init() } else { b.try_init() };
}

fn runtime() -> Result<tokio::runtime::Runtime, CliError> {
    tokio::runtime::Builder::new_multi_thread().enable_all().build().map_err(CliError::internal)
}

fn prepare(args: &ServiceArgs) -> Result<Option<Config>, CliError> {
    let config = args.resolve()?;
    if args.print_config {
        let mut shown = config.clone();
        if !shown.callback_secret.is_empty() {
            shown.callback_secret = "(set)".into();
        }
        print!("{}", toml::to_string(&shown).map_err(CliError::internal)?);
        return Ok(None);
    }
    init_logging(config.log_json);
    crate::service::priority::init_compute_pool(config.threads, config.compute_nice)
        .map_err(CliError::internal)?;
    Ok(Some(config))
}

/// `serve`.
pub fn serve(args: ServiceArgs) -> Result<(), CliError> {
    let Some(config) = prepare(&args)? else { return Ok(()) };
    runtime()?.block_on(async move {
        let app = crate::service::Application::build(config).await.map_err(CliError::input)?;
        let addr = app.local_addr().map_err(CliError::internal)?;
        // Before the main line, which scripts and tests wait for.
        if let Some(metrics) = app.metrics_addr() {
            println!("atlasmorph metrics on http://{}/metrics", metrics.map_err(CliError::internal)?);
        }
        if let Some(dicom) = app.dicom_addr() {
            println!("atlasmorph dicom on {}", dicom.map_err(CliError::internal)?);
        }
        println!("atlasmorph listening on http://{addr}");
        let _ = std::io::stdout().flush();
        app.run().await.map_err(CliError::internal)
    })
}

/// `worker`.
pub fn worker(args: ServiceArgs) -> Result<(), CliError> {
    let Some(config) = prepare(&args)? else { return Ok(()) };
    runtime()?.block_on(async move { crate::service::run_workers(config).await.map_err(CliError::internal) })
}

/// `token create` and `token revoke`.
pub fn token(cmd: TokenCommand) -> Result<(), CliError> {
    match cmd {
        TokenCommand::Create { tenant, name, expires_in, service } => {
            check_tenant(&tenant)?;
            let config = service.resolve()?;
            runtime()?.block_on(async move {
                let state = crate::service::open_state(config).await.map_err(CliError::internal)?;
                let token = crate::service::auth::new_token();
                let expires_ms = expires_in.map(|l| now_ms().saturating_add(l.duration().as_millis() as i64));
                state
                    .repo
                    .add_token(&crate::service::auth::token_hash(&token), &tenant, &name, expires_ms)
                    .await
                    .map_err(CliError::internal)?;
                println!("{token}");
                Ok(())
            })
        }
        TokenCommand::List { tenant, service } => {
            if let Some(t) = &tenant {
                check_tenant(t)?;
            }
            let config = service.resolve()?;
            runtime()?.block_on(async move {
                let state = crate::service::open_state(config).await.map_err(CliError::internal)?;
                let tokens = state.repo.list_tokens(tenant.as_deref()).await.map_err(CliError::internal)?;
                let now = now_ms();
                let mut out = String::from("tenant\tname\tid\tcreated\texpires\tstate\n");
                for t in &tokens {
                    let expires = t.expires_ms.map(rfc3339).unwrap_or_else(|| "never".into());
                    let id = t.hash.get(..TOKEN_ID_HEX).unwrap_or(t.hash.as_str());
                    out.push_str(&format!(
                        "{}\t{}\t{id}\t{}\t{expires}\t{}\n",
                        t.tenant,
                        if t.name.is_empty() { "-".into() } else { t.name.replace(['\t', '\n', '\r'], " ") },
                        rfc3339(t.created_ms),
                        t.state(now)
                    ));
                }
                print!("{out}");
                Ok(())
            })
        }
        TokenCommand::Revoke { token, tenant, name, service } => {
            let which = match (token, tenant) {
                (Some(t), _) => TokenSelector::Hash(t.hash()),
                (None, Some(tenant)) => {
                    check_tenant(&tenant)?;
                    TokenSelector::Tenant { tenant, name }
                }
                (None, None) => return Err(CliError::input("give --token TOKEN or --tenant NAME")),
            };
            let config = service.resolve()?;
            runtime()?.block_on(async move {
                let state = crate::service::open_state(config).await.map_err(CliError::internal)?;
                let n = state.repo.revoke_tokens(&which, now_ms()).await.map_err(CliError::internal)?;
                if n == 0 {
                    return Err(CliError::input(
                        "no live token matches (unknown, already revoked or expired)",
                    ));
                }
                println!("revoked {n} token{}", if n == 1 { "" } else { "s" });
                Ok(())
            })
        }
    }
}

fn check_tenant(tenant: &str) -> Result<(), CliError> {
    if tenant.is_empty() || tenant.len() > 100 || tenant == "*" {
        return Err(CliError::input("--tenant must be 1 to 100 characters and not '*'"));
    }
    Ok(())
}

/// `openapi`: print the OpenAPI document.
pub fn openapi() -> Result<(), CliError> {
    print!("{}", crate::service::openapi::document_json());
    Ok(())
}
