//! API keys on both transports: no key, a wrong key, a read-only key on a
//! write, and the admin key; open health and metrics; and a server with no
//! keys refusing to listen beyond loopback unless told `--insecure`.

use crate::common;

use common::server::{Server, http_with_key};
use placemap::server::grpc::pb;
use tonic::Code;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn keys_guard_both_transports() {
    let dir = tempfile::tempdir().unwrap();
    let server = Server::start(
        dir.path(),
        &[
            ("PLACEMAP_ADMIN_KEYS", "root-key"),
            ("PLACEMAP_READ_KEYS", "viewer-key"),
        ],
    );
    let rest = |method: &str, path: &str, key: Option<&str>, body: &[u8]| {
        let ct = (!body.is_empty()).then_some("application/json");
        http_with_key(server.rest, method, path, key, ct, body)
    };
    let map = br#"{"name": "m"}"#;
    // REST
    let none = rest("GET", "/v1/maps", None, b"");
    assert_eq!(none.status, 401);
    assert!(
        none.head
            .to_ascii_lowercase()
            .contains("www-authenticate: bearer"),
        "{}",
        none.head
    );
    assert_eq!(none.content_type, "application/problem+json");
    assert_eq!(rest("GET", "/v1/maps", Some("guess"), b"").status, 401);
    assert_eq!(rest("GET", "/v1/maps", Some("viewer-key"), b"").status, 200);
    assert_eq!(
        rest("POST", "/v1/maps", Some("viewer-key"), map).status,
        403
    );
    assert_eq!(rest("POST", "/v1/maps", None, map).status, 401);
    assert_eq!(rest("POST", "/v1/maps", Some("root-key"), map).status, 201);
    assert_eq!(
        rest("DELETE", "/v1/maps/m", Some("viewer-key"), b"").status,
        403
    );
    // reads of a scan are reads: the viewer gets past auth (an empty scan is then 400)
    assert_eq!(
        rest("POST", "/v1/maps/m/query", Some("viewer-key"), b"").status,
        400
    );
    for open in ["/healthz", "/readyz", "/metrics", "/openapi.json"] {
        assert_eq!(rest("GET", open, None, b"").status, 200, "{open}");
    }

    // gRPC
    let code = |r: Result<tonic::Response<pb::ListMapsResponse>, tonic::Status>| {
        r.map(|_| ()).unwrap_err().code()
    };
    let mut anon = server.grpc().await;
    let mut viewer = server.grpc_with_key(Some("viewer-key")).await;
    let mut admin = server.grpc_with_key(Some("root-key")).await;
    let mut wrong = server.grpc_with_key(Some("nope")).await;
    assert_eq!(
        code(anon.list_maps(pb::ListMapsRequest::default()).await),
        Code::Unauthenticated
    );
    assert_eq!(
        code(wrong.list_maps(pb::ListMapsRequest::default()).await),
        Code::Unauthenticated
    );
    let maps = viewer
        .list_maps(pb::ListMapsRequest::default())
        .await
        .unwrap()
        .into_inner();
    assert_eq!(maps.maps.len(), 1);
    let create = |name: &str| pb::CreateMapRequest {
        name: name.into(),
        sensor: String::new(),
        descriptor: String::new(),
    };
    let denied = viewer.create_map(create("v")).await.unwrap_err();
    assert_eq!(denied.code(), Code::PermissionDenied);
    admin.create_map(create("a")).await.unwrap();
    let deleted = viewer
        .delete_map(pb::DeleteMapRequest { name: "a".into() })
        .await
        .unwrap_err();
    assert_eq!(deleted.code(), Code::PermissionDenied);
    // health needs no key
    let channel = tonic::transport::Channel::from_shared(format!("http://{}", server.grpc))
        .unwrap()
        .connect()
        .await
        .unwrap();
    let mut health = tonic_health::pb::health_client::HealthClient::new(channel);
    health
        .check(tonic_health::pb::HealthCheckRequest::default())
        .await
        .unwrap();
    server.stop();
}

#[test]
fn without_keys_only_loopback_listens() {
    let dir = tempfile::tempdir().unwrap();
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_placemap"))
        .args([
            "serve",
            "--rest-addr",
            "0.0.0.0:0",
            "--grpc-addr",
            "127.0.0.1:0",
        ])
        .arg("--data")
        .arg(dir.path())
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("refusing to listen on 0.0.0.0"), "{err}");
    assert!(err.contains("--insecure"), "{err}");
    // with --insecure it starts (and stops on SIGTERM)
    let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_placemap"))
        .args([
            "serve",
            "--insecure",
            "--rest-addr",
            "0.0.0.0:0",
            "--grpc-addr",
            "127.0.0.1:0",
        ])
        .arg("--data")
        .arg(dir.path().join("b"))
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    use std::io::BufRead;
    let mut lines = std::io::BufReader::new(child.stdout.take().unwrap()).lines();
    let first = lines.next().unwrap().unwrap();
    assert!(
        first.starts_with("placemap REST on http://0.0.0.0:"),
        "{first}"
    );
    // SAFETY: signalling our own child
    unsafe {
        libc::kill(child.id() as i32, libc::SIGTERM);
    }
    assert!(child.wait().unwrap().success());
}
