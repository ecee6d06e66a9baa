//! The dashboard at `/`, in a real headless Chromium (Debian's, driven by
//! playwright-core from `tests/browser`): a keyed server with a two-session
//! map and three lookups; the page must ask for the key, then show the
//! map, its sessions, every keyframe on the plot, each relocalization as
//! an arrow coloured by its confidence, the query log and live metrics.
//! The screenshot lands in `target/tmp/dashboard.png`.

use crate::common;

use std::path::{Path, PathBuf};
use std::process::Command;

use common::server::{Server, http_with_key, kitti_bytes, pose_param};
use placemap::sim::{LidarModel, SensorPreset, Simulator};

const ADMIN: &str = "dash-admin";
const READ: &str = "dash-viewer";

/// Chromium and the node driver, or `None` (a skip) off CI; under CI
/// (`CI=true`, where `.ci/run` installs both) their absence fails.
fn browser() -> Option<(PathBuf, PathBuf)> {
    let chromium = PathBuf::from(
        std::env::var("PLACEMAP_CHROMIUM").unwrap_or_else(|_| "/usr/bin/chromium".into()),
    );
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/browser");
    let driver = dir.join("node_modules/playwright-core");
    let node = Command::new("node").arg("--version").output().is_ok();
    if chromium.is_file() && driver.is_dir() && node {
        return Some((chromium, dir.join("dashboard.mjs")));
    }
    let why = format!(
        "the browser test needs {} (apt-get install chromium), node, and {} (npm ci in tests/browser)",
        chromium.display(),
        driver.display()
    );
    if std::env::var("CI").is_ok_and(|v| v == "true" || v == "1") {
        panic!("CI=true but {why}");
    }
    eprintln!("skipping: {why}");
    None
}

fn send(server: &Server, method: &str, path: &str, key: &str, body: &[u8]) -> serde_json::Value {
    let kind = (!body.is_empty()).then_some("application/octet-stream");
    let r = http_with_key(server.rest, method, path, Some(key), kind, body);
    assert!(
        r.status < 300,
        "{method} {path}: {} {}",
        r.status,
        String::from_utf8_lossy(&r.body)
    );
    r.json().unwrap_or(serde_json::Value::Null)
}

#[test]
fn the_dashboard_shows_maps_tracks_queries_and_metrics_in_chromium() {
    let Some(data) = common::shared_data() else {
        return;
    };
    let Some((chromium, script)) = browser() else {
        return;
    };
    let traj = common::kitti_lidar_poses(&data, "00");
    let sim = Simulator::new(&traj, LidarModel::preset(SensorPreset::Hdl64), 0, false);
    let scan = |i: usize| {
        let p = sim.render_pose(&traj.poses[i]);
        (p, sim.scan(&p, traj.time(i), i as u64).cloud)
    };
    let dir = tempfile::tempdir().unwrap();
    let server = Server::start(
        dir.path(),
        &[("PLACEMAP_ADMIN_KEYS", ADMIN), ("PLACEMAP_READ_KEYS", READ)],
    );
    send(
        &server,
        "POST",
        "/v1/maps",
        ADMIN,
        br#"{"name": "kitti00", "sensor": "hdl64"}"#,
    );
    // the start of the drive, and the revisit 4 400 frames later
    let sessions: [Vec<usize>; 2] = [
        (0..=90).step_by(10).collect(),
        (4440..=4500).step_by(12).collect(),
    ];
    let mut keyframes = Vec::new();
    for frames in &sessions {
        let made = http_with_key(
            server.rest,
            "POST",
            "/v1/maps/kitti00/sessions",
            Some(ADMIN),
            Some("application/json"),
            br#"{"source": "tests/it/dashboard.rs"}"#,
        );
        let s = made.json().unwrap()["session"].as_u64().unwrap();
        for &i in frames {
            let (p, cloud) = scan(i);
            let path = format!(
                "/v1/maps/kitti00/sessions/{s}/keyframes?pose={}&time={}",
                pose_param(&p),
                traj.time(i)
            );
            let kf = send(&server, "POST", &path, ADMIN, &kitti_bytes(&cloud));
            keyframes.push(kf["keyframe"].as_u64().unwrap());
        }
        send(
            &server,
            "POST",
            &format!("/v1/maps/kitti00/sessions/{s}/complete"),
            ADMIN,
            b"",
        );
    }
    // two relocalizations (one in the map, one from far off it) and a query
    let mut confidences = Vec::new();
    for i in [45, 2300] {
        let (_, cloud) = scan(i);
        let r = send(
            &server,
            "POST",
            "/v1/maps/kitti00/relocalize?k=3",
            READ,
            &kitti_bytes(&cloud),
        );
        let pose: Vec<f64> = serde_json::from_value(r["pose"].clone()).unwrap();
        confidences.push((r["confidence"].as_f64().unwrap(), pose));
    }
    let (_, cloud) = scan(4491);
    send(
        &server,
        "POST",
        "/v1/maps/kitti00/query?k=3",
        READ,
        &kitti_bytes(&cloud),
    );

    let shot = Path::new(env!("CARGO_TARGET_TMPDIR")).join("dashboard.png");
    let _ = std::fs::remove_file(&shot);
    let run = Command::new("node")
        .arg(&script)
        .arg(format!("http://{}/", server.rest))
        .arg(&shot)
        .arg(READ)
        .arg("2")
        .env("PLACEMAP_CHROMIUM", &chromium)
        .output()
        .unwrap();
    assert!(
        run.status.success(),
        "the browser script failed: {}",
        String::from_utf8_lossy(&run.stderr)
    );
    let page: serde_json::Value =
        serde_json::from_slice(run.stdout.trim_ascii()).expect("one JSON line from the script");
    eprintln!("{page:#}");
    eprintln!("screenshot: {}", shot.display());

    // it asked for the key, and nothing broke on the page
    assert_eq!(page["authShown"], true);
    assert_eq!(page["pageErrors"].as_array().unwrap().len(), 0, "{page}");
    // Chromium reports the 401s before the key as console errors; nothing else
    for e in page["console"].as_array().unwrap() {
        assert!(e.as_str().unwrap().contains("401"), "console error: {e}");
    }
    assert!(page["status"].as_str().unwrap().starts_with("ready"));
    // the map, selected, and both sessions complete with their counts
    assert_eq!(page["maps"], serde_json::json!(["kitti00"]));
    assert_eq!(page["selected"], serde_json::json!(["kitti00"]));
    let rows = page["sessions"].as_array().unwrap();
    assert_eq!(rows.len(), 2);
    for (row, frames) in rows.iter().zip(&sessions) {
        assert_eq!(row[3], frames.len().to_string());
        assert_eq!(row[4], "complete");
    }
    // one path a session, every keyframe a dot
    let lines: Vec<usize> = serde_json::from_value(page["polylines"].clone()).unwrap();
    assert_eq!(lines, sessions.iter().map(Vec::len).collect::<Vec<_>>());
    let mut dots: Vec<u64> = serde_json::from_value(page["keyframes"].clone()).unwrap();
    dots.sort_unstable();
    assert_eq!(dots, keyframes);
    // each relocalization drawn, coloured by its confidence, tied to its match
    let markers = page["markers"].as_array().unwrap();
    assert_eq!(markers.len(), 2);
    assert_eq!(page["matches"], 2);
    for m in markers {
        let title = m["title"].as_str().unwrap();
        let (conf, pose) = confidences
            .iter()
            .find(|(c, _)| title.contains(&format!("confidence {c:.2}")))
            .unwrap_or_else(|| panic!("{title} matches no answer {confidences:?}"));
        let class = if *conf >= 0.7 {
            "good"
        } else if *conf >= 0.3 {
            "mid"
        } else {
            "bad"
        };
        assert!(m["class"].as_str().unwrap().ends_with(class), "{m}");
        let at = format!("({:.1}, {:.1}) m", pose[3], pose[7]);
        assert!(title.contains(&at), "{title} is not at {at}");
    }
    // the revisit of frame 45 (in the map) is confident
    assert!(confidences[0].0 >= 0.7, "{confidences:?}");
    assert_eq!(page["highlighted"], true);
    // the log, newest first
    let log = page["queries"].as_array().unwrap();
    let kinds: Vec<&str> = log.iter().map(|r| r[3].as_str().unwrap()).collect();
    assert_eq!(kinds, ["query", "relocalize", "relocalize"]);
    // live metrics from /metrics
    let metrics = &page["metrics"];
    assert_eq!(metrics["maps"], "1");
    assert_eq!(metrics["index_keyframes"], keyframes.len().to_string());
    assert_eq!(metrics["keyframes_ingested"], keyframes.len().to_string());
    assert!(metrics["relocalize_p50"].as_str().unwrap().ends_with(" ms"));
    assert!(metrics["query_p50"].as_str().unwrap().ends_with(" ms"));
    assert!(
        metrics["batch_mean"]
            .as_str()
            .unwrap()
            .parse::<f64>()
            .unwrap()
            >= 1.0
    );
    // the disk, from the same metrics
    assert_eq!(metrics["writable"], "taken");
    let disk = metrics["disk_free"].as_str().unwrap();
    assert!(disk.ends_with("(reserve 512 MiB)"), "{disk}");
    let png = std::fs::read(&shot).unwrap();
    assert!(
        png.starts_with(b"\x89PNG") && png.len() > 20_000,
        "{}",
        png.len()
    );
    server.stop();
}
