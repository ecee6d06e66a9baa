//! The simulator along the real KITTI 00 trajectory: deterministic, writes
//! a dataset that reads back with the same revisits as the real trajectory,
//! looks like a KITTI scan, and shows the same world on a revisit.

use crate::common;

use std::collections::HashSet;
use std::path::Path;

use placemap::dataset::Dataset;
use placemap::pose::{Trajectory, revisit_frames};
use placemap::sim::raycast::Class;
use placemap::sim::{LidarModel, SensorPreset, SimulateJob, Simulator, simulate_dataset};

fn job(
    data: &Path,
    out: &Path,
    sensor: LidarModel,
    seed: u64,
    frames: (usize, Option<usize>),
    stride: usize,
) -> SimulateJob {
    SimulateJob {
        trajectory: data.join("kitti/poses/00.txt"),
        sessions: Vec::new(),
        calib: Some(data.join("kitti/00/calib.txt")),
        out: out.to_path_buf(),
        sensor,
        seed,
        stride,
        frames,
        moving_cars: true,
        overview: None,
        odometry_drift: None,
    }
}

#[test]
fn same_seed_same_bytes_other_seed_other_world() {
    let Some(data) = common::shared_data() else {
        return;
    };
    let tmp = tempfile::tempdir().unwrap();
    let run = |name: &str, seed: u64| {
        let out = tmp.path().join(name);
        simulate_dataset(
            &job(
                &data,
                &out,
                common::tiny_sensor(),
                seed,
                (100, Some(103)),
                1,
            ),
            false,
        )
        .unwrap();
        out
    };
    let (a, b, c) = (run("a", 7), run("b", 7), run("c", 8));
    for k in 0..3 {
        let f = format!("velodyne/{k:06}.bin");
        let (x, y, z) = (
            std::fs::read(a.join(&f)).unwrap(),
            std::fs::read(b.join(&f)).unwrap(),
            std::fs::read(c.join(&f)).unwrap(),
        );
        assert_eq!(x, y, "frame {k} differs between identical runs");
        assert_ne!(x, z, "frame {k} is the same under another seed");
    }
    // the poses are the trajectory's whatever the seed, up to the height at
    // which each world's road carries the sensor
    let (pa, pc) = (
        Trajectory::read(&a.join("poses.txt"), None).unwrap(),
        Trajectory::read(&c.join("poses.txt"), None).unwrap(),
    );
    for (x, y) in pa.poses.iter().zip(&pc.poses) {
        assert!((x.translation().xy() - y.translation().xy()).norm() < 1e-9);
        assert!((x.translation().z - y.translation().z).abs() < 0.3);
    }
}

#[test]
fn dataset_reads_back_with_the_real_revisits() {
    let Some(data) = common::shared_data() else {
        return;
    };
    let tmp = tempfile::tempdir().unwrap();
    let mut sensor = common::tiny_sensor();
    sensor.elevations_deg.truncate(4);
    sensor.azimuth_steps = 90;
    let out = tmp.path().join("s00");
    let report = simulate_dataset(&job(&data, &out, sensor, 0, (0, None), 2), false).unwrap();
    assert_eq!(report.frames, 2271);
    let ds = Dataset::open(&out, None).unwrap();
    assert_eq!(ds.len(), 2271);
    let traj = ds.trajectory.as_ref().unwrap();
    let real = common::kitti_lidar_poses(&data, "00");
    // every written pose is the real LiDAR pose of its source frame, but for
    // its height, which sits the sensor on the simulated road
    let mut lift = Vec::new();
    for (k, p) in traj.poses.iter().enumerate() {
        let (a, b) = (p.translation(), real.poses[2 * k].translation());
        assert!((a.xy() - b.xy()).norm() < 1e-6, "frame {k}");
        assert!(p.0.rotation.angle_to(&real.poses[2 * k].0.rotation) < 1e-9);
        lift.push((a.z - b.z).abs());
    }
    let mean = lift.iter().sum::<f64>() / lift.len() as f64;
    let max = lift.iter().copied().fold(0.0, f64::max);
    assert!(
        mean < 0.2 && max < 2.5,
        "height adjustment: mean {mean}, max {max}"
    );
    assert!((traj.time(10) - 2.0 * real.time(10)).abs() < 0.05);
    // at stride 2 the 50-frame rule is 25 frames; the count halves
    let sim = revisit_frames(&traj.positions(), 4.0, 25).len() as f64;
    let full = revisit_frames(&real.positions(), 4.0, 50).len() as f64;
    assert!(
        (sim - full / 2.0).abs() / (full / 2.0) < 0.05,
        "sim {sim}, real {full}"
    );
}

/// KITTI 08 passes its streets twice with metres of drift in height: every
/// frame must still see its surroundings (a sensor under the road sees none).
#[test]
fn no_frame_of_08_is_empty() {
    let Some(data) = common::shared_data() else {
        return;
    };
    let t = common::kitti_lidar_poses(&data, "08");
    let sim = Simulator::new(&t, common::tiny_sensor(), 0, true);
    let rays = common::tiny_sensor().rays();
    for i in (0..t.len()).step_by(7) {
        let n = sim
            .scan(&sim.render_pose(&t.poses[i]), t.time(i), i as u64)
            .cloud
            .len();
        assert!(n > rays / 3, "frame {i}: {n} points of {rays} rays");
    }
}

#[test]
fn scans_look_like_kitti() {
    let Some(data) = common::shared_data() else {
        return;
    };
    let t = common::kitti_lidar_poses(&data, "00");
    let sim = Simulator::new(&t, LidarModel::preset(SensorPreset::Hdl64), 0, true);
    for i in [300, 1500, 3000] {
        let s = sim.scan(&sim.render_pose(&t.poses[i]), t.time(i), i as u64);
        let n = s.cloud.len();
        assert!((80_000..135_000).contains(&n), "frame {i}: {n} points");
        let ground = s.labels.iter().filter(|&&c| c == Class::Ground).count() as f64 / n as f64;
        assert!((0.3..0.75).contains(&ground), "frame {i}: ground {ground}");
        let classes: HashSet<_> = s.labels.iter().copied().collect();
        assert!(classes.len() >= 4, "frame {i}: {classes:?}");
        let far = s
            .cloud
            .points
            .iter()
            .filter(|p| p[0].hypot(p[1]) > 50.0)
            .count();
        assert!(far > 200, "frame {i}: {far} points beyond 50 m");
        let ring = s.cloud.ring.as_ref().unwrap();
        assert_eq!(*ring.iter().max().unwrap(), 63);
    }
}

/// The fraction of `b`'s points (world frame) within a 0.4 m voxel of one of `a`'s.
fn overlap(a: &[[f32; 3]], b: &[[f32; 3]]) -> f64 {
    let key = |p: &[f32; 3]| {
        [
            (p[0] / 0.4).floor() as i32,
            (p[1] / 0.4).floor() as i32,
            (p[2] / 0.4).floor() as i32,
        ]
    };
    let set: HashSet<[i32; 3]> = a.iter().map(key).collect();
    let near = |k: [i32; 3]| {
        (-1..=1).any(|dx| {
            (-1..=1).any(|dy| (-1..=1).any(|dz| set.contains(&[k[0] + dx, k[1] + dy, k[2] + dz])))
        })
    };
    b.iter().filter(|p| near(key(p))).count() as f64 / b.len() as f64
}

#[test]
fn a_revisit_sees_the_same_world() {
    let Some(data) = common::shared_data() else {
        return;
    };
    let t = common::kitti_lidar_poses(&data, "00");
    let pos = t.positions();
    // a loop closure of 00: the frame near 4450 that comes back to the start
    let j = 4450;
    let i = (0..j - 1000)
        .min_by(|&a, &b| {
            (pos[a] - pos[j])
                .norm()
                .total_cmp(&(pos[b] - pos[j]).norm())
        })
        .unwrap();
    assert!((pos[i] - pos[j]).norm() < 4.0);
    let sim = Simulator::new(&t, LidarModel::preset(SensorPreset::Hdl64), 3, false);
    let world = |k: usize| {
        let pose = sim.render_pose(&t.poses[k]);
        let s = sim.scan(&pose, t.time(k), k as u64);
        s.cloud
            .points
            .iter()
            .map(|p| pose.transform_point(*p))
            .collect::<Vec<_>>()
    };
    let (a, b) = (world(i), world(j));
    let same = overlap(&a, &b);
    assert!(
        same > 0.6,
        "revisit {i}/{j}: only {same:.2} of the points agree"
    );
    let far = world(2000);
    let other = overlap(&a, &far);
    assert!(other < 0.1, "unrelated frames overlap {other:.2}");
}
