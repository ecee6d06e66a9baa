//! `placemap bench serve`: the server end to end over loopback. A map is
//! simulated along a real trajectory and streamed in with `ingest`'s own
//! upload; then `Query` is timed alone and `Relocalize` under 1, 8, 32 …
//! concurrent clients, each answer checked against the ground truth. The
//! server is this binary, started as `serve` on ephemeral ports with a
//! temp store, so the figures include both transports' real work.

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::Instant;

use serde::Serialize;

use crate::client::{Client, IngestArgs, Remote, connect, error_of, upload_dataset};
use crate::dataset::Dataset;
use crate::error::{Error, Result};
use crate::pose::Pose;
use crate::server::grpc::pb;
use crate::sim::{LidarModel, SensorPreset, SimulateJob, simulate_dataset};
use crate::stats::percentile;

/// What to load the server with.
pub struct LoadConfig {
    pub trajectory: PathBuf,
    pub calib: Option<PathBuf>,
    /// Every `stride`-th frame is a keyframe.
    pub stride: usize,
    /// Query scans: frames between keyframes, this many.
    pub queries: usize,
    pub clients: Vec<usize>,
    /// Relocalizations at each concurrency, shared by its clients.
    pub requests: usize,
    pub k: u32,
    /// Extra `PLACEMAP_*` settings for the server (e.g. batch size 1).
    pub server_env: Vec<(String, String)>,
    /// Where the simulated datasets go (kept, so reruns skip simulating).
    pub work: PathBuf,
    /// A PostgreSQL URL: the servers keep their maps there (its `bench`
    /// map is dropped first), not in sled.
    pub store: Option<String>,
    /// Servers over that one database, the clients spread over them in
    /// turn; the first ingests the map, the others start after it and
    /// load it (their catch-up).
    pub replicas: usize,
}

#[derive(Debug, Clone, Serialize)]
pub struct Latency {
    pub requests: usize,
    pub p50_ms: f64,
    pub p99_ms: f64,
    pub mean_ms: f64,
    pub per_second: f64,
}

pub(super) fn latency(ms: &mut [f64], wall_s: f64) -> Latency {
    let n = ms.len();
    ms.sort_by(f64::total_cmp);
    Latency {
        requests: n,
        p50_ms: percentile(ms, 0.5),
        p99_ms: percentile(ms, 0.99),
        mean_ms: ms.iter().sum::<f64>() / n.max(1) as f64,
        per_second: n as f64 / wall_s.max(1e-9),
    }
}

#[derive(Debug, Clone, Serialize)]
pub struct RelocalizeLoad {
    pub clients: usize,
    #[serde(flatten)]
    pub latency: Latency,
    /// Answers within 5° and 2 m of the truth.
    pub success_rate: f64,
    pub mean_batch: f64,
    pub max_batch: u32,
    /// The server's own time a request (queue included), p50.
    pub server_p50_ms: f64,
    /// `/healthz`, probed every 50 ms meanwhile: p50, worst, failures.
    pub health_p50_ms: f64,
    pub health_max_ms: f64,
    pub health_failed: usize,
}

#[derive(Debug, Clone, Serialize)]
pub struct LoadReport {
    pub keyframes: usize,
    pub ingest_keyframes_per_second: f64,
    pub ingest_seconds: f64,
    /// The index rebuild at the restart, as the server measured it.
    pub restart_rebuild_ms: Option<f64>,
    /// From the restart to listening.
    pub restart_s: f64,
    /// The restarted server's `/readyz`: its maps, workers and engine.
    pub ready: Option<String>,
    pub query: Latency,
    pub relocalize: Vec<RelocalizeLoad>,
}

/// The server binary, running on ephemeral loopback ports; killed on drop.
pub struct Spawned {
    pub child: Child,
    /// `HOST:PORT` of each transport.
    pub grpc: String,
    pub rest: String,
    /// From start to both transports listening (s).
    pub startup_s: f64,
}

impl Drop for Spawned {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// `exe serve` on `data`, both transports on ephemeral loopback ports.
pub fn serve_command(exe: &Path, data: &Path) -> Command {
    let mut cmd = Command::new(exe);
    cmd.args(["serve", "--rest-addr", "127.0.0.1:0"])
        .args(["--grpc-addr", "127.0.0.1:0", "--data"])
        .arg(data);
    cmd
}

/// Starts `exe serve` on `data` with extra `PLACEMAP_*` settings and
/// returns once both transports listen (it prints their addresses); its
/// stdout keeps being drained so that it never blocks on a full pipe.
pub fn spawn(exe: &Path, data: &Path, env: &[(String, String)]) -> Result<Spawned> {
    let mut cmd = serve_command(exe, data);
    cmd.env("RUST_LOG", "warn").stdout(Stdio::piped());
    for (k, v) in env {
        cmd.env(k, v);
    }
    let t = Instant::now();
    let mut child = cmd
        .spawn()
        .map_err(|e| Error::Unavailable(format!("starting the server: {e}")))?;
    let out = child
        .stdout
        .take()
        .ok_or_else(|| Error::Unavailable("no server stdout".into()))?;
    let mut lines = BufReader::new(out).lines();
    let (mut grpc, mut rest) = (None, None);
    while grpc.is_none() || rest.is_none() {
        let Some(Ok(line)) = lines.next() else {
            let _ = child.kill();
            return Err(Error::Unavailable(
                "the server exited before listening".into(),
            ));
        };
        if let Some(a) = line.strip_prefix("placemap gRPC on ") {
            grpc = Some(a.trim().to_string());
        }
        if let Some(a) = line
            .strip_prefix("placemap REST on http://")
            .or_else(|| line.strip_prefix("placemap REST on https://"))
        {
            rest = Some(a.trim().to_string());
        }
    }
    std::thread::spawn(move || for _ in lines {});
    Ok(Spawned {
        child,
        grpc: grpc.unwrap_or_default(),
        rest: rest.unwrap_or_default(),
        startup_s: t.elapsed().as_secs_f64(),
    })
}

/// Simulates frames `start..` every `stride` into `out`, unless done already.
fn simulated(c: &LoadConfig, out: &Path, start: usize, stride: usize) -> Result<Dataset> {
    if !out.join("poses.txt").is_file() {
        let job = SimulateJob {
            trajectory: c.trajectory.clone(),
            sessions: Vec::new(),
            calib: c.calib.clone(),
            out: out.to_path_buf(),
            sensor: LidarModel::preset(SensorPreset::Hdl64),
            seed: 0,
            stride,
            frames: (start, None),
            moving_cars: true,
            overview: None,
            odometry_drift: None,
        };
        let r = simulate_dataset(&job, false)?;
        eprintln!(
            "simulated {} scans into {} ({:.0} s)",
            r.frames,
            out.display(),
            r.world_s + r.scans_s
        );
    }
    Dataset::open(out, None)
}

fn pose_error(m: &[f64], truth: &Pose) -> (f64, f64) {
    let Ok(m) = <[f64; 12]>::try_from(m) else {
        return (f64::INFINITY, f64::INFINITY);
    };
    let e = truth.inverse() * Pose::from_kitti(&m);
    (e.rotation_angle_deg(), e.translation().norm())
}

/// The common start of both benches: the simulated map and query scans
/// (kept in `work`), a runtime, a server on a fresh store, the map ingested.
struct Setup {
    queries: Vec<(Vec<u8>, Pose)>,
    store: PathBuf,
    rt: tokio::runtime::Runtime,
    exe: PathBuf,
    server: Spawned,
    /// Servers past the first (replicas over a database).
    others: Vec<Spawned>,
    ingest: crate::client::IngestReport,
    /// Each other replica's start, from launch to listening with the map
    /// loaded (s).
    catch_up_s: Vec<f64>,
}

/// The servers' settings: `server_env`, and the database when there is one.
fn server_env(c: &LoadConfig) -> Vec<(String, String)> {
    let mut env = c.server_env.clone();
    if let Some(url) = &c.store {
        env.push(("PLACEMAP_STORE".into(), url.clone()));
    }
    env
}

/// Query scans' bytes with their true poses.
pub(super) type Queries = Vec<(Vec<u8>, Pose)>;

/// The simulated map (every `stride`-th frame) and the query scans between
/// its keyframes with their true poses, simulated into `work` unless there.
pub(super) fn map_and_queries(c: &LoadConfig) -> Result<(Dataset, Queries)> {
    std::fs::create_dir_all(&c.work).map_err(|e| Error::io(&c.work, e))?;
    let map_ds = simulated(
        c,
        &c.work.join(format!("map-stride{}", c.stride)),
        0,
        c.stride,
    )?;
    // queries sit between keyframes: odd offsets from the map's frames
    let qstride = (map_ds.len() * c.stride / c.queries.max(1)).max(1);
    let query_ds = simulated(c, &c.work.join(format!("queries-{qstride}")), 1, qstride)?;
    let queries: Vec<(Vec<u8>, Pose)> = query_ds
        .scans
        .iter()
        .take(c.queries)
        .map(|(frame, path)| {
            let pose = query_ds
                .pose(*frame)
                .ok_or_else(|| Error::InvalidArgument(format!("query {frame}: no pose")))?;
            Ok((std::fs::read(path).map_err(|e| Error::io(path, e))?, pose))
        })
        .collect::<Result<_>>()?;
    Ok((map_ds, queries))
}

/// Uploads the simulated map as map `bench` through `grpc`'s ingest, as a
/// mapping job would (`placemap ingest`'s own upload).
pub(super) fn upload_map(
    rt: &tokio::runtime::Runtime,
    grpc: &str,
    map: &Dataset,
) -> Result<crate::client::IngestReport> {
    let ingest = rt.block_on(upload_dataset(IngestArgs {
        source: crate::client::IngestSource::Dataset {
            path: map.dir.clone(),
            seq: None,
            stride: 1,
            every: None,
            poses: None,
        },
        map: "bench",
        sensor: "hdl64",
        descriptor: None,
        remote: &Remote::new(grpc.to_string()),
        frame: crate::store::Frame::Map,
        wait: false,
        progress: std::io::IsTerminal::is_terminal(&std::io::stderr()),
        json: false,
    }))?;
    eprintln!(
        "ingested {} keyframes at {:.1}/s",
        ingest.keyframes, ingest.keyframes_per_second
    );
    Ok(ingest)
}

fn setup(c: &LoadConfig) -> Result<Setup> {
    let (map_ds, queries) = map_and_queries(c)?;
    let store = tempfile_dir(&c.work)?;
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .map_err(|e| Error::Unavailable(format!("runtime: {e}")))?;
    let exe =
        std::env::current_exe().map_err(|e| Error::Unavailable(format!("this binary: {e}")))?;
    if c.replicas > 1 && c.store.is_none() {
        return Err(Error::InvalidArgument(
            "--replicas above 1 needs --store postgres://…: sled has one writer".into(),
        ));
    }
    let env = server_env(c);
    let server = spawn(&exe, &store.join("replica-0"), &env)?;
    if c.store.is_some() {
        let gone = bare(&server.rest, "DELETE", "/v1/maps/bench").map(|r| r.0);
        if !matches!(gone, Some(204) | Some(404)) {
            return Err(Error::Unavailable(format!(
                "dropping the database's earlier bench map: {gone:?}"
            )));
        }
    }
    let ingest = upload_map(&rt, &server.grpc, &map_ds)?;
    let mut others = Vec::new();
    let mut catch_up_s = Vec::new();
    for i in 1..c.replicas.max(1) {
        let s = spawn(&exe, &store.join(format!("replica-{i}")), &env)?;
        eprintln!(
            "replica {i} listening with the map loaded after {:.2} s",
            s.startup_s
        );
        catch_up_s.push(s.startup_s);
        others.push(s);
    }
    Ok(Setup {
        queries,
        store,
        rt,
        exe,
        server,
        others,
        ingest,
        catch_up_s,
    })
}

/// `bench load`: the map, then `clients` mixed clients for `seconds`.
pub fn run_mixed(c: &LoadConfig, clients: usize, seconds: f64) -> Result<MixedReport> {
    let s = setup(c)?;
    let remotes: Vec<Remote> = std::iter::once(&s.server)
        .chain(&s.others)
        .map(|r| Remote::new(r.grpc.clone()))
        .collect();
    let config = MixedConfig {
        clients,
        seconds,
        map: "bench".into(),
        scans: s.queries.clone(),
        k: c.k,
    };
    let r = s.rt.block_on(mixed(&remotes, s.server.child.id(), &config));
    drop(s.server);
    drop(s.others);
    let _ = std::fs::remove_dir_all(&s.store);
    let mut r = r?;
    r.replicas = remotes.len();
    r.ingest_keyframes = s.ingest.keyframes;
    r.ingest_keyframes_per_second = s.ingest.keyframes_per_second;
    r.replica_catch_up_s = s.catch_up_s;
    Ok(r)
}

/// Runs the whole benchmark.
pub fn run(c: &LoadConfig) -> Result<LoadReport> {
    let Setup {
        queries,
        store,
        rt,
        exe,
        server,
        others,
        ingest,
        ..
    } = setup(c)?;
    // restart: the rebuild the next start pays, read off the metrics
    drop(others);
    drop(server);
    let server = spawn(&exe, &store.join("replica-0"), &server_env(c))?;
    let rebuild = rebuild_ms(&server.rest);
    let ready = bare(&server.rest, "GET", "/readyz").map(|(_, text)| text);
    let report = rt.block_on(async {
        let mut client = connect(&Remote::new(server.grpc.clone())).await?;
        // warm-up, then Query alone
        for (scan, _) in queries.iter().take(2) {
            client
                .query(query_request(scan, c.k))
                .await
                .map_err(error_of)?;
        }
        let t = Instant::now();
        let mut ms = Vec::new();
        for (scan, _) in &queries {
            let t = Instant::now();
            client
                .query(query_request(scan, c.k))
                .await
                .map_err(error_of)?;
            ms.push(t.elapsed().as_secs_f64() * 1e3);
        }
        let query = latency(&mut ms, t.elapsed().as_secs_f64());
        let mut relocalize = Vec::new();
        for &n in &c.clients {
            relocalize.push(
                relocalize_load(
                    &client,
                    &server.rest,
                    &queries,
                    n,
                    c.requests.div_ceil(n).max(2),
                    c.k,
                )
                .await?,
            );
        }
        Ok::<_, Error>((query, relocalize))
    })?;
    let restart_s = server.startup_s;
    drop(server);
    let _ = std::fs::remove_dir_all(&store);
    Ok(LoadReport {
        keyframes: ingest.keyframes,
        ingest_keyframes_per_second: ingest.keyframes_per_second,
        ingest_seconds: ingest.seconds,
        restart_rebuild_ms: rebuild,
        restart_s,
        ready,
        query: report.0,
        relocalize: report.1,
    })
}

fn tempfile_dir(work: &Path) -> Result<PathBuf> {
    let d = work.join(format!("store-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    Ok(d)
}

/// The index rebuild time (ms) the server measured at start, read off
/// its `/metrics` over a bare HTTP/1.1 GET.
pub(super) fn rebuild_ms(rest: &str) -> Option<f64> {
    http_get(rest, "/metrics")?
        .1
        .lines()
        .find_map(|l| l.strip_prefix("placemap_index_rebuild_seconds "))?
        .trim()
        .parse::<f64>()
        .ok()
        .map(|s| s * 1e3)
}

/// A bare GET: the status and the body as text.
fn http_get(rest: &str, path: &str) -> Option<(u16, String)> {
    bare(rest, "GET", path)
}

/// A request without a body: the status and the body as text.
pub(super) fn bare(rest: &str, method: &str, path: &str) -> Option<(u16, String)> {
    let r =
        crate::server::http1::request(rest.parse().ok()?, method, path, Default::default()).ok()?;
    Some((r.status, String::from_utf8_lossy(&r.body).into_owned()))
}

/// `/healthz` every 50 ms until `stop`: each answer's latency (ms), and
/// how many failed.
fn probe_health(
    rest: String,
    stop: std::sync::Arc<std::sync::atomic::AtomicBool>,
) -> (Vec<f64>, usize) {
    use std::sync::atomic::Ordering;
    let (mut ms, mut failed) = (Vec::new(), 0);
    while !stop.load(Ordering::Relaxed) {
        let t = Instant::now();
        match http_get(&rest, "/healthz") {
            Some((200, _)) => ms.push(t.elapsed().as_secs_f64() * 1e3),
            _ => failed += 1,
        }
        std::thread::sleep(std::time::Duration::from_millis(50));
    }
    (ms, failed)
}

pub(super) fn query_request(scan: &[u8], k: u32) -> pb::QueryRequest {
    pb::QueryRequest {
        map: "bench".into(),
        scan: Some(pb::Scan {
            data: scan.to_vec(),
            format: String::new(),
        }),
        k,
        sensor: String::new(),
    }
}

/// `clients` tasks, each sending `rounds` relocalizations back to back.
pub(super) async fn relocalize_load(
    client: &Client,
    rest: &str,
    queries: &[(Vec<u8>, Pose)],
    clients: usize,
    rounds: usize,
    k: u32,
) -> Result<RelocalizeLoad> {
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let probe = {
        let (rest, stop) = (rest.to_string(), stop.clone());
        std::thread::spawn(move || probe_health(rest, stop))
    };
    let t = Instant::now();
    let mut tasks = Vec::new();
    for w in 0..clients {
        let mut client = client.clone();
        let mine: Vec<(Vec<u8>, Pose)> = (0..rounds)
            .map(|r| queries[(w * rounds + r) % queries.len()].clone())
            .collect();
        tasks.push(tokio::spawn(async move {
            let mut out = Vec::new();
            for (scan, truth) in mine {
                let t = Instant::now();
                let r = client
                    .relocalize(pb::RelocalizeRequest {
                        map: "bench".into(),
                        scan: Some(pb::Scan {
                            data: scan,
                            format: String::new(),
                        }),
                        k,
                        prior: None,
                        sensor: String::new(),
                    })
                    .await
                    .map_err(error_of)?
                    .into_inner();
                let ms = t.elapsed().as_secs_f64() * 1e3;
                let (rot, te) = pose_error(r.pose.as_ref().map_or(&[][..], |p| &p.m), &truth);
                let tm = r.timings.unwrap_or_default();
                out.push((ms, rot <= 5.0 && te <= 2.0, tm.batch_size, tm.total_ms));
            }
            Ok::<_, Error>(out)
        }));
    }
    let mut all = Vec::new();
    for task in tasks {
        all.extend(
            task.await
                .map_err(|e| Error::Unavailable(format!("client: {e}")))??,
        );
    }
    let wall = t.elapsed().as_secs_f64();
    stop.store(true, std::sync::atomic::Ordering::Relaxed);
    let (mut health, health_failed) = probe.join().unwrap_or_default();
    health.sort_by(f64::total_cmp);
    let mut ms: Vec<f64> = all.iter().map(|a| a.0).collect();
    let mut server: Vec<f64> = all.iter().map(|a| a.3).collect();
    let n = all.len().max(1) as f64;
    Ok(RelocalizeLoad {
        clients,
        latency: latency(&mut ms, wall),
        success_rate: all.iter().filter(|a| a.1).count() as f64 / n,
        mean_batch: all.iter().map(|a| a.2 as f64).sum::<f64>() / n,
        max_batch: all.iter().map(|a| a.2).max().unwrap_or(0),
        health_p50_ms: percentile(&health, 0.5),
        health_max_ms: health.last().copied().unwrap_or(0.0),
        health_failed,
        server_p50_ms: {
            server.sort_by(f64::total_cmp);
            percentile(&server, 0.5)
        },
    })
}

/// The table `bench serve` prints.
pub fn print(r: &LoadReport) {
    println!(
        "map: {} keyframes, ingested at {:.1} keyframes/s ({:.0} s); restart: index rebuilt in {:.0} ms, listening after {:.2} s",
        r.keyframes,
        r.ingest_keyframes_per_second,
        r.ingest_seconds,
        r.restart_rebuild_ms.unwrap_or(f64::NAN),
        r.restart_s
    );
    if let Some(ready) = &r.ready {
        println!("{ready}");
    }
    println!(
        "{:<22} {:>8} {:>8} {:>8} {:>8} {:>8} {:>9} {:>7} {:>6} {:>14}",
        "call",
        "requests",
        "p50 ms",
        "p99 ms",
        "mean ms",
        "req/s",
        "success",
        "batch",
        "max",
        "/healthz ms"
    );
    let q = &r.query;
    println!(
        "{:<22} {:>8} {:>8.1} {:>8.1} {:>8.1} {:>8.2} {:>9} {:>7} {:>6}",
        "Query (1 client)", q.requests, q.p50_ms, q.p99_ms, q.mean_ms, q.per_second, "-", "-", "-"
    );
    for l in &r.relocalize {
        let x = &l.latency;
        println!(
            "{:<22} {:>8} {:>8.1} {:>8.1} {:>8.1} {:>8.2} {:>8.1}% {:>7.2} {:>6} {:>14}",
            format!("Relocalize ({} clients)", l.clients),
            x.requests,
            x.p50_ms,
            x.p99_ms,
            x.mean_ms,
            x.per_second,
            l.success_rate * 100.0,
            l.mean_batch,
            l.max_batch,
            format!(
                "{:.1} / {:.1}{}",
                l.health_p50_ms,
                l.health_max_ms,
                if l.health_failed > 0 {
                    format!(" ({} failed)", l.health_failed)
                } else {
                    String::new()
                }
            )
        );
    }
}

/// A mixed load: what each client does, and for how long.
pub struct MixedConfig {
    pub clients: usize,
    pub seconds: f64,
    pub map: String,
    /// Scans to query and relocalize with, and to upload.
    pub scans: Vec<(Vec<u8>, Pose)>,
    pub k: u32,
}

#[derive(Debug, Clone, Serialize)]
pub struct MixedReport {
    pub clients: usize,
    /// Servers the clients were spread over (replicas over one database).
    pub replicas: usize,
    /// The map, as the first server ingested it.
    pub ingest_keyframes: usize,
    pub ingest_keyframes_per_second: f64,
    /// Each later replica's start with the map loaded (s).
    pub replica_catch_up_s: Vec<f64>,
    pub seconds: f64,
    pub query: Latency,
    pub relocalize: Latency,
    /// One `UploadSession` of 2 keyframes.
    pub upload: Latency,
    pub errors: usize,
    /// The first few errors, as the clients saw them.
    pub error_samples: Vec<String>,
    /// The server's resident memory (MiB), sampled each second.
    pub rss_mib_start: f64,
    pub rss_mib_end: f64,
    pub rss_mib_max: f64,
    /// After a quarter of the run: the pools and caches have filled, so
    /// growth from here on is what "flat" is judged by.
    pub rss_mib_warm: f64,
    /// Every sample, one a second.
    pub rss_mib: Vec<f64>,
    pub requests_per_second: f64,
}

/// A process's resident set (MiB), from `/proc`.
pub fn rss_mib(pid: u32) -> Option<f64> {
    status_mib(pid, "VmRSS:")
}

/// A process's anonymous resident memory (MiB): its heap and stacks,
/// without the binary's code pages that VmRSS also counts.
pub fn rss_anon_mib(pid: u32) -> Option<f64> {
    status_mib(pid, "RssAnon:")
}

/// The most a process has held resident since it started (MiB).
pub fn peak_rss_mib(pid: u32) -> Option<f64> {
    status_mib(pid, "VmHWM:")
}

/// A `kB` line of `/proc/PID/status`, in MiB.
fn status_mib(pid: u32, key: &str) -> Option<f64> {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    let kb: f64 = status
        .lines()
        .find_map(|l| l.strip_prefix(key))?
        .split_whitespace()
        .next()?
        .parse()
        .ok()?;
    Some(kb / 1024.0)
}

/// `clients` clients for `seconds`, each cycling Query, Relocalize, Query,
/// Relocalize, … with an upload every tenth call, over one channel each.
/// Clients connect to `remotes` in turn (client w to w mod n); the first
/// one's memory is sampled.
pub async fn mixed(remotes: &[Remote], pid: u32, c: &MixedConfig) -> Result<MixedReport> {
    use pb::upload_session_request::Item;
    let stop_at = Instant::now() + std::time::Duration::from_secs_f64(c.seconds);
    let rss = std::sync::Arc::new(std::sync::Mutex::new(Vec::new()));
    let sampling = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(true));
    let sampler = {
        let (rss, sampling) = (rss.clone(), sampling.clone());
        std::thread::spawn(move || {
            while sampling.load(std::sync::atomic::Ordering::Relaxed) {
                if let Some(m) = rss_mib(pid) {
                    rss.lock().unwrap_or_else(|e| e.into_inner()).push(m);
                }
                std::thread::sleep(std::time::Duration::from_millis(1000));
            }
        })
    };
    let t = Instant::now();
    let mut tasks = Vec::new();
    for w in 0..c.clients {
        let mut client = connect(&remotes[w % remotes.len().max(1)]).await?;
        let scans = c.scans.clone();
        let (map, k) = (c.map.clone(), c.k);
        tasks.push(tokio::spawn(async move {
            // (op, ms, error)
            let mut out: Vec<(u8, f64, Option<String>)> = Vec::new();
            let mut i = w;
            while Instant::now() < stop_at {
                let (scan, _) = &scans[i % scans.len()];
                let t = Instant::now();
                let op = if i % 10 == 9 { 2 } else { (i % 2) as u8 };
                let result = match op {
                    0 => client
                        .query(pb::QueryRequest {
                            map: map.clone(),
                            scan: Some(pb::Scan {
                                data: scan.clone(),
                                format: String::new(),
                            }),
                            k,
                            sensor: String::new(),
                        })
                        .await
                        .map(|_| ()),
                    1 => client
                        .relocalize(pb::RelocalizeRequest {
                            map: map.clone(),
                            scan: Some(pb::Scan {
                                data: scan.clone(),
                                format: String::new(),
                            }),
                            k,
                            prior: None,
                            sensor: String::new(),
                        })
                        .await
                        .map(|_| ()),
                    _ => {
                        let mut msgs = vec![pb::UploadSessionRequest {
                            item: Some(Item::Start(pb::SessionStart {
                                map: map.clone(),
                                source: format!("load client {w}"),
                                frame: pb::Frame::Map as i32,
                            })),
                        }];
                        for j in 0..2 {
                            let (bytes, pose) = &scans[(i + j) % scans.len()];
                            msgs.push(pb::UploadSessionRequest {
                                item: Some(Item::Keyframe(pb::KeyframeUpload {
                                    scan: Some(pb::Scan {
                                        data: bytes.clone(),
                                        format: String::new(),
                                    }),
                                    pose: Some(pb::Pose {
                                        m: pose.to_kitti().to_vec(),
                                    }),
                                    time: 0.0,
                                })),
                            });
                        }
                        client
                            .upload_session(tokio_stream::iter(msgs))
                            .await
                            .map(|_| ())
                    }
                };
                let ms = t.elapsed().as_secs_f64() * 1e3;
                out.push((
                    op,
                    ms,
                    result
                        .err()
                        .map(|s| format!("{:?}: {}", s.code(), s.message())),
                ));
                i += STEP;
            }
            out
        }));
    }
    let mut all = Vec::new();
    for task in tasks {
        all.extend(
            task.await
                .map_err(|e| Error::Unavailable(format!("client: {e}")))?,
        );
    }
    let wall = t.elapsed().as_secs_f64();
    sampling.store(false, std::sync::atomic::Ordering::Relaxed);
    let _ = sampler.join();
    let rss = rss.lock().unwrap_or_else(|e| e.into_inner()).clone();
    let pick = |op: u8| {
        let mut ms: Vec<f64> = all
            .iter()
            .filter(|a| a.0 == op && a.2.is_none())
            .map(|a| a.1)
            .collect();
        latency(&mut ms, wall)
    };
    let errors: Vec<String> = all.iter().filter_map(|a| a.2.clone()).collect();
    Ok(MixedReport {
        clients: c.clients,
        replicas: remotes.len(),
        ingest_keyframes: 0,
        ingest_keyframes_per_second: 0.0,
        replica_catch_up_s: Vec::new(),
        seconds: wall,
        query: pick(0),
        relocalize: pick(1),
        upload: pick(2),
        errors: errors.len(),
        error_samples: errors.into_iter().take(5).collect(),
        rss_mib_start: rss.first().copied().unwrap_or(0.0),
        rss_mib_end: rss.last().copied().unwrap_or(0.0),
        rss_mib_max: rss.iter().copied().fold(0.0, f64::max),
        rss_mib_warm: rss.get(rss.len() / 4).copied().unwrap_or(0.0),
        rss_mib: rss,
        requests_per_second: all.len() as f64 / wall.max(1e-9),
    })
}

/// Clients step through the scans by an odd prime, so that they spread
/// and alternate Query and Relocalize.
const STEP: usize = 7;

/// The table `bench load` prints.
pub fn print_mixed(r: &MixedReport) {
    println!(
        "{} server(s); the map: {} keyframes ingested at {:.1}/s; later replicas listening with it loaded after {:?} s",
        r.replicas,
        r.ingest_keyframes,
        r.ingest_keyframes_per_second,
        r.replica_catch_up_s
            .iter()
            .map(|s| (s * 100.0).round() / 100.0)
            .collect::<Vec<_>>()
    );
    println!(
        "{} clients for {:.0} s: {:.1} requests/s, {} errors; server RSS {:.0} → {:.0} after a quarter → {:.0} MiB at the end (max {:.0})",
        r.clients,
        r.seconds,
        r.requests_per_second,
        r.errors,
        r.rss_mib_start,
        r.rss_mib_warm,
        r.rss_mib_end,
        r.rss_mib_max
    );
    println!(
        "{:<26} {:>8} {:>9} {:>9} {:>8}",
        "call", "requests", "p50 ms", "p99 ms", "req/s"
    );
    for (name, l) in [
        ("Query", &r.query),
        ("Relocalize", &r.relocalize),
        ("UploadSession (2 scans)", &r.upload),
    ] {
        println!(
            "{:<26} {:>8} {:>9.1} {:>9.1} {:>8.2}",
            name, l.requests, l.p50_ms, l.p99_ms, l.per_second
        );
    }
    for e in &r.error_samples {
        println!("error: {e}");
    }
}
