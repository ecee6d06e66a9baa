//! The shared store: the same records as [`super::sled`], in PostgreSQL,
//! for any number of server replicas over one database.
//!
//! Tables (`migrations/postgres/`): `maps`, `sessions` (with the keyframe
//! count and completion as columns, changed under the session row's lock
//! so that a racing add is counted or refused, as in sled's transaction),
//! `keyframes` (the small placed record an index rebuild reads), and
//! `payloads` (the bulk, `bytea`, with its digest beside it, in a table of
//! its own so that listings and rebuilds never touch it). A keyframe is
//! acknowledged once its transaction commits.
//!
//! **Following other replicas.** Every session completion, map creation
//! and deletion appends a row to `changes` in its own transaction, with a
//! seq taken from the single row of `change_head` under its row lock. That
//! lock makes seqs increase in *commit* order (a plain sequence does not:
//! a reader could see seq 6 commit before 5 and skip 5 forever), so "all
//! changes after the last one I applied" is exact. The same transaction
//! sends `NOTIFY placemap_changes` (delivered at commit): replicas wake at
//! once, and poll `change_head` every second all the same, so a missed
//! notification (a dropped LISTEN connection) costs at most that second.
//!
//! **Calls block.** The service's store calls run on the blocking pool
//! under the server's permits, as sled's do; this store drives
//! tokio-postgres on a small runtime of its own and blocks the caller on
//! the answer, so the trait stays one synchronous interface for both.
//!
//! **Losing the database** is [`Error::Unavailable`] (503 / UNAVAILABLE),
//! the pool reconnecting as calls come; the LISTEN connection retries with
//! backoff. Payloads already in the [`PayloadCache`] keep serving.

use std::future::Future;
use std::str::FromStr;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Condvar, Mutex};
use std::time::Duration;

use deadpool_postgres::{Manager, ManagerConfig, Pool, RecyclingMethod};
use rustls::pki_types::pem::PemObject;
use tokio_postgres::error::SqlState;

use super::cache::PayloadCache;
use super::records::{
    AnchorRecord, Frame, KeyframeRecord, LoopClosures, MapRecord, PlacedRecord, QueryLogEntry,
    Record, SessionRecord,
};
use super::{
    Change, ChangeKind, Claim, Store, StoreHealth, check_map_name, keyframe_value, now, placed_for,
    space,
};
use crate::digest::digest;
use crate::error::{Error, Result};

/// The schema steps, oldest first: `migrations/postgres/NNNN_name.sql`.
/// (`tests/it/conformance.rs` checks this list against the folder.)
pub const MIGRATIONS: &[(u32, &str, &str)] = &[
    (
        1,
        "initial",
        include_str!("../../migrations/postgres/0001_initial.sql"),
    ),
    (
        2,
        "anchoring",
        include_str!("../../migrations/postgres/0002_anchoring.sql"),
    ),
    (
        3,
        "compact_keyframes",
        include_str!("../../migrations/postgres/0003_compact_keyframes.sql"),
    ),
];

/// The advisory lock class under which a replica claims a session's
/// anchoring (the two-key form: this class, and the session id's low 32
/// bits; a collision only makes two sessions wait for each other).
const ANCHOR_LOCK_CLASS: i32 = 0x0A4C;

/// The schema this build writes.
pub fn pg_schema_version() -> u32 {
    MIGRATIONS.last().map_or(0, |m| m.0)
}

/// The advisory lock migrations run under ("placemap" in ASCII): two
/// replicas starting together on an empty database take turns.
const MIGRATION_LOCK: i64 = 0x706c_6163_656d_6170;

/// The advisory lock the payloads' re-encoding runs under (schema 3's
/// data step, [`PgStore::reencode`]): one replica re-encodes, the others
/// serve meanwhile, reading both encodings.
const REENCODE_LOCK: i64 = 0x706c_6163_656d_6134;

/// Payloads re-encoded a transaction: some 25 MB read and 3 written.
const REENCODE_BATCH: i64 = 50;

/// The channel session completions and map changes are announced on.
const CHANNEL: &str = "placemap_changes";

/// Queries the log keeps across all replicas (trimmed every 64th insert).
const QUERY_LOG_CAP: i64 = 10_000;

/// `[store]`: where the maps are kept.
#[derive(Debug, Clone, serde::Deserialize, serde::Serialize, utoipa::ToSchema)]
#[serde(default, deny_unknown_fields)]
pub struct StoreConfig {
    /// `postgres://USER[:PASSWORD]@HOST:PORT/DB[?sslmode=require]`: the
    /// shared store. Unset, the server keeps its maps in sled under
    /// `data`.
    pub url: Option<String>,
    /// A streaming read replica of that database, for lookups and payload
    /// reads (writes, and what must see them at once, go to `url`).
    pub read_url: Option<String>,
    /// Keyframe payloads kept in memory (MiB).
    pub cache_mib: u64,
    /// Connections to the database, per pool.
    pub pool_size: usize,
    /// Longest a call waits for a connection (ms) before it is answered
    /// 503: a lost database fails requests instead of queueing them.
    pub connect_timeout_ms: u64,
    /// A PEM file of CA certificates for TLS to the database, beside the
    /// system's roots (`sslmode=require` in the URL turns TLS on).
    #[schema(value_type = Option<String>)]
    pub ca_file: Option<std::path::PathBuf>,
    /// How long a starting server waits for the database to answer (s),
    /// retrying with backoff, before it gives up: a replica and its
    /// database started together (compose, a node restart) need not race.
    pub startup_wait_s: u64,
}

impl Default for StoreConfig {
    fn default() -> Self {
        StoreConfig {
            url: None,
            read_url: None,
            cache_mib: 512,
            pool_size: 16,
            connect_timeout_ms: 2_000,
            ca_file: None,
            startup_wait_s: 60,
        }
    }
}

/// A wake-up for [`Store::wait_for_change`]: bumped by each notification.
#[derive(Default)]
struct Wake {
    generation: Mutex<u64>,
    bell: Condvar,
}

impl Wake {
    fn ring(&self) {
        *self.generation.lock().unwrap_or_else(|e| e.into_inner()) += 1;
        self.bell.notify_all();
    }
}

pub struct PgStore {
    /// Taken on drop (a runtime must not be dropped inside another's
    /// async context).
    rt: Option<tokio::runtime::Runtime>,
    write: Pool,
    read: Option<Pool>,
    described: String,
    cache: PayloadCache,
    reachable: Arc<AtomicBool>,
    wake: Arc<Wake>,
    logged: AtomicU64,
}

/// A URL without its password, for logs and errors.
fn redacted(config: &tokio_postgres::Config) -> String {
    let host = config
        .get_hosts()
        .first()
        .map(|h| match h {
            tokio_postgres::config::Host::Tcp(h) => h.clone(),
            tokio_postgres::config::Host::Unix(p) => p.display().to_string(),
        })
        .unwrap_or_default();
    let port = config.get_ports().first().copied().unwrap_or(5432);
    format!(
        "postgres://{}@{host}:{port}/{}",
        config.get_user().unwrap_or(""),
        config.get_dbname().unwrap_or("")
    )
}

/// A database error as the API answers it: a lost or refusing database is
/// 503, a full disk 507, a taken name 409, the rest the store's own.
pub fn db_error(e: tokio_postgres::Error) -> Error {
    let Some(code) = e.code() else {
        // no SQLSTATE: the connection itself (refused, reset, closed, a
        // certificate not trusted), its cause chain kept
        let mut why = e.to_string();
        let mut source = std::error::Error::source(&e);
        while let Some(s) = source {
            why = format!("{why}: {s}");
            source = s.source();
        }
        return Error::Unavailable(format!("the database: {why}"));
    };
    let detail = e
        .as_db_error()
        .map_or_else(|| e.to_string(), |d| d.message().to_string());
    match code.code() {
        c if c.starts_with("08") || c.starts_with("57P") => {
            Error::Unavailable(format!("the database: {detail}"))
        }
        _ if *code == SqlState::UNIQUE_VIOLATION => Error::AlreadyExists(detail),
        _ if *code == SqlState::DISK_FULL || *code == SqlState::INSUFFICIENT_RESOURCES => {
            Error::StorageFull(format!("the database: {detail}"))
        }
        _ if *code == SqlState::TOO_MANY_CONNECTIONS => {
            Error::Unavailable(format!("the database: {detail}"))
        }
        _ => Error::Store(format!("the database: {detail} ({})", code.code())),
    }
}

fn pool_error(e: deadpool_postgres::PoolError) -> Error {
    match e {
        deadpool_postgres::PoolError::Backend(e) => db_error(e),
        e => Error::Unavailable(format!("the database: {e}")),
    }
}

fn tls(config: &StoreConfig) -> Result<tokio_postgres_rustls::MakeRustlsConnect> {
    let mut roots = rustls::RootCertStore::empty();
    for cert in rustls_native_certs::load_native_certs().certs {
        let _ = roots.add(cert);
    }
    if let Some(f) = &config.ca_file {
        let pem = std::fs::read(f).map_err(|e| Error::io(f, e))?;
        for cert in rustls::pki_types::CertificateDer::pem_slice_iter(&pem) {
            let cert = cert.map_err(|e| Error::malformed(f, "PEM", e.to_string()))?;
            roots
                .add(cert)
                .map_err(|e| Error::malformed(f, "PEM", e.to_string()))?;
        }
    }
    let tls = rustls::ClientConfig::builder_with_provider(crate::crypto::provider())
        .with_safe_default_protocol_versions()
        .map_err(|e| Error::Internal(format!("TLS to the database: {e}")))?
        .with_root_certificates(roots)
        .with_no_client_auth();
    Ok(tokio_postgres_rustls::MakeRustlsConnect::new(tls))
}

fn pg_config(url: &str, what: &str) -> Result<tokio_postgres::Config> {
    tokio_postgres::Config::from_str(url)
        .map_err(|e| Error::InvalidArgument(format!("{what} {url:?}: {e}")))
}

fn pool(
    config: &tokio_postgres::Config,
    store: &StoreConfig,
    tls: tokio_postgres_rustls::MakeRustlsConnect,
) -> Result<Pool> {
    let mut config = config.clone();
    let wait = Duration::from_millis(store.connect_timeout_ms.max(1));
    config.connect_timeout(wait);
    config.application_name("placemap");
    let manager = Manager::from_config(
        config,
        tls,
        ManagerConfig {
            recycling_method: RecyclingMethod::Fast,
        },
    );
    Pool::builder(manager)
        .max_size(store.pool_size.max(1))
        .runtime(deadpool_postgres::Runtime::Tokio1)
        .wait_timeout(Some(wait))
        .create_timeout(Some(wait))
        .build()
        .map_err(|e| Error::Internal(format!("the database pool: {e}")))
}

fn map_row(r: &tokio_postgres::Row) -> MapRecord {
    MapRecord {
        id: r.get::<_, i64>("id") as u64,
        name: r.get("name"),
        sensor: r.get("sensor"),
        params: r.get("params"),
        created: r.get("created"),
    }
}

fn session_row(r: &tokio_postgres::Row) -> Result<SessionRecord> {
    let anchor: Option<Vec<u8>> = r.get("anchor");
    Ok(SessionRecord {
        id: r.get::<_, i64>("id") as u64,
        map: r.get::<_, i64>("map") as u64,
        source: r.get("source"),
        created: r.get("created"),
        keyframes: r.get::<_, i64>("keyframes") as u64,
        complete: r.get("complete"),
        anchor: anchor.map(|a| AnchorRecord::decode(&a)).transpose()?,
    })
}

const SESSION_COLUMNS: &str = "map, id, source, created, keyframes, complete, anchor";

/// An add's statements, prepared once a connection (each is a round trip
/// fewer on every keyframe).
const COUNT_KEYFRAME: &str = "UPDATE sessions SET keyframes = keyframes + 1 \
     WHERE map = $1 AND id = $2 AND NOT complete \
     RETURNING map, id, source, created, keyframes, complete, anchor";
/// An odometry session's anchor record replaced (no row: a map-frame
/// session, or none).
const SET_ANCHOR: &str = "UPDATE sessions SET anchor = $3 \
     WHERE map = $1 AND id = $2 AND anchor IS NOT NULL \
     RETURNING map, id, source, created, keyframes, complete, anchor";
const INSERT_KEYFRAME: &str =
    "INSERT INTO keyframes (map, id, session, placed) VALUES ($1, $2, $3, $4)";
const INSERT_PAYLOAD: &str =
    "INSERT INTO payloads (map, id, digest, bytes) VALUES ($1, $2, $3, $4)";

/// Appends a change in the caller's transaction (see the module doc for
/// why the seq comes from a locked row).
async fn record_change(
    tx: &deadpool_postgres::Transaction<'_>,
    kind: &str,
    map: u64,
    name: &str,
    session: Option<u64>,
) -> std::result::Result<(), tokio_postgres::Error> {
    let seq: i64 = tx
        .query_one("UPDATE change_head SET seq = seq + 1 RETURNING seq", &[])
        .await?
        .get(0);
    tx.execute(
        "INSERT INTO changes (seq, kind, map, map_name, session, at) \
         VALUES ($1, $2, $3, $4, $5, extract(epoch FROM clock_timestamp()))",
        &[
            &seq,
            &kind,
            &(map as i64),
            &name,
            &session.map(|s| s as i64),
        ],
    )
    .await?;
    tx.execute("SELECT pg_notify($1, $2)", &[&CHANNEL, &seq.to_string()])
        .await?;
    Ok(())
}

/// Placed records rewritten in a transaction, each as `(id, record)`, in
/// one statement (an anchoring's poses, the index codes).
async fn put_placed(
    tx: &deadpool_postgres::Transaction<'_>,
    map: u64,
    records: &[(u64, PlacedRecord)],
) -> Result<()> {
    let ids: Vec<i64> = records.iter().map(|r| r.0 as i64).collect();
    let placed = (records.iter().map(|r| r.1.encode())).collect::<Result<Vec<_>>>()?;
    tx.execute(
        "UPDATE keyframes k SET placed = u.placed \
         FROM unnest($2::bigint[], $3::bytea[]) AS u(id, placed) \
         WHERE k.map = $1 AND k.id = u.id",
        &[&(map as i64), &ids, &placed],
    )
    .await
    .map_err(db_error)?;
    Ok(())
}

/// The placed records of rows (`id`, `placed`), by id.
fn placed_by_id(
    rows: &[tokio_postgres::Row],
) -> Result<std::collections::HashMap<u64, PlacedRecord>> {
    let mut by_id = std::collections::HashMap::with_capacity(rows.len());
    for r in rows {
        by_id.insert(r.get::<_, i64>(0) as u64, PlacedRecord::decode(r.get(1))?);
    }
    Ok(by_id)
}

/// Brings the database's schema up to this build's, in one transaction
/// under [`MIGRATION_LOCK`]; refuses a newer one.
async fn migrate(client: &mut deadpool_postgres::Object, described: &str) -> Result<()> {
    let tx = client.transaction().await.map_err(db_error)?;
    tx.execute("SELECT pg_advisory_xact_lock($1)", &[&MIGRATION_LOCK])
        .await
        .map_err(db_error)?;
    tx.batch_execute(
        "CREATE TABLE IF NOT EXISTS placemap_schema (
             version integer PRIMARY KEY,
             name text NOT NULL,
             applied_at timestamptz NOT NULL DEFAULT now())",
    )
    .await
    .map_err(db_error)?;
    let found: i32 = tx
        .query_one("SELECT coalesce(max(version), 0) FROM placemap_schema", &[])
        .await
        .map_err(db_error)?
        .get(0);
    let found = found as u32;
    if found > pg_schema_version() {
        return Err(Error::SchemaTooNew {
            store: described.to_string(),
            found,
            supported: pg_schema_version(),
        });
    }
    for &(step, name, sql) in MIGRATIONS {
        if step <= found {
            continue;
        }
        tracing::info!(step, name, "migrating the database");
        tx.batch_execute(sql)
            .await
            .map_err(|e| Error::Store(format!("migration {step} ({name}): {}", db_error(e))))?;
        tx.execute(
            "INSERT INTO placemap_schema (version, name) VALUES ($1, $2)",
            &[&(step as i32), &name],
        )
        .await
        .map_err(db_error)?;
    }
    tx.commit().await.map_err(db_error)
}

/// Keeps one connection LISTENing, ringing `wake` at each notification
/// and at each reconnect (what was missed meanwhile is in the feed),
/// backing off from 0.25 s to 8 s while the database is away.
async fn listen(
    config: tokio_postgres::Config,
    tls: tokio_postgres_rustls::MakeRustlsConnect,
    wake: Arc<Wake>,
) {
    use futures_util::StreamExt;
    let mut backoff = Duration::from_millis(250);
    loop {
        match config.connect(tls.clone()).await {
            Ok((client, mut connection)) => {
                let mut messages =
                    futures_util::stream::poll_fn(move |cx| connection.poll_message(cx));
                let listening = async {
                    client.batch_execute(&format!("LISTEN {CHANNEL}")).await?;
                    Ok::<_, tokio_postgres::Error>(())
                };
                // the connection must be polled for LISTEN to be answered
                let mut listening = std::pin::pin!(listening);
                let ok = loop {
                    tokio::select! {
                        r = &mut listening => break r.is_ok(),
                        m = messages.next() => if m.is_none() { break false },
                    }
                };
                if ok {
                    backoff = Duration::from_millis(250);
                    wake.ring();
                    while let Some(m) = messages.next().await {
                        match m {
                            Ok(tokio_postgres::AsyncMessage::Notification(_)) => wake.ring(),
                            Ok(_) => {}
                            Err(e) => {
                                tracing::warn!(error = %db_error(e), "the LISTEN connection failed");
                                break;
                            }
                        }
                    }
                }
            }
            Err(e) => tracing::debug!(error = %e, "LISTEN: the database does not answer"),
        }
        tokio::time::sleep(backoff).await;
        backoff = (backoff * 2).min(Duration::from_secs(8));
    }
}

/// A claim held by a connection of its own (see
/// [`Store::claim_anchoring`]).
struct PgClaim(#[allow(dead_code)] deadpool_postgres::ClientWrapper);

impl Claim for PgClaim {}

impl PgStore {
    /// Why an anchor update matched no row: no such session, or one in
    /// the map frame.
    async fn why_no_anchor(
        &self,
        c: &impl deadpool_postgres::GenericClient,
        map: u64,
        id: u64,
    ) -> Error {
        match c
            .query_opt(
                "SELECT 1 FROM sessions WHERE map = $1 AND id = $2",
                &[&(map as i64), &(id as i64)],
            )
            .await
        {
            Ok(Some(_)) => Error::Conflict(format!(
                "session {id} is in the map frame: it has no anchoring"
            )),
            Ok(None) => Error::NotFound(format!("session {id}")),
            Err(e) => db_error(e),
        }
    }

    /// Re-encodes every payload written before the compact encoding
    /// (record version 4), and moves each placed record's digest with it:
    /// schema 3's data step, which SQL cannot do. A batch a transaction,
    /// with the cursor in `reencode`, so a replica killed meanwhile loses
    /// nothing and the next start resumes at the first batch not
    /// committed. Runs at start-up on the replica that takes
    /// [`REENCODE_LOCK`] (it is ready once done); one that finds the lock
    /// taken starts at once. Returns how many payloads it re-encoded.
    pub fn reencode(&self) -> Result<u64> {
        self.run(async {
            let mut c = self.write.get().await.map_err(pool_error)?;
            let done: bool = c
                .query_one("SELECT done FROM reencode", &[])
                .await
                .map_err(db_error)?
                .get(0);
            if done {
                return Ok(0);
            }
            let locked: bool = c
                .query_one("SELECT pg_try_advisory_lock($1)", &[&REENCODE_LOCK])
                .await
                .map_err(db_error)?
                .get(0);
            if !locked {
                tracing::info!("another replica is re-encoding the payloads");
                return Ok(0);
            }
            let result = self.reencode_locked(&mut c).await;
            // a failed unlock goes with the connection
            let _ = c
                .execute("SELECT pg_advisory_unlock($1)", &[&REENCODE_LOCK])
                .await;
            result
        })
    }

    async fn reencode_locked(&self, c: &mut deadpool_postgres::Object) -> Result<u64> {
        let total: i64 = c
            .query_one("SELECT count(*) FROM payloads", &[])
            .await
            .map_err(db_error)?
            .get(0);
        let mut progress = super::Reencoding::new(total as u64);
        let mut moved = 0;
        loop {
            let tx = c.transaction().await.map_err(db_error)?;
            let cursor = tx
                .query_one("SELECT map, id, done FROM reencode FOR UPDATE", &[])
                .await
                .map_err(db_error)?;
            let (map, id, done): (i64, i64, bool) = (cursor.get(0), cursor.get(1), cursor.get(2));
            if done {
                break;
            }
            let rows = tx
                .query(
                    "SELECT map, id, digest, bytes FROM payloads WHERE (map, id) > ($1, $2) \
                     ORDER BY map, id LIMIT $3",
                    &[&map, &id, &REENCODE_BATCH],
                )
                .await
                .map_err(db_error)?;
            let Some(last) = rows.last() else {
                tx.execute("UPDATE reencode SET done = true", &[])
                    .await
                    .map_err(db_error)?;
                tx.commit().await.map_err(db_error)?;
                break;
            };
            let last: (i64, i64) = (last.get(0), last.get(1));
            let mut touched = Vec::new();
            for row in &rows {
                let (m, i, old_digest, bytes): (i64, i64, String, Vec<u8>) =
                    (row.get(0), row.get(1), row.get(2), row.get(3));
                let value = match super::reencoded(&bytes) {
                    Ok(Some(value)) => value,
                    Ok(None) => continue,
                    Err(e) => {
                        // it stays as it is: reads and `verify` report it
                        tracing::warn!(map = m, id = i, error = %e, "a payload that cannot be re-encoded");
                        continue;
                    }
                };
                let new_digest = digest(&value);
                tx.execute(
                    "UPDATE payloads SET bytes = $3, digest = $4 WHERE map = $1 AND id = $2",
                    &[&m, &i, &value, &new_digest],
                )
                .await
                .map_err(db_error)?;
                let placed = tx
                    .query_opt(
                        "SELECT placed FROM keyframes WHERE map = $1 AND id = $2 FOR UPDATE",
                        &[&m, &i],
                    )
                    .await
                    .map_err(db_error)?;
                if let Some(placed) = placed {
                    let mut p = PlacedRecord::decode(placed.get(0))?;
                    if super::move_digest(&mut p, &new_digest, Some(&old_digest)) {
                        moved += 1;
                        tx.execute(
                            "UPDATE keyframes SET placed = $3 WHERE map = $1 AND id = $2",
                            &[&m, &i, &p.encode()?],
                        )
                        .await
                        .map_err(db_error)?;
                    }
                }
                touched.push((m as u64, i as u64));
            }
            tx.execute("UPDATE reencode SET map = $1, id = $2", &[&last.0, &last.1])
                .await
                .map_err(db_error)?;
            tx.commit().await.map_err(db_error)?;
            // this replica's cached copies are the old bytes
            for (m, i) in &touched {
                self.cache.forget(*m, *i);
            }
            progress.add(rows.len() as u64, touched.len() as u64);
        }
        progress.finish(moved);
        Ok(progress.encoded)
    }

    /// Connects, migrates (or refuses a newer schema), and starts the
    /// LISTEN connection. Fails when the database does not answer: a
    /// replica that cannot reach it at start has nothing to serve.
    pub fn open(config: &StoreConfig) -> Result<PgStore> {
        let url = config
            .url
            .as_deref()
            .ok_or_else(|| Error::InvalidArgument("store.url is not set".into()))?;
        let write_config = pg_config(url, "store.url")?;
        let read_config = config
            .read_url
            .as_deref()
            .map(|u| pg_config(u, "store.read_url"))
            .transpose()?;
        let described = redacted(&write_config);
        let rt = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(2)
            .thread_name("placemap-pg")
            .enable_all()
            .build()
            .map_err(|e| Error::Internal(format!("the database runtime: {e}")))?;
        let tls = tls(config)?;
        let (write, read) = {
            let _g = rt.enter();
            let read = read_config
                .as_ref()
                .map(|c| pool(c, config, tls.clone()))
                .transpose()?;
            (pool(&write_config, config, tls.clone())?, read)
        };
        let wake = Arc::new(Wake::default());
        let store = PgStore {
            write,
            read,
            cache: PayloadCache::new(config.cache_mib << 20),
            reachable: Arc::new(AtomicBool::new(false)),
            wake: wake.clone(),
            logged: AtomicU64::new(0),
            described,
            rt: Some(rt),
        };
        let deadline = std::time::Instant::now() + Duration::from_secs(config.startup_wait_s);
        let mut backoff = Duration::from_millis(250);
        loop {
            let migrated = store.run(async {
                let mut client = store.write.get().await.map_err(pool_error)?;
                migrate(&mut client, &store.described).await
            });
            match migrated {
                Err(Error::Unavailable(why)) if std::time::Instant::now() < deadline => {
                    tracing::warn!(store = %store.described, %why, "waiting for the database");
                    std::thread::sleep(backoff);
                    backoff = (backoff * 2).min(Duration::from_secs(8));
                }
                other => break other?,
            }
        }
        store.rt().spawn(listen(write_config, tls, wake));
        store.reencode()?;
        tracing::info!(store = %store.described, schema = pg_schema_version(), "database ready");
        Ok(store)
    }

    fn rt(&self) -> &tokio::runtime::Runtime {
        self.rt.as_ref().expect("the runtime lives until drop")
    }

    /// Runs `f` to completion on this store's runtime, from any thread
    /// (the service's blocking pool, a test, a CLI), and notes whether the
    /// database answered.
    fn run<T>(&self, f: impl Future<Output = Result<T>>) -> Result<T> {
        let handle = self.rt().handle();
        // the service calls the store off the runtime (the blocking pool,
        // the batcher's threads), where blocking on our runtime is what
        // tokio documents; should a call ever come from one of a
        // multi-threaded runtime's workers, that worker first hands its
        // other tasks over (an id reserved on the runtime once stalled an
        // upload stream for good)
        let on_worker = tokio::runtime::Handle::try_current()
            .is_ok_and(|h| h.runtime_flavor() == tokio::runtime::RuntimeFlavor::MultiThread);
        let out = if on_worker {
            tokio::task::block_in_place(|| handle.block_on(f))
        } else {
            handle.block_on(f)
        };
        match &out {
            Err(Error::Unavailable(_)) => self.reachable.store(false, Ordering::Relaxed),
            _ => self.reachable.store(true, Ordering::Relaxed),
        }
        out
    }

    /// Rows of `sql` from the read replica, when there is one and it
    /// answers; else from the primary. A replica that fails (down, or not
    /// yet replaying the primary's schema: "relation does not exist") costs
    /// the primary some reads, not errors; with `again_if_empty`, so does
    /// one that has no row yet (it lags the write).
    async fn read_rows(
        &self,
        sql: &str,
        params: &[&(dyn tokio_postgres::types::ToSql + Sync)],
        again_if_empty: bool,
    ) -> Result<Vec<tokio_postgres::Row>> {
        if let Some(read) = &self.read {
            let on_replica = async {
                let c = read.get().await.map_err(pool_error)?;
                let st = c.prepare_cached(sql).await.map_err(db_error)?;
                c.query(&st, params).await.map_err(db_error)
            };
            match on_replica.await {
                Ok(rows) if !(rows.is_empty() && again_if_empty) => return Ok(rows),
                Ok(_) => {}
                Err(e) => {
                    tracing::debug!(error = %e, "the read replica failed: reading from the primary")
                }
            }
        }
        let c = self.write.get().await.map_err(pool_error)?;
        let st = c.prepare_cached(sql).await.map_err(db_error)?;
        c.query(&st, params).await.map_err(db_error)
    }

    /// One column of one row by (map, id), as [`PgStore::read_rows`] reads.
    async fn read_one<T: tokio_postgres::types::FromSqlOwned>(
        &self,
        sql: &str,
        map: u64,
        id: u64,
    ) -> Result<Option<T>> {
        let rows = self
            .read_rows(sql, &[&(map as i64), &(id as i64)], true)
            .await?;
        Ok(rows.first().map(|r| r.get(0)))
    }
}

impl Drop for PgStore {
    fn drop(&mut self) {
        if let Some(rt) = self.rt.take() {
            rt.shutdown_background();
        }
    }
}

impl Store for PgStore {
    fn describe(&self) -> String {
        self.described.clone()
    }

    /// Every write is durable at its commit.
    fn flush(&self) -> Result<()> {
        Ok(())
    }

    fn create_map(&self, name: &str, sensor: &str, params: &str) -> Result<MapRecord> {
        check_map_name(name)?;
        self.run(async {
            let mut c = self.write.get().await.map_err(pool_error)?;
            let tx = c.transaction().await.map_err(db_error)?;
            let row = tx
                .query_opt(
                    "INSERT INTO maps (id, name, sensor, params, created) \
                     VALUES (nextval('placemap_ids'), $1, $2, $3, $4) \
                     ON CONFLICT (name) DO NOTHING RETURNING *",
                    &[&name, &sensor, &params, &now()],
                )
                .await
                .map_err(db_error)?
                .ok_or_else(|| Error::AlreadyExists(format!("map {name:?}")))?;
            let rec = map_row(&row);
            record_change(&tx, "map_created", rec.id, name, None)
                .await
                .map_err(db_error)?;
            tx.commit().await.map_err(db_error)?;
            Ok(rec)
        })
    }

    fn map(&self, name: &str) -> Result<MapRecord> {
        self.run(async {
            let c = self.write.get().await.map_err(pool_error)?;
            c.query_opt("SELECT * FROM maps WHERE name = $1", &[&name])
                .await
                .map_err(db_error)?
                .map(|r| map_row(&r))
                .ok_or_else(|| Error::NotFound(format!("map {name:?}")))
        })
    }

    fn maps(&self) -> Result<Vec<MapRecord>> {
        self.run(async {
            let c = self.write.get().await.map_err(pool_error)?;
            Ok(c.query("SELECT * FROM maps ORDER BY name", &[])
                .await
                .map_err(db_error)?
                .iter()
                .map(map_row)
                .collect())
        })
    }

    fn delete_map(&self, name: &str) -> Result<MapRecord> {
        let rec = self.run(async {
            let mut c = self.write.get().await.map_err(pool_error)?;
            let tx = c.transaction().await.map_err(db_error)?;
            let row = tx
                .query_opt("DELETE FROM maps WHERE name = $1 RETURNING *", &[&name])
                .await
                .map_err(db_error)?
                .ok_or_else(|| Error::NotFound(format!("map {name:?}")))?;
            let rec = map_row(&row);
            record_change(&tx, "map_deleted", rec.id, name, None)
                .await
                .map_err(db_error)?;
            tx.commit().await.map_err(db_error)?;
            Ok(rec)
        })?;
        self.cache.evict_map(rec.id);
        Ok(rec)
    }

    fn create_session(&self, map: u64, source: &str, frame: Frame) -> Result<SessionRecord> {
        let anchor = (frame == Frame::Odometry)
            .then(|| AnchorRecord::pending().encode())
            .transpose()?;
        self.run(async {
            let c = self.write.get().await.map_err(pool_error)?;
            let row = c
                .query_one(
                    &format!(
                        "INSERT INTO sessions (map, id, source, created, anchor) \
                         VALUES ($1, nextval('placemap_ids'), $2, $3, $4) RETURNING {SESSION_COLUMNS}"
                    ),
                    &[&(map as i64), &source, &now(), &anchor],
                )
                .await
                .map_err(|e| match e.code() {
                    Some(&SqlState::FOREIGN_KEY_VIOLATION) => Error::NotFound(format!("map {map}")),
                    _ => db_error(e),
                })?;
            session_row(&row)
        })
    }

    fn session(&self, map: u64, id: u64) -> Result<SessionRecord> {
        self.run(async {
            let c = self.write.get().await.map_err(pool_error)?;
            c.query_opt(
                &format!("SELECT {SESSION_COLUMNS} FROM sessions WHERE map = $1 AND id = $2"),
                &[&(map as i64), &(id as i64)],
            )
            .await
            .map_err(db_error)?
            .map(|r| session_row(&r))
            .ok_or_else(|| Error::NotFound(format!("session {id}")))?
        })
    }

    fn sessions(&self, map: u64) -> Result<Vec<SessionRecord>> {
        self.run(async {
            let c = self.write.get().await.map_err(pool_error)?;
            c.query(
                &format!("SELECT {SESSION_COLUMNS} FROM sessions WHERE map = $1 ORDER BY id"),
                &[&(map as i64)],
            )
            .await
            .map_err(db_error)?
            .iter()
            .map(session_row)
            .collect()
        })
    }

    fn next_id(&self) -> Result<u64> {
        self.run(async {
            let c = self.write.get().await.map_err(pool_error)?;
            let st = c
                .prepare_cached("SELECT nextval('placemap_ids')")
                .await
                .map_err(db_error)?;
            let id: i64 = c.query_one(&st, &[]).await.map_err(db_error)?.get(0);
            Ok(id as u64)
        })
    }

    fn add_keyframe(&self, kf: &KeyframeRecord) -> Result<(SessionRecord, String)> {
        let value = keyframe_value(kf)?;
        let stored = digest(&value);
        let (map, session, id) = (kf.map as i64, kf.session as i64, kf.id as i64);
        let s = self.run(async {
            let mut c = self.write.get().await.map_err(pool_error)?;
            let tx = c.transaction().await.map_err(db_error)?;
            // counted under the session row's lock, as complete_session
            // takes it: a racing completion lands before (no row: refused)
            // or waits for this commit
            let count = tx.prepare_cached(COUNT_KEYFRAME).await.map_err(db_error)?;
            let Some(row) = tx
                .query_opt(&count, &[&map, &session])
                .await
                .map_err(db_error)?
            else {
                let known = tx
                    .query_opt(
                        "SELECT 1 FROM sessions WHERE map = $1 AND id = $2",
                        &[&map, &session],
                    )
                    .await
                    .map_err(db_error)?;
                return Err(match known {
                    Some(_) => Error::InvalidArgument(format!(
                        "session {session} is complete: start a new one"
                    )),
                    None => Error::NotFound(format!("session {session}")),
                });
            };
            let s = session_row(&row)?;
            let placed = placed_for(kf, &s, Some(stored.clone())).encode()?;
            let st = tx.prepare_cached(INSERT_KEYFRAME).await.map_err(db_error)?;
            tx.execute(&st, &[&map, &id, &session, &placed])
                .await
                .map_err(db_error)?;
            let st = tx.prepare_cached(INSERT_PAYLOAD).await.map_err(db_error)?;
            tx.execute(&st, &[&map, &id, &stored, &value])
                .await
                .map_err(db_error)?;
            tx.commit().await.map_err(db_error)?;
            Ok(s)
        })?;
        Ok((s, stored))
    }

    fn complete_session(&self, map: u64, id: u64) -> Result<SessionRecord> {
        self.run(async {
            let mut c = self.write.get().await.map_err(pool_error)?;
            let tx = c.transaction().await.map_err(db_error)?;
            let row = tx
                .query_opt(
                    &format!(
                        "UPDATE sessions SET complete = true WHERE map = $1 AND id = $2 \
                         RETURNING {SESSION_COLUMNS}"
                    ),
                    &[&(map as i64), &(id as i64)],
                )
                .await
                .map_err(db_error)?
                .ok_or_else(|| Error::NotFound(format!("session {id}")))?;
            let name: String = tx
                .query_one("SELECT name FROM maps WHERE id = $1", &[&(map as i64)])
                .await
                .map_err(db_error)?
                .get(0);
            record_change(&tx, "session_completed", map, &name, Some(id))
                .await
                .map_err(db_error)?;
            tx.commit().await.map_err(db_error)?;
            session_row(&row)
        })
    }

    fn set_anchor(&self, map: u64, id: u64, anchor: &AnchorRecord) -> Result<SessionRecord> {
        let value = anchor.encode()?;
        self.run(async {
            let c = self.write.get().await.map_err(pool_error)?;
            let row = c
                .query_opt(SET_ANCHOR, &[&(map as i64), &(id as i64), &value])
                .await
                .map_err(db_error)?;
            match row {
                Some(r) => session_row(&r),
                None => Err(self.why_no_anchor(&c, map, id).await),
            }
        })
    }

    fn finish_anchor(
        &self,
        map: u64,
        id: u64,
        anchor: &AnchorRecord,
        poses: &[(u64, [f64; 12])],
        closures: &LoopClosures,
    ) -> Result<SessionRecord> {
        let value = anchor.encode()?;
        let closures = closures.encode()?;
        let anchored = anchor.state == super::AnchorState::Anchored;
        self.run(async {
            let mut c = self.write.get().await.map_err(pool_error)?;
            let tx = c.transaction().await.map_err(db_error)?;
            let row = tx
                .query_opt(SET_ANCHOR, &[&(map as i64), &(id as i64), &value])
                .await
                .map_err(db_error)?;
            let Some(row) = row else {
                return Err(self.why_no_anchor(&tx, map, id).await);
            };
            // the placed records, read and rewritten under this transaction
            let ids: Vec<i64> = poses.iter().map(|p| p.0 as i64).collect();
            let rows = tx
                .query(
                    "SELECT id, placed FROM keyframes WHERE map = $1 AND session = $2 \
                     AND id = ANY($3) FOR UPDATE",
                    &[&(map as i64), &(id as i64), &ids],
                )
                .await
                .map_err(db_error)?;
            let mut by_id = placed_by_id(&rows)?;
            let mut changed = Vec::with_capacity(poses.len());
            for &(kf, pose) in poses {
                let mut p = by_id.remove(&kf).ok_or_else(|| {
                    Error::Internal(format!("keyframe {kf} is not of session {id}"))
                })?;
                p.anchor_at(pose);
                changed.push((kf, p));
            }
            put_placed(&tx, map, &changed).await?;
            tx.execute(
                "INSERT INTO loop_closures (map, session, closures) VALUES ($1, $2, $3) \
                 ON CONFLICT (map, session) DO UPDATE SET closures = excluded.closures",
                &[&(map as i64), &(id as i64), &closures],
            )
            .await
            .map_err(db_error)?;
            if anchored {
                let name: String = tx
                    .query_one("SELECT name FROM maps WHERE id = $1", &[&(map as i64)])
                    .await
                    .map_err(db_error)?
                    .get(0);
                record_change(&tx, "session_anchored", map, &name, Some(id))
                    .await
                    .map_err(db_error)?;
            }
            tx.commit().await.map_err(db_error)?;
            session_row(&row)
        })
    }

    fn loop_closures(&self, map: u64, session: u64) -> Result<LoopClosures> {
        self.run(async {
            let c = self.write.get().await.map_err(pool_error)?;
            let row = c
                .query_opt(
                    "SELECT closures FROM loop_closures WHERE map = $1 AND session = $2",
                    &[&(map as i64), &(session as i64)],
                )
                .await
                .map_err(db_error)?;
            match row {
                Some(r) => LoopClosures::decode(r.get(0)),
                None => Ok(LoopClosures(Vec::new())),
            }
        })
    }

    /// A session advisory lock on a connection of its own, taken out of
    /// the pool: the claim lives as long as that connection, so a replica
    /// that dies (or loses the database) frees it, and another replica's
    /// worker takes the session over.
    fn claim_anchoring(&self, session: u64) -> Result<Option<Box<dyn Claim>>> {
        self.run(async {
            let c = self.write.get().await.map_err(pool_error)?;
            let got: bool = c
                .query_one(
                    "SELECT pg_try_advisory_lock($1, $2)",
                    &[&ANCHOR_LOCK_CLASS, &(session as u32 as i32)],
                )
                .await
                .map_err(db_error)?
                .get(0);
            if !got {
                return Ok(None);
            }
            // detached from the pool: dropping it closes the connection,
            // and PostgreSQL releases the lock with it
            let client = deadpool_postgres::Object::take(c);
            Ok(Some(Box::new(PgClaim(client)) as Box<dyn Claim>))
        })
    }

    /// From the cache, else the read replica, else (not there yet: the
    /// replica lags) the primary.
    fn keyframe_bytes(&self, map: u64, id: u64) -> Result<Arc<Vec<u8>>> {
        if let Some(b) = self.cache.get(map, id) {
            return Ok(b);
        }
        let bytes: Vec<u8> = self.run(async {
            self.read_one(
                "SELECT bytes FROM payloads WHERE map = $1 AND id = $2",
                map,
                id,
            )
            .await?
            .ok_or_else(|| Error::NotFound(format!("keyframe {id}")))
        })?;
        let bytes = Arc::new(bytes);
        self.cache.put(map, id, bytes.clone());
        Ok(bytes)
    }

    fn put_index_codes(&self, map: u64, codes: &[(u64, super::IndexCode)]) -> Result<()> {
        self.run(async {
            let mut c = self.write.get().await.map_err(pool_error)?;
            let tx = c.transaction().await.map_err(db_error)?;
            let ids: Vec<i64> = codes.iter().map(|c| c.0 as i64).collect();
            let rows = tx
                .query(
                    "SELECT id, placed FROM keyframes WHERE map = $1 AND id = ANY($2) FOR UPDATE",
                    &[&(map as i64), &ids],
                )
                .await
                .map_err(db_error)?;
            let mut by_id = placed_by_id(&rows)?;
            let mut changed = Vec::with_capacity(codes.len());
            for (id, code) in codes {
                let Some(mut p) = by_id.remove(id) else {
                    continue;
                };
                p.keep_code(code.clone());
                changed.push((*id, p));
            }
            put_placed(&tx, map, &changed).await?;
            tx.commit().await.map_err(db_error)
        })
    }

    fn placed(&self, map: u64) -> Result<Vec<PlacedRecord>> {
        self.run(async {
            let c = self.write.get().await.map_err(pool_error)?;
            c.query(
                "SELECT placed FROM keyframes WHERE map = $1 ORDER BY id",
                &[&(map as i64)],
            )
            .await
            .map_err(db_error)?
            .iter()
            .map(|r| PlacedRecord::decode(r.get(0)))
            .collect()
        })
    }

    fn placed_one(&self, map: u64, id: u64) -> Result<PlacedRecord> {
        self.run(async {
            let placed: Vec<u8> = self
                .read_one(
                    "SELECT placed FROM keyframes WHERE map = $1 AND id = $2",
                    map,
                    id,
                )
                .await?
                .ok_or_else(|| Error::NotFound(format!("keyframe {id}")))?;
            PlacedRecord::decode(&placed)
        })
    }

    fn session_keyframes(&self, map: u64, session: u64) -> Result<Vec<u64>> {
        self.run(async {
            let c = self.write.get().await.map_err(pool_error)?;
            Ok(c.query(
                "SELECT id FROM keyframes WHERE map = $1 AND session = $2 ORDER BY id",
                &[&(map as i64), &(session as i64)],
            )
            .await
            .map_err(db_error)?
            .iter()
            .map(|r| r.get::<_, i64>(0) as u64)
            .collect())
        })
    }

    fn session_placed(&self, map: u64, session: u64) -> Result<Vec<PlacedRecord>> {
        self.run(async {
            let c = self.write.get().await.map_err(pool_error)?;
            c.query(
                "SELECT placed FROM keyframes WHERE map = $1 AND session = $2 ORDER BY id",
                &[&(map as i64), &(session as i64)],
            )
            .await
            .map_err(db_error)?
            .iter()
            .map(|r| PlacedRecord::decode(r.get(0)))
            .collect()
        })
    }

    fn log_query(&self, mut entry: QueryLogEntry) -> Result<u64> {
        entry.seq = 0;
        let trim = self.logged.fetch_add(1, Ordering::Relaxed) % 64 == 63;
        self.run(async {
            let c = self.write.get().await.map_err(pool_error)?;
            // the seq is the row's, given by the insert (the entry's own
            // is read back from the column)
            let st = c
                .prepare_cached(
                    "INSERT INTO query_log (seq, entry) \
                     VALUES (nextval('placemap_ids'), $1) RETURNING seq",
                )
                .await
                .map_err(db_error)?;
            let seq: i64 = c
                .query_one(&st, &[&entry.encode()?])
                .await
                .map_err(db_error)?
                .get(0);
            entry.seq = seq as u64;
            if trim {
                c.execute(
                    "DELETE FROM query_log WHERE seq < (SELECT min(seq) FROM \
                     (SELECT seq FROM query_log ORDER BY seq DESC LIMIT $1) newest)",
                    &[&QUERY_LOG_CAP],
                )
                .await
                .map_err(db_error)?;
            }
            Ok(entry.seq)
        })
    }

    fn queries(&self, before: Option<u64>, limit: usize) -> Result<Vec<QueryLogEntry>> {
        let before = before.map_or(i64::MAX, |b| b.min(i64::MAX as u64) as i64);
        self.run(async {
            self.read_rows(
                "SELECT seq, entry FROM query_log WHERE seq < $1 ORDER BY seq DESC LIMIT $2",
                &[&before, &(limit as i64)],
                false,
            )
            .await?
            .iter()
            .map(|r| {
                let mut e = QueryLogEntry::decode(r.get(1))?;
                e.seq = r.get::<_, i64>(0) as u64;
                Ok(e)
            })
            .collect()
        })
    }

    fn space(&self) -> Option<space::SpaceState> {
        None
    }

    fn health(&self) -> StoreHealth {
        let s = self.write.status();
        let (cache_bytes, cache_capacity_bytes, cache_hits, cache_misses) = self.cache.stats();
        StoreHealth {
            backend: "postgres",
            reachable: self.reachable.load(Ordering::Relaxed),
            pool_size: s.size,
            pool_available: s.available,
            pool_waiting: s.waiting,
            cache_bytes,
            cache_capacity_bytes,
            cache_hits,
            cache_misses,
        }
    }

    fn shared(&self) -> bool {
        true
    }

    fn change_head(&self) -> Result<u64> {
        self.run(async {
            let c = self.write.get().await.map_err(pool_error)?;
            let seq: i64 = c
                .query_one("SELECT seq FROM change_head", &[])
                .await
                .map_err(db_error)?
                .get(0);
            Ok(seq as u64)
        })
    }

    fn changes_after(&self, seq: u64, limit: usize) -> Result<Vec<Change>> {
        self.run(async {
            let c = self.write.get().await.map_err(pool_error)?;
            // every replica asks each second
            let st = c
                .prepare_cached(
                    "SELECT seq, kind, map, map_name, session, at FROM changes \
                     WHERE seq > $1 ORDER BY seq LIMIT $2",
                )
                .await
                .map_err(db_error)?;
            let rows = c
                .query(&st, &[&(seq as i64), &(limit as i64)])
                .await
                .map_err(db_error)?;
            rows.iter()
                .map(|r| {
                    let kind: &str = r.get("kind");
                    let session: Option<i64> = r.get("session");
                    let kind = match (kind, session) {
                        ("map_created", _) => ChangeKind::MapCreated,
                        ("map_deleted", _) => ChangeKind::MapDeleted,
                        ("session_completed", Some(s)) => ChangeKind::SessionCompleted(s as u64),
                        ("session_anchored", Some(s)) => ChangeKind::SessionAnchored(s as u64),
                        (k, _) => {
                            return Err(Error::Store(format!(
                                "a change of a kind this build does not know: {k:?}"
                            )));
                        }
                    };
                    Ok(Change {
                        seq: r.get::<_, i64>("seq") as u64,
                        map: r.get::<_, i64>("map") as u64,
                        map_name: r.get("map_name"),
                        kind,
                        at: r.get("at"),
                    })
                })
                .collect()
        })
    }

    fn wait_for_change(&self, timeout: Duration) {
        let g = self
            .wake
            .generation
            .lock()
            .unwrap_or_else(|e| e.into_inner());
        let seen = *g;
        let _ = self
            .wake
            .bell
            .wait_timeout_while(g, timeout, |g| *g == seen);
    }

    fn evict_map(&self, map: u64) {
        self.cache.evict_map(map);
    }
}
