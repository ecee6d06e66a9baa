//! What the store holds, and its encoding.
//!
//! Every value is `version (u16, postcard varint) ‖ postcard(record)`, so a
//! record can change shape later and old values still say what they are; a
//! value with a version this build does not know is an error, never a guess.
//! Keyframe values also start with their session id, 8 bytes big-endian, so
//! that schema steps can index keyframes without decoding them.

use serde::{Deserialize, Serialize, de::DeserializeOwned};

use crate::descriptor::ScanContextDescriptor;
use crate::error::{Error, Result};

/// A record with an explicit encoding version.
pub trait Record: Serialize + DeserializeOwned {
    const VERSION: u16;
    const KIND: &'static str;

    fn encode(&self) -> Result<Vec<u8>> {
        postcard::to_stdvec(&(Self::VERSION, self))
            .map_err(|e| Error::Store(format!("encoding a {}: {e}", Self::KIND)))
    }

    fn decode(bytes: &[u8]) -> Result<Self> {
        let (version, rest): (u16, &[u8]) = postcard::take_from_bytes(bytes)
            .map_err(|e| Error::Store(format!("a {} without a version: {e}", Self::KIND)))?;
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
}

impl Record for SessionRecord {
    const VERSION: u16 = 1;
    const KIND: &'static str = "session";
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
}

impl Record for KeyframeRecord {
    const VERSION: u16 = 1;
    const KIND: &'static str = "keyframe";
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
}

impl Record for QueryLogEntry {
    const VERSION: u16 = 1;
    const KIND: &'static str = "query log entry";
}
