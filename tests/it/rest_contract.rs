//! What every REST client may rely on beyond the happy path: each JSON
//! body refuses a field it does not know (naming it and the fields it
//! takes), every rejection is a problem document, and `/metrics` is text
//! a Prometheus parser reads, with the series the dashboard and the
//! README name.

use crate::common::server::Server;

/// A problem document's status and detail, after checking its type.
fn problem(r: &crate::common::server::Http) -> (u16, String) {
    assert!(
        r.content_type.starts_with("application/problem+json"),
        "{} {}: {}",
        r.status,
        r.content_type,
        String::from_utf8_lossy(&r.body)
    );
    let doc = r.json().unwrap();
    assert_eq!(doc["status"].as_u64(), Some(r.status as u64), "{doc}");
    assert!(doc["title"].is_string() && doc["type"].is_string(), "{doc}");
    (r.status, doc["detail"].as_str().unwrap().to_string())
}

#[test]
fn unknown_fields_are_refused_and_every_rejection_is_a_problem_document() {
    let dir = tempfile::tempdir().unwrap();
    let server = Server::start(dir.path(), &[("PLACEMAP_MAX_MESSAGE_BYTES", "4096")]);
    let json = Some("application/json");

    // POST /v1/maps: a typo is refused, naming the field and those allowed
    let r = server.http(
        "POST",
        "/v1/maps",
        json,
        br#"{"name": "m", "sensr": "hdl64"}"#,
    );
    let (status, detail) = problem(&r);
    assert_eq!(status, 400);
    assert!(detail.contains("sensr"), "{detail}");
    for allowed in ["name", "sensor", "descriptor"] {
        assert!(detail.contains(allowed), "{detail}");
    }
    // nothing was made by the refused body; the right one makes the map
    assert_eq!(server.http("GET", "/v1/maps/m", None, b"").status, 404);
    let r = server.http(
        "POST",
        "/v1/maps",
        json,
        br#"{"name": "m", "sensor": "hdl64"}"#,
    );
    assert_eq!(r.status, 201, "{}", String::from_utf8_lossy(&r.body));

    // POST /v1/maps/{map}/sessions: a newer client's field is not dropped
    let r = server.http("POST", "/v1/maps/m/sessions", json, br#"{"colour": "red"}"#);
    let (status, detail) = problem(&r);
    assert_eq!(status, 400);
    assert!(
        detail.contains("colour") && detail.contains("source") && detail.contains("frame"),
        "{detail}"
    );
    assert_eq!(
        server
            .http("GET", "/v1/maps/m/sessions", None, b"")
            .json()
            .unwrap()["sessions"],
        serde_json::json!([]),
        "a refused body opened a session"
    );
    let r = server.http("POST", "/v1/maps/m/sessions", json, br#"{"source": "t"}"#);
    assert_eq!(r.status, 201);

    // JSON that does not parse
    let (status, _) = problem(&server.http("POST", "/v1/maps", json, b"{\"name\": "));
    assert_eq!(status, 400);
    // a query string that does not parse (a limit past u64)
    let r = server.http("GET", "/v1/queries?limit=99999999999999999999", None, b"");
    let (status, detail) = problem(&r);
    assert_eq!(status, 400);
    assert!(detail.contains("limit"), "{detail}");
    // a path segment that is not a number
    let (status, _) = problem(&server.http("GET", "/v1/maps/m/keyframes/seven", None, b""));
    assert_eq!(status, 400);
    // a body over max_message_bytes
    let big = vec![b' '; 8192];
    let (status, _) = problem(&server.http("POST", "/v1/maps", json, &big));
    assert_eq!(status, 413);
    // a method the route does not take keeps its Allow header
    let r = server.http("PUT", "/v1/maps", json, b"{}");
    let (status, _) = problem(&r);
    assert_eq!(status, 405);
    assert!(r.head.to_ascii_lowercase().contains("allow:"), "{}", r.head);
    // a route that does not exist
    let (status, _) = problem(&server.http("GET", "/v1/nothing", None, b""));
    assert_eq!(status, 404);
    // the service's own errors were problem documents already
    let (status, _) = problem(&server.http("GET", "/v1/maps/none", None, b""));
    assert_eq!(status, 404);
    server.stop();
}

#[test]
fn metrics_parse_as_prometheus_text_with_the_series_everyone_reads() {
    let dir = tempfile::tempdir().unwrap();
    let server = Server::start(dir.path(), &[]);
    let json = Some("application/json");
    assert_eq!(
        server
            .http("POST", "/v1/maps", json, br#"{"name": "m"}"#)
            .status,
        201
    );
    assert_eq!(server.http("GET", "/v1/maps/m", None, b"").status, 200);
    let r = server.http("GET", "/metrics", None, b"");
    assert_eq!(r.status, 200);
    assert!(
        r.content_type.starts_with("text/plain"),
        "{}",
        r.content_type
    );
    let text = String::from_utf8(r.body).unwrap();
    let lines = text.lines().map(|l| Ok(l.to_string()));
    let scrape = prometheus_parse::Scrape::parse(lines).expect("Prometheus text");
    let names: std::collections::HashSet<&str> =
        scrape.samples.iter().map(|s| s.metric.as_str()).collect();
    for name in [
        "placemap_requests_total",
        "placemap_request_duration_seconds",
        "placemap_relocalize_batch_size",
        "placemap_keyframes_ingested_total",
        "placemap_inflight",
        "placemap_inflight_peak",
        "placemap_batch_panics_total",
        "placemap_batcher_workers",
        "placemap_index_keyframes",
        "placemap_maps",
        "placemap_index_rebuild_seconds",
        "placemap_store_free_bytes",
        "placemap_store_min_free_bytes",
        "placemap_store_writable",
        "placemap_store_reachable",
        "placemap_uot_engine",
    ] {
        assert!(names.contains(name), "{name} is not in /metrics:\n{text}");
    }
    let value = |name: &str| {
        scrape
            .samples
            .iter()
            .find(|s| s.metric == name)
            .map(|s| match s.value {
                prometheus_parse::Value::Gauge(v)
                | prometheus_parse::Value::Counter(v)
                | prometheus_parse::Value::Untyped(v) => v,
                _ => f64::NAN,
            })
            .unwrap()
    };
    assert_eq!(value("placemap_maps"), 1.0);
    assert_eq!(value("placemap_batcher_workers"), 2.0);
    assert_eq!(value("placemap_store_writable"), 1.0);
    // the requests before this scrape, counted with their labels
    let got = scrape.samples.iter().find(|s| {
        s.metric == "placemap_requests_total"
            && s.labels.get("transport") == Some("rest")
            && s.labels.get("op") == Some("POST /v1/maps")
            && s.labels.get("status") == Some("201")
    });
    assert!(
        matches!(got.map(|s| &s.value), Some(prometheus_parse::Value::Counter(v)) if *v == 1.0),
        "{got:?}\n{text}"
    );
    // prometheus-parse 0.2 skips a sample whose label value holds a `}`
    // (a route template's), which the format allows; checked as text
    assert!(
        text.contains(
            "placemap_requests_total{transport=\"rest\",op=\"GET /v1/maps/{map}\",status=\"200\"} 1\n"
        ),
        "{text}"
    );
    // its latency, as a histogram with the +Inf bucket
    let latency = scrape
        .samples
        .iter()
        .find(|s| {
            s.metric == "placemap_request_duration_seconds"
                && s.labels.get("op") == Some("POST /v1/maps")
        })
        .expect("the POST's latency");
    let prometheus_parse::Value::Histogram(buckets) = &latency.value else {
        panic!("{latency:?}");
    };
    assert!(
        buckets
            .iter()
            .any(|b| b.less_than.is_infinite() && b.count == 1.0),
        "{buckets:?}"
    );
    server.stop();
}
