//! API keys, the same on both transports: `authorization: Bearer KEY`.
//! Admin keys read and write; read keys query, relocalize and list.
//! Health, readiness, metrics and the API description stay open, so that
//! probes and scrapers need no secret. With no key configured every call
//! is allowed, and `serve` then binds only loopback unless `--insecure`.

use serde::{Deserialize, Serialize};

/// `[auth]` in the config file.
#[derive(Debug, Clone, Default, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(default, deny_unknown_fields)]
pub struct AuthConfig {
    /// Keys that may do everything.
    pub admin_keys: Vec<String>,
    /// Keys that may only read (list, get, query, relocalize).
    pub read_keys: Vec<String>,
}

/// What a request may do.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Access {
    Open,
    Read,
    Write,
}

/// Why a request was turned away.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Denied {
    /// No key, or one we do not know (401 / UNAUTHENTICATED).
    Unauthenticated,
    /// A read key on a write (403 / PERMISSION_DENIED).
    Forbidden,
}

/// Compares without stopping at the first difference, so that the time
/// taken says nothing about how much of a key was right.
fn same(a: &str, b: &str) -> bool {
    let (a, b) = (a.as_bytes(), b.as_bytes());
    a.len() == b.len() && a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

impl AuthConfig {
    pub fn enabled(&self) -> bool {
        !(self.admin_keys.is_empty() && self.read_keys.is_empty())
    }

    /// Checks an `authorization` header value for an access.
    pub fn check(&self, header: Option<&str>, need: Access) -> Result<(), Denied> {
        if need == Access::Open || !self.enabled() {
            return Ok(());
        }
        let key = header
            .and_then(|h| {
                h.strip_prefix("Bearer ")
                    .or_else(|| h.strip_prefix("bearer "))
            })
            .map(str::trim)
            .ok_or(Denied::Unauthenticated)?;
        let admin = self.admin_keys.iter().any(|k| same(k, key));
        let read = self.read_keys.iter().any(|k| same(k, key));
        match (admin, read, need) {
            (true, _, _) => Ok(()),
            (false, true, Access::Read) => Ok(()),
            (false, true, _) => Err(Denied::Forbidden),
            (false, false, _) => Err(Denied::Unauthenticated),
        }
    }
}

/// What a REST route needs: reads are GETs and the two scan lookups.
pub fn rest_access(method: &axum::http::Method, path: &str) -> Access {
    if matches!(path, "/healthz" | "/readyz" | "/metrics" | "/openapi.json")
        || super::dashboard::PATHS.contains(&path)
    {
        return Access::Open;
    }
    let lookup = path.ends_with("/query") || path.ends_with("/relocalize");
    if method == axum::http::Method::GET || (method == axum::http::Method::POST && lookup) {
        Access::Read
    } else {
        Access::Write
    }
}

/// What a gRPC method needs, by its path (`/package.Service/Method`).
pub fn grpc_access(path: &str) -> Access {
    let Some(rest) = path.strip_prefix("/placemap.v1.Placemap/") else {
        // health and reflection
        return Access::Open;
    };
    match rest {
        "ListMaps" | "GetMap" | "ListSessions" | "GetKeyframe" | "GetTracks" | "Query"
        | "Relocalize" => Access::Read,
        _ => Access::Write,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keys_grant_what_they_should() {
        let a = AuthConfig {
            admin_keys: vec!["root".into()],
            read_keys: vec!["viewer".into()],
        };
        assert_eq!(a.check(None, Access::Open), Ok(()));
        assert_eq!(a.check(None, Access::Read), Err(Denied::Unauthenticated));
        assert_eq!(
            a.check(Some("Bearer nope"), Access::Read),
            Err(Denied::Unauthenticated)
        );
        assert_eq!(
            a.check(Some("root"), Access::Read),
            Err(Denied::Unauthenticated)
        );
        assert_eq!(a.check(Some("Bearer viewer"), Access::Read), Ok(()));
        assert_eq!(
            a.check(Some("Bearer viewer"), Access::Write),
            Err(Denied::Forbidden)
        );
        assert_eq!(a.check(Some("Bearer root"), Access::Write), Ok(()));
        assert_eq!(
            a.check(Some("Bearer roo"), Access::Write),
            Err(Denied::Unauthenticated)
        );
        assert!(AuthConfig::default().check(None, Access::Write).is_ok());
        use axum::http::Method;
        assert_eq!(rest_access(&Method::GET, "/healthz"), Access::Open);
        assert_eq!(
            rest_access(&Method::POST, "/v1/maps/m/relocalize"),
            Access::Read
        );
        assert_eq!(rest_access(&Method::POST, "/v1/maps"), Access::Write);
        assert_eq!(rest_access(&Method::DELETE, "/v1/maps/m"), Access::Write);
        assert_eq!(grpc_access("/placemap.v1.Placemap/Query"), Access::Read);
        assert_eq!(
            grpc_access("/placemap.v1.Placemap/UploadSession"),
            Access::Write
        );
        assert_eq!(grpc_access("/grpc.health.v1.Health/Check"), Access::Open);
    }
}
