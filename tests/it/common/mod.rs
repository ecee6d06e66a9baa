//! Test helpers shared by the integration tests.
#![allow(dead_code)]

use std::path::PathBuf;

pub mod postgres;
pub mod server;

/// The shared real-data folder (`../shared/data` from the project root).
/// Returns `None` when it is absent on a developer's machine, so those tests
/// skip; under CI (`CI=true`) its absence fails loudly instead.
pub fn shared_data() -> Option<PathBuf> {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../shared/data");
    if dir.join("README.md").is_file() {
        return Some(dir);
    }
    if std::env::var("CI").is_ok_and(|v| v == "true" || v == "1") {
        panic!(
            "CI=true but the shared data folder {} is missing",
            dir.display()
        );
    }
    eprintln!("skipping: {} not found", dir.display());
    None
}

/// How far a pose's 12 numbers (an answer) are from the truth: degrees and
/// metres.
pub fn pose_error(a: &[f64], truth: &placemap::Pose) -> (f64, f64) {
    let m: [f64; 12] = a.try_into().unwrap();
    let e = truth.inverse() * placemap::Pose::from_kitti(&m);
    (e.rotation_angle_deg(), e.translation().norm())
}

/// A tiny sensor so that simulator tests stay fast in debug builds.
pub fn tiny_sensor() -> placemap::sim::LidarModel {
    let mut m = placemap::sim::LidarModel::preset(placemap::sim::SensorPreset::Hdl64);
    m.elevations_deg = (0..16).map(|i| 2.0 - i as f32 * 1.7).collect();
    m.azimuth_steps = 360;
    m.name = "tiny".into();
    m
}

/// A real KITTI ground-truth trajectory (`00`, `08`, …) in the LiDAR frame.
pub fn kitti_lidar_poses(data: &std::path::Path, seq: &str) -> placemap::Trajectory {
    let tr_file = match seq {
        "00" | "01" | "02" => "Tr_00-02.txt",
        _ => "Tr_04-12.txt",
    };
    let tr = placemap::pose::read_calib_tr(&data.join("kitti/poses").join(tr_file)).unwrap();
    placemap::Trajectory::read(&data.join(format!("kitti/poses/{seq}.txt")), None)
        .unwrap()
        .camera_to_lidar(&tr)
        .unwrap()
}

/// Runs the `placemap` binary, requires success, and returns its stdout.
pub fn placemap_stdout<I, S>(args: I) -> String
where
    I: IntoIterator<Item = S>,
    S: AsRef<std::ffi::OsStr>,
{
    let args: Vec<std::ffi::OsString> = args.into_iter().map(|a| a.as_ref().into()).collect();
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_placemap"))
        .args(&args)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "placemap {args:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout).unwrap()
}

/// Runs the `placemap` binary, requires success, and parses its stdout as JSON.
pub fn placemap_json<I, S>(args: I) -> serde_json::Value
where
    I: IntoIterator<Item = S>,
    S: AsRef<std::ffi::OsStr>,
{
    serde_json::from_str(&placemap_stdout(args)).unwrap()
}

/// A 60 m × 40 m block, driven clockwise then anticlockwise, 1 m a frame.
pub fn block_loop() -> placemap::Trajectory {
    let corners = [
        (0.0, 0.0),
        (60.0, 0.0),
        (60.0, 40.0),
        (0.0, 40.0),
        (0.0, 0.0),
    ];
    let mut pts = Vec::new();
    for w in corners.windows(2) {
        let ((x0, y0), (x1, y1)): ((f64, f64), (f64, f64)) = (w[0], w[1]);
        let len = (x1 - x0).hypot(y1 - y0);
        for k in 0..len as usize {
            let f = k as f64 / len;
            pts.push((x0 + (x1 - x0) * f, y0 + (y1 - y0) * f));
        }
    }
    let back: Vec<_> = pts.iter().rev().copied().collect();
    pts.extend(back);
    let poses = (0..pts.len())
        .map(|i| {
            let (a, b) = (pts[i], pts[(i + 1) % pts.len()]);
            let yaw = (b.1 - a.1).atan2(b.0 - a.0);
            placemap::Pose::from_parts(
                nalgebra::Vector3::new(a.0, a.1, 0.0),
                nalgebra::UnitQuaternion::from_euler_angles(0.0, 0.0, yaw),
            )
        })
        .collect();
    placemap::Trajectory { poses, times: None }
}

/// Simulated HDL-64 scans along KITTI 00's real trajectory (its start is
/// mapped, its loop comes back 4 400 frames later).
pub struct Drive {
    pub traj: placemap::Trajectory,
    pub sim: placemap::sim::Simulator,
}

impl Drive {
    /// The one drive of this test binary, built on first use: its world
    /// takes about a second to build, and eight tests drive it.
    pub fn new() -> Option<&'static Drive> {
        use placemap::sim::{LidarModel, SensorPreset, Simulator};
        static DRIVE: std::sync::OnceLock<Option<Drive>> = std::sync::OnceLock::new();
        DRIVE
            .get_or_init(|| {
                let data = shared_data()?;
                let traj = kitti_lidar_poses(&data, "00");
                let sim = Simulator::new(&traj, LidarModel::preset(SensorPreset::Hdl64), 0, false);
                Some(Drive { traj, sim })
            })
            .as_ref()
    }

    /// Frame `i`'s LiDAR pose, without simulating its scan (a scan is
    /// most of a drive's cost).
    pub fn pose(&self, i: usize) -> placemap::Pose {
        self.sim.render_pose(&self.traj.poses[i])
    }

    /// Frame `i`'s LiDAR pose and scan.
    pub fn scan(&self, i: usize) -> (placemap::Pose, placemap::PointCloud) {
        let pose = self.pose(i);
        (
            pose,
            self.sim.scan(&pose, self.traj.time(i), i as u64).cloud,
        )
    }
}

/// A folder copied, recursively (a fixture store, worked on as a copy).
pub fn copy_dir(from: &std::path::Path, to: &std::path::Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let e = e.unwrap();
        let dest = to.join(e.file_name());
        if e.file_type().unwrap().is_dir() {
            copy_dir(&e.path(), &dest);
        } else {
            std::fs::copy(e.path(), dest).unwrap();
        }
    }
}

/// Opens `f` again until it stops failing on sled's folder lock: sled lets
/// go of it when its flusher thread ends, a moment after the last handle
/// is dropped (a reopen at once failed under load).
pub fn reopen<T, E: std::fmt::Display>(mut f: impl FnMut() -> Result<T, E>) -> T {
    let t = std::time::Instant::now();
    loop {
        match f() {
            Ok(v) => return v,
            Err(e)
                if e.to_string().contains("could not acquire lock")
                    && t.elapsed() < std::time::Duration::from_secs(5) =>
            {
                std::thread::sleep(std::time::Duration::from_millis(20))
            }
            Err(e) => panic!("reopening: {e}"),
        }
    }
}
