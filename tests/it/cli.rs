//! The `placemap` binary end to end: its interface contract and its errors.

use crate::common;

use std::process::Command;

fn placemap() -> Command {
    Command::new(env!("CARGO_BIN_EXE_placemap"))
}

fn json_of(out: &std::process::Output) -> serde_json::Value {
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).unwrap()
}

#[test]
fn info_scan_json_has_points() {
    let Some(data) = common::shared_data() else {
        return;
    };
    let out = placemap()
        .args(["info", "--json"])
        .arg(data.join("kitti/00/velodyne/000094.bin"))
        .output()
        .unwrap();
    let v = json_of(&out);
    let n = std::fs::metadata(data.join("kitti/00/velodyne/000094.bin"))
        .unwrap()
        .len()
        / 16;
    assert_eq!(v["points"].as_u64().unwrap(), n);
    assert_eq!(v["fields"], serde_json::json!(["x", "y", "z", "intensity"]));
}

#[test]
fn simulate_then_info_and_convert() {
    let Some(data) = common::shared_data() else {
        return;
    };
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("sim");
    let st = placemap()
        .args([
            "simulate", "--sensor", "os1-128", "--seed", "3", "--stride", "5", "--frames",
            "200..230", "--json",
        ])
        .arg("--trajectory")
        .arg(data.join("kitti/poses/00.txt"))
        .arg("--calib")
        .arg(data.join("kitti/00/calib.txt"))
        .arg("--out")
        .arg(&out)
        .arg("--overview")
        .arg(tmp.path().join("overview.png"))
        .output()
        .unwrap();
    let report = json_of(&st);
    assert!(
        std::fs::metadata(tmp.path().join("overview.png"))
            .unwrap()
            .len()
            > 1000
    );
    assert_eq!(report["frames"], 6);
    for f in [
        "poses.txt",
        "calib.txt",
        "times.txt",
        "sim.json",
        "velodyne/000005.bin",
    ] {
        assert!(out.join(f).is_file(), "{f} missing");
    }
    assert!(!out.join("velodyne/000006.bin").exists());
    let v = json_of(
        &placemap()
            .args(["info", "--json"])
            .arg(&out)
            .output()
            .unwrap(),
    );
    assert_eq!(v["frames"], 6);
    assert_eq!(v["revisits"], 0);
    let meta: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("sim.json")).unwrap()).unwrap();
    assert_eq!(
        meta["source_frames"],
        serde_json::json!([200, 205, 210, 215, 220, 225])
    );
    assert_eq!(meta["sensor"]["name"], "os1-128");
    // convert to PCD and back to .bin without losing points
    let scan = out.join("velodyne/000000.bin");
    let pcd = tmp.path().join("s.pcd");
    let back = tmp.path().join("s.bin");
    assert!(
        placemap()
            .arg("convert")
            .arg(&scan)
            .arg(&pcd)
            .args(["--pcd-data", "binary-compressed"])
            .status()
            .unwrap()
            .success()
    );
    assert!(
        placemap()
            .arg("convert")
            .arg(&pcd)
            .arg(&back)
            .status()
            .unwrap()
            .success()
    );
    assert_eq!(std::fs::read(&scan).unwrap(), std::fs::read(&back).unwrap());
}

#[test]
fn info_on_a_trajectory_counts_revisits() {
    let Some(data) = common::shared_data() else {
        return;
    };
    let v = json_of(
        &placemap()
            .args(["info", "--json"])
            .arg(data.join("kitti/poses/00.txt"))
            .output()
            .unwrap(),
    );
    assert_eq!(v["poses"], 4541);
    assert!(v["revisits"].as_u64().unwrap() > 700);
}

#[test]
fn reader_errors_exit_nonzero_and_name_the_file() {
    let tmp = tempfile::tempdir().unwrap();
    let bad = tmp.path().join("broken.bin");
    std::fs::write(&bad, [0u8; 17]).unwrap();
    let out = placemap().arg("info").arg(&bad).output().unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("broken.bin") && err.contains("multiple of 16"),
        "{err}"
    );
    let out = placemap()
        .arg("convert")
        .arg(&bad)
        .arg(tmp.path().join("x.pcd"))
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(
        !tmp.path().join("x.pcd").exists(),
        "no partial output after a read error"
    );
    let poses = tmp.path().join("poses.txt");
    std::fs::write(&poses, "1 2 3\n").unwrap();
    let out = placemap()
        .args(["simulate", "--out"])
        .arg(tmp.path().join("o"))
        .arg("--trajectory")
        .arg(&poses)
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("poses.txt") && err.contains("neither KITTI"),
        "{err}"
    );
}
