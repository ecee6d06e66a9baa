//! The relocalization core on real KITTI pairs: no prior pose, any heading.

use crate::common;

use placemap::ground::{GroundConfig, GroundProbability};
use placemap::io::read_kitti_bin;
use placemap::pose::Pose;
use placemap::relocalize::{Relocalizer, RelocalizerConfig, Weighting};

#[test]
fn turned_round_pair_registers_with_nfc() {
    let Some(data) = common::shared_data() else {
        return;
    };
    let t = common::kitti_lidar_poses(&data, "00");
    let truth = t.poses[94].inverse() * t.poses[95];
    let a = read_kitti_bin(&data.join("kitti/00/velodyne/000095.bin")).unwrap();
    let b = read_kitti_bin(&data.join("kitti/00/velodyne/000094.bin")).unwrap();
    // turn the source round by 180° and shift it: the answer must undo it
    let delta = Pose::from_parts(
        nalgebra::Vector3::new(-2.5, 1.5, 0.0),
        nalgebra::UnitQuaternion::from_euler_angles(0.0, 0.0, std::f64::consts::PI),
    );
    let mut moved = a.clone();
    moved
        .points
        .iter_mut()
        .for_each(|p| *p = delta.transform_point(*p));
    let gt = truth * delta.inverse();
    let reloc = Relocalizer::new(RelocalizerConfig {
        weighting: Weighting::Nfc,
        ..Default::default()
    });
    let mut g = GroundProbability::new(GroundConfig::default()).unwrap();
    let tb = reloc.prepare(&b, &mut g).unwrap();
    let qa = reloc.prepare(&moved, &mut g).unwrap();
    // the right keyframe among a wrong one: it must rank first, confidently
    let wrong = reloc
        .prepare(
            &read_kitti_bin(&data.join("kitti/00/velodyne/000198.bin")).unwrap(),
            &mut g,
        )
        .unwrap();
    let (answers, _) = reloc.relocalize(&qa, &[&wrong, &tb]).unwrap();
    let best = answers[0];
    assert_eq!(best.candidate, 1);
    let err = gt.inverse() * best.pose;
    assert!(
        err.rotation_angle_deg() < 1.0,
        "rotation error {}",
        err.rotation_angle_deg()
    );
    assert!(
        err.translation().norm() < 0.3,
        "translation error {}",
        err.translation().norm()
    );
    assert!(
        best.confidence > 0.4 && answers[1].confidence < 0.3,
        "{answers:?}"
    );
}

#[test]
fn register_and_eval_registration_cli() {
    let Some(data) = common::shared_data() else {
        return;
    };
    let d = data.join("kitti/00/velodyne");
    let v = common::placemap_json([
        "register".as_ref(),
        d.join("000199.bin").as_os_str(),
        d.join("000198.bin").as_os_str(),
        "--json".as_ref(),
    ]);
    let m: Vec<f64> = v["transform"]
        .as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap())
        .collect();
    assert_eq!(m.len(), 12);
    assert!((m[3].hypot(m[7]) - 0.51).abs() < 0.1, "{m:?}");
    assert!(v["confidence"].as_f64().unwrap() > 0.4);
    let kitti = data.join("kitti");
    let v = common::placemap_json([
        "eval".as_ref(),
        "registration".as_ref(),
        "--seq".as_ref(),
        "00".as_ref(),
        "--pairs".as_ref(),
        "199:198".as_ref(),
        "--json".as_ref(),
        "--dataset".as_ref(),
        kitti.as_os_str(),
    ]);
    for k in ["pairs", "success_rate", "rme_deg", "tme_m", "ms_per_pair"] {
        assert!(v[k].is_number(), "{k} missing: {v}");
    }
    assert_eq!(v["success_rate"], 1.0);
}

#[test]
fn reverse_revisits_on_simulated_08_register_and_the_kabsch_start_alone_does_not_always() {
    let Some(data) = common::shared_data() else {
        return;
    };
    use placemap::sim::{LidarModel, SensorPreset, Simulator};
    let t = common::kitti_lidar_poses(&data, "08");
    let sim = Simulator::new(&t, LidarModel::preset(SensorPreset::Hdl64), 0, true);
    // 08 drives its loops the other way round: these revisits face ~180°
    // apart, 1–4 m apart, along façades that look alike
    let pairs = [(1411usize, 799usize), (1466, 740), (1659, 226)];
    let scan = |i: usize| {
        let pose = sim.render_pose(&t.poses[i]);
        (pose, sim.scan(&pose, t.time(i), i as u64).cloud)
    };
    let mut kabsch_only_failed = 0;
    for (i, j) in pairs {
        let ((pi, a), (pj, b)) = (scan(i), scan(j));
        let gt = pj.inverse() * pi;
        assert!(gt.yaw().abs() > 2.0, "{i}→{j} is not a reverse revisit");
        for seeds in [3, 0] {
            let reloc = Relocalizer::new(RelocalizerConfig {
                seeds,
                ..Default::default()
            });
            let mut g = GroundProbability::new(GroundConfig::default()).unwrap();
            let (qa, tb) = (
                reloc.prepare(&a, &mut g).unwrap(),
                reloc.prepare(&b, &mut g).unwrap(),
            );
            let (answers, _) = reloc.relocalize(&qa, &[&tb]).unwrap();
            let err = gt.inverse() * answers[0].pose;
            let ok = err.rotation_angle_deg() < 1.0 && err.translation().norm() < 0.3;
            if seeds > 0 {
                assert!(
                    ok,
                    "{i}→{j}: {:.2}°, {:.2} m",
                    err.rotation_angle_deg(),
                    err.translation().norm()
                );
                assert!(answers[0].confidence > 0.4, "{:?}", answers[0]);
            } else if !ok {
                kabsch_only_failed += 1;
            }
        }
    }
    // the seeds are what makes these work: without them most fail
    assert!(
        kabsch_only_failed >= 2,
        "{kabsch_only_failed} of 3 failed unseeded"
    );
}
