//! LiDAR sensor models: beam layout, range limits and noise.

use serde::{Deserialize, Serialize};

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

/// A spinning multi-beam LiDAR.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LidarModel {
    pub name: String,
    /// Beam elevations, top to bottom, in degrees.
    pub elevations_deg: Vec<f32>,
    /// Firings per revolution.
    pub azimuth_steps: usize,
    pub max_range: f32,
    /// Returns closer than this are lost (the car's own body, the dead zone).
    pub min_range: f32,
    /// Height of the optical centre above the road.
    pub mount_height: f32,
    /// Standard deviation of range noise, metres.
    pub range_noise: f32,
    /// Probability that a return is lost for no geometric reason.
    pub dropout: f32,
}

impl LidarModel {
    pub fn preset(p: SensorPreset) -> LidarModel {
        match p {
            // Two blocks of 32 lasers: +2.0° to −8.33° in 1/3° steps, then to
            // −24.8° in steps of about 0.53°.
            SensorPreset::Hdl64 => LidarModel {
                name: "hdl64".into(),
                elevations_deg: (0..32)
                    .map(|i| 2.0 - i as f32 / 3.0)
                    .chain((0..32).map(|i| -8.83 - i as f32 * (24.8 - 8.83) / 31.0))
                    .collect(),
                azimuth_steps: 2000,
                max_range: 120.0,
                min_range: 2.5,
                mount_height: 1.73,
                range_noise: 0.02,
                dropout: 0.03,
            },
            SensorPreset::Os1_128 => LidarModel {
                name: "os1-128".into(),
                elevations_deg: (0..128).map(|i| 22.5 - 45.0 * i as f32 / 127.0).collect(),
                azimuth_steps: 1024,
                max_range: 120.0,
                min_range: 0.8,
                mount_height: 1.73,
                range_noise: 0.03,
                dropout: 0.04,
            },
        }
    }

    pub fn beams(&self) -> usize {
        self.elevations_deg.len()
    }

    /// Rays a revolution.
    pub fn rays(&self) -> usize {
        self.beams() * self.azimuth_steps
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hdl64_layout() {
        let m = LidarModel::preset(SensorPreset::Hdl64);
        assert_eq!(m.beams(), 64);
        assert!((m.elevations_deg[0] - 2.0).abs() < 1e-6);
        assert!((m.elevations_deg[63] + 24.8).abs() < 1e-4);
        assert!(m.elevations_deg.windows(2).all(|w| w[0] > w[1]));
        assert_eq!(LidarModel::preset(SensorPreset::Os1_128).beams(), 128);
    }
}
