//! The map service: every operation of the server, whatever the transport.
//!
//! gRPC and REST only translate to and from these calls (Qdrant's shape),
//! so behaviour, validation and errors live here once. A map's place index
//! lives in memory, rebuilt from the store at open; keyframes of a session
//! enter it only when the session completes, so a broken upload is never
//! half-indexed.

use std::collections::{BTreeMap, HashMap};
use std::path::Path;
use std::sync::{Arc, RwLock};
use std::time::Instant;

use serde::Serialize;

use crate::cloud::PointCloud;
use crate::descriptor::ring;
use crate::descriptor::{
    CoarsePose, DescriptorKind, GlobalDescriptor, RING_KEY, Ring, RingConfig, SC_KEY, ScanContext,
    ScanContextConfig,
};
use crate::error::{Error, Result};
use crate::ground::{GroundConfig, GroundProbability};
use crate::index::{PlaceIndex, QueryOptions};
use crate::learned::LearnedModel;
use crate::pose::Pose;
use crate::relocalize::{PreparedScan, RelocalizeJob, Relocalizer, RelocalizerConfig, Timings};
use crate::sim::SensorPreset;
use crate::store::records::{KeyframeMeta, QueryLogEntry};
use crate::store::{KeyframeRecord, MapRecord, PlacedRecord, SessionRecord, Store};

/// Largest k a query may ask for.
pub const MAX_K: usize = 100;

/// Largest page a listing returns.
pub const MAX_PAGE: usize = 1000;

/// Default prior radius (m) when a relocalization prior gives none.
pub const PRIOR_RADIUS: f64 = 25.0;

/// The descriptor new maps get unless a request names one: RING, by the
/// README's place-recognition tables (sim 08's reverse loops above all).
pub const DEFAULT_DESCRIPTOR: DescriptorKind = DescriptorKind::Ring;

/// The learned global descriptor's length.
const LEARNED_KEY: usize = 256;

/// What a learned map retrieves candidates by.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Retrieval {
    /// The model's NetVLAD descriptor (the model in place of both).
    Netvlad,
    /// Scan Context's, with the model's local features for the pose.
    ScanContext,
    /// RING's, with the model's local features for the pose: the default,
    /// since the learned descriptor is far behind the handcrafted ones on
    /// the README's tables (0.06 AP on sim 08's reverse loops), while its
    /// features register as well as FPFH.
    #[default]
    Ring,
}

impl Retrieval {
    /// The handcrafted descriptor this retrieval is, if it is one.
    pub fn handcrafted(self) -> Option<DescriptorKind> {
        match self {
            Retrieval::Netvlad => None,
            Retrieval::ScanContext => Some(DescriptorKind::ScanContext),
            Retrieval::Ring => Some(DescriptorKind::Ring),
        }
    }
}

/// A map's handcrafted global descriptor and its parameters, shown as
/// `params.descriptor` with its `kind`.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
#[serde(tag = "kind", rename_all = "kebab-case")]
pub enum DescriptorParams {
    ScanContext(ScanContextConfig),
    Ring(RingConfig),
}

impl DescriptorParams {
    /// A kind's parameters as this build makes them for new maps.
    pub fn new(kind: DescriptorKind) -> DescriptorParams {
        match kind {
            DescriptorKind::ScanContext => {
                DescriptorParams::ScanContext(ScanContextConfig::for_maps())
            }
            DescriptorKind::Ring => DescriptorParams::Ring(RingConfig::default()),
        }
    }

    pub fn kind(&self) -> DescriptorKind {
        match self {
            DescriptorParams::ScanContext(_) => DescriptorKind::ScanContext,
            DescriptorParams::Ring(_) => DescriptorKind::Ring,
        }
    }
}

/// Maps stored before RING have a `[descriptor]` table without a `kind`
/// (migration 5 adds it): that is Scan Context's configuration.
impl<'de> serde::Deserialize<'de> for DescriptorParams {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> std::result::Result<Self, D::Error> {
        use serde::de::Error as _;
        #[derive(serde::Deserialize)]
        #[serde(tag = "kind", rename_all = "kebab-case")]
        enum Tagged {
            ScanContext(ScanContextConfig),
            Ring(RingConfig),
        }
        let value = toml::Value::deserialize(d)?;
        let tagged = value.as_table().is_some_and(|t| t.contains_key("kind"));
        if tagged {
            Ok(
                match value.try_into::<Tagged>().map_err(D::Error::custom)? {
                    Tagged::ScanContext(c) => DescriptorParams::ScanContext(c),
                    Tagged::Ring(c) => DescriptorParams::Ring(c),
                },
            )
        } else {
            value
                .try_into::<ScanContextConfig>()
                .map(DescriptorParams::ScanContext)
                .map_err(D::Error::custom)
        }
    }
}

/// The learned model a map's keyframes were made with: they can only be
/// matched with the same weights.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelRef {
    /// Where the server loaded it from (`default`, a path).
    pub source: String,
    /// The digest of its weights.
    pub digest: String,
}

/// What a map's keyframes were made with, stored with the map (as TOML in
/// its record), so that a later build with other defaults still describes
/// and prepares the map's queries as it did its keyframes.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MapParams {
    /// The handcrafted global descriptor (`descriptor.kind`), which the
    /// place index holds unless a learned map retrieves by NetVLAD.
    pub descriptor: DescriptorParams,
    /// Voxel for keypoints, features and ICP (m).
    pub voxel: f32,
    pub keypoints: usize,
    pub upright_context: bool,
    /// Set when the keyframes carry a learned model's features and
    /// descriptor (FPFH and Scan Context otherwise).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub model: Option<ModelRef>,
    /// With a model: what candidates are retrieved by.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub retrieval: Option<Retrieval>,
}

impl Default for MapParams {
    fn default() -> Self {
        let r = RelocalizerConfig::default();
        MapParams {
            // what maps made before parameters were stored were made with;
            // new maps choose theirs in `create_map_with`
            descriptor: DescriptorParams::new(DescriptorKind::ScanContext),
            voxel: r.voxel,
            keypoints: r.keypoints,
            upright_context: r.upright_context,
            model: None,
            retrieval: None,
        }
    }
}

impl MapParams {
    /// Whether the place index holds learned descriptors.
    fn learned_retrieval(&self) -> bool {
        self.model.is_some() && self.retrieval.is_none_or(|r| r == Retrieval::Netvlad)
    }

    /// A map's stored parameters; maps made before they were stored get
    /// this build's, which are what made them.
    fn of(record: &MapRecord) -> Result<MapParams> {
        if record.params.trim().is_empty() {
            return Ok(MapParams::default());
        }
        let p: MapParams = toml::from_str(&record.params)
            .map_err(|e| Error::Store(format!("map {:?}: parameters: {e}", record.name)))?;
        match &p.descriptor {
            DescriptorParams::ScanContext(c) if c.rings != SC_KEY => Err(Error::Store(format!(
                "map {:?}: {} rings; the index is built for {SC_KEY}",
                record.name, c.rings
            ))),
            DescriptorParams::Ring(c) if c.frequencies != RING_KEY => Err(Error::Store(format!(
                "map {:?}: RING of {} frequencies; the index is built for {RING_KEY}",
                record.name, c.frequencies
            ))),
            _ => Ok(p),
        }
    }
}

/// A map's place index: Scan Context's ring keys or RING's invariant keys
/// (each re-ranked by its exact distance), or a learned model's NetVLAD
/// descriptors (ranked exhaustively: no tree pays at 256-d).
enum Places {
    ScanContext(Box<PlaceIndex<ScanContext, SC_KEY>>),
    Ring(Box<PlaceIndex<Ring, RING_KEY>>),
    Learned(Vec<(u64, Vec<f32>)>, HashMap<u64, usize>),
}

/// What a query is looked up by in [`Places`].
enum QueryKey<'a> {
    /// The scan and its P_G, for a handcrafted descriptor.
    Handcrafted(&'a PointCloud, &'a [f32]),
    Learned(Vec<f32>),
}

/// The top-k of a handcrafted index by the verified distance, with their
/// coarse poses: `candidates` from the key, re-ranked by the exact
/// distance, the best `verify` of those verified. Exhaustive when
/// `exclude` is set (a prior's radius leaves few).
fn handcrafted_query<G: GlobalDescriptor, const K: usize>(
    index: &PlaceIndex<G, K>,
    query: &G::Descriptor,
    k: usize,
    (candidates, verify): (usize, usize),
    exclude: Option<&(dyn Fn(u64) -> bool + Sync)>,
) -> Vec<crate::index::Candidate> {
    let opts = QueryOptions {
        k,
        candidates: candidates.max(k),
        exclude,
    };
    index.query_verified(query, opts, exclude.is_some(), verify.max(k))
}

impl Places {
    fn new(params: &MapParams) -> Places {
        if params.learned_retrieval() {
            return Places::Learned(Vec::new(), HashMap::new());
        }
        match &params.descriptor {
            DescriptorParams::ScanContext(c) => {
                Places::ScanContext(Box::new(PlaceIndex::new(ScanContext::new(c.clone()))))
            }
            DescriptorParams::Ring(c) => {
                Places::Ring(Box::new(PlaceIndex::new(Ring::new(c.clone()))))
            }
        }
    }

    fn len(&self) -> usize {
        match self {
            Places::ScanContext(i) => i.len(),
            Places::Ring(i) => i.len(),
            Places::Learned(v, _) => v.len(),
        }
    }

    fn contains(&self, id: u64) -> bool {
        match self {
            Places::ScanContext(i) => i.contains(id),
            Places::Ring(i) => i.contains(id),
            Places::Learned(_, by_id) => by_id.contains_key(&id),
        }
    }

    fn insert(&mut self, kf: PlacedRecord) -> Result<()> {
        match self {
            Places::ScanContext(i) => i.insert(kf.id, kf.descriptor),
            Places::Ring(i) => {
                let ring = kf.ring.ok_or_else(|| {
                    Error::Store(format!("keyframe {} of a RING map has no RING", kf.id))
                })?;
                i.insert(kf.id, ring)
            }
            Places::Learned(v, by_id) => {
                if kf.global.len() != LEARNED_KEY || kf.global.iter().any(|x| !x.is_finite()) {
                    return Err(Error::Store(format!(
                        "keyframe {}: a learned descriptor of {} values, not {LEARNED_KEY}",
                        kf.id,
                        kf.global.len()
                    )));
                }
                if by_id.insert(kf.id, v.len()).is_some() {
                    return Err(Error::InvalidArgument(format!(
                        "keyframe {} is already indexed",
                        kf.id
                    )));
                }
                v.push((kf.id, kf.global));
                Ok(())
            }
        }
    }

    fn rebuild(&mut self) {
        match self {
            Places::ScanContext(i) => i.rebuild(),
            Places::Ring(i) => i.rebuild(),
            Places::Learned(..) => {}
        }
    }

    /// The `k` nearest, among those `exclude` lets through (exhaustive
    /// when it is set: a prior's radius leaves few).
    fn query(
        &self,
        key: QueryKey<'_>,
        k: usize,
        exclude: Option<&(dyn Fn(u64) -> bool + Sync)>,
    ) -> Result<Vec<crate::index::Candidate>> {
        match (self, key) {
            (Places::ScanContext(i), QueryKey::Handcrafted(cloud, pg)) => {
                let d = i.descriptor.describe(cloud, Some(pg));
                Ok(handcrafted_query(i, &d, k, ((k * 2).max(10), k), exclude))
            }
            (Places::Ring(i), QueryKey::Handcrafted(cloud, pg)) => {
                let d = i.descriptor.describe(cloud, Some(pg));
                let knobs = (ring::KEY_CANDIDATES, ring::VERIFIED);
                Ok(handcrafted_query(i, &d, k, knobs, exclude))
            }
            (Places::Learned(v, _), QueryKey::Learned(q)) => {
                let mut out: Vec<crate::index::Candidate> = v
                    .iter()
                    .filter(|(id, _)| exclude.is_none_or(|f| !f(*id)))
                    .map(|(id, g)| crate::index::Candidate {
                        id: *id,
                        distance: crate::learned::descriptor_distance(&q, g),
                        yaw: None,
                        coarse: None,
                    })
                    .collect();
                out.sort_by(|a, b| a.distance.total_cmp(&b.distance).then(a.id.cmp(&b.id)));
                out.truncate(k);
                Ok(out)
            }
            _ => Err(Error::InvalidArgument(
                "a query described for the other kind of index".into(),
            )),
        }
    }
}

/// One map's in-memory state.
struct MapState {
    record: MapRecord,
    params: MapParams,
    index: Places,
    /// Keyframe id → (session, map pose), for indexed keyframes.
    placed: HashMap<u64, (u64, Pose)>,
}

/// A retrieval answer.
#[derive(Debug, Clone, Serialize, utoipa::ToSchema)]
pub struct Candidate {
    pub keyframe: u64,
    pub session: u64,
    /// The score the candidates are ranked by, lower is closer: the
    /// descriptor's distance in [0, 1] (RING: (1 − the best normalised
    /// correlation) / 2; Scan Context: 1 − the mean column cosine; NetVLAD:
    /// (1 − cos) / 2), plus for RING its verification (0.02 a metre of
    /// coarse translation), which can take it past 1.
    pub score: f64,
    /// The keyframe's LiDAR pose in the map frame (KITTI's 12 numbers).
    pub pose: [f64; 12],
    /// Where the query's sensor sits in the keyframe's frame, coarsely:
    /// the yaw (radians, query frame → keyframe frame), and x/y (m) where
    /// the descriptor gives them (RING; null for Scan Context). None for
    /// NetVLAD. The relocalizer starts from it.
    pub coarse_pose: Option<CoarsePose>,
}

/// A relocalization answer: the query scan's pose in the map frame.
#[derive(Debug, Clone, Serialize, utoipa::ToSchema)]
pub struct Relocalized {
    pub pose: [f64; 12],
    pub confidence: f64,
    pub keyframe: u64,
    /// The other candidates, best first, as (keyframe, pose, confidence).
    pub alternatives: Vec<Alternative>,
    pub timings_ms: TimingsMs,
}

#[derive(Debug, Clone, Serialize, utoipa::ToSchema)]
pub struct Alternative {
    pub keyframe: u64,
    pub pose: [f64; 12],
    pub confidence: f64,
}

#[derive(Debug, Clone, Serialize, Default, utoipa::ToSchema)]
pub struct TimingsMs {
    /// P_G, the global descriptor and the index search.
    pub retrieval_ms: f64,
    /// Reading the candidates' keyframes from the store.
    pub load_ms: f64,
    pub prepare_ms: f64,
    pub uot_ms: f64,
    pub pose_ms: f64,
    pub icp_ms: f64,
    /// Time spent waiting in the batcher before the batch ran.
    pub queue_ms: f64,
    /// Requests that shared this one's batched UOT call (1 alone).
    pub batch_size: usize,
    pub total_ms: f64,
}

/// Where a vehicle thinks it is: narrows the candidates to keyframes
/// within `radius` and seeds the heading.
#[derive(Debug, Clone, Copy)]
pub struct Prior {
    /// The LiDAR pose in the map frame.
    pub pose: Pose,
    pub radius: f64,
}

/// One relocalization request, as the batcher queues it.
pub struct RelocalizeRequest {
    pub map: String,
    pub cloud: PointCloud,
    pub k: usize,
    pub prior: Option<Prior>,
}

/// A keyframe as listings and `GetKeyframe` show it (no bulk arrays).
#[derive(Debug, Clone, Serialize, utoipa::ToSchema)]
pub struct KeyframeSummary {
    pub id: u64,
    pub session: u64,
    pub pose: [f64; 12],
    pub time: f64,
    pub keypoints: usize,
    pub cloud_points: usize,
    pub feature_dim: u32,
    /// The global descriptor's invariant key, which the index's tree holds
    /// (Scan Context's ring key, or RING's per-frequency means).
    pub ring_key: Vec<f32>,
    pub mean_ground_probability: f64,
    /// A fingerprint of the stored record (see [`Store::keyframe_digest`]).
    pub digest: String,
    /// In the place index (its session is complete).
    pub indexed: bool,
}

/// A keyframe just stored: its id, and its stored bytes' digest (what the
/// keyframe listings and `GetKeyframe` will say of it).
#[derive(Debug, Clone)]
pub struct KeyframeAdded {
    pub id: u64,
    pub digest: String,
}

/// A keyframe in a session listing.
#[derive(Debug, Clone, Serialize, utoipa::ToSchema)]
pub struct KeyframeEntry {
    pub id: u64,
    pub time: f64,
    pub digest: String,
    pub indexed: bool,
}

/// A session's path for a bird's-eye plot: its keyframes' positions in
/// the map frame, in id order, thinned evenly when there are many.
#[derive(Debug, Clone, Serialize, utoipa::ToSchema)]
pub struct Track {
    pub session: u64,
    pub complete: bool,
    /// Keyframes the session holds (before thinning).
    pub keyframes: usize,
    /// `[id, x, y, yaw]` a keyframe: metres and radians, map frame.
    pub points: Vec<[f64; 4]>,
}

/// A map's tracks and their extent, for the dashboard.
#[derive(Debug, Clone, Serialize, utoipa::ToSchema)]
pub struct MapTracks {
    pub map: String,
    pub tracks: Vec<Track>,
    /// `[min x, min y, max x, max y]` over every keyframe (not only those drawn).
    pub bounds: Option<[f64; 4]>,
    /// Every how many keyframes a track keeps (1: all), besides its last.
    pub stride: usize,
    /// Set when later sessions were left out to keep within `max_points`.
    pub truncated: bool,
}

/// Points a track of `n` keeps at `stride`: every stride-th, and the last.
fn thinned_len(n: usize, stride: usize) -> usize {
    if n == 0 {
        0
    } else {
        n.div_ceil(stride) + usize::from(!(n - 1).is_multiple_of(stride))
    }
}

/// Every `stride`-th point and the last, so that a thinned path still
/// reaches its end.
fn thin(points: Vec<[f64; 4]>, stride: usize) -> Vec<[f64; 4]> {
    let last = points.len().checked_sub(1);
    points
        .into_iter()
        .enumerate()
        .filter(|(i, _)| i % stride == 0 || Some(*i) == last)
        .map(|(_, p)| p)
        .collect()
}

/// The most points a tracks answer carries unless asked otherwise.
pub const TRACK_POINTS: usize = 5000;
/// The most it ever carries.
pub const MAX_TRACK_POINTS: usize = 100_000;

/// A page of a listing and the cursor of the next (none at the end).
#[derive(Debug, Clone, Serialize)]
pub struct Page<T> {
    pub items: Vec<T>,
    pub next_cursor: Option<String>,
}

/// Cuts a listing sorted by `key` into the page after `cursor`.
fn page<T>(
    items: Vec<T>,
    key: impl Fn(&T) -> String,
    limit: usize,
    cursor: Option<&str>,
) -> Result<Page<T>> {
    if limit == 0 || limit > MAX_PAGE {
        return Err(Error::InvalidArgument(format!(
            "limit = {limit}: 1 to {MAX_PAGE}"
        )));
    }
    let mut rest: Vec<T> = items
        .into_iter()
        .filter(|t| cursor.is_none_or(|c| key(t).as_str() > c))
        .collect();
    let next_cursor = if rest.len() > limit {
        rest.truncate(limit);
        rest.last().map(&key)
    } else {
        None
    };
    Ok(Page {
        items: rest,
        next_cursor,
    })
}

/// A map and its size.
#[derive(Debug, Clone, Serialize, utoipa::ToSchema)]
pub struct MapSummary {
    pub name: String,
    pub sensor: String,
    pub created: f64,
    pub indexed_keyframes: usize,
    /// What its keyframes are made with.
    #[schema(value_type = Object)]
    pub params: MapParams,
}

/// The service's own limits (the transports add theirs).
#[derive(Debug, Clone, serde::Deserialize, serde::Serialize)]
#[serde(default, deny_unknown_fields)]
pub struct ServiceConfig {
    /// Points a scan may have.
    pub max_points: usize,
    /// Sessions a map may have.
    pub max_sessions: usize,
    /// The store's page cache (MiB).
    pub cache_mib: u64,
    /// Free disk (MiB) below which writes are refused (507 /
    /// RESOURCE_EXHAUSTED) so that the store never meets a full disk; 0
    /// turns the check off.
    pub min_free_mib: u64,
    /// A trained model (`placemap train`'s OUT, or `default`): maps
    /// created from now on use its features and descriptor. Maps made
    /// without one, or with another, keep what they were made with.
    pub model: Option<String>,
    /// With a model: `netvlad` (its descriptor, the default) or
    /// `scan-context` (Scan Context's retrieval, the model's features for
    /// the pose), for maps created from now on.
    pub retrieval: Retrieval,
}

impl Default for ServiceConfig {
    fn default() -> Self {
        ServiceConfig {
            max_points: 2_000_000,
            max_sessions: 100_000,
            cache_mib: crate::store::DEFAULT_CACHE >> 20,
            min_free_mib: 512,
            model: None,
            retrieval: Retrieval::default(),
        }
    }
}

pub struct MapService {
    store: Store,
    maps: RwLock<HashMap<String, MapState>>,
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

fn sensor_named(name: &str) -> Result<SensorPreset> {
    match name {
        "hdl64" => Ok(SensorPreset::Hdl64),
        "os1-128" => Ok(SensorPreset::Os1_128),
        other => Err(Error::InvalidArgument(format!(
            "sensor {other:?}: hdl64 or os1-128"
        ))),
    }
}

impl MapService {
    /// Opens the store at `path` and rebuilds every map's index from the
    /// keyframes of its complete sessions.
    pub fn open(path: &Path) -> Result<MapService> {
        Self::open_with(path, &ServiceConfig::default())
    }

    /// As [`MapService::open`], with limits.
    pub fn open_with(path: &Path, config: &ServiceConfig) -> Result<MapService> {
        let t = Instant::now();
        let model = config
            .model
            .as_deref()
            .map(LearnedModel::load)
            .transpose()?;
        if let Some(m) = &model {
            tracing::info!(model = %m.source, digest = %m.digest, "learned model loaded");
        }
        let store = Store::open_with_cache(path, config.cache_mib << 20)?;
        store.space.set_min_free(config.min_free_mib << 20);
        let mut maps = HashMap::new();
        let mut total = 0;
        for record in store.maps()? {
            let state = MapService::rebuild(&store, record)?;
            total += state.index.len();
            maps.insert(state.record.name.clone(), state);
        }
        let ms = t.elapsed().as_secs_f64() * 1e3;
        tracing::info!(keyframes = total, ms, "indexes rebuilt from the store");
        Ok(MapService {
            store,
            maps: RwLock::new(maps),
            reloc_config: RelocalizerConfig::default(),
            model,
            retrieval: config.retrieval,
            max_points: config.max_points,
            max_sessions: config.max_sessions,
            opened: (ms, total),
        })
    }

    fn rebuild(store: &Store, record: MapRecord) -> Result<MapState> {
        let complete: std::collections::HashSet<u64> = store
            .sessions(record.id)?
            .into_iter()
            .filter(|s| s.complete)
            .map(|s| s.id)
            .collect();
        let params = MapParams::of(&record)?;
        let mut state = MapState {
            index: Places::new(&params),
            placed: HashMap::new(),
            params,
            record,
        };
        for kf in store.placed(state.record.id) {
            let kf = kf?;
            if complete.contains(&kf.session) {
                state.placed.insert(kf.id, (kf.session, kf.map_pose()));
                state.index.insert(kf)?;
            }
        }
        state.index.rebuild();
        Ok(state)
    }

    fn read(&self) -> std::sync::RwLockReadGuard<'_, HashMap<String, MapState>> {
        // a panic elsewhere poisons the lock, not the data: keep serving
        self.maps.read().unwrap_or_else(|e| e.into_inner())
    }

    fn write(&self) -> std::sync::RwLockWriteGuard<'_, HashMap<String, MapState>> {
        self.maps.write().unwrap_or_else(|e| e.into_inner())
    }

    fn map_id(&self, name: &str) -> Result<u64> {
        self.read()
            .get(name)
            .map(|m| m.record.id)
            .ok_or_else(|| Error::NotFound(format!("map {name:?}")))
    }

    /// A map's sensor, parameters and relocalizer.
    fn setup(&self, map: &str) -> Result<(u64, MapParams, Relocalizer)> {
        let (id, sensor, params) = {
            let maps = self.read();
            let m = maps
                .get(map)
                .ok_or_else(|| Error::NotFound(format!("map {map:?}")))?;
            (m.record.id, m.record.sensor.clone(), m.params.clone())
        };
        let mut config = RelocalizerConfig {
            ground: GroundConfig::preset(sensor_named(&sensor)?),
            voxel: params.voxel,
            keypoints: params.keypoints,
            upright_context: params.upright_context,
            ..self.reloc_config.clone()
        };
        if let Some(want) = &params.model {
            let model = self
                .model
                .as_ref()
                .filter(|m| m.digest == want.digest)
                .ok_or_else(|| {
                    Error::Unavailable(format!(
                        "map {map:?} was built with the model {} ({}); this server runs {}",
                        want.source,
                        want.digest,
                        self.model.as_ref().map_or("none".to_string(), |m| format!(
                            "{} ({})",
                            m.source, m.digest
                        ))
                    ))
                })?;
            config = RelocalizerConfig {
                keypoints: params.keypoints,
                ..config.with_model(model.clone())
            };
        }
        Ok((id, params, Relocalizer::new(config)))
    }

    /// A map with this build's default descriptor.
    pub fn create_map(&self, name: &str, sensor: &str) -> Result<MapSummary> {
        self.create_map_with(name, sensor, None)
    }

    /// A map whose global descriptor is `descriptor` (the default when
    /// none). With a model, the map retrieves by `service.retrieval`; a
    /// handcrafted retrieval is the named descriptor when there is one.
    pub fn create_map_with(
        &self,
        name: &str,
        sensor: &str,
        descriptor: Option<DescriptorKind>,
    ) -> Result<MapSummary> {
        sensor_named(sensor)?;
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
            .map_err(|e| Error::InvalidArgument(format!("map parameters: {e}")))?;
        let record = self.store.create_map(name, sensor, &text)?;
        let state = MapState {
            index: Places::new(&params),
            placed: HashMap::new(),
            params,
            record,
        };
        let summary = summary(&state);
        self.write().insert(name.to_string(), state);
        Ok(summary)
    }

    pub fn maps(&self) -> Vec<MapSummary> {
        let mut v: Vec<MapSummary> = self.read().values().map(summary).collect();
        v.sort_by(|a, b| a.name.cmp(&b.name));
        v
    }

    pub fn map(&self, name: &str) -> Result<MapSummary> {
        self.read()
            .get(name)
            .map(summary)
            .ok_or_else(|| Error::NotFound(format!("map {name:?}")))
    }

    pub fn delete_map(&self, name: &str) -> Result<()> {
        self.store.delete_map(name)?;
        self.write().remove(name);
        Ok(())
    }

    /// A page of maps by name, after `cursor` (a name).
    pub fn maps_page(&self, limit: usize, cursor: Option<&str>) -> Result<Page<MapSummary>> {
        page(self.maps(), |m| m.name.clone(), limit, cursor)
    }

    /// A page of a map's sessions by id, after `cursor` (an id). Ids are
    /// zero-padded in the cursor so that they sort as numbers.
    pub fn sessions_page(
        &self,
        map: &str,
        limit: usize,
        cursor: Option<&str>,
    ) -> Result<Page<SessionRecord>> {
        let cursor = cursor
            .map(|c| {
                c.parse::<u64>()
                    .map(|v| format!("{v:020}"))
                    .map_err(|_| Error::InvalidArgument(format!("cursor {c:?}")))
            })
            .transpose()?;
        let mut p = page(
            self.sessions(map)?,
            |s| format!("{:020}", s.id),
            limit,
            cursor.as_deref(),
        )?;
        p.next_cursor = p.next_cursor.map(|c| c.trim_start_matches('0').to_string());
        Ok(p)
    }

    /// One keyframe, without its bulk arrays.
    pub fn keyframe(&self, map: &str, id: u64) -> Result<KeyframeSummary> {
        let (map_id, params, _) = self.setup(map)?;
        let kf = self.store.keyframe(map_id, id)?;
        let pg = &kf.ground_prob;
        Ok(KeyframeSummary {
            id: kf.id,
            session: kf.session,
            pose: kf.pose,
            time: kf.time,
            keypoints: kf.keypoints.len(),
            cloud_points: kf.cloud.len(),
            feature_dim: kf.dim,
            ring_key: match &params.descriptor {
                DescriptorParams::ScanContext(c) => {
                    ScanContext::new(c.clone()).key(&kf.descriptor).to_vec()
                }
                DescriptorParams::Ring(_) => kf.ring.map(|r| r.key).unwrap_or_default(),
            },
            mean_ground_probability: pg.iter().map(|&v| v as f64).sum::<f64>()
                / pg.len().max(1) as f64,
            digest: self.store.keyframe_digest(map_id, id)?,
            indexed: self.is_indexed(map, id),
        })
    }

    fn is_indexed(&self, map: &str, id: u64) -> bool {
        self.read().get(map).is_some_and(|m| m.index.contains(id))
    }

    /// Every session's keyframe positions, at most `max_points` in all:
    /// one pass over the small placed records, never the scans.
    pub fn tracks(&self, map: &str, max_points: usize) -> Result<MapTracks> {
        if max_points == 0 || max_points > MAX_TRACK_POINTS {
            return Err(Error::InvalidArgument(format!(
                "max_points = {max_points}: 1 to {MAX_TRACK_POINTS}"
            )));
        }
        let map_id = self.map_id(map)?;
        let mut by_session: BTreeMap<u64, Vec<[f64; 4]>> = BTreeMap::new();
        let mut bounds: Option<[f64; 4]> = None;
        for placed in self.store.placed(map_id) {
            let placed = placed?;
            let pose = Pose::from_kitti(&placed.pose);
            let t = pose.translation();
            let b = bounds.get_or_insert([t.x, t.y, t.x, t.y]);
            *b = [b[0].min(t.x), b[1].min(t.y), b[2].max(t.x), b[3].max(t.y)];
            by_session.entry(placed.session).or_default().push([
                placed.id as f64,
                t.x,
                t.y,
                pose.yaw(),
            ]);
        }
        let mut all: Vec<(SessionRecord, Vec<[f64; 4]>)> = self
            .store
            .sessions(map_id)?
            .into_iter()
            .map(|session| {
                let mut points = by_session.remove(&session.id).unwrap_or_default();
                points.sort_by(|a, b| a[0].total_cmp(&b[0]));
                (session, points)
            })
            .collect();
        // one stride for all, so that every session keeps its share: the
        // least that fits, counting the ends each track keeps
        let total: usize = all.iter().map(|(_, p)| p.len()).sum();
        let longest = all.iter().map(|(_, p)| p.len()).max().unwrap_or(1);
        let drawn = |stride: usize| -> usize {
            all.iter().map(|(_, p)| thinned_len(p.len(), stride)).sum()
        };
        let mut stride = total.div_ceil(max_points).max(1);
        while stride < longest && drawn(stride) > max_points {
            stride += 1;
        }
        let mut tracks = Vec::new();
        let mut budget = max_points;
        let mut truncated = false;
        for (session, points) in all.drain(..) {
            let n = thinned_len(points.len(), stride);
            if n > budget {
                // more sessions than the budget has room for
                truncated = true;
                break;
            }
            budget -= n;
            tracks.push(Track {
                session: session.id,
                complete: session.complete,
                keyframes: points.len(),
                points: thin(points, stride),
            });
        }
        Ok(MapTracks {
            map: map.to_string(),
            tracks,
            bounds,
            stride,
            truncated,
        })
    }

    /// A page of a session's keyframes by id, after `cursor` (an id).
    pub fn session_keyframes(
        &self,
        map: &str,
        session: u64,
        limit: usize,
        cursor: Option<&str>,
    ) -> Result<Page<KeyframeEntry>> {
        if limit == 0 || limit > MAX_PAGE {
            return Err(Error::InvalidArgument(format!(
                "limit = {limit}: 1 to {MAX_PAGE}"
            )));
        }
        let map_id = self.map_id(map)?;
        self.store.session(map_id, session)?;
        let after = cursor
            .map(|c| {
                c.parse::<u64>()
                    .map_err(|_| Error::InvalidArgument(format!("cursor {c:?}")))
            })
            .transpose()?;
        let ids: Vec<u64> = self
            .store
            .session_keyframes(map_id, session)?
            .into_iter()
            .filter(|&id| after.is_none_or(|a| id > a))
            .collect();
        let mut items = Vec::new();
        for &id in ids.iter().take(limit) {
            // the small record for the time; the digest from the stored bytes
            let kf = self.store.placed_one(map_id, id)?;
            items.push(KeyframeEntry {
                id,
                time: kf.time,
                digest: self.store.keyframe_digest(map_id, id)?,
                indexed: self.is_indexed(map, id),
            });
        }
        let next_cursor = (ids.len() > limit)
            .then(|| items.last().map(|k| k.id.to_string()))
            .flatten();
        Ok(Page { items, next_cursor })
    }

    /// Makes everything written so far durable (shutdown; the query log).
    pub fn flush(&self) -> Result<()> {
        self.store.flush()
    }

    /// The store's disk: free bytes, the reserve, and whether writes go.
    pub fn space(&self) -> crate::store::space::SpaceState {
        self.store.space.state()
    }

    /// Indexed keyframes over all maps, and maps.
    pub fn sizes(&self) -> (usize, usize) {
        let maps = self.read();
        (maps.values().map(|m| m.index.len()).sum(), maps.len())
    }

    pub fn start_session(&self, map: &str, source: &str) -> Result<SessionRecord> {
        let id = self.map_id(map)?;
        let n = self.store.sessions(id)?.len();
        if n >= self.max_sessions {
            return Err(Error::Exhausted(format!(
                "map {map:?} has {n} sessions, the most allowed (service.max_sessions)"
            )));
        }
        self.store.create_session(id, source)
    }

    pub fn sessions(&self, map: &str) -> Result<Vec<SessionRecord>> {
        self.store.sessions(self.map_id(map)?)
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
        let (map_id, params, reloc) = self.setup(map)?;
        self.check_cloud(cloud)?;
        let mut g = GroundProbability::new(reloc.config.ground.clone())?;
        let pg = g.estimate(cloud);
        let descriptor = match &params.descriptor {
            DescriptorParams::ScanContext(c) => {
                (ScanContext::new(c.clone()).describe(cloud, Some(&pg)), None)
            }
            DescriptorParams::Ring(c) => (
                Default::default(),
                Some(Ring::new(c.clone()).describe(cloud, Some(&pg))),
            ),
        };
        let prepared = reloc.prepare_with_ground(cloud, pg)?;
        let global = match &reloc.config.learned {
            Some(m) => m.global_from_features(&prepared.features)?,
            None => Vec::new(),
        };
        let meta = KeyframeMeta {
            id: self.store.next_id()?,
            map: map_id,
            session,
            pose,
            time,
        };
        let kf = KeyframeRecord::new(meta, descriptor, global, &prepared);
        let (_, digest) = self.store.add_keyframe(&kf)?;
        Ok(KeyframeAdded { id: kf.id, digest })
    }

    /// Completes a session: its keyframes enter the map's index.
    pub fn complete_session(&self, map: &str, session: u64) -> Result<SessionRecord> {
        let map_id = self.map_id(map)?;
        let s = self.store.complete_session(map_id, session)?;
        let ids = self.store.session_keyframes(map_id, session)?;
        // the small placed records (pose, descriptor), never the full
        // keyframes: a 1514-keyframe session once decoded 820 MB here at
        // once, and the process kept it
        let placed: Vec<PlacedRecord> = ids
            .iter()
            .map(|&id| self.store.placed_one(map_id, id))
            .collect::<Result<_>>()?;
        let mut maps = self.write();
        let state = maps
            .get_mut(map)
            .ok_or_else(|| Error::NotFound(format!("map {map:?}")))?;
        for kf in placed {
            if !state.index.contains(kf.id) {
                state.placed.insert(kf.id, (kf.session, kf.map_pose()));
                state.index.insert(kf)?;
            }
        }
        Ok(s)
    }

    fn check_k(k: usize) -> Result<()> {
        if (1..=MAX_K).contains(&k) {
            Ok(())
        } else {
            Err(Error::InvalidArgument(format!("k = {k}: 1 to {MAX_K}")))
        }
    }

    /// The top-k keyframes for a scan, by Scan Context (or the map's
    /// learned descriptor).
    pub fn query(&self, map: &str, cloud: &PointCloud, k: usize) -> Result<Vec<Candidate>> {
        let t = Instant::now();
        Self::check_k(k)?;
        self.check_cloud(cloud)?;
        let setup = self.setup(map)?;
        let pg = GroundProbability::new(setup.2.config.ground.clone())?.estimate(cloud);
        let found = self.candidates(map, &setup, cloud, &pg, k, None, None)?;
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

    /// Retrieval: the top-k by Scan Context (or the map's learned
    /// descriptor), among the keyframes within the prior's radius when
    /// there is one (searched exhaustively then, since a radius leaves
    /// few). `setup` is the map's ([`MapService::setup`]), `pg` the scan's
    /// P_G, and `query` the prepared scan when the caller has it already.
    /// The caller has checked `k` and the cloud (once per request).
    #[allow(clippy::too_many_arguments)]
    fn candidates(
        &self,
        map: &str,
        (_, params, reloc): &(u64, MapParams, Relocalizer),
        cloud: &PointCloud,
        pg: &[f32],
        k: usize,
        prior: Option<&Prior>,
        query: Option<&PreparedScan>,
    ) -> Result<Vec<Candidate>> {
        let key = match reloc
            .config
            .learned
            .as_ref()
            .filter(|_| params.learned_retrieval())
        {
            None => QueryKey::Handcrafted(cloud, pg),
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
        let maps = self.read();
        let state = maps
            .get(map)
            .ok_or_else(|| Error::NotFound(format!("map {map:?}")))?;
        let far = prior.map(|p| {
            let at = p.pose.0.translation.vector;
            move |id: u64| {
                state
                    .placed
                    .get(&id)
                    .is_none_or(|(_, q)| (q.0.translation.vector - at).norm() > p.radius)
            }
        });
        let exclude = far.as_ref().map(|f| f as &(dyn Fn(u64) -> bool + Sync));
        let found = state.index.query(key, k, exclude)?;
        Ok(found
            .into_iter()
            .filter_map(|c| {
                let &(session, pose) = state.placed.get(&c.id)?;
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
            return Err(Error::InvalidArgument(format!(
                "a scan of {} points: at most {}",
                cloud.len(),
                self.max_points
            )));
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
            Err(e @ Error::StorageFull(_)) => tracing::debug!(error = %e, "query log"),
            Err(e) => tracing::warn!(error = %e, "query log"),
        }
    }

    /// The dashboard's query history, newest first, before cursor `before`.
    pub fn queries(&self, limit: usize, before: Option<u64>) -> Result<Page<QueryLogEntry>> {
        if limit == 0 || limit > MAX_PAGE {
            return Err(Error::InvalidArgument(format!(
                "limit = {limit}: 1 to {MAX_PAGE}"
            )));
        }
        let mut items = self.store.queries(before, limit + 1)?;
        let next_cursor = if items.len() > limit {
            items.truncate(limit);
            items.last().map(|q| q.seq.to_string())
        } else {
            None
        };
        Ok(Page { items, next_cursor })
    }

    /// The scan's pose in the map frame: the top-k candidates registered
    /// in one batch, the most confident first.
    pub fn relocalize(&self, map: &str, cloud: &PointCloud, k: usize) -> Result<Relocalized> {
        let req = RelocalizeRequest {
            map: map.to_string(),
            cloud: cloud.clone(),
            k,
            prior: None,
        };
        self.relocalize_batch(vec![req])
            .pop()
            .unwrap_or_else(|| Err(Error::Unavailable("empty batch".into())))
    }

    /// Several relocalizations at once, answers in request order. Each
    /// request's retrieval and preparation run in parallel; then all their
    /// candidates share one UOT call.
    pub fn relocalize_batch(&self, requests: Vec<RelocalizeRequest>) -> Vec<Result<Relocalized>> {
        use rayon::prelude::*;
        let batch = requests.len();
        let staged: Vec<Result<Staged>> = requests.par_iter().map(|r| self.stage(r)).collect();
        let ok: Vec<&Staged> = staged.iter().filter_map(|s| s.as_ref().ok()).collect();
        let refs: Vec<Vec<&PreparedScan>> =
            ok.iter().map(|s| s.prepared.iter().collect()).collect();
        let jobs: Vec<RelocalizeJob<'_>> = ok
            .iter()
            .zip(&refs)
            .map(|(s, cands)| RelocalizeJob {
                query: &s.query,
                candidates: cands,
                hints: &s.hints,
            })
            .collect();
        // one solver call for the whole batch; the relocalizer's sensor only
        // shapes `prepare`, done above, so any request's will do
        let solved = match ok.first() {
            None => Ok(Vec::new()),
            Some(s) => s.reloc.relocalize_many(&jobs),
        };
        let mut solved = match solved {
            Ok(v) => v.into_iter(),
            Err(e) => {
                let msg = e.to_string();
                return staged
                    .into_iter()
                    .map(|s| s.and(Err(Error::InvalidArgument(msg.clone()))))
                    .collect();
            }
        };
        staged
            .into_iter()
            .zip(&requests)
            .map(|(s, req)| {
                let s = s?;
                let (answers, timings) = solved.next().unwrap_or_default();
                let t0 = s.t0;
                let out = s.answer(answers, timings, batch);
                let best = out.as_ref().ok().map(|r| (r.keyframe, r.confidence));
                let pose = out.as_ref().ok().map(|r| r.pose);
                self.log(&req.map, "relocalize", req.k, best, pose, t0);
                out
            })
            .collect()
    }

    /// Retrieval, loading and preparation for one request of a batch.
    fn stage(&self, r: &RelocalizeRequest) -> Result<Staged> {
        let t0 = Instant::now();
        let mut tm = TimingsMs::default();
        Self::check_k(r.k)?;
        self.check_cloud(&r.cloud)?;
        let setup = self.setup(&r.map)?;
        let (map_id, _, reloc) = &setup;
        // P_G once, for the descriptor and for the keypoints
        let t = Instant::now();
        let mut g = GroundProbability::new(reloc.config.ground.clone())?;
        let pg = g.estimate(&r.cloud);
        let ground_ms = t.elapsed().as_secs_f64() * 1e3;
        // the query's keypoints and features first: a learned map's
        // descriptor is made from them
        let t = Instant::now();
        let query = reloc.prepare_with_ground(&r.cloud, pg.clone())?;
        tm.prepare_ms = t.elapsed().as_secs_f64() * 1e3;
        let t = Instant::now();
        let candidates = self.candidates(
            &r.map,
            &setup,
            &r.cloud,
            &pg,
            r.k,
            r.prior.as_ref(),
            Some(&query),
        )?;
        tm.retrieval_ms = ground_ms + t.elapsed().as_secs_f64() * 1e3;
        if candidates.is_empty() {
            return Err(Error::NotFound(match r.prior {
                None => format!("map {:?} has no indexed keyframes", r.map),
                Some(p) => format!(
                    "map {:?} has no indexed keyframes within {} m of the prior",
                    r.map, p.radius
                ),
            }));
        }
        let t = Instant::now();
        let prepared = candidates
            .iter()
            .map(|c| self.store.keyframe(*map_id, c.keyframe)?.prepared())
            .collect::<Result<Vec<_>>>()?;
        tm.load_ms = t.elapsed().as_secs_f64() * 1e3;
        // each candidate's search starts from the prior seen from it, or
        // else from the descriptor's coarse pose
        let hints = candidates
            .iter()
            .map(|c| match r.prior.as_ref() {
                Some(p) => {
                    let rel = Pose::from_kitti(&c.pose).inverse() * p.pose;
                    let (_, _, yaw) = rel.0.rotation.euler_angles();
                    let t = rel.translation();
                    Some(CoarsePose {
                        yaw: yaw as f32,
                        x: Some(t.x as f32),
                        y: Some(t.y as f32),
                        agreement: 0.0,
                    })
                }
                None => c.coarse_pose,
            })
            .collect();
        Ok(Staged {
            t0,
            tm,
            candidates,
            prepared,
            query,
            hints,
            reloc: setup.2,
        })
    }
}

/// A request of a batch, retrieved and prepared, waiting for its plans.
struct Staged {
    t0: Instant,
    tm: TimingsMs,
    candidates: Vec<Candidate>,
    prepared: Vec<PreparedScan>,
    query: PreparedScan,
    hints: Vec<Option<CoarsePose>>,
    reloc: Relocalizer,
}

impl Staged {
    fn answer(
        self,
        answers: Vec<crate::relocalize::Relocalization>,
        timings: Timings,
        batch: usize,
    ) -> Result<Relocalized> {
        let Staged {
            t0,
            mut tm,
            candidates,
            ..
        } = self;
        let Timings {
            uot_ms,
            pose_ms,
            icp_ms,
            ..
        } = timings;
        (tm.uot_ms, tm.pose_ms, tm.icp_ms) = (uot_ms, pose_ms, icp_ms);
        tm.batch_size = batch;
        // query → keyframe, then keyframe → map
        let in_map = |a: &crate::relocalize::Relocalization| {
            let kf_pose = Pose::from_kitti(&candidates[a.candidate].pose);
            (kf_pose * a.pose).to_kitti()
        };
        let best = answers
            .first()
            .ok_or_else(|| Error::InvalidArgument("no candidate could be registered".into()))?;
        tm.total_ms = t0.elapsed().as_secs_f64() * 1e3;
        Ok(Relocalized {
            pose: in_map(best),
            confidence: best.confidence,
            keyframe: candidates[best.candidate].keyframe,
            alternatives: answers[1..]
                .iter()
                .map(|a| Alternative {
                    keyframe: candidates[a.candidate].keyframe,
                    pose: in_map(a),
                    confidence: a.confidence,
                })
                .collect(),
            timings_ms: tm,
        })
    }
}

fn summary(m: &MapState) -> MapSummary {
    MapSummary {
        name: m.record.name.clone(),
        sensor: m.record.sensor.clone(),
        created: m.record.created,
        indexed_keyframes: m.index.len(),
        params: m.params.clone(),
    }
}
