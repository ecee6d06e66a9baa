//! The REST contract: `proto/openapi.json` is what the code generates.
//! After changing a handler's annotations, regenerate it with
//! `UPDATE_OPENAPI=1 cargo test --test it openapi` and commit the diff.

use std::path::PathBuf;

/// A generated file is committed as the code makes it; `UPDATE_OPENAPI=1`
/// rewrites it.
fn committed_as_generated(file: &str, generated: &str) {
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join(file);
    if std::env::var("UPDATE_OPENAPI").is_ok_and(|v| v == "1") {
        std::fs::write(&path, generated).unwrap();
    }
    let committed = std::fs::read_to_string(&path).unwrap_or_default();
    assert!(
        committed == generated,
        "{file} is stale: run UPDATE_OPENAPI=1 cargo test --test it openapi"
    );
}

#[test]
fn committed_openapi_matches_the_code() {
    committed_as_generated(
        "proto/openapi.json",
        &placemap::server::rest::openapi_json(),
    );
}

#[test]
fn every_route_is_documented() {
    let doc: serde_json::Value =
        serde_json::from_str(&placemap::server::rest::openapi_json()).unwrap();
    let paths = doc["paths"].as_object().unwrap();
    for (route, method) in [
        ("/healthz", "get"),
        ("/readyz", "get"),
        ("/metrics", "get"),
        ("/v1/maps", "post"),
        ("/v1/maps", "get"),
        ("/v1/maps/{map}", "get"),
        ("/v1/maps/{map}", "delete"),
        ("/v1/maps/{map}/sessions", "post"),
        ("/v1/maps/{map}/sessions", "get"),
        ("/v1/maps/{map}/sessions/{session}/keyframes", "post"),
        ("/v1/maps/{map}/sessions/{session}/keyframes", "get"),
        ("/v1/maps/{map}/sessions/{session}/complete", "post"),
        ("/v1/maps/{map}/keyframes/{id}", "get"),
        ("/v1/maps/{map}/query", "post"),
        ("/v1/maps/{map}/relocalize", "post"),
        ("/v1/queries", "get"),
    ] {
        assert!(
            paths.get(route).and_then(|p| p.get(method)).is_some(),
            "{method} {route} is not in the OpenAPI document"
        );
    }
    for schema in [
        "Relocalized",
        "Candidate",
        "MapSummary",
        "ProblemDoc",
        "TimingsMs",
    ] {
        assert!(
            doc["components"]["schemas"].get(schema).is_some(),
            "schema {schema} missing"
        );
    }
}

/// `docs/configuration.md` is made from the config's doc comments.
#[test]
fn committed_configuration_reference_matches_the_code() {
    committed_as_generated(
        "docs/configuration.md",
        &placemap::server::config::reference(),
    );
}
