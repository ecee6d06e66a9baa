//! The process's one rustls crypto provider, below everything that speaks
//! TLS: the server's transports, the client, and the PostgreSQL store's
//! connections (which once reached up into `server::tls` for it).

use std::sync::Arc;

/// The one crypto provider, for every config built here. ring, not
/// aws-lc-rs: it builds with no C toolchain beyond cc and no cmake. rustls
/// marks it deprecated for lacking post-quantum key exchange; the classic
/// suites it has are what every gRPC and HTTP client speaks today.
#[allow(deprecated)]
pub fn provider() -> Arc<rustls::crypto::CryptoProvider> {
    Arc::new(rustls::crypto::ring::default_provider())
}

/// tonic builds its own rustls configs from the process default; make it
/// ours (a second call is a no-op).
pub fn install_provider() {
    let _ = Arc::unwrap_or_clone(provider()).install_default();
}
