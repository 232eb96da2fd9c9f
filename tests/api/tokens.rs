//! Token expiry and revocation (issue 10, item 4): `token create --expires-in` and `token revoke`
//! as processes beside a running server; a revoked or expired token gets 401 saying which, at once;
//! bad command lines get one line on stderr and exit code 2.

use std::path::Path;
use std::process::{Command, Output};
use std::time::{Duration, Instant};

use serde_json::Value;

use crate::helpers::*;

fn token_cmd(dir: &Path, args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_atlasmorph"))
        .arg("token")
        .args(args)
        .arg("--data-dir")
        .arg(dir)
        .output()
        .unwrap()
}

/// Exit code 0; stdout.
fn ok(dir: &Path, args: &[&str]) -> String {
    let o = token_cmd(dir, args);
    assert_eq!(o.status.code(), Some(0), "{args:?}: {}", String::from_utf8_lossy(&o.stderr));
    String::from_utf8(o.stdout).unwrap().trim().to_string()
}

/// Exit code 2, nothing on stdout, one line on stderr containing `want`.
fn bad(dir: &Path, args: &[&str], want: &str) {
    let o = token_cmd(dir, args);
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{args:?}: {err}");
    assert_eq!(err.lines().count(), 1, "{args:?}: not one line: {err:?}");
    assert!(err.starts_with("atlasmorph: ") && err.contains(want), "{args:?}: {err:?} lacks {want:?}");
    assert!(o.stdout.is_empty(), "{args:?}");
}

/// GET /v1/jobs with a token: (status, detail of a problem).
async fn call(app: &TestApp, token: &str) -> (u16, String) {
    let r = app.client.get(app.url("/v1/jobs")).bearer_auth(token).send().await.unwrap();
    let s = r.status().as_u16();
    let body: Value = r.json().await.unwrap_or(Value::Null);
    (s, body["detail"].as_str().unwrap_or("").to_string())
}

#[tokio::test]
async fn revoked_and_expired_tokens_get_401_at_once() {
    let dir = fresh_dir("tokens");
    let kept = create_token(&dir, "hospital-a");
    let revoked = create_token(&dir, "hospital-a");
    let created = Instant::now();
    let short = ok(&dir, &["create", "--tenant", "hospital-b", "--expires-in", "3s"]);
    let night_a = ok(&dir, &["create", "--tenant", "hospital-c", "--name", "night"]);
    let night_b = ok(&dir, &["create", "--tenant", "hospital-c", "--name", "night"]);
    let day = ok(&dir, &["create", "--tenant", "hospital-c", "--name", "day"]);
    let app = spawn_app_with(&dir, &[("ATLASMORPH_WORKERS", "0"), ("ATLASMORPH_REQUIRE_AUTH", "true")]).await;
    for t in [&kept, &revoked, &short, &night_a, &night_b, &day] {
        assert_eq!(call(&app, t).await.0, 200);
    }

    // Revoked while the server runs: refused from the next request on.
    assert_eq!(ok(&dir, &["revoke", "--token", &revoked]), "revoked 1 token");
    let (s, detail) = call(&app, &revoked).await;
    assert_eq!(s, 401);
    assert!(detail.contains("revoked"), "{detail}");
    assert_eq!(call(&app, &kept).await.0, 200, "the tenant's other token still works");
    bad(&dir, &["revoke", "--token", &revoked], "no live token matches");

    // By tenant and name: both "night" tokens, not "day".
    assert_eq!(ok(&dir, &["revoke", "--tenant", "hospital-c", "--name", "night"]), "revoked 2 tokens");
    for t in [&night_a, &night_b] {
        assert_eq!(call(&app, t).await.0, 401);
    }
    assert_eq!(call(&app, &day).await.0, 200);

    // Expired: refused once its 3 s are over, saying when it expired.
    let left = Duration::from_secs(3).saturating_sub(created.elapsed());
    tokio::time::sleep(left + Duration::from_millis(300)).await;
    let (s, detail) = call(&app, &short).await;
    assert_eq!(s, 401);
    assert!(detail.contains("expired at 20"), "{detail}");
    bad(&dir, &["revoke", "--token", &short], "no live token matches");
    assert_eq!(call(&app, &kept).await.0, 200);
}

#[test]
fn bad_token_command_lines_get_one_line_and_exit_code_2() {
    let dir = fresh_dir("token-cli");
    bad(&dir, &["revoke"], "--token");
    bad(&dir, &["revoke", "--token", "nonsense"], "32 hex digits");
    bad(
        &dir,
        &["revoke", "--token", "am_0123456789abcdef0123456789abcdef", "--tenant", "a"],
        "cannot be used",
    );
    bad(&dir, &["revoke", "--name", "night"], "--tenant");
    bad(&dir, &["revoke", "--token", "am_0123456789abcdef0123456789abcdef"], "no live token matches");
    bad(&dir, &["revoke", "--tenant", "nobody"], "no live token matches");
    bad(&dir, &["create", "--tenant", "a", "--expires-in", "0d"], "at least 1 s");
    bad(&dir, &["create", "--tenant", "a", "--expires-in", "2 weeks"], "not a lifetime");
    bad(&dir, &["create", "--tenant", "a", "--expires-in", "3651d"], "at most 3650 days");
}

#[test]
fn token_list_shows_each_tokens_tenant_name_lifetime_and_state_but_never_the_token() {
    use sha2::{Digest, Sha256};
    let dir = fresh_dir("token-list");
    assert_eq!(ok(&dir, &["list"]), "tenant\tname\tid\tcreated\texpires\tstate", "an empty store");
    let a = ok(&dir, &["create", "--tenant", "hospital-a", "--name", "pacs"]);
    let b = ok(&dir, &["create", "--tenant", "hospital-a", "--expires-in", "1d"]);
    let c = ok(&dir, &["create", "--tenant", "hospital-b", "--name", "planning"]);
    assert_eq!(ok(&dir, &["revoke", "--token", &c]), "revoked 1 token");
    let out = ok(&dir, &["list"]);
    for t in [&a, &b, &c] {
        assert!(!out.contains(t.as_str()), "the token itself is listed: {out}");
    }
    let rows: Vec<Vec<&str>> = out.lines().skip(1).map(|l| l.split('\t').collect()).collect();
    let id = |t: &str| {
        Sha256::digest(t.as_bytes()).iter().map(|b| format!("{b:02x}")).collect::<String>()[..12].to_string()
    };
    // By tenant, then age: a, b, c.
    let summary: Vec<(&str, &str, String, &str)> =
        rows.iter().map(|r| (r[0], r[1], r[2].to_string(), r[5])).collect();
    assert_eq!(
        summary,
        [
            ("hospital-a", "pacs", id(&a), "live"),
            ("hospital-a", "-", id(&b), "live"),
            ("hospital-b", "planning", id(&c), "revoked"),
        ],
        "{out}"
    );
    assert_eq!((rows[0][4], rows[2][4]), ("never", "never"));
    assert!(rows[1][4].starts_with("20") && rows[1][4] > rows[1][3], "expires after created: {:?}", rows[1]);
    assert!(rows.iter().all(|r| r[3].starts_with("20") && r[3].ends_with('Z')), "{out}");
    // One tenant.
    let only_b = ok(&dir, &["list", "--tenant", "hospital-b"]);
    assert_eq!(only_b.lines().count(), 2, "{only_b}");
    assert!(only_b.lines().nth(1).unwrap().starts_with("hospital-b\tplanning\t"), "{only_b}");
    bad(&dir, &["list", "--tenant", "*"], "--tenant must be");
}
