//! The embedded store: maps, sessions, keyframes and a bounded query log
//! in a sled database, for one process.
//!
//! Keys are big-endian ids so that a map's sessions and keyframes sit
//! together and iterate in id order: `maps` is keyed by name, `sessions`
//! and `keyframes` by map ‖ id, `session_keyframes` by map ‖ session ‖
//! keyframe, and `placed` (a keyframe's pose and descriptor alone, what
//! the index rebuild reads) by map ‖ keyframe. A keyframe's payload (its
//! features and ICP cloud) is a file in `payloads/` ([`blobs`]), since
//! sled keeps every value it touches in memory. A write returns only after
//! `flush` (sled is durable only then), so an acknowledged keyframe
//! survives a crash.

use std::path::{Path, PathBuf};

use sled::Transactional;
use sled::transaction::{ConflictableTransactionError, TransactionError};

use super::records::{
    AnchorRecord, Frame, KeyframeRecord, LoopClosures, MapRecord, PlacedRecord, QueryLogEntry,
    Record, SessionRecord,
};
use super::{Store, StoreHealth, blobs, check_map_name, keyframe_value_at, now, placed_for, space};
use crate::digest::digest;
use crate::error::{Error, Result};

#[path = "../../migrations/sled/mod.rs"]
mod migrations;

/// The schema this build writes: the last migration step's version.
pub fn schema_version() -> u32 {
    migrations::STEPS.last().map_or(0, |s| s.0)
}

const SCHEMA_KEY: &[u8] = b"schema_version";

/// sled's page cache unless told: its own default is 1 GiB, which a server
/// reading a few candidates a request fills and keeps.
pub const DEFAULT_CACHE: u64 = 256 << 20;

/// How long an open waits for a lock this process's closing store may
/// still hold (see [`open_db`]).
const LOCK_WAIT: std::time::Duration = std::time::Duration::from_secs(2);

/// The open store.
pub struct SledStore {
    path: PathBuf,
    db: sled::Db,
    meta: sled::Tree,
    maps: sled::Tree,
    sessions: sled::Tree,
    keyframes: sled::Tree,
    session_keyframes: sled::Tree,
    /// Keyframe id, session, pose and descriptor: what a rebuild reads.
    placed: sled::Tree,
    /// A session's loop closures, one value by map ‖ session.
    loop_closures: sled::Tree,
    query_log: sled::Tree,
    /// Entries the query log keeps; older ones are dropped.
    pub query_log_cap: usize,
    /// Entries in the query log (sled's `len` walks the tree).
    query_log_len: std::sync::atomic::AtomicUsize,
    /// The schema this handle writes (older only for test fixtures).
    version: u32,
    /// sled's page cache, bytes.
    cache_bytes: u64,
    /// Every write asks it first (see [`space`]).
    pub space: space::Space,
    /// Keyframe payloads, from schema 4 (see [`blobs`]).
    blobs: blobs::Blobs,
}

/// What a handle keeps beside its database, across [`SledStore::reopened`].
struct Kept {
    path: PathBuf,
    version: u32,
    cache_bytes: u64,
    query_log_len: usize,
    query_log_cap: usize,
    space: space::Space,
    blobs: blobs::Blobs,
}

/// The sled database at `path`, its page cache at `cache_bytes`.
fn open_db(path: &Path, cache_bytes: u64) -> Result<sled::Db> {
    let open = || {
        sled::Config::new()
            .path(path)
            .cache_capacity(cache_bytes)
            .open()
    };
    // sled lets go of its file lock when its last thread lets go of the
    // page cache, a moment after the `Db` is dropped: a store reopened at
    // once in the same process (a test, once in CI) found it still held.
    // Another process's lock is still refused, after `LOCK_WAIT`.
    let started = std::time::Instant::now();
    let db = loop {
        match open() {
            Err(sled::Error::Io(e))
                if e.to_string().contains("could not acquire lock")
                    && started.elapsed() < LOCK_WAIT =>
            {
                std::thread::sleep(std::time::Duration::from_millis(20))
            }
            r => break r,
        }
    };
    db.map_err(|e| match Error::from(e) {
        Error::StorageFull(why) => Error::StorageFull(format!(
            "opening {}: {why}; sled writes as it opens: free some space or grow the disk",
            path.display()
        )),
        e => Error::Store(format!("{}: {e}", path.display())),
    })
}

/// The folder of keyframe payloads inside a store.
pub fn payloads_dir(path: &Path) -> PathBuf {
    path.join("payloads")
}

/// A keyframe's value in sled from schema 4: its session alone (the
/// payload is a file). Longer values are whole records, as before.
pub(crate) const POINTER_LEN: usize = 8;

fn key2(a: u64, b: u64) -> [u8; 16] {
    let mut k = [0u8; 16];
    k[..8].copy_from_slice(&a.to_be_bytes());
    k[8..].copy_from_slice(&b.to_be_bytes());
    k
}

fn key3(a: u64, b: u64, c: u64) -> [u8; 24] {
    let mut k = [0u8; 24];
    k[..16].copy_from_slice(&key2(a, b));
    k[16..].copy_from_slice(&c.to_be_bytes());
    k
}

/// A session's record inside a transaction.
fn session_in(
    sessions: &sled::transaction::TransactionalTree,
    key: &[u8; 16],
    id: u64,
) -> std::result::Result<SessionRecord, ConflictableTransactionError<Error>> {
    let raw = sessions.get(key)?.ok_or_else(|| {
        ConflictableTransactionError::Abort(Error::NotFound(format!("session {id}")))
    })?;
    SessionRecord::decode(&raw).map_err(ConflictableTransactionError::Abort)
}

/// A session's anchor replaced, refused on a map-frame session.
fn set_anchor_of(
    s: &mut SessionRecord,
    anchor: &AnchorRecord,
) -> std::result::Result<(), ConflictableTransactionError<Error>> {
    if s.anchor.is_none() {
        return Err(ConflictableTransactionError::Abort(Error::Conflict(
            format!("session {} is in the map frame: it has no anchoring", s.id),
        )));
    }
    s.anchor = Some(anchor.clone());
    Ok(())
}

fn tx_error(e: TransactionError<Error>) -> Error {
    match e {
        TransactionError::Abort(e) => e,
        TransactionError::Storage(e) => e.into(),
    }
}

impl SledStore {
    /// Opens (or creates) the store at `path`, bringing its schema up to
    /// this build's. A store from a newer build is refused, untouched.
    pub fn open(path: &Path) -> Result<SledStore> {
        SledStore::open_at_version(path, schema_version())
    }

    /// Opens the store migrating only as far as `version`: how the test
    /// fixtures of older schemas are made.
    pub fn open_at_version(path: &Path, version: u32) -> Result<SledStore> {
        SledStore::open_with(path, version, DEFAULT_CACHE)
    }

    /// As [`Store::open`], with sled's page cache at `cache_bytes`.
    pub fn open_with_cache(path: &Path, cache_bytes: u64) -> Result<SledStore> {
        SledStore::open_with(path, schema_version(), cache_bytes)
    }

    fn open_with(path: &Path, version: u32, cache_bytes: u64) -> Result<SledStore> {
        let db = open_db(path, cache_bytes)?;
        let meta = db.open_tree("meta")?;
        let found = meta
            .get(SCHEMA_KEY)?
            .map(|v| {
                let b: [u8; 4] = v.as_ref().try_into().unwrap_or([0; 4]);
                u32::from_be_bytes(b)
            })
            .unwrap_or(0);
        if found > schema_version() {
            return Err(Error::SchemaTooNew {
                store: path.display().to_string(),
                found,
                supported: schema_version(),
            });
        }
        for &(step, name, up) in migrations::STEPS {
            if step <= found || step > version {
                continue;
            }
            tracing::info!(step, name, "migrating the store");
            up(&db, path).map_err(|e| Error::Store(format!("migration {step} ({name}): {e}")))?;
            meta.insert(SCHEMA_KEY, &step.to_be_bytes())?;
            db.flush()?;
        }
        let query_log = db.open_tree("query_log")?;
        let blobs = blobs::Blobs::open(&payloads_dir(path))?;
        let keyframes = db.open_tree("keyframes")?;
        if version >= 4 {
            // payloads no record names: a crash between the two writes
            let mut live = std::collections::HashSet::new();
            for k in keyframes.iter().keys() {
                let k = k?;
                if let (Ok(m), Ok(i)) = (k[..8].try_into(), k[8..16].try_into()) {
                    live.insert((u64::from_be_bytes(m), u64::from_be_bytes(i)));
                }
            }
            let swept = blobs.sweep(&live)?;
            if swept > 0 {
                tracing::info!(swept, "removed keyframe payloads that no record names");
            }
        }
        SledStore::over(
            db,
            Kept {
                path: path.to_path_buf(),
                version: version.max(found),
                cache_bytes,
                query_log_len: query_log.len(),
                query_log_cap: 10_000,
                space: space::Space::new(path, 0),
                blobs,
            },
        )
    }

    /// The store over an open database and what a handle keeps beside it.
    fn over(db: sled::Db, k: Kept) -> Result<SledStore> {
        Ok(SledStore {
            meta: db.open_tree("meta")?,
            maps: db.open_tree("maps")?,
            sessions: db.open_tree("sessions")?,
            keyframes: db.open_tree("keyframes")?,
            session_keyframes: db.open_tree("session_keyframes")?,
            placed: db.open_tree("placed")?,
            loop_closures: db.open_tree("loop_closures")?,
            query_log: db.open_tree("query_log")?,
            db,
            path: k.path,
            version: k.version,
            cache_bytes: k.cache_bytes,
            query_log_len: k.query_log_len.into(),
            query_log_cap: k.query_log_cap,
            space: k.space,
            blobs: k.blobs,
        })
    }

    /// This store closed and opened again, as it was but for sled's page
    /// cache, which starts empty: how a server lets go of what its index
    /// rebuild read.
    ///
    /// sled 0.34 keeps resident every page a read pulled in until its
    /// cache is full (256 MiB here), and a rebuild reads every placed
    /// record: at 1514 keyframes the pulled pages held 2.7 MB (heaptrack,
    /// 1.8 KB a keyframe beside the index's own 1.4 KB), and at 100k some
    /// 150 MB. A smaller `cache_capacity` does not release them: sled's
    /// LRU (256 shards) only evicts once 64 accesses have queued in one
    /// shard, which one pass over a small map never does (measured: 1 and 8
    /// MiB left the same resident memory). No migration runs and no
    /// orphan sweep: the first open did both.
    pub fn reopened(self) -> Result<SledStore> {
        self.flush()?;
        let kept = {
            let s = self;
            let SledStore {
                path,
                version,
                cache_bytes,
                query_log_len,
                query_log_cap,
                space,
                blobs,
                ..
            } = s;
            Kept {
                path,
                version,
                cache_bytes,
                query_log_len: query_log_len.into_inner(),
                query_log_cap,
                space,
                blobs,
            }
            // the database and its trees are dropped here, before the open
        };
        let db = open_db(&kept.path, kept.cache_bytes)?;
        SledStore::over(db, kept)
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The schema version recorded in the store.
    pub fn version(&self) -> Result<u32> {
        Ok(self
            .meta
            .get(SCHEMA_KEY)?
            .and_then(|v| <[u8; 4]>::try_from(v.as_ref()).ok())
            .map_or(0, u32::from_be_bytes))
    }

    /// A map's keyframes in id order, decoded as the iterator advances.
    pub fn keyframes(&self, map: u64) -> impl Iterator<Item = Result<KeyframeRecord>> + '_ {
        self.keyframes
            .scan_prefix(map.to_be_bytes())
            .keys()
            .map(move |k| {
                let k = k?;
                let id: [u8; 8] = k[8..16]
                    .try_into()
                    .map_err(|_| Error::Store("a short keyframe key".into()))?;
                Store::keyframe(self, map, u64::from_be_bytes(id))
            })
    }

    /// A map's placed keyframes (what the index needs), in id order.
    pub fn placed_iter(&self, map: u64) -> impl Iterator<Item = Result<PlacedRecord>> + '_ {
        self.placed
            .scan_prefix(map.to_be_bytes())
            .map(|kv| PlacedRecord::decode(&kv?.1))
    }
}

impl Store for SledStore {
    /// Makes every write so far durable; refused (rather than left to
    /// block) once a write met a full disk.
    fn flush(&self) -> Result<()> {
        self.space.check_open()?;
        self.space
            .note(self.db.flush().map(|_| ()).map_err(Error::from))
    }

    fn create_map(&self, name: &str, sensor: &str, params: &str) -> Result<MapRecord> {
        self.space.write(|| {
            check_map_name(name)?;
            let rec = MapRecord {
                id: self.db.generate_id()?,
                name: name.to_string(),
                sensor: sensor.to_string(),
                params: params.to_string(),
                created: now(),
            };
            let swapped = self.maps.compare_and_swap(
                name.as_bytes(),
                None as Option<&[u8]>,
                Some(rec.encode()?),
            )?;
            if swapped.is_err() {
                return Err(Error::AlreadyExists(format!("map {name:?}")));
            }
            self.flush()?;
            Ok(rec)
        })
    }

    fn map(&self, name: &str) -> Result<MapRecord> {
        let v = self
            .maps
            .get(name.as_bytes())?
            .ok_or_else(|| Error::NotFound(format!("map {name:?}")))?;
        MapRecord::decode(&v)
    }

    /// Every map, by name.
    fn maps(&self) -> Result<Vec<MapRecord>> {
        self.maps
            .iter()
            .map(|kv| MapRecord::decode(&kv?.1))
            .collect()
    }

    /// Deletes a map with its sessions and keyframes.
    /// Allowed below the reserve: deleting is how an operator makes room.
    fn delete_map(&self, name: &str) -> Result<MapRecord> {
        self.space.check_open()?;
        let delete = || {
            let map = self.map(name)?;
            // the name first: from here on the map is gone for every reader
            self.maps.remove(name.as_bytes())?;
            let prefix = map.id.to_be_bytes();
            for tree in [
                &self.sessions,
                &self.keyframes,
                &self.session_keyframes,
                &self.placed,
                &self.loop_closures,
            ] {
                let mut batch = sled::Batch::default();
                for k in tree.scan_prefix(prefix).keys() {
                    batch.remove(k?);
                }
                tree.apply_batch(batch)?;
            }
            self.flush()?;
            // the records are gone, so the files are orphans already
            self.blobs.remove_map(map.id)?;
            Ok(map)
        };
        self.space.note(delete())
    }

    fn create_session(&self, map: u64, source: &str, frame: Frame) -> Result<SessionRecord> {
        self.space.write(|| {
            let rec = SessionRecord {
                id: self.db.generate_id()?,
                map,
                source: source.to_string(),
                created: now(),
                keyframes: 0,
                complete: false,
                anchor: (frame == Frame::Odometry).then(AnchorRecord::pending),
            };
            self.sessions.insert(key2(map, rec.id), rec.encode()?)?;
            self.flush()?;
            Ok(rec)
        })
    }

    fn session(&self, map: u64, id: u64) -> Result<SessionRecord> {
        let v = self
            .sessions
            .get(key2(map, id))?
            .ok_or_else(|| Error::NotFound(format!("session {id}")))?;
        SessionRecord::decode(&v)
    }

    /// A map's sessions, oldest first.
    fn sessions(&self, map: u64) -> Result<Vec<SessionRecord>> {
        self.sessions
            .scan_prefix(map.to_be_bytes())
            .map(|kv| SessionRecord::decode(&kv?.1))
            .collect()
    }

    /// A fresh keyframe id.
    fn next_id(&self) -> Result<u64> {
        Ok(self.db.generate_id()?)
    }

    /// Stores a keyframe of an open session, its session index entry and
    /// the session's count in one transaction, and returns once durable,
    /// with the session as it now stands and the stored bytes' digest
    /// (hashed here, from the bytes in hand, rather than read back).
    fn add_keyframe(&self, kf: &KeyframeRecord) -> Result<(SessionRecord, String)> {
        self.space.write(|| {
            let mut value = keyframe_value_at(kf, self.version)?;
            let stored = digest(&value);
            // the payload is durable before the record that names it
            let payload = self.version >= 4;
            if payload {
                self.blobs.put(kf.map, kf.id, &value)?;
                value.truncate(POINTER_LEN);
            }
            let skey = key2(kf.map, kf.session);
            let trees = (
                &self.sessions,
                &self.keyframes,
                &self.session_keyframes,
                &self.placed,
            );
            let session = trees
                .transaction(|(sessions, keyframes, index, placed)| {
                    let mut s = session_in(sessions, &skey, kf.session)?;
                    if s.complete {
                        return Err(ConflictableTransactionError::Abort(Error::InvalidArgument(
                            format!("session {} is complete: start a new one", s.id),
                        )));
                    }
                    s.keyframes += 1;
                    let enc = s.encode().map_err(ConflictableTransactionError::Abort)?;
                    let placed_value = placed_for(kf, &s, Some(stored.clone()))
                        .encode()
                        .map_err(ConflictableTransactionError::Abort)?;
                    sessions.insert(&skey, enc)?;
                    keyframes.insert(&key2(kf.map, kf.id), value.as_slice())?;
                    if self.version >= 2 {
                        index.insert(&key3(kf.map, kf.session, kf.id), &[])?;
                    }
                    if self.version >= 3 {
                        placed.insert(&key2(kf.map, kf.id), placed_value.as_slice())?;
                    }
                    Ok(s)
                })
                .map_err(tx_error);
            let session = match session {
                Ok(s) => s,
                Err(e) => {
                    if payload {
                        self.blobs.remove(kf.map, kf.id);
                    }
                    return Err(e);
                }
            };
            self.flush()?;
            Ok((session, stored))
        })
    }

    /// Marks a session complete (its keyframes may then be indexed), in a
    /// transaction on the session's record like [`Store::add_keyframe`]'s:
    /// a read-modify-write outside it could write back the count from
    /// before a racing add, and lose that keyframe from the count.
    fn complete_session(&self, map: u64, id: u64) -> Result<SessionRecord> {
        self.space.write(|| {
            let key = key2(map, id);
            let s = self
                .sessions
                .transaction(|sessions| {
                    let mut s = session_in(sessions, &key, id)?;
                    s.complete = true;
                    let enc = s.encode().map_err(ConflictableTransactionError::Abort)?;
                    sessions.insert(&key, enc)?;
                    Ok(s)
                })
                .map_err(tx_error)?;
            self.flush()?;
            Ok(s)
        })
    }

    fn set_anchor(&self, map: u64, id: u64, anchor: &AnchorRecord) -> Result<SessionRecord> {
        self.space.write(|| {
            let key = key2(map, id);
            let s = self
                .sessions
                .transaction(|sessions| {
                    let mut s = session_in(sessions, &key, id)?;
                    set_anchor_of(&mut s, anchor)?;
                    let enc = s.encode().map_err(ConflictableTransactionError::Abort)?;
                    sessions.insert(&key, enc)?;
                    Ok(s)
                })
                .map_err(tx_error)?;
            self.flush()?;
            Ok(s)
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
        self.space.write(|| {
            // read before the transaction, rewritten inside it: the
            // session's keyframes change no more once it is complete
            let mut placed_now = Vec::with_capacity(poses.len());
            for &(kf, pose) in poses {
                let mut p = self.placed_one(map, kf)?;
                if p.session != id {
                    return Err(Error::Internal(format!(
                        "keyframe {kf} is of session {}, not {id}",
                        p.session
                    )));
                }
                p.anchor_at(pose);
                placed_now.push((key2(map, kf), p.encode()?));
            }
            let closures = closures.encode()?;
            let key = key2(map, id);
            let trees = (&self.sessions, &self.placed, &self.loop_closures);
            let s = trees
                .transaction(|(sessions, placed, loops)| {
                    let mut s = session_in(sessions, &key, id)?;
                    set_anchor_of(&mut s, anchor)?;
                    for (k, v) in &placed_now {
                        placed.insert(k, v.as_slice())?;
                    }
                    loops.insert(&key, closures.as_slice())?;
                    let enc = s.encode().map_err(ConflictableTransactionError::Abort)?;
                    sessions.insert(&key, enc)?;
                    Ok(s)
                })
                .map_err(tx_error)?;
            self.flush()?;
            Ok(s)
        })
    }

    fn loop_closures(&self, map: u64, session: u64) -> Result<LoopClosures> {
        match self.loop_closures.get(key2(map, session))? {
            Some(v) => LoopClosures::decode(&v),
            None => Ok(LoopClosures(Vec::new())),
        }
    }

    /// A keyframe's stored bytes: its session ‖ its encoded record, from
    /// its payload file (schema 4) or inline (before).
    fn keyframe_bytes(&self, map: u64, id: u64) -> Result<std::sync::Arc<Vec<u8>>> {
        let v = self
            .keyframes
            .get(key2(map, id))?
            .ok_or_else(|| Error::NotFound(format!("keyframe {id}")))?;
        if v.len() != POINTER_LEN {
            return Ok(v.to_vec().into());
        }
        let bytes = self
            .blobs
            .get(map, id)?
            .ok_or_else(|| Error::Store(format!("keyframe {id}: its payload file is missing")))?;
        Ok(bytes.into())
    }

    fn put_index_codes(&self, map: u64, codes: &[(u64, super::IndexCode)]) -> Result<()> {
        self.space.write(|| {
            self.placed
                .transaction(|placed| {
                    for (id, code) in codes {
                        let key = key2(map, *id);
                        let Some(v) = placed.get(key)? else { continue };
                        let mut p = PlacedRecord::decode(&v)
                            .map_err(ConflictableTransactionError::Abort)?;
                        p.keep_code(code.clone());
                        let enc = p.encode().map_err(ConflictableTransactionError::Abort)?;
                        placed.insert(&key, enc)?;
                    }
                    Ok(())
                })
                .map_err(tx_error)?;
            self.flush()
        })
    }

    /// One placed keyframe (pose, time, descriptor: no bulk).
    fn placed_one(&self, map: u64, id: u64) -> Result<PlacedRecord> {
        let v = self
            .placed
            .get(key2(map, id))?
            .ok_or_else(|| Error::NotFound(format!("keyframe {id}")))?;
        PlacedRecord::decode(&v)
    }

    /// The ids of a session's keyframes, in order.
    fn session_keyframes(&self, map: u64, session: u64) -> Result<Vec<u64>> {
        self.session_keyframes
            .scan_prefix(key2(map, session))
            .keys()
            .map(|k| {
                let k = k?;
                let id: [u8; 8] = k[16..24]
                    .try_into()
                    .map_err(|_| Error::Store("a short session index key".into()))?;
                Ok(u64::from_be_bytes(id))
            })
            .collect()
    }

    /// Appends to the query log, dropping the oldest past the cap. Not
    /// flushed on its own: history may lose its last entries in a crash.
    fn log_query(&self, mut entry: QueryLogEntry) -> Result<u64> {
        self.space.write(|| {
            use std::sync::atomic::Ordering;
            entry.seq = self.db.generate_id()?;
            if self
                .query_log
                .insert(entry.seq.to_be_bytes(), entry.encode()?)?
                .is_none()
            {
                self.query_log_len.fetch_add(1, Ordering::Relaxed);
            }
            while self.query_log_len.load(Ordering::Relaxed) > self.query_log_cap {
                if self.query_log.pop_min()?.is_none() {
                    break;
                }
                self.query_log_len.fetch_sub(1, Ordering::Relaxed);
            }
            Ok(entry.seq)
        })
    }

    /// The newest `limit` queries before `before` (a cursor: the oldest
    /// `seq` of the previous page), newest first.
    fn queries(&self, before: Option<u64>, limit: usize) -> Result<Vec<QueryLogEntry>> {
        let end = before.unwrap_or(u64::MAX).to_be_bytes();
        self.query_log
            .range(..end)
            .rev()
            .take(limit)
            .map(|kv| QueryLogEntry::decode(&kv?.1))
            .collect()
    }

    fn describe(&self) -> String {
        self.path.display().to_string()
    }

    fn placed(&self, map: u64) -> Result<Vec<PlacedRecord>> {
        self.placed_iter(map).collect()
    }

    fn space(&self) -> Option<space::SpaceState> {
        Some(self.space.state())
    }

    fn health(&self) -> StoreHealth {
        StoreHealth {
            backend: "sled",
            reachable: true,
            ..Default::default()
        }
    }
}
