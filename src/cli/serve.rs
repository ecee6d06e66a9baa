//! `serve` and `healthcheck`: the server, and the probe its containers
//! run.

use std::path::{Path, PathBuf};

use crate::error::{Error, Result};

#[derive(Debug, clap::Args)]
pub struct ServeArgs {
    /// The embedded store's folder [default: ./placemap-data].
    #[arg(long)]
    pub data: Option<PathBuf>,
    /// The shared store, `postgres://USER@HOST:PORT/DB` (`store.url`,
    /// `PLACEMAP_STORE`): any number of servers over one database.
    #[arg(long, conflicts_with = "data")]
    pub store: Option<String>,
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
    /// Where relocalizations' transport plans are computed
    /// (`service.engine`, `PLACEMAP_ENGINE`): `cpu` (the fused kernel, the
    /// default) or `wgpu` (a GPU; the CPU, said in `/readyz`, when no
    /// adapter is found).
    #[arg(long)]
    pub engine: Option<String>,
}

/// `placemap serve`: file, then environment, then flags.
pub fn serve(a: ServeArgs) -> Result<()> {
    let mut config =
        crate::server::ServerConfig::load(a.config.as_deref(), |k| std::env::var(k).ok())?;
    if let Some(d) = a.data {
        config.data = d;
    }
    if let Some(s) = a.store {
        config.store.url = Some(s);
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
    if let Some(e) = a.engine {
        config.service.engine = e;
    }
    if a.print_config {
        let text = toml::to_string_pretty(&config)
            .map_err(|e| Error::InvalidArgument(format!("printing the config: {e}")))?;
        print!("{text}");
        return Ok(());
    }
    let demo: Option<crate::server::Setup> = a.demo.then(|| {
        Box::new(|service: &crate::service::MapService, data: &Path| {
            let info = super::demo::ensure_demo_map(service, data)?;
            Ok(Box::new(move |rest, grpc| info.instructions(rest, grpc))
                as crate::server::Announce)
        }) as crate::server::Setup
    });
    crate::server::serve(config, demo)
}

/// `placemap healthcheck`: 0 when the server's `/healthz` answers 200.
pub fn healthcheck(rest_addr: std::net::SocketAddr, tls: bool) -> Result<()> {
    // a server bound to all interfaces answers on loopback
    let addr = if rest_addr.ip().is_unspecified() {
        std::net::SocketAddr::from(([127, 0, 0, 1], rest_addr.port()))
    } else {
        rest_addr
    };
    let tls = tls.then(crate::server::http1::TlsClient::unverified);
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
