//! ROS 2 bags (MCAP) and PCD folders in: PointCloud2 layouts, pose
//! sources, gaps, compression, truncation, and the round trip through the
//! server against the KITTI-folder path.

use std::path::{Path, PathBuf};

use nalgebra::{UnitQuaternion, Vector3};
use placemap::io::bag::{BagCompression, BagWriter};
use placemap::io::ros::{
    CloudLayout, Header, MessageType, PointField, StampedPose, datatype, encode_odometry,
    encode_pointcloud2, encode_pose_stamped, encode_tf,
};
use placemap::pose::Pose;
use placemap::recording::{Keyframe, PoseSource, Recording, RecordingSpec, Skipped, Step};

use crate::common;
use crate::common::server::Server;

const S: i64 = 1_000_000_000;

fn header(ns: i64, frame: &str) -> Header {
    Header {
        stamp_ns: ns,
        frame_id: frame.into(),
    }
}

fn pose_x(x: f64, yaw: f64) -> Pose {
    Pose::from_parts(
        Vector3::new(x, 0.0, 0.0),
        UnitQuaternion::from_euler_angles(0.0, 0.0, yaw),
    )
}

/// 40 points on a small grid, with intensity.
fn points() -> Vec<[f64; 4]> {
    (0..40)
        .map(|i| {
            let i = i as f64;
            [
                i * 0.25 - 3.0,
                (i * 0.7).sin() * 4.0,
                0.1 * i - 1.0,
                i / 40.0,
            ]
        })
        .collect()
}

/// A bag of `scans` clouds (one every 0.1 s from t = 10 s) in `layout`,
/// with Odometry of `base_link` at `odom` times (s) moving 1 m/s along x,
/// in time order as a recorder writes them.
fn write_bag(
    path: &Path,
    layout: &CloudLayout,
    scans: usize,
    odom: &[f64],
    compression: BagCompression,
) -> Vec<[f64; 4]> {
    write_bag_chunked(path, layout, scans, odom, compression, 768 * 1024)
}

fn write_bag_chunked(
    path: &Path,
    layout: &CloudLayout,
    scans: usize,
    odom: &[f64],
    compression: BagCompression,
    chunk_bytes: u64,
) -> Vec<[f64; 4]> {
    let pts = points();
    let mut messages = Vec::new();
    for &t in odom {
        let ns = (t * 1e9).round() as i64;
        let m = StampedPose {
            header: header(ns, "map"),
            child_frame_id: "base_link".into(),
            pose: pose_x(t, 0.0),
        };
        messages.push((ns, "/odom", MessageType::Odometry, encode_odometry(&m)));
    }
    for k in 0..scans {
        let ns = 10 * S + k as i64 * S / 10;
        let msg = encode_pointcloud2(&header(ns, "base_link"), &pts, layout);
        messages.push((ns, "/points", MessageType::PointCloud2, msg));
    }
    messages.sort_by_key(|m| m.0);
    let mut w = BagWriter::create_chunked(path, compression, chunk_bytes).unwrap();
    for (ns, topic, kind, data) in &messages {
        w.write(topic, *kind, *ns as u64, data).unwrap();
    }
    w.finish().unwrap();
    pts
}

fn spec(bag: &Path) -> RecordingSpec {
    RecordingSpec {
        bag: bag.to_path_buf(),
        topic: None,
        poses: PoseSource::Auto,
        frames: None,
        extrinsic: None,
        every: None,
        max_gap: placemap::recording::DEFAULT_MAX_GAP_S,
        salvage: false,
    }
}

fn read_all(spec: RecordingSpec) -> placemap::Result<(Vec<Keyframe>, Skipped)> {
    let rec = Recording::open(spec)?;
    let mut out = Vec::new();
    let mut skipped = Skipped::default();
    rec.for_each(|s| {
        match s {
            Step::Keyframe(k) => out.push(k),
            Step::Skipped(s) => skipped.add(s),
        }
        Ok(true)
    })?;
    Ok((out, skipped))
}

fn odom_times(from: f64, to: f64) -> Vec<f64> {
    let n = ((to - from) / 0.05).round() as usize;
    (0..=n).map(|i| from + i as f64 * 0.05).collect()
}

fn assert_points_equal(k: &Keyframe, pts: &[[f64; 4]], what: &str) {
    assert_eq!(k.cloud.len(), pts.len(), "{what}");
    for (a, b) in k.cloud.points.iter().zip(pts) {
        assert_eq!(*a, [b[0] as f32, b[1] as f32, b[2] as f32], "{what}");
    }
    let i = k.cloud.intensity.as_ref().expect("intensity");
    assert!(i.iter().zip(pts).all(|(a, b)| *a == b[3] as f32), "{what}");
}

fn layout(fields: &[(&str, u32, u8)], step: u32, big: bool) -> CloudLayout {
    CloudLayout {
        fields: fields
            .iter()
            .map(|(n, o, t)| PointField::new(n, *o, *t))
            .collect(),
        point_step: step,
        row_padding: 0,
        big_endian: big,
        height: 1,
    }
}

#[test]
fn pointcloud2_layouts_are_read_by_their_fields() {
    let dir = tempfile::tempdir().unwrap();
    let f32_ = datatype::FLOAT32;
    let f64_ = datatype::FLOAT64;
    let cases: Vec<(&str, CloudLayout)> = vec![
        ("packed float32", CloudLayout::xyzi_f32()),
        (
            "float64 x y z, float32 intensity",
            layout(
                &[
                    ("x", 0, f64_),
                    ("y", 8, f64_),
                    ("z", 16, f64_),
                    ("intensity", 24, f32_),
                ],
                28,
                false,
            ),
        ),
        (
            "big-endian",
            layout(
                &[
                    ("x", 0, f32_),
                    ("y", 4, f32_),
                    ("z", 8, f32_),
                    ("intensity", 12, f32_),
                ],
                16,
                true,
            ),
        ),
        (
            // PCL's PointXYZI: x y z, 4 bytes of padding, intensity, 12 more
            "padding in point_step, fields out of order",
            layout(
                &[
                    ("intensity", 16, f32_),
                    ("z", 8, f32_),
                    ("x", 0, f32_),
                    ("y", 4, f32_),
                ],
                32,
                false,
            ),
        ),
        (
            "organized, padded rows, big-endian float64, uint16 intensity",
            CloudLayout {
                row_padding: 12,
                height: 5,
                ..layout(
                    &[
                        ("x", 0, f64_),
                        ("y", 8, f64_),
                        ("z", 16, f64_),
                        ("ring", 24, datatype::UINT16),
                        ("intensity", 26, datatype::UINT16),
                    ],
                    32,
                    true,
                )
            },
        ),
    ];
    for (what, l) in &cases {
        let bag = dir.path().join("l.mcap");
        let mut pts = write_bag(&bag, l, 2, &odom_times(9.0, 11.0), BagCompression::None);
        if l.fields.iter().any(|f| f.datatype == datatype::UINT16) {
            for p in &mut pts {
                p[3] = (p[3] as u16) as f64; // an integer field holds integers
            }
        }
        let (kf, _) = read_all(spec(&bag)).unwrap();
        assert_eq!(kf.len(), 2, "{what}");
        assert_points_equal(&kf[0], &pts, what);
    }
}

#[test]
fn nan_points_are_dropped_and_lying_fields_are_errors_naming_the_message() {
    let dir = tempfile::tempdir().unwrap();
    let bag = dir.path().join("nan.mcap");
    // an organized cloud of 3 rows pads its last row with NaN points, and
    // we put NaN and inf in two more
    let mut pts = points();
    pts.truncate(38);
    pts[3][1] = f64::NAN;
    pts[7][2] = f64::INFINITY;
    {
        let mut w = BagWriter::create(&bag, BagCompression::Zstd).unwrap();
        for t in odom_times(9.0, 11.0) {
            let ns = (t * 1e9).round() as i64;
            let m = StampedPose {
                header: header(ns, "map"),
                child_frame_id: "base_link".into(),
                pose: pose_x(t, 0.0),
            };
            w.write(
                "/odom",
                MessageType::Odometry,
                ns as u64,
                &encode_odometry(&m),
            )
            .unwrap();
        }
        let l = CloudLayout {
            height: 3,
            ..CloudLayout::xyzi_f32()
        };
        let msg = encode_pointcloud2(&header(10 * S, "base_link"), &pts, &l);
        w.write("/points", MessageType::PointCloud2, 10 * S as u64, &msg)
            .unwrap();
        // message 1: a z field past the end of the point
        let bad = layout(&[("x", 0, 7), ("y", 4, 7), ("z", 14, 7)], 16, false);
        let msg = encode_pointcloud2(
            &header(10 * S + S / 10, "base_link"),
            &points(),
            &CloudLayout {
                point_step: 24,
                ..bad.clone()
            },
        );
        // encoded with room, then the message claims a 16-byte step
        let mut v = placemap::io::ros::PointCloud2::decode(&msg).unwrap();
        v.point_step = 16;
        let lie = v.encode();
        w.write(
            "/points",
            MessageType::PointCloud2,
            (10 * S + S / 10) as u64,
            &lie,
        )
        .unwrap();
        w.finish().unwrap();
    }
    let rec = Recording::open(spec(&bag)).unwrap();
    let mut first = None;
    let err = rec
        .for_each(|s| {
            if let Step::Keyframe(k) = s {
                first = Some(k);
            }
            Ok(true)
        })
        .unwrap_err()
        .to_string();
    let k = first.expect("message 0 read");
    let finite: Vec<[f64; 4]> = pts
        .iter()
        .copied()
        .filter(|p| p[..3].iter().all(|v| v.is_finite()))
        .collect();
    assert_eq!(finite.len(), 36);
    assert_points_equal(&k, &finite, "NaN dropped");
    assert!(
        err.contains("nan.mcap")
            && err.contains("topic /points, message 1")
            && err.contains("field z at offset 14")
            && err.contains("point_step 16"),
        "{err}"
    );

    // no z at all
    let bag = dir.path().join("noz.mcap");
    let l = layout(&[("x", 0, 7), ("y", 4, 7), ("intensity", 8, 7)], 12, false);
    write_bag(&bag, &l, 1, &odom_times(9.0, 11.0), BagCompression::None);
    let err = read_all(spec(&bag)).unwrap_err().to_string();
    assert!(
        err.contains("noz.mcap")
            && err.contains("topic /points, message 0")
            && err.contains("no z field"),
        "{err}"
    );
    // x y z as integers are not coordinates
    let bag = dir.path().join("int.mcap");
    let l = layout(&[("x", 0, 5), ("y", 4, 5), ("z", 8, 5)], 12, false);
    write_bag(&bag, &l, 1, &odom_times(9.0, 11.0), BagCompression::None);
    let err = read_all(spec(&bag)).unwrap_err().to_string();
    assert!(err.contains("not FLOAT32 (7) or FLOAT64 (8)"), "{err}");
}

#[test]
fn zstd_lz4_and_plain_chunks_read_alike() {
    let dir = tempfile::tempdir().unwrap();
    let mut results = Vec::new();
    for c in [
        BagCompression::Zstd,
        BagCompression::Lz4,
        BagCompression::None,
    ] {
        let bag = dir.path().join(format!("{c:?}.mcap"));
        write_bag(&bag, &CloudLayout::xyzi_f32(), 6, &odom_times(9.0, 11.0), c);
        let info = placemap::io::bag::Bag::open(&bag).unwrap().info().unwrap();
        assert!(info.from_summary);
        assert_eq!(info.messages, 6 + 41);
        let (kf, _) = read_all(spec(&bag)).unwrap();
        results.push(
            kf.iter()
                .map(|k| (k.cloud.points.clone(), k.pose.to_kitti(), k.time))
                .collect::<Vec<_>>(),
        );
    }
    assert_eq!(results[0].len(), 6);
    assert_eq!(results[0], results[1]);
    assert_eq!(results[0], results[2]);
}

#[test]
fn poses_are_slerped_between_messages_and_a_gap_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let bag = dir.path().join("gap.mcap");
    // odometry from 10.0 s to 10.3 s, then nothing until 11.5 s
    let mut odom = odom_times(10.05, 10.3);
    odom.extend(odom_times(11.5, 12.0));
    write_bag(
        &bag,
        &CloudLayout::xyzi_f32(),
        20,
        &odom,
        BagCompression::Zstd,
    );
    let err = read_all(spec(&bag)).unwrap_err().to_string();
    // scans at 10.0 (before the first pose: skipped), 10.1 … 10.3, then 10.4
    assert!(
        err.contains("gap.mcap")
            && err.contains("topic /points, message 4")
            && err.contains("gap of the poses (/odom) from 10.300 to 11.500 s"),
        "{err}"
    );
    let mut s = spec(&bag);
    s.max_gap = 2.0;
    let (kf, skipped) = read_all(s).unwrap();
    assert_eq!(skipped.no_pose, 1, "the scan at 10.0 s precedes every pose");
    assert_eq!(kf.len(), 19);
    // 1 m/s along x: the pose at a scan's stamp is its time
    for k in &kf {
        assert!((k.pose.translation().x - k.time).abs() < 1e-9, "{k:?}");
    }
    // --every keeps a keyframe every 0.45 m travelled: every fifth scan
    let mut s = spec(&bag);
    s.max_gap = 2.0;
    s.every = Some(0.45);
    let (kf, skipped) = read_all(s).unwrap();
    assert_eq!((kf.len(), skipped.spacing), (4, 15), "{skipped:?}");
    let kept: Vec<f64> = kf.iter().map(|k| (k.time * 10.0).round() / 10.0).collect();
    assert_eq!(kept, [10.1, 10.6, 11.1, 11.6]);
}

#[test]
fn tf_chains_and_static_extrinsics_place_the_lidar() {
    let dir = tempfile::tempdir().unwrap();
    let bag = dir.path().join("tf.mcap");
    let extrinsic = Pose::from_parts(
        Vector3::new(0.5, 0.0, 1.8),
        UnitQuaternion::from_euler_angles(0.0, 0.0, 0.1),
    );
    let odom_in_map = pose_x(100.0, std::f64::consts::FRAC_PI_2);
    {
        let mut w = BagWriter::create(&bag, BagCompression::Lz4).unwrap();
        let stat = [
            StampedPose {
                header: header(0, "base_link"),
                child_frame_id: "lidar".into(),
                pose: extrinsic,
            },
            StampedPose {
                header: header(0, "map"),
                child_frame_id: "odom".into(),
                pose: odom_in_map,
            },
        ];
        w.write("/tf_static", MessageType::TfMessage, 0, &encode_tf(&stat))
            .unwrap();
        for t in odom_times(9.0, 11.0) {
            let ns = (t * 1e9).round() as i64;
            let tf = StampedPose {
                header: header(ns, "odom"),
                child_frame_id: "base_link".into(),
                pose: pose_x(t, 0.0),
            };
            w.write("/tf", MessageType::TfMessage, ns as u64, &encode_tf(&[tf]))
                .unwrap();
            let ps = StampedPose {
                header: header(ns, "map"),
                child_frame_id: String::new(),
                pose: pose_x(t, 0.0),
            };
            w.write(
                "/slam",
                MessageType::PoseStamped,
                ns as u64,
                &encode_pose_stamped(&ps),
            )
            .unwrap();
        }
        let msg = encode_pointcloud2(
            &header(10 * S, "lidar"),
            &points(),
            &CloudLayout::xyzi_f32(),
        );
        w.write("/points", MessageType::PointCloud2, 10 * S as u64, &msg)
            .unwrap();
        w.finish().unwrap();
    }
    let mut s = spec(&bag);
    s.poses = PoseSource::Topic("/tf".into());
    let err = read_all(s.clone()).unwrap_err().to_string();
    assert!(err.contains("--frames"), "{err}");
    s.frames = Some(("map".into(), "base_link".into()));
    let (kf, _) = read_all(s.clone()).unwrap();
    let want = odom_in_map * pose_x(10.0, 0.0) * extrinsic;
    let got = kf[0].pose;
    assert!(
        (got.translation() - want.translation()).norm() < 1e-9
            && (got.inverse() * want).rotation_angle_deg() < 1e-7,
        "{got:?} against {want:?}"
    );
    // an explicit extrinsic replaces /tf_static's
    s.extrinsic = Some(Pose::identity());
    let (kf, _) = read_all(s).unwrap();
    let want = odom_in_map * pose_x(10.0, 0.0);
    assert!((kf[0].pose.translation() - want.translation()).norm() < 1e-9);
    // a PoseStamped names no body: its poses are the LiDAR's
    let mut s = spec(&bag);
    s.poses = PoseSource::Topic("/slam".into());
    let (kf, _) = read_all(s).unwrap();
    assert!((kf[0].pose.translation() - Vector3::new(10.0, 0.0, 0.0)).norm() < 1e-9);
    // and it is the bag's one PoseStamped topic, so it is the default
    let (auto, _) = read_all(spec(&bag)).unwrap();
    assert_eq!(auto[0].pose, kf[0].pose);
}

#[test]
fn a_bag_written_by_the_reference_writer_is_read() {
    // tests/fixtures/ros2/reference_lz4.mcap: written by mcap-ros2-support
    // (bench/peers/mcap_check.py write): lz4 chunks, an organized 4 × 3
    // cloud of big-endian FLOAT64 x y z with padding and one NaN point,
    // PoseStamped on /pose at 100, 101, 102, 103 s; scans at 100.5 s, ….
    let bag =
        PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/ros2/reference_lz4.mcap");
    let info = common::placemap_json(["info", bag.to_str().unwrap(), "--json"]);
    let topics = info["topics"].as_array().unwrap();
    assert_eq!(topics.len(), 2, "{info}");
    assert_eq!(topics[0]["name"], "/points");
    assert_eq!(topics[0]["type"], "sensor_msgs/msg/PointCloud2");
    assert_eq!(topics[0]["messages"], 3);
    assert_eq!(
        (info["start"].as_f64(), info["end"].as_f64()),
        (Some(100.0), Some(103.0))
    );
    // 1 s between poses: past the default limit
    let err = read_all(spec(&bag)).unwrap_err().to_string();
    assert!(
        err.contains("topic /points, message 0") && err.contains("--max-gap"),
        "{err}"
    );
    let mut s = spec(&bag);
    s.max_gap = 1.5;
    let (kf, _) = read_all(s).unwrap();
    assert_eq!(kf.len(), 3);
    for (k, want_x) in kf.iter().zip([1.0, 3.0, 5.0]) {
        assert!(
            (k.pose.translation().x - want_x).abs() < 1e-9,
            "{:?}",
            k.pose
        );
        assert_eq!(k.cloud.len(), 11);
        assert_eq!(k.cloud.points[4], [4.0, 8.0, 4.5]);
        assert_eq!(k.cloud.points[5], [6.0, 12.0, 6.5], "point 5 was NaN");
        assert_eq!(k.cloud.intensity.as_ref().unwrap()[5], 60.0);
    }
}

#[test]
fn a_truncated_bag_is_refused_or_salvaged() {
    let dir = tempfile::tempdir().unwrap();
    let bag = dir.path().join("whole.mcap");
    // small chunks, so that a cut loses one chunk, not the file's only one
    write_bag_chunked(
        &bag,
        &CloudLayout::xyzi_f32(),
        10,
        &odom_times(9.0, 11.0),
        BagCompression::None,
        2048,
    );
    let bytes = std::fs::read(&bag).unwrap();
    let cut = dir.path().join("cut.mcap");
    std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();
    let err = read_all(spec(&cut)).unwrap_err().to_string();
    assert!(
        err.contains("cut.mcap") && err.contains("truncated") && err.contains("--salvage"),
        "{err}"
    );
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_placemap"))
        .args(["info", cut.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("truncated"));
    let mut s = spec(&cut);
    s.salvage = true;
    let (kf, _) = read_all(s).unwrap();
    assert!((1..10).contains(&kf.len()), "{} scans salvaged", kf.len());
    // not an MCAP file at all
    let txt = dir.path().join("not.mcap");
    std::fs::write(&txt, b"hello").unwrap();
    let err = read_all(spec(&txt)).unwrap_err().to_string();
    assert!(err.contains("not an MCAP file"), "{err}");
}

/// The sessions of a map, from REST.
fn sessions(server: &Server, map: &str) -> Vec<serde_json::Value> {
    let r = server.http("GET", &format!("/v1/maps/{map}/sessions"), None, b"");
    let v: serde_json::Value = serde_json::from_slice(&r.body).unwrap();
    v["sessions"].as_array().unwrap().clone()
}

#[test]
fn a_simulated_bag_and_a_pcd_folder_relocalize_as_the_kitti_folder_does() {
    let Some(data) = common::shared_data() else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let ds = dir.path().join("sim");
    let bag = dir.path().join("sim.mcap");
    let poses = data.join("kitti/poses");
    let sim = common::placemap_json([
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
        "--mcap",
        bag.to_str().unwrap(),
        "--json",
    ]);
    assert_eq!(sim["bags"][0]["scans"], 9, "{sim}");
    let info = common::placemap_json(["info", bag.to_str().unwrap(), "--json"]);
    let names: Vec<&str> = info["topics"]
        .as_array()
        .unwrap()
        .iter()
        .map(|t| t["name"].as_str().unwrap())
        .collect();
    assert_eq!(names, ["/odom", "/points", "/tf_static"], "{info}");
    // the same scans as PCD files named by their stamps, with a TUM file
    let pcd = dir.path().join("pcd");
    std::fs::create_dir(&pcd).unwrap();
    let kitti = placemap::dataset::Dataset::open(&ds, None).unwrap();
    let mut tum = placemap::Trajectory::default();
    let mut times = Vec::new();
    for f in kitti.frames() {
        let f = f.unwrap();
        let t = f.time.unwrap();
        placemap::io::write_pcd(
            &pcd.join(format!("{t:.6}.pcd")),
            &f.cloud,
            &[],
            placemap::io::PcdData::Binary,
        )
        .unwrap();
        tum.poses.push(f.pose.unwrap());
        times.push(t);
    }
    tum.times = Some(times);
    tum.write_tum(&pcd.join("poses.txt")).unwrap();

    // the query: frame 12 of the same drive, between the maps' frames 10 and 15
    let held = dir.path().join("held");
    common::placemap_stdout([
        "simulate",
        "--trajectory",
        poses.join("00.txt").to_str().unwrap(),
        "--calib",
        poses.join("Tr_00-02.txt").to_str().unwrap(),
        "--out",
        held.to_str().unwrap(),
        "--frames",
        "12..13",
    ]);
    let query = held.join("velodyne/000000.bin");
    let truth = placemap::Trajectory::read(&held.join("poses.txt"), None)
        .unwrap()
        .poses[0];

    let server = Server::start(&dir.path().join("store"), &[]);
    let addr = server.grpc.to_string();
    let ingest = |source: &Path, map: &str, extra: &[&str]| {
        let mut args = vec![
            "ingest",
            source.to_str().unwrap(),
            "--map",
            map,
            "--grpc-addr",
            &addr,
            "--json",
        ];
        args.extend_from_slice(extra);
        common::placemap_json(args)
    };
    let a = ingest(&ds, "kitti", &[]);
    assert_eq!(a["keyframes"], 9, "{a}");
    let b = ingest(
        &bag,
        "bag",
        &["--topic", "/points", "--pose-topic", "/odom"],
    );
    assert_eq!(
        (b["keyframes"].as_u64(), b["complete"].as_bool()),
        (Some(9), Some(true)),
        "{b}"
    );
    let c = ingest(&pcd, "pcd", &[]);
    assert_eq!(c["keyframes"], 9, "{c}");
    // the frames are ~4 m apart: a keyframe every 15 m keeps fewer
    let d = ingest(&bag, "every", &["--every", "15"]);
    assert!(
        d["keyframes"].as_u64().unwrap() < 9 && d["skipped"]["spacing"].as_u64().unwrap() > 0,
        "{d}"
    );

    let reloc = |map: &str| {
        common::placemap_json([
            "relocalize",
            query.to_str().unwrap(),
            "--map",
            map,
            "--grpc-addr",
            &addr,
            "--json",
        ])
    };
    let (rk, rb, rp) = (reloc("kitti"), reloc("bag"), reloc("pcd"));
    let m: Vec<f64> = serde_json::from_value(rk["pose"].clone()).unwrap();
    let (rot, te) = common::pose_error(&m, &truth);
    assert!(rot < 1.0 && te < 0.3, "{rot:.3}°, {te:.3} m: {rk}");
    // the same answer from the same scans and poses, however they came:
    // the bag's poses went through a quaternion and an extrinsic (1e-15),
    // the TUM file's through 9 printed digits
    let first_keyframe = |map: &str| {
        let s = sessions(&server, map);
        let r = server.http(
            "GET",
            &format!("/v1/maps/{map}/sessions/{}/keyframes", s[0]["id"]),
            None,
            b"",
        );
        let v: serde_json::Value = serde_json::from_slice(&r.body).unwrap();
        v["keyframes"][0]["id"].as_i64().unwrap()
    };
    let base = first_keyframe("kitti");
    for (name, r, tol) in [("bag", &rb, 1e-9), ("pcd", &rp, 1e-6)] {
        let answers = |r: &serde_json::Value, base: i64| -> Vec<(i64, f64, Vec<f64>)> {
            std::iter::once(r)
                .chain(r["alternatives"].as_array().unwrap())
                .map(|a| {
                    (
                        a["keyframe"].as_i64().unwrap() - base,
                        a["confidence"].as_f64().unwrap(),
                        serde_json::from_value(a["pose"].clone()).unwrap(),
                    )
                })
                .collect()
        };
        let (want, got) = (answers(&rk, base), answers(r, first_keyframe(name)));
        assert_eq!(want.len(), got.len(), "{name}: {r}");
        for (w, g) in want.iter().zip(&got) {
            assert_eq!(w.0, g.0, "{name}: the same keyframe of the session");
            assert!(
                (w.1 - g.1).abs() <= tol,
                "{name}: confidence {} against {}",
                g.1,
                w.1
            );
            assert!(
                w.2.iter().zip(&g.2).all(|(a, b)| (a - b).abs() <= tol),
                "{name}: {:?} against {:?}",
                g.2,
                w.2
            );
        }
    }

    // a bag that breaks mid-way leaves its session incomplete, never indexed
    let broken = dir.path().join("broken.mcap");
    {
        let mut w = BagWriter::create(&broken, BagCompression::Zstd).unwrap();
        let mut odom_done = false;
        for f in kitti.frames().take(4) {
            let f = f.unwrap();
            let ns = (f.time.unwrap() * 1e9).round() as i64;
            if !odom_done {
                for k in 0..60 {
                    let t = ns + k * S / 10;
                    let m = StampedPose {
                        header: header(t, "map"),
                        child_frame_id: "velodyne".into(),
                        pose: f.pose.unwrap(),
                    };
                    w.write(
                        "/odom",
                        MessageType::Odometry,
                        t as u64,
                        &encode_odometry(&m),
                    )
                    .unwrap();
                }
                odom_done = true;
            }
            let pts: Vec<[f64; 4]> = f
                .cloud
                .points
                .iter()
                .map(|p| [p[0] as f64, p[1] as f64, p[2] as f64, 0.0])
                .collect();
            let l = if f.index >= 2 {
                layout(&[("x", 0, 7), ("y", 4, 7)], 16, false) // no z: the third scan fails
            } else {
                CloudLayout::xyzi_f32()
            };
            let msg = encode_pointcloud2(&header(ns, "velodyne"), &pts, &l);
            w.write("/points", MessageType::PointCloud2, ns as u64, &msg)
                .unwrap();
        }
        w.finish().unwrap();
    }
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_placemap"))
        .args([
            "ingest",
            broken.to_str().unwrap(),
            "--map",
            "broken",
            "--grpc-addr",
            &addr,
        ])
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(
        stderr.contains("topic /points, message 2") && stderr.contains("no z field"),
        "{stderr}"
    );
    let s = sessions(&server, "broken");
    assert_eq!(s.len(), 1);
    assert_eq!(s[0]["complete"], false, "{s:?}");
    server.stop();
}

#[test]
fn pcd_and_ply_folders_meet_their_poses_by_stem_or_order() {
    use placemap::dataset::Dataset;
    let dir = tempfile::tempdir().unwrap();
    let cloud = placemap::PointCloud::from_points(vec![[1.0, 2.0, 3.0], [4.0, 5.0, 6.5]]);
    let kitti_poses = |n: usize| placemap::Trajectory {
        poses: (0..n).map(|i| pose_x(i as f64, 0.0)).collect(),
        times: None,
    };
    let write = |d: &Path, names: &[&str], poses: &placemap::Trajectory, tum: bool| {
        std::fs::create_dir_all(d).unwrap();
        for n in names {
            placemap::io::write_cloud(&d.join(n), &cloud, Default::default()).unwrap();
        }
        if tum {
            poses.write_tum(&d.join("poses.txt")).unwrap();
        } else {
            poses.write_kitti(&d.join("poses.txt")).unwrap();
        }
    };
    // frame numbers, not all of them, PLY and PCD mixed
    let d = dir.path().join("numbers");
    write(&d, &["3.pcd", "1.ply"], &kitti_poses(5), false);
    let ds = Dataset::open(&d, None).unwrap();
    let idx: Vec<usize> = ds.scans.iter().map(|s| s.0).collect();
    assert_eq!(idx, [1, 3]);
    assert_eq!(ds.load(1).unwrap().pose.unwrap().translation().x, 3.0);
    // names that are neither: by order, when the counts agree
    let d = dir.path().join("order");
    write(
        &d,
        &["scan_b.pcd", "scan_a.pcd", "scan_c.pcd"],
        &kitti_poses(3),
        false,
    );
    let ds = Dataset::open(&d, None).unwrap();
    assert!(ds.scans[0].1.ends_with("scan_a.pcd"));
    assert_eq!(ds.load(2).unwrap().pose.unwrap().translation().x, 2.0);
    // and when they do not, an error that says why
    let d = dir.path().join("short");
    write(&d, &["scan_a.pcd", "scan_b.pcd"], &kitti_poses(3), false);
    let err = Dataset::open(&d, None).unwrap_err().to_string();
    assert!(err.contains("2 scans and 3 poses"), "{err}");
    // stamps: matched to a TUM file's times
    let d = dir.path().join("stamps");
    let mut tum = kitti_poses(4);
    tum.times = Some(vec![1e9 + 0.1, 1e9 + 0.2, 1e9 + 0.3, 1e9 + 0.4]);
    write(
        &d,
        &["1000000000.300000.pcd", "1000000000.100000.pcd"],
        &tum,
        true,
    );
    let ds = Dataset::open(&d, None).unwrap();
    let idx: Vec<usize> = ds.scans.iter().map(|s| s.0).collect();
    assert_eq!(idx, [0, 2]);
}

#[test]
fn the_extrinsic_flag_takes_twelve_numbers_spaced_or_comma_separated() {
    let bag =
        PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/ros2/reference_lz4.mcap");
    let run = |extrinsic: &[&str]| {
        let mut args = vec![
            bag.to_str().unwrap(),
            "--map",
            "m",
            "--grpc-addr",
            "127.0.0.1:1",
        ];
        args.push("--extrinsic");
        args.extend_from_slice(extrinsic);
        let out = std::process::Command::new(env!("CARGO_BIN_EXE_placemap"))
            .arg("ingest")
            .args(&args)
            .output()
            .unwrap();
        assert!(!out.status.success());
        String::from_utf8_lossy(&out.stderr).to_string()
    };
    let identity = "1 0 0 0 0 1 0 0 0 0 1 -0.5";
    // a good extrinsic gets as far as the (absent) server
    for e in [
        identity.split(' ').collect::<Vec<_>>(),
        vec!["1,0,0,0,0,1,0,0,0,0,1,-0.5"],
    ] {
        let err = run(&e);
        assert!(
            err.contains("unavailable") && !err.contains("extrinsic"),
            "{e:?}: {err}"
        );
    }
    let err = run(&["1,0,0"]);
    assert!(err.contains("--extrinsic takes 12 numbers"), "{err}");
    let err = run(&["2,0,0,0,0,1,0,0,0,0,1,0"]);
    assert!(err.contains("rotation") || err.contains("invalid"), "{err}");
}
