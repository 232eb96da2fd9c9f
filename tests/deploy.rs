//! The Kubernetes manifest (issue 10, item 9): every container runs non-root on a read-only root
//! file system without privilege escalation or capabilities; each memory limit covers what the
//! service may reserve (`max_ingest_memory_bytes` for API pods, workers × `max_job_memory_bytes`
//! for worker pods) plus 1 GiB; network policies deny by default and keep callbacks off private
//! ranges. The manifest is written in a small flow-style subset of YAML that this test reads line
//! by line (no YAML parser is among the dependencies).

use atlasmorph::service::Config;

const GIB: u64 = 1 << 30;

fn manifest() -> String {
    let p = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("deploy/kubernetes/atlasmorph.yaml");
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
    let callbacks = policies.iter().find(|p| p.contains("app: atlasmorph-worker")).expect("worker egress");
    for cidr in ["10.0.0.0/8", "172.16.0.0/12", "192.168.0.0/16", "169.254.0.0/16", "100.64.0.0/10"] {
        assert!(callbacks.contains(cidr), "callbacks may reach {cidr}");
    }
    // Only the API pods take connections.
    let ingress: Vec<&String> = policies.iter().filter(|p| p.contains("\n  ingress:")).collect();
    assert_eq!(ingress.len(), 1);
    assert!(ingress[0].contains("podSelector: { matchLabels: { app: atlasmorph-api } }"));
}
