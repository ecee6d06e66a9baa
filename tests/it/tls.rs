//! TLS on both transports: a self-signed certificate (rcgen) for
//! `localhost` and 127.0.0.1. REST answers HTTPS and refuses plain HTTP;
//! gRPC answers a client that trusts the certificate and fails one that
//! does not; the CLI clients and the health check speak it; a key that
//! does not match its certificate stops the server at start-up. The
//! refused handshakes once killed the server with SIGPIPE (rustls writes
//! with writev, which has no MSG_NOSIGNAL); the test's final graceful stop
//! checks that it lived through them.

use crate::common;

use std::path::Path;

use common::server::{Server, serve_refuses};
use placemap::server::http1::{Send, TlsClient, request};

struct Pki {
    dir: tempfile::TempDir,
    cert_pem: String,
}

impl Pki {
    fn new() -> Pki {
        let dir = tempfile::tempdir().unwrap();
        let made = rcgen::generate_simple_self_signed(vec!["localhost".into(), "127.0.0.1".into()])
            .unwrap();
        let cert_pem = made.cert.pem();
        std::fs::write(dir.path().join("cert.pem"), &cert_pem).unwrap();
        std::fs::write(dir.path().join("key.pem"), made.signing_key.serialize_pem()).unwrap();
        Pki { dir, cert_pem }
    }

    fn path(&self, name: &str) -> String {
        self.dir.path().join(name).display().to_string()
    }
}

fn get(server: &Server, path: &str, tls: Option<&TlsClient>) -> placemap::Result<u16> {
    let send = Send {
        tls,
        ..Default::default()
    };
    request(server.rest, "GET", path, send).map(|r| r.status)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn both_transports_speak_tls_with_the_configured_certificate() {
    let pki = Pki::new();
    let data = tempfile::tempdir().unwrap();
    let (cert, key) = (pki.path("cert.pem"), pki.path("key.pem"));
    let server = Server::start(
        data.path(),
        &[("PLACEMAP_TLS_CERT", &cert), ("PLACEMAP_TLS_KEY", &key)],
    );
    // REST: HTTPS with the certificate trusted, by IP and by name
    for name in ["127.0.0.1", "localhost"] {
        let trusted = TlsClient::trusting(pki.cert_pem.as_bytes(), name).unwrap();
        assert_eq!(get(&server, "/healthz", Some(&trusted)).unwrap(), 200);
        assert_eq!(get(&server, "/v1/maps", Some(&trusted)).unwrap(), 200);
        assert_eq!(get(&server, "/", Some(&trusted)).unwrap(), 200);
    }
    // a name the certificate does not carry fails the handshake
    let wrong = TlsClient::trusting(pki.cert_pem.as_bytes(), "example.org").unwrap();
    assert!(get(&server, "/healthz", Some(&wrong)).is_err());
    // so does a client that trusts another certificate
    let other = rcgen::generate_simple_self_signed(vec!["127.0.0.1".into()]).unwrap();
    let stranger = TlsClient::trusting(other.cert.pem().as_bytes(), "127.0.0.1").unwrap();
    assert!(get(&server, "/healthz", Some(&stranger)).is_err());
    // and plain HTTP gets no answer
    assert!(!matches!(get(&server, "/healthz", None), Ok(200)));

    // gRPC: trusted, untrusted, plain
    let mut remote = placemap::client::Remote::new(server.grpc.to_string());
    remote.tls_ca = Some(cert.clone().into());
    let mut client = placemap::client::connect(&remote).await.unwrap();
    let made = client
        .create_map(placemap::server::grpc::pb::CreateMapRequest {
            name: "over-tls".into(),
            sensor: String::new(),
            descriptor: String::new(),
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(made.name, "over-tls");
    let stranger_ca = pki.dir.path().join("other.pem");
    std::fs::write(&stranger_ca, other.cert.pem()).unwrap();
    remote.tls_ca = Some(stranger_ca);
    let refused = match placemap::client::connect(&remote).await {
        Err(_) => true,
        Ok(mut c) => c
            .list_maps(placemap::server::grpc::pb::ListMapsRequest::default())
            .await
            .is_err(),
    };
    assert!(refused, "a client trusting another certificate got through");
    let plain =
        match placemap::client::connect(&placemap::client::Remote::new(server.grpc.to_string()))
            .await
        {
            Err(_) => true,
            Ok(mut c) => c
                .list_maps(placemap::server::grpc::pb::ListMapsRequest::default())
                .await
                .is_err(),
        };
    assert!(plain, "plain gRPC got an answer from a TLS server");

    // the CLI: a client with --tls-ca, and the health check
    let exe = Path::new(env!("CARGO_BIN_EXE_placemap"));
    let scan = pki.dir.path().join("scan.bin");
    let cloud = placemap::PointCloud::from_points(vec![[1.0, 2.0, 0.5]; 64]);
    placemap::io::write_kitti_bin(&scan, &cloud).unwrap();
    let out = std::process::Command::new(exe)
        .args(["query", "--map", "over-tls", "--json", "--grpc-addr"])
        .arg(server.grpc.to_string())
        .arg("--tls-ca")
        .arg(&cert)
        .arg(&scan)
        .output()
        .unwrap();
    // an empty map: a clean NOT_FOUND-free answer or an error naming the map,
    // but over TLS either way (a TLS failure says "transport")
    let said = String::from_utf8_lossy(&out.stderr);
    assert!(!said.contains("transport error"), "{said}");
    let health = std::process::Command::new(exe)
        .args(["healthcheck", "--rest-addr"])
        .arg(server.rest.to_string())
        .env("PLACEMAP_TLS_CERT", &cert)
        .status()
        .unwrap();
    assert!(health.success());
    let plain_health = std::process::Command::new(exe)
        .args(["healthcheck", "--rest-addr"])
        .arg(server.rest.to_string())
        .env_remove("PLACEMAP_TLS_CERT")
        .status()
        .unwrap();
    assert!(!plain_health.success());
    server.stop();
}

#[test]
fn a_key_that_is_not_the_certificates_stops_the_start() {
    let pki = Pki::new();
    let other = rcgen::generate_simple_self_signed(vec!["localhost".into()]).unwrap();
    std::fs::write(
        pki.dir.path().join("other-key.pem"),
        other.signing_key.serialize_pem(),
    )
    .unwrap();
    let data = tempfile::tempdir().unwrap();
    for (cert, key, says) in [
        (pki.path("cert.pem"), pki.path("other-key.pem"), "tls"),
        (pki.path("cert.pem"), pki.path("missing.pem"), "missing.pem"),
        (pki.path("key.pem"), pki.path("key.pem"), "certificate"),
    ] {
        let said = serve_refuses(
            data.path(),
            &[("PLACEMAP_TLS_CERT", &cert), ("PLACEMAP_TLS_KEY", &key)],
        );
        assert!(said.contains(says), "{cert} {key}: {said}");
    }
    // one file alone is a mistake, not plain TCP
    let said = serve_refuses(data.path(), &[("PLACEMAP_TLS_CERT", &pki.path("cert.pem"))]);
    assert!(said.contains("tls.key"), "{said}");
}
