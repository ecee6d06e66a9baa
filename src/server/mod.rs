//! The server: two thin transports, gRPC ([`grpc`]) and REST ([`rest`]),
//! over one [`MapService`], with the relocalization [`batcher`] between
//! them and the CPU. CPU-heavy calls (ground, features, UOT) run off the
//! async runtime, so slow queries never hold up health checks.

pub mod auth;
pub mod batcher;
pub mod dashboard;
pub mod grpc;
pub mod http1;
pub mod metrics;
pub mod rest;
pub mod tls;

use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::service::{MapService, Prior, RelocalizeRequest, Relocalized, ServiceConfig};
use batcher::{BatchConfig, Batcher};
use metrics::Metrics;

/// Everything `placemap serve` can be told: a TOML file (`--config`),
/// then `PLACEMAP_*` environment variables, then flags, each overriding
/// the one before.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ServerConfig {
    /// The embedded store's folder.
    pub data: PathBuf,
    pub grpc_addr: SocketAddr,
    pub rest_addr: SocketAddr,
    /// Largest gRPC message and REST body (bytes).
    pub max_message_bytes: usize,
    /// Longest a request may compute (ms); gRPC clients may ask for less
    /// with a deadline.
    pub request_timeout_ms: u64,
    /// Keyframes of one upload stream prepared at once.
    pub upload_concurrency: usize,
    /// CPU-heavy requests (queries, keyframes, listings) computing at once;
    /// more are refused with 429 / RESOURCE_EXHAUSTED. Relocalizations
    /// queue in the batcher instead (`batch.queue`).
    pub max_inflight: usize,
    /// Bind beyond loopback without API keys (a trusted network only).
    pub insecure: bool,
    /// `[store]`: PostgreSQL's URL and its options; unset, sled in `data`.
    pub store: crate::store::StoreConfig,
    pub service: ServiceConfig,
    pub batch: BatchConfig,
    pub auth: auth::AuthConfig,
    /// A certificate and key turn TLS on for both transports.
    pub tls: tls::TlsConfig,
}

impl Default for ServerConfig {
    fn default() -> Self {
        ServerConfig {
            data: PathBuf::from("./placemap-data"),
            grpc_addr: SocketAddr::from(([127, 0, 0, 1], 50051)),
            rest_addr: SocketAddr::from(([127, 0, 0, 1], 8080)),
            max_message_bytes: 64 << 20,
            request_timeout_ms: 30_000,
            upload_concurrency: 2,
            max_inflight: 64,
            insecure: false,
            store: Default::default(),
            service: ServiceConfig::default(),
            batch: BatchConfig::default(),
            auth: auth::AuthConfig::default(),
            tls: tls::TlsConfig::default(),
        }
    }
}

/// The environment variables [`ServerConfig::load`] reads.
pub const ENV_KEYS: [&str; 25] = [
    "PLACEMAP_DATA",
    "PLACEMAP_STORE",
    "PLACEMAP_STORE_READ_URL",
    "PLACEMAP_STORE_CACHE_MIB",
    "PLACEMAP_MAPS",
    "PLACEMAP_GRPC_ADDR",
    "PLACEMAP_REST_ADDR",
    "PLACEMAP_MAX_MESSAGE_BYTES",
    "PLACEMAP_REQUEST_TIMEOUT_MS",
    "PLACEMAP_UPLOAD_CONCURRENCY",
    "PLACEMAP_MAX_POINTS",
    "PLACEMAP_BATCH_WINDOW_MS",
    "PLACEMAP_BATCH_MAX",
    "PLACEMAP_BATCH_WORKERS",
    "PLACEMAP_THREADS",
    "PLACEMAP_ADMIN_KEYS",
    "PLACEMAP_READ_KEYS",
    "PLACEMAP_MAX_INFLIGHT",
    "PLACEMAP_BATCH_QUEUE",
    "PLACEMAP_MAX_SESSIONS",
    "PLACEMAP_MIN_FREE_MIB",
    "PLACEMAP_TLS_CERT",
    "PLACEMAP_TLS_KEY",
    "PLACEMAP_MODEL",
    "PLACEMAP_RETRIEVAL",
];

/// A comma-separated key list.
fn keys(v: &str) -> Vec<String> {
    v.split(',')
        .map(str::trim)
        .filter(|k| !k.is_empty())
        .map(String::from)
        .collect()
}

fn parsed<T: std::str::FromStr>(key: &str, v: &str) -> Result<T> {
    v.parse()
        .map_err(|_| Error::InvalidArgument(format!("{key}={v:?} cannot be parsed")))
}

impl ServerConfig {
    /// Defaults, then the file, then the environment (`env` looks a key up).
    pub fn load(file: Option<&Path>, env: impl Fn(&str) -> Option<String>) -> Result<ServerConfig> {
        let mut c = match file {
            None => ServerConfig::default(),
            Some(f) => {
                let text = std::fs::read_to_string(f).map_err(|e| Error::io(f, e))?;
                toml::from_str(&text)
                    .map_err(|e| Error::malformed(f, "TOML config", e.to_string()))?
            }
        };
        for key in ENV_KEYS {
            let Some(v) = env(key) else { continue };
            match key {
                "PLACEMAP_DATA" => c.data = PathBuf::from(v),
                "PLACEMAP_STORE" => c.store.url = Some(v),
                "PLACEMAP_STORE_READ_URL" => c.store.read_url = Some(v),
                "PLACEMAP_STORE_CACHE_MIB" => c.store.cache_mib = parsed(key, &v)?,
                "PLACEMAP_MAPS" => c.service.maps = keys(&v),
                "PLACEMAP_GRPC_ADDR" => c.grpc_addr = parsed(key, &v)?,
                "PLACEMAP_REST_ADDR" => c.rest_addr = parsed(key, &v)?,
                "PLACEMAP_MAX_MESSAGE_BYTES" => c.max_message_bytes = parsed(key, &v)?,
                "PLACEMAP_REQUEST_TIMEOUT_MS" => c.request_timeout_ms = parsed(key, &v)?,
                "PLACEMAP_UPLOAD_CONCURRENCY" => c.upload_concurrency = parsed(key, &v)?,
                "PLACEMAP_MAX_POINTS" => c.service.max_points = parsed(key, &v)?,
                "PLACEMAP_BATCH_WINDOW_MS" => c.batch.window_ms = parsed(key, &v)?,
                "PLACEMAP_BATCH_MAX" => c.batch.max_batch = parsed(key, &v)?,
                "PLACEMAP_BATCH_WORKERS" => c.batch.workers = parsed(key, &v)?,
                "PLACEMAP_THREADS" => c.batch.threads = parsed(key, &v)?,
                "PLACEMAP_ADMIN_KEYS" => c.auth.admin_keys = keys(&v),
                "PLACEMAP_MAX_INFLIGHT" => c.max_inflight = parsed(key, &v)?,
                "PLACEMAP_BATCH_QUEUE" => c.batch.queue = parsed(key, &v)?,
                "PLACEMAP_MAX_SESSIONS" => c.service.max_sessions = parsed(key, &v)?,
                "PLACEMAP_MIN_FREE_MIB" => c.service.min_free_mib = parsed(key, &v)?,
                "PLACEMAP_TLS_CERT" => c.tls.cert = Some(PathBuf::from(v)),
                "PLACEMAP_TLS_KEY" => c.tls.key = Some(PathBuf::from(v)),
                "PLACEMAP_MODEL" => c.service.model = Some(v),
                "PLACEMAP_RETRIEVAL" => {
                    c.service.retrieval = match v.as_str() {
                        "netvlad" => crate::service::Retrieval::Netvlad,
                        "scan-context" => crate::service::Retrieval::ScanContext,
                        "ring" => crate::service::Retrieval::Ring,
                        _ => {
                            return Err(Error::InvalidArgument(format!(
                                "{key}={v:?}: netvlad, scan-context or ring"
                            )));
                        }
                    }
                }
                "PLACEMAP_READ_KEYS" => c.auth.read_keys = keys(&v),
                _ => {}
            }
        }
        Ok(c)
    }

    /// Without API keys, only loopback may listen unless `insecure` says
    /// the network is trusted: an anonymous client must not reach a map's
    /// DELETE from elsewhere by accident.
    pub fn check_exposure(&self) -> Result<()> {
        let open = [self.rest_addr, self.grpc_addr]
            .into_iter()
            .find(|a| !a.ip().is_loopback());
        match open {
            Some(a) if !self.auth.enabled() && !self.insecure => {
                Err(Error::InvalidArgument(format!(
                    "refusing to listen on {a} without API keys: set [auth] admin_keys \
                 (or PLACEMAP_ADMIN_KEYS), or pass --insecure on a trusted network"
                )))
            }
            _ => Ok(()),
        }
    }

    pub fn request_timeout(&self) -> Duration {
        Duration::from_millis(self.request_timeout_ms.max(1))
    }
}

/// What both transports share.
pub struct App {
    pub service: Arc<MapService>,
    pub batcher: Batcher,
    pub metrics: Arc<Metrics>,
    pub config: ServerConfig,
    /// Permits for CPU-heavy work, `max_inflight` of them.
    inflight: Arc<tokio::sync::Semaphore>,
}

impl App {
    /// Opens the store (rebuilding the indexes) and starts the batcher.
    pub fn open(config: ServerConfig) -> Result<App> {
        let service = Arc::new(MapService::open_from(
            &config.store,
            &config.data,
            &config.service,
        )?);
        service.follow();
        tracing::info!(
            store = %service.store_health().backend,
            keyframes = service.opened.1,
            rebuild_ms = service.opened.0,
            "store open"
        );
        let metrics = Arc::new(Metrics::default());
        let batcher = Batcher::start(service.clone(), &config.batch, metrics.clone())?;
        Ok(App {
            service,
            batcher,
            metrics,
            inflight: Arc::new(tokio::sync::Semaphore::new(config.max_inflight.max(1))),
            config,
        })
    }

    /// Runs service work off the async runtime, within the request
    /// deadline, if a permit is free (429 / RESOURCE_EXHAUSTED if not). The
    /// permit goes with the work, so a request that timed out still counts
    /// until its work ends. Every CPU- or disk-heavy step of a request goes
    /// through here or [`App::run_queued`]: parsing a scan body, reading
    /// the store, preparing a keyframe.
    pub async fn run<T: Send + 'static>(
        &self,
        f: impl FnOnce() -> Result<T> + Send + 'static,
    ) -> Result<T> {
        let permit = self.inflight.clone().try_acquire_owned().map_err(|_| {
            Error::Exhausted(format!(
                "{} requests are computing: retry with backoff",
                self.config.max_inflight
            ))
        })?;
        self.execute(permit, f).await
    }

    /// As [`App::run`], but waits (within the deadline) for a permit: an
    /// upload stream's keyframes, which push back on the stream instead of
    /// failing it. However many streams, at most `max_inflight` keyframes
    /// compute at once.
    pub async fn run_queued<T: Send + 'static>(
        &self,
        f: impl FnOnce() -> Result<T> + Send + 'static,
    ) -> Result<T> {
        let permit = tokio::time::timeout(
            self.config.request_timeout(),
            self.inflight.clone().acquire_owned(),
        )
        .await
        .map_err(|_| {
            Error::Exhausted(format!(
                "waited {} ms for one of {} permits: retry with backoff",
                self.config.request_timeout_ms, self.config.max_inflight
            ))
        })?
        .map_err(|_| Error::Unavailable("the server is shutting down".into()))?;
        self.execute(permit, f).await
    }

    async fn execute<T: Send + 'static>(
        &self,
        permit: tokio::sync::OwnedSemaphorePermit,
        f: impl FnOnce() -> Result<T> + Send + 'static,
    ) -> Result<T> {
        let metrics = self.metrics.clone();
        metrics.inflight(true);
        let work = tokio::task::spawn_blocking(move || {
            let out = f();
            metrics.inflight(false);
            drop(permit);
            out
        });
        tokio::time::timeout(self.config.request_timeout(), work)
            .await
            .map_err(|_| Error::DeadlineExceeded("the request ran past its deadline".into()))?
            .map_err(|e| Error::Internal(format!("a request's worker failed: {e}")))?
    }

    /// A relocalization, for both transports: the scan read under a
    /// permit, then queued in the batcher, within the request deadline.
    pub async fn relocalize(&self, scan: Scan, request: RelocalizeParams) -> Result<Relocalized> {
        let s = self.service.clone();
        let cloud = self
            .run(move || s.read_scan(scan.format, &scan.bytes))
            .await?;
        let request = RelocalizeRequest {
            map: request.map,
            cloud,
            k: request.k,
            prior: request.prior,
        };
        tokio::time::timeout(
            self.config.request_timeout(),
            self.batcher.relocalize(request),
        )
        .await
        .map_err(|_| Error::DeadlineExceeded("the request ran past its deadline".into()))?
    }

    /// Whether the server can answer every kind of request: the store is
    /// open and its indexes built (both before it listens), and the
    /// relocalization workers are alive.
    pub fn ready(&self) -> Result<String> {
        let workers = self.metrics.workers();
        if workers == 0 {
            return Err(Error::Unavailable(
                "not ready: the relocalization workers have stopped".into(),
            ));
        }
        let (keyframes, maps) = self.service.sizes();
        // reads are still served on a full disk, so the server stays ready
        // and a replica whose database went away serves its loaded maps
        // from memory: leaving the load balancer would take those away too
        let store = self.service.store_health();
        let writes = if self.service.space().is_some_and(|s| !s.writable) {
            "; writes refused: the store's disk is full"
        } else if !store.reachable {
            "; writes refused: the database does not answer"
        } else {
            ""
        };
        Ok(format!(
            "ready: {maps} maps, {keyframes} indexed keyframes, {workers} relocalization workers{writes}"
        ))
    }
}

/// A scan as it came over the wire: its format and bytes, read under a
/// permit (a body may be 64 MiB).
pub struct Scan {
    pub format: crate::io::Format,
    pub bytes: axum::body::Bytes,
}

/// A relocalization's parameters, as a transport read them; the service
/// gives the defaults.
pub struct RelocalizeParams {
    pub map: String,
    pub k: Option<usize>,
    pub prior: Option<Prior>,
}

/// What to print once the server listens, given its REST and gRPC
/// addresses.
pub type Announce = Box<dyn Fn(SocketAddr, SocketAddr) -> String + Send + Sync>;

/// Work on the open service before the server listens (the demo's map),
/// with the store's folder; it returns what to announce.
pub type Setup = Box<dyn FnOnce(&MapService, &Path) -> Result<Announce>>;

fn bind_error(addr: SocketAddr, e: std::io::Error) -> Error {
    Error::Unavailable(format!("binding {addr}: {e}"))
}

/// Serves both transports until Ctrl-C or SIGTERM, then drains in-flight
/// requests and flushes the store. `setup` runs on the open service before
/// it listens (`serve --demo` ingests its map there); what it returns is
/// printed with the bound addresses.
pub fn serve(config: ServerConfig, setup: Option<Setup>) -> Result<()> {
    // `main` restores SIGPIPE's default for the CLI's sake (`| head`), but a
    // server must never die of a client that hung up: writev on a socket,
    // which hyper and rustls use, raises SIGPIPE (send has MSG_NOSIGNAL,
    // writev does not). A TLS client that aborts its handshake did it.
    #[cfg(unix)]
    // SAFETY: setting one signal's disposition, before the runtime's threads.
    unsafe {
        libc::signal(libc::SIGPIPE, libc::SIG_IGN);
    }
    tune_malloc();
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .thread_name("placemap-io")
        .build()
        .map_err(|e| Error::Unavailable(format!("starting the runtime: {e}")))?;
    config.check_exposure()?;
    if config.insecure && !config.auth.enabled() {
        tracing::warn!("--insecure: serving without API keys");
    }
    // a bad certificate fails here, before the store opens
    let identity = config.tls.load()?;
    if identity.is_some() {
        tls::install_provider();
    }
    let app = Arc::new(App::open(config)?);
    let announce = setup
        .map(|f| f(&app.service, &app.config.data))
        .transpose()?;
    let outcome = runtime.block_on(async move {
        let rest = tokio::net::TcpListener::bind(app.config.rest_addr)
            .await
            .map_err(|e| bind_error(app.config.rest_addr, e))?;
        let grpc = tokio::net::TcpListener::bind(app.config.grpc_addr)
            .await
            .map_err(|e| bind_error(app.config.grpc_addr, e))?;
        let rest_addr = rest
            .local_addr()
            .map_err(|e| bind_error(app.config.rest_addr, e))?;
        let grpc_addr = grpc
            .local_addr()
            .map_err(|e| bind_error(app.config.grpc_addr, e))?;
        tracing::info!(%rest_addr, %grpc_addr, "listening");
        // scripts and tests that asked for port 0 read the ports here
        let signalled = shutdown_signal();
        let scheme = if identity.is_some() { "https" } else { "http" };
        println!("placemap REST on {scheme}://{rest_addr}");
        println!("placemap gRPC on {grpc_addr}");
        println!("placemap dashboard on {scheme}://{rest_addr}/");
        if identity.is_some() {
            println!("placemap TLS on both transports");
        }
        if let Some(announce) = &announce {
            println!("{}", announce(rest_addr, grpc_addr));
        }
        let (stop_tx, stop_rx) = tokio::sync::watch::channel(false);
        let stopped = |mut rx: tokio::sync::watch::Receiver<bool>| async move {
            let _ = rx.wait_for(|s| *s).await;
        };
        let rest_task = tokio::spawn({
            let app = app.clone();
            let rx = stop_rx.clone();
            let listener = match &identity {
                Some(id) => RestListener::Tls(tls::TlsListener::new(rest, id)),
                None => RestListener::Plain(rest),
            };
            async move {
                use axum::serve::ListenerExt;
                let router = rest::router(app);
                match listener {
                    RestListener::Tls(listener) => {
                        axum::serve(listener?, router)
                            .with_graceful_shutdown(stopped(rx))
                            .await
                    }
                    RestListener::Plain(rest) => {
                        // as for gRPC: no Nagle stall on small answers
                        let rest = rest.tap_io(|tcp| {
                            let _ = tcp.set_nodelay(true);
                        });
                        axum::serve(rest, router)
                            .with_graceful_shutdown(stopped(rx))
                            .await
                    }
                }
                .map_err(|e| Error::Unavailable(format!("REST: {e}")))
            }
        });
        let grpc_tls = identity.as_ref().map(tls::Identity::grpc_config);
        let grpc_task = tokio::spawn(grpc::serve(app.clone(), grpc, grpc_tls, stopped(stop_rx)));
        signalled.await;
        tracing::info!("shutting down: draining requests");
        let _ = stop_tx.send(true);
        let (r, g) = (rest_task.await, grpc_task.await);
        if let Err(e) = app.service.flush() {
            tracing::error!(error = %e, "final flush");
        }
        r.map_err(|e| Error::Unavailable(format!("REST task: {e}")))??;
        g.map_err(|e| Error::Unavailable(format!("gRPC task: {e}")))??;
        tracing::info!("stopped");
        Ok(())
    });
    // a blocking task stuck in the store (a disk that filled under it)
    // must not keep the process from exiting once everything is drained
    runtime.shutdown_timeout(std::time::Duration::from_secs(5));
    outcome
}

/// glibc's allocator, for a server: each request allocates a few large
/// buffers (a 2 MB scan, UOT plans of 4 MB a candidate) on whichever of
/// 64 blocking threads runs it. By default glibc gives threads up to 8
/// arenas a core and raises its mmap threshold after each large free, so
/// those buffers end up in arenas it seldom returns. A fixed 1 MiB mmap
/// threshold sends them straight back to the kernel, and arenas are
/// capped at one a core (`bench load`, 64 clients, 2 cores: peak RSS 1106
/// → 937 MiB, the floor between bursts 460 → 300 MiB, throughput the
/// same). `GLIBC_TUNABLES`, when set, is left to decide.
fn tune_malloc() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    if std::env::var_os("GLIBC_TUNABLES").is_none() {
        let cores = std::thread::available_parallelism().map_or(2, |n| n.get());
        // SAFETY: mallopt only sets allocator parameters; called once, at
        // start-up, before the runtime's threads exist.
        unsafe {
            libc::mallopt(libc::M_ARENA_MAX, cores.max(2) as i32);
            libc::mallopt(libc::M_MMAP_THRESHOLD, 1 << 20);
            libc::mallopt(libc::M_TRIM_THRESHOLD, 4 << 20);
        }
    }
}

/// REST's listener, as configured.
enum RestListener {
    Plain(tokio::net::TcpListener),
    Tls(Result<tls::TlsListener>),
}

/// SIGTERM or Ctrl-C. The handlers are installed when this is called, not
/// when it is first awaited, so call it before announcing the ports: a
/// supervisor that signals as soon as it reads them must not kill us with
/// the default action.
fn shutdown_signal() -> impl std::future::Future<Output = ()> {
    #[cfg(unix)]
    let term = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()).ok();
    let ctrl_c = tokio::signal::ctrl_c();
    async move {
        #[cfg(unix)]
        if let Some(mut term) = term {
            tokio::select! {
                _ = ctrl_c => {}
                _ = term.recv() => {}
            }
            return;
        }
        let _ = ctrl_c.await;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn file_then_environment_override_the_defaults() {
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("placemap.toml");
        std::fs::write(
            &file,
            "rest_addr = \"0.0.0.0:9000\"\n[batch]\nmax_batch = 3\nwindow_ms = 5.0\n",
        )
        .unwrap();
        let env = |k: &str| match k {
            "PLACEMAP_BATCH_MAX" => Some("16".to_string()),
            "PLACEMAP_DATA" => Some("/srv/maps".to_string()),
            _ => None,
        };
        let c = ServerConfig::load(Some(&file), env).unwrap();
        assert_eq!(c.rest_addr, "0.0.0.0:9000".parse().unwrap());
        assert_eq!(c.batch.window_ms, 5.0);
        assert_eq!(c.batch.max_batch, 16, "the environment wins over the file");
        assert_eq!(c.data, PathBuf::from("/srv/maps"));
        assert_eq!(c.grpc_addr, ServerConfig::default().grpc_addr);
        // unknown keys and unparsable values are errors, not silence
        std::fs::write(&file, "rest_adr = \"0.0.0.0:9000\"\n").unwrap();
        assert!(ServerConfig::load(Some(&file), |_| None).is_err());
        let bad = |k: &str| (k == "PLACEMAP_GRPC_ADDR").then(|| "nowhere".to_string());
        assert!(ServerConfig::load(None, bad).is_err());
        // the printed defaults read back as the defaults
        let text = toml::to_string_pretty(&ServerConfig::default()).unwrap();
        std::fs::write(&file, text).unwrap();
        let back = ServerConfig::load(Some(&file), |_| None).unwrap();
        assert_eq!(back.grpc_addr, ServerConfig::default().grpc_addr);
        assert_eq!(back.batch.queue, ServerConfig::default().batch.queue);
        // keys from the environment; exposure needs them, or --insecure
        let env = |k: &str| (k == "PLACEMAP_ADMIN_KEYS").then(|| " a1 , a2,".to_string());
        let mut c = ServerConfig::load(None, env).unwrap();
        assert_eq!(c.auth.admin_keys, ["a1", "a2"]);
        c.rest_addr = "0.0.0.0:8080".parse().unwrap();
        assert!(c.check_exposure().is_ok());
        c.auth = Default::default();
        assert!(c.check_exposure().is_err());
        c.insecure = true;
        assert!(c.check_exposure().is_ok());
    }
}

#[cfg(test)]
mod limit_tests {
    use super::*;

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn work_beyond_max_inflight_is_refused_and_deadlines_hold() {
        let dir = tempfile::tempdir().unwrap();
        let config = ServerConfig {
            data: dir.path().to_path_buf(),
            max_inflight: 1,
            request_timeout_ms: 200,
            ..Default::default()
        };
        let app = Arc::new(App::open(config).unwrap());
        let (started_tx, started) = std::sync::mpsc::channel();
        let slow = {
            let app = app.clone();
            tokio::spawn(async move {
                app.run(move || {
                    let _ = started_tx.send(());
                    std::thread::sleep(Duration::from_millis(400));
                    Ok(1)
                })
                .await
            })
        };
        started.recv().unwrap();
        // the permit is taken: a second request is refused at once
        let refused = app.run(|| Ok(2)).await;
        assert!(matches!(refused, Err(Error::Exhausted(_))), "{refused:?}");
        // the first ran past its 200 ms deadline
        let late = slow.await.unwrap();
        assert!(matches!(late, Err(Error::DeadlineExceeded(_))), "{late:?}");
        // its permit comes back when its work ends (400 ms in)
        std::thread::sleep(Duration::from_millis(1000));
        assert_eq!(app.run(|| Ok(3)).await.unwrap(), 3);
    }
}

#[cfg(test)]
mod error_tests {
    use crate::error::Error;

    /// Every kind once, on both transports; `replicate` keeps each.
    #[test]
    fn each_error_kind_has_its_status_and_survives_replication() {
        use axum::http::StatusCode as H;
        use tonic::Code as G;
        let io = std::io::Error::new(std::io::ErrorKind::PermissionDenied, "no");
        let cases: Vec<(Error, H, G)> = vec![
            (
                Error::InvalidArgument("k".into()),
                H::BAD_REQUEST,
                G::InvalidArgument,
            ),
            (
                Error::Malformed {
                    path: "b".into(),
                    format: "PCD",
                    detail: "d".into(),
                },
                H::BAD_REQUEST,
                G::InvalidArgument,
            ),
            (
                Error::Unsupported {
                    path: "b".into(),
                    detail: "d".into(),
                },
                H::UNSUPPORTED_MEDIA_TYPE,
                G::InvalidArgument,
            ),
            (Error::NotFound("m".into()), H::NOT_FOUND, G::NotFound),
            (
                Error::AlreadyExists("m".into()),
                H::CONFLICT,
                G::AlreadyExists,
            ),
            (
                Error::Exhausted("q".into()),
                H::TOO_MANY_REQUESTS,
                G::ResourceExhausted,
            ),
            (
                Error::StorageFull("d".into()),
                H::INSUFFICIENT_STORAGE,
                G::ResourceExhausted,
            ),
            (
                Error::Unavailable("w".into()),
                H::SERVICE_UNAVAILABLE,
                G::Unavailable,
            ),
            (
                Error::DeadlineExceeded("t".into()),
                H::GATEWAY_TIMEOUT,
                G::DeadlineExceeded,
            ),
            (
                Error::Store("s".into()),
                H::INTERNAL_SERVER_ERROR,
                G::Internal,
            ),
            (
                Error::Model("m".into()),
                H::INTERNAL_SERVER_ERROR,
                G::Internal,
            ),
            (
                Error::Internal("ours".into()),
                H::INTERNAL_SERVER_ERROR,
                G::Internal,
            ),
            (
                Error::Io {
                    path: "p".into(),
                    source: io,
                },
                H::INTERNAL_SERVER_ERROR,
                G::Internal,
            ),
            (
                Error::SchemaTooNew {
                    store: "p".into(),
                    found: 9,
                    supported: 6,
                },
                H::INTERNAL_SERVER_ERROR,
                G::Internal,
            ),
        ];
        for (e, rest, grpc) in cases {
            let again = e.replicate();
            assert_eq!(again.to_string(), e.to_string());
            for e in [&e, &again] {
                assert_eq!(super::rest::status_of(e), rest, "{e}");
                assert_eq!(super::grpc::status_of(e).code(), grpc, "{e}");
            }
        }
    }
}
