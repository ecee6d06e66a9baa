//! What a scan covers, read from the scan itself: which azimuths it saw,
//! how many beams it has and over which elevations. The server infers a
//! query's sensor from these when the query does not name one, and
//! retrieval compares only the azimuths a partial view saw
//! ([`AzimuthMask`]).
//!
//! Beams come from the cloud's own ring field when it has one (PCD, PLY,
//! ROS 2 recordings, the simulator), and otherwise from the order of the
//! points: a spinning LiDAR's scan (KITTI's `.bin` among them) lists each
//! beam's sweep in turn, so a new beam starts where the azimuth starts its
//! sweep again. Elevations alone were the rejected alternative: an
//! HDL-64's beams are a third of a degree apart, and its lasers' vertical
//! offsets move a point's elevation by more than that at 10 m.

use crate::cloud::PointCloud;

use super::{Coverage, SensorPreset};

/// Azimuth bins a mask holds (5° each).
pub const AZIMUTH_BINS: usize = 72;

/// The azimuths a scan saw, in bins of 5° counted from +x (ahead)
/// towards +y.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct AzimuthMask {
    bins: u128,
}

/// The bin of an azimuth (radians, any turn): the mask's, and the
/// sector search's polar grid's, so that a cell and a mask agree.
pub fn bin_of(azimuth: f32) -> usize {
    bin_in_turn(crate::math::wrap_turn(azimuth))
}

/// The bin of an azimuth in [0, τ] (through u32, which a vectorised loop
/// converts to in one instruction).
#[inline(always)]
fn bin_in_turn(a: f32) -> usize {
    ((a / std::f32::consts::TAU * AZIMUTH_BINS as f32) as u32).min(AZIMUTH_BINS as u32 - 1) as usize
}

impl AzimuthMask {
    /// Every azimuth.
    pub fn full() -> AzimuthMask {
        AzimuthMask {
            bins: (1u128 << AZIMUTH_BINS) - 1,
        }
    }

    /// The bins of `[from, to]` (radians, counter-clockwise).
    pub fn sector(from: f32, to: f32) -> AzimuthMask {
        let mut bins = 0u128;
        let steps = (((to - from) / std::f32::consts::TAU) * AZIMUTH_BINS as f32 * 4.0).ceil();
        for k in 0..=(steps.max(0.0) as usize) {
            let a = from + (to - from) * k as f32 / steps.max(1.0);
            bins |= 1 << bin_of(a);
        }
        AzimuthMask { bins }
    }

    /// The bins with returns beyond the car (2 m), at least a twentieth of
    /// an even share each: a stray reflection does not make a bin seen,
    /// and a bin facing an open field still has its road.
    pub fn of(cloud: &PointCloud) -> AzimuthMask {
        AzimuthMask::of_azimuths(cloud, &azimuths(cloud))
    }

    /// As [`AzimuthMask::of`], with each point's azimuth already made.
    fn of_azimuths(cloud: &PointCloud, azimuths: &[f32]) -> AzimuthMask {
        // the bins first, in a loop that vectorises (a point within the car
        // gets bin AZIMUTH_BINS, counted apart), then their counts
        let bins: Vec<u8> = crate::math::with_avx2(|| {
            (cloud.points.iter().zip(azimuths))
                .map(|(p, &a)| {
                    // bin_of for an atan2's [−π, π], without the branch to
                    // rem_euclid that keeps a loop from vectorising
                    let bin = bin_in_turn(if a < 0.0 {
                        a + std::f32::consts::TAU
                    } else {
                        a
                    });
                    if p[0] * p[0] + p[1] * p[1] < 4.0 {
                        AZIMUTH_BINS as u8
                    } else {
                        bin as u8
                    }
                })
                .collect()
        });
        let mut counts = [0u32; AZIMUTH_BINS + 1];
        for &b in &bins {
            counts[b as usize] += 1;
        }
        let total = cloud.len() as u32 - counts[AZIMUTH_BINS];
        let floor = (total / AZIMUTH_BINS as u32 / 20).max(2);
        let mut bins = 0u128;
        for (k, &c) in counts[..AZIMUTH_BINS].iter().enumerate() {
            if c >= floor {
                bins |= 1 << k;
            }
        }
        AzimuthMask { bins }
    }

    pub fn bins(&self) -> usize {
        self.bins.count_ones() as usize
    }

    /// Whether bin `k` was seen.
    pub fn has(&self, k: usize) -> bool {
        k < AZIMUTH_BINS && self.bins & (1 << k) != 0
    }

    /// Whether an azimuth (radians) was seen.
    pub fn contains(&self, azimuth: f32) -> bool {
        self.has(bin_of(azimuth))
    }

    /// The field of view it covers (degrees).
    pub fn fov_deg(&self) -> f32 {
        self.bins() as f32 * 360.0 / AZIMUTH_BINS as f32
    }

    /// A full turn, but for a few bins (a pole against the sensor, an
    /// open field to one side).
    pub fn is_full(&self) -> bool {
        self.bins() >= AZIMUTH_BINS - 4
    }

    /// The direction it is centred on (radians, in (−π, π]): the circular
    /// mean of its bins.
    pub fn centre(&self) -> f32 {
        let (mut s, mut c) = (0.0f32, 0.0f32);
        for k in (0..AZIMUTH_BINS).filter(|&k| self.has(k)) {
            let a = (k as f32 + 0.5) * std::f32::consts::TAU / AZIMUTH_BINS as f32;
            s += a.sin();
            c += a.cos();
        }
        s.atan2(c)
    }

    /// The mask turned by `yaw` (radians): where these azimuths lie in a
    /// frame turned by `yaw` from this one.
    pub fn turned(&self, yaw: f32) -> AzimuthMask {
        let shift = (yaw.rem_euclid(std::f32::consts::TAU) / std::f32::consts::TAU
            * AZIMUTH_BINS as f32)
            .round() as usize
            % AZIMUTH_BINS;
        let mut bins = 0u128;
        for k in (0..AZIMUTH_BINS).filter(|&k| self.has(k)) {
            bins |= 1 << ((k + shift) % AZIMUTH_BINS);
        }
        AzimuthMask { bins }
    }
}

/// Each point's beam: the cloud's ring field, or else recovered from the
/// order of the points (see the module doc). None for a cloud too small
/// to tell.
pub fn beams_of(cloud: &PointCloud) -> Option<Vec<u16>> {
    let azimuths = azimuths(cloud);
    beams_seen(
        cloud,
        &AzimuthMask::of_azimuths(cloud, &azimuths),
        &azimuths,
    )
}

/// Each point's azimuth (radians, in [−π, π]), in one pass that
/// vectorises: the mask and the beams both read them, and made a point at
/// a time they were most of a query's sensor inference.
fn azimuths(cloud: &PointCloud) -> Vec<f32> {
    crate::math::with_avx2(|| {
        (cloud.points.iter())
            .map(|p| crate::math::fast_atan2(p[1], p[0]))
            .collect()
    })
}

/// As [`beams_of`], with the scan's mask and azimuths already made.
fn beams_seen(cloud: &PointCloud, mask: &AzimuthMask, azimuths: &[f32]) -> Option<Vec<u16>> {
    if let Some(r) = &cloud.ring {
        return Some(r.clone());
    }
    if cloud.len() < 100 {
        return None;
    }
    let centre = mask.centre();
    // a sweep starts over where the azimuth jumps back past its seam: 0
    // (ahead) for a full turn, the view's edge for a partial one, where
    // the azimuth is counted from the view's centre
    // (a jump back of more than half the view, after a quarter of it swept)
    let fov = mask.fov_deg().to_radians();
    let (seam, travel, jump) = if mask.is_full() {
        (0.0, std::f32::consts::FRAC_PI_2, std::f32::consts::PI)
    } else {
        (centre + std::f32::consts::PI, fov / 4.0, fov / 2.0)
    };
    let rel = |a: f32| crate::math::wrap_turn(a - seam);
    let mut out = Vec::with_capacity(cloud.len());
    let (mut beam, mut swept) = (0u16, 0.0f32);
    let mut prev = rel(azimuths[0]);
    for &a in azimuths {
        let a = rel(a);
        let step = a - prev;
        if step < -jump && swept >= travel {
            beam = beam.saturating_add(1);
            swept = 0.0;
        } else if step > 0.0 && step < jump {
            swept += step;
        }
        prev = a;
        out.push(beam);
    }
    Some(out)
}

/// Beams with at least ten points (a beam into the sky has few).
fn count_beams(beams: &[u16]) -> usize {
    // a count a beam number (at most 65 536 of them), not a HashMap: its
    // hashing of every point was a tenth of a query's sensor inference
    let Some(&top) = beams.iter().max() else {
        return 0;
    };
    let mut counts = vec![0u32; top as usize + 1];
    for &b in beams {
        counts[b as usize] += 1;
    }
    counts.iter().filter(|&&n| n >= 10).count()
}

/// What a scan covers: its beams, its horizontal field of view, and the
/// elevations its points lie between (the 1st and 99th percentiles).
pub fn coverage_of(cloud: &PointCloud) -> Coverage {
    seen(cloud).1
}

/// The azimuths a scan saw and what it covers, each point's azimuth made
/// once for both (the server's sensor inference, on every query).
pub fn seen(cloud: &PointCloud) -> (AzimuthMask, Coverage) {
    let azimuths = azimuths(cloud);
    let mask = AzimuthMask::of_azimuths(cloud, &azimuths);
    let beams = beams_seen(cloud, &mask, &azimuths).map_or(0, |b| count_beams(&b));
    let mut el: Vec<f32> = cloud
        .points
        .iter()
        .step_by(7)
        .filter(|p| p[0] * p[0] + p[1] * p[1] > 4.0)
        .map(|p| crate::math::fast_atan2(p[2], p[0].hypot(p[1])).to_degrees())
        .collect();
    // the two percentiles by selection, not a sort of every elevation:
    // the same values
    let mut at = |q: f32| {
        let k = ((el.len() as f32 - 1.0) * q).round() as usize;
        if k < el.len() {
            *el.select_nth_unstable_by(k, f32::total_cmp).1
        } else {
            0.0
        }
    };
    let vertical_deg = (at(0.99), at(0.01));
    let coverage = Coverage {
        beams,
        horizontal_fov_deg: mask.fov_deg(),
        vertical_deg,
    };
    (mask, coverage)
}

/// What `target` would have seen of a scan made by a denser or wider
/// sensor: the azimuths of its horizontal field of view, centred ahead,
/// and every n-th beam, n the scan's beams over `target`'s (rounded). The
/// vertical field of view stays the scan's (the simulator renders a
/// sensor's own). Evaluations and tests make their partial and sparse
/// queries so, from real scans as from simulated ones.
pub fn view(cloud: &PointCloud, target: SensorPreset) -> PointCloud {
    let want = target.coverage();
    let beams = beams_of(cloud);
    let every = beams.as_ref().map_or(1, |b| {
        ((count_beams(b) as f32 / want.beams as f32).round() as u16).max(1)
    });
    let half = want.horizontal_fov_deg.to_radians() / 2.0;
    let partial = want.horizontal_fov_deg < 360.0;
    // the beams found go with the points, so that a view of a view, or
    // the server, need not find them again in a cut sweep
    let with_beams = PointCloud {
        ring: beams.clone(),
        ..cloud.clone()
    };
    with_beams.select(|i| {
        let p = cloud.points[i];
        let seen = !partial || crate::math::fast_atan2(p[1], p[0]).abs() <= half;
        let beam = beams.as_ref().is_none_or(|b| b[i] % every == 0);
        seen && beam
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A spinning sensor's scan in its firing order: `beams` sweeps from
    /// ahead round to ahead, each of `steps` returns off a cylinder.
    fn sweeps(beams: usize, steps: usize) -> PointCloud {
        let mut pts = Vec::new();
        for b in 0..beams {
            let el = (2.0 - 26.0 * b as f32 / beams as f32).to_radians();
            for k in 0..steps {
                let a = std::f32::consts::TAU * k as f32 / steps as f32;
                let r = 15.0 + 3.0 * (3.0 * a).sin();
                pts.push([r * a.cos(), r * a.sin(), r * el.tan()]);
            }
        }
        PointCloud::from_points(pts)
    }

    #[test]
    fn beams_and_azimuths_from_the_order_of_the_points() {
        let full = sweeps(64, 900);
        let c = coverage_of(&full);
        assert_eq!(c.beams, 64);
        assert!(AzimuthMask::of(&full).is_full());
        assert_eq!(SensorPreset::nearest(&c), SensorPreset::Hdl64);
        // the 120° ahead, every 4th beam: 16 beams over a third of a turn
        let cut = view(&view(&full, SensorPreset::At128), SensorPreset::Vlp16);
        let c = coverage_of(&cut);
        assert_eq!(c.beams, 16, "{c:?}");
        assert!((c.horizontal_fov_deg - 120.0).abs() <= 10.0, "{c:?}");
        let mask = AzimuthMask::of(&cut);
        assert!(mask.contains(0.0) && !mask.contains(std::f32::consts::PI));
        assert!(mask.centre().abs() < 0.05, "{}", mask.centre());
        assert_eq!(
            SensorPreset::nearest(&coverage_of(&view(&full, SensorPreset::At128))),
            SensorPreset::At128
        );
    }

    /// The mask and the coverage as they were made before their passes
    /// were vectorised: a point at a time, each bin by `bin_of`, the
    /// elevations sorted.
    fn reference(cloud: &PointCloud) -> (AzimuthMask, usize, (f32, f32)) {
        let mut counts = [0u32; AZIMUTH_BINS];
        let mut total = 0;
        for p in &cloud.points {
            if p[0] * p[0] + p[1] * p[1] >= 4.0 {
                counts[bin_of(crate::math::fast_atan2(p[1], p[0]))] += 1;
                total += 1;
            }
        }
        let floor = (total / AZIMUTH_BINS as u32 / 20).max(2);
        let bins = (0..AZIMUTH_BINS)
            .filter(|&k| counts[k] >= floor)
            .fold(0u128, |b, k| b | 1 << k);
        let mask = AzimuthMask { bins };
        let mut per_beam = std::collections::HashMap::<u16, usize>::new();
        for b in beams_seen(cloud, &mask, &azimuths(cloud)).unwrap_or_default() {
            *per_beam.entry(b).or_default() += 1;
        }
        let mut el: Vec<f32> = (cloud.points.iter().step_by(7))
            .filter(|p| p[0] * p[0] + p[1] * p[1] > 4.0)
            .map(|p| crate::math::fast_atan2(p[2], p[0].hypot(p[1])).to_degrees())
            .collect();
        el.sort_by(f32::total_cmp);
        let at = |q: f32| el[((el.len() as f32 - 1.0) * q).round() as usize];
        let beams = per_beam.values().filter(|&&n| n >= 10).count();
        (mask, beams, (at(0.99), at(0.01)))
    }

    #[test]
    fn the_vectorised_passes_see_what_a_point_at_a_time_saw() {
        let full = sweeps(64, 900);
        let mut rng = crate::rng::Rng::new(7);
        // points on the bins' edges, within the car, and a partial view
        let mut edges = full.clone();
        for k in 0..AZIMUTH_BINS * 40 {
            let a = (k / 40) as f32 * std::f32::consts::TAU / AZIMUTH_BINS as f32 - 1e-7;
            let r = [1.0, 1.99, 2.0, 2.01, 30.0][k % 5];
            edges
                .points
                .push([r * a.cos(), r * a.sin(), rng.range(-2.0, 1.0)]);
        }
        let partial = view(&full, SensorPreset::At128);
        for cloud in [full, edges, partial] {
            let (mask, coverage) = seen(&cloud);
            let (want, beams, vertical) = reference(&cloud);
            assert_eq!(mask, want);
            assert_eq!(AzimuthMask::of(&cloud), want);
            assert_eq!((coverage.beams, coverage.vertical_deg), (beams, vertical));
        }
    }

    #[test]
    fn masks_turn_and_sectors_cover() {
        let s = AzimuthMask::sector(-std::f32::consts::FRAC_PI_3, std::f32::consts::FRAC_PI_3);
        assert!((s.fov_deg() - 120.0).abs() <= 10.0, "{}", s.fov_deg());
        let t = s.turned(std::f32::consts::PI);
        assert!(t.contains(std::f32::consts::PI) && !t.contains(0.0));
        assert_eq!(t.bins(), s.bins());
        assert!(AzimuthMask::full().is_full());
    }

    #[test]
    fn names_round_trip() {
        for s in SensorPreset::ALL {
            assert_eq!(SensorPreset::named(s.name()).unwrap(), s);
            assert_eq!(serde_json::to_value(s).unwrap(), s.name());
            assert_eq!(SensorPreset::nearest(&s.coverage()), s);
        }
        let e = SensorPreset::named("hdl32").unwrap_err().to_string();
        assert!(e.contains(SensorPreset::NAMES), "{e}");
    }
}
