//! A real `placemap serve` on ephemeral loopback ports, and a minimal
//! HTTP/1.1 client, for the transport tests.

use std::io::{Read, Write};
use std::net::{SocketAddr, TcpStream};
use std::path::Path;
use std::time::Duration;

use placemap::server::grpc::pb;

/// The server binary, running; killed on drop, unless stopped by SIGTERM.
pub struct Server {
    inner: placemap::server::loadtest::Spawned,
    pub rest: SocketAddr,
    pub grpc: SocketAddr,
}

impl Server {
    /// Starts on `data` with extra `PLACEMAP_*` settings; returns once both
    /// transports listen (the binary prints their addresses).
    pub fn start(data: &Path, env: &[(&str, &str)]) -> Server {
        let mut env: Vec<(String, String)> = env
            .iter()
            .map(|(k, v)| (k.to_string(), v.to_string()))
            .collect();
        env.push(("RUST_LOG".into(), "warn".into()));
        let exe = Path::new(env!("CARGO_BIN_EXE_placemap"));
        let s = placemap::server::loadtest::spawn(exe, data, &env).unwrap();
        Server {
            rest: s.rest.parse().unwrap(),
            grpc: s.grpc.parse().unwrap(),
            inner: s,
        }
    }

    pub async fn grpc(&self) -> placemap::client::Client {
        self.grpc_with_key(None).await
    }

    pub async fn grpc_with_key(&self, key: Option<&str>) -> placemap::client::Client {
        let mut remote = placemap::client::Remote::new(self.grpc.to_string());
        remote.api_key = key.map(String::from);
        placemap::client::connect(&remote).await.unwrap()
    }

    pub fn http(&self, method: &str, path: &str, content_type: Option<&str>, body: &[u8]) -> Http {
        http(self.rest, method, path, content_type, body)
    }

    /// SIGTERM, then waits: the graceful path a deployment takes.
    pub fn stop(mut self) {
        self.terminate();
    }

    fn terminate(&mut self) {
        let child = &mut self.inner.child;
        // SAFETY: signalling our own child by its pid
        unsafe {
            libc::kill(child.id() as i32, libc::SIGTERM);
        }
        for _ in 0..200 {
            if let Ok(Some(status)) = child.try_wait() {
                assert!(status.success(), "the server exited with {status}");
                return;
            }
            std::thread::sleep(Duration::from_millis(50));
        }
        panic!("the server did not stop within 10 s of SIGTERM");
    }
}

/// An HTTP response.
#[derive(Debug)]
pub struct Http {
    pub status: u16,
    pub content_type: String,
    /// The whole head, for other headers.
    pub head: String,
    pub body: Vec<u8>,
}

impl Http {
    pub fn json(&self) -> serde_json::Value {
        serde_json::from_slice(&self.body)
            .unwrap_or_else(|e| panic!("{e}: {}", String::from_utf8_lossy(&self.body)))
    }
}

/// One request on its own connection (`Connection: close`), read to EOF.
pub fn http(
    addr: SocketAddr,
    method: &str,
    path: &str,
    content_type: Option<&str>,
    body: &[u8],
) -> Http {
    http_with_key(addr, method, path, None, content_type, body)
}

/// As [`http`], with `Authorization: Bearer KEY`.
pub fn http_with_key(
    addr: SocketAddr,
    method: &str,
    path: &str,
    key: Option<&str>,
    content_type: Option<&str>,
    body: &[u8],
) -> Http {
    let mut s = TcpStream::connect(addr).unwrap();
    s.set_read_timeout(Some(Duration::from_secs(120))).unwrap();
    let mut head = format!(
        "{method} {path} HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\nContent-Length: {}\r\n",
        body.len()
    );
    if let Some(ct) = content_type {
        head.push_str(&format!("Content-Type: {ct}\r\n"));
    }
    if let Some(k) = key {
        head.push_str(&format!("Authorization: Bearer {k}\r\n"));
    }
    head.push_str("\r\n");
    s.write_all(head.as_bytes()).unwrap();
    // a server may answer (413) and close before reading a big body
    let _ = s.write_all(body);
    let mut raw = Vec::new();
    let _ = s.read_to_end(&mut raw);
    let split = raw
        .windows(4)
        .position(|w| w == b"\r\n\r\n")
        .unwrap_or_else(|| panic!("no HTTP head in {:?}", String::from_utf8_lossy(&raw)));
    let head = String::from_utf8_lossy(&raw[..split]).to_string();
    let mut rest = raw[split + 4..].to_vec();
    let status: u16 = head.split_whitespace().nth(1).unwrap().parse().unwrap();
    let header = |name: &str| {
        head.lines()
            .find_map(|l| {
                let (k, v) = l.split_once(':')?;
                k.eq_ignore_ascii_case(name).then(|| v.trim().to_string())
            })
            .unwrap_or_default()
    };
    if header("transfer-encoding").eq_ignore_ascii_case("chunked") {
        rest = dechunk(&rest);
    }
    Http {
        status,
        content_type: header("content-type"),
        head,
        body: rest,
    }
}

fn dechunk(mut b: &[u8]) -> Vec<u8> {
    let mut out = Vec::new();
    loop {
        let Some(eol) = b.windows(2).position(|w| w == b"\r\n") else {
            return out;
        };
        let n = usize::from_str_radix(String::from_utf8_lossy(&b[..eol]).trim(), 16).unwrap_or(0);
        if n == 0 {
            return out;
        }
        out.extend_from_slice(&b[eol + 2..eol + 2 + n]);
        b = &b[eol + 4 + n..];
    }
}

/// A cloud as KITTI `.bin` bytes, as a client would send a file.
pub fn kitti_bytes(cloud: &placemap::PointCloud) -> Vec<u8> {
    placemap::io::kitti_bin_bytes(cloud)
}

pub fn scan(bytes: Vec<u8>) -> Option<pb::Scan> {
    Some(pb::Scan {
        data: bytes,
        format: String::new(),
    })
}

pub fn pose(p: &placemap::pose::Pose) -> Option<pb::Pose> {
    Some(pb::Pose {
        m: p.to_kitti().to_vec(),
    })
}

/// KITTI's 12 numbers as a query parameter.
pub fn pose_param(p: &placemap::pose::Pose) -> String {
    p.to_kitti().map(|v| v.to_string()).join(",")
}
