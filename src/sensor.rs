//! The LiDARs placemap knows by name: a map says which one its scans come
//! from, a query may say which one saw it, and the ground model
//! ([`crate::ground::GroundConfig::preset`]) and the simulator
//! ([`crate::sim::LidarModel::preset`]) each read their settings for it.
//! Here, not in the simulator, because a server that takes real scans
//! needs the names and none of the simulation.
//!
//! A name is also a *view*: what that LiDAR would have seen of a scan made
//! by another ([`SensorPreset::view`]: its horizontal field of view, every
//! n-th beam), which is how the evaluations and tests make a
//! forward-looking or sparse query out of real scans.

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};

/// Named sensor presets.
#[derive(
    Debug,
    Clone,
    Copy,
    PartialEq,
    Eq,
    Hash,
    clap::ValueEnum,
    Serialize,
    Deserialize,
    utoipa::ToSchema,
)]
pub enum SensorPreset {
    /// Velodyne HDL-64E as on KITTI's car.
    #[value(name = "hdl64")]
    #[serde(rename = "hdl64")]
    Hdl64,
    /// Ouster OS1-128.
    #[value(name = "os1-128")]
    #[serde(rename = "os1-128")]
    Os1_128,
    /// Ouster OS1-32: every 4th beam of the OS1-128's ±22.5°.
    #[value(name = "os1-32")]
    #[serde(rename = "os1-32")]
    Os1_32,
    /// Velodyne VLP-16: 16 beams, ±15°, 2° apart.
    #[value(name = "vlp16")]
    #[serde(rename = "vlp16")]
    Vlp16,
    /// A forward-looking solid-state unit like Hesai's AT128: 128 channels
    /// over 25.4° vertically, 120° horizontally, facing ahead.
    #[value(name = "at128")]
    #[serde(rename = "at128")]
    At128,
}

/// What a sensor covers: the shape the server infers from a scan, and the
/// preset nearest to it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Coverage {
    pub beams: usize,
    /// Horizontal field of view (degrees), centred ahead (+x).
    pub horizontal_fov_deg: f32,
    /// Vertical field of view (degrees): top and bottom beam elevations.
    pub vertical_deg: (f32, f32),
}

impl SensorPreset {
    /// Every preset, in the order names are listed.
    pub const ALL: [SensorPreset; 5] = [
        SensorPreset::Hdl64,
        SensorPreset::Os1_128,
        SensorPreset::Os1_32,
        SensorPreset::Vlp16,
        SensorPreset::At128,
    ];

    /// The names requests and flags take.
    pub const NAMES: &'static str = "hdl64, os1-128, os1-32, vlp16 or at128";

    /// The sensor a map or a request names.
    pub fn named(name: &str) -> Result<SensorPreset> {
        Self::ALL
            .into_iter()
            .find(|s| s.name() == name)
            .ok_or_else(|| Error::InvalidArgument(format!("sensor {name:?}: {}", Self::NAMES)))
    }

    /// Its name, as maps store it.
    pub fn name(self) -> &'static str {
        match self {
            SensorPreset::Hdl64 => "hdl64",
            SensorPreset::Os1_128 => "os1-128",
            SensorPreset::Os1_32 => "os1-32",
            SensorPreset::Vlp16 => "vlp16",
            SensorPreset::At128 => "at128",
        }
    }

    /// Its nominal coverage (the simulator's layout is the detailed one).
    pub fn coverage(self) -> Coverage {
        let (beams, horizontal_fov_deg, vertical_deg) = match self {
            SensorPreset::Hdl64 => (64, 360.0, (2.0, -24.8)),
            SensorPreset::Os1_128 => (128, 360.0, (22.5, -22.5)),
            SensorPreset::Os1_32 => (32, 360.0, (22.5, -22.5)),
            SensorPreset::Vlp16 => (16, 360.0, (15.0, -15.0)),
            SensorPreset::At128 => (128, 120.0, (12.9, -12.5)),
        };
        Coverage {
            beams,
            horizontal_fov_deg,
            vertical_deg,
        }
    }

    /// The preset whose coverage is nearest to what a scan shows: the
    /// horizontal field of view first (a partial view is what changes
    /// retrieval), then the beam count on a log scale.
    pub fn nearest(seen: &Coverage) -> SensorPreset {
        let cost = |s: &SensorPreset| {
            let c = s.coverage();
            let fov = (c.horizontal_fov_deg - seen.horizontal_fov_deg).abs() / 60.0;
            let beams = ((c.beams.max(1) as f32) / (seen.beams.max(1) as f32))
                .ln()
                .abs();
            let span = ((c.vertical_deg.0 - c.vertical_deg.1)
                - (seen.vertical_deg.0 - seen.vertical_deg.1))
                .abs()
                / 20.0;
            fov * 4.0 + beams + span
        };
        Self::ALL
            .into_iter()
            .min_by(|a, b| cost(a).total_cmp(&cost(b)))
            .unwrap_or(SensorPreset::Hdl64)
    }

    /// Whether it sees less than a full turn.
    pub fn partial(self) -> bool {
        self.coverage().horizontal_fov_deg < 360.0
    }
}

pub mod view;
