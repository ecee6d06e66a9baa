//! Real KITTI and Ouster data from `../shared/data`: every scan reads, and
//! the pose chain (camera → LiDAR) gives KITTI's known relative motions.

use crate::common;

use placemap::dataset::Dataset;
use placemap::io::read_kitti_bin;
use placemap::pose::{Trajectory, read_calib_tr, revisit_frames};
use placemap::{Error, Pose};

#[test]
fn all_real_scans_read() {
    let Some(data) = common::shared_data() else {
        return;
    };
    let mut n = 0;
    for dir in ["kitti/00/velodyne", "ouster/os1-128", "ouster/single"] {
        for entry in std::fs::read_dir(data.join(dir)).unwrap() {
            let path = entry.unwrap().path();
            if path.extension().is_some_and(|e| e == "bin") {
                let c = read_kitti_bin(&path).unwrap();
                assert!(c.len() > 50_000, "{}: {} points", path.display(), c.len());
                let b = c.bounds().unwrap();
                assert!(b.max[0] - b.min[0] > 20.0, "{}", path.display());
                n += 1;
            }
        }
    }
    assert_eq!(n, 16 + 3 + 2);
}

#[test]
fn kitti_00_relative_pose_94_95() {
    let Some(data) = common::shared_data() else {
        return;
    };
    let t = common::kitti_lidar_poses(&data, "00");
    assert_eq!(t.len(), 4541);
    let rel = t.poses[94].inverse() * t.poses[95];
    let d = rel.translation().norm();
    assert!((d - 0.474).abs() < 0.01, "94→95: {d}");
    // in the LiDAR frame the car moves forward along x
    assert!(rel.translation().x > 0.45, "{:?}", rel.translation());
    let rel = t.poses[198].inverse() * t.poses[199];
    assert!((rel.translation().norm() - 0.514).abs() < 0.01);
}

#[test]
fn separate_tr_files_agree_with_calib() {
    let Some(data) = common::shared_data() else {
        return;
    };
    let a = read_calib_tr(&data.join("kitti/00/calib.txt")).unwrap();
    let b = read_calib_tr(&data.join("kitti/poses/Tr_00-02.txt")).unwrap();
    assert!((a - b).norm() < 1e-12);
}

#[test]
fn dataset_over_the_shared_layout() {
    let Some(data) = common::shared_data() else {
        return;
    };
    // kitti/00 with poses in the sibling kitti/poses/00.txt
    let ds = Dataset::open(&data.join("kitti"), Some("00")).unwrap();
    assert_eq!(ds.len(), 16);
    assert!(ds.calib.is_some());
    let frames: Vec<_> = ds.frames().collect::<Result<_, Error>>().unwrap();
    assert_eq!(frames.last().unwrap().index, 199);
    let (a, b) = (&frames[12], &frames[13]);
    assert_eq!((a.index, b.index), (94, 95));
    let rel = a.pose.unwrap().inverse() * b.pose.unwrap();
    assert!((rel.translation().norm() - 0.474).abs() < 0.01);
    assert!((b.time.unwrap() - a.time.unwrap() - 0.1).abs() < 0.01);
}

#[test]
fn real_trajectories_have_their_known_revisits() {
    let Some(data) = common::shared_data() else {
        return;
    };
    let t = common::kitti_lidar_poses(&data, "00");
    let pos = t.positions();
    // the data README: 804 frames within 5 m of a pose > 100 frames earlier
    assert_eq!(revisit_frames(&pos, 5.0, 100).len(), 804);
    assert!((t.length() - 3724.0).abs() < 5.0, "{}", t.length());
    // 08's figure (345) is on the ground plane: camera-frame x and z. 08
    // climbs and dips, so in 3-D fewer frames qualify.
    let t8 = Trajectory::read(&data.join("kitti/poses/08.txt"), None).unwrap();
    let flat: Vec<_> = t8
        .positions()
        .iter()
        .map(|p| nalgebra::Vector3::new(p.x, 0.0, p.z))
        .collect();
    assert_eq!(revisit_frames(&flat, 5.0, 100).len(), 345);
    assert_eq!(revisit_frames(&t8.positions(), 5.0, 100).len(), 315);
}

#[test]
fn ouster_and_mulran_poses_read() {
    let Some(data) = common::shared_data() else {
        return;
    };
    let o = Trajectory::read(&data.join("ouster/os1-128/poses.txt"), None).unwrap();
    assert_eq!(o.len(), 3);
    let step = (o.poses[0].inverse() * o.poses[1]).translation().norm();
    assert!((step - 0.245).abs() < 0.005, "{step}");
    let k1 = Trajectory::read(&data.join("mulran/kaist01_poses.txt"), None).unwrap();
    assert_eq!(k1.len(), 8226);
    let p: Pose = k1.poses[0];
    assert!(p.translation().norm().is_finite());
}
