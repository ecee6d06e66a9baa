//! Everything `placemap serve` can be told, in layers: the defaults, a TOML
//! file (`--config`), `PLACEMAP_*` environment variables, then flags, each
//! overriding the one before. figment merges the layers and names the
//! layer a bad value came from.
//!
//! Each environment variable is declared once, in [`ENV`], beside the
//! key it sets. Before, the 25 names were written twice, as a list and as
//! the match that read them, and the two could drift apart unnoticed.
//! `docs/configuration.md` is made from these doc comments and the table
//! ([`reference`]); a test holds it current, as `proto/openapi.json` is.

use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::time::Duration;

use figment::Figment;
use figment::providers::{Format, Serialized, Toml};
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::service::ServiceConfig;

use super::auth::AuthConfig;
use super::batcher::BatchConfig;
use super::tls::TlsConfig;

/// The server's settings: the top level of the TOML file.
#[derive(Debug, Clone, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(default, deny_unknown_fields)]
pub struct ServerConfig {
    /// The embedded store's folder.
    #[schema(value_type = String)]
    pub data: PathBuf,
    /// gRPC's listening address.
    #[schema(value_type = String)]
    pub grpc_addr: SocketAddr,
    /// REST's (and the dashboard's) listening address.
    #[schema(value_type = String)]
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
    /// PostgreSQL's URL and its options; with no URL, sled in `data`.
    #[schema(inline)]
    pub store: crate::store::StoreConfig,
    /// The service's limits and what new maps are made with.
    #[schema(inline)]
    pub service: ServiceConfig,
    /// How relocalizations are batched.
    #[schema(inline)]
    pub batch: BatchConfig,
    /// API keys.
    #[schema(inline)]
    pub auth: AuthConfig,
    /// A certificate and key turn TLS on for both transports.
    #[schema(inline)]
    pub tls: TlsConfig,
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
            auth: AuthConfig::default(),
            tls: TlsConfig::default(),
        }
    }
}

/// How an environment variable's text becomes its key's value.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum EnvValue {
    /// Taken as it is (paths, URLs, names).
    Text,
    /// A number, an address or a name, parsed as the key's type.
    Parsed,
    /// A comma-separated list (`a1, a2`).
    List,
}

/// Every `PLACEMAP_*` variable, the key it sets, and how it is read.
pub const ENV: [(&str, &str, EnvValue); 26] = [
    ("PLACEMAP_DATA", "data", EnvValue::Text),
    ("PLACEMAP_GRPC_ADDR", "grpc_addr", EnvValue::Parsed),
    ("PLACEMAP_REST_ADDR", "rest_addr", EnvValue::Parsed),
    (
        "PLACEMAP_MAX_MESSAGE_BYTES",
        "max_message_bytes",
        EnvValue::Parsed,
    ),
    (
        "PLACEMAP_REQUEST_TIMEOUT_MS",
        "request_timeout_ms",
        EnvValue::Parsed,
    ),
    (
        "PLACEMAP_UPLOAD_CONCURRENCY",
        "upload_concurrency",
        EnvValue::Parsed,
    ),
    ("PLACEMAP_MAX_INFLIGHT", "max_inflight", EnvValue::Parsed),
    ("PLACEMAP_STORE", "store.url", EnvValue::Text),
    ("PLACEMAP_STORE_READ_URL", "store.read_url", EnvValue::Text),
    (
        "PLACEMAP_STORE_CACHE_MIB",
        "store.cache_mib",
        EnvValue::Parsed,
    ),
    ("PLACEMAP_MAPS", "service.maps", EnvValue::List),
    (
        "PLACEMAP_MAX_POINTS",
        "service.max_points",
        EnvValue::Parsed,
    ),
    (
        "PLACEMAP_MAX_SESSIONS",
        "service.max_sessions",
        EnvValue::Parsed,
    ),
    (
        "PLACEMAP_MIN_FREE_MIB",
        "service.min_free_mib",
        EnvValue::Parsed,
    ),
    ("PLACEMAP_MODEL", "service.model", EnvValue::Text),
    ("PLACEMAP_RETRIEVAL", "service.retrieval", EnvValue::Text),
    ("PLACEMAP_ENGINE", "service.engine", EnvValue::Text),
    (
        "PLACEMAP_BATCH_WINDOW_MS",
        "batch.window_ms",
        EnvValue::Parsed,
    ),
    ("PLACEMAP_BATCH_MAX", "batch.max_batch", EnvValue::Parsed),
    ("PLACEMAP_BATCH_QUEUE", "batch.queue", EnvValue::Parsed),
    ("PLACEMAP_BATCH_WORKERS", "batch.workers", EnvValue::Parsed),
    ("PLACEMAP_THREADS", "batch.threads", EnvValue::Parsed),
    ("PLACEMAP_ADMIN_KEYS", "auth.admin_keys", EnvValue::List),
    ("PLACEMAP_READ_KEYS", "auth.read_keys", EnvValue::List),
    ("PLACEMAP_TLS_CERT", "tls.cert", EnvValue::Text),
    ("PLACEMAP_TLS_KEY", "tls.key", EnvValue::Text),
];

/// The variables' names, as [`ENV`] declares them.
pub const ENV_KEYS: [&str; ENV.len()] = {
    let mut keys = [""; ENV.len()];
    let mut i = 0;
    while i < ENV.len() {
        keys[i] = ENV[i].0;
        i += 1;
    }
    keys
};

impl ServerConfig {
    /// Defaults, then the file, then the environment (`env` looks a
    /// variable up). Unknown keys in the file, and values that do not
    /// parse, are errors that name the key and where it came from.
    pub fn load(file: Option<&Path>, env: impl Fn(&str) -> Option<String>) -> Result<ServerConfig> {
        let mut figment = Figment::from(Serialized::defaults(ServerConfig::default()));
        if let Some(f) = file {
            // figment would take a missing file for an empty one
            if !f.is_file() {
                let e = std::io::Error::new(std::io::ErrorKind::NotFound, "no such file");
                return Err(Error::io(f, e));
            }
            figment = figment.merge(Toml::file_exact(f));
        }
        for (name, key, how) in ENV {
            let Some(text) = env(name) else { continue };
            let value = match how {
                EnvValue::Text => figment::value::Value::from(text),
                EnvValue::List => figment::value::Value::from(
                    text.split(',')
                        .map(str::trim)
                        .filter(|k| !k.is_empty())
                        .map(String::from)
                        .collect::<Vec<_>>(),
                ),
                EnvValue::Parsed => text
                    .parse::<figment::value::Value>()
                    .unwrap_or_else(|never| match never {}),
            };
            figment = figment.merge(Serialized::default(key, value));
        }
        figment.extract().map_err(|e| {
            // the last layer that set the key is the one at fault: the
            // variable when it is set, else the file
            let key = e.path.join(".");
            let from = match ENV
                .iter()
                .find(|(name, k, _)| *k == key && env(name).is_some())
            {
                Some((name, _, _)) => name.to_string(),
                None => file.map_or_else(|| "the defaults".into(), |f| f.display().to_string()),
            };
            Error::InvalidArgument(format!("configuration: {from}: {key}: {}", e.kind))
        })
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

/// `docs/configuration.md`: every key with its default, its environment
/// variable and its doc comment, a table a section.
pub fn reference() -> String {
    use utoipa::PartialSchema;
    use utoipa::openapi::{RefOr, Schema};
    let defaults = toml::Value::try_from(ServerConfig::default()).ok();
    let mut out = String::from(
        "# Configuration\n\n\
         What `placemap serve` can be told, key by key. It is made from the doc comments of \
         `src/server/config.rs` and the structs it holds (`placemap serve --print-config` prints \
         the effective values); a test fails when this page and the code differ, so regenerate it \
         with `UPDATE_OPENAPI=1 cargo test --test it openapi`.\n\n\
         The layers, each overriding the one before: the defaults below, the TOML file of \
         `--config`, the `PLACEMAP_*` variables, then the flags of `placemap serve` (`--data`, \
         `--store`, `--grpc-addr`, `--rest-addr`, `--insecure`, `--model`, `--engine`). A key the file does \
         not know is an error, as is a value that does not parse; both name the key.\n",
    );
    let RefOr::T(Schema::Object(top)) = ServerConfig::schema() else {
        return out;
    };
    // (the section's name, what it is, its keys)
    type Section<'a> = (String, String, Vec<(String, &'a Schema)>);
    let about = top.description.clone().unwrap_or_default();
    let mut sections: Vec<Section> = vec![(String::new(), about, Vec::new())];
    for (name, prop) in &top.properties {
        let RefOr::T(schema) = prop else { continue };
        match table(schema) {
            Some(o) => sections_of(name.clone(), schema, o, &mut sections),
            None => sections[0].2.push((name.clone(), schema)),
        }
    }
    for (section, about, keys) in sections {
        let title = if section.is_empty() {
            "(top level)".to_string()
        } else {
            format!("[{section}]")
        };
        out.push_str(&format!("\n## {title}\n\n{}\n\n", one_line(&about)));
        out.push_str("| key | default | environment | what it is |\n|---|---|---|---|\n");
        for (key, schema) in keys {
            let path = if section.is_empty() {
                key.clone()
            } else {
                format!("{section}.{key}")
            };
            let default = (defaults.as_ref())
                .and_then(|d| path.split('.').try_fold(d, |v, k| v.get(k)))
                .map_or_else(|| "unset".to_string(), |v| format!("`{v}`"));
            let env = ENV
                .iter()
                .find(|(_, k, _)| *k == path)
                .map_or_else(String::new, |(n, _, _)| format!("`{n}`"));
            let about = match schema {
                Schema::Object(o) => o.description.clone(),
                Schema::Array(a) => a.description.clone(),
                Schema::OneOf(o) => o.description.clone(),
                _ => None,
            };
            out.push_str(&format!(
                "| `{key}` | {default} | {env} | {} |\n",
                one_line(&about.unwrap_or_default())
            ));
        }
    }
    out
}

/// The (section, what it is, keys) of a table of the config, and of each
/// table inside it after it (`[service]`, then `[service.anchor]`).
#[allow(clippy::type_complexity)]
fn sections_of<'a>(
    name: String,
    schema: &'a utoipa::openapi::Schema,
    o: &'a utoipa::openapi::schema::Object,
    sections: &mut Vec<(String, String, Vec<(String, &'a utoipa::openapi::Schema)>)>,
) {
    use utoipa::openapi::{RefOr, Schema};
    // the field's doc comment, else its struct's
    let about = match schema {
        Schema::OneOf(w) => w.description.clone(),
        _ => None,
    };
    let about = about.or_else(|| o.description.clone()).unwrap_or_default();
    let at = sections.len();
    sections.push((name.clone(), about, Vec::new()));
    for (k, p) in &o.properties {
        let RefOr::T(s) = p else { continue };
        match table(s) {
            Some(inner) => sections_of(format!("{name}.{k}"), s, inner, sections),
            None => sections[at].2.push((k.clone(), s)),
        }
    }
}

/// A nested table of the config: utoipa inlines it as a one-of of its one
/// object.
fn table(s: &utoipa::openapi::Schema) -> Option<&utoipa::openapi::schema::Object> {
    use utoipa::openapi::{RefOr, Schema};
    let inner = match s {
        Schema::OneOf(o) if o.items.len() == 1 => match &o.items[0] {
            RefOr::T(s) => s,
            RefOr::Ref(_) => return None,
        },
        s => s,
    };
    match inner {
        Schema::Object(o) if !o.properties.is_empty() => Some(o),
        _ => None,
    }
}

/// A doc comment as one table cell.
fn one_line(text: &str) -> String {
    text.split_whitespace()
        .collect::<Vec<_>>()
        .join(" ")
        .replace('|', "\\|")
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

    #[test]
    fn every_variable_sets_its_key_and_a_missing_file_is_an_error() {
        let dir = tempfile::tempdir().unwrap();
        assert!(ServerConfig::load(Some(&dir.path().join("none.toml")), |_| None).is_err());
        // a numeric API key stays text; a window of whole ms is a float
        let env = |k: &str| match k {
            "PLACEMAP_READ_KEYS" => Some("1234".to_string()),
            "PLACEMAP_BATCH_WINDOW_MS" => Some("3".to_string()),
            "PLACEMAP_RETRIEVAL" => Some("netvlad".to_string()),
            "PLACEMAP_STORE" => Some("postgres://u@h:5432/d".to_string()),
            "PLACEMAP_TLS_CERT" => Some("/etc/c.pem".to_string()),
            "PLACEMAP_MAPS" => Some("eu-*,depot-?".to_string()),
            _ => None,
        };
        let c = ServerConfig::load(None, env).unwrap();
        assert_eq!(c.auth.read_keys, ["1234"]);
        assert_eq!(c.batch.window_ms, 3.0);
        assert_eq!(c.service.retrieval, crate::service::Retrieval::Netvlad);
        assert_eq!(c.store.url.as_deref(), Some("postgres://u@h:5432/d"));
        assert_eq!(c.tls.cert, Some(PathBuf::from("/etc/c.pem")));
        assert_eq!(c.service.maps, ["eu-*", "depot-?"]);
        let bad = |k: &str| (k == "PLACEMAP_RETRIEVAL").then(|| "sift".to_string());
        let e = ServerConfig::load(None, bad).unwrap_err().to_string();
        assert!(e.contains("PLACEMAP_RETRIEVAL: service.retrieval"), "{e}");
        assert!(e.contains("sift") && e.contains("scan-context"), "{e}");
        // a bad key in the file is named with the file
        let file = dir.path().join("placemap.toml");
        std::fs::write(&file, "[batch]\nmax_bach = 3\n").unwrap();
        let e = ServerConfig::load(Some(&file), |_| None)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("placemap.toml: batch.max_bach") && e.contains("max_batch"),
            "{e}"
        );
        // every variable's key is a documented key of the config: its row
        // in the reference names the variable
        let reference = reference();
        for (name, key, _) in ENV {
            let leaf = key.rsplit('.').next().unwrap();
            let row = reference
                .lines()
                .find(|l| l.starts_with(&format!("| `{leaf}` |")) && l.contains(name));
            assert!(row.is_some(), "{name} → {key} has no row in the reference");
        }
    }
}
