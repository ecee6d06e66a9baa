//! RING on real scans and on simulated revisits: the invariances it is
//! for, reverse and cross-session retrieval, and a RING map through both
//! transports across a restart.

use crate::common;

use common::pose_error;
use common::server::{Server, kitti_bytes, pose, scan};
use placemap::PointCloud;
use placemap::dataset::Dataset;
use placemap::descriptor::{DescriptorMetric, GlobalDescriptor, Ring, RingConfig};
use placemap::ground::{GroundConfig, GroundProbability};
use placemap::index::{PlaceIndex, QueryOptions};
use placemap::math::{wrap_angle, wrap_deg};
use placemap::pose::{Pose, Trajectory};
use placemap::server::grpc::pb;
use placemap::sim::{SensorPreset, SimulateJob, simulate_dataset};
use tonic::Code;

/// The scan a sensor turned by `yaw` and standing at `t` (in the scan's
/// frame) would see: the points in the frame of that pose.
fn seen_from(c: &PointCloud, yaw: f32, t: [f32; 2]) -> PointCloud {
    let sensor = Pose::from_parts(
        nalgebra::Vector3::new(t[0] as f64, t[1] as f64, 0.0),
        nalgebra::UnitQuaternion::from_euler_angles(0.0, 0.0, yaw as f64),
    )
    .inverse();
    PointCloud::from_points(
        c.points
            .iter()
            .map(|&p| sensor.transform_point(p))
            .collect(),
    )
}

fn ground(cloud: &PointCloud) -> Vec<f32> {
    GroundProbability::new(GroundConfig::preset(SensorPreset::Hdl64))
        .unwrap()
        .estimate(cloud)
}

#[test]
fn a_real_scan_turned_and_shifted_gives_its_pose_and_is_nearest() {
    let Some(data) = common::shared_data() else {
        return;
    };
    let ds = Dataset::open(&data.join("kitti/00"), None).unwrap();
    let ring = Ring::default();
    let cfg = RingConfig::default();
    let bin = 180.0 / cfg.angles as f32;
    let descs: Vec<_> = (0..ds.len())
        .map(|k| {
            let c = ds.load(k).unwrap().cloud;
            ring.describe(&c, Some(&ground(&c)))
        })
        .collect();
    // real frames 0, 94 and 199, each under two motions up to 3 m. The
    // scans here are 0.5–0.9 m apart in a row (frames 0–10, 94–95,
    // 198–199), so each shift points away from the row: a scan moved
    // towards its neighbour stands nearer to the neighbour's place, and
    // the nearer place should win
    for (k, yaw_deg, t) in [
        (0usize, 37.0f32, [-2.5f32, -1.5f32]),
        (0, -143.0, [-1.5, 2.5]),
        (12, 180.0, [-3.0, 0.0]),
        (12, 71.0, [-2.0, -2.0]),
        (15, -90.0, [2.0, -2.0]),
        (15, 123.0, [2.5, 1.0]),
    ] {
        let cloud = ds.load(k).unwrap().cloud;
        let moved = seen_from(&cloud, yaw_deg.to_radians(), t);
        let q = ring.describe(&moved, Some(&ground(&moved)));
        let (d, yaw) = ring.distance(&q, &descs[k]);
        let pose = ring.coarse_pose(&q, &descs[k], yaw.unwrap());
        let yaw_err = wrap_angle(pose.yaw - yaw_deg.to_radians()).to_degrees();
        assert!(
            yaw_err.abs() <= bin,
            "scan {k} at {yaw_deg}°: yaw {:.1}°, off by {yaw_err:.1}° (a bin is {bin}°)",
            pose.yaw.to_degrees()
        );
        let (x, y) = (pose.x.unwrap(), pose.y.unwrap());
        assert!(
            (x - t[0]).abs() <= cfg.cell() && (y - t[1]).abs() <= cfg.cell(),
            "scan {k} at {yaw_deg}°: x/y ({x:.2}, {y:.2}), true {t:?}"
        );
        // the score the server ranks by: the correlation's distance, and
        // the coarse translation once verified (frames 94 and 95 are
        // 0.47 m apart, and a translation-invariant distance alone cannot
        // always tell which one a scan moved by 3 m came from)
        let score = |c: &placemap::descriptor::RingDescriptor| {
            let (d, yaw) = ring.distance(&q, c);
            ring.verified_distance(d, Some(&ring.coarse_pose(&q, c, yaw.unwrap())))
        };
        let own = score(&descs[k]);
        assert!(d < 0.1, "scan {k} at {yaw_deg}°: {d:.4} to itself");
        for (j, other) in descs.iter().enumerate() {
            if j != k {
                let dj = score(other);
                assert!(
                    own < dj,
                    "scan {k} at {yaw_deg}°: {own:.4} to itself, {dj:.4} to scan {j}"
                );
            }
        }
    }
}

/// `poses[range]` of a trajectory to a KITTI file.
fn stretch(t: &Trajectory, range: std::ops::Range<usize>, path: &std::path::Path) {
    Trajectory {
        poses: t.poses[range.clone()].to_vec(),
        times: t.times.as_ref().map(|v| v[range].to_vec()),
    }
    .write_kitti(path)
    .unwrap();
}

/// Two sessions of one world, simulated at `stride` to ROOT/00 and
/// ROOT/01, opened as the map and the queries.
fn two_sessions(
    a: &std::path::Path,
    b: &std::path::Path,
    root: &std::path::Path,
    stride: usize,
) -> (Dataset, Dataset) {
    let mut sensor = placemap::sim::LidarModel::preset(SensorPreset::Hdl64);
    sensor.azimuth_steps = 900;
    simulate_dataset(
        &SimulateJob {
            trajectory: a.to_path_buf(),
            sessions: vec![b.to_path_buf()],
            calib: None,
            out: root.to_path_buf(),
            sensor,
            seed: 5,
            stride,
            frames: (0, None),
            moving_cars: true,
            overview: None,
            odometry_drift: None,
        },
        false,
    )
    .unwrap();
    (
        Dataset::open(&root.join("00"), None).unwrap(),
        Dataset::open(&root.join("01"), None).unwrap(),
    )
}

/// Recall@1 of RING over the queries within `radius` of the map: each
/// query's best keyframe, verified as the server ranks, within `radius`.
fn recall_at_1(map: &Dataset, queries: &Dataset, radius: f64) -> (f64, usize) {
    let ring = Ring::default();
    let mut index: PlaceIndex<Ring, { placemap::descriptor::RING_KEY }> =
        PlaceIndex::new(ring.clone());
    let pos =
        |ds: &Dataset, k: usize| ds.trajectory.as_ref().unwrap().poses[ds.scans[k].0].translation();
    // the exact descriptors behind the index's codes, as the store keeps them
    let mut exact = Vec::new();
    for k in 0..map.len() {
        let c = map.load(k).unwrap().cloud;
        let d = ring.describe(&c, Some(&ground(&c)));
        exact.push(d.clone());
        index.insert(k as u64, d).unwrap();
    }
    let fetch = |id: u64| Ok(exact[id as usize].clone());
    let (mut hits, mut n) = (0, 0);
    for q in 0..queries.len() {
        let at = pos(queries, q);
        if !(0..map.len()).any(|k| (pos(map, k) - at).norm() <= radius) {
            continue;
        }
        let c = queries.load(q).unwrap().cloud;
        let d = ring.describe(&c, Some(&ground(&c)));
        let opts = QueryOptions {
            k: 1,
            candidates: placemap::descriptor::ring::KEY_CANDIDATES,
            exclude: None,
        };
        let top = index
            .query_verified(
                &d,
                opts,
                false,
                placemap::descriptor::ring::VERIFIED,
                &fetch,
            )
            .unwrap();
        n += 1;
        hits += top
            .first()
            .is_some_and(|b| (pos(map, b.id as usize) - at).norm() <= radius)
            as usize;
    }
    (hits as f64 / n.max(1) as f64, n)
}

#[test]
fn reverse_and_cross_session_revisits_are_retrieved() {
    let Some(data) = common::shared_data() else {
        return;
    };
    let tmp = tempfile::tempdir().unwrap();
    // KITTI 08 drives frames 72–249 again the other way at 1620–1845
    let k08 = common::kitti_lidar_poses(&data, "08");
    let (a, b) = (tmp.path().join("a.txt"), tmp.path().join("b.txt"));
    stretch(&k08, 60..260, &a);
    stretch(&k08, 1610..1850, &b);
    let root = tmp.path().join("08");
    let (map, queries) = two_sessions(&a, &b, &root, 4);
    let sim: serde_json::Value =
        serde_json::from_slice(&std::fs::read(root.join("01/sim.json")).unwrap()).unwrap();
    assert_eq!(sim["time_offset_s"], 86_400.0, "{sim}");
    let (r1, n) = recall_at_1(&map, &queries, 4.0);
    assert!(n >= 30, "{n} reverse queries");
    assert!(r1 >= 0.9, "reverse recall@1 {r1:.3} over {n}");

    // MulRan: KAIST02 frames 4718–4981 drive KAIST01's 1000–1200, another day
    let k1 = Trajectory::read(&data.join("mulran/kaist01_poses.txt"), None).unwrap();
    let k2 = Trajectory::read(&data.join("mulran/kaist02_poses.txt"), None).unwrap();
    stretch(&k1, 1000..1200, &a);
    stretch(&k2, 4718..4982, &b);
    let root = tmp.path().join("kaist");
    let (map, queries) = two_sessions(&a, &b, &root, 5);
    let (r1, n) = recall_at_1(&map, &queries, 4.0);
    assert!(n >= 30, "{n} cross-session queries");
    assert!(r1 >= 0.9, "cross-session recall@1 {r1:.3} over {n}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_ring_map_over_both_transports_relocalizes_a_reverse_revisit() {
    let Some(data) = common::shared_data() else {
        return;
    };
    let k08 = common::kitti_lidar_poses(&data, "08");
    let sim = placemap::sim::Simulator::new(
        &k08,
        placemap::sim::LidarModel::preset(SensorPreset::Hdl64),
        3,
        false,
    );
    let shot = |i: usize| {
        let p = sim.render_pose(&k08.poses[i]);
        (p, sim.scan(&p, k08.time(i), i as u64).cloud)
    };
    let dir = tempfile::tempdir().unwrap();
    let server = Server::start(dir.path(), &[]);
    let mut g = server.grpc().await;

    // a bad descriptor, both ways, names what is allowed
    let bad = server.http(
        "POST",
        "/v1/maps",
        Some("application/json"),
        br#"{"name": "x", "descriptor": "m2dp"}"#,
    );
    assert_eq!(bad.status, 400);
    let said = String::from_utf8_lossy(&bad.body).to_string();
    assert!(said.contains("ring or scan-context"), "{said}");
    let bad = g
        .create_map(pb::CreateMapRequest {
            name: "x".into(),
            sensor: String::new(),
            descriptor: "m2dp".into(),
        })
        .await
        .unwrap_err();
    assert_eq!(bad.code(), Code::InvalidArgument);
    assert!(bad.message().contains("ring or scan-context"), "{bad:?}");

    // one RING map over REST, one over gRPC, and the default
    let made = server.http(
        "POST",
        "/v1/maps",
        Some("application/json"),
        br#"{"name": "rest", "sensor": "hdl64", "descriptor": "ring"}"#,
    );
    assert_eq!(made.status, 201, "{}", String::from_utf8_lossy(&made.body));
    assert_eq!(made.json().unwrap()["params"]["descriptor"]["kind"], "ring");
    let m = g
        .create_map(pb::CreateMapRequest {
            name: "grpc".into(),
            sensor: "hdl64".into(),
            descriptor: "ring".into(),
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(m.descriptor, "ring");
    let sc = g
        .create_map(pb::CreateMapRequest {
            name: "sc".into(),
            sensor: String::new(),
            descriptor: "scan-context".into(),
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(sc.descriptor, "scan-context");

    // frames 72–249 of 08 every 12th; the revisit at 1700 drives them back
    let frames: Vec<usize> = (72..=249).step_by(12).collect();
    use pb::upload_session_request::Item;
    let mut msgs = vec![pb::UploadSessionRequest {
        item: Some(Item::Start(pb::SessionStart {
            map: "grpc".into(),
            source: "tests/it/ring.rs".into(),
            frame: 0,
        })),
    }];
    for &i in &frames {
        let (p, cloud) = shot(i);
        msgs.push(pb::UploadSessionRequest {
            item: Some(Item::Keyframe(pb::KeyframeUpload {
                scan: scan(kitti_bytes(&cloud)),
                pose: pose(&p),
                time: k08.time(i),
            })),
        });
    }
    let summary = g
        .upload_session(tokio_stream::iter(msgs))
        .await
        .unwrap()
        .into_inner();
    assert!(summary.session.unwrap().complete);
    let (truth, query) = shot(1700);
    let nearest = frames
        .iter()
        .map(|&i| (k08.poses[i].translation() - truth.translation()).norm())
        .fold(f64::INFINITY, f64::min);
    assert!(nearest < 6.0, "the revisit is {nearest:.1} m from the map");
    let heading = (truth.yaw() - shot(frames[frames.len() / 2]).0.yaw()).to_degrees();
    assert!(
        wrap_deg(heading).abs() > 150.0,
        "not a reverse revisit: {heading:.0}°"
    );
    let body = kitti_bytes(&query);
    let ask = |server: &Server| {
        let q = server.http(
            "POST",
            "/v1/maps/grpc/query?k=3",
            Some("application/octet-stream"),
            &body,
        );
        assert_eq!(q.status, 200, "{}", String::from_utf8_lossy(&q.body));
        let q = q.json().unwrap();
        let r = server.http(
            "POST",
            "/v1/maps/grpc/relocalize?k=5",
            Some("application/octet-stream"),
            &body,
        );
        assert_eq!(r.status, 200, "{}", String::from_utf8_lossy(&r.body));
        (q, r.json().unwrap())
    };
    let (q, r) = ask(&server);
    let best = &q["candidates"][0];
    let coarse = &best["coarse_pose"];
    for key in ["yaw", "x", "y"] {
        assert!(coarse[key].is_number(), "coarse_pose lacks {key}: {q}");
    }
    // the coarse pose is the query in the keyframe's frame: check it
    let kf_pose: [f64; 12] = serde_json::from_value(best["pose"].clone()).unwrap();
    let rel = Pose::from_kitti(&kf_pose).inverse() * truth;
    let yaw_err = (coarse["yaw"].as_f64().unwrap() - rel.yaw()).to_degrees();
    assert!(
        wrap_deg(yaw_err).abs() < 6.0,
        "coarse yaw off by {yaw_err:.1}°: {coarse}"
    );
    let dx = coarse["x"].as_f64().unwrap() - rel.translation().x;
    let dy = coarse["y"].as_f64().unwrap() - rel.translation().y;
    assert!(
        dx.hypot(dy) < 2.0,
        "coarse x/y off by {:.2} m: {coarse}",
        dx.hypot(dy)
    );
    let m: Vec<f64> = serde_json::from_value(r["pose"].clone()).unwrap();
    let (rot, te) = pose_error(&m, &truth);
    assert!(
        rot < 1.0 && te < 0.3,
        "relocalized off by {rot:.3}°, {te:.3} m"
    );
    // gRPC's query carries the same coarse pose
    let gq = g
        .query(pb::QueryRequest {
            map: "grpc".into(),
            scan: scan(body.clone()),
            k: 3,
            sensor: String::new(),
        })
        .await
        .unwrap()
        .into_inner();
    let gc = gq.candidates[0].coarse_pose.unwrap();
    assert_eq!(gq.candidates[0].keyframe, best["keyframe"]);
    assert!((gc.yaw as f64 - coarse["yaw"].as_f64().unwrap()).abs() < 1e-6);
    assert!(gc.x.is_some() && gc.y.is_some());
    let kf = g
        .get_keyframe(pb::GetKeyframeRequest {
            map: "grpc".into(),
            id: summary.keyframes[0],
            verify: false,
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(kf.ring_key.len(), placemap::descriptor::RING_KEY);

    // a restart answers the same
    server.stop();
    let server = Server::start(dir.path(), &[]);
    let (q2, r2) = ask(&server);
    assert_eq!(q2["candidates"], q["candidates"]);
    assert_eq!(r2["keyframe"], r["keyframe"]);
    let m2: Vec<f64> = serde_json::from_value(r2["pose"].clone()).unwrap();
    assert!(
        m.iter().zip(&m2).all(|(a, b)| (a - b).abs() < 1e-9),
        "{m:?} {m2:?}"
    );
    let maps = server
        .http("GET", "/v1/maps/rest", None, b"")
        .json()
        .unwrap();
    assert_eq!(maps["params"]["descriptor"]["kind"], "ring");
    let maps = server.http("GET", "/v1/maps/sc", None, b"").json().unwrap();
    assert_eq!(maps["params"]["descriptor"]["kind"], "scan-context");
}

/// `bench scale`'s made keyframes (`placemap::bench::synth`): a real
/// keyframe seen in a mirror. Its RING is nearer to the RING of the scan
/// truly mirrored than to the real scan's, however perturbed; its
/// keypoints stay points of its cloud (the compact encoding keeps them as
/// indices), and it is stored in about the real one's bytes.
#[test]
fn a_made_keyframe_is_a_real_one_seen_in_a_mirror() {
    use placemap::bench::synth::{keyframe_like, ring_like};
    use placemap::descriptor::{ScanContext, ScanContextConfig};
    use placemap::relocalize::{Relocalizer, RelocalizerConfig};
    use placemap::store::KeyframeMeta;
    let Some(data) = common::shared_data() else {
        return;
    };
    let ds = Dataset::open(&data.join("kitti/00"), None).unwrap();
    let ring = Ring::default();
    let sc = ScanContext::new(ScanContextConfig::for_maps());
    let reloc = Relocalizer::new(RelocalizerConfig::default());
    for k in [0usize, 12] {
        let cloud = ds.load(k).unwrap().cloud;
        let pg = ground(&cloud);
        let d = ring.describe(&cloud, Some(&pg));
        let mirrored =
            PointCloud::from_points(cloud.points.iter().map(|p| [p[0], -p[1], p[2]]).collect());
        let dm = ring.describe(&mirrored, Some(&ground(&mirrored)));
        let mut rng = placemap::rng::Rng::new(k as u64);
        let made = ring_like(&ring, &d, (true, 0), &mut rng);
        let (to_mirror, _) = ring.distance(&made, &dm);
        let (to_real, _) = ring.distance(&made, &d);
        assert!(
            to_mirror < to_real,
            "scan {k}: the made RING is {to_mirror:.4} from the mirrored scan's, {to_real:.4} from the real one's"
        );
        // the whole keyframe
        let mut g = GroundProbability::new(reloc.config.ground.clone()).unwrap();
        let prepared = reloc.prepare(&cloud, &mut g).unwrap();
        let meta = |id| KeyframeMeta {
            id,
            map: 1,
            session: 1,
            pose: Pose::identity(),
            time: 0.0,
        };
        let base = prepared.to_keyframe(meta(1), (Default::default(), Some(d.clone())), Vec::new());
        let kf = keyframe_like(&base, meta(2), (&ring, &sc), &mut rng);
        assert_eq!(kf.keypoints.len(), base.keypoints.len());
        let cloud_points: std::collections::HashSet<[u32; 3]> =
            kf.cloud.iter().map(|p| p.map(f32::to_bits)).collect();
        assert!(
            kf.keypoints
                .iter()
                .all(|p| cloud_points.contains(&p.map(f32::to_bits))),
            "scan {k}: a made keypoint is not a point of its cloud"
        );
        let (a, b) = (
            placemap::store::keyframe_value(&base).unwrap().len() as f64,
            placemap::store::keyframe_value(&kf).unwrap().len() as f64,
        );
        assert!(
            (0.8..1.25).contains(&(b / a)),
            "scan {k}: made {b} bytes, real {a}"
        );
    }
}
