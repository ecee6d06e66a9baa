//! Ground probability P_G: Patchwork++'s concentric zone model, made soft.
//!
//! NFC weakens correspondences on the ground because the ground looks the
//! same everywhere and says nothing about where a scan was taken. It needs a
//! *probability* per point, not a label, so that weights degrade smoothly.
//!
//! The cloud is cut into patches on concentric zones (rings × sectors). Each
//! patch gets Patchwork++'s region-wise vertical plane fitting (R-VPF) and
//! ground plane fitting (R-GPF). Where Patchwork++ then takes hard decisions
//! on the fitted plane's uprightness, elevation and flatness, we take
//! logistic margins around the same thresholds and multiply them (the
//! paper's Eq. 3). Patchwork++ accepts a near patch that is low *or* flat
//! *or* reverted by its temporal ground revert (TGR), so those three margins
//! combine as a soft OR before the product. Every point of a patch takes the
//! patch's probability, lowered by a logistic in its height above the
//! plane. Thresholds adapt over recent scans (A-GLE) exactly as Patchwork++
//! adapts them, so thresholding P_G at 0.5 reproduces its labels.
//!
//! Not for: segmenting objects, or ground that is not seen from above
//! (the model assumes a roughly upright sensor).

use std::collections::VecDeque;
use std::path::Path;

use nalgebra::{Matrix3, SymmetricEigen, Vector3};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::cloud::PointCloud;
use crate::error::{Error, Result};
use crate::math::fast_atan2;
use crate::sensor::SensorPreset;

/// Every parameter of the ground model. Defaults are Patchwork++'s for KITTI.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct GroundConfig {
    /// Height of the sensor above the road (m); adapted from the nearest
    /// ring when `adaptive` is on.
    pub sensor_height: f32,
    pub min_range: f32,
    pub max_range: f32,
    pub num_rings_each_zone: Vec<usize>,
    pub num_sectors_each_zone: Vec<usize>,
    /// Plane-fitting iterations.
    pub num_iter: usize,
    /// Lowest points averaged for the seed height.
    pub num_lpr: usize,
    /// Patches with fewer points are left out (P_G = 0).
    pub num_min_pts: usize,
    pub th_seeds: f32,
    pub th_dist: f32,
    pub th_seeds_v: f32,
    pub th_dist_v: f32,
    /// Minimum z of the fitted normal.
    pub uprightness_thr: f32,
    /// In the nearest zone, seeds ignore points below this × sensor height.
    pub adaptive_seed_selection_margin: f32,
    /// Initial elevation thresholds of the rings of interest (m, sensor frame).
    pub elevation_thr: Vec<f32>,
    /// Initial flatness thresholds (smallest covariance eigenvalue, m²).
    pub flatness_thr: Vec<f32>,
    /// Rings (counted outward across zones) checked for elevation and flatness.
    pub num_rings_of_interest: usize,
    /// Elevation and flatness values kept for the adaptive thresholds.
    pub max_storage: usize,
    /// Adapt thresholds over scans (A-GLE).
    pub adaptive: bool,
    /// Reflected noise removal: steep, very low and dark points.
    pub enable_rnr: bool,
    pub rnr_ver_angle_thr: f32,
    pub rnr_intensity_thr: f32,
    pub enable_rvpf: bool,
    pub enable_tgr: bool,
    /// Widths of the logistic margins: uprightness (unitless), elevation (m),
    /// log-flatness, height above the plane (m).
    pub uprightness_scale: f32,
    pub elevation_scale: f32,
    pub flatness_log_scale: f32,
    pub height_scale: f32,
}

impl Default for GroundConfig {
    fn default() -> Self {
        GroundConfig {
            sensor_height: 1.723,
            min_range: 2.7,
            max_range: 80.0,
            num_rings_each_zone: vec![2, 4, 4, 4],
            num_sectors_each_zone: vec![16, 32, 54, 32],
            num_iter: 3,
            num_lpr: 20,
            num_min_pts: 10,
            th_seeds: 0.125,
            th_dist: 0.125,
            th_seeds_v: 0.25,
            th_dist_v: 0.1,
            uprightness_thr: 0.707,
            adaptive_seed_selection_margin: -1.2,
            elevation_thr: vec![0.0; 4],
            flatness_thr: vec![0.0; 4],
            num_rings_of_interest: 4,
            max_storage: 1000,
            adaptive: true,
            enable_rnr: true,
            rnr_ver_angle_thr: -15.0,
            rnr_intensity_thr: 0.2,
            enable_rvpf: true,
            enable_tgr: true,
            uprightness_scale: 0.02,
            elevation_scale: 0.04,
            flatness_log_scale: 0.4,
            height_scale: 0.015,
        }
    }
}

impl GroundConfig {
    /// The preset for a sensor: KITTI's HDL-64 defaults; the others with
    /// their shorter blind zone; the sparse ones (16 and 32 beams) with
    /// fewer points to a patch, since a patch between two of their rings
    /// holds a quarter of what an HDL-64's does.
    pub fn preset(sensor: SensorPreset) -> GroundConfig {
        let near = GroundConfig {
            min_range: 1.0,
            max_range: 80.0,
            ..GroundConfig::default()
        };
        match sensor {
            SensorPreset::Hdl64 => GroundConfig::default(),
            SensorPreset::Os1_128 | SensorPreset::At128 => near,
            SensorPreset::Os1_32 | SensorPreset::Vlp16 => GroundConfig {
                num_min_pts: 5,
                ..near
            },
        }
    }

    /// Reads a TOML file; absent keys keep their defaults.
    pub fn from_toml(path: &Path) -> Result<GroundConfig> {
        let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
        let cfg: GroundConfig = toml::from_str(&text)
            .map_err(|e| Error::malformed(path, "ground config TOML", e.to_string()))?;
        cfg.check()
            .map_err(|e| Error::malformed(path, "ground config TOML", e))?;
        Ok(cfg)
    }

    fn check(&self) -> std::result::Result<(), String> {
        let zones = self.num_rings_each_zone.len();
        if zones != 4 || self.num_sectors_each_zone.len() != 4 {
            return Err("the concentric zone model has 4 zones".into());
        }
        if self.num_rings_each_zone.contains(&0) || self.num_sectors_each_zone.contains(&0) {
            return Err("every zone needs at least one ring and one sector".into());
        }
        if !(self.min_range >= 0.0 && self.max_range > self.min_range) {
            return Err("need 0 <= min_range < max_range".into());
        }
        let k = self.num_rings_of_interest;
        if self.elevation_thr.len() < k || self.flatness_thr.len() < k {
            return Err("elevation_thr and flatness_thr need num_rings_of_interest values".into());
        }
        Ok(())
    }

    /// Zone boundaries, as Patchwork++ computes them.
    fn zone_edges(&self) -> [f32; 5] {
        let (a, b) = (self.min_range, self.max_range);
        [
            a,
            (7.0 * a + b) / 8.0,
            (3.0 * a + b) / 4.0,
            (a + b) / 2.0,
            b,
        ]
    }
}

/// The stateful estimator: one per sensor stream, since the thresholds adapt
/// over the scans it has seen.
#[derive(Debug, Clone)]
pub struct GroundProbability {
    pub config: GroundConfig,
    elevation_thr: Vec<f32>,
    flatness_thr: Vec<f32>,
    sensor_height: f32,
    elevation_store: Vec<VecDeque<f32>>,
    flatness_store: Vec<VecDeque<f32>>,
}

/// What one patch's plane fit produced.
#[derive(Debug, Clone, Default)]
struct PatchFit {
    /// The patch's slot in the contiguous patch buffer.
    range: std::ops::Range<usize>,
    /// Points R-VPF took out as vertical structure.
    vertical: Vec<u32>,
    normal: Vector3<f64>,
    d: f64,
    mean: Vector3<f64>,
    /// Eigenvalues of the ground points' covariance, largest first.
    sv: [f64; 3],
    ground_count: usize,
    ring: usize,
}

#[inline]
fn logistic(x: f32) -> f32 {
    1.0 / (1.0 + (-x).exp())
}

fn mean_std(v: &[f32]) -> (f32, f32) {
    if v.is_empty() {
        return (0.0, 0.0);
    }
    let n = v.len() as f64;
    let m = v.iter().map(|&x| x as f64).sum::<f64>() / n;
    let var = v.iter().map(|&x| (x as f64 - m).powi(2)).sum::<f64>() / n;
    (m as f32, var.sqrt() as f32)
}

impl GroundProbability {
    pub fn new(config: GroundConfig) -> Result<GroundProbability> {
        config.check().map_err(Error::InvalidArgument)?;
        let k = config.num_rings_of_interest;
        Ok(GroundProbability {
            elevation_thr: config.elevation_thr[..k].to_vec(),
            flatness_thr: config.flatness_thr[..k].to_vec(),
            sensor_height: config.sensor_height,
            elevation_store: vec![VecDeque::new(); k],
            flatness_store: vec![VecDeque::new(); k],
            config,
        })
    }

    /// The current (adapted) elevation and flatness thresholds.
    pub fn thresholds(&self) -> (&[f32], &[f32]) {
        (&self.elevation_thr, &self.flatness_thr)
    }

    /// P_G for every point, in input order; adapts the thresholds afterwards
    /// when the config says so.
    pub fn estimate(&mut self, cloud: &PointCloud) -> Vec<f32> {
        let (prob, elev, flat) = self.run(cloud);
        if self.config.adaptive {
            self.adapt(elev, flat);
        }
        prob
    }

    /// P_G without touching the adapted state (for one-off queries).
    pub fn estimate_frozen(&self, cloud: &PointCloud) -> Vec<f32> {
        self.run(cloud).0
    }

    /// The patch of every point (`u32::MAX`: none), by the concentric zone
    /// model; reflected noise and out-of-range points get none.
    fn patch_ids(&self, cloud: &PointCloud, layout: &ZoneLayout) -> Vec<u32> {
        let c = &self.config;
        let edges = layout.edges;
        let intensity = cloud.intensity.as_deref();
        let noise_floor = -self.sensor_height - 0.8;
        let rnr_tan = c.rnr_ver_angle_thr.to_radians().tan();
        let mut ids = vec![u32::MAX; cloud.len()];
        ids.par_chunks_mut(8192)
            .enumerate()
            .for_each(|(chunk, out)| {
                // compiled for AVX2, a fifth of P_G's time came off: the
                // same arithmetic (Rust fuses no multiply-add unasked)
                crate::math::with_avx2(|| {
                    let base = chunk * 8192;
                    for (k, id) in out.iter_mut().enumerate() {
                        let i = base + k;
                        let p = cloud.points[i];
                        let r = (p[0] * p[0] + p[1] * p[1]).sqrt();
                        // reflected noise: steep, far below the road and dark
                        if c.enable_rnr
                            && p[2] < noise_floor
                            && p[2] < rnr_tan * r
                            && intensity.is_some_and(|v| v[i] < c.rnr_intensity_thr)
                        {
                            continue;
                        }
                        if r <= c.min_range || r > c.max_range {
                            continue;
                        }
                        let z = (1..4).take_while(|&k| r >= edges[k]).count();
                        let nring = c.num_rings_each_zone[z];
                        let nsec = c.num_sectors_each_zone[z];
                        let ring = (((r - edges[z]) / layout.ring_size[z]) as usize).min(nring - 1);
                        let mut theta = fast_atan2(p[1], p[0]);
                        if theta <= 0.0 {
                            theta += std::f32::consts::TAU;
                        }
                        let sector =
                            ((theta * nsec as f32 / std::f32::consts::TAU) as usize).min(nsec - 1);
                        *id = (layout.zone_base[z] + ring * nsec + sector) as u32;
                    }
                })
            });
        ids
    }

    #[allow(clippy::type_complexity)]
    fn run(&self, cloud: &PointCloud) -> (Vec<f32>, Vec<Vec<f32>>, Vec<Vec<f32>>) {
        let c = &self.config;
        let layout = ZoneLayout::new(c);
        let ids = self.patch_ids(cloud, &layout);
        // counting sort into contiguous patches
        let total = layout.ring_of_patch.len();
        let mut start = vec![0usize; total + 1];
        for &id in &ids {
            if id != u32::MAX {
                start[id as usize + 1] += 1;
            }
        }
        for k in 0..total {
            start[k + 1] += start[k];
        }
        let mut fill = start.clone();
        let mut buf = vec![PatchPoint::default(); start[total]];
        for (i, &id) in ids.iter().enumerate() {
            if id != u32::MAX {
                let slot = &mut fill[id as usize];
                buf[*slot] = PatchPoint {
                    p: cloud.points[i],
                    i: i as u32,
                };
                *slot += 1;
            }
        }
        let fits: Vec<PatchFit> = (0..total)
            .into_par_iter()
            .map(|pid| (pid, &buf[start[pid]..start[pid + 1]]))
            .filter(|(_, pts)| pts.len() >= c.num_min_pts)
            .map(|(pid, pts)| PatchFit {
                range: start[pid]..start[pid + 1],
                ..self.fit_patch(pts, layout.zone_of(pid) == 0, layout.ring_of_patch[pid])
            })
            .collect();
        // Per-patch margins, then the ring-wise TGR that needs the ring's stats.
        let k = c.num_rings_of_interest;
        let mut elev_obs = vec![Vec::new(); k];
        let mut flat_obs = vec![Vec::new(); k];
        let mut ringwise_flat: Vec<Vec<f32>> = vec![Vec::new(); layout.rings];
        for f in &fits {
            let (upright, elev, flat) = (f.normal.z as f32, f.mean.z as f32, f.sv[2] as f32);
            if f.ring < k && upright > c.uprightness_thr && elev < self.elevation_thr[f.ring] {
                elev_obs[f.ring].push(elev);
                flat_obs[f.ring].push(flat);
                ringwise_flat[f.ring].push(flat);
            }
        }
        let ring_stats: Vec<(f32, f32)> = ringwise_flat.iter().map(|v| mean_std(v)).collect();
        let mut prob = vec![0.0f32; cloud.len()];
        for f in &fits {
            let p_patch = self.patch_probability(f, ring_stats[f.ring]);
            if p_patch <= 0.0 {
                continue;
            }
            let (nx, ny, nz, d) = (
                f.normal.x as f32,
                f.normal.y as f32,
                f.normal.z as f32,
                f.d as f32,
            );
            for q in &buf[f.range.clone()] {
                let p = q.p;
                let h = nx * p[0] + ny * p[1] + nz * p[2] + d;
                prob[q.i as usize] = p_patch * logistic((c.th_dist - h) / c.height_scale);
            }
            for &i in &f.vertical {
                prob[i as usize] = 0.0;
            }
        }
        (prob, elev_obs, flat_obs)
    }

    /// Patchwork++'s decision, with margins in place of comparisons.
    fn patch_probability(&self, f: &PatchFit, (ring_mean, ring_std): (f32, f32)) -> f32 {
        let c = &self.config;
        if f.ground_count == 0 {
            return 0.0;
        }
        let upright = f.normal.z as f32;
        let m_u = logistic((upright - c.uprightness_thr) / c.uprightness_scale);
        if f.ring >= c.num_rings_of_interest {
            return m_u;
        }
        let heading = f.mean.dot(&f.normal) as f32;
        let m_h = logistic(-heading / 0.05);
        let elev = f.mean.z as f32;
        let flat = (f.sv[2] as f32).max(1e-12);
        let m_e = logistic((self.elevation_thr[f.ring] - elev) / c.elevation_scale);
        let thr_f = self.flatness_thr[f.ring];
        let m_f = if thr_f > 0.0 {
            logistic((thr_f.ln() - flat.ln()) / c.flatness_log_scale)
        } else {
            0.0
        };
        let m_tgr = if c.enable_tgr {
            let mu = ring_mean + 1.5 * ring_std;
            let mut p_flat = if mu > 0.0 {
                logistic(-(flat - mu) / (mu / 10.0))
            } else {
                0.0
            };
            if f.ground_count > 1500 && flat < c.th_dist * c.th_dist {
                p_flat = 1.0;
            }
            let line = if f.sv[1] > 0.0 {
                f.sv[0] / f.sv[1]
            } else {
                f64::MAX
            };
            if line > 8.0 { 0.0 } else { p_flat }
        } else {
            0.0
        };
        m_u * m_h * (1.0 - (1.0 - m_e) * (1.0 - m_f) * (1.0 - m_tgr))
    }

    /// R-VPF then R-GPF on one patch.
    fn fit_patch(&self, pts: &[PatchPoint], nearest_zone: bool, ring: usize) -> PatchFit {
        let c = &self.config;
        let mut fit = PatchFit {
            ring,
            ..Default::default()
        };
        let mut src: Vec<PatchPoint> = pts.to_vec();
        if c.enable_rvpf && nearest_zone {
            for _ in 0..c.num_iter {
                let plane = plane(&self.seeds(&src, nearest_zone, c.th_seeds_v));
                if (plane.normal.z as f32) >= c.uprightness_thr - 0.1 {
                    break;
                }
                let before = src.len();
                src.retain(|q| {
                    let vertical = (plane.height(q.p) as f32).abs() < c.th_dist_v;
                    if vertical {
                        fit.vertical.push(q.i);
                    }
                    !vertical
                });
                if src.len() == before {
                    break;
                }
            }
        }
        let mut pl = plane(&self.seeds(&src, nearest_zone, c.th_seeds));
        let mut ground: Vec<PatchPoint> = Vec::with_capacity(src.len());
        for _ in 0..c.num_iter {
            ground.clear();
            ground.extend(src.iter().filter(|q| (pl.height(q.p) as f32) < c.th_dist));
            pl = plane(&ground);
        }
        fit.normal = pl.normal;
        fit.d = pl.d;
        fit.mean = pl.mean;
        fit.sv = pl.eig;
        fit.ground_count = ground.len();
        fit
    }

    /// Seeds: points within `th` of the mean of the lowest `num_lpr` points
    /// (in the nearest zone, skipping points far below the road when taking
    /// that mean). A selection, not a sort: linear in the patch size.
    fn seeds(&self, pts: &[PatchPoint], nearest_zone: bool, th: f32) -> Vec<PatchPoint> {
        let c = &self.config;
        let floor = if nearest_zone {
            c.adaptive_seed_selection_margin * self.sensor_height
        } else {
            f32::NEG_INFINITY
        };
        let mut zs: Vec<f32> = pts.iter().map(|q| q.p[2]).filter(|&z| z >= floor).collect();
        let k = c.num_lpr.min(zs.len());
        if k > 0 && k < zs.len() {
            zs.select_nth_unstable_by(k - 1, f32::total_cmp);
        }
        let lpr = if k == 0 {
            0.0
        } else {
            zs[..k].iter().sum::<f32>() / k as f32
        };
        pts.iter().copied().filter(|q| q.p[2] < lpr + th).collect()
    }

    fn adapt(&mut self, elev: Vec<Vec<f32>>, flat: Vec<Vec<f32>>) {
        let cap = self.config.max_storage;
        for (i, obs) in elev.into_iter().enumerate() {
            let store = &mut self.elevation_store[i];
            store.extend(obs);
            while store.len() > cap {
                store.pop_front();
            }
            if store.is_empty() {
                continue;
            }
            let (m, s) = mean_std(store.make_contiguous());
            if i == 0 {
                self.elevation_thr[0] = m + 3.0 * s;
                self.sensor_height = -m;
            } else {
                self.elevation_thr[i] = m + 2.0 * s;
            }
        }
        for (i, obs) in flat.into_iter().enumerate() {
            let store = &mut self.flatness_store[i];
            store.extend(obs);
            while store.len() > cap {
                store.pop_front();
            }
        }
        // as Patchwork++: stop at the first ring without enough values
        for i in 0..self.flatness_store.len() {
            if self.flatness_store[i].len() <= 1 {
                break;
            }
            let (m, s) = mean_std(self.flatness_store[i].make_contiguous());
            self.flatness_thr[i] = m + s;
        }
    }
}

/// A PCA plane: unit normal with positive z, offset d (n·p + d = 0), mean
/// and covariance eigenvalues (largest first).
struct Plane {
    normal: Vector3<f64>,
    d: f64,
    mean: Vector3<f64>,
    eig: [f64; 3],
}

impl Plane {
    /// Signed height of `p` above the plane.
    #[inline]
    fn height(&self, p: [f32; 3]) -> f64 {
        self.normal.x * p[0] as f64
            + self.normal.y * p[1] as f64
            + self.normal.z * p[2] as f64
            + self.d
    }
}

fn plane(pts: &[PatchPoint]) -> Plane {
    let n = pts.len().max(1) as f64;
    let mut s = [0.0f64; 3];
    let mut ss = [0.0f64; 6];
    for q in pts {
        let (x, y, z) = (q.p[0] as f64, q.p[1] as f64, q.p[2] as f64);
        s[0] += x;
        s[1] += y;
        s[2] += z;
        ss[0] += x * x;
        ss[1] += x * y;
        ss[2] += x * z;
        ss[3] += y * y;
        ss[4] += y * z;
        ss[5] += z * z;
    }
    let mean = Vector3::new(s[0] / n, s[1] / n, s[2] / n);
    let cov = Matrix3::new(
        ss[0] / n - mean.x * mean.x,
        ss[1] / n - mean.x * mean.y,
        ss[2] / n - mean.x * mean.z,
        ss[1] / n - mean.x * mean.y,
        ss[3] / n - mean.y * mean.y,
        ss[4] / n - mean.y * mean.z,
        ss[2] / n - mean.x * mean.z,
        ss[4] / n - mean.y * mean.z,
        ss[5] / n - mean.z * mean.z,
    );
    let eig = SymmetricEigen::new(cov);
    let mut order = [0usize, 1, 2];
    order.sort_by(|&a, &b| eig.eigenvalues[b].total_cmp(&eig.eigenvalues[a]));
    let mut normal: Vector3<f64> = eig.eigenvectors.column(order[2]).into_owned();
    if normal.z < 0.0 {
        normal = -normal;
    }
    Plane {
        d: -normal.dot(&mean),
        normal,
        mean,
        eig: [
            eig.eigenvalues[order[0]].max(0.0),
            eig.eigenvalues[order[1]].max(0.0),
            eig.eigenvalues[order[2]].max(0.0),
        ],
    }
}

/// One point in a patch: position and cloud index.
#[derive(Debug, Clone, Copy, Default)]
struct PatchPoint {
    p: [f32; 3],
    i: u32,
}

/// Patch numbering of the concentric zone model.
struct ZoneLayout {
    edges: [f32; 5],
    ring_size: [f32; 4],
    zone_base: [usize; 4],
    ring_of_patch: Vec<usize>,
    rings: usize,
}

impl ZoneLayout {
    fn new(c: &GroundConfig) -> ZoneLayout {
        let edges = c.zone_edges();
        let mut zone_base = [0usize; 4];
        let mut ring_of_patch = Vec::new();
        let mut rings = 0;
        for (z, base) in zone_base.iter_mut().enumerate() {
            *base = ring_of_patch.len();
            for r in 0..c.num_rings_each_zone[z] {
                ring_of_patch.extend(std::iter::repeat_n(rings + r, c.num_sectors_each_zone[z]));
            }
            rings += c.num_rings_each_zone[z];
        }
        let ring_size =
            std::array::from_fn(|z| (edges[z + 1] - edges[z]) / c.num_rings_each_zone[z] as f32);
        ZoneLayout {
            edges,
            ring_size,
            zone_base,
            ring_of_patch,
            rings,
        }
    }

    fn zone_of(&self, pid: usize) -> usize {
        (0..4)
            .rev()
            .find(|&z| pid >= self.zone_base[z])
            .unwrap_or(0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A flat road at −1.73 m with a wall and a box standing on it.
    fn scene() -> (PointCloud, Vec<bool>) {
        let mut pts = Vec::new();
        let mut truth = Vec::new();
        for i in 0..300 {
            for j in 0..300 {
                let (x, y) = (-30.0 + i as f32 * 0.2, -30.0 + j as f32 * 0.2);
                let noise = ((i * 7 + j * 13) % 11) as f32 * 0.002;
                pts.push([x, y, -1.73 + noise]);
                truth.push(true);
            }
        }
        for i in 0..200 {
            for k in 0..40 {
                pts.push([10.0, -10.0 + i as f32 * 0.1, -1.7 + k as f32 * 0.1]);
                truth.push(false);
            }
        }
        for i in 0..30 {
            for j in 0..30 {
                pts.push([-6.0 + i as f32 * 0.05, 4.0 + j as f32 * 0.05, -0.5]);
                truth.push(false);
            }
        }
        (PointCloud::from_points(pts), truth)
    }

    #[test]
    fn road_is_ground_and_structure_is_not() {
        let (cloud, truth) = scene();
        let mut g = GroundProbability::new(GroundConfig::default()).unwrap();
        for _ in 0..3 {
            let p = g.estimate(&cloud);
            let r = cloud
                .points
                .iter()
                .map(|p| p[0].hypot(p[1]))
                .collect::<Vec<_>>();
            let mut agree = 0;
            let mut counted = 0;
            for i in 0..cloud.len() {
                if r[i] > 3.0 && r[i] < 40.0 {
                    counted += 1;
                    agree += ((p[i] > 0.5) == truth[i]) as usize;
                }
            }
            assert!(agree as f64 / counted as f64 > 0.97, "{agree}/{counted}");
            assert!(p.iter().all(|v| (0.0..=1.0).contains(v)));
        }
        // the adapted elevation threshold of the nearest ring follows the road
        let (e, _) = g.thresholds();
        assert!(e[0] < -1.5, "elevation threshold {e:?}");
    }

    #[test]
    fn config_toml_and_validation() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("g.toml");
        std::fs::write(&p, "sensor_height = 1.9\nmax_range = 60.0\n").unwrap();
        let c = GroundConfig::from_toml(&p).unwrap();
        assert_eq!(c.sensor_height, 1.9);
        assert_eq!(c.num_sectors_each_zone, vec![16, 32, 54, 32]);
        std::fs::write(&p, "sensor_hieght = 1.9\n").unwrap();
        assert!(
            GroundConfig::from_toml(&p)
                .unwrap_err()
                .to_string()
                .contains("sensor_hieght")
        );
        std::fs::write(&p, "num_rings_each_zone = [2, 4]\n").unwrap();
        assert!(GroundConfig::from_toml(&p).is_err());
    }
}
