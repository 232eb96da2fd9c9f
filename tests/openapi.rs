//! The committed OpenAPI document is current, complete and valid OpenAPI 3.

use serde_json::Value;

fn generated() -> Value {
    serde_json::from_str(&atlasmorph::service::openapi::document_json()).unwrap()
}

#[test]
fn committed_document_is_current() {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("openapi/openapi.json");
    let committed = std::fs::read_to_string(&path).unwrap_or_default();
    let now = atlasmorph::service::openapi::document_json();
    if committed != now {
        if std::env::var_os("ATLASMORPH_UPDATE_OPENAPI").is_some() {
            std::fs::write(&path, now).unwrap();
        } else {
            panic!(
                "openapi/openapi.json is stale: run `cargo run -- openapi > openapi/openapi.json` \
                 (or this test with ATLASMORPH_UPDATE_OPENAPI=1)"
            );
        }
    }
}

#[test]
fn every_operation_has_a_summary_and_its_error_responses() {
    let doc = generated();
    let mut n = 0;
    for (path, item) in doc["paths"].as_object().unwrap() {
        for (method, op) in item.as_object().unwrap() {
            if !["get", "post", "put", "delete", "patch"].contains(&method.as_str()) {
                continue;
            }
            n += 1;
            let what = format!("{method} {path}");
            assert!(op["summary"].as_str().is_some_and(|s| s.len() > 3), "{what} has no summary");
            assert!(op["tags"].as_array().is_some_and(|t| !t.is_empty()), "{what} has no tag");
            let responses = op["responses"].as_object().unwrap_or_else(|| panic!("{what} has no responses"));
            assert!(responses.keys().any(|k| k.starts_with('2')), "{what} has no success response");
            let errors: Vec<&String> =
                responses.keys().filter(|k| k.starts_with('4') || k.starts_with('5')).collect();
            assert!(!errors.is_empty(), "{what} documents no error response");
            for code in errors {
                let content = &responses[code]["content"];
                // STOW-RS answers "none stored" as PS3.18 says: a dicom+json FailedSOPSequence.
                let stow_failure = path.starts_with("/dicomweb/") && code == "409";
                let media = if stow_failure { "application/dicom+json" } else { "application/problem+json" };
                assert!(content.get(media).is_some(), "{what} {code} is not {media}");
            }
            for p in path.split('/').filter(|s| s.starts_with('{')) {
                let name = p.trim_matches(|c| c == '{' || c == '}');
                let params = op["parameters"].as_array().cloned().unwrap_or_default();
                assert!(
                    params.iter().any(|q| q["name"] == name && q["in"] == "path"),
                    "{what} does not document {name}"
                );
            }
        }
    }
    assert!(n >= 22, "only {n} operations");
}

/// Structural validation against the OpenAPI 3.1 rules that matter to generators: required fields,
/// unique operation ids, every `$ref` resolving, responses keyed by status codes.
#[test]
fn document_is_valid_openapi_3() {
    let doc = generated();
    assert!(doc["openapi"].as_str().unwrap().starts_with("3."), "openapi version");
    assert!(doc["info"]["title"].is_string() && doc["info"]["version"].is_string());
    let mut ids = std::collections::HashSet::new();
    for (path, item) in doc["paths"].as_object().unwrap() {
        assert!(path.starts_with('/'), "{path}");
        for (method, op) in item.as_object().unwrap() {
            if let Some(id) = op["operationId"].as_str() {
                assert!(ids.insert(id.to_string()), "duplicate operationId {id}");
            }
            for code in op["responses"].as_object().unwrap().keys() {
                assert!(
                    code == "default"
                        || (code.len() == 3 && code.chars().all(|c| c.is_ascii_digit() || c == 'X')),
                    "{method} {path}: {code}"
                );
                assert!(
                    op["responses"][code]["description"].is_string(),
                    "{method} {path} {code} needs a description"
                );
            }
        }
    }
    let mut refs = Vec::new();
    fn collect(v: &Value, out: &mut Vec<String>) {
        match v {
            Value::Object(m) => {
                for (k, x) in m {
                    if k == "$ref" {
                        out.push(x.as_str().unwrap_or("").to_string());
                    } else {
                        collect(x, out);
                    }
                }
            }
            Value::Array(a) => a.iter().for_each(|x| collect(x, out)),
            _ => {}
        }
    }
    collect(&doc, &mut refs);
    assert!(!refs.is_empty());
    for r in refs {
        let ptr = r.strip_prefix('#').unwrap_or_else(|| panic!("external $ref {r}"));
        assert!(doc.pointer(ptr).is_some(), "unresolved $ref {r}");
    }
}
