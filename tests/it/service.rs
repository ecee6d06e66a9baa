//! The map service end to end, without a transport: a simulated session
//! along KITTI 00 goes in, a held-out scan is found and relocalized against
//! the ground truth, and everything is still there after a restart.

use crate::common;

use placemap::error::Error;
use placemap::pose::Pose;
use placemap::service::MapService;
use placemap::sim::{LidarModel, SensorPreset, Simulator};

fn pose_error(a: &[f64; 12], b: &Pose) -> (f64, f64) {
    let e = b.inverse() * Pose::from_kitti(a);
    (e.rotation_angle_deg(), e.translation().norm())
}

#[test]
fn ingest_query_relocalize_and_restart() {
    let Some(data) = common::shared_data() else {
        return;
    };
    let t = common::kitti_lidar_poses(&data, "00");
    let sim = Simulator::new(&t, LidarModel::preset(SensorPreset::Hdl64), 0, false);
    let scan = |i: usize| {
        let pose = sim.render_pose(&t.poses[i]);
        (pose, sim.scan(&pose, t.time(i), i as u64).cloud)
    };
    let dir = tempfile::tempdir().unwrap();
    let held_out = 62;
    let truth = scan(held_out).0;
    let first_answer = {
        let svc = MapService::open(dir.path()).unwrap();
        svc.create_map("sim-00", "hdl64").unwrap();
        assert!(matches!(
            svc.create_map("sim-00", "hdl64"),
            Err(Error::AlreadyExists(_))
        ));
        assert!(matches!(
            svc.create_map("other", "velodyne-9000"),
            Err(Error::InvalidArgument(_))
        ));
        let s = svc.start_session("sim-00", "test").unwrap();
        let mut ids = Vec::new();
        for i in (0..=120).step_by(10) {
            let (pose, cloud) = scan(i);
            ids.push(
                svc.add_keyframe("sim-00", s.id, &cloud, pose, t.time(i))
                    .unwrap()
                    .id,
            );
        }
        // nothing is indexed until the session completes
        assert_eq!(svc.map("sim-00").unwrap().indexed_keyframes, 0);
        let (_, q) = scan(held_out);
        assert!(matches!(
            svc.relocalize("sim-00", &q, Some(3)),
            Err(Error::NotFound(_))
        ));
        svc.complete_session("sim-00", s.id).unwrap();
        assert_eq!(svc.map("sim-00").unwrap().indexed_keyframes, ids.len());
        // bad k, unknown map
        assert!(matches!(
            svc.query("sim-00", &q, Some(0)),
            Err(Error::InvalidArgument(_))
        ));
        assert!(matches!(
            svc.query("sim-00", &q, Some(10_000)),
            Err(Error::InvalidArgument(_))
        ));
        assert!(matches!(
            svc.query("nope", &q, Some(3)),
            Err(Error::NotFound(_))
        ));
        // the held-out scan sits between keyframes 60 and 70
        let found = svc.query("sim-00", &q, Some(3)).unwrap();
        assert_eq!(found.len(), 3);
        assert!(
            found[..2]
                .iter()
                .any(|c| c.keyframe == ids[6] || c.keyframe == ids[7]),
            "{found:?}"
        );
        let r = svc.relocalize("sim-00", &q, Some(3)).unwrap();
        let (rot, te) = pose_error(&r.pose, &truth);
        assert!(rot < 1.0 && te < 0.3, "{rot}° {te} m: {r:?}");
        assert!(r.confidence > 0.5, "{r:?}");
        assert_eq!(r.alternatives.len(), 2);
        r
    };
    // a restart: the index comes back from the store, and so does the answer
    let svc = MapService::open(dir.path()).unwrap();
    assert_eq!(svc.opened.1, 13);
    let maps = svc.maps();
    assert_eq!(maps.len(), 1);
    assert_eq!(maps[0].indexed_keyframes, 13);
    assert!(svc.sessions("sim-00").unwrap()[0].complete);
    let (_, q) = scan(held_out);
    let r = svc.relocalize("sim-00", &q, Some(3)).unwrap();
    assert_eq!(r.keyframe, first_answer.keyframe);
    let (rot, te) = pose_error(&r.pose, &truth);
    assert!(rot < 1.0 && te < 0.3, "after restart: {rot}° {te} m");
    svc.delete_map("sim-00").unwrap();
    assert!(svc.maps().is_empty());
    assert!(matches!(svc.map("sim-00"), Err(Error::NotFound(_))));
}

#[test]
fn a_map_keeps_the_parameters_it_was_made_with() {
    let Some(data) = common::shared_data() else {
        return;
    };
    let cloud = placemap::io::read_cloud(&data.join("kitti/00/velodyne/000000.bin")).unwrap();
    let dir = tempfile::tempdir().unwrap();
    {
        // a map from a build whose voxel was 1 m: written as that build would
        let store = placemap::store::Store::open(dir.path()).unwrap();
        let params = placemap::service::MapParams {
            voxel: 1.0,
            ..Default::default()
        };
        store
            .create_map("coarse", "hdl64", &toml::to_string(&params).unwrap())
            .unwrap();
    }
    let svc = MapService::open(dir.path()).unwrap();
    svc.create_map("fine", "hdl64").unwrap();
    assert_eq!(svc.map("coarse").unwrap().params.voxel, 1.0);
    assert_eq!(svc.map("fine").unwrap().params.voxel, 0.5);
    let mut points = Vec::new();
    for map in ["coarse", "fine"] {
        let s = svc.start_session(map, "test").unwrap();
        let id = svc
            .add_keyframe(map, s.id, &cloud, Pose::identity(), 0.0)
            .unwrap()
            .id;
        points.push(svc.keyframe(map, id).unwrap().cloud_points);
    }
    // a 1 m grid keeps far fewer voxels than a 0.5 m one
    assert!(points[0] * 2 < points[1], "{points:?}");
}

#[test]
fn tracks_place_every_keyframe_and_thin_evenly() {
    let Some(data) = common::shared_data() else {
        return;
    };
    let cloud = placemap::io::read_cloud(&data.join("kitti/00/velodyne/000000.bin")).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let svc = MapService::open(dir.path()).unwrap();
    svc.create_map("m", "hdl64").unwrap();
    let at = |x: f64, y: f64, yaw: f64| {
        let c = yaw.cos();
        let s = yaw.sin();
        Pose::from_kitti(&[c, -s, 0.0, x, s, c, 0.0, y, 0.0, 0.0, 1.0, 0.0])
    };
    // one complete session of 8 along x, one open session of 3 along y
    let a = svc.start_session("m", "a").unwrap();
    for i in 0..8 {
        svc.add_keyframe("m", a.id, &cloud, at(i as f64 * 2.0, 0.0, 0.1), 0.0)
            .unwrap();
    }
    svc.complete_session("m", a.id).unwrap();
    let b = svc.start_session("m", "b").unwrap();
    for i in 0..3 {
        svc.add_keyframe("m", b.id, &cloud, at(-1.0, 5.0 + i as f64, -1.5), 0.0)
            .unwrap();
    }
    let all = svc.tracks("m", Some(1000)).unwrap();
    assert_eq!(all.bounds, Some([-1.0, 0.0, 14.0, 7.0]));
    assert_eq!(all.tracks.len(), 2);
    let (ta, tb) = (&all.tracks[0], &all.tracks[1]);
    assert_eq!((ta.session, ta.complete, ta.keyframes), (a.id, true, 8));
    assert_eq!((tb.session, tb.complete, tb.keyframes), (b.id, false, 3));
    for (i, p) in ta.points.iter().enumerate() {
        assert!(
            (p[1] - i as f64 * 2.0).abs() < 1e-9 && p[2].abs() < 1e-9,
            "{p:?}"
        );
        assert!((p[3] - 0.1).abs() < 1e-9, "{p:?}");
    }
    assert!(tb.points.iter().all(|p| (p[3] + 1.5).abs() < 1e-9));
    // ids rise along each track
    assert!(ta.points.windows(2).all(|w| w[0][0] < w[1][0]));
    // thinned to 6 of 11: a stride of 3 (2 gives 7), and each track keeps its end
    let thin = svc.tracks("m", Some(6)).unwrap();
    assert_eq!((thin.stride, thin.truncated), (3, false));
    let xs: Vec<f64> = thin.tracks[0].points.iter().map(|p| p[1]).collect();
    assert_eq!(xs, [0.0, 6.0, 12.0, 14.0]);
    let ys: Vec<f64> = thin.tracks[1].points.iter().map(|p| p[2]).collect();
    assert_eq!(ys, [5.0, 7.0]);
    // never more than asked: with room for 3, only the first session fits
    let tight = svc.tracks("m", Some(3)).unwrap();
    assert!(tight.truncated);
    assert_eq!(tight.tracks.len(), 1);
    assert_eq!(tight.tracks[0].points.len(), 2);
    assert_eq!(all.stride, 1);
    assert_eq!(thin.bounds, all.bounds);
    assert_eq!(thin.tracks[0].keyframes, 8);
    for bad in [0, placemap::service::MAX_TRACK_POINTS + 1] {
        assert!(matches!(
            svc.tracks("m", Some(bad)),
            Err(Error::InvalidArgument(_))
        ));
    }
    assert!(matches!(
        svc.tracks("none", Some(10)),
        Err(Error::NotFound(_))
    ));
}
