//! A real `placemap serve` on ephemeral loopback ports, and a minimal
//! HTTP/1.1 client, for the transport tests.

use std::net::SocketAddr;
use std::path::Path;
use std::time::Duration;

use placemap::server::grpc::pb;

/// The server binary, running; killed on drop, unless stopped by SIGTERM.
pub struct Server {
    inner: placemap::bench::load::Spawned,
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
        let s = placemap::bench::load::spawn(exe, data, &env).unwrap();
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

    /// A POST of a scan's bytes (a keyframe, a query, a relocalization).
    pub fn post_scan(&self, path: &str, scan: &[u8]) -> Http {
        self.http("POST", path, Some("application/octet-stream"), scan)
    }

    /// One unlabelled value from `/metrics`.
    pub fn metric(&self, name: &str) -> f64 {
        let text = String::from_utf8(self.http("GET", "/metrics", None, b"").body).unwrap();
        text.lines()
            .find_map(|l| l.strip_prefix(&format!("{name} ")))
            .unwrap_or_else(|| panic!("{name} not in /metrics"))
            .parse()
            .unwrap()
    }

    pub fn pid(&self) -> u32 {
        self.inner.child.id()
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

pub use placemap::server::http1::Http;

/// Runs `placemap serve` on `data` and ephemeral ports with these
/// variables, expecting it to refuse to start: returns what it said on
/// stderr. Panics if it starts serving instead.
pub fn serve_refuses(data: &Path, env: &[(&str, &str)]) -> String {
    let mut cmd = std::process::Command::new(env!("CARGO_BIN_EXE_placemap"));
    cmd.args([
        "serve",
        "--rest-addr",
        "127.0.0.1:0",
        "--grpc-addr",
        "127.0.0.1:0",
    ])
    .arg("--data")
    .arg(data)
    .env("RUST_LOG", "off");
    for (k, v) in env {
        cmd.env(k, v);
    }
    let mut child = cmd
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    // a server that starts after all would wait for a signal forever
    for _ in 0..600 {
        if let Some(status) = child.try_wait().unwrap() {
            assert!(!status.success(), "the server exited 0");
            let mut said = String::new();
            use std::io::Read;
            let _ = child.stderr.take().unwrap().read_to_string(&mut said);
            return said;
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    let _ = child.kill();
    panic!("the server started instead of refusing to");
}

/// One request on its own connection; panics if the server is not there.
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
    let send = placemap::server::http1::Send {
        content_type,
        key,
        body,
        tls: None,
    };
    placemap::server::http1::request(addr, method, path, send).unwrap()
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
