//! The `placemap` command line: parse, dispatch, print. No logic of its own
//! beyond formatting; every subcommand calls the library. One file a
//! command group: [`data`] (scans and datasets), [`ingest`], [`serve`], [`eval`]
//! (training and the protocols); the benchmarks and the crash harness are
//! [`crate::bench`]'s, the gRPC client commands [`crate::client`]'s.

pub mod data;
pub mod demo;
pub mod eval;
pub mod ingest;
pub mod serve;

use std::path::PathBuf;
use std::process::ExitCode;

use clap::{Parser, Subcommand};

use crate::error::{Error, Result};
use crate::io::{PcdData, PlyEncoding};
use crate::relocalize::Weighting;
use crate::sim::SensorPreset;

use crate::bench::BenchCommand;
pub use data::SimulateArgs;
pub use eval::{CrossSessionArgs, EvalCommand, PlaceRecognitionArgs, RegistrationArgs, TrainArgs};
pub use serve::ServeArgs;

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

// parsed once per process: a variant's size costs nothing
#[allow(clippy::large_enum_variant)]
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
        /// Of the kills, how many land inside the compact re-encoding of
        /// an older `--from` store (a start killed 0–300 ms after the step
        /// begins, until one gets through it).
        #[arg(long, default_value_t = 0)]
        migration_kills: usize,
        /// The store the server uses (made afresh).
        #[arg(long, default_value = "placemap-crashtest")]
        data: PathBuf,
        /// A PostgreSQL URL: kill a replica over that database instead,
        /// with a second replica beside it whose index is checked too.
        #[arg(long)]
        store: Option<String>,
        #[arg(long)]
        json: bool,
    },
    /// Stream a dataset, a folder of PCD/PLY scans or a ROS 2 bag
    /// (MCAP) to a running server as one session (gRPC).
    Ingest(ingest::IngestArgs),
    /// The top-k places for a scan, from a running server.
    Query {
        scan: PathBuf,
        #[arg(long)]
        map: String,
        #[arg(long, default_value_t = 5)]
        k: u32,
        /// The LiDAR that saw the scan; the server infers it when absent.
        #[arg(long, value_enum)]
        sensor: Option<SensorPreset>,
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
        /// The LiDAR that saw the scan; the server infers it when absent.
        #[arg(long, value_enum)]
        sensor: Option<SensorPreset>,
        /// A prior LiDAR pose in the map frame: 12 numbers, comma- or
        /// space-separated.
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

/// Runs one parsed command.
pub fn run(cli: Cli) -> Result<()> {
    let tty = std::io::IsTerminal::is_terminal(&std::io::stderr());
    match cli.command {
        Command::Simulate(a) => data::simulate(a, tty),
        Command::Info { path, json } => data::info(&path, json),
        Command::Convert {
            input,
            output,
            pcd_data,
            ply_encoding,
        } => data::convert(&input, &output, pcd_data, ply_encoding),
        Command::CompareScans {
            a,
            b,
            bev,
            sensor_height,
            json,
        } => data::compare_scans(&a, &b, bev.as_deref(), sensor_height, json),
        Command::Ground {
            input,
            out,
            png,
            config,
            sensor,
            pcd_data,
            json,
        } => data::ground(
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
            eval::register(
                &source,
                &target,
                (weighting, sensor, keypoints, model),
                json,
            )
        }
        Command::Serve(a) => serve::serve(a),
        Command::Healthcheck {
            rest_addr,
            tls_cert,
        } => serve::healthcheck(rest_addr, tls_cert.is_some()),
        Command::Crashtest {
            kills,
            clients,
            seed,
            scans,
            from,
            migration_kills,
            data,
            store,
            json,
        } => crate::bench::crashtest::command(
            crate::bench::crashtest::CrashConfig {
                exe: std::env::current_exe()
                    .map_err(|e| Error::io(std::path::Path::new("placemap"), e))?,
                data,
                from,
                store,
                kills,
                migration_kills,
                clients,
                seed,
                scans: crate::bench::crashtest::crashtest_scans(&scans)?,
            },
            json,
        ),
        Command::Ingest(a) => ingest::ingest(a, tty),
        Command::Query {
            scan,
            map,
            k,
            sensor,
            server,
            json,
        } => crate::client::query(&scan, &map, (k, sensor), &server.remote(), json),
        Command::Relocalize {
            scan,
            map,
            k,
            sensor,
            prior,
            radius,
            server,
            json,
        } => {
            let prior = match prior.as_deref() {
                None => None,
                Some(p) => {
                    // checked here, sent as written
                    let m = crate::pose::numbers(p, "--prior")?;
                    crate::pose::Pose::from_numbers(&m, "--prior")?;
                    Some((crate::server::grpc::pb::Pose { m }, radius))
                }
            };
            crate::client::relocalize(&scan, &map, (k, sensor), prior, &server.remote(), json)
        }
        Command::Train(a) => eval::train(a, tty),
        Command::Eval { which } => eval::run(which, tty),
        Command::Bench { which } => crate::bench::run(which),
    }
}
