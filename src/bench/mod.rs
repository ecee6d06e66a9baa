//! `placemap bench …` and `placemap crashtest`: benchmarks and harnesses
//! that drive the library or a running server and report tables. They are
//! not the server: nothing here runs inside it.

pub mod crashtest;
pub mod encoding;
pub mod index;
pub mod load;
pub mod rebuild;
pub mod recording;
pub mod reloc;
pub mod scale;
pub mod scans;
pub mod synth;
pub mod uot;

use std::path::PathBuf;

use clap::Subcommand;

use crate::error::{Error, Result};
use crate::sim::SensorPreset;

/// The drive a benchmark's map is simulated along (`bench serve`, `load`
/// and `scale`).
#[derive(Debug, clap::Args)]
pub struct Drive {
    #[arg(long, default_value = "../shared/data/kitti/poses/00.txt")]
    pub trajectory: PathBuf,
    #[arg(long, default_value = "../shared/data/kitti/poses/Tr_00-02.txt")]
    pub calib: PathBuf,
    /// Every K-th frame is a keyframe (KITTI 00 at 3: 1514).
    #[arg(long, default_value_t = 3)]
    pub stride: usize,
}

#[derive(Debug, Subcommand)]
pub enum BenchCommand {
    /// The server end to end over loopback: a simulated map streamed in
    /// (keyframes/s), Query p50/p99, and Relocalize under concurrent
    /// clients (p50/p99, req/s, batch sizes, success against the truth).
    Serve {
        #[command(flatten)]
        drive: Drive,
        #[arg(long, default_value_t = 40)]
        queries: usize,
        /// Concurrent clients, in turn.
        #[arg(long, value_delimiter = ',', default_value = "1,8,32")]
        clients: Vec<usize>,
        /// Relocalizations at each concurrency, shared by its clients (each
        /// sends at least 2).
        #[arg(long, default_value_t = 64)]
        requests: usize,
        #[arg(long, default_value_t = 5)]
        k: u32,
        /// Relocalizations a batch may hold (1: no batching), for comparison.
        #[arg(long)]
        max_batch: Option<usize>,
        /// The server's UOT engine (`serve --engine`): `cpu`, or `wgpu`.
        #[arg(long)]
        engine: Option<String>,
        /// Where the simulated scans are kept between runs.
        #[arg(long, default_value = "placemap-bench")]
        work: PathBuf,
        #[arg(long)]
        json: bool,
    },
    /// A mixed load over loopback (Query, Relocalize and uploads from many
    /// clients at once, for a while): errors, p50/p99, throughput, and the
    /// server's resident memory sampled each second.
    Load {
        #[arg(long, default_value_t = 64)]
        clients: usize,
        #[arg(long, default_value_t = 60.0)]
        seconds: f64,
        #[command(flatten)]
        drive: Drive,
        #[arg(long, default_value = "placemap-bench")]
        work: PathBuf,
        /// A PostgreSQL URL: the servers keep the map there (its `bench`
        /// map is dropped first).
        #[arg(long)]
        store: Option<String>,
        /// Servers over that database, the clients spread over them; the
        /// first ingests, the others start after and load the map.
        #[arg(long, default_value_t = 1)]
        replicas: usize,
        #[arg(long)]
        json: bool,
    },
    /// Anchoring: a drive in its own drifting frame anchored onto a map
    /// of the same place by the server's own code, in process: keyframes
    /// a second, the stage times, and the ATE it ended with. Simulates
    /// MulRan KAIST01 (the map) and KAIST02 (the drive) along their real
    /// trajectories into WORK first, unless there already.
    Anchor {
        #[arg(long, default_value = "../shared/data/mulran/kaist01_poses.txt")]
        map_trajectory: PathBuf,
        #[arg(long, default_value = "../shared/data/mulran/kaist02_poses.txt")]
        trajectory: PathBuf,
        /// Every K-th pose (8: 1029 map and 1118 drive keyframes).
        #[arg(long, default_value_t = 8)]
        stride: usize,
        /// The drive's odometry drift (% of the distance).
        #[arg(long, default_value_t = 1.5)]
        drift: f64,
        #[arg(long, default_value = "placemap-bench/anchor")]
        work: PathBuf,
        #[arg(long)]
        json: bool,
    },
    /// A keyframe's bytes on disk in the old and the compact encoding,
    /// where the compact one's go, and its decode time (each scan of a
    /// folder a keyframe, uploaded through the service).
    Encoding {
        #[arg(long, default_value = "../shared/data/kitti/00/velodyne")]
        scans: PathBuf,
        #[arg(long, default_value = "hdl64")]
        sensor: String,
        /// Decode passes over every keyframe (the best is kept).
        #[arg(long, default_value_t = 5)]
        repeat: usize,
        /// zstd levels to re-encode every keyframe at, for its bytes and
        /// encode time beside the encoder's own level.
        #[arg(long, value_delimiter = ',')]
        levels: Vec<i32>,
        #[arg(long)]
        json: bool,
    },
    /// A map grown to each size (real simulated keyframes, the rest made
    /// from them), served by a replica on sled or PostgreSQL: bytes a
    /// keyframe on disk and in memory, start-up to ready, Query and
    /// Relocalize p50/p99, and recall@1 of real queries.
    Scale {
        /// The sizes to grow the map to, in turn.
        #[arg(long, value_delimiter = ',', default_value = "10000")]
        keyframes: Vec<usize>,
        /// A PostgreSQL URL: the map is kept there (its `bench` map is
        /// dropped first), not in sled under WORK.
        #[arg(long)]
        store: Option<String>,
        #[command(flatten)]
        drive: Drive,
        #[arg(long, default_value_t = 40)]
        queries: usize,
        #[arg(long, default_value_t = 5)]
        k: u32,
        #[arg(long, default_value = "placemap-bench")]
        work: PathBuf,
        #[arg(long)]
        json: bool,
    },
    /// The start-up index rebuild over a store of N full-size keyframes.
    Rebuild {
        #[arg(long, default_value_t = 10_000)]
        keyframes: usize,
        /// Where the store is made (kept, so reruns only time the open).
        #[arg(long, default_value = "placemap-bench/rebuild-store")]
        store: PathBuf,
        #[arg(long)]
        json: bool,
    },
    /// The batched UOT kernel alone: ms a solve, GFLOP/s, GB/s, and the
    /// memory-bandwidth floor.
    Uot {
        #[arg(long, value_delimiter = ',', default_value = "1,5,32")]
        batch: Vec<usize>,
        #[arg(long, value_delimiter = ',', default_value = "256,1024,4096")]
        size: Vec<usize>,
        #[arg(long, default_value_t = 5)]
        iterations: usize,
        #[arg(long, default_value_t = 3)]
        repeat: usize,
        /// Skip shapes whose working set would pass this many GiB.
        #[arg(long, default_value_t = 6.0)]
        max_gib: f64,
        /// Engines to time, side by side: `cpu` (the fused kernel), `flex`
        /// (burn's CPU backend) and, when built with `--features wgpu`, `wgpu`.
        #[arg(
            long,
            alias = "device",
            value_delimiter = ',',
            default_value = "cpu,flex"
        )]
        engine: Vec<String>,
        #[arg(long)]
        json: bool,
    },
    /// The relocalizer end to end: one real query against precomputed
    /// candidates (ground, keypoints and features of the query; UOT for all
    /// candidates in one batch; weights, EM and SVD; ICP), ms a stage.
    Relocalize {
        /// A folder of scans.
        #[arg(long, default_value = "../shared/data/kitti/00/velodyne")]
        scans: PathBuf,
        /// The query's file stem.
        #[arg(long, default_value = "000095")]
        query: String,
        /// The candidates' file stems.
        #[arg(
            long,
            value_delimiter = ',',
            default_value = "000094,000199,000198,000010,000000"
        )]
        candidates: Vec<String>,
        #[arg(long, default_value_t = 1024)]
        keypoints: usize,
        #[arg(long, default_value_t = 15)]
        repeat: usize,
        /// `cpu` (the fused kernel), `flex`, or `wgpu`.
        #[arg(long, default_value = "cpu")]
        engine: String,
        #[arg(long)]
        json: bool,
    },
    /// Scan Context: descriptor time a real scan, and query time against
    /// 1k, 10k and 100k keyframes.
    ScanContext {
        /// A folder of scans (descriptor timing, and seeds for synthetic keyframes).
        scans: PathBuf,
        /// Database sizes.
        #[arg(long, value_delimiter = ',', default_value = "1000,10000,100000")]
        sizes: Vec<usize>,
        #[arg(long, default_value_t = 500)]
        queries: usize,
        #[arg(long)]
        json: bool,
    },
    /// RING: descriptor time a real scan, and query time (key candidates,
    /// exact re-rank, verification) against 1k, 10k and 100k keyframes.
    Ring {
        /// A folder of scans (descriptor timing, and seeds for synthetic keyframes).
        scans: PathBuf,
        /// Database sizes.
        #[arg(long, value_delimiter = ',', default_value = "1000,10000,100000")]
        sizes: Vec<usize>,
        #[arg(long, default_value_t = 500)]
        queries: usize,
        #[arg(long)]
        json: bool,
    },
    /// A ROS 2 bag read into keyframes (poses, then scans), beside the
    /// same scans as a KITTI folder (`--folder`).
    Recording {
        bag: PathBuf,
        #[arg(long)]
        topic: Option<String>,
        #[arg(long)]
        pose_topic: Option<String>,
        /// The KITTI folder the bag was written from (`simulate --mcap`).
        #[arg(long)]
        folder: Option<PathBuf>,
        #[arg(long, default_value_t = 3)]
        repeat: usize,
        #[arg(long)]
        json: bool,
    },
    /// Ground probability time a scan, one thread and all threads.
    Ground {
        /// A folder of scans (or a dataset folder).
        scans: PathBuf,
        #[arg(long, default_value_t = 5)]
        repeat: usize,
        #[arg(long)]
        json: bool,
    },
    /// Scans a second of the simulator along a trajectory.
    Simulate {
        #[arg(long)]
        trajectory: PathBuf,
        #[arg(long)]
        calib: Option<PathBuf>,
        #[arg(long, value_enum, default_value = "hdl64")]
        sensor: SensorPreset,
        /// Scans to render.
        #[arg(long, default_value_t = 60)]
        scans: usize,
        #[arg(long)]
        json: bool,
    },
}

pub(crate) fn parse_range(s: &str) -> std::result::Result<(usize, Option<usize>), String> {
    let (a, b) = s
        .split_once("..")
        .ok_or_else(|| format!("{s:?} is not A..B"))?;
    let a = if a.is_empty() {
        0
    } else {
        a.parse().map_err(|_| format!("bad start {a:?}"))?
    };
    let b = if b.is_empty() {
        None
    } else {
        Some(b.parse().map_err(|_| format!("bad end {b:?}"))?)
    };
    Ok((a, b))
}

/// Runs one benchmark.
pub fn run(which: BenchCommand) -> Result<()> {
    match which {
        BenchCommand::Serve {
            drive,
            queries,
            clients,
            requests,
            k,
            max_batch,
            engine,
            work,
            json,
        } => {
            let server_env = [
                max_batch.map(|b| ("PLACEMAP_BATCH_MAX".to_string(), b.to_string())),
                engine.map(|e| ("PLACEMAP_ENGINE".to_string(), e)),
            ];
            let config = load::LoadConfig {
                trajectory: drive.trajectory,
                calib: Some(drive.calib),
                stride: drive.stride,
                queries,
                clients,
                requests,
                k,
                server_env: server_env.into_iter().flatten().collect(),
                work,
                store: None,
                replicas: 1,
            };
            let r = load::run(&config)?;
            if json {
                println!("{}", serde_json::to_string_pretty(&r).unwrap_or_default());
            } else {
                load::print(&r);
            }
            Ok(())
        }
        BenchCommand::Scale {
            keyframes,
            store,
            drive,
            queries,
            k,
            work,
            json,
        } => {
            let config = scale::ScaleConfig {
                load: load::LoadConfig {
                    trajectory: drive.trajectory,
                    calib: Some(drive.calib),
                    stride: drive.stride,
                    queries,
                    clients: vec![1],
                    requests: 0,
                    k,
                    server_env: Vec::new(),
                    work,
                    store,
                    replicas: 1,
                },
                keyframes,
            };
            let r = scale::run(&config)?;
            if json {
                crate::report::print_json(&serde_json::json!(r));
            } else {
                scale::print(&r);
            }
            Ok(())
        }
        BenchCommand::Rebuild {
            keyframes,
            store,
            json,
        } => rebuild::bench_rebuild(keyframes, &store, json),
        BenchCommand::Encoding {
            scans,
            sensor,
            repeat,
            levels,
            json,
        } => encoding::bench_encoding(&scans, &sensor, repeat, &levels, json),
        BenchCommand::Anchor {
            map_trajectory,
            trajectory,
            stride,
            drift,
            work,
            json,
        } => bench_anchor(&map_trajectory, &trajectory, stride, drift, &work, json),
        BenchCommand::Load {
            clients,
            seconds,
            drive,
            work,
            store,
            replicas,
            json,
        } => {
            let config = load::LoadConfig {
                trajectory: drive.trajectory,
                calib: Some(drive.calib),
                stride: drive.stride,
                queries: 40,
                clients: vec![clients],
                requests: 0,
                k: 5,
                server_env: Vec::new(),
                work,
                store,
                replicas,
            };
            let r = load::run_mixed(&config, clients, seconds)?;
            if json {
                println!("{}", serde_json::to_string_pretty(&r).unwrap_or_default());
            } else {
                load::print_mixed(&r);
            }
            if r.errors > 0 {
                return Err(Error::Unavailable(format!("{} requests failed", r.errors)));
            }
            Ok(())
        }
        BenchCommand::Uot {
            batch,
            size,
            iterations,
            repeat,
            max_gib,
            engine,
            json,
        } => uot::bench_uot(&batch, &size, iterations, repeat, max_gib, &engine, json),
        BenchCommand::Relocalize {
            scans,
            query,
            candidates,
            keypoints,
            repeat,
            engine,
            json,
        } => reloc::bench_relocalize(
            &scans,
            &query,
            &candidates,
            keypoints,
            repeat,
            &engine,
            json,
        ),
        BenchCommand::ScanContext {
            scans,
            sizes,
            queries,
            json,
        } => index::bench_scan_context(&scans, &sizes, queries, json),
        BenchCommand::Ring {
            scans,
            sizes,
            queries,
            json,
        } => index::bench_ring(&scans, &sizes, queries, json),
        BenchCommand::Ground {
            scans,
            repeat,
            json,
        } => scans::bench_ground(&scans, repeat, json),
        BenchCommand::Recording {
            bag,
            topic,
            pose_topic,
            folder,
            repeat,
            json,
        } => recording::bench_recording(&bag, topic, pose_topic, folder.as_deref(), repeat, json),
        BenchCommand::Simulate {
            trajectory,
            calib,
            sensor,
            scans,
            json,
        } => scans::bench_simulate(&trajectory, calib.as_deref(), sensor, scans, json),
    }
}

/// `placemap bench anchor`.
fn bench_anchor(
    map_trajectory: &std::path::Path,
    trajectory: &std::path::Path,
    stride: usize,
    drift: f64,
    work: &std::path::Path,
    json: bool,
) -> Result<()> {
    use crate::sim::{LidarModel, SensorPreset, SimulateJob, simulate_dataset};
    let (map_dir, drive_dir) = (work.join("00"), work.join("01"));
    if !drive_dir.join(crate::dataset::ODOMETRY_FILE).is_file() {
        let r = simulate_dataset(
            &SimulateJob {
                trajectory: map_trajectory.to_path_buf(),
                sessions: vec![trajectory.to_path_buf()],
                calib: None,
                out: work.to_path_buf(),
                sensor: LidarModel::preset(SensorPreset::Hdl64),
                seed: 0,
                stride,
                frames: (0, None),
                moving_cars: true,
                overview: None,
                odometry_drift: Some((drift, 1)),
            },
            false,
        )?;
        eprintln!("simulated {} scans into {}", r.frames, work.display());
    }
    let map = crate::dataset::Dataset::open(&map_dir, None)?;
    let drive = crate::dataset::Dataset::open(&drive_dir, None)?;
    let r = crate::eval::anchoring::evaluate(
        Some(&map),
        &drive,
        None,
        &crate::eval::anchoring::AnchoringConfig::default(),
        std::io::IsTerminal::is_terminal(&std::io::stderr()) && !json,
    )?;
    if json {
        crate::report::print_json(&serde_json::json!(r));
        return Ok(());
    }
    let stages = r.stages.unwrap_or_default();
    println!(
        "{} keyframes anchored onto {} in {:.1} s: {:.1} keyframes/s ({:?})",
        r.session_keyframes, r.map_keyframes, r.anchor_seconds, r.keyframes_per_second, r.state
    );
    println!(
        "stages: closures {:.1} s, solve {:.1} s, write and index {:.1} s",
        stages.closures, stages.solve, stages.write
    );
    if let Some(a) = r.after_map_frame {
        println!(
            "ATE in the map frame: RMSE {:.3} m, max {:.3} m, worst rotation {:.2}° (raw odometry, aligned: RMSE {:.1} m)",
            a.rmse_m, a.max_m, a.max_rotation_deg, r.before_aligned.rmse_m
        );
    }
    Ok(())
}
