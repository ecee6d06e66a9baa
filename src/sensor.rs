//! The LiDARs placemap knows by name: a map says which one its scans come
//! from, and the ground model ([`crate::ground::GroundConfig::preset`])
//! and the simulator ([`crate::sim::LidarModel::preset`]) each read their
//! settings for it. Here, not in the simulator, because a server that
//! takes real scans needs the names and none of the simulation.

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};

/// Named sensor presets.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, Serialize, Deserialize)]
pub enum SensorPreset {
    /// Velodyne HDL-64E as on KITTI's car.
    #[value(name = "hdl64")]
    #[serde(rename = "hdl64")]
    Hdl64,
    /// Ouster OS1-128.
    #[value(name = "os1-128")]
    #[serde(rename = "os1-128")]
    Os1_128,
}

impl SensorPreset {
    /// The sensor a map or a request names (`hdl64`, `os1-128`).
    pub fn named(name: &str) -> Result<SensorPreset> {
        match name {
            "hdl64" => Ok(SensorPreset::Hdl64),
            "os1-128" => Ok(SensorPreset::Os1_128),
            other => Err(Error::InvalidArgument(format!(
                "sensor {other:?}: hdl64 or os1-128"
            ))),
        }
    }

    /// Its name, as maps store it.
    pub fn name(self) -> &'static str {
        match self {
            SensorPreset::Hdl64 => "hdl64",
            SensorPreset::Os1_128 => "os1-128",
        }
    }
}
