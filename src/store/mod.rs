//! The map store: maps, sessions, keyframes and a bounded query log, behind
//! one trait with two backends.
//!
//! - [`sled`] ([`SledStore`]): embedded, one process, the default
//!   (`--data DIR`). Nothing to run beside the server.
//! - [`postgres`] ([`PgStore`]): any number of server replicas over one
//!   PostgreSQL database (`--store postgres://…`), each holding the
//!   indexes of the maps it serves in memory and following the others'
//!   writes through the [`Change`] feed.
//!
//! Both keep the same promises, which `tests/it/conformance.rs` checks on
//! each: a keyframe is acknowledged only once its transaction is durable;
//! a session's keyframes, its count and its completion change in one
//! transaction, so a racing add is either counted or refused; a payload's
//! digest is hashed from the bytes written and stored beside them; ids
//! grow, so listings page by id; a full disk or a lost database is a
//! typed error (507 / 503), never a hang.
//!
//! The store holds data and knows no algorithm: it never decodes a
//! descriptor or matches a point. It does choose how a keyframe's arrays
//! are kept ([`compact`]: grids, orders and zstd, no pipeline stage), and
//! gives back exactly what that encoding keeps, on both backends alike.

pub mod blobs;
pub mod cache;
pub mod compact;
pub mod postgres;
pub mod records;
pub mod sled;
pub mod space;

pub use self::postgres::{PgStore, StoreConfig};
pub use self::sled::{DEFAULT_CACHE, SledStore, payloads_dir, schema_version};
pub use records::{
    AnchorRecord, AnchorState, Frame, IndexCode, KeyframeMeta, KeyframeRecord, LoopClosureRecord,
    LoopClosures, MapRecord, PlacedRecord, QueryLogEntry, Record, SessionRecord,
};

pub(crate) use self::sled::POINTER_LEN;

use crate::digest::digest;
use crate::error::{Error, Result};

/// Unix seconds.
pub fn now() -> f64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0.0, |d| d.as_secs_f64())
}

/// Map names: 1–128 characters, no '/' (they sit in URL paths).
pub fn check_map_name(name: &str) -> Result<()> {
    if name.is_empty() || name.len() > 128 || name.contains('/') {
        return Err(Error::InvalidArgument(format!(
            "map name {name:?}: 1–128 characters, no '/'"
        )));
    }
    Ok(())
}

/// What another writer changed, in the order it committed: what a replica
/// over a shared database replays to keep its in-memory indexes equal to
/// the store. A single-process store has none (its one writer is us).
#[derive(Debug, Clone, PartialEq)]
pub struct Change {
    /// Strictly increasing in commit order (see [`postgres`]).
    pub seq: u64,
    pub map: u64,
    pub map_name: String,
    pub kind: ChangeKind,
    /// Unix seconds when it committed, for the change lag.
    pub at: f64,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ChangeKind {
    MapCreated,
    /// This session's keyframes may now be indexed.
    SessionCompleted(u64),
    /// This odometry session's optimized poses are written, and its
    /// keyframes may now be indexed.
    SessionAnchored(u64),
    MapDeleted,
}

/// The store's side of `/metrics` and `/readyz`.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct StoreHealth {
    /// `sled` or `postgres`.
    pub backend: &'static str,
    /// Whether the last exchange with the database succeeded (always true
    /// for sled, whose failures are the disk's: see [`space`]).
    pub reachable: bool,
    /// Connections open, idle, and requests waiting for one.
    pub pool_size: usize,
    pub pool_available: usize,
    pub pool_waiting: usize,
    /// The payload cache (postgres).
    pub cache_bytes: u64,
    pub cache_capacity_bytes: u64,
    pub cache_hits: u64,
    pub cache_misses: u64,
}

/// What the service needs of a store. Every method blocks until its work
/// is durable (writes) or read; callers run them off the async runtime.
pub trait Store: Send + Sync {
    /// Where it is, for logs (a path, or a URL without its password).
    fn describe(&self) -> String;

    /// Makes every write so far durable (shutdown; the query log).
    fn flush(&self) -> Result<()>;

    fn create_map(&self, name: &str, sensor: &str, params: &str) -> Result<MapRecord>;
    fn map(&self, name: &str) -> Result<MapRecord>;
    /// Every map, by name.
    fn maps(&self) -> Result<Vec<MapRecord>>;
    /// Deletes a map with its sessions and keyframes.
    fn delete_map(&self, name: &str) -> Result<MapRecord>;

    /// A new, open session; an odometry-frame one starts with its anchor
    /// pending.
    fn create_session(&self, map: u64, source: &str, frame: Frame) -> Result<SessionRecord>;
    fn session(&self, map: u64, id: u64) -> Result<SessionRecord>;
    /// A map's sessions, oldest first.
    fn sessions(&self, map: u64) -> Result<Vec<SessionRecord>>;

    /// A fresh id (keyframes take theirs before their work starts).
    fn next_id(&self) -> Result<u64>;

    /// Stores a keyframe of an open session, its session index entry and
    /// the session's count in one transaction, and returns once durable,
    /// with the session as it now stands and the stored bytes' digest
    /// (hashed from the bytes in hand, rather than read back).
    fn add_keyframe(&self, kf: &KeyframeRecord) -> Result<(SessionRecord, String)>;

    /// Marks a session complete (its keyframes may then be indexed), in a
    /// transaction on the session's record like [`Store::add_keyframe`]'s.
    fn complete_session(&self, map: u64, id: u64) -> Result<SessionRecord>;

    /// Sets an odometry session's anchor record (its state as the worker
    /// moves it), in a transaction on the session's record. A map-frame
    /// session has none to set: an error.
    fn set_anchor(&self, map: u64, id: u64, anchor: &AnchorRecord) -> Result<SessionRecord>;

    /// Writes an anchoring's result in one transaction: the session's
    /// anchor record, its closures, and, when `poses` are given, each
    /// keyframe's new map-frame pose (its uploaded pose stays as its
    /// `odometry`). A crash leaves all of it or none; an anchored result
    /// is a [`ChangeKind::SessionAnchored`] for other replicas.
    fn finish_anchor(
        &self,
        map: u64,
        id: u64,
        anchor: &AnchorRecord,
        poses: &[(u64, [f64; 12])],
        closures: &LoopClosures,
    ) -> Result<SessionRecord>;

    /// The closures a session's last anchoring found (none before one).
    fn loop_closures(&self, map: u64, session: u64) -> Result<LoopClosures>;

    /// Claims the right to anchor `session` among every process on this
    /// store, for as long as the returned guard lives; None when another
    /// holds it. A process that dies loses its claims (PostgreSQL: a
    /// session advisory lock on its own connection). One process alone
    /// (sled) always gets it: its anchoring worker is the only one.
    fn claim_anchoring(&self, _session: u64) -> Result<Option<Box<dyn Claim>>> {
        Ok(Some(Box::new(())))
    }

    /// A keyframe's stored bytes: its session (8 bytes, big-endian) ‖ its
    /// encoded record. Both backends store exactly these, so a digest
    /// means the same on each. Shared, not copied: a cached payload
    /// (postgres) is half a megabyte.
    fn keyframe_bytes(&self, map: u64, id: u64) -> Result<std::sync::Arc<Vec<u8>>>;

    /// A map's placed keyframes (pose, time, descriptor: what the index
    /// needs, no bulk), in id order.
    fn placed(&self, map: u64) -> Result<Vec<PlacedRecord>>;
    fn placed_one(&self, map: u64, id: u64) -> Result<PlacedRecord>;
    /// The ids of a session's keyframes, in order.
    fn session_keyframes(&self, map: u64, session: u64) -> Result<Vec<u64>>;
    /// Gives placed records written without them (before version 6, and
    /// before 7 for Scan Context and learned maps) the index codes the
    /// service made of them, each in place of its global descriptors (the
    /// payload keeps the exact ones), in one transaction; a keyframe gone meanwhile is
    /// skipped. Read, changed and written under the transaction, so that
    /// another replica's change to the same records (an anchoring, a
    /// re-encoding's digest) is kept.
    fn put_index_codes(&self, map: u64, codes: &[(u64, IndexCode)]) -> Result<()>;
    /// A session's placed keyframes, in order (what indexing it reads).
    fn session_placed(&self, map: u64, session: u64) -> Result<Vec<PlacedRecord>> {
        self.session_keyframes(map, session)?
            .into_iter()
            .map(|id| self.placed_one(map, id))
            .collect()
    }

    /// Appends to the query log, dropping the oldest past its cap. History
    /// may lose its last entries in a crash.
    fn log_query(&self, entry: QueryLogEntry) -> Result<u64>;
    /// The newest `limit` queries before `before` (a cursor: the oldest
    /// `seq` of the previous page), newest first.
    fn queries(&self, before: Option<u64>, limit: usize) -> Result<Vec<QueryLogEntry>>;

    /// The local disk under the store, when it has one (sled).
    fn space(&self) -> Option<space::SpaceState>;

    fn health(&self) -> StoreHealth;

    /// Whether other processes write to this store (so that a replica must
    /// follow [`Store::changes_after`]).
    fn shared(&self) -> bool {
        false
    }

    /// The newest change's seq: where a replica starts following.
    fn change_head(&self) -> Result<u64> {
        Ok(0)
    }

    /// Changes after `seq`, oldest first, at most `limit`.
    fn changes_after(&self, _seq: u64, _limit: usize) -> Result<Vec<Change>> {
        Ok(Vec::new())
    }

    /// Blocks until another writer may have changed something, or
    /// `timeout` passes (a notification is a hint; the feed is the truth).
    fn wait_for_change(&self, timeout: std::time::Duration) {
        std::thread::sleep(timeout)
    }

    /// Forgets cached payloads of a map that is gone.
    fn evict_map(&self, _map: u64) {}

    /// A keyframe, decoded.
    fn keyframe(&self, map: u64, id: u64) -> Result<KeyframeRecord> {
        decode_keyframe(&self.keyframe_bytes(map, id)?)
    }

    /// A keyframe's global descriptors alone: what a query reads for the
    /// few candidates the index's compact codes rank best.
    fn descriptors(&self, map: u64, id: u64) -> Result<compact::Descriptors> {
        decode_descriptors(&self.keyframe_bytes(map, id)?)
    }

    /// A fingerprint of a keyframe's stored bytes (FNV-1a, 64 bits, hex),
    /// hashed from the bytes as they are now: what a client compares to
    /// tell that a keyframe is byte-identical to the one it was
    /// acknowledged as. Listings show the digest stored at write time
    /// ([`PlacedRecord::digest`]); this is their `verify`.
    fn keyframe_digest(&self, map: u64, id: u64) -> Result<String> {
        Ok(digest(&self.keyframe_bytes(map, id)?))
    }
}

/// A claim on work that only one process may do at a time (see
/// [`Store::claim_anchoring`]); released when dropped.
pub trait Claim: Send {}

impl Claim for () {}

/// The placed record a keyframe of `session` is stored with: an odometry
/// session's keyframe keeps its uploaded pose as its `odometry` as well.
pub fn placed_for(
    kf: &KeyframeRecord,
    session: &SessionRecord,
    digest: Option<String>,
) -> PlacedRecord {
    let mut placed = kf.placed(digest);
    if session.frame() == Frame::Odometry {
        placed.odometry = Some(kf.pose);
    }
    placed
}

/// The bytes a keyframe is stored as: its session ‖ its encoded record.
pub fn keyframe_value(kf: &KeyframeRecord) -> Result<Vec<u8>> {
    let mut value = kf.session.to_be_bytes().to_vec();
    value.extend(kf.encode()?);
    Ok(value)
}

/// As [`keyframe_value`], in the encoding a sled store of `schema` writes:
/// record version 3 before schema 7 (how old stores are made for tests
/// and the crash harness).
pub fn keyframe_value_at(kf: &KeyframeRecord, schema: u32) -> Result<Vec<u8>> {
    if schema >= COMPACT_SCHEMA {
        return keyframe_value(kf);
    }
    let mut value = kf.session.to_be_bytes().to_vec();
    value.extend(kf.encode_postcard()?);
    Ok(value)
}

/// The sled schema from which keyframes are stored compactly.
pub const COMPACT_SCHEMA: u32 = 7;

/// The record version of a keyframe's stored bytes, read without decoding
/// it (what the re-encoding steps skip by).
pub fn keyframe_version(value: &[u8]) -> Result<u16> {
    postcard::take_from_bytes::<u16>(unprefixed(value)?)
        .map(|(v, _)| v)
        .map_err(|e| Error::Store(format!("a keyframe without a version: {e}")))
}

/// A keyframe's stored bytes in the compact encoding, if they were older
/// (`None` for bytes already compact): both stores' re-encoding step.
pub fn reencoded(value: &[u8]) -> Result<Option<Vec<u8>>> {
    if keyframe_version(value)? >= KeyframeRecord::VERSION {
        return Ok(None);
    }
    keyframe_value(&decode_keyframe(value)?).map(Some)
}

/// Points a placed record at its payload's re-encoded bytes, both stores'
/// one rule: with `old` (the bytes this run replaced), only from the old
/// bytes' digest, so that a keyframe already damaged still fails `verify`;
/// without (a payload found already compact, re-encoded before a crash
/// whose placed record may still name the old bytes), from any. Whether
/// it moved.
pub fn move_digest(p: &mut PlacedRecord, now: &str, old: Option<&str>) -> bool {
    let from_old = old.is_none_or(|o| p.digest.as_deref() == Some(o));
    let moves = from_old && p.digest.as_deref() != Some(now);
    if moves {
        p.digest = Some(now.to_string());
    }
    moves
}

/// The progress both stores' re-encoding logs: done, of, per second and
/// ETA every 5 s, and a last line when it ends.
pub struct Reencoding {
    total: u64,
    t0: std::time::Instant,
    said: std::time::Instant,
    /// Keyframes looked at, and re-encoded, so far.
    pub seen: u64,
    pub encoded: u64,
}

impl Reencoding {
    pub fn new(total: u64) -> Reencoding {
        let now = std::time::Instant::now();
        Reencoding {
            total,
            t0: now,
            said: now,
            seen: 0,
            encoded: 0,
        }
    }

    /// Counts a batch, and says how far it is when 5 s have passed.
    pub fn add(&mut self, seen: u64, encoded: u64) {
        self.seen += seen;
        self.encoded += encoded;
        if self.said.elapsed() >= std::time::Duration::from_secs(5) {
            self.said = std::time::Instant::now();
            let rate = self.seen as f64 / self.t0.elapsed().as_secs_f64();
            tracing::info!(
                done = self.seen,
                of = self.total,
                encoded = self.encoded,
                per_second = rate.round(),
                eta_s = (self.total.saturating_sub(self.seen) as f64 / rate).round(),
                "re-encoding keyframes compactly"
            );
        }
    }

    /// The last line: how many, and how long.
    pub fn finish(&self, digests_moved: u64) {
        tracing::info!(
            keyframes = self.seen,
            encoded = self.encoded,
            digests_moved,
            seconds = self.t0.elapsed().as_secs_f64(),
            "keyframes re-encoded compactly"
        );
    }
}

/// A keyframe from its stored bytes (see [`keyframe_value`]).
pub fn decode_keyframe(value: &[u8]) -> Result<KeyframeRecord> {
    KeyframeRecord::decode(unprefixed(value)?)
}

/// A stored keyframe value without its session prefix.
fn unprefixed(value: &[u8]) -> Result<&[u8]> {
    value
        .get(8..)
        .ok_or_else(|| Error::Store("a keyframe value shorter than its prefix".into()))
}

/// A stored keyframe value's global descriptors: from their own section
/// of a compact record, else (versions 1–3, before a re-encoding has
/// reached them) from the whole record.
pub fn decode_descriptors(value: &[u8]) -> Result<compact::Descriptors> {
    let bytes = unprefixed(value)?;
    let (version, rest): (u16, &[u8]) = postcard::take_from_bytes(bytes)
        .map_err(|e| Error::Store(format!("a keyframe without a version: {e}")))?;
    match version {
        KeyframeRecord::VERSION => compact::descriptors(rest),
        _ => {
            let kf = KeyframeRecord::decode(bytes)?;
            Ok(compact::Descriptors {
                descriptor: kf.descriptor,
                global: kf.global,
                ring: kf.ring,
            })
        }
    }
}
