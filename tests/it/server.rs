//! The real server binary over its real transports, on ephemeral loopback
//! ports with a temp store: a simulated KITTI 00 session uploaded over
//! gRPC, queried over REST and gRPC with the same answer, a scan from the
//! loop's revisit relocalized against the ground truth, a restart; then
//! every kind of bad input, each with its status while the server keeps
//! serving; and the batcher merging concurrent requests.

use crate::common;
use common::Drive;

use common::pose_error;
use common::server::{Server, http, kitti_bytes, pose, pose_param, scan};
use placemap::pose::Pose;
use placemap::server::grpc::pb;
use tonic::Code;

pub fn upload_messages(
    drive: &Drive,
    map: &str,
    frames: &[usize],
) -> Vec<pb::UploadSessionRequest> {
    use pb::upload_session_request::Item;
    let mut msgs = vec![pb::UploadSessionRequest {
        item: Some(Item::Start(pb::SessionStart {
            map: map.into(),
            source: "tests/it/server.rs".into(),
            frame: 0,
        })),
    }];
    for &i in frames {
        let (p, cloud) = drive.scan(i);
        msgs.push(pb::UploadSessionRequest {
            item: Some(Item::Keyframe(pb::KeyframeUpload {
                scan: scan(kitti_bytes(&cloud)),
                pose: pose(&p),
                time: drive.traj.time(i),
            })),
        });
    }
    msgs
}

/// The revisit scan: frame 4491 passes frame 44 again (0.3 m apart).
const REVISIT: usize = 4491;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn upload_query_relocalize_restart() {
    let Some(drive) = Drive::new() else { return };
    let dir = tempfile::tempdir().unwrap();
    let frames: Vec<usize> = (0..=150).step_by(10).collect();
    let (truth, query) = drive.scan(REVISIT);
    let body = kitti_bytes(&query);

    let server = Server::start(dir.path(), &[]);
    let mut g = server.grpc().await;
    g.create_map(pb::CreateMapRequest {
        name: "kitti-00".into(),
        sensor: "hdl64".into(),
        descriptor: String::new(),
    })
    .await
    .unwrap();
    let msgs = upload_messages(drive, "kitti-00", &frames);
    let summary = g
        .upload_session(tokio_stream::iter(msgs))
        .await
        .unwrap()
        .into_inner();
    let session = summary.session.unwrap();
    assert!(session.complete);
    assert_eq!(summary.keyframes.len(), frames.len());
    assert_eq!(session.keyframes, frames.len() as u64);

    // the map, its session and a keyframe, over both transports
    let maps = server.http("GET", "/v1/maps", None, b"").json().unwrap();
    assert_eq!(maps["maps"][0]["name"], "kitti-00");
    assert_eq!(maps["maps"][0]["indexed_keyframes"], frames.len());
    let sessions = server
        .http("GET", "/v1/maps/kitti-00/sessions", None, b"")
        .json()
        .unwrap();
    assert_eq!(sessions["sessions"][0]["complete"], true);
    let kf = g
        .get_keyframe(pb::GetKeyframeRequest {
            map: "kitti-00".into(),
            id: summary.keyframes[3],
            verify: false,
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(kf.session, session.id);
    let (rot, te) = pose_error(&kf.pose.unwrap().m, &drive.pose(frames[3]));
    assert!(rot < 1e-6 && te < 1e-6, "stored pose off by {rot}°, {te} m");
    // the default descriptor, RING: its key is one value an offset frequency
    assert_eq!(kf.ring_key.len(), placemap::descriptor::RING_KEY);
    let rest_kf = server
        .http(
            "GET",
            &format!("/v1/maps/kitti-00/keyframes/{}", summary.keyframes[3]),
            None,
            b"",
        )
        .json()
        .unwrap();
    assert_eq!(rest_kf["keypoints"], kf.keypoints);

    // tracks: the same positions over both transports, thinned alike
    for max in [0u32, 3] {
        let path = if max == 0 {
            "/v1/maps/kitti-00/tracks".to_string()
        } else {
            format!("/v1/maps/kitti-00/tracks?max_points={max}")
        };
        let rest = server.http("GET", &path, None, b"").json().unwrap();
        let grpc = g
            .get_tracks(pb::GetTracksRequest {
                map: "kitti-00".into(),
                max_points: max,
            })
            .await
            .unwrap()
            .into_inner();
        assert_eq!(rest["stride"], grpc.stride);
        assert_eq!(rest["truncated"], grpc.truncated);
        let rest_bounds: Vec<f64> = serde_json::from_value(rest["bounds"].clone()).unwrap();
        assert_eq!(rest_bounds.len(), grpc.bounds.len());
        assert!(
            rest_bounds
                .iter()
                .zip(&grpc.bounds)
                .all(|(a, b)| (a - b).abs() < 1e-9)
        );
        let rest_tracks = rest["tracks"].as_array().unwrap();
        assert_eq!(rest_tracks.len(), grpc.tracks.len());
        for (r, t) in rest_tracks.iter().zip(&grpc.tracks) {
            assert_eq!(r["session"], t.session);
            assert_eq!(r["keyframes"], t.keyframes);
            let pts: Vec<[f64; 4]> = serde_json::from_value(r["points"].clone()).unwrap();
            let g: Vec<[f64; 4]> = t
                .points
                .iter()
                .map(|p| [p.keyframe as f64, p.x, p.y, p.yaw])
                .collect();
            // JSON's decimal parse may differ in the last bit
            assert_eq!(pts.len(), g.len());
            for (a, b) in pts.iter().zip(&g) {
                assert!(
                    a.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-9),
                    "{a:?} {b:?}"
                );
            }
        }
        let drawn: usize = grpc.tracks.iter().map(|t| t.points.len()).sum();
        assert!(max == 0 || drawn <= max as usize, "{drawn}");
    }

    // query: REST and gRPC agree, and find the revisited place
    let rest = server.http(
        "POST",
        "/v1/maps/kitti-00/query?k=3",
        Some("application/octet-stream"),
        &body,
    );
    assert_eq!(rest.status, 200, "{}", String::from_utf8_lossy(&rest.body));
    let rest = rest.json().unwrap();
    let grpc = g
        .query(pb::QueryRequest {
            map: "kitti-00".into(),
            scan: scan(body.clone()),
            k: 3,
            sensor: String::new(),
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(grpc.candidates.len(), 3);
    for (r, c) in rest["candidates"]
        .as_array()
        .unwrap()
        .iter()
        .zip(&grpc.candidates)
    {
        assert_eq!(r["keyframe"], c.keyframe);
        assert!((r["score"].as_f64().unwrap() - c.score).abs() < 1e-9);
    }
    // where the server's time went, by both transports: the stages lie
    // within the whole, the reads within the index, and a RING map's
    // index read its best candidates' exact descriptors
    let t = &rest["timings_ms"];
    let stage = |k: &str| t[k].as_f64().unwrap_or_else(|| panic!("{k} in {t}"));
    assert!(
        stage("read_ms") > 0.0 && stage("read_ms") <= stage("index_ms"),
        "{t}"
    );
    let stages = stage("ground_ms") + stage("describe_ms") + stage("index_ms");
    assert!(stages <= stage("total_ms"), "{t}");
    let t = grpc.timings.as_ref().unwrap();
    assert!(t.read_ms > 0.0 && t.read_ms <= t.index_ms, "{t:?}");
    assert!(
        t.ground_ms + t.describe_ms + t.index_ms <= t.total_ms,
        "{t:?}"
    );
    let near: Vec<u64> = frames
        .iter()
        .zip(&summary.keyframes)
        .filter(|(f, _)| (30..=60).contains(*f))
        .map(|(_, id)| *id)
        .collect();
    assert!(near.contains(&grpc.candidates[0].keyframe), "{grpc:?}");

    // relocalize the revisit: the pose in the map frame, against the truth
    let r = g
        .relocalize(pb::RelocalizeRequest {
            map: "kitti-00".into(),
            scan: scan(body.clone()),
            k: 5,
            prior: None,
            sensor: String::new(),
        })
        .await
        .unwrap()
        .into_inner();
    let (rot, te) = pose_error(&r.pose.clone().unwrap().m, &truth);
    assert!(
        rot < 1.0 && te < 0.3,
        "gRPC relocalization off by {rot:.3}°, {te:.3} m"
    );
    assert!(r.confidence > 0.5, "confidence {}", r.confidence);
    assert!(r.timings.unwrap().total_ms > 0.0);
    let rr = server.http(
        "POST",
        "/v1/maps/kitti-00/relocalize?k=5",
        Some("application/octet-stream"),
        &body,
    );
    assert_eq!(rr.status, 200, "{}", String::from_utf8_lossy(&rr.body));
    let rr = rr.json().unwrap();
    let m: Vec<f64> = serde_json::from_value(rr["pose"].clone()).unwrap();
    let (rot, te) = pose_error(&m, &truth);
    assert!(
        rot < 1.0 && te < 0.3,
        "REST relocalization off by {rot:.3}°, {te:.3} m"
    );
    assert_eq!(rr["keyframe"], r.keyframe);
    for key in ["confidence", "alternatives", "timings_ms"] {
        assert!(rr.get(key).is_some(), "REST relocalize lacks {key}: {rr}");
    }
    // a prior far from the place leaves no candidate; one on it works
    let far = Pose::from_kitti(&[
        1.0, 0.0, 0.0, 5000.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0,
    ]);
    let path = format!(
        "/v1/maps/kitti-00/relocalize?k=3&prior={}",
        pose_param(&far)
    );
    let none = server.http("POST", &path, Some("application/octet-stream"), &body);
    assert_eq!(none.status, 404);
    let with_prior = g
        .relocalize(pb::RelocalizeRequest {
            map: "kitti-00".into(),
            scan: scan(body.clone()),
            k: 3,
            prior: Some(pb::Prior {
                pose: pose(&truth),
                radius: 20.0,
            }),
            sensor: String::new(),
        })
        .await
        .unwrap()
        .into_inner();
    let (rot, te) = pose_error(&with_prior.pose.unwrap().m, &truth);
    assert!(rot < 1.0 && te < 0.3, "with a prior: {rot:.3}°, {te:.3} m");

    // health, reflection, metrics, query history
    let mut health = tonic_health::pb::health_client::HealthClient::new(
        tonic::transport::Channel::from_shared(format!("http://{}", server.grpc))
            .unwrap()
            .connect()
            .await
            .unwrap(),
    );
    let h = health
        .check(tonic_health::pb::HealthCheckRequest {
            service: "placemap.v1.Placemap".into(),
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(
        h.status(),
        tonic_health::pb::health_check_response::ServingStatus::Serving
    );
    {
        use tonic_reflection::pb::v1::ServerReflectionRequest;
        use tonic_reflection::pb::v1::server_reflection_client::ServerReflectionClient;
        use tonic_reflection::pb::v1::server_reflection_request::MessageRequest;
        use tonic_reflection::pb::v1::server_reflection_response::MessageResponse;
        let channel = tonic::transport::Channel::from_shared(format!("http://{}", server.grpc))
            .unwrap()
            .connect()
            .await
            .unwrap();
        let mut reflection = ServerReflectionClient::new(channel);
        let ask = ServerReflectionRequest {
            host: String::new(),
            message_request: Some(MessageRequest::ListServices(String::new())),
        };
        let mut answers = reflection
            .server_reflection_info(tokio_stream::iter([ask]))
            .await
            .unwrap()
            .into_inner();
        let first = answers.message().await.unwrap().unwrap();
        let Some(MessageResponse::ListServicesResponse(list)) = first.message_response else {
            panic!("reflection answered {first:?}");
        };
        let names: Vec<String> = list.service.into_iter().map(|s| s.name).collect();
        for want in ["placemap.v1.Placemap", "grpc.health.v1.Health"] {
            assert!(names.iter().any(|n| n == want), "{names:?}");
        }
    }
    let metrics = server.http("GET", "/metrics", None, b"");
    let text = String::from_utf8_lossy(&metrics.body);
    assert!(text.contains("placemap_index_keyframes 16"), "{text}");
    assert!(
        text.contains("placemap_relocalize_batch_size_count"),
        "{text}"
    );
    assert!(
        text.contains("transport=\"grpc\",op=\"Relocalize\",status=\"OK\""),
        "{text}"
    );
    assert!(
        text.contains("op=\"POST /v1/maps/{map}/query\",status=\"200\""),
        "{text}"
    );
    let history = server
        .http("GET", "/v1/queries?limit=2", None, b"")
        .json()
        .unwrap();
    assert_eq!(history["queries"].as_array().unwrap().len(), 2);
    assert_eq!(history["queries"][0]["kind"], "relocalize");
    let logged: Vec<f64> = serde_json::from_value(history["queries"][0]["pose"].clone()).unwrap();
    let (rot, te) = pose_error(&logged, &truth);
    assert!(
        rot < 1.0 && te < 0.3,
        "the logged pose is off by {rot:.3}°, {te:.3} m"
    );
    assert!(history["next_cursor"].is_string());

    // restart: SIGTERM drains and flushes; everything is back
    server.stop();
    let server = Server::start(dir.path(), &[]);
    let mut g = server.grpc().await;
    let maps = g
        .list_maps(pb::ListMapsRequest::default())
        .await
        .unwrap()
        .into_inner();
    assert_eq!(maps.maps.len(), 1);
    assert_eq!(maps.maps[0].indexed_keyframes, frames.len() as u64);
    let again = g
        .query(pb::QueryRequest {
            map: "kitti-00".into(),
            scan: scan(body.clone()),
            k: 3,
            sensor: String::new(),
        })
        .await
        .unwrap()
        .into_inner();
    // the same answer, but for how long it took
    let untimed = |r: &pb::QueryResponse| pb::QueryResponse {
        timings: None,
        ..r.clone()
    };
    assert_eq!(
        untimed(&again),
        untimed(&grpc),
        "the answer changed across a restart"
    );
    server.stop();
}

/// A map with a few keyframes, over REST alone.
pub fn small_map(server: &Server, drive: &Drive, name: &str) -> (Vec<u8>, Pose) {
    let made = server.http(
        "POST",
        "/v1/maps",
        Some("application/json"),
        format!(r#"{{"name": "{name}", "sensor": "hdl64"}}"#).as_bytes(),
    );
    assert_eq!(made.status, 201, "{}", String::from_utf8_lossy(&made.body));
    let s = server
        .http("POST", &format!("/v1/maps/{name}/sessions"), None, b"")
        .json()
        .unwrap()["session"]
        .as_u64()
        .unwrap();
    for i in [0, 10, 20] {
        let (p, cloud) = drive.scan(i);
        let path = format!(
            "/v1/maps/{name}/sessions/{s}/keyframes?pose={}&time={}",
            pose_param(&p),
            drive.traj.time(i)
        );
        let r = server.http(
            "POST",
            &path,
            Some("application/octet-stream"),
            &kitti_bytes(&cloud),
        );
        assert_eq!(r.status, 201, "{}", String::from_utf8_lossy(&r.body));
    }
    let done = server.http(
        "POST",
        &format!("/v1/maps/{name}/sessions/{s}/complete"),
        None,
        b"",
    );
    assert_eq!(done.status, 200);
    let (p, q) = drive.scan(12);
    (kitti_bytes(&q), p)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_input_gets_its_status_and_the_server_keeps_serving() {
    let Some(drive) = Drive::new() else { return };
    let dir = tempfile::tempdir().unwrap();
    // a 4 MiB limit, so that an oversized message is cheap to make
    let server = Server::start(dir.path(), &[("PLACEMAP_MAX_MESSAGE_BYTES", "4194304")]);
    let (good, _) = small_map(&server, drive, "m");
    let mut g = server.grpc().await;
    let query =
        |body: &[u8], ct: Option<&str>, path: &str| http(server.rest, "POST", path, ct, body);
    let bin = Some("application/octet-stream");
    let problem = |r: &common::server::Http, status: u16, what: &str| {
        assert_eq!(
            r.status,
            status,
            "{what}: {}",
            String::from_utf8_lossy(&r.body)
        );
        assert_eq!(r.content_type, "application/problem+json", "{what}");
        let doc = r.json().unwrap();
        assert_eq!(doc["status"], status, "{what}");
        assert!(!doc["detail"].as_str().unwrap().is_empty(), "{what}");
    };
    let mut nan = good.clone();
    nan[..4].copy_from_slice(&f32::NAN.to_le_bytes());
    let truncated = &good[..good.len() - 7];
    let big = vec![0u8; 5 << 20];
    // REST
    problem(&query(b"", bin, "/v1/maps/m/query"), 400, "empty scan");
    problem(&query(&nan, bin, "/v1/maps/m/query"), 400, "NaN point");
    problem(
        &query(truncated, bin, "/v1/maps/m/query"),
        400,
        "truncated body",
    );
    problem(
        &query(&good, Some("text/plain"), "/v1/maps/m/query"),
        415,
        "content type",
    );
    problem(
        &query(&good, bin, "/v1/maps/nope/query"),
        404,
        "unknown map",
    );
    problem(&query(&good, bin, "/v1/maps/m/query?k=0"), 400, "k = 0");
    problem(
        &query(&good, bin, "/v1/maps/m/query?k=10000"),
        400,
        "k = 10000",
    );
    problem(
        &query(&good, bin, "/v1/maps/m/query?k=lots"),
        400,
        "k = lots",
    );
    problem(
        &query(&good, bin, "/v1/maps/m/relocalize?k=0"),
        400,
        "relocalize k = 0",
    );
    problem(
        &query(&good, bin, "/v1/maps/nope/relocalize"),
        404,
        "relocalize unknown map",
    );
    let oversized = query(&big, bin, "/v1/maps/m/query");
    assert_eq!(oversized.status, 413, "oversized body");
    let dup = server.http(
        "POST",
        "/v1/maps",
        Some("application/json"),
        br#"{"name": "m"}"#,
    );
    problem(&dup, 409, "duplicate map");
    let junk = server.http("POST", "/v1/maps", Some("application/json"), b"{");
    problem(&junk, 400, "bad JSON");
    let no_pose = server.http("POST", "/v1/maps/m/sessions/1/keyframes", bin, &good);
    problem(&no_pose, 400, "keyframe without a pose");
    let bad_page = server.http("GET", "/v1/maps?limit=0", None, b"");
    problem(&bad_page, 400, "limit = 0");
    // a rotation block of zeros once hung a thread in nalgebra's projection
    let zeros = "0,0,0,0,0,0,0,0,0,0,0,0";
    let zero_prior = query(&good, bin, &format!("/v1/maps/m/relocalize?prior={zeros}"));
    problem(&zero_prior, 400, "a prior that is no rotation");
    let zero_pose = server.http(
        "POST",
        &format!("/v1/maps/m/sessions/1/keyframes?pose={zeros}"),
        bin,
        &good,
    );
    problem(&zero_pose, 400, "a keyframe pose that is no rotation");

    // gRPC
    let code = |r: Result<tonic::Response<pb::QueryResponse>, tonic::Status>| {
        r.map(|_| ()).unwrap_err().code()
    };
    let q = |data: Vec<u8>, format: &str, map: &str, k: u32| pb::QueryRequest {
        map: map.into(),
        scan: Some(pb::Scan {
            data,
            format: format.into(),
        }),
        k,
        sensor: String::new(),
    };
    assert_eq!(
        code(g.query(q(vec![], "", "m", 3)).await),
        Code::InvalidArgument
    );
    assert_eq!(
        code(g.query(q(nan.clone(), "", "m", 3)).await),
        Code::InvalidArgument
    );
    assert_eq!(
        code(g.query(q(truncated.to_vec(), "", "m", 3)).await),
        Code::InvalidArgument
    );
    assert_eq!(
        code(g.query(q(good.clone(), "xyz", "m", 3)).await),
        Code::InvalidArgument
    );
    assert_eq!(
        code(g.query(q(good.clone(), "", "nope", 3)).await),
        Code::NotFound
    );
    assert_eq!(
        code(g.query(q(good.clone(), "", "m", 10_000)).await),
        Code::InvalidArgument
    );
    assert_eq!(
        code(g.query(q(big.clone(), "", "m", 3)).await),
        Code::ResourceExhausted
    );
    let dup = g
        .create_map(pb::CreateMapRequest {
            name: "m".into(),
            sensor: String::new(),
            descriptor: String::new(),
        })
        .await;
    assert_eq!(dup.unwrap_err().code(), Code::AlreadyExists);
    let no_map = g
        .relocalize(pb::RelocalizeRequest {
            map: "nope".into(),
            scan: scan(good.clone()),
            k: 3,
            prior: None,
            sensor: String::new(),
        })
        .await;
    assert_eq!(no_map.unwrap_err().code(), Code::NotFound);
    // a client deadline shorter than the work is honoured
    let mut req = tonic::Request::new(pb::RelocalizeRequest {
        map: "m".into(),
        scan: scan(good.clone()),
        k: 3,
        prior: None,
        sensor: String::new(),
    });
    req.set_timeout(std::time::Duration::from_millis(1));
    let late = g.relocalize(req).await.unwrap_err();
    assert!(
        matches!(late.code(), Code::DeadlineExceeded | Code::Cancelled),
        "{late:?}"
    );

    // a broken upload: the bad keyframe fails the stream and the session
    // stays incomplete, its good keyframes stored but never indexed
    let mut msgs = upload_messages(drive, "m", &[30, 40]);
    msgs.push(pb::UploadSessionRequest {
        item: Some(pb::upload_session_request::Item::Keyframe(
            pb::KeyframeUpload {
                scan: scan(nan.clone()),
                pose: pose(&Pose::identity()),
                time: 0.0,
            },
        )),
    });
    let broken = g.upload_session(tokio_stream::iter(msgs)).await;
    assert_eq!(broken.unwrap_err().code(), Code::InvalidArgument);
    let zero_prior = g
        .relocalize(pb::RelocalizeRequest {
            map: "m".into(),
            scan: scan(good.clone()),
            k: 3,
            prior: Some(pb::Prior {
                pose: Some(pb::Pose { m: vec![0.0; 12] }),
                radius: 0.0,
            }),
            sensor: String::new(),
        })
        .await
        .unwrap_err();
    assert_eq!(zero_prior.code(), Code::InvalidArgument, "{zero_prior:?}");
    assert!(zero_prior.message().contains("not a rotation"));
    let sessions = g
        .list_sessions(pb::ListSessionsRequest {
            map: "m".into(),
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(sessions.sessions.len(), 2);
    assert!(sessions.sessions[0].complete);
    assert!(!sessions.sessions[1].complete);
    let map = g
        .get_map(pb::GetMapRequest { name: "m".into() })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(map.indexed_keyframes, 3);
    let first_not_start = g
        .upload_session(tokio_stream::iter(
            upload_messages(drive, "m", &[50]).split_off(1),
        ))
        .await;
    assert_eq!(first_not_start.unwrap_err().code(), Code::InvalidArgument);

    // pages: maps by name, sessions by id
    for name in ["a", "b", "c"] {
        g.create_map(pb::CreateMapRequest {
            name: name.into(),
            sensor: String::new(),
            descriptor: String::new(),
        })
        .await
        .unwrap();
    }
    let mut names = Vec::new();
    let mut cursor = String::new();
    loop {
        let page = g
            .list_maps(pb::ListMapsRequest {
                limit: 2,
                cursor: cursor.clone(),
            })
            .await
            .unwrap()
            .into_inner();
        assert!(page.maps.len() <= 2);
        names.extend(page.maps.into_iter().map(|m| m.name));
        if page.next_cursor.is_empty() {
            break;
        }
        cursor = page.next_cursor;
    }
    assert_eq!(names, ["a", "b", "c", "m"]);
    let p1 = server
        .http("GET", "/v1/maps/m/sessions?limit=1", None, b"")
        .json()
        .unwrap();
    assert_eq!(p1["sessions"].as_array().unwrap().len(), 1);
    let c = p1["next_cursor"].as_str().unwrap().to_string();
    let p2 = server
        .http(
            "GET",
            &format!("/v1/maps/m/sessions?limit=1&cursor={c}"),
            None,
            b"",
        )
        .json()
        .unwrap();
    assert_eq!(p2["sessions"][0]["complete"], false);
    assert!(p2["next_cursor"].is_null());

    // the same scan as PCD by content type, and as PLY in a form
    let tmp = tempfile::tempdir().unwrap();
    let cloud =
        placemap::io::read_kitti_bin_bytes(std::path::Path::new("q"), &good, usize::MAX).unwrap();
    let pcd = tmp.path().join("q.pcd");
    placemap::io::write_pcd(&pcd, &cloud, &[], placemap::io::PcdData::Binary).unwrap();
    let pcd = std::fs::read(pcd).unwrap();
    let by_pcd = query(&pcd, Some("application/x-pcd"), "/v1/maps/m/query?k=2");
    assert_eq!(
        by_pcd.status,
        200,
        "{}",
        String::from_utf8_lossy(&by_pcd.body)
    );
    let ply = tmp.path().join("q.ply");
    placemap::io::write_ply(&ply, &cloud, placemap::io::PlyEncoding::BinaryLittleEndian).unwrap();
    let ply = std::fs::read(ply).unwrap();
    let mut form =
        b"--XyZ\r\nContent-Disposition: form-data; name=\"scan\"; filename=\"q.ply\"\r\n\
                     Content-Type: application/octet-stream\r\n\r\n"
            .to_vec();
    form.extend_from_slice(&ply);
    form.extend_from_slice(b"\r\n--XyZ--\r\n");
    let by_form = query(
        &form,
        Some("multipart/form-data; boundary=XyZ"),
        "/v1/maps/m/query?k=2",
    );
    assert_eq!(
        by_form.status,
        200,
        "{}",
        String::from_utf8_lossy(&by_form.body)
    );
    let ids = |r: &common::server::Http| r.json().unwrap()["candidates"].clone();
    let by_bin = query(&good, bin, "/v1/maps/m/query?k=2");
    assert_eq!(ids(&by_pcd), ids(&by_bin));
    assert_eq!(ids(&by_form), ids(&by_bin));
    let no_part = query(
        b"--XyZ--\r\n",
        Some("multipart/form-data; boundary=XyZ"),
        "/v1/maps/m/query",
    );
    problem(&no_part, 400, "a form without a scan");

    // still serving, health first
    assert_eq!(server.http("GET", "/healthz", None, b"").status, 200);
    let ok = query(&good, bin, "/v1/maps/m/query?k=2");
    assert_eq!(ok.status, 200);
    assert_eq!(
        ok.json().unwrap()["candidates"].as_array().unwrap().len(),
        2
    );
    let del = server.http("DELETE", "/v1/maps/a", None, b"");
    assert_eq!(del.status, 204);
    problem(
        &server.http("GET", "/v1/maps/a", None, b""),
        404,
        "deleted map",
    );
    server.stop();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn concurrent_relocalizations_share_a_batch() {
    let Some(drive) = Drive::new() else { return };
    let dir = tempfile::tempdir().unwrap();
    // a long window, so that the requests surely meet in one batch
    let server = Server::start(
        dir.path(),
        &[
            ("PLACEMAP_BATCH_WINDOW_MS", "300"),
            ("PLACEMAP_BATCH_WORKERS", "1"),
        ],
    );
    let (good, truth) = small_map(&server, drive, "m");
    let g = server.grpc().await;
    let calls = (0..6).map(|_| {
        let mut g = g.clone();
        let body = good.clone();
        tokio::spawn(async move {
            g.relocalize(pb::RelocalizeRequest {
                map: "m".into(),
                scan: scan(body),
                k: 3,
                prior: None,
                sensor: String::new(),
            })
            .await
            .unwrap()
            .into_inner()
        })
    });
    let mut answers = Vec::new();
    for c in calls.collect::<Vec<_>>() {
        answers.push(c.await.unwrap());
    }
    let sizes: Vec<u32> = answers
        .iter()
        .map(|a| a.timings.as_ref().unwrap().batch_size)
        .collect();
    assert!(
        sizes.iter().any(|&s| s > 1),
        "no request shared a batch: {sizes:?}"
    );
    for a in &answers {
        // batched or not, each answer is the request's own
        let (rot, te) = pose_error(&a.pose.as_ref().unwrap().m, &truth);
        assert!(
            rot < 1.0 && te < 0.3,
            "{rot:.3}°, {te:.3} m in a batch of {sizes:?}"
        );
    }
    let metrics = server.http("GET", "/metrics", None, b"");
    let text = String::from_utf8_lossy(&metrics.body).to_string();
    let count: u64 = text
        .lines()
        .find_map(|l| l.strip_prefix("placemap_relocalize_batch_size_count "))
        .unwrap()
        .parse()
        .unwrap();
    assert!(count < 6, "6 requests ran as {count} batches");
    server.stop();
}

#[test]
fn the_cli_clients_ingest_query_and_relocalize() {
    let Some(data) = common::shared_data() else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let ds = dir.path().join("sim");
    let poses = data.join("kitti/poses");
    let run = |args: &[&str]| common::placemap_stdout(args);
    let run_json = |args: &[&str]| common::placemap_json(args);
    run(&[
        "simulate",
        "--trajectory",
        poses.join("00.txt").to_str().unwrap(),
        "--calib",
        poses.join("Tr_00-02.txt").to_str().unwrap(),
        "--out",
        ds.to_str().unwrap(),
        "--frames",
        "0..41",
        "--stride",
        "5",
    ]);
    let server = Server::start(&dir.path().join("store"), &[]);
    let addr = server.grpc.to_string();
    let ingest = run_json(&[
        "ingest",
        ds.to_str().unwrap(),
        "--map",
        "cli",
        "--stride",
        "2",
        "--grpc-addr",
        &addr,
        "--json",
    ]);
    assert_eq!(ingest["keyframes"], 5, "{ingest}");
    assert_eq!(ingest["complete"], true);
    // scan 5 (trajectory frame 25) was skipped by the stride
    let held_out = ds.join("velodyne/000005.bin");
    let q = run_json(&[
        "query",
        held_out.to_str().unwrap(),
        "--map",
        "cli",
        "--k",
        "2",
        "--grpc-addr",
        &addr,
        "--json",
    ]);
    assert_eq!(q["candidates"].as_array().unwrap().len(), 2, "{q}");
    let r = run_json(&[
        "relocalize",
        held_out.to_str().unwrap(),
        "--map",
        "cli",
        "--grpc-addr",
        &addr,
        "--json",
    ]);
    let truth = placemap::Trajectory::read(&ds.join("poses.txt"), None)
        .unwrap()
        .poses[5];
    let m: Vec<f64> = serde_json::from_value(r["pose"].clone()).unwrap();
    let (rot, te) = pose_error(&m, &truth);
    assert!(
        rot < 1.0 && te < 0.3,
        "CLI relocalization off by {rot:.3}°, {te:.3} m: {r}"
    );
    // the container health check
    let rest = server.rest.to_string();
    run(&["healthcheck", "--rest-addr", &rest]);
    let closed = std::process::Command::new(env!("CARGO_BIN_EXE_placemap"))
        .args(["healthcheck", "--rest-addr", "127.0.0.1:1"])
        .output()
        .unwrap();
    assert!(!closed.status.success());
    // and a human reads a table
    let text = run(&[
        "query",
        held_out.to_str().unwrap(),
        "--map",
        "cli",
        "--grpc-addr",
        &addr,
    ]);
    assert!(
        text.contains("keyframe") && text.contains("score"),
        "{text}"
    );
    server.stop();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn limits_answer_with_their_status() {
    let Some(drive) = Drive::new() else { return };
    let dir = tempfile::tempdir().unwrap();
    // points a scan, sessions a map, and the request deadline
    let server = Server::start(
        &dir.path().join("a"),
        &[
            ("PLACEMAP_MAX_POINTS", "50000"),
            ("PLACEMAP_MAX_SESSIONS", "2"),
        ],
    );
    let (_, full) = drive.scan(3);
    assert!(full.len() > 50_000);
    let big = kitti_bytes(&full);
    let small = kitti_bytes(&full.select(|i| i % 4 == 0));
    let made = server.http(
        "POST",
        "/v1/maps",
        Some("application/json"),
        br#"{"name": "m"}"#,
    );
    assert_eq!(made.status, 201);
    let q = |body: &[u8]| {
        server.http(
            "POST",
            "/v1/maps/m/query",
            Some("application/octet-stream"),
            body,
        )
    };
    let r = q(&big);
    assert_eq!(r.status, 400);
    assert!(String::from_utf8_lossy(&r.body).contains("at most 50000"));
    assert_eq!(q(&small).status, 200);
    for _ in 0..2 {
        assert_eq!(
            server.http("POST", "/v1/maps/m/sessions", None, b"").status,
            201
        );
    }
    let third = server.http("POST", "/v1/maps/m/sessions", None, b"");
    assert_eq!(
        third.status,
        429,
        "{}",
        String::from_utf8_lossy(&third.body)
    );
    let mut g = server.grpc().await;
    let start = pb::UploadSessionRequest {
        item: Some(pb::upload_session_request::Item::Start(pb::SessionStart {
            map: "m".into(),
            source: String::new(),
            frame: 0,
        })),
    };
    let refused = g
        .upload_session(tokio_stream::iter([start]))
        .await
        .unwrap_err();
    assert_eq!(refused.code(), Code::ResourceExhausted);
    server.stop();

    // a full relocalization queue: one computing, one waiting, the rest refused
    let server = Server::start(
        &dir.path().join("b"),
        &[
            ("PLACEMAP_BATCH_QUEUE", "1"),
            ("PLACEMAP_BATCH_WORKERS", "1"),
            ("PLACEMAP_BATCH_MAX", "1"),
        ],
    );
    let (good, _) = small_map(&server, drive, "m");
    let g = server.grpc().await;
    let calls: Vec<_> = (0..6)
        .map(|_| {
            let mut g = g.clone();
            let body = good.clone();
            tokio::spawn(async move {
                g.relocalize(pb::RelocalizeRequest {
                    map: "m".into(),
                    scan: scan(body),
                    k: 3,
                    prior: None,
                    sensor: String::new(),
                })
                .await
            })
        })
        .collect();
    let mut codes = Vec::new();
    for c in calls {
        codes.push(match c.await.unwrap() {
            Ok(_) => Code::Ok,
            Err(s) => s.code(),
        });
    }
    assert!(codes.contains(&Code::Ok), "{codes:?}");
    assert!(codes.contains(&Code::ResourceExhausted), "{codes:?}");
    assert!(
        codes
            .iter()
            .all(|c| matches!(c, Code::Ok | Code::ResourceExhausted)),
        "{codes:?}"
    );
    server.stop();

    // a server deadline shorter than the batch window: the request waits
    // in the window past its deadline, whatever the machine's speed
    let server = Server::start(
        &dir.path().join("c"),
        &[
            ("PLACEMAP_REQUEST_TIMEOUT_MS", "1500"),
            ("PLACEMAP_BATCH_WINDOW_MS", "5000"),
        ],
    );
    let late = server.http(
        "POST",
        "/v1/maps/m/relocalize",
        Some("application/octet-stream"),
        &small,
    );
    assert_eq!(late.status, 504, "{}", String::from_utf8_lossy(&late.body));
    assert_eq!(server.http("GET", "/healthz", None, b"").status, 200);
    server.stop();
}

/// The load test, short: 16 clients mixing Query, Relocalize and uploads
/// for 5 s, with no errors and the server's memory sampled (the full one
/// is `placemap bench load --clients 64 --seconds 60`).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_short_mixed_load_has_no_errors() {
    let Some(drive) = Drive::new() else { return };
    let dir = tempfile::tempdir().unwrap();
    let server = Server::start(dir.path(), &[]);
    small_map(&server, drive, "m");
    let scans: Vec<(Vec<u8>, Pose)> = [5, 12, 17]
        .into_iter()
        .map(|i| {
            let (p, c) = drive.scan(i);
            (kitti_bytes(&c), p)
        })
        .collect();
    let config = placemap::bench::load::MixedConfig {
        // long enough for every kind of request to overlap the others many
        // times over (some 50 requests); the long runs are `bench load`'s
        clients: 16,
        seconds: 3.0,
        map: "m".into(),
        scans,
        k: 3,
    };
    let remote = placemap::client::Remote::new(server.grpc.to_string());
    let r = placemap::bench::load::mixed(std::slice::from_ref(&remote), server.pid(), &config)
        .await
        .unwrap();
    eprintln!("{r:?}");
    assert_eq!(r.errors, 0, "{:?}", r.error_samples);
    assert!(
        r.query.requests > 0 && r.relocalize.requests > 0 && r.upload.requests > 0,
        "{r:?}"
    );
    assert!(r.rss_mib_max > 0.0, "no memory sample");
    // the uploads completed sessions, and everything is indexed
    let map = server.http("GET", "/v1/maps/m", None, b"").json().unwrap();
    assert_eq!(map["indexed_keyframes"], 3 + 2 * r.upload.requests, "{map}");
    server.stop();
}
