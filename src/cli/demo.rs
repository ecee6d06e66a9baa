//! `serve --demo`: a map to query within a minute of the first start. Part
//! of the command line, not the server: it simulates its drive.
//!
//! A short drive is simulated along KITTI 00's real trajectory (from
//! `../shared/data` when it is there; otherwise along an embedded
//! synthetic loop) and ingested as the map `demo`. A held-out scan from
//! the revisit is written next to the store, for the printed commands.

use std::net::SocketAddr;
use std::path::{Path, PathBuf};

use rayon::prelude::*;

use crate::error::{Error, Result};
use crate::io::write_kitti_bin;
use crate::pose::{Pose, Trajectory};
use crate::service::MapService;
use crate::sim::{LidarModel, SensorPreset, Simulator};

pub const DEMO_MAP: &str = "demo";

/// What the demo made, for its instructions.
pub struct DemoInfo {
    pub query: PathBuf,
    /// A ROS 2 bag of the drive's last stretch, to try `ingest` on.
    pub bag: PathBuf,
    pub keyframes: usize,
    pub source: String,
}

impl DemoInfo {
    pub fn instructions(&self, rest: SocketAddr, grpc: SocketAddr) -> String {
        let q = self.query.display();
        let b = self.bag.display();
        format!(
            "demo map {DEMO_MAP:?}: {} keyframes simulated along {}. Try:\n  \
             curl -s http://{rest}/v1/maps\n  \
             curl -s --data-binary @{q} -H 'content-type: application/octet-stream' 'http://{rest}/v1/maps/{DEMO_MAP}/query?k=3'\n  \
             curl -s --data-binary @{q} -H 'content-type: application/octet-stream' 'http://{rest}/v1/maps/{DEMO_MAP}/relocalize?k=5'\n  \
             placemap relocalize {q} --map {DEMO_MAP} --grpc-addr {grpc}\n  \
             placemap info {b}\n  \
             placemap ingest {b} --map demo-revisit --grpc-addr {grpc}\n  \
             grpcurl -plaintext {grpc} list",
            self.keyframes, self.source
        )
    }
}

/// The trajectory the demo drives: KITTI 00 in the LiDAR frame, or a
/// synthetic 1.2 km loop of gentle curves.
fn demo_trajectory() -> (Trajectory, String) {
    let poses = Path::new("../shared/data/kitti/poses");
    let kitti = (|| -> Result<Trajectory> {
        let tr = crate::pose::read_calib_tr(&poses.join("Tr_00-02.txt"))?;
        Trajectory::read(&poses.join("00.txt"), None)?.camera_to_lidar(&tr)
    })();
    match kitti {
        Ok(t) => (t, "KITTI 00's ground truth".into()),
        Err(_) => {
            // 1.1 laps, so that the drive comes home
            let lap = 1200;
            let poses = (0..lap * 11 / 10)
                .map(|i| {
                    let a = std::f64::consts::TAU * i as f64 / lap as f64;
                    // a rounded square-ish loop, 1 m a frame
                    let r = 190.0 * (1.0 + 0.08 * (4.0 * a).cos());
                    let (x, y) = (r * a.cos(), r * a.sin());
                    let yaw = a + std::f64::consts::FRAC_PI_2;
                    let m = [
                        yaw.cos(),
                        -yaw.sin(),
                        0.0,
                        x,
                        yaw.sin(),
                        yaw.cos(),
                        0.0,
                        y,
                        0.0,
                        0.0,
                        1.0,
                        0.0,
                    ];
                    Pose::from_kitti(&m)
                })
                .collect();
            (
                Trajectory { poses, times: None },
                "an embedded synthetic loop (../shared/data not found)".into(),
            )
        }
    }
}

/// Whether the demo map's keyframes are in drive order (ids follow time):
/// a demo map made before ids were taken in stream order is not, and its
/// tracks zig-zag across the map, so it is made again.
fn in_drive_order(service: &MapService) -> bool {
    let Ok(sessions) = service.sessions(DEMO_MAP) else {
        return false;
    };
    sessions.iter().all(|s| {
        let paging = crate::service::Paging::new(Some(crate::service::MAX_PAGE), None);
        service
            .session_keyframes(DEMO_MAP, s.id, &paging, false)
            .is_ok_and(|page| page.items.windows(2).all(|w| w[0].time <= w[1].time))
    })
}

/// The demo's world: the same for the map and the bag.
fn demo_simulator(traj: &Trajectory) -> Simulator {
    Simulator::new(traj, LidarModel::preset(SensorPreset::Hdl64), 0, false)
}

/// The drive's last stretch, where the loop comes home (every 10th of
/// its frames from `from`), as a rosbag2 MCAP; written beside the store.
fn write_revisit_bag(sim: &Simulator, traj: &Trajectory, bag: &Path, from: usize) -> Result<()> {
    let frames: Vec<usize> = (from..traj.len()).step_by(10).collect();
    let scans: Vec<crate::recording::BagFrame> = frames
        .par_iter()
        .map(|&i| {
            let pose = sim.render_pose(&traj.poses[i]);
            let cloud = sim.scan(&pose, traj.time(i), i as u64).cloud;
            (traj.time(i), pose, cloud)
        })
        .collect();
    // written under a temporary name, so a bag that is there is whole
    let part = bag.with_extension("mcap.part");
    let r = crate::recording::write_bag(&part, Default::default(), scans.into_iter().map(Ok))?;
    std::fs::rename(&part, bag).map_err(|e| Error::io(bag, e))?;
    eprintln!(
        "demo: {} scans of the revisit in {} ({:.0} MB)",
        r.scans,
        bag.display(),
        r.bytes as f64 / 1e6
    );
    Ok(())
}

/// Ingests the demo map unless the store has it already, in drive order.
pub fn ensure_demo_map(service: &MapService, data: &Path) -> Result<DemoInfo> {
    let (traj, source) = demo_trajectory();
    std::fs::create_dir_all(data).map_err(|e| Error::io(data, e))?;
    let query = data.join("demo-query.bin");
    let bag = data.join("demo-revisit.mcap");
    let n = traj.len();
    // the map: every 20th frame but the last 100; the query is the frame
    // of that last stretch (where the loop comes home) nearest a keyframe
    let end = n.saturating_sub(100);
    let mapped: Vec<usize> = (0..end).step_by(20).collect();
    let at = |i: usize| traj.poses[i].translation();
    let q = (end..n)
        .min_by(|&a, &b| {
            let d = |q: usize| {
                mapped
                    .iter()
                    .filter(|&&j| j + 300 < q)
                    .map(|&j| (at(j) - at(q)).norm())
                    .fold(f64::INFINITY, f64::min)
            };
            d(a).total_cmp(&d(b))
        })
        .ok_or_else(|| Error::InvalidArgument("the demo trajectory is too short".into()))?;
    if let Ok(m) = service.map(DEMO_MAP)
        && m.indexed_keyframes > 0
        && query.is_file()
        && in_drive_order(service)
    {
        if !bag.is_file() {
            write_revisit_bag(&demo_simulator(&traj), &traj, &bag, end)?;
        }
        return Ok(DemoInfo {
            query,
            bag,
            keyframes: m.indexed_keyframes,
            source,
        });
    }
    let t = std::time::Instant::now();
    eprintln!(
        "demo: simulating {} scans along {source}…",
        mapped.len() + 1
    );
    let sim = demo_simulator(&traj);
    if service.map(DEMO_MAP).is_ok() {
        service.delete_map(DEMO_MAP)?;
    }
    service.create_map(DEMO_MAP, "hdl64")?;
    let session = service.start_session(DEMO_MAP, &format!("demo: {source}"))?;
    let time = |i: usize| traj.time(i);
    // ids in drive order, taken before the scans are made in parallel: the
    // dashboard draws a track in id order
    let slots = mapped
        .iter()
        .map(|_| service.reserve_keyframe())
        .collect::<Result<Vec<_>>>()?;
    let ids: Vec<u64> = mapped
        .par_iter()
        .zip(slots)
        .map(|(&i, slot)| {
            let pose = sim.render_pose(&traj.poses[i]);
            let cloud = sim.scan(&pose, time(i), i as u64).cloud;
            service
                .add_keyframe_in(slot, DEMO_MAP, session.id, &cloud, pose, time(i))
                .map(|added| added.id)
        })
        .collect::<Result<_>>()?;
    service.complete_session(DEMO_MAP, session.id)?;
    let pose = sim.render_pose(&traj.poses[q]);
    write_kitti_bin(&query, &sim.scan(&pose, time(q), q as u64).cloud)?;
    std::fs::write(
        data.join("demo-query.pose.txt"),
        pose.to_kitti().map(|v| v.to_string()).join(" ") + "\n",
    )
    .map_err(|e| Error::io(&query, e))?;
    eprintln!(
        "demo: {} keyframes ingested in {:.1} s; the query's true pose is in demo-query.pose.txt",
        ids.len(),
        t.elapsed().as_secs_f64()
    );
    write_revisit_bag(&sim, &traj, &bag, end)?;
    Ok(DemoInfo {
        query,
        bag,
        keyframes: ids.len(),
        source,
    })
}
