//! The map service: every operation of the server, whatever the transport.
//!
//! gRPC and REST only translate to and from these calls (Qdrant's shape),
//! so behaviour, validation, defaults and errors live here once:
//!
//! - [`params`]: a map's schema, what its keyframes were made with;
//! - [`places`]: one map's place index, on [`crate::index`];
//! - [`staging`]: relocalization, staged a request at a time and solved a
//!   batch at a time;
//! - [`tracks`]: the bird's-eye view's tracks;
//! - [`views`]: what the service answers, apart from what the store holds;
//! - [`config`]: its limits (`[service]` in the server's file).
//!
//! Each map has its own state behind its own lock: a session completing on
//! one map (its inserts buffered briefly, its tree built with no lock
//! held) never holds up queries on another, nor its own for long. A map's
//! keyframes enter its index only when their session completes, so a
//! broken upload is never half-indexed.

pub mod config;
pub mod params;
pub mod places;
pub mod staging;
pub mod tracks;
pub mod views;

use std::collections::HashMap;
use std::path::Path;
use std::sync::{Arc, Mutex, RwLock};
use std::time::Instant;

use crate::cloud::PointCloud;
use crate::descriptor::DescriptorKind;
use crate::error::{Error, Result};
use crate::ground::GroundProbability;
use crate::io::{Format, read_cloud_bytes};
use crate::learned::LearnedModel;
use crate::pose::Pose;
use crate::relocalize::{PreparedScan, Relocalizer, RelocalizerConfig};
use crate::store::{
    Change, ChangeKind, KeyframeMeta, MapRecord, QueryLogEntry, SessionRecord, SledStore, Store,
    StoreHealth,
};

pub use config::ServiceConfig;
pub use params::{DescriptorParams, MapParams, ModelRef, Retrieval};
pub use staging::{PRIOR_RADIUS, Prior, RelocalizeRequest};
pub use tracks::{MAX_TRACK_POINTS, MapTracks, TRACK_POINTS, Track};
pub use views::{
    Alternative, Candidate, KeyframeAdded, KeyframeEntry, KeyframeSummary, MAX_PAGE, MapSummary,
    Page, Paging, QueryRecord, Relocalized, Session, TimingsMs,
};

use places::{MapIndex, QueryKey};

/// Largest k a query may ask for.
pub const MAX_K: usize = 100;

/// The k of a query or relocalization that names none.
pub const DEFAULT_K: usize = 5;

/// The sensor of a map that names none.
pub const DEFAULT_SENSOR: &str = "hdl64";

/// The descriptor new maps get unless a request names one: RING, by the
/// README's place-recognition tables (sim 08's reverse loops above all).
pub const DEFAULT_DESCRIPTOR: DescriptorKind = DescriptorKind::Ring;

/// One map's state.
struct MapEntry {
    record: MapRecord,
    params: MapParams,
    /// What prepares this map's scans and solves its plans, and its
    /// [`RelocalizerConfig::solver_key`], made once; why not, when the
    /// map's model is not the one loaded.
    solver: std::result::Result<(Arc<Relocalizer>, Arc<str>), String>,
    /// Queries read it; a completing session writes it briefly.
    index: RwLock<MapIndex>,
    /// Sessions completing on this map, one at a time.
    completing: Mutex<()>,
}

/// A map's parts that a request works with.
pub struct MapSetup {
    entry: Arc<MapEntry>,
    pub reloc: Arc<Relocalizer>,
    /// The relocalizer's solver key: requests with equal keys share a solve.
    pub solver_key: Arc<str>,
}

impl MapSetup {
    pub fn map_id(&self) -> u64 {
        self.entry.record.id
    }

    pub fn params(&self) -> &MapParams {
        &self.entry.params
    }
}

/// An id for a keyframe, taken before its work starts, so that keyframes
/// prepared concurrently keep their place in the session: tracks and
/// listings go in id order, and an upload's 3rd scan must not land after
/// its 4th because it took longer to prepare.
#[derive(Debug)]
pub struct KeyframeSlot(u64);

impl KeyframeSlot {
    pub fn id(&self) -> u64 {
        self.0
    }
}

/// A lock's guard, poisoned or not: a panic elsewhere poisons the lock, not
/// the data, so the server keeps serving.
fn read<T>(l: &RwLock<T>) -> std::sync::RwLockReadGuard<'_, T> {
    l.read().unwrap_or_else(|e| e.into_inner())
}

fn write<T>(l: &RwLock<T>) -> std::sync::RwLockWriteGuard<'_, T> {
    l.write().unwrap_or_else(|e| e.into_inner())
}

pub struct MapService {
    store: Arc<dyn Store>,
    maps: RwLock<HashMap<String, Arc<MapEntry>>>,
    /// The maps this server serves (`service.maps`); all when empty.
    serves: Vec<glob::Pattern>,
    /// Over a shared store: the last change applied, and how long after
    /// its commit it was applied (ms; see [`MapService::follow`]).
    followed: std::sync::atomic::AtomicU64,
    change_lag_ms: std::sync::atomic::AtomicU64,
    reloc_config: RelocalizerConfig,
    /// The model new maps are made with (`service.model`), and what they
    /// retrieve by (`service.retrieval`).
    model: Option<Arc<LearnedModel>>,
    retrieval: Retrieval,
    max_points: usize,
    max_sessions: usize,
    /// How long the index rebuild at open took (ms), and over how many.
    pub opened: (f64, usize),
}

impl MapService {
    /// Opens the store at `path` and rebuilds every map's index from the
    /// keyframes of its complete sessions.
    pub fn open(path: &Path) -> Result<MapService> {
        Self::open_with(path, &ServiceConfig::default())
    }

    /// As [`MapService::open`], with limits.
    pub fn open_with(path: &Path, config: &ServiceConfig) -> Result<MapService> {
        let store = SledStore::open_with_cache(path, config.cache_mib << 20)?;
        store.space.set_min_free(config.min_free_mib << 20);
        Self::open_store(Arc::new(store), config)
    }

    /// The store `store` names (PostgreSQL when it has a `url`, else sled
    /// in `data`), opened.
    pub fn open_from(
        store: &crate::store::StoreConfig,
        data: &Path,
        config: &ServiceConfig,
    ) -> Result<MapService> {
        match &store.url {
            Some(_) => Self::open_store(Arc::new(crate::store::PgStore::open(store)?), config),
            None => Self::open_with(data, config),
        }
    }

    /// The service over an open store: every served map's index rebuilt
    /// from the keyframes of its complete sessions. Over a shared store,
    /// changes from the head read *before* the rebuild are replayed by
    /// [`MapService::follow`] (a replay of what the rebuild already saw
    /// changes nothing).
    pub fn open_store(store: Arc<dyn Store>, config: &ServiceConfig) -> Result<MapService> {
        let t = Instant::now();
        let model = config
            .model
            .as_deref()
            .map(LearnedModel::load)
            .transpose()?;
        if let Some(m) = &model {
            tracing::info!(model = %m.source, digest = %m.digest, "learned model loaded");
        }
        let serves = config
            .maps
            .iter()
            .map(|g| {
                glob::Pattern::new(g)
                    .map_err(|e| Error::InvalidArgument(format!("service.maps {g:?}: {e}")))
            })
            .collect::<Result<Vec<_>>>()?;
        let head = store.change_head()?;
        let mut service = MapService {
            store,
            maps: RwLock::new(HashMap::new()),
            serves,
            followed: head.into(),
            change_lag_ms: 0.into(),
            reloc_config: RelocalizerConfig::default(),
            model,
            retrieval: config.retrieval,
            max_points: config.max_points,
            max_sessions: config.max_sessions,
            opened: (0.0, 0),
        };
        let mut maps = HashMap::new();
        let mut total = 0;
        for record in service.store.maps()? {
            if !service.serves(&record.name) {
                continue;
            }
            let entry = service.load(record)?;
            total += read(&entry.index).len();
            maps.insert(entry.record.name.clone(), Arc::new(entry));
        }
        service.maps = RwLock::new(maps);
        let ms = t.elapsed().as_secs_f64() * 1e3;
        service.opened = (ms, total);
        tracing::info!(keyframes = total, ms, store = %service.store.describe(), "indexes rebuilt from the store");
        Ok(service)
    }

    /// Whether this server serves the map `name` (`service.maps`).
    pub fn serves(&self, name: &str) -> bool {
        self.serves.is_empty() || self.serves.iter().any(|p| p.matches(name))
    }

    /// Over a shared store, a thread that keeps this replica's maps equal
    /// to the store: woken by the store's notifications, and polling the
    /// change feed every second all the same. It holds the service weakly
    /// and ends with it. None for a store with one writer (this one).
    pub fn follow(self: &Arc<Self>) -> Option<std::thread::JoinHandle<()>> {
        if !self.store.shared() {
            return None;
        }
        let weak = Arc::downgrade(self);
        let store = self.store.clone();
        std::thread::Builder::new()
            .name("placemap-follow".into())
            .spawn(move || {
                let mut backoff = std::time::Duration::from_millis(250);
                loop {
                    store.wait_for_change(std::time::Duration::from_secs(1));
                    let Some(service) = weak.upgrade() else {
                        return;
                    };
                    match service.catch_up() {
                        Ok(_) => backoff = std::time::Duration::from_millis(250),
                        Err(e) => {
                            tracing::warn!(error = %e, "following the store's changes");
                            drop(service);
                            std::thread::sleep(backoff);
                            backoff = (backoff * 2).min(std::time::Duration::from_secs(8));
                        }
                    }
                }
            })
            .ok()
    }

    /// Applies every change after the last one applied; returns how many.
    pub fn catch_up(&self) -> Result<usize> {
        use std::sync::atomic::Ordering;
        let mut applied = 0;
        loop {
            let after = self.followed.load(Ordering::Acquire);
            let changes = self.store.changes_after(after, 1000)?;
            let Some(last) = changes.last().map(|c| c.seq) else {
                return Ok(applied);
            };
            for change in &changes {
                self.apply(change)?;
                let lag = (crate::store::now() - change.at).max(0.0) * 1e3;
                self.change_lag_ms.store(lag as u64, Ordering::Relaxed);
            }
            applied += changes.len();
            self.followed.store(last, Ordering::Release);
        }
    }

    /// (the last change applied, its lag in ms) over a shared store.
    pub fn followed(&self) -> (u64, u64) {
        use std::sync::atomic::Ordering;
        (
            self.followed.load(Ordering::Acquire),
            self.change_lag_ms.load(Ordering::Relaxed),
        )
    }

    /// One change from another replica (or our own, seen again: each step
    /// is idempotent). A map is known by its id as well as its name, so
    /// a map deleted and made again under its name is not confused with
    /// the old one.
    fn apply(&self, change: &Change) -> Result<()> {
        if !self.serves(&change.map_name) {
            return Ok(());
        }
        let known = read(&self.maps)
            .get(&change.map_name)
            .filter(|e| e.record.id == change.map)
            .cloned();
        match (change.kind, known) {
            (ChangeKind::MapDeleted, _) => {
                let mut maps = write(&self.maps);
                if maps
                    .get(&change.map_name)
                    .is_some_and(|e| e.record.id == change.map)
                {
                    maps.remove(&change.map_name);
                    tracing::info!(map = %change.map_name, "map deleted by another replica");
                }
                drop(maps);
                self.store.evict_map(change.map);
            }
            (ChangeKind::SessionCompleted(session), Some(entry)) => {
                self.index_session(&entry, session)?;
            }
            (ChangeKind::MapCreated | ChangeKind::SessionCompleted(_), None) => {
                let record = match self.store.map(&change.map_name) {
                    Ok(r) if r.id == change.map => r,
                    // gone again, or made again: a later change says so
                    Ok(_) | Err(Error::NotFound(_)) => return Ok(()),
                    Err(e) => return Err(e),
                };
                let entry = Arc::new(self.load(record)?);
                tracing::info!(map = %change.map_name, keyframes = read(&entry.index).len(), "map loaded from the store");
                write(&self.maps).insert(change.map_name.clone(), entry);
            }
            (ChangeKind::MapCreated, Some(_)) => {}
        }
        Ok(())
    }

    /// Puts a complete session's keyframes into its map's index (those not
    /// there yet: the session may have been indexed by the other path, a
    /// replica's own completion or the change feed), one session at a
    /// time a map. The small placed records (pose, descriptor), never the
    /// full keyframes: a 1514-keyframe session once decoded 820 MB here at
    /// once, and the process kept it.
    fn index_session(&self, entry: &MapEntry, session: u64) -> Result<()> {
        let _one = entry.completing.lock().unwrap_or_else(|e| e.into_inner());
        let placed = self.store.session_placed(entry.record.id, session)?;
        {
            let mut index = write(&entry.index);
            for kf in placed {
                if !index.contains(kf.id) {
                    index.push(kf)?;
                }
            }
        }
        build_tree(entry, false);
        Ok(())
    }

    /// A map's state, its index rebuilt from its complete sessions'
    /// placed records.
    fn load(&self, record: MapRecord) -> Result<MapEntry> {
        let complete: std::collections::HashSet<u64> = self
            .store
            .sessions(record.id)?
            .into_iter()
            .filter(|s| s.complete)
            .map(|s| s.id)
            .collect();
        let entry = self.entry_for(record)?;
        {
            let mut index = write(&entry.index);
            for kf in self.store.placed(entry.record.id)? {
                if complete.contains(&kf.session) {
                    index.push(kf)?;
                }
            }
        }
        build_tree(&entry, true);
        Ok(entry)
    }

    /// A map's state with an empty index.
    fn entry_for(&self, record: MapRecord) -> Result<MapEntry> {
        let params = MapParams::of(&record)?;
        let solver = self.solver(&record, &params);
        Ok(MapEntry {
            index: RwLock::new(MapIndex::new(&params)),
            completing: Mutex::new(()),
            solver,
            params,
            record,
        })
    }

    /// The relocalizer of a map: its sensor's ground model, its stored
    /// voxel and keypoints, and its model when this server runs it.
    fn solver(
        &self,
        record: &MapRecord,
        params: &MapParams,
    ) -> std::result::Result<(Arc<Relocalizer>, Arc<str>), String> {
        let config = params
            .relocalizer_config(&record.sensor, &self.reloc_config)
            .map_err(|e| e.to_string())?;
        let made = |config: RelocalizerConfig| {
            let key = config.solver_key().into();
            (Arc::new(Relocalizer::new(config)), key)
        };
        let Some(want) = &params.model else {
            return Ok(made(config));
        };
        match self.model.as_ref().filter(|m| m.digest == want.digest) {
            Some(model) => Ok(made(RelocalizerConfig {
                keypoints: params.keypoints,
                ..config.with_model(model.clone())
            })),
            None => Err(format!(
                "map {:?} was built with the model {} ({}); this server runs {}",
                record.name,
                want.source,
                want.digest,
                self.model.as_ref().map_or("none".to_string(), |m| format!(
                    "{} ({})",
                    m.source, m.digest
                ))
            )),
        }
    }

    fn entry(&self, name: &str) -> Result<Arc<MapEntry>> {
        if let Some(e) = read(&self.maps).get(name) {
            return Ok(e.clone());
        }
        Err(Error::NotFound(if self.serves(name) {
            format!("map {name:?}")
        } else {
            self.not_served(name)
        }))
    }

    /// Why this server does not answer for the map `name`.
    fn not_served(&self, name: &str) -> String {
        let globs: Vec<&str> = self.serves.iter().map(|p| p.as_str()).collect();
        format!("map {name:?}: this server serves maps matching {globs:?} (service.maps)")
    }

    /// A map's state and relocalizer, for work that prepares scans.
    pub fn setup(&self, map: &str) -> Result<MapSetup> {
        let entry = self.entry(map)?;
        let (reloc, solver_key) = entry.solver.clone().map_err(Error::Unavailable)?;
        Ok(MapSetup {
            entry,
            reloc,
            solver_key,
        })
    }

    /// A map with this build's default descriptor.
    pub fn create_map(&self, name: &str, sensor: &str) -> Result<MapSummary> {
        self.create_map_with(name, Some(sensor), None)
    }

    /// A map whose scans come from `sensor` ([`DEFAULT_SENSOR`] when none)
    /// and whose global descriptor is `descriptor` ([`DEFAULT_DESCRIPTOR`]
    /// when none). With a model, the map retrieves by `service.retrieval`;
    /// a handcrafted retrieval is the named descriptor when there is one.
    pub fn create_map_with(
        &self,
        name: &str,
        sensor: Option<&str>,
        descriptor: Option<DescriptorKind>,
    ) -> Result<MapSummary> {
        if !self.serves(name) {
            return Err(Error::InvalidArgument(self.not_served(name)));
        }
        let sensor = params::sensor_named(sensor.unwrap_or(DEFAULT_SENSOR))?.name();
        let mut params = MapParams::default();
        let mut kind = descriptor.unwrap_or(DEFAULT_DESCRIPTOR);
        if let Some(m) = &self.model {
            params.keypoints = m.config().keypoints;
            params.voxel = m.config().voxel;
            params.model = Some(ModelRef {
                source: m.source.clone(),
                digest: m.digest.clone(),
            });
            let retrieval = match (self.retrieval.handcrafted(), descriptor) {
                (None, _) => Retrieval::Netvlad,
                (Some(own), None) => {
                    kind = own;
                    self.retrieval
                }
                (Some(_), Some(DescriptorKind::Ring)) => Retrieval::Ring,
                (Some(_), Some(DescriptorKind::ScanContext)) => Retrieval::ScanContext,
            };
            params.retrieval = Some(retrieval);
        }
        params.descriptor = DescriptorParams::new(kind);
        let text = toml::to_string(&params)
            .map_err(|e| Error::Internal(format!("map parameters: {e}")))?;
        let record = self.store.create_map(name, sensor, &text)?;
        let entry = Arc::new(self.entry_for(record)?);
        let summary = summary(&entry);
        write(&self.maps).insert(name.to_string(), entry);
        Ok(summary)
    }

    pub fn maps(&self) -> Vec<MapSummary> {
        let mut v: Vec<MapSummary> = read(&self.maps).values().map(|m| summary(m)).collect();
        v.sort_by(|a, b| a.name.cmp(&b.name));
        v
    }

    pub fn map(&self, name: &str) -> Result<MapSummary> {
        let entry = self.entry(name)?;
        Ok(summary(&entry))
    }

    pub fn delete_map(&self, name: &str) -> Result<()> {
        self.store.delete_map(name)?;
        write(&self.maps).remove(name);
        Ok(())
    }

    /// A page of maps by name, after `cursor` (a name).
    pub fn maps_page(&self, paging: &Paging) -> Result<Page<MapSummary>> {
        let limit = paging.limit()?;
        let after = paging.cursor.as_deref();
        let maps = self.maps();
        let rest = maps
            .into_iter()
            .filter(|m| after.is_none_or(|c| m.name.as_str() > c));
        Ok(Page::cut(rest, limit, |m| m.name.clone()))
    }

    /// A page of a map's sessions by id, after `cursor` (an id).
    pub fn sessions_page(&self, map: &str, paging: &Paging) -> Result<Page<Session>> {
        let (limit, after) = (paging.limit()?, paging.cursor_id()?);
        let sessions = self.store.sessions(self.entry(map)?.record.id)?;
        let rest = sessions
            .into_iter()
            .filter(|s| after.is_none_or(|a| s.id > a))
            .map(Session::from);
        Ok(Page::cut(rest, limit, |s| s.id.to_string()))
    }

    /// One keyframe, without its bulk arrays; its payload is read once.
    pub fn keyframe(&self, map: &str, id: u64) -> Result<KeyframeSummary> {
        self.keyframe_with(map, id, false)
    }

    /// As [`MapService::keyframe`]; with `verify`, its digest is hashed
    /// from the bytes as they are read now, and `verified` says whether
    /// they still have the digest written with them. Needs no model: it
    /// reads stored fields only.
    pub fn keyframe_with(&self, map: &str, id: u64, verify: bool) -> Result<KeyframeSummary> {
        let entry = self.entry(map)?;
        let map_id = entry.record.id;
        let placed = self.store.placed_one(map_id, id)?;
        let (kf, now) = if verify {
            let (kf, d) = self.store.keyframe_and_digest(map_id, id)?;
            (kf, Some(d))
        } else {
            (self.store.keyframe(map_id, id)?, None)
        };
        let (digest, verified) = self.digest_of(map_id, id, placed.digest, now)?;
        let pg = &kf.ground_prob;
        Ok(KeyframeSummary {
            id: kf.id,
            session: kf.session,
            pose: kf.pose,
            time: kf.time,
            keypoints: kf.keypoints.len(),
            cloud_points: kf.cloud.len(),
            feature_dim: kf.dim,
            ring_key: MapIndex::key_of(&entry.params, &kf),
            mean_ground_probability: pg.iter().map(|&v| v as f64).sum::<f64>()
                / pg.len().max(1) as f64,
            digest,
            verified,
            indexed: read(&entry.index).contains(id),
        })
    }

    /// The digest to show and, when `now` is the bytes' digest as read
    /// now, whether it is the one stored with them. A keyframe written
    /// before digests were stored (and not migrated: its payload was
    /// missing then) is hashed from its bytes.
    fn digest_of(
        &self,
        map_id: u64,
        id: u64,
        stored: Option<String>,
        now: Option<String>,
    ) -> Result<(String, Option<bool>)> {
        Ok(match (stored, now) {
            (Some(s), Some(n)) => {
                let same = s == n;
                (n, Some(same))
            }
            (Some(s), None) => (s, None),
            // nothing was written to compare against
            (None, Some(n)) => (n, None),
            (None, None) => (self.store.keyframe_digest(map_id, id)?, None),
        })
    }

    /// A page of a session's keyframes in their stream order, after
    /// `cursor` (an id): their times and stored digests from the small
    /// placed records, the payloads read only with `verify`.
    pub fn session_keyframes(
        &self,
        map: &str,
        session: u64,
        paging: &Paging,
        verify: bool,
    ) -> Result<Page<KeyframeEntry>> {
        let (limit, after) = (paging.limit()?, paging.cursor_id()?);
        let entry = self.entry(map)?;
        let map_id = entry.record.id;
        self.store.session(map_id, session)?;
        let ids = self.store.session_keyframes(map_id, session)?;
        let rest = ids.into_iter().filter(|&id| after.is_none_or(|a| id > a));
        Page::cut(rest, limit, |id| id.to_string()).try_map(|id| {
            let kf = self.store.placed_one(map_id, id)?;
            let now = if verify {
                Some(self.store.keyframe_digest(map_id, id)?)
            } else {
                None
            };
            let (digest, verified) = self.digest_of(map_id, id, kf.digest, now)?;
            Ok(KeyframeEntry {
                id,
                time: kf.time,
                digest,
                verified,
                indexed: read(&entry.index).contains(id),
            })
        })
    }

    /// Every session's keyframe positions, at most `max_points` in all
    /// ([`TRACK_POINTS`] when none).
    pub fn tracks(&self, map: &str, max_points: Option<usize>) -> Result<MapTracks> {
        let id = self.entry(map)?.record.id;
        tracks::tracks(self.store.as_ref(), id, map, max_points)
    }

    /// Makes everything written so far durable (shutdown; the query log).
    pub fn flush(&self) -> Result<()> {
        self.store.flush()
    }

    /// The store's disk: free bytes, the reserve, and whether writes go
    /// (None for a database, whose disk is not ours to watch).
    pub fn space(&self) -> Option<crate::store::space::SpaceState> {
        self.store.space()
    }

    /// The store's backend, reachability, pool and cache.
    pub fn store_health(&self) -> StoreHealth {
        self.store.health()
    }

    /// Indexed keyframes over all maps, and maps.
    pub fn sizes(&self) -> (usize, usize) {
        let maps = read(&self.maps);
        let indexed = maps.values().map(|m| read(&m.index).len()).sum();
        (indexed, maps.len())
    }

    pub fn start_session(&self, map: &str, source: &str) -> Result<SessionRecord> {
        let id = self.entry(map)?.record.id;
        let n = self.store.sessions(id)?.len();
        if n >= self.max_sessions {
            return Err(Error::Exhausted(format!(
                "map {map:?} has {n} sessions, the most allowed (service.max_sessions)"
            )));
        }
        self.store.create_session(id, source)
    }

    pub fn sessions(&self, map: &str) -> Result<Vec<SessionRecord>> {
        self.store.sessions(self.entry(map)?.record.id)
    }

    /// A scan sent over the wire, read within `service.max_points`: the
    /// limit goes into the reader, which checks the header's claim before
    /// it allocates.
    pub fn read_scan(&self, format: Format, bytes: &[u8]) -> Result<PointCloud> {
        read_cloud_bytes(format, bytes, self.max_points)
    }

    /// The next keyframe id, in the order asked for.
    pub fn reserve_keyframe(&self) -> Result<KeyframeSlot> {
        Ok(KeyframeSlot(self.store.next_id()?))
    }

    /// Adds a scan with its LiDAR pose in the map frame to an open session;
    /// returns the keyframe id once it is durable.
    pub fn add_keyframe(
        &self,
        map: &str,
        session: u64,
        cloud: &PointCloud,
        pose: Pose,
        time: f64,
    ) -> Result<KeyframeAdded> {
        let slot = self.reserve_keyframe()?;
        self.add_keyframe_in(slot, map, session, cloud, pose, time)
    }

    /// As [`MapService::add_keyframe`], under an id reserved in stream order.
    pub fn add_keyframe_in(
        &self,
        slot: KeyframeSlot,
        map: &str,
        session: u64,
        cloud: &PointCloud,
        pose: Pose,
        time: f64,
    ) -> Result<KeyframeAdded> {
        let setup = self.setup(map)?;
        let reloc = &setup.reloc;
        self.check_cloud(cloud)?;
        let pg = GroundProbability::new(reloc.config.ground.clone())?.estimate(cloud);
        let descriptors = MapIndex::describe(setup.params(), cloud, &pg).stored();
        let prepared = reloc.prepare_with_ground(cloud, pg)?;
        let global = match &reloc.config.learned {
            Some(m) => m.global_from_features(&prepared.features)?,
            None => Vec::new(),
        };
        let meta = KeyframeMeta {
            id: slot.0,
            map: setup.map_id(),
            session,
            pose,
            time,
        };
        let kf = prepared.to_keyframe(meta, descriptors, global);
        let (_, digest) = self.store.add_keyframe(&kf)?;
        Ok(KeyframeAdded { id: kf.id, digest })
    }

    /// Completes a session: its keyframes enter the map's index. The
    /// session is marked in the store's transaction (a racing add either
    /// lands before it, counted and indexed, or is refused); the inserts
    /// hold the map's own lock briefly, and a tree rebuild holds none.
    pub fn complete_session(&self, map: &str, session: u64) -> Result<SessionRecord> {
        let entry = self.entry(map)?;
        let s = self.store.complete_session(entry.record.id, session)?;
        self.index_session(&entry, session)?;
        Ok(s)
    }

    /// A query's or relocalization's k, checked ([`DEFAULT_K`] when none).
    pub fn k_of(k: Option<usize>) -> Result<usize> {
        match k.unwrap_or(DEFAULT_K) {
            k @ 1..=MAX_K => Ok(k),
            k => Err(Error::InvalidArgument(format!("k = {k}: 1 to {MAX_K}"))),
        }
    }

    /// The top-k keyframes for a scan ([`DEFAULT_K`] when none), by the
    /// map's global descriptor.
    pub fn query(&self, map: &str, cloud: &PointCloud, k: Option<usize>) -> Result<Vec<Candidate>> {
        let t = Instant::now();
        let k = Self::k_of(k)?;
        self.check_cloud(cloud)?;
        let setup = self.setup(map)?;
        let pg = GroundProbability::new(setup.reloc.config.ground.clone())?.estimate(cloud);
        let found = self.candidates(&setup, cloud, &pg, k, None, None)?;
        self.log(
            map,
            "query",
            k,
            found.first().map(|c| (c.keyframe, c.score)),
            None,
            t,
        );
        Ok(found)
    }

    /// Retrieval: the top-k by the map's global descriptor, among the
    /// keyframes within the prior's radius when there is one. `pg` is the
    /// scan's P_G, and `query` the prepared scan when the caller has it
    /// already (a learned map's descriptor is made from its features).
    /// The caller has checked `k` and the cloud (once per request).
    fn candidates(
        &self,
        setup: &MapSetup,
        cloud: &PointCloud,
        pg: &[f32],
        k: usize,
        near: Option<(nalgebra::Vector3<f64>, f64)>,
        query: Option<&PreparedScan>,
    ) -> Result<Vec<Candidate>> {
        let reloc = &setup.reloc;
        let key = match reloc
            .config
            .learned
            .as_ref()
            .filter(|_| setup.params().learned_retrieval())
        {
            None => QueryKey::Handcrafted(MapIndex::describe(setup.params(), cloud, pg)),
            Some(m) => {
                let prepared_here;
                let q = match query {
                    Some(q) => q,
                    None => {
                        prepared_here = reloc.prepare_with_ground(cloud, pg.to_vec())?;
                        &prepared_here
                    }
                };
                QueryKey::Learned(m.global_from_features(&q.features)?)
            }
        };
        // nothing under this lock may run on the compute pool: see
        // MapIndex::describe
        let index = read(&setup.entry.index);
        let found = index.query(key, k, near)?;
        Ok(found
            .into_iter()
            .filter_map(|c| {
                let (session, pose) = index.placed(c.id)?;
                Some(Candidate {
                    keyframe: c.id,
                    session,
                    score: c.distance as f64,
                    pose: pose.to_kitti(),
                    coarse_pose: c.coarse,
                })
            })
            .collect())
    }

    fn check_cloud(&self, cloud: &PointCloud) -> Result<()> {
        if cloud.len() > self.max_points {
            return Err(crate::io::too_many_points(cloud.len(), self.max_points));
        }
        cloud.validate()
    }

    /// Appends to the query log; a failure there never fails the request.
    fn log(
        &self,
        map: &str,
        kind: &str,
        k: usize,
        best: Option<(u64, f64)>,
        pose: Option<[f64; 12]>,
        t: Instant,
    ) {
        let entry = QueryLogEntry {
            pose,
            seq: 0,
            time: crate::store::now(),
            map: map.to_string(),
            kind: kind.to_string(),
            k: k as u32,
            best,
            ms: t.elapsed().as_secs_f64() * 1e3,
        };
        match self.store.log_query(entry) {
            Ok(_) => {}
            // the disk is within its reserve: history pauses, lookups go on
            // or the database is away: history pauses, lookups go on
            Err(e @ (Error::StorageFull(_) | Error::Unavailable(_))) => {
                tracing::debug!(error = %e, "query log")
            }
            Err(e) => tracing::warn!(error = %e, "query log"),
        }
    }

    /// The dashboard's query history, newest first, before cursor (a
    /// `seq`).
    pub fn queries(&self, paging: &Paging) -> Result<Page<QueryRecord>> {
        let (limit, before) = (paging.limit()?, paging.cursor_id()?);
        let items = self.store.queries(before, limit + 1)?;
        Ok(Page::cut(items, limit, |q| q.seq.to_string()).map(QueryRecord::from))
    }
}

/// Builds a map's tree with no lock held and swaps it in: all of its
/// buffer (`all`, at open), or once the buffer has outgrown the tree.
fn build_tree(entry: &MapEntry, all: bool) {
    let job = read(&entry.index).tree_job(all);
    if let Some(built) = job.and_then(places::PendingTree::build) {
        write(&entry.index).install(built);
    }
}

fn summary(m: &MapEntry) -> MapSummary {
    MapSummary {
        name: m.record.name.clone(),
        sensor: m.record.sensor.clone(),
        created: m.record.created,
        indexed_keyframes: read(&m.index).len(),
        params: m.params.clone(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_map_whose_index_is_held_does_not_hold_up_another() {
        let dir = tempfile::tempdir().unwrap();
        let svc = Arc::new(MapService::open(dir.path()).unwrap());
        svc.create_map("a", "hdl64").unwrap();
        svc.create_map("b", "hdl64").unwrap();
        let cloud = PointCloud::from_points(
            (0..2000)
                .map(|i| {
                    let a = i as f32 * 0.01;
                    [a.cos() * 8.0, a.sin() * 8.0, (i % 9) as f32 * 0.3]
                })
                .collect(),
        );
        // map a's index held for writing, as a completing session holds it
        let a = svc.entry("a").unwrap();
        let held = write(&a.index);
        let (tx, rx) = std::sync::mpsc::channel();
        let (s, c) = (svc.clone(), cloud.clone());
        std::thread::spawn(move || {
            let _ = tx.send(s.query("b", &c, Some(1)));
        });
        // generous: the query is milliseconds; a global lock never answers
        let b = rx
            .recv_timeout(std::time::Duration::from_secs(30))
            .expect("a query on map b waited for map a's lock");
        assert!(b.unwrap().is_empty());
        drop(held);
    }
}
