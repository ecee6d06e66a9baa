//! Sessions in their own odometry frame, end to end through the real
//! server: REST's session frame, the background anchoring and what it
//! reports (the session, its keyframes' two poses, its loop closures, the
//! metrics), `anchor` again and its refusals, and `placemap ingest --frame
//! odometry --wait --json` over gRPC.

use std::time::{Duration, Instant};

use crate::common::server::{Server, kitti_bytes, pose_param};
use crate::common::{Drive, placemap_json};
use placemap::pose::Pose;

fn json_of(r: &crate::common::server::Http) -> serde_json::Value {
    r.json()
        .unwrap_or_else(|e| panic!("{e}: {}: {}", r.status, String::from_utf8_lossy(&r.body)))
}

/// The session as it stands once its anchoring has ended.
fn anchored(server: &Server, map: &str, session: u64) -> serde_json::Value {
    let t = Instant::now();
    loop {
        let s = json_of(&server.http(
            "GET",
            &format!("/v1/maps/{map}/sessions/{session}"),
            None,
            b"",
        ));
        let state = s["anchor"]["state"].as_str().unwrap().to_string();
        if state != "pending" && state != "running" {
            return s;
        }
        assert!(t.elapsed() < Duration::from_secs(300), "still {state}: {s}");
        std::thread::sleep(Duration::from_millis(200));
    }
}

#[test]
fn an_odometry_drive_is_anchored_in_the_background_and_reported() {
    let Some(drive) = Drive::new() else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let server = Server::start(dir.path(), &[]);
    let json = Some("application/json");
    assert_eq!(
        server
            .http("POST", "/v1/maps", json, br#"{"name": "m"}"#)
            .status,
        201
    );
    // an unknown frame is refused, naming the allowed ones
    let r = server.http("POST", "/v1/maps/m/sessions", json, br#"{"frame": "gps"}"#);
    assert_eq!(r.status, 400);
    let detail = json_of(&r)["detail"].as_str().unwrap().to_string();
    assert!(
        detail.contains("\"map\"") && detail.contains("\"odometry\""),
        "{detail}"
    );

    // the first drive, in its own frame, onto an empty map: it anchors to
    // itself (its first keyframe becomes the map frame)
    let frames: Vec<usize> = (0..80).step_by(10).collect();
    let truth: Vec<Pose> = frames.iter().map(|&i| drive.pose(i)).collect();
    let odometry = placemap::sim::drift::dead_reckoning(&truth, 2.0, 11);
    let r = server.http(
        "POST",
        "/v1/maps/m/sessions",
        json,
        br#"{"source": "van-7", "frame": "odometry"}"#,
    );
    assert_eq!(r.status, 201);
    let first = json_of(&r)["session"].as_u64().unwrap();
    for (k, &i) in frames.iter().enumerate() {
        let (_, cloud) = drive.scan(i);
        let path = format!(
            "/v1/maps/m/sessions/{first}/keyframes?pose={}&time={}",
            pose_param(&odometry[k]),
            k
        );
        let r = server.post_scan(&path, &kitti_bytes(&cloud));
        assert_eq!(r.status, 201, "{}", String::from_utf8_lossy(&r.body));
    }
    let done = json_of(&server.http(
        "POST",
        &format!("/v1/maps/m/sessions/{first}/complete"),
        None,
        b"",
    ));
    assert_eq!(done["frame"], "odometry");
    assert_eq!(done["anchor"]["state"], "pending", "{done}");
    let s = anchored(&server, "m", first);
    assert_eq!(s["anchor"]["state"], "anchored", "{s}");
    assert!(s["anchor"]["map_from_session"].as_array().unwrap().len() == 12);
    // the state is written a moment before the index takes the keyframes
    let t = Instant::now();
    let kfs = loop {
        let kfs = json_of(&server.http(
            "GET",
            &format!("/v1/maps/m/sessions/{first}/keyframes"),
            None,
            b"",
        ));
        let all = kfs["keyframes"]
            .as_array()
            .unwrap()
            .iter()
            .all(|k| k["indexed"] == true);
        if all || t.elapsed() > Duration::from_secs(10) {
            break kfs;
        }
        std::thread::sleep(Duration::from_millis(50));
    };
    let items = kfs["keyframes"].as_array().unwrap();
    assert_eq!(items.len(), frames.len());
    assert!(
        items
            .iter()
            .all(|k| k["pose"].is_array() && k["odometry_pose"].is_array() && k["indexed"] == true),
        "{kfs}"
    );
    // anchored already, and a map-frame session: nothing to do
    assert_eq!(
        server
            .http(
                "POST",
                &format!("/v1/maps/m/sessions/{first}/anchor"),
                None,
                b""
            )
            .status,
        409
    );
    let r = server.http(
        "POST",
        "/v1/maps/m/sessions",
        json,
        br#"{"source": "flat"}"#,
    );
    let flat = json_of(&r)["session"].as_u64().unwrap();
    let s = json_of(&server.http("GET", &format!("/v1/maps/m/sessions/{flat}"), None, b""));
    assert_eq!(s["frame"], "map");
    assert!(s["anchor"].is_null(), "{s}");
    assert_eq!(
        server
            .http(
                "POST",
                &format!("/v1/maps/m/sessions/{flat}/anchor"),
                None,
                b""
            )
            .status,
        409
    );
    assert_eq!(
        server
            .http("GET", "/v1/maps/m/sessions/424242", None, b"")
            .status,
        404
    );

    // the second drive over the same streets, through `ingest`: a KITTI
    // folder whose odometry file is chosen with --poses
    let folder = tempfile::tempdir().unwrap();
    let velo = folder.path().join("velodyne");
    std::fs::create_dir_all(&velo).unwrap();
    let frames: Vec<usize> = (5..85).step_by(10).collect();
    let truth: Vec<Pose> = frames.iter().map(|&i| drive.pose(i)).collect();
    let odometry = placemap::sim::drift::dead_reckoning(&truth, 2.0, 12);
    for (k, &i) in frames.iter().enumerate() {
        placemap::io::write_kitti_bin(&velo.join(format!("{k:06}.bin")), &drive.scan(i).1).unwrap();
    }
    placemap::pose::write_identity_calib(&folder.path().join("calib.txt")).unwrap();
    let odo_file = folder.path().join("odometry.txt");
    placemap::Trajectory {
        poses: odometry.clone(),
        times: None,
    }
    .write_kitti(&odo_file)
    .unwrap();
    let grpc = server.grpc.to_string();
    let report = placemap_json([
        "ingest",
        folder.path().to_str().unwrap(),
        "--map",
        "m",
        "--frame",
        "odometry",
        "--poses",
        odo_file.to_str().unwrap(),
        "--wait",
        "--json",
        "--grpc-addr",
        &grpc,
    ]);
    assert_eq!(report["frame"], "odometry", "{report}");
    let state = report["anchor"]["state"].as_str().unwrap();
    assert!(state == "anchored" || state == "unanchored", "{report}");
    let second = report["session"].as_u64().unwrap();
    let closures = json_of(&server.http(
        "GET",
        &format!("/v1/maps/m/loop-closures?session={second}&limit=5"),
        None,
        b"",
    ));
    let listed = closures["loop_closures"].as_array().unwrap();
    assert!(!listed.is_empty(), "{closures}");
    for c in listed {
        assert!(c["kind"] == "inter" || c["kind"] == "intra");
        assert_eq!(c["relative"].as_array().unwrap().len(), 12);
    }
    if state == "anchored" {
        // its keyframes now answer in the map frame of the first drive
        let kfs = json_of(&server.http(
            "GET",
            &format!("/v1/maps/m/sessions/{second}/keyframes"),
            None,
            b"",
        ));
        for (k, item) in kfs["keyframes"].as_array().unwrap().iter().enumerate() {
            let p: Vec<f64> = item["pose"]
                .as_array()
                .unwrap()
                .iter()
                .map(|x| x.as_f64().unwrap())
                .collect();
            let expect = drive.pose(0).inverse() * truth[k];
            let got = Pose::from_numbers(&p, "pose").unwrap();
            assert!(
                (got.translation() - expect.translation()).norm() < 0.5,
                "keyframe {k}: {got:?} vs {expect:?}"
            );
        }
    } else {
        // unanchored says why, and anchoring it again is accepted
        assert!(report["anchor"]["reason"].is_string(), "{report}");
        assert_eq!(
            server
                .http(
                    "POST",
                    &format!("/v1/maps/m/sessions/{second}/anchor"),
                    None,
                    b""
                )
                .status,
            202
        );
    }
    // the same over gRPC: the session, the closures, the refusals
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    rt.block_on(async {
        use placemap::server::grpc::pb;
        let mut client = server.grpc().await;
        let got = client
            .get_session(pb::GetSessionRequest {
                map: "m".into(),
                id: first,
            })
            .await
            .unwrap()
            .into_inner();
        assert_eq!(got.frame, pb::Frame::Odometry as i32);
        assert_eq!(got.anchor.as_ref().unwrap().state, "anchored");
        assert_eq!(got.anchor.unwrap().map_from_session.unwrap().m.len(), 12);
        let flat_pb = client
            .get_session(pb::GetSessionRequest {
                map: "m".into(),
                id: flat,
            })
            .await
            .unwrap()
            .into_inner();
        assert!(flat_pb.anchor.is_none());
        let refused = client
            .anchor_session(pb::AnchorSessionRequest {
                map: "m".into(),
                id: flat,
            })
            .await
            .unwrap_err();
        assert_eq!(
            refused.code(),
            tonic::Code::FailedPrecondition,
            "{refused:?}"
        );
        let listed = client
            .list_loop_closures(pb::ListLoopClosuresRequest {
                map: "m".into(),
                session: second,
                limit: 3,
                cursor: String::new(),
            })
            .await
            .unwrap()
            .into_inner();
        assert!(!listed.loop_closures.is_empty() && listed.loop_closures.len() <= 3);
        // an unknown frame in a stream's start
        let start = pb::UploadSessionRequest {
            item: Some(pb::upload_session_request::Item::Start(pb::SessionStart {
                map: "m".into(),
                source: "t".into(),
                frame: 7,
            })),
        };
        let bad = client
            .upload_session(tokio_stream::iter(vec![start]))
            .await
            .unwrap_err();
        assert_eq!(bad.code(), tonic::Code::InvalidArgument, "{bad:?}");
        assert!(bad.message().contains("FRAME_ODOMETRY"), "{bad:?}");
    });
    // the metrics count the runs and the closures
    let text = String::from_utf8(server.http("GET", "/metrics", None, b"").body).unwrap();
    assert!(
        server.metric("placemap_anchor_seconds_count") >= 2.0,
        "{text}"
    );
    assert!(text.contains("placemap_anchor_queue "), "{text}");
    assert!(
        text.contains("placemap_loop_closures_total{kind=\"inter\""),
        "{text}"
    );
}
