//! The map service: every operation of the server, whatever the transport.
//!
//! gRPC and REST only translate to and from these calls (Qdrant's shape),
//! so behaviour, validation and errors live here once. A map's place index
//! lives in memory, rebuilt from the store at open; keyframes of a session
//! enter it only when the session completes, so a broken upload is never
//! half-indexed.

use std::collections::HashMap;
use std::path::Path;
use std::sync::RwLock;
use std::time::Instant;

use serde::Serialize;

use crate::cloud::PointCloud;
use crate::descriptor::{GlobalDescriptor, GroundMode, ScanContext, ScanContextConfig};
use crate::error::{Error, Result};
use crate::ground::{GroundConfig, GroundProbability};
use crate::index::{PlaceIndex, QueryOptions};
use crate::pose::Pose;
use crate::relocalize::{Relocalizer, RelocalizerConfig, Timings};
use crate::sim::SensorPreset;
use crate::store::records::KeyframeMeta;
use crate::store::{KeyframeRecord, MapRecord, SessionRecord, Store};

/// Largest k a query may ask for.
pub const MAX_K: usize = 100;

/// Scan Context's ring key length: the index's key dimension.
const RING_KEY: usize = 20;

/// One map's in-memory state.
struct MapState {
    record: MapRecord,
    index: PlaceIndex<ScanContext, RING_KEY>,
    /// Keyframe id → (session, map pose), for indexed keyframes.
    placed: HashMap<u64, (u64, Pose)>,
}

/// A retrieval answer.
#[derive(Debug, Clone, Serialize)]
pub struct Candidate {
    pub keyframe: u64,
    pub session: u64,
    /// Scan Context distance in [0, 1], lower is closer.
    pub score: f64,
    /// The keyframe's LiDAR pose in the map frame (KITTI's 12 numbers).
    pub pose: [f64; 12],
}

/// A relocalization answer: the query scan's pose in the map frame.
#[derive(Debug, Clone, Serialize)]
pub struct Relocalized {
    pub pose: [f64; 12],
    pub confidence: f64,
    pub keyframe: u64,
    /// The other candidates, best first, as (keyframe, pose, confidence).
    pub alternatives: Vec<Alternative>,
    pub timings_ms: TimingsMs,
}

#[derive(Debug, Clone, Serialize)]
pub struct Alternative {
    pub keyframe: u64,
    pub pose: [f64; 12],
    pub confidence: f64,
}

#[derive(Debug, Clone, Serialize, Default)]
pub struct TimingsMs {
    /// P_G, Scan Context and the index search.
    pub retrieval_ms: f64,
    /// Reading the candidates' keyframes from the store.
    pub load_ms: f64,
    pub prepare_ms: f64,
    pub uot_ms: f64,
    pub pose_ms: f64,
    pub icp_ms: f64,
    pub total_ms: f64,
}

/// A map and its size.
#[derive(Debug, Clone, Serialize)]
pub struct MapSummary {
    pub name: String,
    pub sensor: String,
    pub created: f64,
    pub indexed_keyframes: usize,
}

pub struct MapService {
    store: Store,
    maps: RwLock<HashMap<String, MapState>>,
    reloc_config: RelocalizerConfig,
    descriptor: ScanContextConfig,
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
        let t = Instant::now();
        let store = Store::open(path)?;
        let descriptor = ScanContextConfig {
            ground: GroundMode::Weight,
            ..Default::default()
        };
        let mut maps = HashMap::new();
        let mut total = 0;
        for record in store.maps()? {
            let state = MapService::rebuild(&store, &descriptor, record)?;
            total += state.index.len();
            maps.insert(state.record.name.clone(), state);
        }
        let ms = t.elapsed().as_secs_f64() * 1e3;
        tracing::info!(keyframes = total, ms, "indexes rebuilt from the store");
        Ok(MapService {
            store,
            maps: RwLock::new(maps),
            reloc_config: RelocalizerConfig::default(),
            descriptor,
            opened: (ms, total),
        })
    }

    fn rebuild(store: &Store, sc: &ScanContextConfig, record: MapRecord) -> Result<MapState> {
        let complete: std::collections::HashSet<u64> = store
            .sessions(record.id)?
            .into_iter()
            .filter(|s| s.complete)
            .map(|s| s.id)
            .collect();
        let mut state = MapState {
            index: PlaceIndex::new(ScanContext::new(sc.clone())),
            placed: HashMap::new(),
            record,
        };
        for kf in store.keyframes(state.record.id) {
            let kf = kf?;
            if complete.contains(&kf.session) {
                state.placed.insert(kf.id, (kf.session, kf.map_pose()));
                state.index.insert(kf.id, kf.descriptor)?;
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

    fn relocalizer(&self, sensor: &str) -> Result<Relocalizer> {
        Ok(Relocalizer::new(RelocalizerConfig {
            ground: GroundConfig::preset(sensor_named(sensor)?),
            ..self.reloc_config.clone()
        }))
    }

    pub fn create_map(&self, name: &str, sensor: &str) -> Result<MapSummary> {
        sensor_named(sensor)?;
        let record = self.store.create_map(name, sensor, "")?;
        let state = MapState {
            index: PlaceIndex::new(ScanContext::new(self.descriptor.clone())),
            placed: HashMap::new(),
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

    pub fn start_session(&self, map: &str, source: &str) -> Result<SessionRecord> {
        self.store.create_session(self.map_id(map)?, source)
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
    ) -> Result<u64> {
        let (map_id, sensor) = {
            let maps = self.read();
            let m = maps
                .get(map)
                .ok_or_else(|| Error::NotFound(format!("map {map:?}")))?;
            (m.record.id, m.record.sensor.clone())
        };
        cloud.validate()?;
        let reloc = self.relocalizer(&sensor)?;
        let mut g = GroundProbability::new(reloc.config.ground.clone())?;
        let pg = g.estimate(cloud);
        let descriptor = ScanContext::new(self.descriptor.clone()).describe(cloud, Some(&pg));
        let prepared = reloc.prepare(cloud, &mut g)?;
        let meta = KeyframeMeta {
            id: self.store.next_id()?,
            map: map_id,
            session,
            pose,
            time,
        };
        let kf = KeyframeRecord::new(meta, descriptor, &prepared);
        self.store.add_keyframe(&kf)?;
        Ok(kf.id)
    }

    /// Completes a session: its keyframes enter the map's index.
    pub fn complete_session(&self, map: &str, session: u64) -> Result<SessionRecord> {
        let map_id = self.map_id(map)?;
        let s = self.store.complete_session(map_id, session)?;
        let ids = self.store.session_keyframes(map_id, session)?;
        let kfs: Vec<KeyframeRecord> = ids
            .iter()
            .map(|&id| self.store.keyframe(map_id, id))
            .collect::<Result<_>>()?;
        let mut maps = self.write();
        let state = maps
            .get_mut(map)
            .ok_or_else(|| Error::NotFound(format!("map {map:?}")))?;
        for kf in kfs {
            if !state.index.contains(kf.id) {
                state.placed.insert(kf.id, (kf.session, kf.map_pose()));
                state.index.insert(kf.id, kf.descriptor)?;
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

    /// The top-k keyframes for a scan, by Scan Context.
    pub fn query(&self, map: &str, cloud: &PointCloud, k: usize) -> Result<Vec<Candidate>> {
        Self::check_k(k)?;
        cloud.validate()?;
        let sensor = self.map(map)?.sensor;
        let ground = GroundConfig::preset(sensor_named(&sensor)?);
        let pg = GroundProbability::new(ground)?.estimate(cloud);
        let maps = self.read();
        let state = maps
            .get(map)
            .ok_or_else(|| Error::NotFound(format!("map {map:?}")))?;
        let d = state.index.descriptor.describe(cloud, Some(&pg));
        let opts = QueryOptions {
            k,
            candidates: (k * 2).max(10),
            exclude: None,
        };
        Ok(state
            .index
            .query(&d, opts)
            .into_iter()
            .filter_map(|c| {
                let &(session, pose) = state.placed.get(&c.id)?;
                Some(Candidate {
                    keyframe: c.id,
                    session,
                    score: c.distance as f64,
                    pose: pose.to_kitti(),
                })
            })
            .collect())
    }

    /// The scan's pose in the map frame: the top-k candidates registered
    /// in one batch, the most confident first.
    pub fn relocalize(&self, map: &str, cloud: &PointCloud, k: usize) -> Result<Relocalized> {
        let t0 = Instant::now();
        let mut tm = TimingsMs::default();
        let candidates = self.query(map, cloud, k)?;
        tm.retrieval_ms = t0.elapsed().as_secs_f64() * 1e3;
        if candidates.is_empty() {
            return Err(Error::NotFound(format!(
                "map {map:?} has no indexed keyframes"
            )));
        }
        let (map_id, sensor) = {
            let maps = self.read();
            let m = maps
                .get(map)
                .ok_or_else(|| Error::NotFound(format!("map {map:?}")))?;
            (m.record.id, m.record.sensor.clone())
        };
        let t = Instant::now();
        let prepared = candidates
            .iter()
            .map(|c| self.store.keyframe(map_id, c.keyframe)?.prepared())
            .collect::<Result<Vec<_>>>()?;
        tm.load_ms = t.elapsed().as_secs_f64() * 1e3;
        let reloc = self.relocalizer(&sensor)?;
        let t = Instant::now();
        let mut g = GroundProbability::new(reloc.config.ground.clone())?;
        let query = reloc.prepare(cloud, &mut g)?;
        tm.prepare_ms = t.elapsed().as_secs_f64() * 1e3;
        let refs: Vec<_> = prepared.iter().collect();
        let (
            answers,
            Timings {
                uot_ms,
                pose_ms,
                icp_ms,
                ..
            },
        ) = reloc.relocalize(&query, &refs)?;
        (tm.uot_ms, tm.pose_ms, tm.icp_ms) = (uot_ms, pose_ms, icp_ms);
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
    }
}
