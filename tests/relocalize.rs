//! The relocalization core on real KITTI pairs: no prior pose, any heading.

mod common;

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
