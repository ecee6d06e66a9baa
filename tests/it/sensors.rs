//! Queries from LiDARs other than the map's, through the real server: the
//! 16 real KITTI scans cut to the 120° ahead and to every 4th beam at any
//! yaw, and a simulated revisit seen by each sensor class (a forward
//! solid-state AT128, 16 and 32 beams), named or inferred.

use crate::common;

use common::Drive;
use common::pose_error;
use common::server::{Server, kitti_bytes, scan};
use placemap::PointCloud;
use placemap::dataset::Dataset;
use placemap::pose::Pose;
use placemap::sensor::SensorPreset;
use placemap::sensor::view::{beams_of, coverage_of, view};
use placemap::server::grpc::pb;
use placemap::sim::{LidarModel, Simulator};

/// The scan of a sensor turned by `yaw` in the same place, its beams kept.
fn turned(c: &PointCloud, yaw: f64) -> PointCloud {
    let sensor = Pose::from_parts(
        nalgebra::Vector3::zeros(),
        nalgebra::UnitQuaternion::from_euler_angles(0.0, 0.0, yaw),
    );
    let inv = sensor.inverse();
    PointCloud {
        points: c.points.iter().map(|&p| inv.transform_point(p)).collect(),
        intensity: c.intensity.clone(),
        ring: c.ring.clone(),
    }
}

fn turn(yaw: f64) -> Pose {
    Pose::from_parts(
        nalgebra::Vector3::zeros(),
        nalgebra::UnitQuaternion::from_euler_angles(0.0, 0.0, yaw),
    )
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn real_scans_cut_to_the_view_ahead_or_every_4th_beam_relocalize_at_any_yaw() {
    let Some(data) = common::shared_data() else {
        return;
    };
    let ds = Dataset::open(&data.join("kitti/00"), None).unwrap();
    let traj = common::kitti_lidar_poses(&data, "00");
    let dir = tempfile::tempdir().unwrap();
    let server = Server::start(dir.path(), &[]);
    let mut g = server.grpc().await;
    g.create_map(pb::CreateMapRequest {
        name: "real".into(),
        sensor: "hdl64".into(),
        descriptor: String::new(),
    })
    .await
    .unwrap();
    use pb::upload_session_request::Item;
    let mut msgs = vec![pb::UploadSessionRequest {
        item: Some(Item::Start(pb::SessionStart {
            map: "real".into(),
            source: "tests/it/sensors.rs".into(),
            frame: 0,
        })),
    }];
    let mut scans = Vec::new();
    for k in 0..ds.len() {
        let cloud = ds.load(k).unwrap().cloud;
        let frame = ds.scans[k].0;
        msgs.push(pb::UploadSessionRequest {
            item: Some(Item::Keyframe(pb::KeyframeUpload {
                scan: scan(kitti_bytes(&cloud)),
                pose: common::server::pose(&traj.poses[frame]),
                time: traj.time(frame),
            })),
        });
        scans.push((traj.poses[frame], cloud));
    }
    g.upload_session(tokio_stream::iter(msgs)).await.unwrap();

    let mut rng = placemap::rng::Rng::new(25);
    let mut worst = [(0.0f64, 0.0f64); 2];
    for (k, (truth, cloud)) in scans.iter().enumerate() {
        // a KITTI scan lists its 64 beams' sweeps in turn
        let mut cloud = cloud.clone();
        cloud.ring = beams_of(&cloud);
        let beams = coverage_of(&cloud).beams;
        assert!((60..=66).contains(&beams), "scan {k}: {beams} beams");
        let yaw = rng.range(-std::f32::consts::PI, std::f32::consts::PI) as f64;
        let seen = turned(&cloud, yaw);
        let want = *truth * turn(yaw);
        for (i, (sensor, named)) in [(SensorPreset::At128, false), (SensorPreset::Vlp16, true)]
            .into_iter()
            .enumerate()
        {
            let q = view(&seen, sensor);
            let path = if named {
                format!("/v1/maps/real/relocalize?k=5&sensor={}", sensor.name())
            } else {
                "/v1/maps/real/relocalize?k=5".to_string()
            };
            let r = server.post_scan(&path, &kitti_bytes(&q));
            assert_eq!(r.status, 200, "{}", String::from_utf8_lossy(&r.body));
            let r = r.json().unwrap();
            let m: Vec<f64> = serde_json::from_value(r["pose"].clone()).unwrap();
            let (rot, te) = pose_error(&m, &want);
            assert!(
                rot < 1.0 && te < 0.3,
                "scan {k} as {} at {:.0}°: off by {rot:.2}°, {te:.2} m ({r})",
                sensor.name(),
                yaw.to_degrees()
            );
            worst[i] = (worst[i].0.max(rot), worst[i].1.max(te));
            let s = &r["sensor"];
            assert_eq!(s["inferred"], !named, "{s}");
            assert_eq!(s["sensor"], sensor.name(), "{s}");
            assert_eq!(s["partial"], sensor == SensorPreset::At128, "{s}");
            if sensor == SensorPreset::At128 {
                let fov = s["horizontal_fov_deg"].as_f64().unwrap();
                assert!((115.0..=130.0).contains(&fov), "{s}");
            }
        }
    }
    eprintln!(
        "worst: 120° ahead {:?}, every 4th beam {:?}",
        worst[0], worst[1]
    );
    // a bad name is a 400 that lists the names
    let r = server.post_scan(
        "/v1/maps/real/relocalize?sensor=hdl32",
        &kitti_bytes(&scans[0].1),
    );
    assert_eq!(r.status, 400);
    assert!(String::from_utf8_lossy(&r.body).contains(SensorPreset::NAMES));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_revisit_seen_by_each_sensor_class_relocalizes_and_a_stranger_is_not_sure() {
    let Some(drive) = Drive::new() else { return };
    let dir = tempfile::tempdir().unwrap();
    let server = Server::start(dir.path(), &[]);
    let mut g = server.grpc().await;
    g.create_map(pb::CreateMapRequest {
        name: "k00".into(),
        sensor: "hdl64".into(),
        descriptor: String::new(),
    })
    .await
    .unwrap();
    let frames: Vec<usize> = (0..=150).step_by(10).collect();
    let msgs = crate::server::upload_messages(drive, "k00", &frames);
    g.upload_session(tokio_stream::iter(msgs)).await.unwrap();
    // frame 4491 passes frame 44 again; frame 1500 is nowhere in the map
    for (frame, mapped) in [(4491usize, true), (1500, false)] {
        for (sensor, named) in [
            (SensorPreset::At128, false),
            (SensorPreset::At128, true),
            (SensorPreset::Vlp16, false),
            (SensorPreset::Os1_32, true),
        ] {
            let sim = Simulator {
                world: drive.sim.world.clone(),
                sensor: LidarModel::preset(sensor),
                seed: 3,
            };
            let pose = sim.render_pose(&drive.traj.poses[frame]);
            let cloud = sim.scan(&pose, drive.traj.time(frame), frame as u64).cloud;
            let r = g
                .relocalize(pb::RelocalizeRequest {
                    map: "k00".into(),
                    scan: scan(kitti_bytes(&cloud)),
                    k: 5,
                    prior: None,
                    sensor: if named {
                        sensor.name().into()
                    } else {
                        String::new()
                    },
                })
                .await
                .unwrap()
                .into_inner();
            let s = r.sensor.clone().unwrap();
            assert_eq!(s.inferred, !named);
            assert_eq!(s.partial, sensor == SensorPreset::At128, "{s:?}");
            if !named {
                assert_eq!(s.sensor, sensor.name(), "{s:?}");
            }
            let (rot, te) = pose_error(&r.pose.clone().unwrap().m, &pose);
            let what = format!(
                "frame {frame} by {}: {rot:.2}°, {te:.2} m, confidence {:.2}",
                sensor.name(),
                r.confidence
            );
            eprintln!("{what}");
            if mapped {
                assert!(rot < 1.0 && te < 0.3, "{what}");
                assert!(r.confidence > 0.5, "{what}");
            } else {
                assert!(r.confidence < 0.5, "a stranger came back sure: {what}");
            }
        }
    }
}
