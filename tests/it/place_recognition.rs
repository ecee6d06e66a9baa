//! `placemap eval place-recognition` end to end on a small simulated loop
//! driven twice, once each way round, through the real binary.

use std::process::Command;

use crate::common::block_loop;
use placemap::sim::{SimulateJob, simulate_dataset};

#[test]
fn a_reverse_loop_is_recognised() {
    let tmp = tempfile::tempdir().unwrap();
    let traj_file = tmp.path().join("loop.txt");
    block_loop().write_kitti(&traj_file).unwrap();
    let mut sensor = placemap::sim::LidarModel::preset(placemap::sim::SensorPreset::Hdl64);
    sensor.azimuth_steps = 900;
    let out = tmp.path().join("seq");
    simulate_dataset(
        &SimulateJob {
            trajectory: traj_file,
            sessions: Vec::new(),
            calib: None,
            out: out.clone(),
            sensor,
            seed: 11,
            stride: 1,
            frames: (0, None),
            moving_cars: true,
            overview: None,
            odometry_drift: None,
        },
        false,
    )
    .unwrap();
    let run = |extra: &[&str]| {
        let o = Command::new(env!("CARGO_BIN_EXE_placemap"))
            .args(["eval", "place-recognition", "--json", "--dataset"])
            .arg(&out)
            .args(extra)
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        serde_json::from_slice::<serde_json::Value>(&o.stdout).unwrap()
    };
    let plot = tmp.path().join("pr.png");
    let v = run(&["--full-search", "--plot", plot.to_str().unwrap()]);
    for k in [
        "protocol1_ap",
        "protocol2_ap",
        "max_f1",
        "recall_at_1",
        "recall_at_5",
    ] {
        let x = v[k].as_f64().unwrap_or(-1.0);
        assert!((0.0..=1.0).contains(&x), "{k} = {x}");
    }
    // the second lap (reverse) revisits every place of the first
    assert!(
        v["queries_with_loop"].as_u64().unwrap() > 150,
        "{}",
        v["queries_with_loop"]
    );
    assert!(v["recall_at_5"].as_f64().unwrap() > 0.5, "{v}");
    assert!(v["protocol1_ap"].as_f64().unwrap() > 0.3, "{v}");
    assert!(std::fs::metadata(&plot).unwrap().len() > 1000);
    // brute force finds at least what the two-stage index finds
    let b = run(&["--full-search", "--brute-force", "--skip-protocol2"]);
    assert!(b["recall_at_1"].as_f64().unwrap() >= v["recall_at_1"].as_f64().unwrap() - 1e-9);
    assert!(b["protocol2_ap"].is_null());
}
