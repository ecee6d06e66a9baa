//! The LiDAR simulator: real trajectories through a procedural world.
//!
//! There is no full KITTI here, and place recognition needs loops and
//! reverse revisits, so we drive a simulated sensor along the real KITTI
//! trajectories (00 loops forward, 08 in reverse) and write the result in
//! KITTI's layout, which every other tool reads like real data.
//!
//! - [`world`]: the static world and its moving cars;
//! - [`raycast`]: the acceleration structure and primitives;
//! - [`sensor`]: beam layouts and noise;
//! - this module: one scan, and a whole dataset on disk.

pub mod drift;
pub mod noise;
pub mod raycast;
pub mod sensor;
pub mod world;

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};

use rayon::prelude::*;

use crate::cloud::PointCloud;
use crate::dataset::{ODOMETRY_FILE, write_times};
use crate::error::{Error, Result};
use crate::io::write_kitti_bin;
use crate::pose::{Pose, Trajectory, read_calib_tr, write_identity_calib};
use crate::report::progress_bar;
use crate::rng::{gauss, hash, unit};
use raycast::{Class, Primitive};
pub use sensor::{LidarModel, SensorPreset};
pub use world::{World, WorldConfig, build_world};

/// One beam's returns: points, intensities, classes.
type BeamRow = (Vec<[f32; 3]>, Vec<f32>, Vec<Class>);

/// One simulated scan: the cloud (with intensity and ring) and the class of
/// every point, which the simulator knows and real data does not.
#[derive(Debug, Clone)]
pub struct SimScan {
    pub cloud: PointCloud,
    pub labels: Vec<Class>,
}

/// A sensor in a world.
#[derive(Debug, Clone)]
pub struct Simulator {
    pub world: World,
    pub sensor: LidarModel,
    /// Seeds the per-scan noise (independent of the world's seed use).
    pub seed: u64,
}

impl Simulator {
    /// Builds the world around the whole trajectory, with the sensor's mount
    /// height, and pairs it with the sensor.
    pub fn new(trajectory: &Trajectory, sensor: LidarModel, seed: u64, moving_cars: bool) -> Self {
        Simulator::around(&[trajectory], sensor, seed, moving_cars)
    }

    /// As [`Simulator::new`], with one world built around every trajectory
    /// (the sessions of one place).
    pub fn around(
        trajectories: &[&Trajectory],
        sensor: LidarModel,
        seed: u64,
        moving_cars: bool,
    ) -> Self {
        let routes: Vec<Vec<[f64; 3]>> = trajectories
            .iter()
            .map(|t| t.positions().iter().map(|p| [p.x, p.y, p.z]).collect())
            .collect();
        let refs: Vec<&[[f64; 3]]> = routes.iter().map(|r| r.as_slice()).collect();
        let world = world::build_world_around(
            &refs,
            WorldConfig {
                seed,
                mount_height: sensor.mount_height,
                moving_cars,
            },
        );
        Simulator {
            world,
            sensor,
            seed,
        }
    }

    /// The pose a scan is rendered from: the trajectory's, lifted or lowered
    /// to sit `mount_height` above the simulated road. Real ground truth
    /// drifts in height (KITTI 08 passes the same street metres apart in z),
    /// and one street has one road surface; the dataset records this pose.
    pub fn render_pose(&self, pose: &Pose) -> Pose {
        let t = pose.translation();
        let ground = self.world.scene.terrain.height_at(t.x as f32, t.y as f32) as f64;
        let mut p = *pose;
        p.0.translation.vector.z = ground + self.sensor.mount_height as f64;
        p
    }

    /// Renders one revolution from `pose` at `time`; `frame` seeds the noise.
    pub fn scan(&self, pose: &Pose, time: f64, frame: u64) -> SimScan {
        let s = &self.sensor;
        let rot = pose.0.rotation.to_rotation_matrix();
        let r: [[f32; 3]; 3] = std::array::from_fn(|i| std::array::from_fn(|j| rot[(i, j)] as f32));
        let t = pose.translation();
        let o = [t.x as f32, t.y as f32, t.z as f32];
        let dynamic = self.world.dynamic_objects(time, o);
        // the cars' buckets cover a full turn at the firing's spacing,
        // whatever part of it the sensor sees
        let turn = ((s.azimuth_steps as f32 * 360.0 / s.horizontal_fov_deg.clamp(1.0, 360.0))
            .round() as usize)
            .max(1);
        let columns = azimuth_buckets(&dynamic, o, pose.yaw() as f32, turn);
        let column: Vec<usize> = (0..s.azimuth_steps)
            .map(|k| {
                let a = s.azimuth(k).rem_euclid(std::f32::consts::TAU);
                ((a / std::f32::consts::TAU * turn as f32).round() as usize) % turn
            })
            .collect();
        let (az_sin, az_cos): (Vec<f32>, Vec<f32>) =
            (0..s.azimuth_steps).map(|k| s.azimuth(k).sin_cos()).unzip();
        let seed = self.seed;
        let rows: Vec<BeamRow> = s
            .elevations_deg
            .par_iter()
            .enumerate()
            .map(|(beam, &el)| {
                // each laser sits a little off its nominal angle, as on a real unit
                let el = (el + 0.04 * (unit(hash(&[seed, 0xE1, beam as u64])) - 0.5)).to_radians();
                let (se, ce) = el.sin_cos();
                let mut pts = Vec::with_capacity(s.azimuth_steps);
                let mut inten = Vec::with_capacity(s.azimuth_steps);
                let mut cls = Vec::with_capacity(s.azimuth_steps);
                for k in 0..s.azimuth_steps {
                    let ray = (beam * s.azimuth_steps + k) as u64;
                    let h = hash(&[seed, frame, ray]);
                    let ds = [ce * az_cos[k], ce * az_sin[k], se];
                    if s.occluded(ds) {
                        continue;
                    }
                    let dw = [
                        r[0][0] * ds[0] + r[0][1] * ds[1] + r[0][2] * ds[2],
                        r[1][0] * ds[0] + r[1][1] * ds[1] + r[1][2] * ds[2],
                        r[2][0] * ds[0] + r[2][1] * ds[1] + r[2][2] * ds[2],
                    ];
                    let passes = |id: u32, porosity: f32| unit(hash(&[h, id as u64])) < porosity;
                    let Some(hit) =
                        self.world
                            .scene
                            .cast(o, dw, s.max_range, &columns[column[k]], passes)
                    else {
                        continue;
                    };
                    let cos_inc =
                        -(hit.normal[0] * dw[0] + hit.normal[1] * dw[1] + hit.normal[2] * dw[2]);
                    let cos_inc = cos_inc.abs().clamp(0.0, 1.0);
                    let refl = hit.material.reflectivity;
                    let power = refl * cos_inc * (20.0 / hit.t).powi(2);
                    let mut p_drop = s.dropout;
                    if cos_inc < 0.06 {
                        p_drop += 0.5 * (0.06 - cos_inc) / 0.06;
                    }
                    if power < 0.006 {
                        p_drop += 0.9 * (1.0 - power / 0.006);
                    }
                    if hit.t > 70.0 {
                        // past ~80 m the HDL-64 loses most returns
                        p_drop += ((hit.t - 70.0) / 30.0).min(1.0);
                    }
                    if hit.t < 6.0 {
                        // near-range returns saturate the receiver
                        p_drop += 0.25;
                    }
                    if unit(mix2(h, 1)) < p_drop {
                        continue;
                    }
                    let mut range = hit.t
                        + s.range_noise * (1.0 + hit.t / 100.0) * gauss(mix2(h, 2), mix2(h, 3));
                    if hit.material.class == Class::Vegetation && hit.material.porosity > 0.0 {
                        range += 0.6 * unit(mix2(h, 4));
                    }
                    if range < s.min_range || range > s.max_range {
                        continue;
                    }
                    pts.push([ds[0] * range, ds[1] * range, ds[2] * range]);
                    let i = refl * (0.55 + 0.45 * cos_inc) + 0.03 * gauss(mix2(h, 5), mix2(h, 6));
                    inten.push(i.clamp(0.0, 1.0));
                    cls.push(hit.material.class);
                }
                (pts, inten, cls)
            })
            .collect();
        let n: usize = rows.iter().map(|r| r.0.len()).sum();
        let mut cloud = PointCloud {
            points: Vec::with_capacity(n),
            intensity: Some(Vec::with_capacity(n)),
            ring: Some(Vec::with_capacity(n)),
        };
        let mut labels = Vec::with_capacity(n);
        for (beam, (pts, inten, cls)) in rows.into_iter().enumerate() {
            if let Some(v) = cloud.ring.as_mut() {
                v.extend(std::iter::repeat_n(beam as u16, pts.len()));
            }
            if let Some(v) = cloud.intensity.as_mut() {
                v.extend(inten);
            }
            cloud.points.extend(pts);
            labels.extend(cls);
        }
        SimScan { cloud, labels }
    }
}

impl Simulator {
    /// An orthographic top-down view of the world around `center`: one
    /// straight-down ray every `step` metres. Returns the hits as a cloud in
    /// world axes centred on `center`, and a shade a point in [0, 1] by what
    /// was hit (dark road, light pavement, green-yellow objects), for
    /// [`crate::render::render_bev`]. For looking at the world.
    pub fn overview(
        &self,
        center: &Pose,
        time: f64,
        half: f32,
        step: f32,
    ) -> (PointCloud, Vec<f32>) {
        use raycast::Surface;
        let t = center.translation();
        let o = [t.x as f32, t.y as f32, t.z as f32];
        let dynamic = self.world.dynamic_objects(time, o);
        let n = (2.0 * half / step) as usize;
        let (mut points, mut shade) = (Vec::with_capacity(n * n), Vec::with_capacity(n * n));
        let terrain = &self.world.scene.terrain;
        for i in 0..n {
            for j in 0..n {
                let (dx, dy) = (-half + i as f32 * step, -half + j as f32 * step);
                let from = [o[0] + dx, o[1] + dy, o[2] + 60.0];
                let Some(hit) =
                    self.world
                        .scene
                        .cast(from, [0.0, 0.0, -1.0], 200.0, &dynamic, |_, _| false)
                else {
                    continue;
                };
                points.push([dx, dy, 60.0 - hit.t]);
                shade.push(match hit.material.class {
                    Class::Ground => match terrain.surface_at(from[0], from[1]) {
                        Surface::Asphalt => 0.02,
                        Surface::Marking => 1.0,
                        Surface::Pavement => 0.2,
                        Surface::Gravel => 0.28,
                        Surface::Grass => 0.35,
                    },
                    Class::Vegetation => 0.55,
                    Class::Car | Class::MovingCar => 0.7,
                    Class::Wall => 0.8,
                    Class::Building => 0.9,
                    Class::Pole => 1.0,
                });
            }
        }
        (PointCloud::from_points(points), shade)
    }
}

#[inline]
fn mix2(h: u64, k: u64) -> u64 {
    crate::rng::mix(h ^ k.wrapping_mul(0xA24B_AED4_963E_E407))
}

/// For every azimuth column, the dynamic primitives whose footprint it can
/// see, so each ray tests only the few cars in its direction.
fn azimuth_buckets(
    dynamic: &[Primitive],
    o: [f32; 3],
    yaw: f32,
    steps: usize,
) -> Vec<Vec<Primitive>> {
    let mut cols = vec![Vec::new(); steps];
    let step = std::f32::consts::TAU / steps as f32;
    for p in dynamic {
        let f = p.shape.footprint();
        let angles: Vec<f32> = [[f[0], f[1]], [f[2], f[1]], [f[0], f[3]], [f[2], f[3]]]
            .iter()
            .map(|c| (c[1] - o[1]).atan2(c[0] - o[0]) - yaw)
            .collect();
        // the footprint spans less than π as seen from outside it
        let a0 = angles[0];
        let rel: Vec<f32> = angles
            .iter()
            .map(|a| {
                (a - a0 + std::f32::consts::PI).rem_euclid(std::f32::consts::TAU)
                    - std::f32::consts::PI
            })
            .collect();
        let lo = rel.iter().copied().fold(f32::INFINITY, f32::min) + a0;
        let hi = rel.iter().copied().fold(f32::NEG_INFINITY, f32::max) + a0;
        let k0 = (lo / step).floor() as i64 - 3;
        let k1 = (hi / step).ceil() as i64 + 3;
        for k in k0..=k1 {
            cols[k.rem_euclid(steps as i64) as usize].push(*p);
        }
    }
    cols
}

/// What `simulate` is asked to do.
#[derive(Debug, Clone)]
pub struct SimulateJob {
    pub trajectory: PathBuf,
    /// Further sessions' trajectories, in the same frame: one world is built
    /// around all of them, and each is written to its own sequence folder
    /// (`OUT/00` for `trajectory`, `OUT/01`, … for these).
    pub sessions: Vec<PathBuf>,
    pub calib: Option<PathBuf>,
    pub out: PathBuf,
    pub sensor: LidarModel,
    pub seed: u64,
    pub stride: usize,
    /// Frames [start, end) of each trajectory.
    pub frames: (usize, Option<usize>),
    pub moving_cars: bool,
    /// Also render a top-down view of the world (±60 m) around the first
    /// frame, turned to its heading, to this PNG.
    pub overview: Option<PathBuf>,
    /// Also write `odometry.txt`: dead reckoning drifting by this share
    /// of the distance (percent), with this seed (see [`drift`]).
    pub odometry_drift: Option<(f64, u64)>,
}

/// What `simulate` did.
#[derive(Debug, Clone, serde::Serialize)]
pub struct SimulateReport {
    pub frames: usize,
    pub points: usize,
    pub world_primitives: usize,
    pub route_m: f32,
    pub world_s: f64,
    pub scans_s: f64,
    pub scans_per_s: f64,
}

/// Reads the trajectories, builds one world around them, and writes each
/// in the KITTI layout: `velodyne/NNNNNN.bin`, `poses.txt` (LiDAR frame),
/// `calib.txt` (identity `Tr`), `times.txt`, and `sim.json` saying how it
/// was made; to `out` for one trajectory, to `out/00`, `out/01`, … for
/// several.
pub fn simulate_dataset(job: &SimulateJob, progress: bool) -> Result<SimulateReport> {
    if job.stride == 0 {
        return Err(Error::InvalidArgument("stride must be at least 1".into()));
    }
    let paths: Vec<&PathBuf> = std::iter::once(&job.trajectory)
        .chain(&job.sessions)
        .collect();
    let mut trajs = Vec::with_capacity(paths.len());
    for path in &paths {
        let mut traj = Trajectory::read(path, None)?;
        if let Some(c) = &job.calib {
            traj = traj.camera_to_lidar(&read_calib_tr(c)?)?;
        }
        trajs.push(traj);
    }
    let mut selected = Vec::with_capacity(trajs.len());
    for (traj, path) in trajs.iter().zip(&paths) {
        let end = job.frames.1.unwrap_or(traj.len()).min(traj.len());
        if job.frames.0 >= end {
            return Err(Error::InvalidArgument(format!(
                "{}: frame range {}..{end} is empty for a trajectory of {} poses",
                path.display(),
                job.frames.0,
                traj.len()
            )));
        }
        selected.push((
            end,
            (job.frames.0..end)
                .step_by(job.stride)
                .collect::<Vec<usize>>(),
        ));
    }
    let t0 = std::time::Instant::now();
    let refs: Vec<&Trajectory> = trajs.iter().collect();
    let sim = Simulator::around(&refs, job.sensor.clone(), job.seed, job.moving_cars);
    let world_s = t0.elapsed().as_secs_f64();
    tracing::info!(
        primitives = sim.world.scene.prims.len(),
        route_m = sim.world.route_length(),
        world_s,
        sessions = trajs.len(),
        "world built"
    );
    let (mut frames, mut points, mut scans_s) = (0usize, 0usize, 0.0f64);
    for (k, (traj, (end, selected))) in trajs.iter().zip(&selected).enumerate() {
        let out = if trajs.len() == 1 {
            job.out.clone()
        } else {
            job.out.join(format!("{k:02}"))
        };
        // another day: the moving cars are elsewhere, the noise is new
        let session = SessionRun {
            time_offset: k as f64 * 86_400.0,
            frame_offset: k as u64 * 1_000_000_000,
        };
        let (n, p, s) = write_session(
            job,
            &sim,
            traj,
            paths[k],
            (*end, selected),
            &out,
            session,
            progress,
        )?;
        (frames, points, scans_s) = (frames + n, points + p, scans_s + s);
    }
    Ok(SimulateReport {
        frames,
        points,
        world_primitives: sim.world.scene.prims.len(),
        route_m: sim.world.route_length(),
        world_s,
        scans_s,
        scans_per_s: frames as f64 / scans_s.max(1e-9),
    })
}

/// What sets one session's scans apart from another's in the same world.
#[derive(Clone, Copy)]
struct SessionRun {
    /// Added to the scan times the moving cars see.
    time_offset: f64,
    /// Added to the frame numbers that seed the noise.
    frame_offset: u64,
}

/// Renders and writes one trajectory's frames: (frames, points, seconds).
#[allow(clippy::too_many_arguments)]
fn write_session(
    job: &SimulateJob,
    sim: &Simulator,
    traj: &Trajectory,
    path: &Path,
    (end, selected): (usize, &[usize]),
    out_dir: &Path,
    session: SessionRun,
    progress: bool,
) -> Result<(usize, usize, f64)> {
    let rendered: Vec<Pose> = selected
        .iter()
        .map(|&i| sim.render_pose(&traj.poses[i]))
        .collect();
    let max_lift = selected
        .iter()
        .zip(&rendered)
        .map(|(&i, p)| (p.translation().z - traj.poses[i].translation().z).abs())
        .fold(0.0, f64::max);
    let velo = out_dir.join("velodyne");
    std::fs::create_dir_all(&velo).map_err(|e| Error::io(&velo, e))?;
    let bar = progress_bar(selected.len() as u64, progress);
    let points = AtomicUsize::new(0);
    let t1 = std::time::Instant::now();
    selected
        .par_iter()
        .enumerate()
        .try_for_each(|(k, &i)| -> Result<()> {
            let scan = sim.scan(
                &rendered[k],
                traj.time(i) + session.time_offset,
                i as u64 + session.frame_offset,
            );
            points.fetch_add(scan.cloud.len(), Ordering::Relaxed);
            write_kitti_bin(&velo.join(format!("{k:06}.bin")), &scan.cloud)?;
            bar.inc(1);
            Ok(())
        })?;
    bar.finish_and_clear();
    let scans_s = t1.elapsed().as_secs_f64();
    let out = Trajectory {
        poses: rendered,
        times: Some(selected.iter().map(|&i| traj.time(i)).collect()),
    };
    out.write_kitti(&out_dir.join("poses.txt"))?;
    let drift = match job.odometry_drift {
        Some((pct, seed)) => {
            // each session drifts its own way
            let odometry = drift::dead_reckoning(&out.poses, pct, seed ^ session.frame_offset);
            let (metres, share) = drift::end_drift(&out.poses, &odometry);
            Trajectory {
                poses: odometry,
                times: out.times.clone(),
            }
            .write_kitti(&out_dir.join(ODOMETRY_FILE))?;
            serde_json::json!({"percent": pct, "seed": seed, "end_m": metres, "end_share": share})
        }
        None => serde_json::Value::Null,
    };
    write_identity_calib(&out_dir.join("calib.txt"))?;
    write_times(
        &out_dir.join("times.txt"),
        out.times.as_deref().unwrap_or(&[]),
    )?;
    let points = points.into_inner();
    let meta = serde_json::json!({
        "generator": concat!("placemap ", env!("CARGO_PKG_VERSION")),
        "trajectory": path,
        "sessions": std::iter::once(&job.trajectory).chain(&job.sessions).collect::<Vec<_>>(),
        "calib": job.calib,
        "sensor": job.sensor,
        "seed": job.seed,
        "stride": job.stride,
        "frames": [job.frames.0, end],
        "source_frames": selected,
        "moving_cars": job.moving_cars,
        "time_offset_s": session.time_offset,
        "max_height_adjustment_m": max_lift,
        "odometry_drift": drift,
        "report": {"frames": selected.len(), "points": points, "scans_s": scans_s},
    });
    write_json(&out_dir.join("sim.json"), &meta)?;
    if let (Some(png), Some(first), Some(&i)) = (&job.overview, out.poses.first(), selected.first())
        && session.frame_offset == 0
    {
        let (top, shade) = sim.overview(first, traj.time(i), 60.0, 0.1);
        // turn world axes into the first frame's heading, so it matches its scan
        let heading = Pose::from_parts(nalgebra::Vector3::zeros(), first.0.rotation).inverse();
        let top = PointCloud::from_points(
            top.points
                .iter()
                .map(|p| heading.transform_point(*p))
                .collect(),
        );
        crate::render::render_bev(
            png,
            &[(&top, crate::render::Colouring::Values(&shade))],
            60.0,
            800,
        )?;
    }
    Ok((selected.len(), points, scans_s))
}

fn write_json(path: &Path, v: &serde_json::Value) -> Result<()> {
    let s = serde_json::to_string_pretty(v).map_err(|e| Error::InvalidArgument(e.to_string()))?;
    std::fs::write(path, s).map_err(|e| Error::io(path, e))
}
