//! The server: two thin transports, gRPC ([`grpc`]) and REST ([`rest`]),
//! over one [`MapService`] through [`App`] (the permits, uploads and
//! relocalizations both share), with the relocalization [`batcher`]
//! between them and the CPU; [`config`] is what it can be told, and this
//! file starts it and stops it. CPU-heavy calls (ground, features, UOT)
//! run off the async runtime, so slow queries never hold up health checks.

mod app;
pub mod auth;
pub mod batcher;
pub mod config;
pub mod dashboard;
pub mod grpc;
pub mod http1;
pub mod metrics;
pub mod rest;
pub mod tls;

use std::net::SocketAddr;
use std::path::Path;
use std::sync::Arc;

use crate::error::{Error, Result};
use crate::service::MapService;

pub use app::{App, UploadItem};
pub use config::{ENV, ENV_KEYS, ServerConfig};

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
