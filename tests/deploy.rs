//! The Kubernetes manifest (issue 10, item 9): every container runs non-root on a read-only root
//! file system without privilege escalation or capabilities; each memory limit covers what the
//! service may reserve (`max_ingest_memory_bytes` for API pods, workers × `max_job_memory_bytes`
//! for worker pods) plus 1 GiB; network policies deny by default and keep callbacks off private
//! ranges. The manifest is written in a small flow-style subset of YAML that this test reads line
//! by line.
//!
//! The Helm chart (issue 12, item 5): `helm template` with the default values, with other budgets
//! and with KEDA, read with a YAML parser: the same rules for every container and memory limit,
//! Secrets referenced and never created, probes on routes the API has, a worker grace period longer
//! than `drain_seconds`, and a KEDA query that is run on PostgreSQL against jobs put in every state
//! by the store itself. `helm` comes from `.ci/run` (target/tools/helm, or `ATLASMORPH_HELM`);
//! without it these tests fail under CI=true and are skipped otherwise.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use atlasmorph::service::Config;
use yaml_rust2::{Yaml, YamlLoader};

#[path = "support/fresh_database.rs"]
mod support;
use support::fresh_database;

const GIB: u64 = 1 << 30;
const MIB: u64 = 1 << 20;

fn manifest() -> String {
    let p = Path::new(env!("CARGO_MANIFEST_DIR")).join("deploy/kubernetes/atlasmorph.yaml");
    std::fs::read_to_string(p).unwrap()
}

/// The documents of kind `kind`.
fn documents(text: &str, kind: &str) -> Vec<String> {
    text.split("\n---\n")
        .filter(|d| d.lines().any(|l| l == format!("kind: {kind}")))
        .map(String::from)
        .collect()
}

/// The value of an `env` entry `- { name: NAME, value: "…" }`.
fn env(doc: &str, name: &str) -> Option<String> {
    let prefix = format!("- {{ name: {name}, value: ");
    doc.lines().find_map(|l| {
        l.trim().strip_prefix(&prefix).map(|v| v.trim_end_matches('}').trim().trim_matches('"').to_string())
    })
}

/// The container's memory limit in bytes (`limits: { memory: NGi }`).
fn memory_limit(doc: &str) -> u64 {
    let l = doc.lines().find(|l| l.contains("limits: { memory: ")).expect("a memory limit");
    let v = l.split("limits: { memory: ").nth(1).unwrap();
    let gi: u64 = v.split("Gi").next().unwrap().trim().parse().expect("a limit in Gi");
    gi * GIB
}

fn has(doc: &str, line: &str) -> bool {
    doc.lines().any(|l| l.trim() == line)
}

#[test]
fn containers_are_locked_down_and_memory_limits_cover_the_service_budgets() {
    let text = manifest();
    let deployments = documents(&text, "Deployment");
    assert_eq!(deployments.len(), 2);
    let defaults = Config::default();
    let mut job_budgets = Vec::new();
    for d in &deployments {
        let name = d.lines().find(|l| l.starts_with("metadata:")).unwrap().to_string();
        for want in [
            "runAsNonRoot: true",
            "runAsUser: 10001",
            "allowPrivilegeEscalation: false",
            "readOnlyRootFilesystem: true",
            "privileged: false",
            "capabilities: { drop: [ALL] }",
            "automountServiceAccountToken: false",
            "- { name: ATLASMORPH_DATA_DIR, value: /data }",
            "- { name: tmp, mountPath: /tmp }",
        ] {
            assert!(has(d, want), "{name}: no '{want}'");
        }
        let bytes =
            |key: &str, default: u64| env(d, key).map(|v| v.parse::<u64>().unwrap()).unwrap_or(default);
        let ingest = bytes("ATLASMORPH_MAX_INGEST_MEMORY_BYTES", defaults.max_ingest_memory_bytes);
        let job = bytes("ATLASMORPH_MAX_JOB_MEMORY_BYTES", defaults.max_job_memory_bytes);
        job_budgets.push(job);
        let need = if has(d, "args: [serve, --workers, \"0\"]") {
            ingest
        } else {
            assert!(has(d, "args: [worker]"), "{name}: neither an API nor a worker pod");
            let workers = bytes("ATLASMORPH_WORKERS", defaults.workers as u64);
            workers * job
        };
        assert_eq!(memory_limit(d), need + GIB, "{name}: the limit is not the budget + 1 GiB");
    }
    // The API refuses jobs against the same per-job budget the workers have room for.
    assert_eq!(job_budgets[0], job_budgets[1], "max_job_memory_bytes differs between API and workers");
}

#[test]
fn network_policies_deny_by_default_and_keep_callbacks_off_private_ranges() {
    let text = manifest();
    let policies = documents(&text, "NetworkPolicy");
    let deny = policies.iter().find(|p| p.contains("name: atlasmorph-default-deny")).expect("a default deny");
    assert!(has(deny, "policyTypes: [Ingress, Egress]"), "{deny}");
    assert!(!deny.contains("ingress:") && !deny.contains("egress:"), "the default deny allows something");
    // API pods send callbacks too (a cancel that ends a queued job or a batch), not only workers.
    let callbacks =
        policies.iter().find(|p| p.contains("name: atlasmorph-callbacks")).expect("callback egress");
    assert!(callbacks.contains("podSelector: { matchLabels: { part-of: atlasmorph } }"), "{callbacks}");
    for cidr in ["10.0.0.0/8", "172.16.0.0/12", "192.168.0.0/16", "169.254.0.0/16", "100.64.0.0/10"] {
        assert!(callbacks.contains(cidr), "callbacks may reach {cidr}");
    }
    // Only the API pods take connections.
    let ingress: Vec<&String> = policies.iter().filter(|p| p.contains("\n  ingress:")).collect();
    assert_eq!(ingress.len(), 1);
    assert!(ingress[0].contains("podSelector: { matchLabels: { app: atlasmorph-api } }"));
}

// ----- The Helm chart -----

/// The helm to run: `ATLASMORPH_HELM`, `.ci/run`'s target/tools/helm, or `helm` on the PATH. None
/// (the test is skipped) only outside CI.
fn helm() -> Option<PathBuf> {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let candidates = match std::env::var_os("ATLASMORPH_HELM") {
        Some(h) => vec![PathBuf::from(h)],
        None => vec![root.join("target/tools/helm"), PathBuf::from("helm")],
    };
    for c in candidates {
        if std::process::Command::new(&c).arg("version").output().is_ok_and(|o| o.status.success()) {
            return Some(c);
        }
    }
    let why =
        "no helm: ATLASMORPH_HELM, or else target/tools/helm and the PATH, have none (.ci/run installs it)";
    assert!(std::env::var("CI").as_deref() != Ok("true"), "{why}");
    eprintln!("skipped: {why}");
    None
}

/// `helm template am deploy/helm/atlasmorph --set …`: the rendered documents.
fn render(helm: &Path, sets: &[&str]) -> Vec<Yaml> {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    // Helm's cache and configuration folders inside the build's temporary folder, not in $HOME.
    let home = Path::new(env!("CARGO_TARGET_TMPDIR")).join("helm-home");
    let mut cmd = std::process::Command::new(helm);
    cmd.args(["template", "am"]).arg(root.join("deploy/helm/atlasmorph"));
    for s in sets {
        cmd.args(["--set", s]);
    }
    for (var, dir) in
        [("HELM_CACHE_HOME", "cache"), ("HELM_CONFIG_HOME", "config"), ("HELM_DATA_HOME", "data")]
    {
        cmd.env(var, home.join(dir));
    }
    let out = cmd.output().expect("run helm");
    assert!(out.status.success(), "helm template {sets:?}: {}", String::from_utf8_lossy(&out.stderr));
    let text = String::from_utf8(out.stdout).unwrap();
    let docs = YamlLoader::load_from_str(&text).unwrap_or_else(|e| panic!("helm's output is not YAML: {e}"));
    docs.into_iter().filter(|d| !d.is_null()).collect()
}

fn of_kind<'a>(docs: &'a [Yaml], kind: &str) -> Vec<&'a Yaml> {
    docs.iter().filter(|d| d["kind"].as_str() == Some(kind)).collect()
}

/// The one document of `kind` whose name ends with `suffix`.
fn named<'a>(docs: &'a [Yaml], kind: &str, suffix: &str) -> &'a Yaml {
    let found: Vec<&Yaml> = of_kind(docs, kind).into_iter().filter(|d| name(d).ends_with(suffix)).collect();
    assert_eq!(found.len(), 1, "{kind} *{suffix}: {} found", found.len());
    found[0]
}

fn name(d: &Yaml) -> &str {
    d["metadata"]["name"].as_str().unwrap_or("?")
}

fn strs(y: &Yaml) -> Vec<&str> {
    y.as_vec().map(|v| v.iter().filter_map(Yaml::as_str).collect()).unwrap_or_default()
}

/// A Kubernetes memory quantity in bytes (what the chart writes: Mi, Gi or bytes).
fn quantity_bytes(y: &Yaml) -> u64 {
    let s = match y {
        Yaml::Integer(n) => return *n as u64,
        Yaml::String(s) => s.as_str(),
        other => panic!("not a quantity: {other:?}"),
    };
    for (suffix, unit) in [("Gi", GIB), ("Mi", MIB)] {
        if let Some(n) = s.strip_suffix(suffix) {
            return n.parse::<u64>().unwrap() * unit;
        }
    }
    s.parse().unwrap_or_else(|_| panic!("not a quantity: {s}"))
}

/// The ConfigMap's variables, and the value a config key has in the pods (the ConfigMap's, else
/// the service's default).
struct Settings(BTreeMap<String, String>);

impl Settings {
    fn of(docs: &[Yaml]) -> Self {
        let cm = of_kind(docs, "ConfigMap");
        assert_eq!(cm.len(), 1, "one ConfigMap");
        let data = cm[0]["data"].as_hash().expect("ConfigMap data");
        Self(
            data.iter()
                .map(|(k, v)| (k.as_str().unwrap().to_string(), v.as_str().expect("string values").into()))
                .collect(),
        )
    }

    fn number(&self, key: &str, default: u64) -> u64 {
        self.0
            .get(&format!("ATLASMORPH_{}", key.to_ascii_uppercase()))
            .map_or(default, |v| v.parse().unwrap())
    }
}

/// Every pod and container of a Deployment is locked down; every secret comes from a Secret.
fn check_pod(d: &Yaml, settings: &Settings) {
    let n = name(d);
    let pod = &d["spec"]["template"]["spec"];
    assert_eq!(pod["automountServiceAccountToken"].as_bool(), Some(false), "{n}");
    assert_eq!(pod["securityContext"]["runAsNonRoot"].as_bool(), Some(true), "{n}");
    assert_eq!(pod["securityContext"]["runAsUser"].as_i64(), Some(10001), "{n}: not the image's user");
    let mut containers: Vec<&Yaml> = pod["containers"].as_vec().expect("containers").iter().collect();
    containers.extend(pod["initContainers"].as_vec().into_iter().flatten());
    for c in containers {
        let cn = format!("{n}/{}", c["name"].as_str().unwrap());
        let sc = &c["securityContext"];
        assert_eq!(sc["runAsNonRoot"].as_bool(), Some(true), "{cn}");
        assert_eq!(sc["allowPrivilegeEscalation"].as_bool(), Some(false), "{cn}");
        assert_eq!(sc["readOnlyRootFilesystem"].as_bool(), Some(true), "{cn}");
        assert_eq!(sc["privileged"].as_bool(), Some(false), "{cn}");
        assert_eq!(strs(&sc["capabilities"]["drop"]), ["ALL"], "{cn}");
        let mounts: Vec<&str> =
            c["volumeMounts"].as_vec().unwrap().iter().filter_map(|m| m["mountPath"].as_str()).collect();
        assert_eq!(mounts, ["/data", "/tmp"], "{cn}: writable folders on a read-only root");
        // Configuration from the ConfigMap; secrets only by reference.
        let from = &c["envFrom"][0]["configMapRef"]["name"];
        assert_eq!(from.as_str(), Some("am-atlasmorph"), "{cn}");
        for e in c["env"].as_vec().unwrap() {
            let var = e["name"].as_str().unwrap();
            assert!(e["value"].is_badvalue(), "{cn}: {var} is written in the manifest");
            assert!(
                !e["valueFrom"]["secretKeyRef"]["name"].is_badvalue(),
                "{cn}: {var} is not from a Secret"
            );
        }
    }
    assert_eq!(settings.0.get("ATLASMORPH_DATA_DIR").map(String::as_str), Some("/data"));
}

/// The memory a Deployment's only container may reserve (its role's budget), and its limit.
fn memory(d: &Yaml, settings: &Settings) -> (u64, u64) {
    let defaults = Config::default();
    let c = &d["spec"]["template"]["spec"]["containers"][0];
    let args = strs(&c["args"]);
    let need = match args.as_slice() {
        ["serve", "--workers", "0"] => {
            settings.number("max_ingest_memory_bytes", defaults.max_ingest_memory_bytes)
        }
        ["worker", "--concurrency", n] => {
            n.parse::<u64>().unwrap() * settings.number("max_job_memory_bytes", defaults.max_job_memory_bytes)
        }
        other => panic!("{}: neither an API nor a worker pod: {other:?}", name(d)),
    };
    let resources = &c["resources"];
    let limit = quantity_bytes(&resources["limits"]["memory"]);
    assert_eq!(quantity_bytes(&resources["requests"]["memory"]), limit, "{}: request ≠ limit", name(d));
    (need, limit)
}

#[test]
fn the_helm_chart_renders_locked_down_pods_whose_memory_covers_the_service_budgets() {
    let Some(helm) = helm() else { return };
    let routes = atlasmorph::service::openapi::document_json();
    for sets in [
        &[][..],
        &["keda.enabled=true"],
        &["worker.concurrency=3", "config.max_job_memory_bytes=2147483648", "config.drain_seconds=600"],
        // The service's own defaults for the budgets and the drain.
        &[
            "config.max_job_memory_bytes=null",
            "config.max_ingest_memory_bytes=null",
            "config.drain_seconds=null",
        ],
    ] {
        let docs = render(&helm, sets);
        let kinds: BTreeMap<&str, usize> = docs.iter().fold(BTreeMap::new(), |mut m, d| {
            *m.entry(d["kind"].as_str().unwrap()).or_default() += 1;
            m
        });
        for (kind, n) in [("Deployment", 2), ("Service", 1), ("ConfigMap", 1), ("PodDisruptionBudget", 2)] {
            assert_eq!(kinds.get(kind), Some(&n), "{sets:?}: {kinds:?}");
        }
        assert!(kinds.get("NetworkPolicy").is_some_and(|&n| n >= 1), "{sets:?}: {kinds:?}");
        // Callbacks leave API pods too (a cancel that ends a queued job or a batch), to public
        // addresses only.
        let callbacks = named(&docs, "NetworkPolicy", "-callbacks");
        let selected = &callbacks["spec"]["podSelector"]["matchLabels"];
        assert!(
            selected["app.kubernetes.io/component"].is_badvalue(),
            "{sets:?}: callbacks from one role only"
        );
        let except: Vec<&str> = callbacks["spec"]["egress"][0]["to"][0]["ipBlock"]["except"]
            .as_vec()
            .unwrap()
            .iter()
            .filter_map(|c| c.as_str())
            .collect();
        for cidr in ["10.0.0.0/8", "172.16.0.0/12", "192.168.0.0/16", "169.254.0.0/16", "100.64.0.0/10"] {
            assert!(except.contains(&cidr), "{sets:?}: callbacks may reach {cidr}");
        }
        assert!(!kinds.contains_key("Secret"), "{sets:?}: the chart creates a Secret");
        let keda = sets.contains(&"keda.enabled=true");
        assert_eq!(kinds.contains_key("ScaledObject"), keda, "{sets:?}");

        let settings = Settings::of(&docs);
        let api = named(&docs, "Deployment", "-api");
        let worker = named(&docs, "Deployment", "-worker");
        for d in [api, worker] {
            check_pod(d, &settings);
            let (need, limit) = memory(d, &settings);
            // The limit is rounded up to whole MiB.
            assert!(
                (need + GIB..need + GIB + MIB).contains(&limit),
                "{sets:?} {}: limit {limit} is not the budget {need} + 1 GiB",
                name(d)
            );
        }
        // Each role's job count is in its arguments, not in the ConfigMap both roles read.
        assert!(!settings.0.contains_key("ATLASMORPH_WORKERS"), "{sets:?}: workers in the ConfigMap");

        // Probes on the API's own routes; the Service reaches the API port.
        let c = &api["spec"]["template"]["spec"]["containers"][0];
        for (probe, path) in [("readinessProbe", "/readyz"), ("livenessProbe", "/healthz")] {
            assert_eq!(c[probe]["httpGet"]["path"].as_str(), Some(path), "{sets:?} {probe}");
            assert_eq!(c[probe]["httpGet"]["port"].as_str(), Some("http"));
            assert!(routes.contains(&format!("\"{path}\"")), "the API has no {path}");
        }
        assert_eq!(c["ports"][0]["containerPort"].as_i64(), Some(8080));
        assert_eq!(settings.0["ATLASMORPH_LISTEN"], "0.0.0.0:8080");
        let service = named(&docs, "Service", "am-atlasmorph");
        assert_eq!(service["spec"]["ports"][0]["targetPort"].as_str(), Some("http"));
        assert_eq!(service["spec"]["selector"]["app.kubernetes.io/component"].as_str(), Some("api"));
        let w = &worker["spec"]["template"]["spec"];
        for probe in ["readinessProbe", "livenessProbe"] {
            assert!(!w["containers"][0][probe].is_badvalue(), "{sets:?}: the worker has no {probe}");
        }
        let metrics =
            settings.0["ATLASMORPH_METRICS_LISTEN"].rsplit(':').next().unwrap().parse::<i64>().unwrap();
        assert_eq!(w["containers"][0]["ports"][0]["containerPort"].as_i64(), Some(metrics));

        // SIGKILL only after the drain: the grace period is longer than drain_seconds.
        let drain = settings.number("drain_seconds", Config::default().drain_seconds);
        let grace = w["terminationGracePeriodSeconds"].as_i64().expect("a grace period") as u64;
        assert!(grace > drain, "{sets:?}: grace {grace} s ≤ drain_seconds {drain}");
        // KEDA owns the worker count when it is on.
        assert_eq!(worker["spec"]["replicas"].is_badvalue(), keda, "{sets:?}");
        for pdb in of_kind(&docs, "PodDisruptionBudget") {
            assert!(pdb["spec"]["maxUnavailable"].as_i64().is_some_and(|n| n >= 1), "{}", name(pdb));
        }
    }
}

/// The time of day (UTC) `minutes` from now, as HH:MM.
fn utc_clock(minutes: i64) -> String {
    let now = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap().as_secs() as i64;
    let m = (now / 60 + minutes).rem_euclid(24 * 60);
    format!("{:02}:{:02}", m / 60, m % 60)
}

const NOW_MS: &str = "(EXTRACT(EPOCH FROM now()) * 1000)::bigint";

/// What the chart's query must be: the claim's condition (src/service/store/sql.rs, with the batch
/// window when one is set) plus the jobs held under a live lease.
fn expected_query(window: Option<(&str, &str)>) -> String {
    let t = "(now() AT TIME ZONE 'UTC')::time";
    let window = match window {
        None => String::new(),
        Some((from, to)) if from <= to => {
            format!(" AND (priority = 0 OR ({t} >= TIME '{from}' AND {t} < TIME '{to}'))")
        }
        Some((from, to)) => format!(" AND (priority = 0 OR {t} >= TIME '{from}' OR {t} < TIME '{to}')"),
    };
    let claimable = format!(
        "cancel_requested = 0 AND ((state = 'queued' AND (not_before IS NULL OR not_before <= {NOW_MS}){window}) \
         OR (state = 'running' AND lease_until < {NOW_MS} AND attempts < max_attempts))"
    );
    let held = format!("state = 'running' AND lease_until >= {NOW_MS}");
    format!("SELECT COUNT(*) FROM jobs WHERE ({claimable}) OR ({held})")
}

fn record(
    id: &str,
    priority: atlasmorph::service::store::Priority,
    created_ms: i64,
) -> atlasmorph::service::store::JobRecord {
    use atlasmorph::registration::params::{Preset, RegistrationParams};
    use atlasmorph::service::store::{JobRecord, JobSpec, Progress};
    let spec = JobSpec::new("a", "v", Preset::Tongue, RegistrationParams::tongue());
    let job = JobRecord::queued(id.into(), "t".into(), priority, spec, created_ms, 3);
    JobRecord { progress: Progress::default(), ..job }
}

async fn count(pool: &sqlx::PgPool, query: &str) -> i64 {
    sqlx::query_scalar::<_, i64>(sqlx::AssertSqlSafe(query.to_string()))
        .fetch_one(pool)
        .await
        .unwrap_or_else(|e| panic!("{query}: {e}"))
}

#[tokio::test]
async fn keda_scales_the_workers_on_the_jobs_that_need_one_as_postgresql_counts_them() {
    use atlasmorph::service::store::sql::SqlRepo;
    use atlasmorph::service::store::{now_ms, Finish, Priority, Repo};
    let Some(helm) = helm() else { return };

    // The ScaledObject: the worker Deployment, 0 → maxReplicas, one pod per `concurrency` jobs, the
    // database Secret through a TriggerAuthentication.
    let docs = render(&helm, &["keda.enabled=true", "worker.concurrency=2"]);
    let so = named(&docs, "ScaledObject", "-worker");
    let worker = named(&docs, "Deployment", "-worker");
    assert_eq!(so["spec"]["scaleTargetRef"]["name"].as_str(), Some(name(worker)));
    assert_eq!(so["spec"]["minReplicaCount"].as_i64(), Some(0));
    assert!(so["spec"]["maxReplicaCount"].as_i64().is_some_and(|n| n > 1));
    let triggers = so["spec"]["triggers"].as_vec().unwrap();
    assert_eq!(triggers.len(), 1);
    let trigger = &triggers[0];
    assert_eq!(trigger["type"].as_str(), Some("postgresql"));
    assert_eq!(trigger["metadata"]["targetQueryValue"].as_str(), Some("2"), "jobs per worker pod");
    assert_eq!(trigger["metadata"]["activationTargetQueryValue"].as_str(), Some("0"));
    let auth = named(&docs, "TriggerAuthentication", "-postgresql");
    assert_eq!(trigger["authenticationRef"]["name"].as_str(), Some(name(auth)));
    let secret = &auth["spec"]["secretTargetRef"][0];
    assert_eq!(secret["parameter"].as_str(), Some("connection"));
    let env = &worker["spec"]["template"]["spec"]["containers"][0]["env"][0];
    assert_eq!(env["name"].as_str(), Some("ATLASMORPH_DATABASE_URL"));
    assert_eq!(secret["name"], env["valueFrom"]["secretKeyRef"]["name"], "KEDA reads another database");
    assert_eq!(secret["key"], env["valueFrom"]["secretKeyRef"]["key"]);
    let query = trigger["metadata"]["query"].as_str().unwrap().to_string();
    assert_eq!(query, expected_query(None));

    // With a batch window, in the chart's time zone (UTC): windows around now and away from it,
    // each with its complement, so both forms (within a day, across midnight) are rendered.
    let mut windowed = Vec::new();
    for (from, to, inside) in [(-60, 60, true), (60, -60, false), (120, 180, false), (180, 120, true)] {
        let (from, to) = (utc_clock(from), utc_clock(to));
        let docs = render(&helm, &["keda.enabled=true", &format!("config.batch_window={from}-{to}")]);
        let q = named(&docs, "ScaledObject", "-worker")["spec"]["triggers"][0]["metadata"]["query"]
            .as_str()
            .unwrap()
            .to_string();
        assert_eq!(q, expected_query(Some((&from, &to))));
        windowed.push((format!("{from}-{to}"), q, inside));
    }

    // Jobs in every state, each put there by the store's own calls.
    let url = fresh_database().await;
    let repo = SqlRepo::connect(&url).await.unwrap();
    let pool = sqlx::PgPool::connect(&url).await.unwrap();
    let now = now_ms();
    let insert = |id: &str, priority: Priority, max_attempts: u64, not_before_ms: i64| {
        let mut j = record(id, priority, 1000 + repo_order(id));
        j.max_attempts = max_attempts;
        j.not_before_ms = not_before_ms;
        j
    };
    // Held: running under a lease that lasts an hour more.
    repo.insert_job(&insert("held", Priority::Interactive, 3, 0), 1000).await.unwrap();
    assert_eq!(repo.claim("w1", now - 1000, 3_600_000).await.unwrap().unwrap().id, "held");
    // Ended: cancelled after a claim.
    repo.insert_job(&insert("ended", Priority::Interactive, 3, 0), 1000).await.unwrap();
    assert_eq!(repo.claim("w2", now - 130_000, 1000).await.unwrap().unwrap().id, "ended");
    assert!(repo.finish("ended", "w2", &Finish::Cancelled, now - 129_500).await.unwrap());
    // Lost: its worker stopped answering 60 s ago, attempts left (claimable again).
    repo.insert_job(&insert("lost", Priority::Interactive, 3, 0), 1000).await.unwrap();
    assert_eq!(repo.claim("w3", now - 120_000, 60_000).await.unwrap().unwrap().id, "lost");
    // Spent: its lease ran out on its last attempt (failed at the next claim, never run again).
    repo.insert_job(&insert("spent", Priority::Interactive, 1, 0), 1000).await.unwrap();
    assert_eq!(repo.claim("w4", now - 100_000, 1000).await.unwrap().unwrap().id, "spent");
    // Queued: due (interactive and batch), not yet due (a retry's back-off), cancelled.
    repo.insert_job(&insert("due-interactive", Priority::Interactive, 3, 0), 1000).await.unwrap();
    repo.insert_job(&insert("due-batch", Priority::Batch, 3, 0), 1000).await.unwrap();
    repo.insert_job(&insert("later", Priority::Interactive, 3, now + 3_600_000), 1000).await.unwrap();
    repo.insert_job(&insert("withdrawn", Priority::Interactive, 3, 0), 1000).await.unwrap();
    repo.request_cancel("t", "withdrawn", now).await.unwrap();

    // Need a worker: due-interactive, due-batch, lost (claimable) and held.
    assert_eq!(count(&pool, &query).await, 4, "{query}");
    for (window, q, inside) in &windowed {
        // Outside the window the batch job waits and needs no worker yet.
        assert_eq!(count(&pool, q).await, if *inside { 4 } else { 3 }, "batch_window {window}: {q}");
    }
    // The claimable ones are those the store hands out now, and claiming them does not change the
    // count: a job that a worker runs still needs that worker.
    let mut claimed = Vec::new();
    while let Some(j) = repo.claim("w5", now_ms(), 600_000).await.unwrap() {
        claimed.push(j.id);
    }
    claimed.sort();
    assert_eq!(claimed, ["due-batch", "due-interactive", "lost"]);
    assert_eq!(count(&pool, &query).await, 4, "after the claims");
    // A job that ends lets its worker go.
    assert!(repo.finish("lost", "w5", &Finish::Cancelled, now_ms()).await.unwrap());
    assert_eq!(count(&pool, &query).await, 3);
}

/// Creation order of the test's jobs (the claim takes the oldest first within a priority).
fn repo_order(id: &str) -> i64 {
    ["held", "ended", "lost", "spent", "due-interactive", "due-batch", "later", "withdrawn"]
        .iter()
        .position(|x| *x == id)
        .unwrap() as i64
}
