//! `simulate`, `info`, `convert`, `compare-scans` and `ground`: the
//! commands that read, write and look at scans and datasets.

use std::path::{Path, PathBuf};

use serde_json::json;

use crate::cloud::PointCloud;
use crate::dataset::Dataset;
use crate::error::{Error, Result};
use crate::ground::{GroundConfig, GroundProbability};
use crate::io::bag::{Bag, BagCompression};
use crate::io::{
    PcdData, PlyEncoding, WriteOptions, read_cloud, scan_files, write_cloud, write_pcd,
};
use crate::pose::{Trajectory, revisit_frames};
use crate::render::{Colouring, render_bev};
use crate::sim::{LidarModel, SensorPreset, SimulateJob, simulate_dataset};
use crate::stats::{RANGE_EDGES, ScanStats, scan_stats};

use crate::report::print_json;

#[derive(Debug, clap::Args)]
pub struct SimulateArgs {
    /// KITTI (12 numbers a line) or TUM (`t x y z qx qy qz qw`) poses.
    /// Repeated: sessions of one place, in one frame; one world is built
    /// around every route and each is written to OUT/00, OUT/01, …
    #[arg(long, required = true)]
    pub trajectory: Vec<PathBuf>,
    #[arg(long)]
    pub out: PathBuf,
    /// KITTI calib (or a bare Tr) when the poses are in the camera frame.
    #[arg(long)]
    pub calib: Option<PathBuf>,
    #[arg(long, value_enum, default_value = "hdl64")]
    pub sensor: SensorPreset,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Keep every K-th pose.
    #[arg(long, default_value_t = 1)]
    pub stride: usize,
    /// Frames A..B of the trajectory (B exclusive; either side may be empty).
    #[arg(long, value_parser = crate::bench::parse_range)]
    pub frames: Option<(usize, Option<usize>)>,
    /// Also write the drive as a ROS 2 bag (rosbag2 MCAP: PointCloud2 on
    /// /points, Odometry on /odom, the LiDAR extrinsic on /tf_static).
    /// With several sessions, one bag each: OUT-00.mcap, OUT-01.mcap, …
    #[arg(long)]
    pub mcap: Option<PathBuf>,
    /// How the bag's chunks are compressed.
    #[arg(long, value_enum, default_value = "zstd", requires = "mcap")]
    pub mcap_compression: BagCompression,
    /// Leave out the cars that drive along the route.
    #[arg(long)]
    pub no_moving_cars: bool,
    /// Also render a top-down view of the world (±60 m) around the first
    /// frame to this PNG.
    #[arg(long)]
    pub overview: Option<PathBuf>,
    /// Also write `odometry.txt` beside `poses.txt` (which stays the
    /// truth): dead reckoning from the true increments with yaw, tilt and
    /// scale errors, drifting about PCT % of the distance, starting at the
    /// identity. Each session drifts its own way.
    #[arg(long, value_name = "PCT")]
    pub odometry_drift: Option<f64>,
    /// The drift's seed (its biases' signs and random walk).
    #[arg(long, default_value_t = 0, requires = "odometry_drift")]
    pub drift_seed: u64,
    #[arg(long)]
    pub json: bool,
}

/// `placemap simulate`.
pub fn simulate(a: SimulateArgs, tty: bool) -> Result<()> {
    let sessions = a.trajectory.len();
    let mut trajectories = a.trajectory.into_iter();
    let job = SimulateJob {
        trajectory: trajectories
            .next()
            .ok_or_else(|| Error::InvalidArgument("simulate needs a --trajectory".into()))?,
        sessions: trajectories.collect(),
        calib: a.calib,
        out: a.out.clone(),
        sensor: LidarModel::preset(a.sensor),
        seed: a.seed,
        stride: a.stride,
        frames: a.frames.unwrap_or((0, None)),
        moving_cars: !a.no_moving_cars,
        overview: a.overview.clone(),
        odometry_drift: a.odometry_drift.map(|pct| (pct, a.drift_seed)),
    };
    if let Some(pct) = a.odometry_drift
        && !(pct.is_finite() && (0.0..=20.0).contains(&pct))
    {
        return Err(Error::InvalidArgument(format!(
            "--odometry-drift {pct}: a percentage of the distance, 0 to 20"
        )));
    }
    let r = simulate_dataset(&job, tty)?;
    let mut bags = Vec::new();
    if let Some(mcap) = &a.mcap {
        for k in 0..sessions {
            let (dir, bag) = if sessions == 1 {
                (a.out.clone(), mcap.clone())
            } else {
                let stem = mcap.file_stem().and_then(|s| s.to_str()).unwrap_or("drive");
                (
                    a.out.join(format!("{k:02}")),
                    mcap.with_file_name(format!("{stem}-{k:02}.mcap")),
                )
            };
            let ds = Dataset::open(&dir, None)?;
            let frames = crate::recording::dataset_frames(&ds);
            bags.push(crate::recording::write_bag(
                &bag,
                a.mcap_compression,
                frames,
            )?);
        }
    }
    if a.json {
        let mut v = json!(r);
        v["bags"] = json!(bags);
        print_json(&v);
    } else {
        for b in &bags {
            println!(
                "wrote {} scans to {} ({:.1} MB)",
                b.scans,
                b.path.display(),
                b.bytes as f64 / 1e6
            );
        }
        println!(
            "wrote {} frames ({:.0} points a scan) to {} in {:.1} s ({:.1} scans/s; world of {} primitives along {:.0} m built in {:.2} s)",
            r.frames,
            r.points as f64 / r.frames.max(1) as f64,
            a.out.display(),
            r.scans_s,
            r.scans_per_s,
            r.world_primitives,
            r.route_m,
            r.world_s
        );
    }
    Ok(())
}

/// `placemap convert`.
pub fn convert(
    input: &Path,
    output: &Path,
    pcd_data: PcdData,
    ply_encoding: PlyEncoding,
) -> Result<()> {
    let cloud = read_cloud(input)?;
    write_cloud(
        output,
        &cloud,
        WriteOptions {
            pcd: pcd_data,
            ply: ply_encoding,
        },
    )?;
    println!(
        "{} points: {} -> {}",
        cloud.len(),
        input.display(),
        output.display()
    );
    Ok(())
}

pub fn info(path: &Path, as_json: bool) -> Result<()> {
    if super::ingest::is_bag(path) {
        return bag_info(path, as_json);
    }
    if path.is_dir() {
        let ds = Dataset::open(path, None)?;
        let (length, poses, frame_revisits, pose_revisits) = match &ds.trajectory {
            Some(t) => {
                let frames: Vec<_> = ds.scans.iter().filter_map(|(i, _)| ds.pose(*i)).collect();
                let pos: Vec<_> = frames.iter().map(|p| p.translation()).collect();
                (
                    t.length(),
                    t.len(),
                    revisits_by_frame_number(&ds, &pos),
                    revisit_frames(&t.positions(), 4.0, 50).len(),
                )
            }
            None => (0.0, 0, 0, 0),
        };
        let v = json!({
            "kind": "dataset",
            "path": path,
            "frames": ds.len(),
            "poses": poses,
            "trajectory_m": length,
            "revisits": frame_revisits,
            "pose_revisits": pose_revisits,
            "calibrated": ds.calib.is_some(),
        });
        if as_json {
            print_json(&v);
        } else {
            println!("dataset   {}", path.display());
            println!("frames    {}", ds.len());
            println!("poses     {poses} ({length:.1} m)");
            println!(
                "revisits  {frame_revisits} of the scanned frames ({pose_revisits} over all poses; within 4 m of a frame > 50 earlier)"
            );
        }
        return Ok(());
    }
    if path.extension().and_then(|e| e.to_str()) == Some("txt") {
        let t = Trajectory::read(path, None)?;
        let rev = revisit_frames(&t.positions(), 4.0, 50).len();
        let v = json!({"kind": "trajectory", "path": path, "poses": t.len(), "frames": t.len(), "trajectory_m": t.length(), "revisits": rev});
        if as_json {
            print_json(&v);
        } else {
            println!(
                "trajectory {}: {} poses, {:.1} m, {rev} revisits",
                path.display(),
                t.len(),
                t.length()
            );
        }
        return Ok(());
    }
    let cloud = read_cloud(path)?;
    let b = cloud.bounds();
    let v = json!({
        "kind": "scan",
        "path": path,
        "points": cloud.len(),
        "fields": cloud.fields(),
        "bounds": b,
    });
    if as_json {
        print_json(&v);
    } else {
        println!("scan    {}", path.display());
        println!("points  {}", cloud.len());
        println!("fields  {}", cloud.fields().join(" "));
        if let Some(b) = b {
            println!(
                "bounds  x {:.2}..{:.2}  y {:.2}..{:.2}  z {:.2}..{:.2}",
                b.min[0], b.max[0], b.min[1], b.max[1], b.min[2], b.max[2]
            );
        }
    }
    Ok(())
}

/// `placemap info RECORDING.mcap`: topics, types, counts, time range.
fn bag_info(path: &Path, as_json: bool) -> Result<()> {
    let info = Bag::open(path)?.info()?;
    let duration = info.start.zip(info.end).map(|(s, e)| e - s);
    if as_json {
        let mut v = json!(info);
        v["kind"] = json!("mcap");
        v["path"] = json!(path);
        v["duration_s"] = json!(duration);
        print_json(&v);
        return Ok(());
    }
    println!("recording {}", path.display());
    println!(
        "messages  {}{}",
        info.messages,
        if info.from_summary {
            ""
        } else {
            " (no summary: counted)"
        }
    );
    if let (Some(s), Some(e)) = (info.start, info.end) {
        println!("time      {s:.3} .. {e:.3} s ({:.1} s)", e - s);
    }
    let width = info.topics.iter().map(|t| t.name.len()).max().unwrap_or(0);
    for t in &info.topics {
        println!("  {:width$}  {:>7}  {}", t.name, t.messages, t.kind);
    }
    Ok(())
}

/// Revisits among the frames on disk, with the 50-frame gap counted in frame
/// numbers (so a partial copy of a sequence counts as the full one would).
fn revisits_by_frame_number(ds: &Dataset, pos: &[nalgebra::Vector3<f64>]) -> usize {
    let idx: Vec<usize> = ds
        .scans
        .iter()
        .filter(|(i, _)| ds.pose(*i).is_some())
        .map(|(i, _)| *i)
        .collect();
    (0..idx.len())
        .filter(|&a| (0..a).any(|b| idx[b] + 50 < idx[a] && (pos[a] - pos[b]).norm() <= 4.0))
        .count()
}

pub(crate) fn mean_stats(files: &[PathBuf], h: f32) -> Result<(ScanStats, PointCloud)> {
    let mut all = Vec::new();
    let mut first = None;
    for f in files {
        let c = read_cloud(f)?;
        all.push(scan_stats(&c, h));
        first.get_or_insert(c);
    }
    let n = all.len() as f64;
    let avg = |f: &dyn Fn(&ScanStats) -> f64| all.iter().map(f).sum::<f64>() / n;
    let avg_vec = |f: &dyn Fn(&ScanStats) -> &Vec<f64>| {
        let len = f(&all[0]).len();
        (0..len)
            .map(|k| all.iter().map(|s| f(s)[k]).sum::<f64>() / n)
            .collect::<Vec<f64>>()
    };
    let stats = ScanStats {
        points: avg(&|s| s.points as f64).round() as usize,
        range_hist: avg_vec(&|s| &s.range_hist),
        mean_range: avg(&|s| s.mean_range),
        ground_fraction: avg(&|s| s.ground_fraction),
        elevation_hist: avg_vec(&|s| &s.elevation_hist),
        occupied_elevation_bins: avg(&|s| s.occupied_elevation_bins as f64).round() as usize,
        mean_intensity: all[0]
            .mean_intensity
            .map(|_| avg(&|s| s.mean_intensity.unwrap_or(0.0))),
    };
    Ok((stats, first.unwrap_or_default()))
}

pub fn compare_scans(a: &Path, b: &Path, bev: Option<&Path>, h: f32, as_json: bool) -> Result<()> {
    let (fa, fb) = (scan_files(a)?, scan_files(b)?);
    let (sa, ca) = mean_stats(&fa, h)?;
    let (sb, cb) = mean_stats(&fb, h)?;
    if let Some(png) = bev {
        render_bev(
            png,
            &[
                (&ca, Colouring::Height(-2.5, 3.0)),
                (&cb, Colouring::Height(-2.5, 3.0)),
            ],
            50.0,
            800,
        )?;
    }
    if as_json {
        print_json(
            &json!({"a": {"scans": fa.len(), "stats": sa}, "b": {"scans": fb.len(), "stats": sb}}),
        );
        return Ok(());
    }
    println!(
        "| metric | A ({} scans) | B ({} scans) |",
        fa.len(),
        fb.len()
    );
    println!("|---|---|---|");
    println!("| points a scan | {} | {} |", sa.points, sb.points);
    println!(
        "| mean range (m) | {:.1} | {:.1} |",
        sa.mean_range, sb.mean_range
    );
    for (k, w) in RANGE_EDGES.windows(2).enumerate() {
        println!(
            "| range {:.0}–{:.0} m | {:.1} % | {:.1} % |",
            w[0],
            w[1],
            100.0 * sa.range_hist[k],
            100.0 * sb.range_hist[k]
        );
    }
    println!(
        "| ground fraction | {:.1} % | {:.1} % |",
        100.0 * sa.ground_fraction,
        100.0 * sb.ground_fraction
    );
    println!(
        "| 1° elevation bins with ≥ 0.2 % | {} | {} |",
        sa.occupied_elevation_bins, sb.occupied_elevation_bins
    );
    for k in (0..28).step_by(4) {
        let (x, y): (f64, f64) = (
            sa.elevation_hist[k..k + 4].iter().sum(),
            sb.elevation_hist[k..k + 4].iter().sum(),
        );
        println!(
            "| elevation {}° to {}° | {:.1} % | {:.1} % |",
            3 - k as i32,
            -1 - k as i32,
            100.0 * x,
            100.0 * y
        );
    }
    if let (Some(x), Some(y)) = (sa.mean_intensity, sb.mean_intensity) {
        println!("| mean intensity | {x:.3} | {y:.3} |");
    }
    Ok(())
}

pub(crate) fn ground_config(config: Option<&Path>, sensor: SensorPreset) -> Result<GroundConfig> {
    match config {
        Some(p) => GroundConfig::from_toml(p),
        None => Ok(GroundConfig::preset(sensor)),
    }
}

pub fn ground(
    input: &Path,
    out: &Path,
    png: Option<&Path>,
    config: Option<&Path>,
    sensor: SensorPreset,
    data: PcdData,
    as_json: bool,
) -> Result<()> {
    let mut g = GroundProbability::new(ground_config(config, sensor)?)?;
    let files = scan_files(input)?;
    let many = input.is_dir();
    if many {
        std::fs::create_dir_all(out).map_err(|e| Error::io(out, e))?;
    }
    let mut summary = Vec::new();
    let mut last = None;
    for f in &files {
        let cloud = read_cloud(f)?;
        let t = std::time::Instant::now();
        let prob = g.estimate(&cloud);
        let ms = t.elapsed().as_secs_f64() * 1e3;
        let target = if many {
            out.join(f.file_stem().unwrap_or_default())
                .with_extension("pcd")
        } else {
            out.to_path_buf()
        };
        write_pcd(&target, &cloud, &[("ground_prob", &prob)], data)?;
        let ground = prob.iter().filter(|&&p| p > 0.5).count();
        summary.push(
            json!({"scan": f, "out": target, "points": cloud.len(), "ground": ground, "ms": ms}),
        );
        last = Some((cloud, prob));
    }
    if let (Some(png), Some((cloud, prob))) = (png, &last) {
        render_bev(png, &[(cloud, Colouring::Values(prob))], 50.0, 800)?;
    }
    if as_json {
        print_json(&json!(summary));
    } else {
        for s in &summary {
            println!(
                "{}: {} of {} points ground (P_G > 0.5), {:.1} ms -> {}",
                s["scan"].as_str().unwrap_or_default(),
                s["ground"],
                s["points"],
                s["ms"].as_f64().unwrap_or(0.0),
                s["out"].as_str().unwrap_or_default()
            );
        }
    }
    Ok(())
}
