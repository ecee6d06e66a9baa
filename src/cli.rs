//! The `placemap` command line: parse, dispatch, print. No logic of its own
//! beyond formatting; every subcommand calls the library.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use clap::{Parser, Subcommand};
use serde_json::json;

use crate::cloud::PointCloud;
use crate::dataset::Dataset;
use crate::descriptor::{
    DescriptorKind, GlobalDescriptor, GroundMode, ScanContext, ScanContextConfig,
    ScanContextDescriptor,
};
use crate::error::{Error, Result};
use crate::eval::place_recognition::{PlaceRecognitionConfig, evaluate};
use crate::ground::{GroundConfig, GroundProbability};
use crate::index::{PlaceIndex, QueryOptions};
use crate::io::{PcdData, PlyEncoding, WriteOptions, read_cloud, write_cloud, write_pcd};
use crate::learned::train::TrainConfig;
use crate::pose::{Trajectory, revisit_frames};
use crate::relocalize::{Relocalizer, RelocalizerConfig, Weighting};
use crate::render::{Colouring, render_bev, render_pr_curves};
use crate::sim::{LidarModel, SensorPreset, SimulateJob, Simulator, simulate_dataset};
use crate::stats::{RANGE_EDGES, ScanStats, percentile, scan_stats};

#[derive(Debug, Parser)]
#[command(
    name = "placemap",
    version,
    about = "LiDAR place recognition and relocalization map server"
)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Debug, Subcommand)]
pub enum Command {
    /// Simulate a LiDAR along a trajectory and write a KITTI-layout dataset.
    Simulate(SimulateArgs),
    /// Describe a scan, a pose file or a dataset folder.
    Info {
        path: PathBuf,
        #[arg(long)]
        json: bool,
    },
    /// Convert a point file between KITTI .bin, PCD, PLY (and from LAS).
    Convert {
        input: PathBuf,
        output: PathBuf,
        /// PCD DATA encoding.
        #[arg(long, value_enum, default_value = "binary")]
        pcd_data: PcdData,
        /// PLY encoding.
        #[arg(long, value_enum, default_value = "binary-little-endian")]
        ply_encoding: PlyEncoding,
    },
    /// Compare two sets of scans (real against simulated): points, ranges,
    /// ground fraction, beam pattern; optionally a bird's-eye PNG.
    CompareScans {
        /// A scan file, a folder of .bin scans or a dataset folder.
        a: PathBuf,
        b: PathBuf,
        #[arg(long)]
        bev: Option<PathBuf>,
        #[arg(long, default_value_t = 1.73)]
        sensor_height: f32,
        #[arg(long)]
        json: bool,
    },
    /// Ground probability P_G for a scan (or every scan of a folder, in
    /// order, with the thresholds adapting): writes PCD with `ground_prob`.
    Ground {
        /// A scan file, or a folder of scans (then OUT is a folder).
        input: PathBuf,
        #[arg(long)]
        out: PathBuf,
        /// Also a bird's-eye PNG coloured by P_G (for a folder: of the last scan).
        #[arg(long)]
        png: Option<PathBuf>,
        /// A TOML file of ground parameters (see `GroundConfig`).
        #[arg(long)]
        config: Option<PathBuf>,
        #[arg(long, value_enum, default_value = "hdl64")]
        sensor: SensorPreset,
        #[arg(long, value_enum, default_value = "binary")]
        pcd_data: PcdData,
        #[arg(long)]
        json: bool,
    },
    /// Registers SOURCE onto TARGET with no prior: prints the transform
    /// mapping SOURCE's frame into TARGET's (12 numbers, KITTI order) and its
    /// confidence.
    Register {
        source: PathBuf,
        target: PathBuf,
        #[arg(long, value_enum, default_value = "nfc")]
        weighting: Weighting,
        #[arg(long, value_enum, default_value = "hdl64")]
        sensor: SensorPreset,
        #[arg(long, default_value_t = 1024)]
        keypoints: usize,
        /// A trained model (or `default`): its features in place of FPFH
        /// (and its keypoint count in place of --keypoints).
        #[arg(long)]
        model: Option<String>,
        #[arg(long)]
        json: bool,
    },
    /// Train the learned local features and global descriptor with the
    /// NFC losses; writes OUT.bpk (weights), OUT.json (metadata), OUT.png
    /// (loss curve) and OUT.optim.bpk (to resume).
    Train(TrainArgs),
    /// Evaluations under the paper's protocols.
    Eval {
        #[command(subcommand)]
        which: EvalCommand,
    },
    /// Benchmarks that print a table.
    Bench {
        #[command(subcommand)]
        which: BenchCommand,
    },
    /// Run the map server: gRPC and REST over the embedded store. Settings
    /// come from `--config`, then `PLACEMAP_*` variables, then these flags.
    Serve(ServeArgs),
    /// Exit 0 when a server's `/healthz` answers 200 (for container
    /// health checks, which have no curl).
    Healthcheck {
        #[arg(long, env = "PLACEMAP_REST_ADDR", default_value = "127.0.0.1:8080")]
        rest_addr: std::net::SocketAddr,
        /// The server speaks TLS (set, as in its container, when it has a
        /// certificate): ask over HTTPS. The certificate is not checked:
        /// this asks the local process whether it answers, nothing more.
        #[arg(long, env = "PLACEMAP_TLS_CERT")]
        tls_cert: Option<PathBuf>,
    },
    /// Kill the server (SIGKILL) at random moments while clients stream
    /// keyframes, restart it, and check the store against what the clients
    /// were told. Exits non-zero on any violation.
    Crashtest {
        #[arg(long, default_value_t = 20)]
        kills: usize,
        #[arg(long, default_value_t = 3)]
        clients: usize,
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Scans the clients send (the first 4 `.bin`, every 4th point).
        #[arg(long, default_value = "../shared/data/kitti/00/velodyne")]
        scans: PathBuf,
        /// Start from a copy of this store (e.g. an older schema's).
        #[arg(long)]
        from: Option<PathBuf>,
        /// The store the server uses (made afresh).
        #[arg(long, default_value = "placemap-crashtest")]
        data: PathBuf,
        #[arg(long)]
        json: bool,
    },
    /// Stream a dataset to a running server as one session (gRPC).
    Ingest {
        /// A sequence folder, or a KITTI root with `--seq`.
        dataset: PathBuf,
        #[arg(long)]
        map: String,
        #[arg(long)]
        seq: Option<String>,
        /// Every K-th scan.
        #[arg(long, default_value_t = 1)]
        stride: usize,
        /// The map's sensor, if the map is created.
        #[arg(long, default_value = "hdl64")]
        sensor: String,
        /// The map's global descriptor, if the map is created (the
        /// server's default, ring, unless given).
        #[arg(long, value_enum)]
        descriptor: Option<DescriptorKind>,
        #[command(flatten)]
        server: ServerAddr,
        #[arg(long)]
        json: bool,
    },
    /// The top-k places for a scan, from a running server.
    Query {
        scan: PathBuf,
        #[arg(long)]
        map: String,
        #[arg(long, default_value_t = 5)]
        k: u32,
        #[command(flatten)]
        server: ServerAddr,
        #[arg(long)]
        json: bool,
    },
    /// A scan's pose in a map, from a running server.
    Relocalize {
        scan: PathBuf,
        #[arg(long)]
        map: String,
        #[arg(long, default_value_t = 5)]
        k: u32,
        /// A prior LiDAR pose in the map frame: 12 comma-separated numbers.
        #[arg(long)]
        prior: Option<String>,
        /// The prior's radius (m).
        #[arg(long, default_value_t = crate::service::PRIOR_RADIUS)]
        radius: f64,
        #[command(flatten)]
        server: ServerAddr,
        #[arg(long)]
        json: bool,
    },
}

/// Where the clients find the server.
#[derive(Debug, clap::Args)]
pub struct ServerAddr {
    #[arg(long, env = "PLACEMAP_GRPC_ADDR", default_value = "127.0.0.1:50051")]
    pub grpc_addr: String,
    /// Largest message sent or received (bytes).
    #[arg(long, default_value_t = 64 << 20)]
    pub max_message_bytes: usize,
    /// The server's API key, when it has keys.
    #[arg(long, env = "PLACEMAP_API_KEY", hide_env_values = true)]
    pub api_key: Option<String>,
    /// Speak TLS, trusting the CA (or self-signed certificate) in this PEM
    /// file; an `https://` address with no CA trusts the system's roots.
    #[arg(long, env = "PLACEMAP_TLS_CA")]
    pub tls_ca: Option<PathBuf>,
    /// The name the server's certificate must carry, when the address is
    /// not it (an IP, a tunnel).
    #[arg(long, env = "PLACEMAP_TLS_NAME")]
    pub tls_name: Option<String>,
}

impl ServerAddr {
    fn remote(&self) -> crate::client::Remote {
        crate::client::Remote {
            addr: self.grpc_addr.clone(),
            max_message_bytes: self.max_message_bytes,
            api_key: self.api_key.clone(),
            tls_ca: self.tls_ca.clone(),
            tls_name: self.tls_name.clone(),
        }
    }
}

#[derive(Debug, clap::Args)]
pub struct ServeArgs {
    /// The embedded store's folder [default: ./placemap-data].
    #[arg(long)]
    pub data: Option<PathBuf>,
    /// [default: 127.0.0.1:50051]
    #[arg(long)]
    pub grpc_addr: Option<std::net::SocketAddr>,
    /// [default: 127.0.0.1:8080]
    #[arg(long)]
    pub rest_addr: Option<std::net::SocketAddr>,
    /// A TOML file of settings (see `--print-config`).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Ingest a simulated demo map first (once per store) and print
    /// commands to try.
    #[arg(long)]
    pub demo: bool,
    /// Listen beyond loopback without API keys (a trusted network only).
    #[arg(long)]
    pub insecure: bool,
    /// Print the effective settings as TOML and exit.
    #[arg(long)]
    pub print_config: bool,
    /// A trained model (`placemap train`'s OUT, or `default`, the one in
    /// `models/`): maps created from now on use its features and NetVLAD
    /// descriptor in place of FPFH and Scan Context.
    #[arg(long)]
    pub model: Option<String>,
}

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
    #[arg(long, value_parser = parse_range)]
    pub frames: Option<(usize, Option<usize>)>,
    /// Leave out the cars that drive along the route.
    #[arg(long)]
    pub no_moving_cars: bool,
    /// Also render a top-down view of the world (±60 m) around the first
    /// frame to this PNG.
    #[arg(long)]
    pub overview: Option<PathBuf>,
    #[arg(long)]
    pub json: bool,
}

#[derive(Debug, Subcommand)]
pub enum EvalCommand {
    /// LCDNet's place-recognition protocols (AP 1 and 2, max F1, recall@1/5).
    PlaceRecognition(PlaceRecognitionArgs),
    /// LCDNet's registration protocol (success, RME, TME), or real pairs
    /// under perturbation.
    Registration(RegistrationArgs),
    /// The product path: one session's keyframes indexed through the
    /// service, another's scans relocalized with no prior (recall@1/5,
    /// success, accuracy, ms a query).
    CrossSession(CrossSessionArgs),
}

#[derive(Debug, clap::Args)]
pub struct CrossSessionArgs {
    /// The map's session: a sequence folder (as `simulate` writes).
    #[arg(long)]
    pub map: PathBuf,
    /// The queries' session, in the same frame.
    #[arg(long)]
    pub queries: PathBuf,
    /// The map's descriptor (the server's default, ring, unless given).
    #[arg(long, value_enum)]
    pub descriptor: Option<DescriptorKind>,
    /// Candidates each relocalization registers.
    #[arg(long, default_value_t = 5)]
    pub k: usize,
    /// Only queries whose heading differs from the nearest keyframe's by
    /// more than 90°.
    #[arg(long)]
    pub reverse_only: bool,
    /// A trained model (`placemap train`'s OUT, or `default`), as
    /// `serve --model` would run.
    #[arg(long)]
    pub model: Option<String>,
    /// Draw the map's track and the queries coloured by outcome.
    #[arg(long)]
    pub plot: Option<PathBuf>,
    /// Write every query's result too.
    #[arg(long)]
    pub details: bool,
    #[arg(long)]
    pub json: bool,
}

#[derive(Debug, clap::Args)]
pub struct RegistrationArgs {
    /// A sequence folder, or a KITTI root with --seq.
    #[arg(long)]
    pub dataset: PathBuf,
    #[arg(long)]
    pub seq: Option<String>,
    /// One or more of uniform, ground, nfc (comma-separated) for the ablation.
    #[arg(long, value_enum, value_delimiter = ',', default_value = "nfc")]
    pub weighting: Vec<Weighting>,
    /// Explicit source:target frame pairs, e.g. 95:94,199:198.
    #[arg(long, value_delimiter = ',', value_parser = parse_pair)]
    pub pairs: Option<Vec<(usize, usize)>>,
    /// Turn each source by 0, 90, 180 and −143° and shift it a few metres.
    #[arg(long)]
    pub perturb: bool,
    /// Use Scan Context's yaw as a second starting pose.
    #[arg(long)]
    pub yaw_hint: bool,
    /// Consensus seeds for NFC's EM rounds, one or more (comma-separated)
    /// for the ablation; 0 starts EM from the Kabsch pose alone, as the paper.
    #[arg(long, value_delimiter = ',', default_value = "3")]
    pub seeds: Vec<usize>,
    /// FPFH alone, without the gravity-aware context beside it.
    #[arg(long)]
    pub no_context: bool,
    /// A trained model (`placemap train`'s OUT, or `default`): its local
    /// features in place of FPFH, with the keypoints and transport
    /// parameters it was trained for.
    #[arg(long)]
    pub model: Option<String>,
    /// Draw the reliability diagram (success share against confidence) of
    /// every variant to this PNG.
    #[arg(long)]
    pub plot: Option<PathBuf>,
    /// At most this many revisit pairs, evenly spread.
    #[arg(long)]
    pub max_pairs: Option<usize>,
    #[arg(long, default_value_t = 1024)]
    pub keypoints: usize,
    #[arg(long, value_enum, default_value = "hdl64")]
    pub sensor: SensorPreset,
    /// Write every pair's result too.
    #[arg(long)]
    pub details: bool,
    #[arg(long)]
    pub json: bool,
}

#[derive(Debug, clap::Args)]
pub struct TrainArgs {
    /// KITTI-layout sequence folders (as `simulate` writes), comma-separated
    /// or repeated.
    #[arg(long, value_delimiter = ',', required = true)]
    pub dataset: Vec<PathBuf>,
    /// Where the model goes: OUT.bpk, OUT.json, OUT.png.
    #[arg(long)]
    pub out: PathBuf,
    /// How the plan is weighted in the losses: uniform (LCDNet), ground, nfc.
    #[arg(long, value_enum, default_value = "nfc")]
    pub weighting: Weighting,
    #[arg(long, default_value_t = TrainConfig::default().seed)]
    pub seed: u64,
    #[arg(long, default_value_t = TrainConfig::default().steps)]
    pub steps: usize,
    /// Pairs a step.
    #[arg(long, default_value_t = TrainConfig::default().batch)]
    pub batch: usize,
    /// Keypoints a training scan gets.
    #[arg(long, default_value_t = TrainConfig::default().keypoints)]
    pub keypoints: usize,
    /// Use every K-th scan of each sequence.
    #[arg(long, default_value_t = TrainConfig::default().stride)]
    pub stride: usize,
    #[arg(long, default_value_t = TrainConfig::default().lr)]
    pub lr: f64,
    /// The cosine schedule's last learning rate, as a fraction of --lr.
    #[arg(long, default_value_t = TrainConfig::default().lr_final)]
    pub lr_final: f64,
    #[arg(long, default_value_t = TrainConfig::default().checkpoint_every)]
    pub checkpoint_every: usize,
    /// Stop with a checkpoint after this many minutes.
    #[arg(long)]
    pub minutes: Option<f64>,
    /// Stop with a checkpoint at this step (the schedule still spans
    /// --steps; --resume goes on from there).
    #[arg(long)]
    pub stop_at: Option<usize>,
    /// Go on from the checkpoint at OUT.
    #[arg(long)]
    pub resume: bool,
    /// Neighbours per keypoint.
    #[arg(long, default_value_t = TrainConfig::default().model.k)]
    pub k: usize,
    /// Local feature length D.
    #[arg(long, default_value_t = TrainConfig::default().model.local_dim)]
    pub local_dim: usize,
    /// NetVLAD clusters.
    #[arg(long, default_value_t = TrainConfig::default().model.clusters)]
    pub clusters: usize,
    /// Where it trains: cpu (burn's flex backend), or wgpu in a build with
    /// `--features wgpu`.
    #[arg(long, default_value_t = TrainConfig::default().device)]
    pub device: String,
    #[arg(long)]
    pub json: bool,
}

fn parse_pair(s: &str) -> std::result::Result<(usize, usize), String> {
    let (a, b) = s
        .split_once(':')
        .ok_or_else(|| format!("{s:?} is not SOURCE:TARGET"))?;
    Ok((
        a.parse().map_err(|_| format!("bad frame {a:?}"))?,
        b.parse().map_err(|_| format!("bad frame {b:?}"))?,
    ))
}

#[derive(Debug, clap::Args)]
pub struct PlaceRecognitionArgs {
    /// A sequence folder (as `simulate` writes), or a KITTI root with --seq.
    #[arg(long)]
    pub dataset: PathBuf,
    #[arg(long)]
    pub seq: Option<String>,
    /// The handcrafted global descriptor: ring (RING: yaw- and
    /// translation-invariant) or scan-context.
    #[arg(long, value_enum, default_value = "scan-context")]
    pub descriptor: DescriptorKind,
    /// How Scan Context treats the ground: keep, drop (P_G > 0.5), weight (× (1 − P_G)).
    #[arg(long, value_enum, default_value = "keep")]
    pub ground: GroundMode,
    /// Key-space candidates re-ranked per query (Scan Context 10, RING 500
    /// unless given: what the server uses).
    #[arg(long)]
    pub candidates: Option<usize>,
    /// Protocol 1 against every database frame, not the index's candidates.
    #[arg(long)]
    pub brute_force: bool,
    /// Re-rank each query's best N by the verified distance (RING: with
    /// its coarse translation), as the server does: RING 5 unless given;
    /// 0 for the descriptor's distance alone. Protocol 2 then verifies
    /// each query's best N pairs and ranks them before its other pairs.
    #[arg(long)]
    pub verify: Option<usize>,
    /// Search all 60 column shifts, not ±3 around the sector-key alignment.
    #[arg(long)]
    pub full_search: bool,
    /// Skip Protocol 2 (all pairs).
    #[arg(long)]
    pub skip_protocol2: bool,
    /// A trained model (`placemap train`'s OUT, or `default`): its NetVLAD
    /// descriptor in place of Scan Context.
    #[arg(long)]
    pub model: Option<String>,
    /// A TOML file of ground parameters.
    #[arg(long)]
    pub ground_config: Option<PathBuf>,
    /// A TOML file of RING parameters (`RingConfig`; defaults for the rest).
    #[arg(long)]
    pub ring_config: Option<PathBuf>,
    /// Plot both PR curves to this PNG.
    #[arg(long)]
    pub plot: Option<PathBuf>,
    #[arg(long)]
    pub json: bool,
}

#[derive(Debug, Subcommand)]
pub enum BenchCommand {
    /// The server end to end over loopback: a simulated map streamed in
    /// (keyframes/s), Query p50/p99, and Relocalize under concurrent
    /// clients (p50/p99, req/s, batch sizes, success against the truth).
    Serve {
        #[arg(long, default_value = "../shared/data/kitti/poses/00.txt")]
        trajectory: PathBuf,
        #[arg(long, default_value = "../shared/data/kitti/poses/Tr_00-02.txt")]
        calib: PathBuf,
        /// Every K-th frame is a keyframe (KITTI 00 at 3: about 1500).
        #[arg(long, default_value_t = 3)]
        stride: usize,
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
        #[arg(long, default_value = "../shared/data/kitti/poses/00.txt")]
        trajectory: PathBuf,
        #[arg(long, default_value = "../shared/data/kitti/poses/Tr_00-02.txt")]
        calib: PathBuf,
        #[arg(long, default_value_t = 3)]
        stride: usize,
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

fn parse_range(s: &str) -> std::result::Result<(usize, Option<usize>), String> {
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

/// Entry point: logs to stderr through `tracing`, errors exit non-zero.
pub fn main() -> ExitCode {
    let cli = Cli::parse();
    // a server reports what it does; a one-shot command only its troubles
    let level = if matches!(cli.command, Command::Serve(_)) {
        "info"
    } else {
        "warn"
    };
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new(level));
    tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .init();
    match run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::FAILURE
        }
    }
}

/// `bench rebuild`: a store of `n` keyframes cloned from a real KITTI scan
/// (full size: features, P_G and the ICP cloud), each with its own
/// descriptor, then `MapService::open` timed three times.
fn bench_rebuild(n: usize, store: &Path, json_out: bool) -> Result<()> {
    use crate::store::Store;
    use crate::store::records::KeyframeMeta;
    let marker = store.join("placemap-bench-complete");
    if !marker.is_file() {
        let _ = std::fs::remove_dir_all(store);
        let cloud = read_cloud(Path::new("../shared/data/kitti/00/velodyne/000000.bin"))?;
        let reloc = Relocalizer::new(RelocalizerConfig::default());
        let mut g = GroundProbability::new(reloc.config.ground.clone())?;
        let pg = g.estimate(&cloud);
        let prepared = reloc.prepare(&cloud, &mut g)?;
        let sc = ScanContext::new(ScanContextConfig {
            ground: GroundMode::Weight,
            ..Default::default()
        });
        let base = sc.describe(&cloud, Some(&pg));
        let s = Store::open(store)?;
        let map = s.create_map("bench", "hdl64", "")?;
        let session = s.create_session(map.id, "bench rebuild")?;
        let t = std::time::Instant::now();
        let bar = crate::progress::progress_bar(n as u64, true);
        let mut rng = crate::rng::Rng::new(3);
        for i in 0..n {
            let mut d = base.clone();
            // each keyframe its own place: the rings shuffled a little
            d.ring_key
                .iter_mut()
                .for_each(|v| *v *= rng.range(0.8, 1.2));
            let meta = KeyframeMeta {
                id: s.next_id()?,
                map: map.id,
                session: session.id,
                pose: crate::pose::Pose::identity(),
                time: i as f64 * 0.1,
            };
            s.add_keyframe(&prepared.to_keyframe(meta, (d, None), Vec::new()))?;
            bar.inc(1);
        }
        bar.finish_and_clear();
        s.complete_session(map.id, session.id)?;
        eprintln!("wrote {n} keyframes in {:.0} s", t.elapsed().as_secs_f64());
        drop(s);
        std::fs::write(&marker, b"").map_err(|e| Error::io(&marker, e))?;
    }
    let bytes: u64 = walk_size(store);
    let mut times = Vec::new();
    let mut count = 0;
    for _ in 0..3 {
        let svc = crate::service::MapService::open(store)?;
        times.push(svc.opened.0);
        count = svc.opened.1;
    }
    times.sort_by(f64::total_cmp);
    if json_out {
        println!(
            "{}",
            json!({"keyframes": count, "store_bytes": bytes, "rebuild_ms": times})
        );
    } else {
        println!(
            "index rebuild over {count} keyframes ({:.1} GB store): {:.0} ms (best of 3; all {:?})",
            bytes as f64 / 1e9,
            times[0],
            times.iter().map(|t| t.round()).collect::<Vec<_>>()
        );
    }
    Ok(())
}

fn walk_size(p: &Path) -> u64 {
    match std::fs::metadata(p) {
        Ok(m) if m.is_dir() => std::fs::read_dir(p)
            .map(|d| d.flatten().map(|e| walk_size(&e.path())).sum())
            .unwrap_or(0),
        Ok(m) => m.len(),
        Err(_) => 0,
    }
}

/// The crash harness's scans: the first four of a folder, every 4th point
/// (light enough that a debug build ingests several a second).
pub fn crashtest_scans(dir: &Path) -> Result<Vec<Vec<u8>>> {
    let mut files: Vec<PathBuf> = std::fs::read_dir(dir)
        .map_err(|e| Error::io(dir, e))?
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.extension().is_some_and(|x| x == "bin"))
        .collect();
    files.sort();
    files
        .iter()
        .take(4)
        .map(|f| {
            let c = read_cloud(f)?;
            Ok(crate::io::kitti_bin_bytes(&c.select(|i| i % 4 == 0)))
        })
        .collect()
}

/// `placemap serve`: file, then environment, then flags.
fn serve(a: ServeArgs) -> Result<()> {
    let mut config =
        crate::server::ServerConfig::load(a.config.as_deref(), |k| std::env::var(k).ok())?;
    if let Some(d) = a.data {
        config.data = d;
    }
    if let Some(g) = a.grpc_addr {
        config.grpc_addr = g;
    }
    if let Some(r) = a.rest_addr {
        config.rest_addr = r;
    }
    config.insecure |= a.insecure;
    if let Some(m) = a.model {
        config.service.model = Some(m);
    }
    if a.print_config {
        let text = toml::to_string_pretty(&config)
            .map_err(|e| Error::InvalidArgument(format!("printing the config: {e}")))?;
        print!("{text}");
        return Ok(());
    }
    crate::server::serve(config, a.demo)
}

/// Runs one parsed command.
pub fn run(cli: Cli) -> Result<()> {
    let tty = std::io::IsTerminal::is_terminal(&std::io::stderr());
    match cli.command {
        Command::Simulate(a) => {
            let mut trajectories = a.trajectory.into_iter();
            let job = SimulateJob {
                trajectory: trajectories.next().ok_or_else(|| {
                    Error::InvalidArgument("simulate needs a --trajectory".into())
                })?,
                sessions: trajectories.collect(),
                calib: a.calib,
                out: a.out.clone(),
                sensor: LidarModel::preset(a.sensor),
                seed: a.seed,
                stride: a.stride,
                frames: a.frames.unwrap_or((0, None)),
                moving_cars: !a.no_moving_cars,
                overview: a.overview.clone(),
            };
            let r = simulate_dataset(&job, tty)?;
            if a.json {
                print_json(&json!(r));
            } else {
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
        Command::Info { path, json } => info(&path, json),
        Command::Convert {
            input,
            output,
            pcd_data,
            ply_encoding,
        } => {
            let cloud = read_cloud(&input)?;
            write_cloud(
                &output,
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
        Command::CompareScans {
            a,
            b,
            bev,
            sensor_height,
            json,
        } => compare_scans(&a, &b, bev.as_deref(), sensor_height, json),
        Command::Ground {
            input,
            out,
            png,
            config,
            sensor,
            pcd_data,
            json,
        } => ground(
            &input,
            &out,
            png.as_deref(),
            config.as_deref(),
            sensor,
            pcd_data,
            json,
        ),
        Command::Register {
            source,
            target,
            weighting,
            sensor,
            keypoints,
            model,
            json,
        } => {
            let model = model
                .as_deref()
                .map(crate::learned::LearnedModel::load)
                .transpose()?;
            register(
                &source,
                &target,
                (weighting, sensor, keypoints, model),
                json,
            )
        }
        Command::Serve(a) => serve(a),
        Command::Healthcheck {
            rest_addr,
            tls_cert,
        } => {
            // a server bound to all interfaces answers on loopback
            let addr = if rest_addr.ip().is_unspecified() {
                std::net::SocketAddr::from(([127, 0, 0, 1], rest_addr.port()))
            } else {
                rest_addr
            };
            let tls = tls_cert.map(|_| crate::server::http1::TlsClient::unverified());
            let send = crate::server::http1::Send {
                tls: tls.as_ref(),
                ..Default::default()
            };
            let r = crate::server::http1::request(addr, "GET", "/healthz", send)?;
            if r.status == 200 {
                Ok(())
            } else {
                Err(Error::Unavailable(format!(
                    "{addr}/healthz answered {}",
                    r.status
                )))
            }
        }
        Command::Crashtest {
            kills,
            clients,
            seed,
            scans,
            from,
            data,
            json,
        } => {
            let exe = std::env::current_exe().map_err(|e| Error::io(Path::new("placemap"), e))?;
            let config = crate::server::crashtest::CrashConfig {
                exe,
                data,
                from,
                kills,
                clients,
                seed,
                scans: crashtest_scans(&scans)?,
            };
            let r = crate::server::crashtest::run(&config)?;
            if json {
                println!("{}", serde_json::to_string_pretty(&r).unwrap_or_default());
            } else {
                println!(
                    "{} kills ({} at start-up), {} checks: {} keyframes acknowledged, {} more durable unacknowledged, {} sessions ({} completed); longest restart {:.0} ms; {:.0} s",
                    r.kills,
                    r.kills_at_startup,
                    r.checks,
                    r.acknowledged_keyframes,
                    r.durable_unacknowledged,
                    r.sessions,
                    r.sessions_completed,
                    r.restart_ms_max,
                    r.seconds
                );
                for v in &r.violations {
                    println!("VIOLATION: {v}");
                }
            }
            if r.violations.is_empty() {
                Ok(())
            } else {
                Err(Error::Store(format!(
                    "{} invariant violations",
                    r.violations.len()
                )))
            }
        }
        Command::Ingest {
            dataset,
            map,
            seq,
            stride,
            sensor,
            descriptor,
            server,
            json,
        } => crate::client::ingest(crate::client::IngestArgs {
            dataset: &dataset,
            map: &map,
            seq: seq.as_deref(),
            stride,
            sensor: &sensor,
            descriptor,
            remote: &server.remote(),
            progress: tty && !json,
            json,
        }),
        Command::Query {
            scan,
            map,
            k,
            server,
            json,
        } => crate::client::query(&scan, &map, k, &server.remote(), json),
        Command::Relocalize {
            scan,
            map,
            k,
            prior,
            radius,
            server,
            json,
        } => {
            let prior = match prior {
                None => None,
                Some(p) => {
                    let m = p
                        .split(',')
                        .map(|v| v.trim().parse::<f64>())
                        .collect::<std::result::Result<Vec<f64>, _>>()
                        .ok()
                        .filter(|m| m.len() == 12)
                        .ok_or_else(|| {
                            Error::InvalidArgument(format!(
                                "--prior {p:?}: 12 comma-separated numbers"
                            ))
                        })?;
                    Some((crate::server::grpc::pb::Pose { m }, radius))
                }
            };
            crate::client::relocalize(&scan, &map, k, prior, &server.remote(), json)
        }
        Command::Train(a) => train(a, tty),
        Command::Eval { which } => match which {
            EvalCommand::PlaceRecognition(a) => eval_place_recognition(a, tty),
            EvalCommand::Registration(a) => eval_registration(a, tty),
            EvalCommand::CrossSession(a) => eval_cross_session(a, tty),
        },
        Command::Bench { which } => match which {
            BenchCommand::Serve {
                trajectory,
                calib,
                stride,
                queries,
                clients,
                requests,
                k,
                max_batch,
                work,
                json,
            } => {
                let config = crate::server::loadtest::LoadConfig {
                    trajectory,
                    calib: Some(calib),
                    stride,
                    queries,
                    clients,
                    requests,
                    k,
                    server_env: max_batch
                        .map(|b| vec![("PLACEMAP_BATCH_MAX".to_string(), b.to_string())])
                        .unwrap_or_default(),
                    work,
                };
                let r = crate::server::loadtest::run(&config)?;
                if json {
                    println!("{}", serde_json::to_string_pretty(&r).unwrap_or_default());
                } else {
                    crate::server::loadtest::print(&r);
                }
                Ok(())
            }
            BenchCommand::Rebuild {
                keyframes,
                store,
                json,
            } => bench_rebuild(keyframes, &store, json),
            BenchCommand::Load {
                clients,
                seconds,
                trajectory,
                calib,
                stride,
                work,
                json,
            } => {
                let config = crate::server::loadtest::LoadConfig {
                    trajectory,
                    calib: Some(calib),
                    stride,
                    queries: 40,
                    clients: vec![clients],
                    requests: 0,
                    k: 5,
                    server_env: Vec::new(),
                    work,
                };
                let r = crate::server::loadtest::run_mixed(&config, clients, seconds)?;
                if json {
                    println!("{}", serde_json::to_string_pretty(&r).unwrap_or_default());
                } else {
                    crate::server::loadtest::print_mixed(&r);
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
            } => bench_uot(&batch, &size, iterations, repeat, max_gib, &engine, json),
            BenchCommand::Relocalize {
                scans,
                query,
                candidates,
                keypoints,
                repeat,
                engine,
                json,
            } => bench_relocalize(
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
            } => bench_scan_context(&scans, &sizes, queries, json),
            BenchCommand::Ring {
                scans,
                sizes,
                queries,
                json,
            } => bench_ring(&scans, &sizes, queries, json),
            BenchCommand::Ground {
                scans,
                repeat,
                json,
            } => bench_ground(&scans, repeat, json),
            BenchCommand::Simulate {
                trajectory,
                calib,
                sensor,
                scans,
                json,
            } => bench_simulate(&trajectory, calib.as_deref(), sensor, scans, json),
        },
    }
}

fn print_json(v: &serde_json::Value) {
    println!("{}", serde_json::to_string_pretty(v).unwrap_or_default());
}

fn info(path: &Path, as_json: bool) -> Result<()> {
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

/// Scan files behind a path: the file itself, a folder of .bin, or a
/// dataset's `velodyne/`.
fn scan_files(path: &Path) -> Result<Vec<PathBuf>> {
    if path.is_file() {
        return Ok(vec![path.to_path_buf()]);
    }
    let dir = if path.join("velodyne").is_dir() {
        path.join("velodyne")
    } else {
        path.to_path_buf()
    };
    let mut files: Vec<PathBuf> = std::fs::read_dir(&dir)
        .map_err(|e| Error::io(&dir, e))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| crate::io::Format::from_path(p).is_ok())
        .collect();
    files.sort();
    if files.is_empty() {
        return Err(Error::InvalidArgument(format!(
            "{}: no scans",
            path.display()
        )));
    }
    Ok(files)
}

fn mean_stats(files: &[PathBuf], h: f32) -> Result<(ScanStats, PointCloud)> {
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

fn compare_scans(a: &Path, b: &Path, bev: Option<&Path>, h: f32, as_json: bool) -> Result<()> {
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

fn bench_simulate(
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

fn ground_config(config: Option<&Path>, sensor: SensorPreset) -> Result<GroundConfig> {
    match config {
        Some(p) => GroundConfig::from_toml(p),
        None => Ok(GroundConfig::preset(sensor)),
    }
}

fn ground(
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

fn bench_ground(scans: &Path, repeat: usize, as_json: bool) -> Result<()> {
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

fn eval_cross_session(a: CrossSessionArgs, progress: bool) -> Result<()> {
    use crate::eval::cross_session::{CrossSessionConfig, Outcome, evaluate};
    let map = Dataset::open(&a.map, None)?;
    let queries = Dataset::open(&a.queries, None)?;
    let cfg = CrossSessionConfig {
        descriptor: a.descriptor,
        k: a.k,
        reverse_only: a.reverse_only,
        model: a.model.clone(),
        ..Default::default()
    };
    let mut r = evaluate(&map, &queries, &cfg, progress && !a.json)?;
    if let Some(png) = &a.plot {
        let pts: Vec<(f64, f64, usize)> = r
            .results
            .iter()
            .map(|q| {
                let class = match q.outcome {
                    Outcome::Accurate => 0,
                    Outcome::Success => 1,
                    Outcome::Failed => 2,
                };
                (q.x, q.y, class)
            })
            .collect();
        let title = format!(
            "{} map, {} queries: {:.1} % relocalized",
            r.descriptor,
            r.queries,
            100.0 * r.success_rate
        );
        crate::render::render_track_outcomes(
            png,
            &title,
            &r.track,
            &pts,
            ["accurate (1°, 0.3 m)", "success (5°, 2 m)", "failed"],
        )?;
    }
    if !a.details {
        r.results.clear();
    }
    if a.json {
        print_json(&json!(r));
        return Ok(());
    }
    println!(
        "| map | queries | descriptor | map keyframes | queries | R@1 | R@5 | success (5°, 2 m) | accurate (1°, 0.3 m) | ms a query |"
    );
    println!("|---|---|---|---|---|---|---|---|---|---|");
    println!(
        "| {} | {} | {} | {} | {} | {:.3} | {:.3} | {:.1} % | {:.1} % | {:.0} |",
        r.map,
        r.queries_dir,
        r.descriptor,
        r.map_keyframes,
        r.queries,
        r.recall_at_1,
        r.recall_at_5,
        100.0 * r.success_rate,
        100.0 * r.accurate_rate,
        r.ms_per_query
    );
    Ok(())
}

fn eval_place_recognition(a: PlaceRecognitionArgs, progress: bool) -> Result<()> {
    let ds = Dataset::open(&a.dataset, a.seq.as_deref())?;
    let cfg = PlaceRecognitionConfig {
        descriptor: a.descriptor,
        scan_context: ScanContextConfig {
            ground: a.ground,
            full_search: a.full_search,
            ..Default::default()
        },
        ground: ground_config(a.ground_config.as_deref(), SensorPreset::Hdl64)?,
        ring: match &a.ring_config {
            None => Default::default(),
            Some(p) => {
                let text = std::fs::read_to_string(p).map_err(|e| Error::io(p, e))?;
                toml::from_str(&text)
                    .map_err(|e| Error::InvalidArgument(format!("{}: {e}", p.display())))?
            }
        },
        candidates: a.candidates.unwrap_or(match a.descriptor {
            DescriptorKind::ScanContext => 10,
            DescriptorKind::Ring => crate::descriptor::ring::KEY_CANDIDATES,
        }),
        brute_force: a.brute_force,
        verify: a.verify.unwrap_or(match a.descriptor {
            DescriptorKind::ScanContext => 0,
            DescriptorKind::Ring => crate::descriptor::ring::VERIFIED,
        }),
        skip_protocol2: a.skip_protocol2,
        ..Default::default()
    };
    let r = match &a.model {
        Some(m) => {
            let model = crate::learned::LearnedModel::load(m)?;
            crate::eval::place_recognition::evaluate_learned(&ds, &cfg, model, progress)?
        }
        None => evaluate(&ds, &cfg, progress)?,
    };
    if let Some(png) = &a.plot {
        let c1: Vec<(f64, f64)> = r
            .protocol1_curve
            .iter()
            .map(|p| (p.recall, p.precision))
            .collect();
        let c2: Vec<(f64, f64)> = r
            .protocol2_curve
            .iter()
            .map(|p| (p.recall, p.precision))
            .collect();
        let title = match (&a.model, a.descriptor) {
            (Some(_), _) | (None, DescriptorKind::Ring) => {
                format!("{} on {}", r.descriptor, ds.dir.display())
            }
            (None, DescriptorKind::ScanContext) => format!(
                "Scan Context ({:?} ground) on {}",
                r.ground,
                ds.dir.display()
            ),
        };
        render_pr_curves(png, &title, &[("protocol 1", &c1), ("protocol 2", &c2)])?;
    }
    if a.json {
        print_json(&json!(r));
        return Ok(());
    }
    let p2 = r
        .protocol2_ap
        .map_or("skipped".to_string(), |v| format!("{v:.3}"));
    println!(
        "| dataset | ground | frames | queries (with loop) | AP protocol 1 | AP protocol 2 | max F1 | R@1 | R@5 | query p50 / p99 ms |"
    );
    println!("|---|---|---|---|---|---|---|---|---|---|");
    println!(
        "| {} | {:?} | {} | {} ({}) | {:.3} | {} | {:.3} | {:.3} | {:.3} | {:.2} / {:.2} |",
        ds.dir.display(),
        r.ground,
        r.frames,
        r.queries,
        r.queries_with_loop,
        r.protocol1_ap,
        p2,
        r.max_f1,
        r.recall_at_1,
        r.recall_at_5,
        r.query_ms_p50,
        r.query_ms_p99
    );
    Ok(())
}

fn bench_scan_context(scans: &Path, sizes: &[usize], queries: usize, as_json: bool) -> Result<()> {
    use crate::rng::Rng;
    let sc = ScanContext::new(ScanContextConfig::for_maps());
    // synthetic keyframes: real descriptors, rolled to a random heading,
    // with bins perturbed, so that keys spread like a large map's
    let synth = |sc: &ScanContext, seeds: &[ScanContextDescriptor], rng: &mut Rng| {
        let base = &seeds[(rng.next_u64() % seeds.len() as u64) as usize];
        let shift = (rng.next_u64() % 60) as usize;
        let mut pts = Vec::new();
        for s in 0..60 {
            for r in 0..20 {
                let v = base.desc[((s + shift) % 60) * 20 + r];
                if v > 0.0 {
                    let h = (v * rng.range(0.7, 1.3)).max(0.01);
                    let range = (r as f32 + 0.5) * 4.0;
                    let a = (s as f32 + 0.5) * std::f32::consts::TAU / 60.0;
                    pts.push([range * a.cos(), range * a.sin(), h - 1.73]);
                }
            }
        }
        sc.describe(&PointCloud::from_points(pts), None)
    };
    let opts = QueryOptions {
        k: 5,
        candidates: 10,
        exclude: None,
    };
    bench_index::<_, { crate::descriptor::SC_KEY }>(
        "Scan Context",
        sc,
        (scans, sizes, queries),
        synth,
        (opts, 5),
        as_json,
    )
}

fn bench_ring(scans: &Path, sizes: &[usize], queries: usize, as_json: bool) -> Result<()> {
    use crate::descriptor::{Ring, RingDescriptor, ring};
    use crate::rng::Rng;
    let r = Ring::default();
    let angles = r.config.angles;
    // synthetic keyframes: real spectra rolled to a random heading, each
    // value perturbed, so that keys spread like a large map's; the image
    // (what a verification costs) is the real one's
    let synth = |r: &Ring, seeds: &[RingDescriptor], rng: &mut Rng| {
        let base = &seeds[(rng.next_u64() % seeds.len() as u64) as usize];
        let base_spectrum = r.spectrum_of(base);
        let shift = (rng.next_u64() % angles as u64) as usize;
        let spectrum = (0..base_spectrum.len())
            .map(|k| {
                let (f, a) = (k / angles, k % angles);
                base_spectrum[f * angles + (a + shift) % angles] * rng.range(0.7, 1.3)
                    + rng.range(-0.005, 0.005)
            })
            .collect();
        r.from_parts(spectrum, base.bev.clone())
    };
    let opts = QueryOptions {
        k: 5,
        candidates: ring::KEY_CANDIDATES,
        exclude: None,
    };
    bench_index::<_, { crate::descriptor::RING_KEY }>(
        "RING",
        r,
        (scans, sizes, queries),
        synth,
        (opts, ring::VERIFIED),
        as_json,
    )
}

/// A global descriptor's time a real scan (P_G given, as the server has
/// it), then query time at each database size of synthetic keyframes,
/// as the server queries: key candidates, the exact re-rank, and the best
/// `verify` verified by their coarse pose.
fn bench_index<G: GlobalDescriptor + Clone, const K: usize>(
    name: &str,
    descriptor: G,
    (scans, sizes, queries): (&Path, &[usize], usize),
    synth: impl Fn(&G, &[G::Descriptor], &mut crate::rng::Rng) -> G::Descriptor,
    (opts, verify): (QueryOptions<'_>, usize),
    as_json: bool,
) -> Result<()> {
    let clouds: Vec<PointCloud> = scan_files(scans)?
        .iter()
        .map(|f| read_cloud(f))
        .collect::<Result<_>>()?;
    let ground = GroundProbability::new(GroundConfig::preset(SensorPreset::Hdl64))?;
    let pgs: Vec<Vec<f32>> = clouds.iter().map(|c| ground.estimate_frozen(c)).collect();
    let mut desc_ms = Vec::new();
    let mut seeds = Vec::new();
    for _ in 0..5 {
        for (c, pg) in clouds.iter().zip(&pgs) {
            let t = std::time::Instant::now();
            let d = descriptor.describe(c, Some(pg));
            desc_ms.push(t.elapsed().as_secs_f64() * 1e3);
            seeds.push(d);
        }
    }
    desc_ms.sort_by(f64::total_cmp);
    let mut rng = crate::rng::Rng::new(42);
    let mut rows = Vec::new();
    let mut index: PlaceIndex<G, K> = PlaceIndex::new(descriptor.clone());
    for &size in sizes {
        while index.len() < size {
            let d = synth(&descriptor, &seeds, &mut rng);
            index.insert(index.len() as u64, d)?;
        }
        let t = std::time::Instant::now();
        index.rebuild();
        let rebuild_ms = t.elapsed().as_secs_f64() * 1e3;
        let mut ms = Vec::new();
        for _ in 0..queries {
            let q = synth(&descriptor, &seeds, &mut rng);
            let t = std::time::Instant::now();
            std::hint::black_box(index.query_verified(&q, opts, false, verify));
            ms.push(t.elapsed().as_secs_f64() * 1e3);
        }
        ms.sort_by(f64::total_cmp);
        let pick = |q: f64| percentile(&ms, q);
        rows.push(json!({"keyframes": size, "query_ms_p50": pick(0.5), "query_ms_p99": pick(0.99), "rebuild_ms": rebuild_ms}));
    }
    let pick = |q: f64| percentile(&desc_ms, q);
    let v = json!({"descriptor": name, "descriptor_ms_p50": pick(0.5), "descriptor_ms_p99": pick(0.99), "scans": clouds.len(), "key_candidates": opts.candidates, "verified": verify, "queries": rows});
    if as_json {
        print_json(&v);
        return Ok(());
    }
    println!(
        "{name} descriptor on {} real scans (P_G given): p50 {:.2} ms, p99 {:.2} ms",
        clouds.len(),
        pick(0.5),
        pick(0.99)
    );
    println!(
        "queries: {} key candidates re-ranked, the best {verify} verified",
        opts.candidates
    );
    println!("| keyframes | query p50 ms | query p99 ms | tree rebuild ms |");
    println!("|---|---|---|---|");
    for r in &rows {
        println!(
            "| {} | {:.3} | {:.3} | {:.1} |",
            r["keyframes"],
            r["query_ms_p50"].as_f64().unwrap_or(0.0),
            r["query_ms_p99"].as_f64().unwrap_or(0.0),
            r["rebuild_ms"].as_f64().unwrap_or(0.0)
        );
    }
    Ok(())
}

/// How `register` matches: weighting, sensor, keypoints and an optional model.
type RegisterSetup = (
    Weighting,
    SensorPreset,
    usize,
    Option<std::sync::Arc<crate::learned::LearnedModel>>,
);

fn register(
    source: &Path,
    target: &Path,
    (weighting, sensor, keypoints, model): RegisterSetup,
    as_json: bool,
) -> Result<()> {
    let mut cfg = RelocalizerConfig {
        weighting,
        keypoints,
        ground: GroundConfig::preset(sensor),
        ..Default::default()
    };
    if let Some(m) = model {
        cfg = cfg.with_model(m);
    }
    let reloc = Relocalizer::new(cfg.clone());
    let t = std::time::Instant::now();
    let (a, b) = (read_cloud(source)?, read_cloud(target)?);
    let mut g = GroundProbability::new(cfg.ground.clone())?;
    let tb = reloc.prepare(&b, &mut g)?;
    let prep_target_ms = t.elapsed().as_secs_f64() * 1e3;
    let t = std::time::Instant::now();
    let qa = reloc.prepare(&a, &mut g)?;
    let prep_ms = t.elapsed().as_secs_f64() * 1e3;
    let (answers, mut timings) = reloc.relocalize(&qa, &[&tb])?;
    timings.prepare_ms = prep_ms;
    let best = answers
        .first()
        .ok_or_else(|| Error::InvalidArgument("no answer".into()))?;
    let m = best.pose.to_kitti();
    if as_json {
        print_json(&json!({
            "transform": m,
            "confidence": best.confidence,
            "fitness": best.fitness,
            "rmse": best.rmse,
            "correspondences": best.correspondences,
            "uot_transform": best.uot_pose.to_kitti(),
            "timings_ms": timings,
            "target_prepare_ms": prep_target_ms,
        }));
    } else {
        let s: Vec<String> = m.iter().map(|v| format!("{v:.6}")).collect();
        println!("{}", s.join(" "));
        println!(
            "confidence {:.3} (fitness {:.3}, rmse {:.3} m); yaw {:.2}°, |t| {:.2} m; {:.0} ms (prepare {:.0}, UOT {:.0}, pose {:.0}, ICP {:.0})",
            best.confidence,
            best.fitness,
            best.rmse,
            best.pose.yaw().to_degrees(),
            best.pose.translation().norm(),
            timings.prepare_ms + timings.uot_ms + timings.pose_ms + timings.icp_ms,
            timings.prepare_ms,
            timings.uot_ms,
            timings.pose_ms,
            timings.icp_ms
        );
    }
    Ok(())
}

fn train(a: TrainArgs, progress: bool) -> Result<()> {
    use crate::learned::train::train;
    let d = TrainConfig::default();
    let cfg = TrainConfig {
        datasets: a.dataset,
        weighting: a.weighting,
        seed: a.seed,
        steps: a.steps,
        batch: a.batch,
        keypoints: a.keypoints,
        stride: a.stride,
        lr: a.lr,
        lr_final: a.lr_final,
        checkpoint_every: a.checkpoint_every,
        device: a.device,
        minutes: a.minutes,
        stop_at: a.stop_at,
        model: crate::learned::ModelConfig {
            k: a.k,
            local_dim: a.local_dim,
            clusters: a.clusters,
            ..d.model.clone()
        },
        ..d
    };
    let r = train(&cfg, &a.out, a.resume, progress)?;
    if a.json {
        print_json(&json!(r));
    } else {
        println!(
            "{} steps on {} scans in {:.1} min ({:.2} steps/s; preparing {:.1} min){}",
            r.steps,
            r.scans,
            r.train_s / 60.0,
            r.steps_per_s,
            r.prepare_s / 60.0,
            if r.stopped_early {
                ", stopped early (--minutes, --stop-at)"
            } else {
                ""
            }
        );
        println!(
            "last losses: pose {:.3}, aux {:.3}, triplet {:.3}, total {:.3}",
            r.last.pose, r.last.aux, r.last.triplet, r.last.total
        );
        let (w, m) = crate::learned::model_files(&r.out);
        println!("wrote {} and {}", w.display(), m.display());
    }
    Ok(())
}

fn eval_registration(a: RegistrationArgs, progress: bool) -> Result<()> {
    use crate::eval::registration::{RegistrationConfig, evaluate};
    let ds = Dataset::open(&a.dataset, a.seq.as_deref())?;
    let mut reports = Vec::new();
    // seeds only mean something to NFC: the other weightings run once
    let runs: Vec<(Weighting, usize)> = a
        .weighting
        .iter()
        .flat_map(|&w| {
            let seeds = if w == Weighting::Nfc {
                a.seeds.clone()
            } else {
                vec![0]
            };
            seeds.into_iter().map(move |s| (w, s))
        })
        .collect();
    let model = a
        .model
        .as_deref()
        .map(crate::learned::LearnedModel::load)
        .transpose()?;
    for (w, seeds) in runs {
        let mut relocalizer = RelocalizerConfig {
            weighting: w,
            keypoints: a.keypoints,
            seeds,
            upright_context: !a.no_context,
            ground: GroundConfig::preset(a.sensor),
            ..Default::default()
        };
        if let Some(m) = &model {
            relocalizer = relocalizer.with_model(m.clone());
        }
        let cfg = RegistrationConfig {
            relocalizer,
            pairs: a.pairs.clone(),
            max_pairs: a.max_pairs,
            perturb: a.perturb,
            yaw_hint: a.yaw_hint,
            ..Default::default()
        };
        let mut r = evaluate(&ds, &cfg, progress)?;
        if !a.details {
            r.results.clear();
        }
        reports.push(r);
    }
    if let Some(path) = &a.plot {
        let names: Vec<String> = reports
            .iter()
            .map(|r| match (r.weighting, r.seeds) {
                (Weighting::Nfc, 0) => "nfc, Kabsch start only".to_string(),
                (w, _) => format!("{w:?}").to_lowercase(),
            })
            .collect();
        let variants: Vec<(&str, &[(usize, usize)])> = names
            .iter()
            .zip(&reports)
            .map(|(n, r)| (n.as_str(), r.reliability.as_slice()))
            .collect();
        let title = format!("Reliability, {}", ds.dir.display());
        crate::render::render_reliability(path, &title, &variants)?;
    }
    if a.json {
        if reports.len() == 1 {
            print_json(&json!(reports[0]));
        } else {
            print_json(&json!(reports));
        }
        return Ok(());
    }
    println!(
        "| dataset | weighting | seeds | features | pairs | success | RME ° (geodesic / yaw) | TME m | RME ° all | TME m all | ms a pair |"
    );
    println!("|---|---|---|---|---|---|---|---|---|---|---|");
    for r in &reports {
        println!(
            "| {} | {:?} | {} | {} | {} | {:.1} % | {:.2} / {:.2} | {:.3} | {:.2} | {:.3} | {:.0} |",
            ds.dir.display(),
            r.weighting,
            r.seeds,
            if r.upright_context {
                "FPFH + context"
            } else {
                "FPFH"
            },
            r.pairs,
            100.0 * r.success_rate,
            r.rme_deg,
            r.rme_yaw_deg,
            r.tme_m,
            r.rme_all_deg,
            r.tme_all_m,
            r.ms_per_pair
        );
    }
    Ok(())
}

/// Memory read bandwidth (GB/s), best of three streams over 256 MiB on
/// every thread, summed in lanes so the adds are not the limit: the floor
/// the UOT table compares against.
fn read_bandwidth_gbps() -> f64 {
    use rayon::prelude::*;
    let buf = vec![1.0f32; 64 << 20];
    let mut best = 0.0f64;
    for _ in 0..3 {
        let t = std::time::Instant::now();
        let s: f32 = buf
            .par_chunks(1 << 16)
            .map(|c| {
                let mut l = [0.0f32; 8];
                for x in c.chunks_exact(8) {
                    for k in 0..8 {
                        l[k] += x[k];
                    }
                }
                l.iter().sum::<f32>()
            })
            .sum();
        std::hint::black_box(s);
        best = best.max(buf.len() as f64 * 4.0 / t.elapsed().as_secs_f64() / 1e9);
    }
    best
}

fn bench_uot(
    batch: &[usize],
    size: &[usize],
    iterations: usize,
    repeat: usize,
    max_gib: f64,
    engines: &[String],
    as_json: bool,
) -> Result<()> {
    use crate::uot::{Engine, Iterations, UnbalancedSinkhorn};
    use burn::tensor::{Tensor, TensorData};
    let engines: Vec<(String, Engine)> = engines
        .iter()
        .map(|n| Engine::named(n).map(|e| (n.clone(), e)))
        .collect::<Result<_>>()?;
    let bw = read_bandwidth_gbps();
    let solver = UnbalancedSinkhorn {
        lambda: 0.05,
        rho: 1.0,
        iterations: Iterations::Fixed(iterations),
    };
    let mut rows = Vec::new();
    for &b in batch {
        for &n in size {
            let elems = (b * n * n) as f64;
            // burn: cost, its negation and about three temporaries live at
            // once; the fused kernel: the cost alone
            for (name, engine) in &engines {
                let copies = if matches!(engine, Engine::Cpu) {
                    2.0
                } else {
                    5.0
                };
                let gib = elems * 4.0 * copies / (1u64 << 30) as f64;
                if gib > max_gib {
                    rows.push(json!({"engine": name, "batch": b, "n": n, "skipped": format!("working set {gib:.1} GiB > {max_gib} GiB")}));
                    continue;
                }
                let mut rng = crate::rng::Rng::new(7);
                let cost: Vec<f32> = (0..b * n * n).map(|_| rng.range(0.0, 2.0)).collect();
                let la = vec![-(n as f32).ln(); b * n];
                let mut times = Vec::new();
                for _ in 0..repeat.max(1) {
                    let sec = match engine {
                        Engine::Cpu => {
                            let mut x = cost.clone();
                            let t = std::time::Instant::now();
                            solver.solve_cpu(&mut x, (b, n, n), &la, &la)?;
                            std::hint::black_box(x.iter().step_by(4096).sum::<f32>());
                            t.elapsed().as_secs_f64()
                        }
                        Engine::Tensor(dev, dtype) => {
                            let opts = (dev, *dtype);
                            let k = Tensor::<3>::from_data(
                                TensorData::new(cost.clone(), [b, n, n]),
                                opts,
                            );
                            let a = Tensor::<3>::from_data(
                                TensorData::new(la.clone(), [b, n, 1]),
                                opts,
                            );
                            let bb = Tensor::<3>::from_data(
                                TensorData::new(la.clone(), [b, 1, n]),
                                opts,
                            );
                            let t = std::time::Instant::now();
                            let (plan, _) = solver.solve_tensors(k, a, bb);
                            std::hint::black_box(
                                plan.sum().try_into_scalar::<f64>().unwrap_or(0.0),
                            );
                            t.elapsed().as_secs_f64()
                        }
                    };
                    times.push(sec);
                }
                times.sort_by(f64::total_cmp);
                let sec = times[times.len() / 2];
                // per element and iteration: two log-sum-exps of ~5 flops and an exp each
                let flops = elems * iterations as f64 * 12.0 + elems * 3.0;
                // the least traffic: K read twice an iteration, the plan written once
                let floor_bytes = elems * 4.0 * (2.0 * iterations as f64 + 1.0);
                rows.push(json!({
                    "engine": name, "batch": b, "n": n, "ms": sec * 1e3,
                    "gflops": flops / sec / 1e9,
                    "gbps_at_floor_traffic": floor_bytes / sec / 1e9,
                    "floor_ms": floor_bytes / (bw * 1e9) * 1e3,
                }));
            }
        }
    }
    if as_json {
        print_json(&json!({"iterations": iterations, "bandwidth_gbps": bw, "rows": rows}));
        return Ok(());
    }
    println!("UOT, {iterations} iterations, f32; streaming bandwidth {bw:.1} GB/s");
    println!("| engine | B | N = M | ms | GFLOP/s | GB/s (floor traffic) | floor ms | × floor |");
    println!("|---|---|---|---|---|---|---|---|");
    for r in &rows {
        let name = r["engine"].as_str().unwrap_or_default();
        if let Some(s) = r.get("skipped") {
            println!(
                "| {name} | {} | {} | skipped: {} | | | | |",
                r["batch"],
                r["n"],
                s.as_str().unwrap_or_default()
            );
            continue;
        }
        let (ms, floor) = (
            r["ms"].as_f64().unwrap_or(0.0),
            r["floor_ms"].as_f64().unwrap_or(1.0),
        );
        println!(
            "| {name} | {} | {} | {:.1} | {:.2} | {:.2} | {:.1} | {:.1} |",
            r["batch"],
            r["n"],
            ms,
            r["gflops"].as_f64().unwrap_or(0.0),
            r["gbps_at_floor_traffic"].as_f64().unwrap_or(0.0),
            floor,
            ms / floor
        );
    }
    Ok(())
}

fn bench_relocalize(
    scans: &Path,
    query: &str,
    candidates: &[String],
    keypoints: usize,
    repeat: usize,
    engine: &str,
    as_json: bool,
) -> Result<()> {
    let cfg = RelocalizerConfig {
        keypoints,
        ..Default::default()
    };
    let mut reloc = Relocalizer::new(cfg.clone());
    reloc.engine = crate::uot::Engine::named(engine)?;
    let read = |stem: &str| read_cloud(&scans.join(format!("{stem}.bin")));
    let mut g = GroundProbability::new(cfg.ground.clone())?;
    // the map's side, done once: what a keyframe stores
    let prepared: Vec<_> = candidates
        .iter()
        .map(|c| read(c).and_then(|cloud| reloc.prepare(&cloud, &mut g)))
        .collect::<Result<_>>()?;
    let refs: Vec<&_> = prepared.iter().collect();
    let q = read(query)?;
    let mut rows: Vec<[f64; 5]> = Vec::new();
    let mut best = None;
    for _ in 0..repeat.max(1) + 1 {
        let t = std::time::Instant::now();
        let prep = reloc.prepare(&q, &mut g)?;
        let prepare_ms = t.elapsed().as_secs_f64() * 1e3;
        let (answers, tm) = reloc.relocalize(&prep, &refs)?;
        let total = t.elapsed().as_secs_f64() * 1e3;
        rows.push([prepare_ms, tm.uot_ms, tm.pose_ms, tm.icp_ms, total]);
        best = answers.into_iter().next();
    }
    rows.remove(0); // the first warms caches and the thread pool
    let col = |k: usize| -> Vec<f64> {
        let mut v: Vec<f64> = rows.iter().map(|r| r[k]).collect();
        v.sort_by(f64::total_cmp);
        v
    };
    let names = [
        "prepare (query)",
        "UOT (all candidates)",
        "weights + EM + SVD",
        "ICP",
        "end to end",
    ];
    let stats: Vec<(&str, f64, f64, f64)> = names
        .iter()
        .enumerate()
        .map(|(k, n)| {
            let c = col(k);
            (*n, c[0], percentile(&c, 0.5), percentile(&c, 0.9))
        })
        .collect();
    let best = best.ok_or_else(|| Error::InvalidArgument("no answer".into()))?;
    let cand_name = &candidates[best.candidate];
    if as_json {
        print_json(&json!({
            "query": query, "candidates": candidates, "keypoints": keypoints, "engine": engine,
            "threads": rayon::current_num_threads(), "repeat": rows.len(),
            "stages": stats.iter().map(|(n, min, p50, p90)| json!({"stage": n, "min_ms": min, "p50_ms": p50, "p90_ms": p90})).collect::<Vec<_>>(),
            "best": {"candidate": cand_name, "confidence": best.confidence, "transform": best.pose.to_kitti()},
        }));
        return Ok(());
    }
    println!(
        "relocalize {query} against {} candidates, N = {keypoints}, engine {engine}, {} threads, {} runs",
        candidates.len(),
        rayon::current_num_threads(),
        rows.len()
    );
    // the minimum is what the code can do; p50 and p90 add the machine's noise
    println!("| stage | min ms | p50 ms | p90 ms |");
    println!("|---|---|---|---|");
    for (n, min, p50, p90) in &stats {
        println!("| {n} | {min:.1} | {p50:.1} | {p90:.1} |");
    }
    println!(
        "best: {cand_name}, confidence {:.3}, yaw {:.2}°, |t| {:.2} m",
        best.confidence,
        best.pose.yaw().to_degrees(),
        best.pose.translation().norm()
    );
    Ok(())
}
