//! LiDAR sensor models: beam layout, range limits and noise.

use serde::{Deserialize, Serialize};

pub use crate::sensor::SensorPreset;

/// A spinning multi-beam LiDAR.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LidarModel {
    pub name: String,
    /// Beam elevations, top to bottom, in degrees.
    pub elevations_deg: Vec<f32>,
    /// Firings a sweep of the horizontal field of view.
    pub azimuth_steps: usize,
    /// The horizontal field of view (degrees), centred ahead (+x): 360
    /// for a spinning unit, about 120 for a forward solid-state one.
    #[serde(default = "full_turn")]
    pub horizontal_fov_deg: f32,
    pub max_range: f32,
    /// Returns closer than this are lost (the car's own body, the dead zone).
    pub min_range: f32,
    /// Height of the optical centre above the road.
    pub mount_height: f32,
    /// Standard deviation of range noise, metres.
    pub range_noise: f32,
    /// Probability that a return is lost for no geometric reason.
    pub dropout: f32,
    /// The carrying vehicle's body as boxes in the sensor frame
    /// (min x, y, z, max x, y, z): rays into it give no return, which is why
    /// real scans have few steep-beam points ahead of and behind the car.
    pub self_occlusion: Vec<[f32; 6]>,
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
                azimuth_steps: 2083,
                horizontal_fov_deg: 360.0,
                max_range: 120.0,
                min_range: 2.5,
                mount_height: 1.73,
                range_noise: 0.02,
                dropout: 0.015,
                self_occlusion: kitti_car(),
            },
            SensorPreset::Os1_128 => LidarModel {
                name: "os1-128".into(),
                elevations_deg: (0..128).map(|i| 22.5 - 45.0 * i as f32 / 127.0).collect(),
                azimuth_steps: 1024,
                horizontal_fov_deg: 360.0,
                max_range: 120.0,
                min_range: 0.8,
                mount_height: 1.73,
                range_noise: 0.03,
                dropout: 0.02,
                self_occlusion: kitti_car(),
            },
            // every 4th beam of the OS1-128, as the table cut it
            SensorPreset::Os1_32 => LidarModel {
                name: "os1-32".into(),
                elevations_deg: (0..32)
                    .map(|i| 22.5 - 45.0 * (4 * i) as f32 / 127.0)
                    .collect(),
                ..LidarModel::preset(SensorPreset::Os1_128)
            },
            SensorPreset::Vlp16 => LidarModel {
                name: "vlp16".into(),
                elevations_deg: (0..16).map(|i| 15.0 - 2.0 * i as f32).collect(),
                azimuth_steps: 1800,
                horizontal_fov_deg: 360.0,
                max_range: 100.0,
                min_range: 0.5,
                mount_height: 1.73,
                range_noise: 0.03,
                dropout: 0.02,
                self_occlusion: kitti_car(),
            },
            // 128 channels from +12.9° to −12.5°, denser (0.1°) across the
            // middle third as Hesai's is, and 1200 firings over 120°
            SensorPreset::At128 => LidarModel {
                name: "at128".into(),
                elevations_deg: at128_elevations(),
                azimuth_steps: 1200,
                horizontal_fov_deg: 120.0,
                max_range: 200.0,
                min_range: 0.5,
                mount_height: 1.73,
                range_noise: 0.02,
                dropout: 0.015,
                self_occlusion: kitti_car(),
            },
        }
    }

    /// Whether a sensor-frame ray direction runs into the vehicle.
    pub fn occluded(&self, d: [f32; 3]) -> bool {
        self.self_occlusion.iter().any(|b| {
            let (mut tn, mut tf) = (0.0f32, f32::INFINITY);
            for a in 0..3 {
                if d[a].abs() < 1e-9 {
                    if b[a] > 0.0 || b[a + 3] < 0.0 {
                        return false;
                    }
                    continue;
                }
                let (t1, t2) = (b[a] / d[a], b[a + 3] / d[a]);
                tn = tn.max(t1.min(t2));
                tf = tf.min(t1.max(t2));
            }
            tn <= tf
        })
    }

    /// The azimuth of firing `k` (radians): a full turn from ahead, or
    /// the field of view from its right edge to its left.
    pub fn azimuth(&self, k: usize) -> f32 {
        let n = self.azimuth_steps.max(1) as f32;
        if self.horizontal_fov_deg >= 360.0 {
            std::f32::consts::TAU * k as f32 / n
        } else {
            let fov = self.horizontal_fov_deg.to_radians();
            -fov / 2.0 + fov * (k as f32 + 0.5) / n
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

fn full_turn() -> f32 {
    360.0
}

/// The AT128's channels: 0.29° apart above and below a band of 0.1°
/// around the horizon, 25.4° in all.
fn at128_elevations() -> Vec<f32> {
    let mut el = Vec::with_capacity(128);
    let mut e = 12.9f32;
    while el.len() < 128 {
        el.push(e);
        e -= if (-3.0..3.0).contains(&e) { 0.1 } else { 0.29 };
    }
    el
}

/// KITTI's VW Passat below a roof-mounted HDL-64: the roof, then the
/// lower bonnet and boot, longer towards the back.
fn kitti_car() -> Vec<[f32; 6]> {
    vec![
        [-1.0, -0.78, -0.9, 0.7, 0.78, -0.42],
        [-2.9, -0.9, -1.6, 2.2, 0.9, -0.85],
    ]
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
        for s in SensorPreset::ALL {
            let l = LidarModel::preset(s);
            let c = s.coverage();
            assert_eq!(l.beams(), c.beams, "{}", l.name);
            assert_eq!(l.horizontal_fov_deg, c.horizontal_fov_deg);
            assert!(
                (l.elevations_deg[0] - c.vertical_deg.0).abs() < 0.5,
                "{}",
                l.name
            );
            let low = l.elevations_deg[l.beams() - 1];
            assert!((low - c.vertical_deg.1).abs() < 1.5, "{}: {low}", l.name);
        }
        let at = LidarModel::preset(SensorPreset::At128);
        let edge = at.azimuth(0).to_degrees();
        assert!(
            (edge + 60.0).abs() < 0.1 && at.azimuth(599).abs() < 0.1,
            "{edge}"
        );
        // the steepest beam is blocked behind the car, not to its side
        let el = -24.8f32.to_radians();
        assert!(m.occluded([-el.cos(), 0.0, el.sin()]));
        assert!(!m.occluded([0.0, el.cos(), el.sin()]));
        assert!(!m.occluded([1.0, 0.0, 0.0]));
    }
}
