//! The map service: every operation of the server, whatever the transport.
//! gRPC and REST only translate to and from these calls (Qdrant's shape),
//! so behaviour, validation, defaults and errors live here once.
//!
//! One file an operation, each a short pipeline read top to bottom:
//!
//! - [`scan`]: the front half they all share: bytes → cloud → P_G →
//!   descriptors and the prepared scan;
//! - [`ingest`]: sessions, keyframes, uploads, completion;
//! - [`query`]: the top-k places for a scan;
//! - [`relocalize`]: the pose in the map frame, a batch at a time;
//! - [`listing`]: what dashboards read (maps, sessions, keyframes, tracks,
//!   the query log);
//! - [`anchor`]: an odometry-frame session put into the map frame by its
//!   loop closures and a pose graph, in the background;
//! - [`follow`]: a replica keeping up with a shared store;
//! - this file: the registry of maps and the state they share.
//!
//! Beside them: [`params`] (a map's schema), [`places`] (one map's place
//! index), [`tracks`], [`views`] (what the service answers) and [`config`].
//! The operation files call only this file and the layers below, never
//! each other.
//!
//! Each map has its own state behind its own lock: a session completing on
//! one map (its inserts, each key coded as it comes) never holds up
//! queries on another, nor its own for long. A map's
//! keyframes enter its index only when their session completes, so a
//! broken upload is never half-indexed.

pub mod anchor;
pub mod config;
mod entry;
pub mod follow;
pub mod ingest;
pub mod listing;
pub mod maps;
pub mod params;
pub mod places;
pub mod query;
pub mod relocalize;
pub mod scan;
pub mod tracks;
pub mod views;

use std::collections::HashMap;
use std::path::Path;
use std::sync::{Arc, RwLock};
use std::time::Instant;

use crate::descriptor::DescriptorKind;
use crate::error::{Error, Result};
use crate::learned::LearnedModel;
use crate::relocalize::RelocalizerConfig;
use crate::store::{QueryLogEntry, SledStore, Store};

pub use config::ServiceConfig;
pub use entry::MapSetup;
pub use ingest::{KeyframeSlot, Upload};
pub use params::{DescriptorParams, MapParams, ModelRef, Retrieval};
pub use relocalize::{PRIOR_RADIUS, Prior, Relocalization};
pub use scan::ScanBytes;
pub use tracks::{MAX_TRACK_POINTS, MapTracks, TRACK_POINTS, Track};
pub use views::{
    Alternative, Anchor, Candidate, KeyframeAdded, KeyframeEntry, KeyframeSummary, LoopClosure,
    MAX_PAGE, MapSummary, Page, Paging, QueryAnswer, QueryRecord, QueryTimingsMs, Relocalized,
    SensorSeen, Session, TimingsMs, UploadSummary,
};

use entry::{MapEntry, read};

/// Largest k a query may ask for.
pub const MAX_K: usize = 100;

/// The k of a query or relocalization that names none.
pub const DEFAULT_K: usize = 5;

/// The sensor of a map that names none.
pub const DEFAULT_SENSOR: &str = "hdl64";

/// The descriptor new maps get unless a request names one: RING, by the
/// place-recognition tables of `docs/benchmarks.md` (sim 08's reverse
/// loops above all).
pub const DEFAULT_DESCRIPTOR: DescriptorKind = DescriptorKind::Ring;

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
    /// Where the plans are computed (`service.engine`), and why not what
    /// was asked, when a device was not found.
    pub engine: crate::uot::EngineChoice,
    /// The model new maps are made with (`service.model`), and what they
    /// retrieve by (`service.retrieval`).
    model: Option<Arc<LearnedModel>>,
    retrieval: Retrieval,
    max_points: usize,
    max_sessions: usize,
    /// Anchoring's settings, its worker's bell and what it has done.
    anchor: crate::anchor::AnchorConfig,
    anchor_bell: Arc<anchor::Bell>,
    pub anchor_stats: anchor::AnchorStats,
    /// How long the index rebuild at open took (ms), and over how many.
    pub opened: (f64, usize),
}

/// Returns to the kernel the heap pages that a start-up freed.
///
/// The rebuild's reads (the placed records, sled's pages of them) were
/// allocated between the index's entries, so their free chunks sit inside
/// the heap, not at its top, and glibc keeps them: a replica of 1514
/// keyframes whose live heap fell by 2.8 MB (heaptrack) kept the same
/// resident memory until this. `malloc_trim` also releases free pages in
/// the middle of the heap (glibc 2.8 and later), in every arena.
fn give_back_freed_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: malloc_trim only inspects and releases free chunks of the
    // allocator Rust's global allocator uses, under glibc's own locks.
    unsafe {
        libc::malloc_trim(0);
    }
}

impl MapService {
    /// Opens the store at `path` and rebuilds every map's index from the
    /// keyframes of its complete sessions.
    pub fn open(path: &Path) -> Result<MapService> {
        Self::open_with(path, &ServiceConfig::default())
    }

    /// As [`MapService::open`], with limits.
    ///
    /// Once the indexes are rebuilt, the store is opened again
    /// ([`SledStore::reopened`]): sled would otherwise keep every placed
    /// record the rebuild read, about as much again as the index itself.
    pub fn open_with(path: &Path, config: &ServiceConfig) -> Result<MapService> {
        let store = SledStore::open_with_cache(path, config.cache_mib << 20)?;
        store.space.set_min_free(config.min_free_mib << 20);
        let store = Arc::new(store);
        let mut service = Self::open_store(store.clone(), config)?;
        drop(service.store);
        service.store = match Arc::try_unwrap(store) {
            // a store whose flush is refused (a write at start-up met a
            // full disk, which closes it to writes until a restart) is
            // served as it is, for reads, as it was before the reopen
            Ok(store) => match store.flush() {
                Ok(()) => {
                    let t = Instant::now();
                    let store = store.reopened()?;
                    let ms = t.elapsed().as_secs_f64() * 1e3;
                    tracing::info!(ms, "store reopened with an empty page cache");
                    Arc::new(store)
                }
                Err(e) => {
                    tracing::warn!(error = %e, "store not reopened: the rebuild's pages stay in sled's cache");
                    Arc::new(store)
                }
            },
            // nothing holds it at this point; were something to, the
            // rebuild's pages stay cached and nothing else changes
            Err(store) => store,
        };
        Ok(service)
    }

    /// The store `store` names (PostgreSQL when it has a `url`, else sled
    /// in `data`), opened, and the heap pages its start-up freed given
    /// back to the kernel: how a server opens its store.
    pub fn open_from(
        store: &crate::store::StoreConfig,
        data: &Path,
        config: &ServiceConfig,
    ) -> Result<MapService> {
        let service = match &store.url {
            Some(_) => Self::open_store(Arc::new(crate::store::PgStore::open(store)?), config)?,
            None => Self::open_with(data, config)?,
        };
        // once, after what frees the start-up's reads (the sled store's
        // reopen among them)
        give_back_freed_memory();
        Ok(service)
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
        let engine = crate::uot::Engine::choose(&config.engine)?;
        match &engine.fallback {
            Some(why) => {
                tracing::warn!(asked = %engine.asked, runs = %engine.runs, %why, "UOT engine: falling back to the CPU")
            }
            None => tracing::info!(runs = %engine.runs, "UOT engine"),
        }
        let head = store.change_head()?;
        let mut service = MapService {
            store,
            maps: RwLock::new(HashMap::new()),
            serves,
            followed: head.into(),
            change_lag_ms: 0.into(),
            reloc_config: RelocalizerConfig {
                engine: engine.engine.clone(),
                ..RelocalizerConfig::default()
            },
            engine,
            model,
            retrieval: config.retrieval,
            max_points: config.max_points,
            max_sessions: config.max_sessions,
            anchor: config.anchor.clone(),
            anchor_bell: Arc::new(anchor::Bell::default()),
            anchor_stats: anchor::AnchorStats::default(),
            opened: (0.0, 0),
        };
        let mut maps = HashMap::new();
        let mut total = 0;
        for record in service.store.maps()? {
            if service.serves(&record.name) {
                let entry = service.load(record)?;
                total += entry.indexed();
                maps.insert(entry.record.name.clone(), Arc::new(entry));
            }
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

    /// A map's state, its index rebuilt from the store.
    fn load(&self, record: crate::store::MapRecord) -> Result<MapEntry> {
        MapEntry::load(
            self.store.as_ref(),
            record,
            &self.reloc_config,
            self.model.as_ref(),
        )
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
        MapSetup::of(self.entry(map)?, self.store.clone()).map_err(Error::Unavailable)
    }

    /// A query's or relocalization's k, checked ([`DEFAULT_K`] when none).
    pub fn k_of(k: Option<usize>) -> Result<usize> {
        match k.unwrap_or(DEFAULT_K) {
            k @ 1..=MAX_K => Ok(k),
            k => Err(Error::InvalidArgument(format!("k = {k}: 1 to {MAX_K}"))),
        }
    }

    /// Appends to the query log; a failure there never fails the request.
    fn log(&self, map: &str, kind: &str, k: usize, answer: Logged, t: Instant) {
        let entry = QueryLogEntry {
            pose: answer.pose,
            seq: 0,
            time: crate::store::now(),
            map: map.to_string(),
            kind: kind.to_string(),
            k: k as u32,
            best: answer.best,
            ms: t.elapsed().as_secs_f64() * 1e3,
        };
        match self.store.log_query(entry) {
            Ok(_) => {}
            // the disk is within its reserve, or the database is away:
            // history pauses, lookups go on
            Err(e @ (Error::StorageFull(_) | Error::Unavailable(_))) => {
                tracing::debug!(error = %e, "query log")
            }
            Err(e) => tracing::warn!(error = %e, "query log"),
        }
    }

    /// Makes everything written so far durable (shutdown; the query log).
    pub fn flush(&self) -> Result<()> {
        self.store.flush()
    }
}

/// What the query log keeps of an answer: the best keyframe with its
/// score or confidence, and the pose found.
#[derive(Default)]
struct Logged {
    best: Option<(u64, f64)>,
    pose: Option<[f64; 12]>,
}
