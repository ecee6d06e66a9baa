//! What the store holds, and its encoding.
//!
//! Every value is `version (u16, postcard varint) ‖ postcard(record)`, so a
//! record can change shape later and old values still say what they are; a
//! value with a version this build does not know is an error, never a guess.
//! Keyframe values also start with their session id, 8 bytes big-endian, so
//! that schema steps can index keyframes without decoding them.

use serde::{Deserialize, Serialize, de::DeserializeOwned};

use crate::descriptor::{RingDescriptor, ScanContextDescriptor};
use crate::error::{Error, Result};
use crate::pose::Pose;

/// A record with an explicit encoding version.
pub trait Record: Serialize + DeserializeOwned {
    const VERSION: u16;
    const KIND: &'static str;

    fn encode(&self) -> Result<Vec<u8>> {
        postcard::to_stdvec(&(Self::VERSION, self))
            .map_err(|e| Error::Store(format!("encoding a {}: {e}", Self::KIND)))
    }

    /// Reads an older encoding, if this record knows it.
    fn decode_older(_version: u16, _rest: &[u8]) -> Option<Result<Self>> {
        None
    }

    fn decode(bytes: &[u8]) -> Result<Self> {
        let (version, rest): (u16, &[u8]) = postcard::take_from_bytes(bytes)
            .map_err(|e| Error::Store(format!("a {} without a version: {e}", Self::KIND)))?;
        if version != Self::VERSION
            && let Some(older) = Self::decode_older(version, rest)
        {
            return older;
        }
        if version != Self::VERSION {
            return Err(Error::Store(format!(
                "a {} of encoding version {version}; this build reads {}",
                Self::KIND,
                Self::VERSION
            )));
        }
        postcard::from_bytes(rest)
            .map_err(|e| Error::Store(format!("a damaged {}: {e}", Self::KIND)))
    }
}

/// A named map.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MapRecord {
    pub id: u64,
    pub name: String,
    /// The sensor preset its scans come from (`hdl64`, `os1-128`).
    pub sensor: String,
    /// Its relocalizer and descriptor parameters, as TOML, so that a map
    /// keeps the settings its keyframes were made with.
    pub params: String,
    /// Unix seconds.
    pub created: f64,
}

impl Record for MapRecord {
    const VERSION: u16 = 1;
    const KIND: &'static str = "map";
}

/// One upload into a map.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SessionRecord {
    pub id: u64,
    pub map: u64,
    /// Who sent it (a client name, a dataset path).
    pub source: String,
    /// Unix seconds at creation.
    pub created: f64,
    /// Keyframes acknowledged (durable).
    pub keyframes: u64,
    /// Set when the upload said it was done. Keyframes of an incomplete
    /// session are stored but not indexed.
    pub complete: bool,
    /// An odometry-frame session's anchoring; None for a session uploaded
    /// in the map frame. New in version 2.
    pub anchor: Option<AnchorRecord>,
}

impl Record for SessionRecord {
    const VERSION: u16 = 2;
    const KIND: &'static str = "session";

    fn decode_older(version: u16, rest: &[u8]) -> Option<Result<Self>> {
        decode_with_empty_tail(version, rest)
    }
}

impl SessionRecord {
    /// The frame its poses were uploaded in.
    pub fn frame(&self) -> Frame {
        match self.anchor {
            None => Frame::Map,
            Some(_) => Frame::Odometry,
        }
    }

    /// Whether its keyframes belong in the index: complete, and in the
    /// map frame (uploaded so, or anchored).
    pub fn indexable(&self) -> bool {
        self.complete
            && self
                .anchor
                .as_ref()
                .is_none_or(|a| a.state == AnchorState::Anchored)
    }
}

/// The frame a session's poses come in.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(rename_all = "lowercase")]
pub enum Frame {
    /// Every pose already in the map frame (trusted as it is).
    #[default]
    Map,
    /// The drive's own odometry: anchored into the map frame when the
    /// session completes.
    Odometry,
}

impl Frame {
    /// The frame named `name`, or an error naming the allowed ones.
    pub fn parse(name: &str) -> Result<Frame> {
        match name {
            "map" => Ok(Frame::Map),
            "odometry" => Ok(Frame::Odometry),
            other => Err(Error::InvalidArgument(format!(
                "frame {other:?}: one of \"map\", \"odometry\""
            ))),
        }
    }

    /// As [`Frame::parse`]; none named is the map frame.
    pub fn named(name: Option<&str>) -> Result<Frame> {
        name.map_or(Ok(Frame::default()), Frame::parse)
    }
}

/// Where an odometry session's anchoring stands.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(rename_all = "lowercase")]
pub enum AnchorState {
    /// Waiting for its upload to complete, or for the anchoring worker.
    Pending,
    /// Being anchored (a crash leaves it so; it runs again at the next
    /// start, or on another replica once this one's lease is gone).
    Running,
    /// In the map frame: its optimized poses stored, its keyframes indexed.
    Anchored,
    /// Too few consistent closures to the map: stored, listed, never
    /// indexed; `POST …/anchor` tries again.
    Unanchored,
    /// Our fault (a solver or store error), with the reason.
    Failed,
}

impl AnchorState {
    /// As JSON writes it (`pending`, …), for gRPC's string.
    pub fn name(self) -> &'static str {
        match self {
            AnchorState::Pending => "pending",
            AnchorState::Running => "running",
            AnchorState::Anchored => "anchored",
            AnchorState::Unanchored => "unanchored",
            AnchorState::Failed => "failed",
        }
    }

    /// Whether the worker still owes this session a run.
    pub fn owed(self) -> bool {
        matches!(self, AnchorState::Pending | AnchorState::Running)
    }
}

/// An odometry session's anchoring: its state and what the last run found.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AnchorRecord {
    pub state: AnchorState,
    /// Closures kept, inter-session (to the map) and intra-session (the
    /// session's own loops).
    pub inter_session: u32,
    pub intra_session: u32,
    /// The session frame in the map frame, KITTI's 12 numbers, once known.
    pub map_from_session: Option<[f64; 12]>,
    /// Why it is unanchored or failed.
    pub reason: Option<String>,
    /// The last run's duration (s).
    pub seconds: f64,
    /// Unix seconds of the last change of state.
    pub updated: f64,
    /// Runs started (a crash mid-run shows as a second).
    pub runs: u32,
}

impl Record for AnchorRecord {
    const VERSION: u16 = 1;
    const KIND: &'static str = "anchor record";
}

impl AnchorRecord {
    pub fn pending() -> AnchorRecord {
        AnchorRecord {
            state: AnchorState::Pending,
            inter_session: 0,
            intra_session: 0,
            map_from_session: None,
            reason: None,
            seconds: 0.0,
            updated: crate::store::now(),
            runs: 0,
        }
    }
}

/// One loop closure anchoring found, kept or not.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LoopClosureRecord {
    /// The session's keyframe, and the keyframe it was registered onto.
    pub from: u64,
    pub to: u64,
    /// `to` is the map's (inter-session) or the session's own.
    pub inter_session: bool,
    /// `from`'s frame → `to`'s frame, KITTI's 12 numbers.
    pub relative: [f64; 12],
    pub confidence: f64,
    /// Whether the consensus and the pose graph kept it.
    pub kept: bool,
}

/// A session's closures, stored as one value beside the session.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LoopClosures(pub Vec<LoopClosureRecord>);

impl Record for LoopClosures {
    const VERSION: u16 = 1;
    const KIND: &'static str = "loop closures";
}

/// A keyframe: everything the relocalizer needs, precomputed.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct KeyframeRecord {
    pub id: u64,
    pub map: u64,
    pub session: u64,
    /// LiDAR pose in the map frame, KITTI's 12 numbers.
    pub pose: [f64; 12],
    /// The scan's timestamp (s).
    pub time: f64,
    /// The global descriptor (its ring key inside).
    pub descriptor: ScanContextDescriptor,
    pub keypoints: Vec<[f32; 3]>,
    /// Row-major keypoints × `dim`.
    pub features: Vec<f32>,
    pub dim: u32,
    /// P_G of each keypoint.
    pub ground_prob: Vec<f32>,
    /// The downsampled cloud and its normals, ICP's target.
    pub cloud: Vec<[f32; 3]>,
    pub normals: Vec<[f32; 3]>,
    /// The learned global descriptor, for maps built with a model (empty
    /// otherwise). New in version 2.
    pub global: Vec<f32>,
    /// RING, for maps that retrieve by it (their `descriptor` is then
    /// empty). New in version 3.
    pub ring: Option<RingDescriptor>,
    /// What the place index keeps of this keyframe, made by the service
    /// as it adds the keyframe: not part of the payload, but written into
    /// the placed record in place of the descriptor it codes.
    #[serde(skip)]
    pub index_code: Option<IndexCode>,
}

/// What a map's place index keeps of a keyframe in memory, as the service
/// made it (RING's compact code, [`crate::descriptor::code`]), and the
/// invariant key it is searched by: opaque bytes to the store, kept in
/// the placed record so that an index rebuild reads about 1.5 KB a keyframe,
/// not the 10.6 KB of the RING it codes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct IndexCode {
    pub key: Vec<f32>,
    #[serde(with = "serde_bytes")]
    pub bytes: Vec<u8>,
}

/// An older version of a record that later versions extended only by
/// trailing fields that start empty: version 2 added a `Vec`, versions 3
/// to 5 an `Option`. postcard writes a struct as its fields in order, and both an
/// empty `Vec` and a `None` as a single zero, so the old bytes plus one
/// zero a version are the new encoding.
fn decode_with_empty_tail<T: Record>(version: u16, rest: &[u8]) -> Option<Result<T>> {
    decode_with_empty_tail_to(version, rest, T::VERSION)
}

/// As [`decode_with_empty_tail`], up to the postcard layout of version
/// `to` (a record whose later versions changed encoding: the keyframe).
fn decode_with_empty_tail_to<T: Record>(version: u16, rest: &[u8], to: u16) -> Option<Result<T>> {
    (1..=to).contains(&version).then(|| {
        let mut bytes = rest.to_vec();
        bytes.extend(std::iter::repeat_n(0, (to - version) as usize));
        postcard::from_bytes(&bytes)
            .map_err(|e| Error::Store(format!("a damaged {} (version {version}): {e}", T::KIND)))
    })
}

/// The last keyframe version written as postcard of the record itself
/// (every f32 as it was: some 490 KiB). Version 4 is the compact
/// encoding ([`super::compact`]).
pub const KEYFRAME_POSTCARD_VERSION: u16 = 3;

impl Record for KeyframeRecord {
    const VERSION: u16 = 4;
    const KIND: &'static str = "keyframe";

    fn encode(&self) -> Result<Vec<u8>> {
        let mut out = postcard::to_stdvec(&Self::VERSION)
            .map_err(|e| Error::Store(format!("encoding a keyframe: {e}")))?;
        out.extend(super::compact::encode(self)?);
        Ok(out)
    }

    fn decode_older(version: u16, rest: &[u8]) -> Option<Result<Self>> {
        decode_with_empty_tail_to(version, rest, KEYFRAME_POSTCARD_VERSION)
    }

    fn decode(bytes: &[u8]) -> Result<Self> {
        let (version, rest): (u16, &[u8]) = postcard::take_from_bytes(bytes)
            .map_err(|e| Error::Store(format!("a keyframe without a version: {e}")))?;
        match version {
            Self::VERSION => super::compact::decode(rest),
            v => Self::decode_older(v, rest).unwrap_or_else(|| {
                Err(Error::Store(format!(
                    "a keyframe of encoding version {v}; this build reads 1 to {}",
                    Self::VERSION
                )))
            }),
        }
    }
}

impl KeyframeRecord {
    /// The record as builds before the compact encoding wrote it (version
    /// 3): what a store opened at an older schema writes, so that tests
    /// and the crash harness can make old stores.
    pub fn encode_postcard(&self) -> Result<Vec<u8>> {
        postcard::to_stdvec(&(KEYFRAME_POSTCARD_VERSION, self))
            .map_err(|e| Error::Store(format!("encoding a keyframe: {e}")))
    }
}

/// What the place index needs of a keyframe, stored apart from the bulk
/// so that a start-up rebuild reads little.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PlacedRecord {
    pub id: u64,
    pub session: u64,
    pub pose: [f64; 12],
    /// The scan's timestamp (s), for listings.
    pub time: f64,
    pub descriptor: ScanContextDescriptor,
    /// The learned global descriptor (empty unless the map has a model).
    /// New in version 2.
    pub global: Vec<f32>,
    /// RING (for maps that retrieve by it). New in version 3.
    pub ring: Option<RingDescriptor>,
    /// The digest of the keyframe's stored bytes, computed when they were
    /// written, so that listings need not read and hash every payload (a
    /// page of 1000 once read 540 MB). None for keyframes written before
    /// version 4; their digest is computed from the bytes.
    pub digest: Option<String>,
    /// The pose as uploaded, for a keyframe of an odometry session (whose
    /// `pose` becomes the optimized map-frame one when it is anchored).
    /// New in version 5.
    pub odometry: Option<[f64; 12]>,
    /// What the index keeps of the keyframe ([`IndexCode`]); `ring`,
    /// `descriptor` and `global` are then empty, the exact descriptors
    /// being in the payload. New in version 6, for RING maps; version 7
    /// keeps the codes of Scan Context and learned maps too, in the same
    /// layout, and is a version of its own so that a build that reads 6
    /// refuses such a record rather than index its empty Scan Context.
    /// An older record gets its code when a server first indexes it
    /// ([`crate::store::Store::put_index_codes`]).
    pub code: Option<IndexCode>,
}

/// The last placed record version that added a field: 7 is 6's layout.
const PLACED_LAYOUT_VERSION: u16 = 6;

impl Record for PlacedRecord {
    const VERSION: u16 = 7;
    const KIND: &'static str = "placed keyframe";

    fn decode_older(version: u16, rest: &[u8]) -> Option<Result<Self>> {
        decode_with_empty_tail_to(version, rest, PLACED_LAYOUT_VERSION)
    }
}

impl PlacedRecord {
    pub fn map_pose(&self) -> Pose {
        Pose::from_kitti(&self.pose)
    }

    /// The pose as uploaded: an odometry session's own, else the map's.
    pub fn uploaded_pose(&self) -> Pose {
        Pose::from_kitti(&self.odometry.unwrap_or(self.pose))
    }

    /// Keeps the index's code in place of the global descriptors (the
    /// payload keeps the exact ones; the code is of the one its map
    /// retrieves by, and the others no index reads): what a new record is
    /// written with, and what both stores'
    /// [`crate::store::Store::put_index_codes`] give an older one.
    pub fn keep_code(&mut self, code: IndexCode) {
        self.code = Some(code);
        self.ring = None;
        self.descriptor = ScanContextDescriptor::default();
        self.global = Vec::new();
    }

    /// Moved to its anchored map-frame `pose`, the uploaded one kept as
    /// `odometry` (what both stores' `finish_anchor` write).
    pub fn anchor_at(&mut self, pose: [f64; 12]) {
        self.odometry = self.odometry.or(Some(self.pose));
        self.pose = pose;
    }
}

/// Where a keyframe sits, and what it is.
pub struct KeyframeMeta {
    pub id: u64,
    pub map: u64,
    pub session: u64,
    pub pose: Pose,
    pub time: f64,
}

impl KeyframeRecord {
    /// Its entry in the `placed` tree, with its stored bytes' digest: its
    /// index code in place of the RING it codes, when it has one.
    pub fn placed(&self, digest: Option<String>) -> PlacedRecord {
        let mut placed = PlacedRecord {
            id: self.id,
            session: self.session,
            pose: self.pose,
            time: self.time,
            descriptor: self.descriptor.clone(),
            global: self.global.clone(),
            ring: None,
            digest,
            odometry: None,
            code: None,
        };
        match &self.index_code {
            Some(code) => placed.keep_code(code.clone()),
            None => placed.ring = self.ring.clone(),
        }
        placed
    }

    /// The pose in the map frame.
    pub fn map_pose(&self) -> Pose {
        Pose::from_kitti(&self.pose)
    }
}

/// One query, for the dashboard's history.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct QueryLogEntry {
    pub seq: u64,
    /// Unix seconds.
    pub time: f64,
    pub map: String,
    /// `query` or `relocalize`.
    pub kind: String,
    pub k: u32,
    /// The best keyframe and its score or confidence, if any.
    pub best: Option<(u64, f64)>,
    pub ms: f64,
    /// A relocalization's answer: the scan's pose in the map frame (KITTI's
    /// 12 numbers), for the dashboard to draw. None before version 2.
    pub pose: Option<[f64; 12]>,
}

/// Version 1 of [`QueryLogEntry`], as older stores hold it.
#[derive(Deserialize)]
struct QueryLogEntryV1 {
    seq: u64,
    time: f64,
    map: String,
    kind: String,
    k: u32,
    best: Option<(u64, f64)>,
    ms: f64,
}

impl Record for QueryLogEntry {
    const VERSION: u16 = 2;
    const KIND: &'static str = "query log entry";

    /// Reads version 2, and version 1 (no pose) from older stores.
    fn decode(bytes: &[u8]) -> Result<Self> {
        let bad = |e: postcard::Error| Error::Store(format!("a damaged {}: {e}", Self::KIND));
        let (version, rest): (u16, &[u8]) = postcard::take_from_bytes(bytes).map_err(bad)?;
        match version {
            1 => {
                let v: QueryLogEntryV1 = postcard::from_bytes(rest).map_err(bad)?;
                Ok(QueryLogEntry {
                    seq: v.seq,
                    time: v.time,
                    map: v.map,
                    kind: v.kind,
                    k: v.k,
                    best: v.best,
                    ms: v.ms,
                    pose: None,
                })
            }
            2 => postcard::from_bytes(rest).map_err(bad),
            other => Err(Error::Store(format!(
                "a {} of encoding version {other}; this build reads 1 and 2",
                Self::KIND
            ))),
        }
    }
}
