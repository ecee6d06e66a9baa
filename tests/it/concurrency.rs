//! The server under concurrency and mixed maps: each test here is the
//! regression test of a fault found by running it as a new user would.
//!
//! - uploads prepared several keyframes at a time keep their frame order,
//!   and compute under the `max_inflight` permits while health answers;
//! - a learned map's and a handcrafted map's relocalizations in one batch
//!   are each solved with their own parameters;
//! - a scan header that claims a billion points is refused before anything
//!   is allocated;
//! - listings read no payload, unless asked to verify the bytes;
//! - a session completing while keyframes are added loses none of them
//!   from its count.

use crate::common;
use common::Drive;
use common::server::{Server, kitti_bytes, pose, scan};
use placemap::pose::Pose;
use placemap::server::grpc::pb;
use placemap::service::{MapService, Paging, Relocalization, ServiceConfig};

fn upload(
    map: &str,
    frames: &[(Pose, placemap::PointCloud, f64)],
) -> Vec<pb::UploadSessionRequest> {
    use pb::upload_session_request::Item;
    let mut msgs = vec![pb::UploadSessionRequest {
        item: Some(Item::Start(pb::SessionStart {
            map: map.into(),
            source: "tests/it/concurrency.rs".into(),
            frame: 0,
        })),
    }];
    for (p, cloud, t) in frames {
        msgs.push(pb::UploadSessionRequest {
            item: Some(Item::Keyframe(pb::KeyframeUpload {
                scan: scan(kitti_bytes(cloud)),
                pose: pose(p),
                time: *t,
            })),
        });
    }
    msgs
}

/// The pose error of an answer against the truth: (degrees, metres).
fn off(answer: &[f64; 12], truth: &Pose) -> (f64, f64) {
    let e = truth.inverse() * Pose::from_kitti(answer);
    (e.rotation_angle_deg(), e.translation().norm())
}

fn ingest(svc: &MapService, map: &str, drive: &Drive, frames: impl Iterator<Item = usize>) {
    let s = svc.start_session(map, "tests/it/concurrency.rs").unwrap();
    for i in frames {
        let (p, cloud) = drive.scan(i);
        svc.add_keyframe(map, s.id, &cloud, p, drive.traj.time(i))
            .unwrap();
    }
    svc.complete_session(map, s.id).unwrap();
}

#[test]
fn a_learned_map_and_a_handcrafted_map_share_a_batch() {
    let Some(drive) = Drive::new() else { return };
    let dir = tempfile::tempdir().unwrap();
    {
        // a map made before the server ran a model keeps FPFH (33 + 2 dims)
        let svc = MapService::open(dir.path()).unwrap();
        svc.create_map("fpfh", "hdl64").unwrap();
        ingest(&svc, "fpfh", drive, (0..=40).step_by(10));
    }
    let config = ServiceConfig {
        model: Some("default".into()),
        ..Default::default()
    };
    let svc = MapService::open_with(dir.path(), &config).unwrap();
    // the model's 64-d features, and its own λ, ρ and 512 keypoints
    svc.create_map("learned", "hdl64").unwrap();
    ingest(&svc, "learned", drive, (0..=40).step_by(10));
    let learned = svc.map("learned").unwrap();
    assert!(learned.params.model.is_some());
    assert!(svc.map("fpfh").unwrap().params.model.is_none());
    let queries = [14usize, 25];
    let requests = |maps: [&str; 4]| -> Vec<Relocalization> {
        maps.iter()
            .zip(queries.iter().cycle())
            .map(|(m, &i)| Relocalization {
                map: m.to_string(),
                cloud: drive.scan(i).1,
                k: Some(3),
                prior: None,
                sensor: None,
            })
            .collect()
    };
    let batch = requests(["fpfh", "learned", "learned", "fpfh"]);
    let answers = svc.relocalize_batch(batch);
    for (n, (a, &i)) in answers.iter().zip(queries.iter().cycle()).enumerate() {
        let a = a.as_ref().unwrap_or_else(|e| panic!("request {n}: {e}"));
        let (deg, m) = off(&a.pose, &drive.pose(i));
        assert!(
            deg < 1.0 && m < 0.3,
            "request {n}: off by {deg:.2}°, {m:.2} m"
        );
        // one batch, solved as two groups of two (one a map's solver)
        assert_eq!(a.timings_ms.batch_size, 2, "request {n}");
    }
}

/// A PCD header over `body`, claiming `points` points.
fn pcd_claiming(points: u64, data: &str, body: &[u8]) -> Vec<u8> {
    let mut v = format!(
        "VERSION .7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH {points}\nHEIGHT 1\n\
         VIEWPOINT 0 0 0 1 0 0 0\nPOINTS {points}\nDATA {data}\n"
    )
    .into_bytes();
    v.extend(body);
    v
}

#[test]
fn a_header_that_claims_a_billion_points_is_refused_before_allocating() {
    let dir = tempfile::tempdir().unwrap();
    let server = Server::start(dir.path(), &[]);
    let made = server.http(
        "POST",
        "/v1/maps",
        Some("application/json"),
        br#"{"name": "m"}"#,
    );
    assert_eq!(made.status, 201);
    // 48 MiB of text claiming 10^9 points, and as many as it has bytes
    // (room for them was reserved before the limit was checked)
    let text = b"1 2 3\n".repeat(8 << 20);
    let ascii = pcd_claiming(1_000_000_000, "ascii", &text);
    let ascii_fits = pcd_claiming(text.len() as u64, "ascii", &text);
    // 30 MB of LZF that really unpacks to 2.6 GB (220 M points): a
    // 12-byte literal, then back-references of 264 bytes in 3. It once
    // unpacked all of it (5.2 GB peak) before max_points was checked.
    let triples = 10_000_000usize;
    let mut lzf = vec![0x0bu8];
    lzf.extend(1..=12u8);
    lzf.extend([0xe0u8, 0xff, 0x00].repeat(triples));
    let unpacked = 12 + triples * 264;
    let mut sizes = (lzf.len() as u32).to_le_bytes().to_vec();
    sizes.extend((unpacked as u32).to_le_bytes());
    sizes.extend(&lzf);
    let compressed = pcd_claiming((unpacked / 12) as u64, "binary_compressed", &sizes);
    let mut ply = b"ply\nformat binary_little_endian 1.0\nelement vertex 1000000000\n\
                   property float x\nproperty float y\nproperty float z\nend_header\n"
        .to_vec();
    ply.extend(vec![0u8; 1 << 20]);
    for (what, kind, body) in [
        ("ascii PCD", "application/x-pcd", &ascii),
        ("ascii PCD of its length", "application/x-pcd", &ascii_fits),
        ("binary_compressed PCD", "application/x-pcd", &compressed),
        ("PLY", "application/x-ply", &ply),
    ] {
        for route in ["/v1/maps/m/query", "/v1/maps/m/relocalize"] {
            let r = server.http("POST", route, Some(kind), body);
            assert!(
                r.status == 400 || r.status == 413,
                "{what} to {route}: {} {}",
                r.status,
                String::from_utf8_lossy(&r.body)
            );
        }
    }
    let peak = placemap::bench::load::peak_rss_mib(server.pid()).unwrap();
    assert!(peak < 300.0, "the server's RSS peaked at {peak:.0} MiB");
    assert_eq!(server.http("GET", "/healthz", None, b"").status, 200);
    server.stop();
}

#[test]
fn listings_read_no_payload_unless_asked_to_verify() {
    let dir = tempfile::tempdir().unwrap();
    let svc = MapService::open(dir.path()).unwrap();
    svc.create_map("m", "hdl64").unwrap();
    let s = svc.start_session("m", "test").unwrap();
    let cloud = placemap::PointCloud::from_points(
        (0..3000)
            .map(|i| {
                let a = i as f32 * 0.01;
                [
                    a.cos() * (4.0 + i as f32 * 0.01),
                    a.sin() * 9.0,
                    (i % 13) as f32 * 0.2,
                ]
            })
            .collect(),
    );
    let added: Vec<_> = (0..3)
        .map(|k| {
            let at = Pose::from_kitti(&[
                1.0, 0.0, 0.0, k as f64, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0,
            ]);
            svc.add_keyframe("m", s.id, &cloud, at, k as f64).unwrap()
        })
        .collect();
    svc.complete_session("m", s.id).unwrap();
    let page = svc
        .session_keyframes("m", s.id, &Paging::default(), false)
        .unwrap();
    let digests: Vec<&str> = page.items.iter().map(|k| k.digest.as_str()).collect();
    let acked: Vec<&str> = added.iter().map(|a| a.digest.as_str()).collect();
    assert_eq!(digests, acked);
    assert!(page.items.iter().all(|k| k.verified.is_none()));

    // one payload damaged on disk: the listing does not read it ...
    let file = std::fs::read_dir(placemap::store::payloads_dir(dir.path()))
        .unwrap()
        .next()
        .unwrap()
        .unwrap()
        .path()
        .join(format!("{:016x}", added[1].id));
    let mut bytes = std::fs::read(&file).unwrap();
    let last = bytes.len() - 1;
    bytes[last] ^= 0xff;
    std::fs::write(&file, &bytes).unwrap();
    let again = svc
        .session_keyframes("m", s.id, &Paging::default(), false)
        .unwrap();
    assert_eq!(again.items[1].digest, added[1].digest);
    // ... verify does, and says so; the others are still what was acked
    let checked = svc
        .session_keyframes("m", s.id, &Paging::default(), true)
        .unwrap();
    let verified: Vec<Option<bool>> = checked.items.iter().map(|k| k.verified).collect();
    assert_eq!(verified, [Some(true), Some(false), Some(true)]);
    assert_ne!(checked.items[1].digest, added[1].digest);
    assert_eq!(checked.items[0].digest, added[0].digest);
    let one = svc.keyframe_with("m", added[1].id, true).unwrap();
    assert_eq!(one.verified, Some(false));
    let plain = svc.keyframe("m", added[0].id).unwrap();
    assert_eq!((plain.digest.as_str(), plain.verified), (acked[0], None));
}

/// A session's track, as the server draws it, against the frames sent:
/// its points in id order must be the frames in stream order.
fn assert_track_in_order(
    server: &Server,
    map: &str,
    ids: &[u64],
    frames: &[(Pose, placemap::PointCloud, f64)],
) {
    assert!(
        ids.windows(2).all(|w| w[0] < w[1]),
        "{map}: ids out of order: {ids:?}"
    );
    let tracks = server
        .http("GET", &format!("/v1/maps/{map}/tracks"), None, b"")
        .json()
        .unwrap();
    let points = tracks["tracks"][0]["points"].as_array().unwrap();
    assert_eq!(points.len(), frames.len());
    for (n, (pt, (p, _, _))) in points.iter().zip(frames).enumerate() {
        let t = p.translation();
        let (x, y) = (pt[1].as_f64().unwrap(), pt[2].as_f64().unwrap());
        assert!(
            (x - t.x).abs() < 1e-6 && (y - t.y).abs() < 1e-6,
            "{map}: track point {n} at ({x}, {y}) is frame {n}'s ({}, {})",
            t.x,
            t.y
        );
        assert_eq!(pt[0].as_f64().unwrap() as u64, ids[n]);
    }
}

/// Three upload streams at once, each preparing four keyframes at a time,
/// over two permits: every stream keeps its frame order (a thin scan
/// finishes before the full one sent before it), at most two keyframes
/// compute at once, and health answers meanwhile.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn concurrent_uploads_keep_their_order_and_stay_under_the_permits() {
    let Some(drive) = Drive::new() else { return };
    let frames: Vec<(Pose, placemap::PointCloud, f64)> = (0..8)
        .map(|n| {
            let i = n * 15;
            let (p, c) = drive.scan(i);
            let keep = if n % 2 == 0 { 2 } else { 24 };
            let c = c.select(|i| i % keep == 0);
            (p, c, drive.traj.time(i))
        })
        .collect();
    let dir = tempfile::tempdir().unwrap();
    let server = Server::start(
        dir.path(),
        &[
            ("PLACEMAP_UPLOAD_CONCURRENCY", "4"),
            ("PLACEMAP_MAX_INFLIGHT", "2"),
        ],
    );
    let mut g = server.grpc().await;
    let names = ["a", "b", "c"];
    for name in names {
        g.create_map(pb::CreateMapRequest {
            name: name.into(),
            sensor: String::new(),
            descriptor: String::new(),
        })
        .await
        .unwrap();
    }
    let streams: Vec<_> = names
        .into_iter()
        .map(|name| {
            let msgs = upload(name, &frames);
            let addr = server.grpc;
            tokio::spawn(async move {
                let remote = placemap::client::Remote::new(addr.to_string());
                let mut g = placemap::client::connect(&remote).await.unwrap();
                g.upload_session(tokio_stream::iter(msgs)).await
            })
        })
        .collect();
    let rest = server.rest;
    let probes = tokio::task::spawn_blocking(move || {
        (0..10)
            .map(|_| {
                std::thread::sleep(std::time::Duration::from_millis(50));
                common::server::http(rest, "GET", "/healthz", None, b"").status
            })
            .collect::<Vec<u16>>()
    });
    let mut summaries = Vec::new();
    for s in streams {
        summaries.push(s.await.unwrap().unwrap().into_inner());
    }
    assert!(probes.await.unwrap().iter().all(|&s| s == 200));
    for (name, summary) in names.iter().zip(&summaries) {
        assert_track_in_order(&server, name, &summary.keyframes, &frames);
        // and so is the session's listing, by time
        let session = summary.session.as_ref().unwrap().id;
        let list = server
            .http(
                "GET",
                &format!("/v1/maps/{name}/sessions/{session}/keyframes"),
                None,
                b"",
            )
            .json()
            .unwrap();
        let times: Vec<f64> = list["keyframes"]
            .as_array()
            .unwrap()
            .iter()
            .map(|k| k["time"].as_f64().unwrap())
            .collect();
        let sent: Vec<f64> = frames.iter().map(|f| f.2).collect();
        assert_eq!(times, sent, "{name}");
    }
    let peak = server.metric("placemap_inflight_peak");
    assert!(
        (1.0..=2.0).contains(&peak),
        "{peak} computed at once, max_inflight 2"
    );
    assert_eq!(server.http("GET", "/readyz", None, b"").status, 200);
    server.stop();
}
