//! The map service end to end, without a transport: a simulated session
//! along KITTI 00 goes in, a held-out scan is found and relocalized against
//! the ground truth, and everything is still there after a restart.

use crate::common;

use placemap::error::Error;
use placemap::pose::Pose;
use placemap::service::MapService;

#[test]
fn a_map_keeps_the_parameters_it_was_made_with() {
    let Some(data) = common::shared_data() else {
        return;
    };
    let cloud = placemap::io::read_cloud(&data.join("kitti/00/velodyne/000000.bin")).unwrap();
    let dir = tempfile::tempdir().unwrap();
    {
        // a map from a build whose voxel was 1 m: written as that build would
        let store = placemap::store::SledStore::open(dir.path()).unwrap();
        use placemap::store::Store;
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
