//! A bare HTTP/1.1 client (one request a connection, read to the end), for
//! the tools that drive a server from outside: the load bench, the crash
//! harness and the tests. Small on purpose: no pooling, no TLS.

use std::io::{Read, Write};
use std::net::{SocketAddr, TcpStream};
use std::time::Duration;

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
}

/// One request on its own connection (`Connection: close`), read to EOF.
pub fn request(addr: SocketAddr, method: &str, path: &str, send: Send<'_>) -> Result<Http> {
    let io = |e: std::io::Error| Error::Unavailable(format!("{method} {path} to {addr}: {e}"));
    let mut s = TcpStream::connect(addr).map_err(io)?;
    s.set_read_timeout(Some(Duration::from_secs(120)))
        .map_err(io)?;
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
    let mut raw = Vec::new();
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
