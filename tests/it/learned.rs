//! Learned features end to end: `placemap train` writes a model that
//! resumes exactly, both evaluations take it, and the server builds and
//! relocalizes on a map with the shipped default model.

use std::path::Path;
use std::process::Command;

use crate::common;
use crate::common::server::{Server, http, kitti_bytes, pose_param};
use placemap::Pose;
use placemap::sim::{LidarModel, SensorPreset, SimulateJob, Simulator, simulate_dataset};

/// The block loop, simulated small (once per test that needs it).
fn tiny_dataset(dir: &Path) -> std::path::PathBuf {
    let traj_file = dir.join("loop.txt");
    common::block_loop().write_kitti(&traj_file).unwrap();
    let out = dir.join("seq");
    simulate_dataset(
        &SimulateJob {
            trajectory: traj_file,
            sessions: Vec::new(),
            calib: None,
            out: out.clone(),
            sensor: common::tiny_sensor(),
            seed: 5,
            stride: 2,
            frames: (0, None),
            moving_cars: false,
            overview: None,
            odometry_drift: None,
        },
        false,
    )
    .unwrap();
    out
}

fn train(data: &Path, out: &Path, steps: usize, extra: &[&str]) -> serde_json::Value {
    let steps = steps.to_string();
    let mut args = vec![
        "train",
        "--json",
        "--dataset",
        data.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--steps",
        &steps,
        "--batch",
        "3",
        "--keypoints",
        "48",
        "--k",
        "8",
        "--clusters",
        "4",
        "--checkpoint-every",
        "4",
    ];
    args.extend_from_slice(extra);
    common::placemap_json(args)
}

#[test]
fn training_writes_a_model_that_resumes_exactly_and_evaluates() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tiny_dataset(tmp.path());
    let straight = tmp.path().join("straight");
    let r = train(&data, &straight, 8, &[]);
    assert_eq!(r["steps"], 8);
    assert!(r["last"]["total"].as_f64().unwrap().is_finite());
    for ext in ["bpk", "json", "png", "optim.bpk"] {
        let f = straight.with_extension(ext);
        assert!(f.is_file(), "{} was not written", f.display());
    }
    let meta: serde_json::Value =
        serde_json::from_slice(&std::fs::read(straight.with_extension("json")).unwrap()).unwrap();
    assert_eq!(meta["step"], 8);
    assert_eq!(meta["training"]["weighting"], "nfc");
    assert_eq!(meta["config"]["k"], 8);
    assert_eq!(
        meta["metrics"]["history"]["losses"]
            .as_array()
            .unwrap()
            .len(),
        8
    );

    // the same run again is the same model, and so is one stopped at step
    // 4 and resumed to 8 (the files differ: burn's parameter ids are fresh
    // each run; the losses and the outputs are what must agree)
    let again = tmp.path().join("again");
    train(&data, &again, 8, &[]);
    let resumed = tmp.path().join("resumed");
    let r = train(&data, &resumed, 8, &["--stop-at", "4"]);
    assert_eq!(
        (r["steps"].as_u64(), r["stopped_early"].as_bool()),
        (Some(4), Some(true))
    );
    let r = train(&data, &resumed, 8, &["--resume"]);
    assert_eq!(r["steps"], 8);
    let losses = |p: &Path| -> Vec<serde_json::Value> {
        let m: serde_json::Value =
            serde_json::from_slice(&std::fs::read(p.with_extension("json")).unwrap()).unwrap();
        m["metrics"]["history"]["losses"]
            .as_array()
            .unwrap()
            .clone()
    };
    assert_eq!(
        losses(&straight),
        losses(&again),
        "training is not repeatable"
    );
    assert_eq!(
        losses(&straight),
        losses(&resumed),
        "a resumed run went elsewhere"
    );
    let features = |p: &Path| {
        use placemap::features::LocalFeatures;
        let m = placemap::learned::LearnedModel::load(p.to_str().unwrap()).unwrap();
        let pts: Vec<[f32; 3]> = (0..300)
            .map(|i| {
                let f = i as f32;
                [
                    (f * 0.37).sin() * 8.0,
                    (f * 0.11).cos() * 6.0,
                    (f * 0.05).sin(),
                ]
            })
            .collect();
        m.compute(&pts, None, &[0, 50, 299])
    };
    let f = features(&straight);
    assert_eq!(f.len(), 3 * 64);
    assert_eq!(f, features(&resumed));
    // another seed and weighting is another model
    let other = tmp.path().join("other");
    train(&data, &other, 4, &["--seed", "9", "--weighting", "uniform"]);
    assert_ne!(f, features(&other));

    // both evaluations take --model
    let model = straight.to_str().unwrap();
    let v = common::placemap_json([
        "eval",
        "place-recognition",
        "--json",
        "--skip-protocol2",
        "--dataset",
        data.to_str().unwrap(),
        "--model",
        model,
    ]);
    assert!(
        v["descriptor"].as_str().unwrap().starts_with("learned"),
        "{v}"
    );
    assert!(v["queries"].as_u64().unwrap() > 0);
    let v = common::placemap_json([
        "eval",
        "registration",
        "--json",
        "--max-pairs",
        "3",
        "--dataset",
        data.to_str().unwrap(),
        "--model",
        model,
    ]);
    assert_eq!(v["pairs"], 3, "{v}");

    // a device this build lacks is refused before any work
    let o = Command::new(env!("CARGO_BIN_EXE_placemap"))
        .args(["train", "--device", "cuda", "--out"])
        .arg(tmp.path().join("cuda"))
        .arg("--dataset")
        .arg(&data)
        .output()
        .unwrap();
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("cuda"));

    // a model file that is not one is a clear error
    std::fs::write(tmp.path().join("bad.bpk"), b"not a model").unwrap();
    std::fs::copy(straight.with_extension("json"), tmp.path().join("bad.json")).unwrap();
    let o = Command::new(env!("CARGO_BIN_EXE_placemap"))
        .args(["eval", "registration", "--max-pairs", "1", "--dataset"])
        .arg(&data)
        .arg("--model")
        .arg(tmp.path().join("bad"))
        .output()
        .unwrap();
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("model") && err.contains("bad"), "{err}");
}

fn ok(r: &common::server::Http, what: &str) -> serde_json::Value {
    assert!(
        r.status < 300,
        "{what}: {} {}",
        r.status,
        String::from_utf8_lossy(&r.body)
    );
    r.json().unwrap_or(serde_json::Value::Null)
}

/// Makes map `name`, uploads `frames` as one session and completes it;
/// returns the map's summary and the keyframe ids.
fn build_map(
    server: &Server,
    name: &str,
    frames: impl Iterator<Item = usize>,
    scan: &dyn Fn(usize) -> (Pose, placemap::PointCloud, f64),
) -> (serde_json::Value, Vec<u64>) {
    let body = format!(r#"{{"name": "{name}", "sensor": "hdl64"}}"#);
    let map = ok(
        &server.http(
            "POST",
            "/v1/maps",
            Some("application/json"),
            body.as_bytes(),
        ),
        "create",
    );
    let s = ok(
        &server.http(
            "POST",
            &format!("/v1/maps/{name}/sessions"),
            Some("application/json"),
            br#"{"source": "tests/it/learned.rs"}"#,
        ),
        "session",
    )["session"]
        .as_u64()
        .unwrap();
    let mut ids = Vec::new();
    for i in frames {
        let (p, cloud, time) = scan(i);
        let path = format!(
            "/v1/maps/{name}/sessions/{s}/keyframes?pose={}&time={time}",
            pose_param(&p)
        );
        let kf = ok(
            &server.http(
                "POST",
                &path,
                Some("application/octet-stream"),
                &kitti_bytes(&cloud),
            ),
            "keyframe",
        );
        ids.push(kf["keyframe"].as_u64().unwrap());
    }
    ok(
        &server.http(
            "POST",
            &format!("/v1/maps/{name}/sessions/{s}/complete"),
            None,
            b"",
        ),
        "complete",
    );
    (map, ids)
}

#[test]
fn a_server_with_the_default_model_builds_and_relocalizes_a_learned_map() {
    let Some(data) = common::shared_data() else {
        return;
    };
    let traj = common::kitti_lidar_poses(&data, "00");
    let sim = Simulator::new(&traj, LidarModel::preset(SensorPreset::Hdl64), 3, false);
    let scan = |i: usize| {
        let p = sim.render_pose(&traj.poses[i]);
        (p, sim.scan(&p, traj.time(i), i as u64).cloud)
    };
    let dir = tempfile::tempdir().unwrap();
    let server = Server::start(
        dir.path(),
        &[
            ("PLACEMAP_MODEL", "default"),
            ("PLACEMAP_RETRIEVAL", "netvlad"),
        ],
    );
    let timed = |i: usize| {
        let (p, c) = scan(i);
        (p, c, traj.time(i))
    };
    let (map, ids) = build_map(&server, "learned", (0..=100).step_by(10), &timed);
    assert_eq!(map["params"]["model"]["source"], "default", "{map}");
    let first = ids.first().copied();
    let kf = ok(
        &server.http(
            "GET",
            &format!("/v1/maps/learned/keyframes/{}", first.unwrap()),
            None,
            b"",
        ),
        "keyframe summary",
    );
    assert_eq!(kf["feature_dim"], 64, "{kf}");
    assert_eq!(kf["keypoints"], 512, "{kf}");

    // a scan between keyframes 40 and 50, turned as the vehicle drove
    let (truth, cloud) = scan(44);
    let r = ok(
        &server.http(
            "POST",
            "/v1/maps/learned/relocalize?k=3",
            Some("application/octet-stream"),
            &kitti_bytes(&cloud),
        ),
        "relocalize",
    );
    let got: Vec<f64> = serde_json::from_value(r["pose"].clone()).unwrap();
    let got = Pose::from_kitti(&got.try_into().unwrap());
    let err = truth.inverse() * got;
    assert!(
        err.translation().norm() < 0.5 && err.rotation_angle_deg() < 2.0,
        "off by {:.2} m, {:.2}°: {r}",
        err.translation().norm(),
        err.rotation_angle_deg()
    );
    assert!(r["confidence"].as_f64().unwrap() > 0.5, "{r}");
    let q = ok(
        &server.http(
            "POST",
            "/v1/maps/learned/query?k=2",
            Some("application/octet-stream"),
            &kitti_bytes(&cloud),
        ),
        "query",
    );
    let best = q["candidates"][0]["keyframe"].as_u64().unwrap();
    assert!(
        (first.unwrap() + 4..=first.unwrap() + 5).contains(&best),
        "{q}"
    );
    server.stop();

    // without the model the map is refused, plainly; the index survived
    let server = Server::start(dir.path(), &[]);
    let m = ok(&server.http("GET", "/v1/maps/learned", None, b""), "map");
    assert_eq!(m["indexed_keyframes"], 11);
    let r = http(
        server.rest,
        "POST",
        "/v1/maps/learned/relocalize?k=3",
        Some("application/octet-stream"),
        &kitti_bytes(&cloud),
    );
    assert_eq!(r.status, 503, "{}", String::from_utf8_lossy(&r.body));
    assert!(String::from_utf8_lossy(&r.body).contains("model"));
    // reading a keyframe needs no model: it shows stored fields only
    let kf_path = format!("/v1/maps/learned/keyframes/{}", first.unwrap());
    let plain = ok(
        &server.http("GET", &kf_path, None, b""),
        "keyframe, no model",
    );
    assert_eq!(plain["feature_dim"], 64, "{plain}");
    assert_eq!(plain["digest"], kf["digest"], "{plain}");
    let checked = ok(
        &server.http("GET", &format!("{kf_path}?verify=true"), None, b""),
        "keyframe, verified",
    );
    assert_eq!(checked["verified"], true, "{checked}");
    server.stop();

    // the model's features with Scan Context's retrieval: a map of its own
    let server = Server::start(
        dir.path(),
        &[
            ("PLACEMAP_MODEL", "default"),
            ("PLACEMAP_RETRIEVAL", "scan-context"),
        ],
    );
    let (map, _) = build_map(&server, "hybrid", (0..=100).step_by(20), &timed);
    assert_eq!(map["params"]["retrieval"], "scan-context", "{map}");
    let r = ok(
        &server.http(
            "POST",
            "/v1/maps/hybrid/relocalize?k=2",
            Some("application/octet-stream"),
            &kitti_bytes(&cloud),
        ),
        "relocalize",
    );
    let got: Vec<f64> = serde_json::from_value(r["pose"].clone()).unwrap();
    let err = truth.inverse() * Pose::from_kitti(&got.try_into().unwrap());
    assert!(
        err.translation().norm() < 0.5 && err.rotation_angle_deg() < 2.0,
        "{r}"
    );
    // the learned map is still served beside it
    let m = ok(&server.http("GET", "/v1/maps/learned", None, b""), "map");
    assert_eq!(m["params"]["retrieval"], "netvlad", "{m}");
    // a request's descriptor picks the handcrafted retrieval
    let made = server.http(
        "POST",
        "/v1/maps",
        Some("application/json"),
        br#"{"name": "named", "descriptor": "ring"}"#,
    );
    assert_eq!(made.status, 201, "{}", String::from_utf8_lossy(&made.body));
    let made = made.json().unwrap();
    assert_eq!(made["params"]["retrieval"], "ring", "{made}");
    assert_eq!(made["params"]["descriptor"]["kind"], "ring", "{made}");
    server.stop();

    // with no setting, learned maps retrieve by RING (NetVLAD trails it on
    // the README's tables), with the model's features
    let server = Server::start(dir.path(), &[("PLACEMAP_MODEL", "default")]);
    let made = server.http(
        "POST",
        "/v1/maps",
        Some("application/json"),
        br#"{"name": "plain"}"#,
    );
    assert_eq!(made.status, 201, "{}", String::from_utf8_lossy(&made.body));
    let made = made.json().unwrap();
    assert_eq!(made["params"]["retrieval"], "ring", "{made}");
    assert_eq!(made["params"]["descriptor"]["kind"], "ring", "{made}");
    assert_eq!(made["params"]["model"]["source"], "default", "{made}");
    server.stop();
}

/// The shipped model registers a real KITTI pair turned half round.
#[test]
fn register_takes_the_default_model_on_real_kitti() {
    let Some(data) = common::shared_data() else {
        return;
    };
    let d = data.join("kitti/00/velodyne");
    let target = placemap::io::read_kitti_bin(&d.join("000198.bin")).unwrap();
    let source = placemap::io::read_kitti_bin(&d.join("000199.bin")).unwrap();
    let turn = Pose::from_parts(
        nalgebra::Vector3::new(2.0, -1.0, 0.0),
        nalgebra::UnitQuaternion::from_euler_angles(0.0, 0.0, 3.0),
    );
    let turned = placemap::PointCloud::from_points(
        source
            .points
            .iter()
            .map(|&p| turn.transform_point(p))
            .collect(),
    );
    let tmp = tempfile::tempdir().unwrap();
    let (s, t) = (tmp.path().join("s.bin"), tmp.path().join("t.bin"));
    std::fs::write(&s, kitti_bytes(&turned)).unwrap();
    std::fs::write(&t, kitti_bytes(&target)).unwrap();
    let v = common::placemap_json([
        "register".as_ref(),
        s.as_os_str(),
        t.as_os_str(),
        "--model".as_ref(),
        "default".as_ref(),
        "--json".as_ref(),
    ]);
    let m: Vec<f64> = serde_json::from_value(v["transform"].clone()).unwrap();
    // turned back, the answer is the step between the frames: 0.51 m and
    // 2.8° of a bend (what the handcrafted path says of the untouched pair)
    let step = Pose::from_kitti(&m.try_into().unwrap()) * turn;
    assert!((step.translation().norm() - 0.51).abs() < 0.1, "{v}");
    assert!((step.rotation_angle_deg() - 2.83).abs() < 0.5, "{v}");
    assert!(v["confidence"].as_f64().unwrap() > 0.4, "{v}");
}
