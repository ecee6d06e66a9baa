//! A bare HTTP/1.1 client (one request a connection, read to the end), for
//! the tools that drive a server from outside: the load bench, the crash
//! harness, the health check and the tests. Small on purpose: no pooling;
//! TLS through rustls's blocking stream when asked.

use std::io::{Read, Write};
use std::net::{SocketAddr, TcpStream};
use std::sync::Arc;
use std::time::Duration;

use rustls::pki_types::ServerName;

use crate::error::{Error, Result};

/// An HTTP response.
#[derive(Debug, Clone)]
pub struct Http {
    pub status: u16,
    pub content_type: String,
    /// The whole head, for other headers.
    pub head: String,
    pub body: Vec<u8>,
}

impl Http {
    /// The body as JSON.
    pub fn json(&self) -> Result<serde_json::Value> {
        serde_json::from_slice(&self.body).map_err(|e| {
            Error::InvalidArgument(format!("{e}: {}", String::from_utf8_lossy(&self.body)))
        })
    }
}

/// What to send.
#[derive(Default, Clone, Copy)]
pub struct Send<'a> {
    pub content_type: Option<&'a str>,
    /// Sent as `Authorization: Bearer KEY`.
    pub key: Option<&'a str>,
    pub body: &'a [u8],
    /// HTTPS, checked as this says; plain HTTP when none.
    pub tls: Option<&'a TlsClient>,
}

/// How an HTTPS request checks the server it reaches.
#[derive(Clone)]
pub struct TlsClient {
    config: Arc<rustls::ClientConfig>,
    name: ServerName<'static>,
}

impl TlsClient {
    /// Trusts the certificates of a PEM file (a CA's, or a self-signed
    /// server's own) for the server `name` (a DNS name or an IP).
    pub fn trusting(ca_pem: &[u8], name: &str) -> Result<TlsClient> {
        use rustls::pki_types::CertificateDer;
        use rustls::pki_types::pem::PemObject;
        let mut roots = rustls::RootCertStore::empty();
        for cert in CertificateDer::pem_slice_iter(ca_pem) {
            let cert = cert.map_err(|e| Error::InvalidArgument(format!("a CA file: {e}")))?;
            roots
                .add(cert)
                .map_err(|e| Error::InvalidArgument(format!("a CA certificate: {e}")))?;
        }
        let config = rustls::ClientConfig::builder_with_provider(super::tls::provider())
            .with_safe_default_protocol_versions()
            .map_err(|e| Error::InvalidArgument(format!("tls: {e}")))?
            .with_root_certificates(roots)
            .with_no_client_auth();
        Ok(TlsClient {
            config: Arc::new(config),
            name: server_name(name)?,
        })
    }

    /// Checks nothing of the certificate: only for `placemap healthcheck`,
    /// which asks its own container's loopback whether the process answers
    /// (the certificate names the service, not 127.0.0.1).
    pub fn unverified() -> TlsClient {
        let provider = super::tls::provider();
        let config = rustls::ClientConfig::builder_with_provider(provider.clone())
            .with_safe_default_protocol_versions()
            .map(|b| {
                b.dangerous()
                    .with_custom_certificate_verifier(Arc::new(AnyCertificate(provider)))
                    .with_no_client_auth()
            });
        TlsClient {
            // ring's provider has every default protocol version
            config: Arc::new(config.unwrap_or_else(|_| unreachable!())),
            name: ServerName::IpAddress(std::net::Ipv4Addr::LOCALHOST.into()),
        }
    }
}

fn server_name(name: &str) -> Result<ServerName<'static>> {
    ServerName::try_from(name.to_string())
        .map_err(|e| Error::InvalidArgument(format!("TLS server name {name:?}: {e}")))
}

/// [`TlsClient::unverified`]'s verifier: signatures are still checked
/// (the handshake needs them), the certificate's identity is not.
#[derive(Debug)]
struct AnyCertificate(Arc<rustls::crypto::CryptoProvider>);

impl rustls::client::danger::ServerCertVerifier for AnyCertificate {
    fn verify_server_cert(
        &self,
        _end_entity: &rustls::pki_types::CertificateDer<'_>,
        _intermediates: &[rustls::pki_types::CertificateDer<'_>],
        _server_name: &ServerName<'_>,
        _ocsp_response: &[u8],
        _now: rustls::pki_types::UnixTime,
    ) -> std::result::Result<rustls::client::danger::ServerCertVerified, rustls::Error> {
        Ok(rustls::client::danger::ServerCertVerified::assertion())
    }

    fn verify_tls12_signature(
        &self,
        message: &[u8],
        cert: &rustls::pki_types::CertificateDer<'_>,
        dss: &rustls::DigitallySignedStruct,
    ) -> std::result::Result<rustls::client::danger::HandshakeSignatureValid, rustls::Error> {
        rustls::crypto::verify_tls12_signature(
            message,
            cert,
            dss,
            &self.0.signature_verification_algorithms,
        )
    }

    fn verify_tls13_signature(
        &self,
        message: &[u8],
        cert: &rustls::pki_types::CertificateDer<'_>,
        dss: &rustls::DigitallySignedStruct,
    ) -> std::result::Result<rustls::client::danger::HandshakeSignatureValid, rustls::Error> {
        rustls::crypto::verify_tls13_signature(
            message,
            cert,
            dss,
            &self.0.signature_verification_algorithms,
        )
    }

    fn supported_verify_schemes(&self) -> Vec<rustls::SignatureScheme> {
        self.0.signature_verification_algorithms.supported_schemes()
    }
}

/// One request on its own connection (`Connection: close`), read to EOF.
pub fn request(addr: SocketAddr, method: &str, path: &str, send: Send<'_>) -> Result<Http> {
    let io = |e: std::io::Error| Error::Unavailable(format!("{method} {path} to {addr}: {e}"));
    let tcp = TcpStream::connect(addr).map_err(io)?;
    tcp.set_read_timeout(Some(Duration::from_secs(120)))
        .map_err(io)?;
    let mut s: Box<dyn ReadWrite> = match send.tls {
        None => Box::new(tcp),
        Some(t) => {
            let conn = rustls::ClientConnection::new(t.config.clone(), t.name.clone())
                .map_err(|e| Error::Unavailable(format!("{method} {path} to {addr}: TLS: {e}")))?;
            Box::new(rustls::StreamOwned::new(conn, tcp))
        }
    };
    let mut head = format!(
        "{method} {path} HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\nContent-Length: {}\r\n",
        send.body.len()
    );
    if let Some(ct) = send.content_type {
        head.push_str(&format!("Content-Type: {ct}\r\n"));
    }
    if let Some(k) = send.key {
        head.push_str(&format!("Authorization: Bearer {k}\r\n"));
    }
    head.push_str("\r\n");
    s.write_all(head.as_bytes()).map_err(io)?;
    // a server may answer (413) and close before reading a big body
    let _ = s.write_all(send.body);
    let _ = s.flush();
    let mut raw = Vec::new();
    // a TLS peer that closes without close_notify ends the read with an
    // error after the whole answer: what was read is the answer
    let _ = s.read_to_end(&mut raw);
    let split = raw
        .windows(4)
        .position(|w| w == b"\r\n\r\n")
        .ok_or_else(|| {
            Error::Unavailable(format!(
                "{method} {path}: no HTTP head in {:?}",
                String::from_utf8_lossy(&raw)
            ))
        })?;
    let head = String::from_utf8_lossy(&raw[..split]).to_string();
    let mut body = raw[split + 4..].to_vec();
    let status: u16 = head
        .split_whitespace()
        .nth(1)
        .and_then(|s| s.parse().ok())
        .ok_or_else(|| Error::Unavailable(format!("{method} {path}: a bad status line")))?;
    let header = |name: &str| {
        head.lines()
            .find_map(|l| {
                let (k, v) = l.split_once(':')?;
                k.eq_ignore_ascii_case(name).then(|| v.trim().to_string())
            })
            .unwrap_or_default()
    };
    if header("transfer-encoding").eq_ignore_ascii_case("chunked") {
        body = dechunk(&body);
    }
    Ok(Http {
        status,
        content_type: header("content-type"),
        head,
        body,
    })
}

trait ReadWrite: Read + Write {}
impl<T: Read + Write> ReadWrite for T {}

fn dechunk(mut b: &[u8]) -> Vec<u8> {
    let mut out = Vec::new();
    loop {
        let Some(eol) = b.windows(2).position(|w| w == b"\r\n") else {
            return out;
        };
        let n = usize::from_str_radix(String::from_utf8_lossy(&b[..eol]).trim(), 16).unwrap_or(0);
        if n == 0 || b.len() < eol + 4 + n {
            return out;
        }
        out.extend_from_slice(&b[eol + 2..eol + 2 + n]);
        b = &b[eol + 4 + n..];
    }
}
