//! P_G on real KITTI scans and on simulated scans whose true ground is known.

use crate::common;

use placemap::ground::{GroundConfig, GroundProbability};
use placemap::io::read_kitti_bin;
use placemap::sim::raycast::Class;
use placemap::sim::{LidarModel, SensorPreset, Simulator};

#[test]
fn real_scans_have_a_plausible_ground() {
    let Some(data) = common::shared_data() else {
        return;
    };
    let mut g = GroundProbability::new(GroundConfig::default()).unwrap();
    for name in ["000000", "000094", "000198"] {
        let c = read_kitti_bin(&data.join(format!("kitti/00/velodyne/{name}.bin"))).unwrap();
        let p = g.estimate(&c);
        assert_eq!(p.len(), c.len());
        let frac = p.iter().filter(|&&v| v > 0.5).count() as f64 / c.len() as f64;
        assert!((0.3..0.7).contains(&frac), "{name}: ground fraction {frac}");
        // almost nothing above the sensor is ground (Patchwork++ too lets a
        // few flat, upright patches through, mostly far away)
        let high = c
            .points
            .iter()
            .zip(&p)
            .filter(|(q, v)| q[2] > 0.0 && **v > 0.5)
            .count();
        assert!(
            high < c.len() / 500,
            "{name}: {high} points above the sensor"
        );
        // the road just ahead of the car is
        let road: Vec<f32> = c
            .points
            .iter()
            .zip(&p)
            .filter(|(q, _)| (5.0..9.0).contains(&q[0]) && q[1].abs() < 1.5 && q[2] < -1.4)
            .map(|(_, &v)| v)
            .collect();
        let good = road.iter().filter(|&&v| v > 0.5).count() as f64 / road.len() as f64;
        assert!(
            road.len() > 100 && good > 0.95,
            "{name}: {good} of {} road points",
            road.len()
        );
    }
}

#[test]
fn agrees_with_the_simulators_ground_truth() {
    let Some(data) = common::shared_data() else {
        return;
    };
    let t = common::kitti_lidar_poses(&data, "00");
    let sim = Simulator::new(&t, LidarModel::preset(SensorPreset::Hdl64), 0, true);
    let mut g = GroundProbability::new(GroundConfig::default()).unwrap();
    let (mut tp, mut fp, mut fneg) = (0usize, 0usize, 0usize);
    for i in (200..260).step_by(6) {
        let s = sim.scan(&sim.render_pose(&t.poses[i]), t.time(i), i as u64);
        let p = g.estimate(&s.cloud);
        for ((q, &v), &c) in s.cloud.points.iter().zip(&p).zip(&s.labels) {
            let r = q[0].hypot(q[1]);
            if !(3.0..60.0).contains(&r) {
                continue;
            }
            match (v > 0.5, c == Class::Ground) {
                (true, true) => tp += 1,
                (true, false) => fp += 1,
                (false, true) => fneg += 1,
                _ => {}
            }
        }
    }
    let f1 = 2.0 * tp as f64 / (2 * tp + fp + fneg) as f64;
    assert!(f1 > 0.9, "F1 {f1} (tp {tp}, fp {fp}, fn {fneg})");
}
