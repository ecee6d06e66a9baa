//! A full disk: writes fail cleanly (REST 507, gRPC RESOURCE_EXHAUSTED)
//! while reads keep working, and the data acknowledged before stays.
//!
//! The first test sets the free-space reserve above what the disk has,
//! which exercises the real statvfs check anywhere. The second fills a
//! real 12 MiB tmpfs, first down to the reserve and then, with the reserve
//! off, into ENOSPC itself; it needs root and `mount` (it skips without).

use crate::common;

use std::path::Path;
use std::time::{Duration, Instant};

use common::server::{Server, kitti_bytes, pose_param, scan};
use placemap::pose::Pose;
use placemap::server::grpc::pb;
use tonic::Code;

fn scan_bytes(data: &Path) -> Vec<u8> {
    let cloud = placemap::io::read_cloud(&data.join("kitti/00/velodyne/000000.bin")).unwrap();
    kitti_bytes(&cloud)
}

fn at(x: f64) -> String {
    pose_param(&Pose::from_kitti(&[
        1.0, 0.0, 0.0, x, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0,
    ]))
}

fn json_post(server: &Server, path: &str, body: &str) -> common::server::Http {
    server.http("POST", path, Some("application/json"), body.as_bytes())
}

fn add(server: &Server, map: &str, session: u64, x: f64, body: &[u8]) -> common::server::Http {
    server.http(
        "POST",
        &format!(
            "/v1/maps/{map}/sessions/{session}/keyframes?pose={}&time={x}",
            at(x)
        ),
        Some("application/octet-stream"),
        body,
    )
}

fn new_session(server: &Server, map: &str) -> u64 {
    let r = json_post(server, &format!("/v1/maps/{map}/sessions"), "{}");
    assert_eq!(r.status, 201, "{}", String::from_utf8_lossy(&r.body));
    r.json().unwrap()["session"].as_u64().unwrap()
}

/// Every read a client makes still answers, with the map's content.
async fn reads_work(server: &Server, map: &str, kf: u64, body: &[u8]) {
    let maps = server.http("GET", "/v1/maps", None, b"");
    assert_eq!(maps.status, 200);
    assert!(String::from_utf8_lossy(&maps.body).contains(map));
    assert_eq!(
        server
            .http("GET", &format!("/v1/maps/{map}/sessions"), None, b"")
            .status,
        200
    );
    let k = server.http("GET", &format!("/v1/maps/{map}/keyframes/{kf}"), None, b"");
    assert_eq!(k.status, 200, "{}", String::from_utf8_lossy(&k.body));
    for op in ["query", "relocalize"] {
        let r = server.http(
            "POST",
            &format!("/v1/maps/{map}/{op}?k=2"),
            Some("application/octet-stream"),
            body,
        );
        assert_eq!(r.status, 200, "{op}: {}", String::from_utf8_lossy(&r.body));
    }
    let mut grpc = server.grpc().await;
    let found = grpc
        .query(pb::QueryRequest {
            map: map.into(),
            scan: scan(body.to_vec()),
            k: 2,
            sensor: String::new(),
        })
        .await
        .unwrap()
        .into_inner();
    assert!(!found.candidates.is_empty());
    assert_eq!(server.http("GET", "/v1/queries", None, b"").status, 200);
    assert_eq!(server.http("GET", "/", None, b"").status, 200);
}

/// Every kind of write is refused with 507 / RESOURCE_EXHAUSTED.
async fn writes_refused(server: &Server, map: &str, session: u64, body: &[u8]) {
    let r = json_post(server, "/v1/maps", r#"{"name": "another"}"#);
    assert_eq!(r.status, 507, "{}", String::from_utf8_lossy(&r.body));
    assert_eq!(r.content_type, "application/problem+json");
    assert!(String::from_utf8_lossy(&r.body).contains("storage full"));
    assert_eq!(
        json_post(server, &format!("/v1/maps/{map}/sessions"), "{}").status,
        507
    );
    assert_eq!(add(server, map, session, 99.0, body).status, 507);
    assert_eq!(
        server
            .http(
                "POST",
                &format!("/v1/maps/{map}/sessions/{session}/complete"),
                None,
                b""
            )
            .status,
        507
    );
    let mut grpc = server.grpc().await;
    let e = grpc
        .create_map(pb::CreateMapRequest {
            name: "another".into(),
            sensor: String::new(),
            descriptor: String::new(),
        })
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::ResourceExhausted, "{e}");
    let upload = placemap::client::Remote::new(server.grpc.to_string());
    let client = placemap::client::connect(&upload).await.unwrap();
    let e = upload_one(client, map, body).await.unwrap_err();
    assert_eq!(e.code(), Code::ResourceExhausted, "{e}");
}

async fn upload_one(
    mut client: placemap::client::Client,
    map: &str,
    body: &[u8],
) -> Result<pb::UploadSummary, tonic::Status> {
    use pb::upload_session_request::Item;
    let msgs = vec![
        pb::UploadSessionRequest {
            item: Some(Item::Start(pb::SessionStart {
                map: map.into(),
                source: "tests/it/disk.rs".into(),
                frame: 0,
            })),
        },
        pb::UploadSessionRequest {
            item: Some(Item::Keyframe(pb::KeyframeUpload {
                scan: scan(body.to_vec()),
                pose: Some(pb::Pose {
                    m: Pose::identity().to_kitti().to_vec(),
                }),
                time: 0.0,
            })),
        },
    ];
    client
        .upload_session(tokio_stream::iter(msgs))
        .await
        .map(|r| r.into_inner())
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn under_the_reserve_writes_get_507_and_reads_go_on() {
    let Some(data) = common::shared_data() else {
        return;
    };
    let body = scan_bytes(&data);
    let dir = tempfile::tempdir().unwrap();
    let (session, kf) = {
        let server = Server::start(dir.path(), &[]);
        assert_eq!(
            json_post(&server, "/v1/maps", r#"{"name": "m"}"#).status,
            201
        );
        let s = new_session(&server, "m");
        let mut kf = 0;
        for x in [0.0, 3.0] {
            let r = add(&server, "m", s, x, &body);
            assert_eq!(r.status, 201);
            kf = r.json().unwrap()["keyframe"].as_u64().unwrap();
        }
        let open = new_session(&server, "m");
        assert_eq!(server.metric("placemap_store_writable"), 1.0);
        let done = server.http(
            "POST",
            &format!("/v1/maps/m/sessions/{s}/complete"),
            None,
            b"",
        );
        assert_eq!(done.status, 200);
        server.stop();
        (open, kf)
    };
    // a reserve of 100 TB: more than this disk has free
    let server = Server::start(dir.path(), &[("PLACEMAP_MIN_FREE_MIB", "100000000")]);
    let before = server.http("GET", "/v1/queries", None, b"").json().unwrap()["queries"]
        .as_array()
        .unwrap()
        .len();
    writes_refused(&server, "m", session, &body).await;
    reads_work(&server, "m", kf, &body).await;
    let ready = server.http("GET", "/readyz", None, b"");
    assert_eq!(ready.status, 200);
    assert!(String::from_utf8_lossy(&ready.body).contains("writes refused"));
    assert_eq!(server.metric("placemap_store_writable"), 0.0);
    assert!(server.metric("placemap_store_free_bytes") > 0.0);
    // the query log pauses with the writes
    let after = server.http("GET", "/v1/queries", None, b"").json().unwrap()["queries"]
        .as_array()
        .unwrap()
        .len();
    assert_eq!(before, after);
    server.stop();
    // with the reserve back, writes go through again
    let server = Server::start(dir.path(), &[]);
    assert_eq!(add(&server, "m", session, 6.0, &body).status, 201);
    server.stop();
}

/// A tmpfs of `mib` MiB, unmounted on drop.
struct Tmpfs(tempfile::TempDir);

impl Tmpfs {
    fn mount(mib: u64) -> Option<Tmpfs> {
        // SAFETY: geteuid has no preconditions
        if unsafe { libc::geteuid() } != 0 {
            eprintln!("skipping: mounting a tmpfs needs root");
            return None;
        }
        let dir = tempfile::tempdir().unwrap();
        let ok = std::process::Command::new("mount")
            .args(["-t", "tmpfs", "-o", &format!("size={mib}m"), "tmpfs"])
            .arg(dir.path())
            .status()
            .is_ok_and(|s| s.success());
        if !ok {
            eprintln!("skipping: mount -t tmpfs failed here");
            return None;
        }
        Some(Tmpfs(dir))
    }
}

impl Tmpfs {
    fn grow(&self, mib: u64) {
        let ok = std::process::Command::new("mount")
            .args(["-o", &format!("remount,size={mib}m")])
            .arg(self.0.path())
            .status()
            .is_ok_and(|s| s.success());
        assert!(ok, "remounting the tmpfs at {mib} MiB");
    }
}

impl Drop for Tmpfs {
    fn drop(&mut self) {
        let _ = std::process::Command::new("umount")
            .arg("-l")
            .arg(self.0.path())
            .status();
    }
}

/// Uploads until refused; returns the acknowledged (id, digest)s and the
/// refusal.
fn fill(server: &Server, session: u64, body: &[u8]) -> (Vec<(u64, String)>, common::server::Http) {
    let mut acked = Vec::new();
    for i in 0..400 {
        let r = add(server, "m", session, i as f64, body);
        if r.status != 201 {
            return (acked, r);
        }
        let j = r.json().unwrap();
        acked.push((
            j["keyframe"].as_u64().unwrap(),
            j["digest"].as_str().unwrap().to_string(),
        ));
    }
    panic!("400 keyframes fitted in a 12 MiB disk");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_really_full_disk_refuses_writes_keeps_reads_and_loses_nothing_acknowledged() {
    let Some(data) = common::shared_data() else {
        return;
    };
    // small enough that a hundred compact keyframes fill it (placed
    // records of 1.4 KB and payloads of some 60 KB since schema 7). At
    // 32 MiB and an 8 MiB reserve it took some 500 uploads and 230 s, the
    // longest test in CI by far
    let Some(disk) = Tmpfs::mount(12) else {
        return;
    };
    let body = scan_bytes(&data);
    let store = disk.0.path().join("store");

    // 1. the reserve (4 MiB) stops the writes before the disk fills
    let server = Server::start(&store, &[("PLACEMAP_MIN_FREE_MIB", "4")]);
    assert_eq!(
        json_post(&server, "/v1/maps", r#"{"name": "m"}"#).status,
        201
    );
    // a small indexed session first, for the reads
    let first = new_session(&server, "m");
    let kf = add(&server, "m", first, 0.0, &body).json().unwrap()["keyframe"]
        .as_u64()
        .unwrap();
    let done = server.http(
        "POST",
        &format!("/v1/maps/m/sessions/{first}/complete"),
        None,
        b"",
    );
    assert_eq!(done.status, 200);
    let s = new_session(&server, "m");
    let (acked, refused) = fill(&server, s, &body);
    assert_eq!(
        refused.status,
        507,
        "{}",
        String::from_utf8_lossy(&refused.body)
    );
    assert!(acked.len() >= 10, "only {} keyframes fitted", acked.len());
    eprintln!("the 4 MiB reserve refused keyframe {}", acked.len() + 1);
    reads_work(&server, "m", kf, &body).await;
    writes_refused(&server, "m", s, &body).await;
    let t = Instant::now();
    server.stop();
    assert!(t.elapsed() < Duration::from_secs(10));

    // 2. no reserve: the writes run into ENOSPC itself
    let server = Server::start(&store, &[("PLACEMAP_MIN_FREE_MIB", "0")]);
    let s2 = new_session(&server, "m");
    let (more, refused) = fill(&server, s2, &body);
    // not a 500, and not a hang: sled is never asked again
    assert_eq!(
        refused.status,
        507,
        "{}",
        String::from_utf8_lossy(&refused.body)
    );
    eprintln!("ENOSPC after {} more keyframes", more.len());
    let t = Instant::now();
    assert_eq!(add(&server, "m", s2, 1.0, &body).status, 507);
    assert!(t.elapsed() < Duration::from_secs(2), "{:?}", t.elapsed());
    assert_eq!(server.metric("placemap_store_writable"), 0.0);
    reads_work(&server, "m", kf, &body).await;
    server.stop();

    // 3. the operator grows the disk; every acknowledged keyframe is
    // there, byte for byte
    disk.grow(32);
    let server = Server::start(&store, &[("PLACEMAP_MIN_FREE_MIB", "4")]);
    for (session, acked) in [(s, &acked), (s2, &more)] {
        let listed = server
            .http(
                "GET",
                &format!("/v1/maps/m/sessions/{session}/keyframes?limit=1000"),
                None,
                b"",
            )
            .json()
            .unwrap();
        let listed: Vec<(u64, String)> = listed["keyframes"]
            .as_array()
            .unwrap()
            .iter()
            .map(|k| {
                (
                    k["id"].as_u64().unwrap(),
                    k["digest"].as_str().unwrap().to_string(),
                )
            })
            .collect();
        for a in acked.iter() {
            assert!(listed.contains(a), "acknowledged {a:?} is missing");
        }
    }
    assert_eq!(server.http("GET", "/v1/maps/m", None, b"").status, 200);
    // and, with room again, writes
    assert!(new_session(&server, "m") > s2);
    server.stop();
}
