//! `bench ground` and `bench simulate`: P_G's and the simulator's time a
//! scan, each against its peer where there is one.

use std::path::Path;

use serde_json::json;

use crate::cloud::PointCloud;
use crate::error::{Error, Result};
use crate::ground::{GroundConfig, GroundProbability};
use crate::io::{read_cloud, scan_files};
use crate::pose::Trajectory;
use crate::report::print_json;
use crate::sim::{LidarModel, SensorPreset, Simulator};
use crate::stats::percentile;

pub fn bench_simulate(
    trajectory: &Path,
    calib: Option<&Path>,
    sensor: SensorPreset,
    scans: usize,
    as_json: bool,
) -> Result<()> {
    use rayon::prelude::*;
    let mut traj = Trajectory::read(trajectory, None)?;
    if let Some(c) = calib {
        traj = traj.camera_to_lidar(&crate::pose::read_calib_tr(c)?)?;
    }
    let model = LidarModel::preset(sensor);
    let rays = model.rays();
    let t0 = std::time::Instant::now();
    let sim = Simulator::new(&traj, model, 0, true);
    let world_s = t0.elapsed().as_secs_f64();
    let step = (traj.len() / scans.max(1)).max(1);
    let frames: Vec<usize> = (0..traj.len()).step_by(step).take(scans).collect();
    // one scan at a time (latency), then frames in parallel (throughput)
    let mut lat = Vec::new();
    for &i in frames.iter().take(10) {
        let t = std::time::Instant::now();
        std::hint::black_box(sim.scan(&sim.render_pose(&traj.poses[i]), traj.time(i), i as u64));
        lat.push(t.elapsed().as_secs_f64() * 1e3);
    }
    let t2 = std::time::Instant::now();
    let pts: usize = frames
        .par_iter()
        .map(|&i| {
            sim.scan(&sim.render_pose(&traj.poses[i]), traj.time(i), i as u64)
                .cloud
                .len()
        })
        .sum();
    let dt = t2.elapsed().as_secs_f64();
    lat.sort_by(f64::total_cmp);
    let v = json!({
        "sensor": format!("{sensor:?}"),
        "threads": rayon::current_num_threads(),
        "world_build_s": world_s,
        "primitives": sim.world.scene.prims.len(),
        "scans": frames.len(),
        "scans_per_s": frames.len() as f64 / dt,
        "rays_per_s": (frames.len() * rays) as f64 / dt,
        "points_per_scan": pts as f64 / frames.len().max(1) as f64,
        "scan_ms_median": lat.get(lat.len() / 2).copied().unwrap_or(0.0),
    });
    if as_json {
        print_json(&v);
    } else {
        println!(
            "| simulate ({:?}, {} threads) | value |",
            sensor,
            rayon::current_num_threads()
        );
        println!("|---|---|");
        println!(
            "| world build | {:.2} s ({} primitives) |",
            world_s,
            sim.world.scene.prims.len()
        );
        println!(
            "| scans / s (frames in parallel) | {:.1} |",
            frames.len() as f64 / dt
        );
        println!(
            "| rays / s | {:.2} M |",
            (frames.len() * rays) as f64 / dt / 1e6
        );
        println!(
            "| one scan, median | {:.1} ms |",
            v["scan_ms_median"].as_f64().unwrap_or(0.0)
        );
        println!(
            "| points a scan | {:.0} |",
            pts as f64 / frames.len().max(1) as f64
        );
    }
    Ok(())
}

pub fn bench_ground(scans: &Path, repeat: usize, as_json: bool) -> Result<()> {
    let clouds: Vec<PointCloud> = scan_files(scans)?
        .iter()
        .map(|f| read_cloud(f))
        .collect::<Result<_>>()?;
    let run = |threads: usize| -> Result<Vec<f64>> {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .map_err(|e| Error::InvalidArgument(e.to_string()))?;
        pool.install(|| {
            let mut times = Vec::new();
            for _ in 0..repeat.max(1) {
                let mut g = GroundProbability::new(GroundConfig::default())?;
                for c in &clouds {
                    let t = std::time::Instant::now();
                    std::hint::black_box(g.estimate(c));
                    times.push(t.elapsed().as_secs_f64() * 1e3);
                }
            }
            Ok(times)
        })
    };
    let stats = |mut v: Vec<f64>| {
        v.sort_by(f64::total_cmp);
        let mean = v.iter().sum::<f64>() / v.len().max(1) as f64;
        (mean, percentile(&v, 0.5), percentile(&v, 0.99))
    };
    let one = stats(run(1)?);
    let all_threads = rayon::current_num_threads();
    let all = stats(run(all_threads)?);
    if as_json {
        print_json(&json!({
            "scans": clouds.len(), "repeat": repeat,
            "one_thread_ms": {"mean": one.0, "median": one.1, "p99": one.2},
            "all_threads": all_threads,
            "all_threads_ms": {"mean": all.0, "median": all.1, "p99": all.2},
        }));
    } else {
        println!(
            "| ground P_G ({} scans × {repeat}) | mean ms | median ms | p99 ms |",
            clouds.len()
        );
        println!("|---|---|---|---|");
        println!("| 1 thread | {:.2} | {:.2} | {:.2} |", one.0, one.1, one.2);
        println!(
            "| {all_threads} threads | {:.2} | {:.2} | {:.2} |",
            all.0, all.1, all.2
        );
    }
    Ok(())
}
