//! Compact codes: what a place index keeps of a keyframe in memory.
//!
//! A city's million keyframes, each held by its exact global descriptor,
//! would not fit a replica: a RING is 10.6 KB, a Scan Context 5.4, a
//! learned NetVLAD 1 KB plus the same again as its key. The index keeps
//! a code instead and ranks by it; the store keeps the exact descriptor
//! in the keyframe's payload (its descriptors section, decoded apart
//! from the bulk), and a query reads it back for the few the code ranks
//! best ([`crate::descriptor::DescriptorMetric::rescored`]), ranked again
//! by the exact distance. This is what Qdrant does with its quantized
//! vectors and their originals on disk. Three codes, one a descriptor:
//!
//! - [`RingCode`], 1260 bytes (below).
//! - [`ScanContextCode`], 1204 bytes: the bins as i8 on the keyframe's
//!   own step. The column cosines it gives move by less than what
//!   separates a place from the next candidate, and the re-rank of every
//!   key candidate by the exact descriptor makes a full view's answer
//!   the exact one's.
//! - [`VectorCode`], 260 bytes for a learned 256-d descriptor: Qdrant's
//!   scalar quantization (i8 on the vector's own step), ranked by its dot
//!   product with the f32 query. A learned index has no tree, so it keeps
//!   no key either.
//!
//! # RING's code
//!
//! RING's exact descriptor (its angular DFTs as f32, 7.4 KB; its
//! bird's-eye image, 3.2 KB) is read back for the few the code ranks
//! best: [`super::ring::RESCORED`] re-ranked by the exact correlation,
//! the best of those verified by their coarse pose, which needs the
//! image.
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

use super::ring::Ring;
use super::sector::POLAR_RINGS;
use super::{RingDescriptor, ScanContext, ScanContextDescriptor};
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
                let step = f16::from_f32(i8_step(kept));
                bytes[2 * f..2 * f + 2].copy_from_slice(&step.to_le_bytes());
                // the step as the decoder will read it
                let step = step.to_f32();
                let at = l.angular + f * l.harmonics * 2;
                for (b, v) in bytes[at..at + kept.len()].iter_mut().zip(kept) {
                    *b = to_i8(*v, step);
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
        // the kept bins decoded once, frequency-major: the correlation and
        // the energy each read them all (decoding by the bin's index, two
        // divisions a read, was half a re-rank)
        let mut bins = Vec::with_capacity(l.frequencies * l.harmonics);
        for f in 0..l.frequencies {
            let step = f16::from_le_bytes([self.bytes[2 * f], self.bytes[2 * f + 1]]).to_f32();
            let at = l.angular + f * l.harmonics * 2;
            let v = |b: u8| b as i8 as f32 * step;
            bins.extend(
                self.bytes[at..at + l.harmonics * 2]
                    .chunks_exact(2)
                    .map(|b| Complex::new(v(b[0]), v(b[1]))),
            );
        }
        let bin = |f: usize, k: usize| bins[f * l.harmonics + k];
        let mut corr = ring.correlate(q, l.harmonics, bin);
        // normalised over the harmonics kept, as the exact correlation is
        // over all of them: a keyframe is then at distance 0 from itself
        let query = |f: usize, k: usize| {
            let i = (f * row + k) * 2;
            Complex::new(q.angular[i], q.angular[i + 1])
        };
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
        let cells = POLAR_RINGS * AZIMUTH_BINS;
        let level: [f32; 16] = std::array::from_fn(|v| v as f32 / POLAR_LEVELS);
        // two cells a byte, the low nibble first; a short code reads zeros
        let bytes = self.bytes.get(l.polar..).unwrap_or_default();
        let mut grid: Vec<f32> = bytes
            .iter()
            .take(cells.div_ceil(2))
            .flat_map(|&b| [level[usize::from(b & 0xf)], level[usize::from(b >> 4)]])
            .take(cells)
            .collect();
        grid.resize(cells, 0.0);
        grid
    }
}

/// The energy of the spectrum low-passed to the kept harmonics (by
/// Parseval, as [`Ring::correlate`]'s zero shift of a signal with
/// itself): the first bin once, the others twice (their conjugates), over
/// the angles.
fn kept_energy(ring: &Ring, l: &Layout, bin: impl Fn(usize, usize) -> Complex<f32>) -> f32 {
    let mut e = 0.0f32;
    for f in 0..l.frequencies {
        for k in 0..l.harmonics {
            let twice = if k == 0 || 2 * k == ring.config.angles {
                1.0
            } else {
                2.0
            };
            e += twice * bin(f, k).norm_sqr();
        }
    }
    e / ring.config.angles as f32
}

/// The step that puts `values` on i8's symmetric grid (127 either side of
/// an exact zero): their largest magnitude over 127.
fn i8_step(values: &[f32]) -> f32 {
    values.iter().fold(0.0f32, |m, v| m.max(v.abs())) / 127.0
}

/// `v` on the grid of `step`, as the byte of its i8.
fn to_i8(v: f32, step: f32) -> u8 {
    let q = if step > 0.0 { (v / step).round() } else { 0.0 };
    q.clamp(-127.0, 127.0) as i8 as u8
}

/// Values on an i8 grid with one f32 step, as [`ScanContextCode`] and
/// [`VectorCode`] lay them out: the step's 4 bytes, then a byte a value.
fn quantized(values: &[f32]) -> Box<[u8]> {
    let step = i8_step(values);
    let mut bytes = Vec::with_capacity(4 + values.len());
    bytes.extend(step.to_le_bytes());
    bytes.extend(values.iter().map(|&v| to_i8(v, step)));
    bytes.into_boxed_slice()
}

/// A [`quantized`] layout's step and values, when `bytes` holds `len`
/// values and a finite step.
fn dequantize(bytes: &[u8], len: usize) -> Option<(f32, &[u8])> {
    let (step, values) = bytes.split_first_chunk::<4>()?;
    let step = f32::from_le_bytes(*step);
    (values.len() == len && step.is_finite()).then_some((step, values))
}

/// One keyframe's Scan Context, compactly: its bins (column-major, as
/// [`ScanContextDescriptor::desc`]) as i8 multiples of one f32 step, the
/// largest height over 127 (8 cm for a 10 m façade: a bin's height is
/// the highest point in it, and the column cosine a place is ranked by
/// compares whole columns of them). The keys and norms are made again
/// from the bins.
pub struct ScanContextCode {
    bytes: Box<[u8]>,
}

impl ScanContextCode {
    /// The code of `d`.
    pub fn of(d: &ScanContextDescriptor) -> ScanContextCode {
        ScanContextCode {
            bytes: quantized(&d.desc),
        }
    }

    /// Its bytes, as the store keeps them in the placed record.
    pub fn bytes(&self) -> &[u8] {
        &self.bytes
    }

    /// A code from the bytes [`ScanContextCode::bytes`] gave, for a Scan
    /// Context of the same grid; None when their length says otherwise.
    pub fn from_bytes(sc: &ScanContext, bytes: &[u8]) -> Option<ScanContextCode> {
        dequantize(bytes, sc.config.rings * sc.config.sectors).map(|_| ScanContextCode {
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

    /// The descriptor on its grid: what its distances are taken from.
    pub fn descriptor(&self, sc: &ScanContext) -> ScanContextDescriptor {
        let bins = sc.config.rings * sc.config.sectors;
        let desc = match dequantize(&self.bytes, bins) {
            Some((step, values)) => values.iter().map(|&b| b as i8 as f32 * step).collect(),
            None => vec![0.0; bins],
        };
        sc.from_bins(desc)
    }
}

/// A unit vector (a learned global descriptor) in a byte a value: i8
/// multiples of one f32 step, the largest magnitude over 127, as Qdrant's
/// scalar quantization keeps its vectors in RAM.
pub struct VectorCode {
    bytes: Box<[u8]>,
}

impl VectorCode {
    /// The code of `v`.
    pub fn of(v: &[f32]) -> VectorCode {
        VectorCode {
            bytes: quantized(v),
        }
    }

    /// Its bytes, as the store keeps them in the placed record.
    pub fn bytes(&self) -> &[u8] {
        &self.bytes
    }

    /// A code of `dim` values from the bytes [`VectorCode::bytes`] gave;
    /// None when their length says otherwise.
    pub fn from_bytes(bytes: &[u8], dim: usize) -> Option<VectorCode> {
        dequantize(bytes, dim).map(|_| VectorCode {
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

    /// Its dot product with `q` (0 when their lengths differ).
    pub fn dot(&self, q: &[f32]) -> f32 {
        match dequantize(&self.bytes, q.len()) {
            Some((step, values)) => {
                step * values
                    .iter()
                    .zip(q)
                    .map(|(&b, x)| b as i8 as f32 * x)
                    .sum::<f32>()
            }
            None => 0.0,
        }
    }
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

    #[test]
    fn a_scan_context_code_ranks_as_its_descriptor() {
        use crate::descriptor::{ScanContext, ScanContextConfig};
        let sc = ScanContext::new(ScanContextConfig::for_maps());
        let mut rng = Rng::new(4);
        let clouds: Vec<PointCloud> = (0..12).map(|_| scan(&mut rng)).collect();
        let descs: Vec<_> = clouds.iter().map(|c| sc.describe(c, None)).collect();
        let codes: Vec<ScanContextCode> = descs.iter().map(ScanContextCode::of).collect();
        assert_eq!(codes[0].len(), 4 + 20 * 60);
        for (i, (c, d)) in codes.iter().zip(&descs).enumerate() {
            // each bin within half a step, the step the largest over 127
            let top = d.desc.iter().fold(0.0f32, |m, v| m.max(v.abs()));
            let back = c.descriptor(&sc);
            for (a, b) in back.desc.iter().zip(&d.desc) {
                assert!((a - b).abs() <= top / 254.0 + 1e-6, "{a} against {b}");
            }
            assert!(sc.code_distance(d, c).0 < 1e-3);
            let again = ScanContextCode::from_bytes(&sc, c.bytes()).unwrap();
            assert_eq!(again.bytes(), c.bytes());
            // the place again, every point 20 cm off: first by the code as
            // by the exact descriptor
            let moved = PointCloud::from_points(
                (clouds[i].points.iter())
                    .map(|p| {
                        [
                            p[0] + rng.range(-0.2, 0.2),
                            p[1] + rng.range(-0.2, 0.2),
                            p[2],
                        ]
                    })
                    .collect(),
            );
            let q = sc.describe(&moved, None);
            let by_code: Vec<f32> = codes.iter().map(|c| sc.code_distance(&q, c).0).collect();
            let by_exact: Vec<f32> = descs.iter().map(|c| sc.distance(&q, c).0).collect();
            let best = |v: &[f32]| (0..v.len()).min_by(|&a, &b| v[a].total_cmp(&v[b])).unwrap();
            assert_eq!((best(&by_code), best(&by_exact)), (i, i), "{by_code:?}");
            for (a, b) in by_code.iter().zip(&by_exact) {
                assert!((a - b).abs() < 2e-3, "{a} by the code, {b} exactly");
            }
        }
        assert!(ScanContextCode::from_bytes(&sc, &codes[0].bytes()[1..]).is_none());
        assert!(sc.exact(&codes[0]).is_none());
    }

    #[test]
    fn a_vector_code_keeps_dot_products_and_their_order() {
        let mut rng = Rng::new(6);
        let mut unit = |n: usize| {
            let v: Vec<f32> = (0..n).map(|_| rng.range(-1.0, 1.0)).collect();
            let norm = v.iter().map(|x| x * x).sum::<f32>().sqrt();
            v.into_iter().map(|x| x / norm).collect::<Vec<f32>>()
        };
        let vectors: Vec<Vec<f32>> = (0..40).map(|_| unit(256)).collect();
        let codes: Vec<VectorCode> = vectors.iter().map(|v| VectorCode::of(v)).collect();
        assert_eq!(codes[0].len(), 4 + 256);
        for (i, v) in vectors.iter().enumerate() {
            // the vector again, turned a little
            let noise = unit(256);
            let q: Vec<f32> = v.iter().zip(&noise).map(|(a, b)| a + 0.3 * b).collect();
            let exact: Vec<f32> = vectors
                .iter()
                .map(|c| c.iter().zip(&q).map(|(a, b)| a * b).sum())
                .collect();
            let coded: Vec<f32> = codes.iter().map(|c| c.dot(&q)).collect();
            for (a, b) in coded.iter().zip(&exact) {
                assert!((a - b).abs() < 5e-3, "{a} by the code, {b} exactly");
            }
            let best = |v: &[f32]| (0..v.len()).max_by(|&a, &b| v[a].total_cmp(&v[b])).unwrap();
            assert_eq!((best(&coded), best(&exact)), (i, i));
        }
        let back = VectorCode::from_bytes(codes[0].bytes(), 256).unwrap();
        assert_eq!(back.bytes(), codes[0].bytes());
        assert!(VectorCode::from_bytes(codes[0].bytes(), 255).is_none());
        assert_eq!(codes[0].dot(&[1.0; 3]), 0.0);
    }
}
