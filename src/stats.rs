//! Scan statistics, for checking that simulated scans look like real ones.
//!
//! The same rules run on real and simulated scans, so differences come from
//! the data. The ground estimate is deliberately simple (a lowest-point rule
//! on a 2 m grid): it is a yardstick for comparison, not the ground model
//! (that is P_G).

use std::collections::HashMap;

use crate::cloud::PointCloud;

/// Range bin edges in metres.
pub const RANGE_EDGES: [f32; 8] = [0.0, 5.0, 10.0, 20.0, 30.0, 50.0, 80.0, 121.0];

/// Summary of one scan.
#[derive(Debug, Clone, serde::Serialize)]
pub struct ScanStats {
    pub points: usize,
    /// Fraction of points in each range bin of [`RANGE_EDGES`].
    pub range_hist: Vec<f64>,
    pub mean_range: f64,
    /// Fraction of points the lowest-point rule calls ground.
    pub ground_fraction: f64,
    /// Fraction of points in each 1° elevation bin, +3° down to −25°.
    pub elevation_hist: Vec<f64>,
    /// Elevation bins of 1° holding at least 0.2 % of the points.
    pub occupied_elevation_bins: usize,
    pub mean_intensity: Option<f64>,
}

/// Computes [`ScanStats`]; `sensor_height` bounds where ground may be.
pub fn scan_stats(cloud: &PointCloud, sensor_height: f32) -> ScanStats {
    let n = cloud.len().max(1) as f64;
    let mut range_hist = vec![0.0; RANGE_EDGES.len() - 1];
    let mut elevation_hist = vec![0.0; 28];
    let mut sum_r = 0.0;
    for p in &cloud.points {
        let rxy = p[0].hypot(p[1]);
        let r = rxy.hypot(p[2]);
        sum_r += r as f64;
        if let Some(b) = RANGE_EDGES.windows(2).position(|w| r >= w[0] && r < w[1]) {
            range_hist[b] += 1.0 / n;
        }
        let el = p[2].atan2(rxy).to_degrees();
        let b = (3.0 - el).floor();
        if (0.0..28.0).contains(&b) {
            elevation_hist[b as usize] += 1.0 / n;
        }
    }
    let occupied_elevation_bins = elevation_hist.iter().filter(|&&f| f >= 0.002).count();
    ScanStats {
        points: cloud.len(),
        range_hist,
        mean_range: sum_r / n,
        ground_fraction: ground_mask(cloud, sensor_height)
            .iter()
            .filter(|&&g| g)
            .count() as f64
            / n,
        elevation_hist,
        occupied_elevation_bins,
        mean_intensity: cloud
            .intensity
            .as_ref()
            .map(|v| v.iter().map(|&x| x as f64).sum::<f64>() / n),
    }
}

/// Lowest-point ground rule: a point is ground when it lies within 0.25 m
/// of the lowest point of its 2 m cell, and that lowest point is no more
/// than 0.6 m above the nominal road (so roofs and car tops are not ground).
pub fn ground_mask(cloud: &PointCloud, sensor_height: f32) -> Vec<bool> {
    let key = |p: &[f32; 3]| ((p[0] / 2.0).floor() as i32, (p[1] / 2.0).floor() as i32);
    let mut low: HashMap<(i32, i32), f32> = HashMap::new();
    for p in &cloud.points {
        let e = low.entry(key(p)).or_insert(f32::INFINITY);
        *e = e.min(p[2]);
    }
    cloud
        .points
        .iter()
        .map(|p| {
            let l = low[&key(p)];
            l < -sensor_height + 0.6 && p[2] - l < 0.25
        })
        .collect()
}

/// The `q`-quantile of sorted values (nearest rank), 0 for none: one
/// definition for every benchmark and evaluation table.
pub fn percentile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return 0.0;
    }
    sorted[((sorted.len() - 1) as f64 * q.clamp(0.0, 1.0)).round() as usize]
}
