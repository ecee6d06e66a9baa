//! RING's compact code: what a place index keeps of a keyframe in memory.
//!
//! A RING is 10.6 KB (its angular DFTs as f32, 7.4 KB; its bird's-eye
//! image, 3.2 KB), and a city's million keyframes held so would be
//! 11 GB a replica. The index keeps a code instead, 1260 bytes, and
//! ranks by it; the store keeps the exact RING in the keyframe's payload
//! (its descriptors section, decoded apart from the bulk), and a query
//! reads it back for the few the code ranks best: [`super::ring::RESCORED`]
//! re-ranked by the exact correlation, the best of those verified by their
//! coarse pose, which needs the image. This is what Qdrant does with its
//! quantized vectors and their originals on disk.
//!
//! The code:
//! - **The low harmonics of each frequency's angular DFT**, an i8 each of
//!   re and im on the frequency's own scale (an f16). The correlation
//!   from them is the exact one low-passed along the angles: the same
//!   peaks, broader. [`HARMONICS`] of the 31.
//! - **The polar occupancy grid** a partial view ranks by
//!   ([`super::sector`]), 4 bits a bin: a partial query ranks every
//!   keyframe of a map up to [`super::sector::SECTOR_EXHAUSTIVE`], too
//!   many to read from the store.
//!
//! The invariant key stays f32 beside it, in the index's k-d tree.
//!
//! Choices, measured with `placemap eval place-recognition --descriptor
//! ring --skip-protocol2` on simulated KITTI 08 (seed 0, 4071 frames, 330
//! revisits; Protocol 1 AP / R@1), against 0.98716 / 0.97879 with every
//! RING in memory:
//! - **16 harmonics**: 0.98716 / 0.97879; **8**: 0.98720 / 0.97879, at
//!   half the bytes. The exact re-rank of the best 20 makes up for what
//!   the low-pass blurs.
//! - **Normalised over the harmonics kept** (the correlation divided by
//!   both sides' low-passed energy, so that a keyframe is at 0 from
//!   itself, as with the exact one): 0.98726 / 0.97879. Without it, a
//!   keyframe with its energy in the low harmonics looked nearer.
//! - **The polar grid at 4 bits** (f32 before): the 120° view ahead
//!   (`--query-sensor at128`) went from 0.87014 / 0.94242 to 0.86985 /
//!   0.93939, one query of 330.

use half::f16;
use rustfft::num_complex::Complex;

use super::RingDescriptor;
use super::ring::Ring;
use super::sector::POLAR_RINGS;
use crate::sensor::view::AZIMUTH_BINS;

/// Harmonics a frequency's code keeps, of `angles / 2 + 1` (31).
pub const HARMONICS: usize = 8;

/// Levels of the polar grid's 4-bit shares.
const POLAR_LEVELS: f32 = 15.0;

/// One keyframe's RING, compactly: the scales (an f16 a frequency), the
/// angular codes (i8, re and im, [`HARMONICS`] a frequency), then the
/// polar shares (4 bits, two a byte), in one allocation.
pub struct RingCode {
    bytes: Box<[u8]>,
}

/// Where each part of a code starts, for a RING's configuration.
struct Layout {
    frequencies: usize,
    harmonics: usize,
    angular: usize,
    polar: usize,
    len: usize,
}

impl Layout {
    fn of(ring: &Ring) -> Layout {
        let frequencies = ring.config.frequencies;
        let harmonics = HARMONICS.min(ring.angular_bins());
        let angular = 2 * frequencies;
        let polar = angular + frequencies * harmonics * 2;
        Layout {
            frequencies,
            harmonics,
            angular,
            polar,
            len: polar + (POLAR_RINGS * AZIMUTH_BINS).div_ceil(2),
        }
    }
}

impl RingCode {
    /// The code of `d`.
    pub fn of(ring: &Ring, d: &RingDescriptor) -> RingCode {
        let l = Layout::of(ring);
        let row = ring.angular_bins();
        let mut bytes = vec![0u8; l.len];
        if d.angular.len() == l.frequencies * row * 2 {
            for f in 0..l.frequencies {
                let kept = &d.angular[f * row * 2..(f * row + l.harmonics) * 2];
                let top = kept.iter().fold(0.0f32, |m, v| m.max(v.abs()));
                let step = top / 127.0;
                bytes[2 * f..2 * f + 2].copy_from_slice(&f16::from_f32(step).to_le_bytes());
                // the step as the decoder will read it
                let step = f16::from_f32(step).to_f32();
                let at = l.angular + f * l.harmonics * 2;
                for (b, v) in bytes[at..at + kept.len()].iter_mut().zip(kept) {
                    let q = if step > 0.0 { (v / step).round() } else { 0.0 };
                    *b = q.clamp(-127.0, 127.0) as i8 as u8;
                }
            }
        }
        for (i, share) in ring.polar(&d.bev).iter().enumerate() {
            let q = (share.clamp(0.0, 1.0) * POLAR_LEVELS).round() as u8;
            bytes[l.polar + i / 2] |= q << (4 * (i % 2));
        }
        RingCode {
            bytes: bytes.into_boxed_slice(),
        }
    }

    /// Its bytes, as the store keeps them in the placed record.
    pub fn bytes(&self) -> &[u8] {
        &self.bytes
    }

    /// A code from the bytes [`RingCode::bytes`] gave, for a RING of the
    /// same configuration; None when their length says otherwise.
    pub fn from_bytes(ring: &Ring, bytes: &[u8]) -> Option<RingCode> {
        (bytes.len() == Layout::of(ring).len).then(|| RingCode {
            bytes: bytes.into(),
        })
    }

    /// Bytes it holds (its allocation).
    pub fn len(&self) -> usize {
        self.bytes.len()
    }

    pub fn is_empty(&self) -> bool {
        self.bytes.is_empty()
    }

    /// RING's distance from `q` to the keyframe this is the code of, and
    /// the yaw mod π, by the low-passed correlation.
    pub fn distance(&self, ring: &Ring, q: &RingDescriptor) -> (f32, Option<f32>) {
        let l = Layout::of(ring);
        if self.bytes.len() != l.len {
            return (1.0, None);
        }
        let row = ring.angular_bins();
        let steps: Vec<f32> = (0..l.frequencies)
            .map(|f| f16::from_le_bytes([self.bytes[2 * f], self.bytes[2 * f + 1]]).to_f32())
            .collect();
        let bin = |i: usize| {
            let (f, k) = (i / 2 / row, (i / 2) % row);
            let at = l.angular + (f * l.harmonics + k) * 2;
            let v = |b: u8| b as i8 as f32 * steps[f];
            Complex::new(v(self.bytes[at]), v(self.bytes[at + 1]))
        };
        let mut corr = ring.correlate(q, l.harmonics, bin);
        // normalised over the harmonics kept, as the exact correlation is
        // over all of them: a keyframe is then at distance 0 from itself
        let query = |i: usize| Complex::new(q.angular[i], q.angular[i + 1]);
        let norm = (kept_energy(ring, &l, query) * kept_energy(ring, &l, bin)).sqrt();
        if norm <= 0.0 {
            return (1.0, None);
        }
        corr.iter_mut().for_each(|v| *v /= norm);
        Ring::peak_distance(Ring::peak(&corr))
    }

    /// The polar occupancy grid (sector-major, as [`Ring::polar`]), on
    /// its 4-bit levels.
    pub fn polar(&self, ring: &Ring) -> Vec<f32> {
        let l = Layout::of(ring);
        (0..POLAR_RINGS * AZIMUTH_BINS)
            .map(|i| {
                let b = self.bytes.get(l.polar + i / 2).copied().unwrap_or(0);
                f32::from((b >> (4 * (i % 2))) & 0xf) / POLAR_LEVELS
            })
            .collect()
    }
}

/// The energy of the spectrum low-passed to the kept harmonics (by
/// Parseval, as [`Ring::correlate`]'s zero shift of a signal with
/// itself): the first bin once, the others twice (their conjugates), over
/// the angles.
fn kept_energy(ring: &Ring, l: &Layout, bin: impl Fn(usize) -> Complex<f32>) -> f32 {
    let row = ring.angular_bins();
    let mut e = 0.0f32;
    for f in 0..l.frequencies {
        for k in 0..l.harmonics {
            let twice = if k == 0 || 2 * k == ring.config.angles {
                1.0
            } else {
                2.0
            };
            e += twice * bin((f * row + k) * 2).norm_sqr();
        }
    }
    e / ring.config.angles as f32
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cloud::PointCloud;
    use crate::descriptor::{DescriptorMetric, GlobalDescriptor};
    use crate::rng::Rng;

    fn scan(rng: &mut Rng) -> PointCloud {
        let mut pts = Vec::new();
        for _ in 0..40 {
            let (cx, cy) = (rng.range(-60.0, 60.0), rng.range(-60.0, 60.0));
            for k in 0..60 {
                pts.push([
                    cx + rng.range(-2.0, 2.0),
                    cy + rng.range(-2.0, 2.0),
                    k as f32 * 0.1,
                ]);
            }
        }
        PointCloud::from_points(pts)
    }

    #[test]
    fn the_code_ranks_as_the_descriptor_does() {
        let ring = Ring::default();
        let mut rng = Rng::new(3);
        let clouds: Vec<PointCloud> = (0..12).map(|_| scan(&mut rng)).collect();
        let descs: Vec<RingDescriptor> = clouds.iter().map(|c| ring.describe(c, None)).collect();
        let codes: Vec<RingCode> = descs.iter().map(|d| RingCode::of(&ring, d)).collect();
        assert!(codes[0].len() < 1300, "{} bytes", codes[0].len());
        for (i, cloud) in clouds.iter().enumerate() {
            assert!(codes[i].distance(&ring, &descs[i]).0 < 1e-3);
            // the same place scanned again, every point 20 cm off: first
            // by the code as by the exact descriptor
            let again = PointCloud::from_points(
                cloud
                    .points
                    .iter()
                    .map(|p| {
                        [
                            p[0] + rng.range(-0.2, 0.2),
                            p[1] + rng.range(-0.2, 0.2),
                            p[2],
                        ]
                    })
                    .collect(),
            );
            let q = ring.describe(&again, None);
            let by_code: Vec<f32> = codes.iter().map(|c| c.distance(&ring, &q).0).collect();
            let by_exact: Vec<f32> = descs.iter().map(|c| ring.distance(&q, c).0).collect();
            let best = |v: &[f32]| (0..v.len()).min_by(|&a, &b| v[a].total_cmp(&v[b])).unwrap();
            assert_eq!((best(&by_code), best(&by_exact)), (i, i), "{by_code:?}");
        }
        // the polar grid on its levels
        let exact = ring.polar(&descs[0].bev);
        for (a, b) in codes[0].polar(&ring).iter().zip(&exact) {
            assert!((a - b).abs() <= 0.5 / POLAR_LEVELS + 1e-6);
        }
        assert!(ring.exact(&codes[0]).is_none());
    }

    #[test]
    fn a_turned_scan_finds_its_yaw_through_the_code() {
        let ring = Ring::default();
        let mut rng = Rng::new(9);
        let cloud = scan(&mut rng);
        let c = RingCode::of(&ring, &ring.describe(&cloud, None));
        let yaw = 0.7f32;
        let (s, co) = yaw.sin_cos();
        let turned = PointCloud::from_points(
            cloud
                .points
                .iter()
                .map(|p| [co * p[0] + s * p[1], -s * p[0] + co * p[1], p[2]])
                .collect(),
        );
        let (d, y) = c.distance(&ring, &ring.describe(&turned, None));
        let y = y.unwrap();
        let err = crate::math::wrap_angle(2.0 * (y - yaw)) / 2.0;
        assert!(d < 0.1 && err.abs() < 0.06, "distance {d}, yaw {y}");
    }
}
