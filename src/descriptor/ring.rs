//! RING (Lu et al., IROS 2022; RING++, T-RO 2023): a global descriptor that
//! survives the vehicle turning *and* standing a lane to the side, and
//! that says by how much.
//!
//! 1. A bird's-eye occupancy image of the scan's non-ground points (P_G ≤
//!    0.5, above their block's ground), over a disc (a square's corners
//!    would turn in and out of view with the yaw).
//! 2. Its Radon transform, a sinogram of angle θ ∈ [0, π) × offset ρ,
//!    each occupied cell a unit mass at its points' centroid (which turns
//!    with the scan, where a cell's centre turns with the grid), each
//!    angle bin the mean of four angles across it (one sample a bin
//!    aliases, and a yaw between bins then costs more than it should). A
//!    yaw α of the scan shifts it by α along θ; a translation t shifts the
//!    row at θ by t·(cos θ, sin θ) along ρ.
//! 3. The magnitude of each row's DFT along ρ (log-compressed): the shift
//!    along ρ drops out, so what is left is translation invariant and
//!    turns with the scan as a circular shift along θ (mod π, since the
//!    row at θ + π is the row at θ reversed, whose magnitude is the same).
//! 4. Matching: the circular cross-correlation along θ (by FFT) of two
//!    such spectra gives the score and the yaw mod π. Which of yaw and
//!    yaw + π is right, and the x/y, come from a 2-D phase correlation of
//!    the bird's-eye images turned by each ([`Ring::coarse_pose`]).
//! 5. Retrieval: the spectrum's mean over θ, per frequency, does not change
//!    with yaw either, so it is the fully invariant key the k-d tree holds;
//!    the correlation re-ranks the tree's candidates (that of the index's
//!    compact code, [`super::code`], then the exact one for the best
//!    [`RESCORED`]), and the best few are verified by their coarse pose
//!    ([`GlobalDescriptor::verified_distance`]): a translation-invariant
//!    score cannot tell the keyframe 2 m away from the one 8 m down the
//!    same street, and the coarse translation can.
//!
//! Choices, measured with `placemap eval place-recognition --descriptor
//! ring --brute-force --skip-protocol2 --ring-config F` on simulated KITTI
//! 08 (seed 11, stride 3, 108 reverse revisits; Protocol 1 AP / R@1; the
//! first ones before centroids and oversampling, which then took a real
//! scan turned by 71° from 0.079 to 0.051 of distance to itself):
//! - **Occupancy, not height**: 0.855 / 0.870 against 0.789 / 0.806 for the
//!   highest point above the ground (RING's own choice too): a tall
//!   building seen from its other side is partly hidden, and heights
//!   weight what is hidden most.
//! - **log(1 + |DFT|)**: 0.890 / 0.907; the raw magnitudes let the lowest
//!   frequencies dominate.
//! - **The grid: 160 × 160 cells of 1 m over ±80 m**: 0.905 / 0.954 against
//!   0.890 / 0.907 at ±60 m and 0.838 / 0.861 at ±50 m, and 0.823 / 0.852
//!   for 1.33 m cells over ±80 m. RING's 120 cells over ±70 m are 1.17 m
//!   cells; the translation comes out in cells, so 1 m cells make a lane
//!   (3.5 m) three and a half of them. An HDL-64 still sees façades at
//!   80 m.
//! - **60 angles over π** (3° bins): 120 gave 0.879 against 0.890 and cost
//!   twice the memory; ICP refines the yaw.
//! - **30 offset frequencies** after the constant one (the image's mass,
//!   the same at every angle).
//! - **Verification by the coarse pose**, 0.02 of distance a metre of
//!   coarse translation over the best 5: 0.993 / 1.000 (0.01: 0.986 /
//!   1.000; 0.05: 0.958 / 1.000); ranking the aligned images' correlation
//!   instead gave 0.795 / 0.815.
//!
//! What it is not for: registration. The coarse pose is good to a bin and
//! a cell; the relocalizer takes it as a starting pose.

use std::sync::Arc;

use rayon::prelude::*;
use realfft::{ComplexToReal, RealFftPlanner, RealToComplex};
use rustfft::num_complex::Complex;
use rustfft::{Fft, FftPlanner};
use serde::{Deserialize, Serialize};

use super::{CoarsePose, DescriptorMetric, GlobalDescriptor};
use crate::cloud::PointCloud;

/// RING's parameters, with the reasons in the module doc.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RingConfig {
    /// Cells a side of the bird's-eye grid (also the sinogram's offsets).
    pub cells: usize,
    /// Half the grid's width (m); only the disc of this radius counts.
    pub range: f32,
    /// Radon angles over [0, π).
    pub angles: usize,
    /// Offset frequencies kept, from the first non-constant one.
    pub frequencies: usize,
    /// Where the road is when a part of the grid saw no ground (m below
    /// the sensor).
    pub sensor_height: f32,
    /// Points with P_G above this are ground and left out.
    pub ground_threshold: f32,
    /// What a metre of coarse translation adds to the distance when a
    /// candidate is verified.
    pub translation_weight: f32,
}

impl Default for RingConfig {
    fn default() -> Self {
        RingConfig {
            cells: 160,
            range: 80.0,
            angles: 60,
            frequencies: 30,
            sensor_height: 1.73,
            ground_threshold: 0.5,
            translation_weight: 0.02,
        }
    }
}

/// Key-space candidates the correlation re-ranks a query (measured with
/// the exact one, some 4 µs a candidate; at 50 the key missed 5 of 108
/// sim 08 revisits that the correlation finds, at 500 none; the index
/// ranks them by its compact code's now, [`super::code`]).
pub const KEY_CANDIDATES: usize = 500;

/// The best candidates by the code's correlation ([`super::code`]) that
/// are ranked again by the exact one, their descriptors read from the
/// store.
pub const RESCORED: usize = 20;

/// The best candidates by correlation that are verified by their coarse
/// pose (a phase correlation each, about 1 ms).
pub const VERIFIED: usize = 5;

impl RingConfig {
    /// The side of a cell (m).
    pub fn cell(&self) -> f32 {
        2.0 * self.range / self.cells as f32
    }
}

/// A phase correlation's peak: the shift (m) and its height.
pub(super) type Peak = ([f32; 2], f32);

/// One scan's RING.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RingDescriptor {
    /// The spectrum (log |DFT along ρ| of the sinogram, zero-mean and
    /// unit-norm, so that the correlation is a normalised one), held as
    /// each frequency's DFT along the angles: `angles / 2 + 1` complex bins
    /// a frequency, re and im interleaved, frequency-major. Held so rather
    /// than as the spectrum itself (the same 7.4 KB), because matching a
    /// candidate then needs no forward FFT of either side, only one
    /// inverse ([`Ring::correlation`]); [`Ring::spectrum_of`] gives the
    /// spectrum back.
    pub angular: Vec<f32>,
    /// The spectrum's mean over angles, a frequency each: invariant to yaw
    /// and translation, the k-d tree's key.
    pub key: Vec<f32>,
    /// The bird's-eye occupancy image, a bit a cell (cell `ix * cells +
    /// iy` is bit `k % 8` of byte `k / 8`): 3.2 KB at 160 × 160.
    #[serde(with = "serde_bytes")]
    pub bev: Vec<u8>,
}

/// Radon angles averaged into each angle bin ([`Ring::spectrum`]).
const OVERSAMPLE: usize = 4;

/// Angle bins one task of [`Ring::spectrum`] makes (a quarter of RING's
/// 60: a task is some 0.6 ms on one core).
const BINS_A_TASK: usize = 15;

/// A real signal's spectrum has a real first bin (and, for an even length
/// `n`, a real last one): rounding must not make the inverse refuse it.
fn real_ends(bins: &mut [Complex<f32>], n: usize) {
    if let Some(first) = bins.first_mut() {
        first.im = 0.0;
    }
    if n.is_multiple_of(2)
        && let Some(last) = bins.last_mut()
    {
        last.im = 0.0;
    }
}

/// Whether cell `k` of a packed image is occupied.
pub(super) fn occupied(bev: &[u8], k: usize) -> bool {
    bev.get(k / 8).is_some_and(|b| b & (1 << (k % 8)) != 0)
}

/// `to` = `from` transposed, both n × n and row-major, by tiles of 16 ×
/// 16 (a tile's rows and columns stay in cache).
fn transpose(n: usize, from: &[Complex<f32>], to: &mut [Complex<f32>]) {
    const TILE: usize = 16;
    for i0 in (0..n).step_by(TILE) {
        for j0 in (0..n).step_by(TILE) {
            for i in i0..(i0 + TILE).min(n) {
                for j in j0..(j0 + TILE).min(n) {
                    to[j * n + i] = from[i * n + j];
                }
            }
        }
    }
}

/// The FFT plans a RING needs, made once.
struct Plans {
    offsets: Arc<dyn RealToComplex<f32>>,
    angles_fwd: Arc<dyn RealToComplex<f32>>,
    angles_inv: Arc<dyn ComplexToReal<f32>>,
    grid_fwd: Arc<dyn Fft<f32>>,
    grid_inv: Arc<dyn Fft<f32>>,
    /// The Radon transform's directions ([`directions`]).
    directions: Vec<(f32, f32)>,
    /// Each cell's polar bin and each bin's cells ([`super::sector`]),
    /// made the first time a partial query needs them.
    polar: std::sync::OnceLock<(Vec<u16>, Vec<f32>)>,
}

/// The Radon transform's directions (cos, sin) for `na` angle bins,
/// [`OVERSAMPLE`] a bin: each bin is the mean of that many angles across
/// it, so that a yaw between two bins moves the spectrum smoothly, where
/// one sample a bin would alias (on a real scan turned by 71°, a bin and a
/// third, the distance to itself was 0.071 with one). Made once, with the
/// FFT plans.
fn directions(na: usize) -> Vec<(f32, f32)> {
    (0..na * OVERSAMPLE)
        .map(|a| {
            let centre = (a % OVERSAMPLE) as f32 + 0.5 - OVERSAMPLE as f32 / 2.0;
            let bin = (a / OVERSAMPLE) as f32 + centre / OVERSAMPLE as f32;
            (std::f32::consts::PI * bin / na as f32).sin_cos()
        })
        .map(|(s, co)| (co, s))
        .collect()
}

/// [`Ring::spectrum`]'s Radon transform: each centroid's unit mass split
/// linearly between the two offset bins nearest its projection on every
/// direction, into that direction's row of `n` bins.
#[inline(always)]
fn splat(
    sino: &mut [f32],
    n: usize,
    centroids: &[[f32; 2]],
    dirs: &[(f32, f32)],
    (range, cell): (f32, f32),
) {
    for &[x, y] in centroids {
        for (a, &(co, s)) in dirs.iter().enumerate() {
            let rho = (x * co + y * s + range) / cell - 0.5;
            let lo = rho.floor();
            let w = rho - lo;
            let lo = lo as isize;
            let row = &mut sino[a * n..(a + 1) * n];
            if lo >= 0 && (lo as usize) < n {
                row[lo as usize] += 1.0 - w;
            }
            if lo + 1 >= 0 && ((lo + 1) as usize) < n {
                row[(lo + 1) as usize] += w;
            }
        }
    }
}

/// The RING descriptor.
#[derive(Clone)]
pub struct Ring {
    pub config: RingConfig,
    plans: Arc<Plans>,
}

impl std::fmt::Debug for Ring {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Ring")
            .field("config", &self.config)
            .finish()
    }
}

impl Default for Ring {
    fn default() -> Self {
        Ring::new(RingConfig::default())
    }
}

impl Ring {
    pub fn new(config: RingConfig) -> Ring {
        let mut real = RealFftPlanner::<f32>::new();
        let mut complex = FftPlanner::<f32>::new();
        let plans = Plans {
            offsets: real.plan_fft_forward(config.cells),
            angles_fwd: real.plan_fft_forward(config.angles),
            angles_inv: real.plan_fft_inverse(config.angles),
            grid_fwd: complex.plan_fft_forward(config.cells),
            grid_inv: complex.plan_fft_inverse(config.cells),
            directions: directions(config.angles),
            polar: std::sync::OnceLock::new(),
        };
        Ring {
            config,
            plans: Arc::new(plans),
        }
    }

    /// The bird's-eye occupancy image, packed: cells inside the disc where
    /// a non-ground point lies above its local ground (the mean ground
    /// height of its 8 × 8-cell block).
    /// Also each occupied cell's centroid (m), where the Radon transform
    /// puts its mass: a cell's centre would move with the grid, not with
    /// the scan, when the scan turns.
    fn bird_eye(
        &self,
        cloud: &PointCloud,
        ground_prob: Option<&[f32]>,
    ) -> (Vec<u8>, Vec<[f32; 2]>) {
        let c = &self.config;
        let n = c.cells;
        let cell = c.cell();
        const BLOCK: usize = 8;
        let nb = n.div_ceil(BLOCK);
        let at = |p: &[f32; 3]| -> Option<(usize, usize)> {
            let (x, y) = (p[0] + c.range, p[1] + c.range);
            if x < 0.0 || y < 0.0 {
                return None;
            }
            let (ix, iy) = ((x / cell) as usize, (y / cell) as usize);
            (ix < n && iy < n).then_some((ix, iy))
        };
        let pg = |i: usize| ground_prob.and_then(|g| g.get(i)).copied().unwrap_or(0.0);
        let mut ground = vec![(0.0f64, 0u32); nb * nb];
        for (i, p) in cloud.points.iter().enumerate() {
            if pg(i) > c.ground_threshold
                && let Some((ix, iy)) = at(p)
            {
                let g = &mut ground[(ix / BLOCK) * nb + iy / BLOCK];
                g.0 += p[2] as f64;
                g.1 += 1;
            }
        }
        let level: Vec<f32> = ground
            .iter()
            .map(|&(s, k)| {
                if k == 0 {
                    -c.sensor_height
                } else {
                    (s / k as f64) as f32
                }
            })
            .collect();
        let mut bits = vec![0u8; (n * n).div_ceil(8)];
        let mut sums = vec![(0.0f64, 0.0f64, 0u32); n * n];
        let r2 = c.range * c.range;
        for (i, p) in cloud.points.iter().enumerate() {
            if pg(i) > c.ground_threshold || p[0] * p[0] + p[1] * p[1] >= r2 {
                continue;
            }
            let Some((ix, iy)) = at(p) else { continue };
            if p[2] > level[(ix / BLOCK) * nb + iy / BLOCK] {
                let k = ix * n + iy;
                bits[k / 8] |= 1 << (k % 8);
                let s = &mut sums[k];
                (s.0, s.1, s.2) = (s.0 + p[0] as f64, s.1 + p[1] as f64, s.2 + 1);
            }
        }
        let centroids = sums
            .iter()
            .filter(|s| s.2 > 0)
            .map(|s| [(s.0 / s.2 as f64) as f32, (s.1 / s.2 as f64) as f32])
            .collect();
        (bits, centroids)
    }

    /// The polar table's cache (see [`super::sector`]).
    pub(super) fn polar_cache(&self) -> &std::sync::OnceLock<(Vec<u16>, Vec<f32>)> {
        &self.plans.polar
    }

    /// A cell's centre (m).
    pub(super) fn centre(&self, ix: usize, iy: usize) -> (f32, f32) {
        let cell = self.config.cell();
        (
            (ix as f32 + 0.5) * cell - self.config.range,
            (iy as f32 + 0.5) * cell - self.config.range,
        )
    }

    /// The translation-invariant spectrum of the sinogram of the occupied
    /// cells (unit mass each, at its centroid), log-compressed,
    /// frequency-major.
    pub(super) fn spectrum(&self, centroids: &[[f32; 2]]) -> Vec<f32> {
        let c = &self.config;
        let (n, na, nf) = (c.cells, c.angles, c.frequencies);
        let cell = c.cell();
        // the Radon transform by splatting each occupied cell onto every
        // angle's offset axis, split linearly between the two nearest bins
        // (under `with_avx2`, where `floor` is one instruction and not a
        // libm call: the same sums), each row's DFT, and the bins' means.
        // The angles split between tasks, a bin's rows in one: a row gains
        // its terms centroid by centroid and a bin its rows in their
        // order, as one pass over every angle summed them, so the spectrum
        // is the same to the bit. One pass was some 3 ms of every query
        // on one core (a partial view's verifications, each describing a
        // candidate, were on both cores already: they gain nothing)
        let p = &self.plans;
        let parts: Vec<Vec<f32>> = p
            .directions
            .par_chunks(OVERSAMPLE * BINS_A_TASK)
            .map(|dirs| {
                let mut sino = vec![0.0f32; dirs.len() * n];
                crate::math::with_avx2(|| splat(&mut sino, n, centroids, dirs, (c.range, cell)));
                let mut spec = p.offsets.make_output_vec();
                let mut scratch = p.offsets.make_scratch_vec();
                // bin-major: [b * nf + f], a bin from its OVERSAMPLE rows
                let mut bins = vec![0.0f32; dirs.len() / OVERSAMPLE * nf];
                for (bin, rows) in bins
                    .chunks_exact_mut(nf)
                    .zip(sino.chunks_exact_mut(OVERSAMPLE * n))
                {
                    for row in rows.chunks_exact_mut(n) {
                        // lengths are the plan's own, so this cannot fail
                        let _ = p.offsets.process_with_scratch(row, &mut spec, &mut scratch);
                        for (f, v) in bin.iter_mut().enumerate() {
                            *v += spec.get(f + 1).map_or(0.0, |z| z.norm().ln_1p())
                                / OVERSAMPLE as f32;
                        }
                    }
                }
                bins
            })
            .collect();
        let mut out = vec![0.0f32; nf * na];
        for (b, bin) in parts.iter().flat_map(|p| p.chunks_exact(nf)).enumerate() {
            for (f, &v) in bin.iter().enumerate() {
                out[f * na + b] = v;
            }
        }
        out
    }

    /// A descriptor from a spectrum (normalised here) and an image: what
    /// `describe` ends with, and how benchmarks make many keyframes from a
    /// few real scans.
    pub fn from_parts(&self, mut spectrum: Vec<f32>, bev: Vec<u8>) -> RingDescriptor {
        let mean = spectrum.iter().sum::<f32>() / spectrum.len().max(1) as f32;
        spectrum.iter_mut().for_each(|v| *v -= mean);
        let norm = spectrum.iter().map(|v| v * v).sum::<f32>().sqrt();
        if norm > 0.0 {
            spectrum.iter_mut().for_each(|v| *v /= norm);
        }
        let key = self.key_of(&spectrum);
        let (na, nf) = (self.config.angles, self.config.frequencies);
        let p = &self.plans;
        let mut col = p.angles_fwd.make_input_vec();
        let mut out = p.angles_fwd.make_output_vec();
        let mut scratch = p.angles_fwd.make_scratch_vec();
        let mut angular = Vec::with_capacity(nf * out.len() * 2);
        for f in 0..nf.min(spectrum.len() / na.max(1)) {
            col.copy_from_slice(&spectrum[f * na..(f + 1) * na]);
            // lengths are the plan's own, so this cannot fail
            let _ = p
                .angles_fwd
                .process_with_scratch(&mut col, &mut out, &mut scratch);
            angular.extend(out.iter().flat_map(|z| [z.re, z.im]));
        }
        RingDescriptor { angular, key, bev }
    }

    /// The spectrum behind a descriptor, frequency-major (`[f * angles +
    /// a]`): for benchmarks that make keyframes from real ones, and tests.
    pub fn spectrum_of(&self, d: &RingDescriptor) -> Vec<f32> {
        let na = self.config.angles;
        let p = &self.plans;
        let mut bins = p.angles_inv.make_input_vec();
        let mut col = p.angles_inv.make_output_vec();
        let mut scratch = p.angles_inv.make_scratch_vec();
        let mut out = Vec::with_capacity(d.angular.len() / 2 / bins.len().max(1) * na);
        for chunk in d.angular.chunks_exact(bins.len() * 2) {
            for (z, v) in bins.iter_mut().zip(chunk.chunks_exact(2)) {
                *z = Complex::new(v[0], v[1]);
            }
            real_ends(&mut bins, na);
            let _ = p
                .angles_inv
                .process_with_scratch(&mut bins, &mut col, &mut scratch);
            out.extend(col.iter().map(|v| v / na as f32));
        }
        out
    }

    /// The fully invariant key: the spectrum's mean over angles, a
    /// frequency each, scaled to unit length (its shape: a whole scan
    /// seen more or less densely scales it). Measured on sim 08 with 50
    /// key candidates: R@1 0.963 against 0.954 unscaled; the magnitudes
    /// of the first angular harmonics, or the spread over angles beside
    /// the mean, did no better.
    fn key_of(&self, spectrum: &[f32]) -> Vec<f32> {
        let (na, nf) = (self.config.angles, self.config.frequencies);
        let mut key: Vec<f32> = (0..nf)
            .map(|f| spectrum[f * na..(f + 1) * na].iter().sum::<f32>() / na as f32)
            .collect();
        let norm = key.iter().map(|x| x * x).sum::<f32>().sqrt();
        if norm > 0.0 {
            key.iter_mut().for_each(|x| *x /= norm);
        }
        key
    }

    /// The normalised cross-correlation of two spectra at every angular
    /// shift s (query angle θ against candidate angle θ + s), by FFT along
    /// θ: the descriptors hold their DFTs, so it is one inverse FFT.
    pub fn correlation(&self, q: &RingDescriptor, c: &RingDescriptor) -> Vec<f32> {
        let bins = self.angular_bins();
        if c.angular.len() != self.config.frequencies * bins * 2 {
            return vec![-1.0; self.config.angles];
        }
        self.correlate(q, bins, |f, k| {
            let i = (f * bins + k) * 2;
            Complex::new(c.angular[i], c.angular[i + 1])
        })
    }

    /// The correlation against a candidate given bin by bin: `candidate(f,
    /// k)` is bin k of frequency f, for the first `bins` bins of
    /// each frequency (the rest count as zero: a code that keeps only the
    /// low harmonics, [`super::code`]).
    pub(super) fn correlate(
        &self,
        q: &RingDescriptor,
        bins: usize,
        candidate: impl Fn(usize, usize) -> Complex<f32>,
    ) -> Vec<f32> {
        let (na, nf) = (self.config.angles, self.config.frequencies);
        let p = &self.plans;
        let mut acc = p.angles_inv.make_input_vec();
        let row = acc.len();
        if q.angular.len() != nf * row * 2 {
            return vec![-1.0; na];
        }
        // Σ over frequencies of conj(Q_f) · C_f, bin by bin
        for (k, a) in acc.iter_mut().enumerate().take(bins) {
            for f in 0..nf {
                let i = (f * row + k) * 2;
                let x = Complex::new(q.angular[i], q.angular[i + 1]);
                *a += x.conj() * candidate(f, k);
            }
        }
        real_ends(&mut acc, na);
        let mut corr = p.angles_inv.make_output_vec();
        let mut scratch = p.angles_inv.make_scratch_vec();
        let _ = p
            .angles_inv
            .process_with_scratch(&mut acc, &mut corr, &mut scratch);
        corr.iter_mut().for_each(|v| *v /= na as f32);
        corr
    }

    /// Complex bins a frequency of the angular DFT (`angles / 2 + 1`).
    pub(super) fn angular_bins(&self) -> usize {
        self.config.angles / 2 + 1
    }

    /// The best angular shift: its correlation, and the yaw mod π it means
    /// (radians, query frame → candidate frame), both refined between bins
    /// by a parabola through the peak and its neighbours.
    pub(super) fn best_shift(&self, q: &RingDescriptor, c: &RingDescriptor) -> (f32, f32) {
        Self::peak(&self.correlation(q, c))
    }

    /// [`Ring::best_shift`] of a correlation.
    pub(super) fn peak(corr: &[f32]) -> (f32, f32) {
        let na = corr.len();
        let Some((s, &peak)) = corr.iter().enumerate().max_by(|a, b| a.1.total_cmp(b.1)) else {
            return (-1.0, 0.0);
        };
        let (l, r) = (corr[(s + na - 1) % na], corr[(s + 1) % na]);
        let den = l - 2.0 * peak + r;
        let off = if den < 0.0 {
            (0.5 * (l - r) / den).clamp(-0.5, 0.5)
        } else {
            0.0
        };
        let yaw = (s as f32 + off) * std::f32::consts::PI / na as f32;
        // the parabola's top, not the sample's: a yaw between two bins
        // should not make a scan look less like itself
        let top = (peak - 0.25 * (l - r) * off).min(1.0);
        (top, yaw)
    }

    /// A correlation peak as a distance in [0, 1].
    pub(super) fn peak_distance((peak, yaw): (f32, f32)) -> (f32, Option<f32>) {
        (((1.0 - peak) * 0.5).clamp(0.0, 1.0), Some(yaw))
    }

    /// The query's image turned by `yaw` about the sensor (bilinear), in
    /// the candidate's orientation.
    pub(super) fn turned(&self, bev: &[u8], yaw: f32) -> Vec<f32> {
        let n = self.config.cells;
        let (cell, range) = (self.config.cell(), self.config.range);
        let (s, co) = yaw.sin_cos();
        // the image inside a border of one empty cell: a sample's four
        // neighbours then need no bounds check of their own
        let w = n + 2;
        let mut padded = vec![0.0f32; w * w];
        for ix in 0..n {
            for iy in 0..n {
                padded[(ix + 1) * w + iy + 1] = occupied(bev, ix * n + iy) as u8 as f32;
            }
        }
        // R⁻¹ x of a cell centre is co·x + s·y, co·y − s·x: the four
        // products by axis, once (the centres are the same along both)
        let at: Vec<f32> = (0..n).map(|i| self.centre(i, i).0).collect();
        let (c, sn): (Vec<f32>, Vec<f32>) = at.iter().map(|&v| (co * v, s * v)).unzip();
        let last = (n - 1) as f32;
        let mut out = vec![0.0; n * n];
        crate::math::with_avx2(|| {
            for ix in 0..n {
                for iy in 0..n {
                    // the source point: R⁻¹ x
                    let (sx, sy) = (c[ix] + sn[iy], c[iy] - sn[ix]);
                    let fx = (sx + range) / cell - 0.5;
                    let fy = (sy + range) / cell - 0.5;
                    let (x0, y0) = (fx.floor(), fy.floor());
                    // all four neighbours outside the image: nothing
                    if x0 < -1.0 || y0 < -1.0 || x0 > last || y0 > last {
                        continue;
                    }
                    let (wx, wy) = (fx - x0, fy - y0);
                    let k = (x0 + 1.0) as usize * w + (y0 + 1.0) as usize;
                    out[ix * n + iy] = padded[k] * (1.0 - wx) * (1.0 - wy)
                        + padded[k + w] * wx * (1.0 - wy)
                        + padded[k + 1] * (1.0 - wx) * wy
                        + padded[k + w + 1] * wx * wy;
                }
            }
        });
        out
    }

    /// A 2-D FFT of an n × n grid, in place: rows, then columns, each
    /// pass one batch of n FFTs on rows (the columns transposed to rows
    /// and back: a column FFT of its own, gathered and scattered, cost
    /// more than its butterflies).
    fn fft2(&self, grid: &mut [Complex<f32>], fft: &Arc<dyn Fft<f32>>) {
        let n = self.config.cells;
        let mut scratch = vec![Complex::new(0.0, 0.0); fft.get_inplace_scratch_len()];
        fft.process_with_scratch(grid, &mut scratch);
        let mut t = vec![Complex::new(0.0, 0.0); n * n];
        transpose(n, grid, &mut t);
        fft.process_with_scratch(&mut t, &mut scratch);
        transpose(n, &t, grid);
    }

    /// The spectra of two real n × n images from one complex FFT: of
    /// z = a + i·b, A[k] = (Z[k] + conj Z[−k]) / 2 and
    /// B[k] = (Z[k] − conj Z[−k]) / 2i.
    fn spectra2(&self, a: &[f32], b: &[f32]) -> (Vec<Complex<f32>>, Vec<Complex<f32>>) {
        let n = self.config.cells;
        let mut z: Vec<Complex<f32>> = a.iter().zip(b).map(|(&a, &b)| Complex::new(a, b)).collect();
        self.fft2(&mut z, &self.plans.grid_fwd);
        let (mut sa, mut sb) = (Vec::with_capacity(n * n), Vec::with_capacity(n * n));
        for k1 in 0..n {
            let m1 = (n - k1) % n;
            for k2 in 0..n {
                let (zk, zm) = (z[k1 * n + k2], z[m1 * n + (n - k2) % n].conj());
                let d = zk - zm;
                sa.push((zk + zm) * 0.5);
                sb.push(Complex::new(d.im * 0.5, -d.re * 0.5));
            }
        }
        (sa, sb)
    }

    /// Phase correlation of the turned query image against the
    /// candidate's: the shift t (m) with candidate(x) ≈ turned query(x −
    /// t), and the peak's height (the share of the energy that agrees);
    /// with `reversed`, the same of the turned image read backwards
    /// beside it.
    ///
    /// Both images are real, so one complex FFT gives both spectra
    /// ([`Ring::spectra2`]); a real image read backwards (both axes) has
    /// the spectrum e^{2πi(k₁+k₂)/n}·conj X[k], so it needs none; and the
    /// two correlations, real, are one inverse FFT's real and imaginary
    /// parts. Two 2-D FFTs, where the five of each image's own made a
    /// verification's phase correlations half its time.
    pub(super) fn phase_correlate(
        &self,
        turned: &[f32],
        cand: &[u8],
        reversed: bool,
    ) -> (Peak, Option<Peak>) {
        let n = self.config.cells;
        let image: Vec<f32> = (0..n * n).map(|k| occupied(cand, k) as u8 as f32).collect();
        let (c, q) = self.spectra2(&image, turned);
        // e^{−2πik/n}: c·conj(X′) for the reversed image is c·X·e^{−2πi(k₁+k₂)/n}
        let turn: Vec<Complex<f32>> = match reversed {
            true => (0..n)
                .map(|k| Complex::from_polar(1.0, -std::f32::consts::TAU * k as f32 / n as f32))
                .collect(),
            false => Vec::new(),
        };
        // each cross-power spectrum over its magnitude, |c|·|q| for both
        // (the phase ramp has none): one division a bin, where dividing
        // each by its own hypot made four and two libm calls, half a
        // verification
        let mut r = vec![Complex::new(0.0, 0.0); n * n];
        crate::math::with_avx2(|| {
            for (k1, ((r, c), q)) in r
                .chunks_exact_mut(n)
                .zip(c.chunks_exact(n))
                .zip(q.chunks_exact(n))
                .enumerate()
            {
                for (k2, ((r, &c), &q)) in r.iter_mut().zip(c).zip(q).enumerate() {
                    let m2 = c.norm_sqr() * q.norm_sqr();
                    if m2 <= 1e-12 {
                        continue;
                    }
                    let inv = 1.0 / m2.sqrt();
                    let straight = c * q.conj() * inv;
                    let back = match reversed {
                        true => c * q * turn[k1] * turn[k2] * inv,
                        false => Complex::new(0.0, 0.0),
                    };
                    // straight + i·back
                    *r = Complex::new(straight.re - back.im, straight.im + back.re);
                }
            }
        });
        self.fft2(&mut r, &self.plans.grid_inv);
        let scale = 1.0 / (n * n) as f32;
        let straight: Vec<f32> = r.iter().map(|v| v.re * scale).collect();
        let back = reversed.then(|| r.iter().map(|v| v.im * scale).collect::<Vec<f32>>());
        (
            self.shift_peak(n, &straight),
            back.map(|b| self.shift_peak(n, &b)),
        )
    }

    /// A correlation surface's peak, refined to a fraction of a cell by a
    /// parabola through its neighbours: the shift (m) and the height.
    fn shift_peak(&self, n: usize, surface: &[f32]) -> Peak {
        let val = |ix: usize, iy: usize| surface[(ix % n) * n + iy % n];
        let (mut best, mut at) = (f32::NEG_INFINITY, 0);
        for (k, &v) in surface.iter().enumerate() {
            if v > best {
                (best, at) = (v, k);
            }
        }
        let at = (at / n, at % n);
        let sub = |l: f32, m: f32, r: f32| {
            let den = l - 2.0 * m + r;
            if den < 0.0 {
                (0.5 * (l - r) / den).clamp(-0.5, 0.5)
            } else {
                0.0
            }
        };
        let (ix, iy) = at;
        let dx = sub(val(ix + n - 1, iy), best, val(ix + 1, iy));
        let dy = sub(val(ix, iy + n - 1), best, val(ix, iy + 1));
        let wrap = |i: usize, d: f32| {
            let i = if i > n / 2 {
                i as f32 - n as f32
            } else {
                i as f32
            };
            (i + d) * self.config.cell()
        };
        ([wrap(ix, dx), wrap(iy, dy)], best)
    }
}

impl DescriptorMetric for Ring {
    type Descriptor = RingDescriptor;
    type Code = super::code::RingCode;

    fn code(&self, d: RingDescriptor) -> super::code::RingCode {
        super::code::RingCode::of(self, &d)
    }

    fn exact<'a>(&self, _code: &'a super::code::RingCode) -> Option<&'a RingDescriptor> {
        None
    }

    fn code_distance(&self, q: &RingDescriptor, c: &super::code::RingCode) -> (f32, Option<f32>) {
        c.distance(self, q)
    }

    fn rescored(&self) -> usize {
        RESCORED
    }

    /// The correlation's distance plus `translation_weight` a metre of
    /// coarse translation: of two keyframes down one street, which look
    /// alike to a translation-invariant score, the nearer wins.
    fn verified_distance(&self, distance: f32, coarse: Option<&CoarsePose>) -> f32 {
        match coarse.and_then(|c| Some(c.x?.hypot(c.y?))) {
            Some(t) => distance + self.config.translation_weight * t,
            None => distance,
        }
    }

    fn key<'a>(&self, d: &'a RingDescriptor) -> &'a [f32] {
        &d.key
    }

    fn distance(&self, q: &RingDescriptor, c: &RingDescriptor) -> (f32, Option<f32>) {
        Self::peak_distance(self.best_shift(q, c))
    }

    /// Resolves the yaw's π ambiguity and finds x/y: the query's image
    /// turned by yaw and by yaw + π, each phase-correlated with the
    /// candidate's; the stronger peak wins.
    fn coarse_pose(&self, q: &RingDescriptor, c: &RingDescriptor, yaw: f32) -> CoarsePose {
        let bytes = (self.config.cells * self.config.cells).div_ceil(8);
        if q.bev.len() != bytes || c.bev.len() != bytes {
            return CoarsePose {
                yaw,
                x: None,
                y: None,
                agreement: 0.0,
            };
        }
        // the image turned by yaw + π is the one turned by yaw with both
        // axes reversed (the grid's cell centres are symmetric about the
        // sensor), so it is read backwards, not resampled: the turn was
        // a quarter of a full view's verification
        let turned = self.turned(&q.bev, yaw);
        let (straight, back) = self.phase_correlate(&turned, &c.bev, true);
        let mut best: Option<CoarsePose> = None;
        let branches = [(yaw, Some(straight)), (yaw + std::f32::consts::PI, back)];
        for (y, (t, peak)) in branches.into_iter().filter_map(|(y, b)| Some((y, b?))) {
            if best.as_ref().is_none_or(|b| peak > b.agreement) {
                best = Some(CoarsePose {
                    yaw: crate::math::wrap_angle(y),
                    x: Some(t[0]),
                    y: Some(t[1]),
                    agreement: peak,
                });
            }
        }
        best.unwrap_or(CoarsePose {
            yaw,
            x: None,
            y: None,
            agreement: 0.0,
        })
    }
}

impl GlobalDescriptor for Ring {
    fn describe(&self, cloud: &PointCloud, ground_prob: Option<&[f32]>) -> RingDescriptor {
        let (bev, centroids) = self.bird_eye(cloud, ground_prob);
        self.from_parts(self.spectrum(&centroids), bev)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A street with buildings, poles and a corner, and a flat road.
    fn street() -> (PointCloud, Vec<f32>) {
        let mut pts = Vec::new();
        let mut pg = Vec::new();
        for i in 0..500 {
            let x = -50.0 + i as f32 * 0.2;
            for k in 0..12 {
                let h = k as f32 * 0.5 * (1.0 + (x / 9.0).sin().abs());
                pts.push([x, 7.0, -1.73 + h]);
                pts.push([x, -11.0 + (x / 20.0).cos(), -1.73 + k as f32 * 0.3]);
                pg.extend([0.0, 0.0]);
            }
            // a road a little above where the sensor height puts it
            pts.push([x, 0.0, -1.43]);
            pg.push(1.0);
        }
        for (px, py, h) in [
            (5.0f32, 3.0f32, 6.0f32),
            (-12.0, -4.0, 4.0),
            (20.0, 2.0, 8.0),
        ] {
            for k in 0..30 {
                pts.push([px, py, -1.73 + h * k as f32 / 30.0]);
                pg.push(0.0);
            }
        }
        for k in 0..200 {
            pts.push([30.0 + (k % 20) as f32 * 0.5, 15.0 + (k / 20) as f32, 3.0]);
            pg.push(0.0);
        }
        (PointCloud::from_points(pts), pg)
    }

    /// The scan from a sensor turned by `yaw` and standing at `t`:
    /// p' = R(yaw)ᵀ (p − t), so that p = R p' + t.
    fn seen_from(c: &PointCloud, yaw: f32, t: [f32; 2]) -> PointCloud {
        let (s, co) = yaw.sin_cos();
        PointCloud::from_points(
            c.points
                .iter()
                .map(|p| {
                    let (x, y) = (p[0] - t[0], p[1] - t[1]);
                    [co * x + s * y, -s * x + co * y, p[2]]
                })
                .collect(),
        )
    }

    /// The phase correlation as it was, each image its own FFT: the
    /// packed one must give what this gives.
    fn correlate_each(ring: &Ring, turned: &[f32], cand: &[u8]) -> ([f32; 2], f32) {
        let n = ring.config.cells;
        let spectrum = |image: &[f32]| {
            let mut g: Vec<Complex<f32>> = image.iter().map(|&v| Complex::new(v, 0.0)).collect();
            ring.fft2(&mut g, &ring.plans.grid_fwd);
            g
        };
        let image: Vec<f32> = (0..n * n).map(|k| occupied(cand, k) as u8 as f32).collect();
        let (c, q) = (spectrum(&image), spectrum(turned));
        let mut r: Vec<Complex<f32>> = c
            .iter()
            .zip(&q)
            .map(|(c, q)| {
                let x = c * q.conj();
                if x.norm() > 1e-6 {
                    x / x.norm()
                } else {
                    Complex::new(0.0, 0.0)
                }
            })
            .collect();
        ring.fft2(&mut r, &ring.plans.grid_inv);
        let surface: Vec<f32> = r.iter().map(|v| v.re / (n * n) as f32).collect();
        ring.shift_peak(n, &surface)
    }

    /// The spectrum as it was first written: every angle splatted, then
    /// each row's DFT added into its bin, one after another.
    fn spectrum_each(ring: &Ring, centroids: &[[f32; 2]]) -> Vec<f32> {
        let c = &ring.config;
        let (n, na, nf) = (c.cells, c.angles, c.frequencies);
        let fine = na * OVERSAMPLE;
        let dirs = directions(na);
        let mut sino = vec![0.0f32; fine * n];
        crate::math::with_avx2(|| splat(&mut sino, n, centroids, &dirs, (c.range, c.cell())));
        let mut out = vec![0.0f32; nf * na];
        let mut spec = ring.plans.offsets.make_output_vec();
        for a in 0..fine {
            ring.plans
                .offsets
                .process(&mut sino[a * n..(a + 1) * n], &mut spec)
                .unwrap();
            for f in 0..nf {
                out[f * na + a / OVERSAMPLE] +=
                    spec.get(f + 1).map_or(0.0, |z| z.norm().ln_1p()) / OVERSAMPLE as f32;
            }
        }
        out
    }

    #[test]
    fn the_spectrum_made_in_parts_is_the_one_made_in_one_pass_to_the_bit() {
        let ring = Ring::default();
        let (street, pg) = street();
        for (yaw, t) in [(0.3, [2.0, 1.0]), (-2.0, [-7.5, 3.0])] {
            let (_, centroids) = ring.bird_eye(&seen_from(&street, yaw, t), Some(&pg));
            assert!(centroids.len() > 100);
            let bits = |v: Vec<f32>| v.into_iter().map(f32::to_bits).collect::<Vec<_>>();
            let want = spectrum_each(&ring, &centroids);
            assert!(want.iter().any(|&v| v > 0.0));
            assert_eq!(bits(ring.spectrum(&centroids)), bits(want), "{yaw}");
        }
    }

    /// The turn as it was first written: each cell's source point from
    /// its centre, each neighbour bounds-checked.
    fn turned_each(ring: &Ring, bev: &[u8], yaw: f32) -> Vec<f32> {
        let n = ring.config.cells;
        let cell = ring.config.cell();
        let (s, co) = yaw.sin_cos();
        let value = |ix: isize, iy: isize| -> f32 {
            if ix < 0 || iy < 0 || ix >= n as isize || iy >= n as isize {
                0.0
            } else {
                occupied(bev, ix as usize * n + iy as usize) as u8 as f32
            }
        };
        let mut out = vec![0.0; n * n];
        for ix in 0..n {
            for iy in 0..n {
                let (x, y) = ring.centre(ix, iy);
                let (sx, sy) = (co * x + s * y, -s * x + co * y);
                let fx = (sx + ring.config.range) / cell - 0.5;
                let fy = (sy + ring.config.range) / cell - 0.5;
                let (x0, y0) = (fx.floor(), fy.floor());
                let (wx, wy) = (fx - x0, fy - y0);
                let (x0, y0) = (x0 as isize, y0 as isize);
                out[ix * n + iy] = value(x0, y0) * (1.0 - wx) * (1.0 - wy)
                    + value(x0 + 1, y0) * wx * (1.0 - wy)
                    + value(x0, y0 + 1) * (1.0 - wx) * wy
                    + value(x0 + 1, y0 + 1) * wx * wy;
            }
        }
        out
    }

    #[test]
    fn the_turn_and_the_2d_fft_give_what_their_plain_forms_gave_to_the_bit() {
        let ring = Ring::default();
        let n = ring.config.cells;
        let (street, pg) = street();
        let d = ring.describe(&seen_from(&street, 0.3, [2.0, 1.0]), Some(&pg));
        for deg in [0.0f32, 17.0, 90.0, -135.0, 180.0, 359.0] {
            let yaw = deg.to_radians();
            let turned = ring.turned(&d.bev, yaw);
            assert_eq!(turned, turned_each(&ring, &d.bev, yaw), "{deg}°");
            // rows, then each column gathered, transformed and scattered
            let mut want: Vec<Complex<f32>> = turned
                .iter()
                .enumerate()
                .map(|(k, &v)| Complex::new(v, (k % 7) as f32))
                .collect();
            let mut got = want.clone();
            for fft in [&ring.plans.grid_fwd, &ring.plans.grid_inv] {
                for row in want.chunks_exact_mut(n) {
                    fft.process(row);
                }
                for iy in 0..n {
                    let mut col: Vec<_> = (0..n).map(|ix| want[ix * n + iy]).collect();
                    fft.process(&mut col);
                    (0..n).for_each(|ix| want[ix * n + iy] = col[ix]);
                }
                ring.fft2(&mut got, fft);
                assert_eq!(got, want, "{deg}°");
            }
        }
    }

    #[test]
    fn one_fft_correlates_the_turned_image_and_its_reverse_as_two_did_each() {
        let ring = Ring::default();
        let (street, pg) = street();
        let d = ring.describe(&street, Some(&pg));
        // the street from 3 m ahead and 1 m aside, turned
        let moved = seen_from(&street, 0.4, [3.0, -1.0]);
        let c = ring.describe(&moved, Some(&pg));
        for deg in [0.0f32, 23.0, -160.0, 180.0] {
            let yaw = deg.to_radians();
            let turned = ring.turned(&d.bev, yaw);
            let reversed: Vec<f32> = turned.iter().rev().copied().collect();
            let (straight, back) = ring.phase_correlate(&turned, &c.bev, true);
            let packed = [straight, back.expect("the reversed image's peak")];
            // without the reverse, the same straight peak
            let (alone, none) = ring.phase_correlate(&turned, &c.bev, false);
            assert!(none.is_none());
            for (got, image) in [packed[0], packed[1], alone]
                .iter()
                .zip([&turned, &reversed, &turned])
            {
                let want = correlate_each(&ring, image, &c.bev);
                assert!(
                    (got.1 - want.1).abs() < 1e-4,
                    "{deg}°: peak {got:?} against {want:?}"
                );
                for (a, b) in got.0.iter().zip(want.0) {
                    assert!(
                        (a - b).abs() < 1e-3,
                        "{deg}°: shift {got:?} against {want:?}"
                    );
                }
            }
            assert!(packed[0].1 > 0.0 && packed[0].1 != packed[1].1);
        }
    }

    #[test]
    fn an_image_turned_half_a_turn_more_is_the_same_read_backwards() {
        let ring = Ring::default();
        let (street, pg) = street();
        let d = ring.describe(&street, Some(&pg));
        for deg in [0.0f32, 13.0, 97.5, -141.0] {
            let yaw = deg.to_radians();
            let turned = ring.turned(&d.bev, yaw);
            let half = ring.turned(&d.bev, yaw + std::f32::consts::PI);
            assert!(turned.iter().any(|&v| v > 0.0));
            for (a, b) in half.iter().zip(turned.iter().rev()) {
                assert!((a - b).abs() < 1e-4, "{deg}°: {a} against {b}");
            }
        }
    }

    #[test]
    fn turned_and_shifted_street_gives_back_its_pose() {
        let ring = Ring::default();
        let (street, pg) = street();
        let cand = ring.describe(&street, Some(&pg));
        for (deg, t) in [
            (0.0f32, [0.0f32, 0.0f32]),
            (37.0, [2.0, -1.0]),
            (180.0, [-3.0, 0.5]),
            (-120.0, [1.5, 2.5]),
        ] {
            let yaw = deg.to_radians();
            let q = ring.describe(&seen_from(&street, yaw, t), Some(&pg));
            let (d, y) = ring.distance(&q, &cand);
            assert!(d < 0.05, "{deg}°: distance {d}");
            let pose = ring.coarse_pose(&q, &cand, y.unwrap());
            let err = crate::math::wrap_angle(pose.yaw - yaw).to_degrees();
            assert!(
                err.abs() <= 3.0,
                "{deg}°: yaw {} off by {err}",
                pose.yaw.to_degrees()
            );
            let xy = [pose.x.unwrap(), pose.y.unwrap()];
            assert!(
                (xy[0] - t[0]).abs() <= 1.0 && (xy[1] - t[1]).abs() <= 1.0,
                "{deg}°: xy {xy:?}, true {t:?}"
            );
        }
    }

    #[test]
    fn keys_do_not_turn_and_the_ground_is_left_out() {
        let ring = Ring::default();
        let (street, pg) = street();
        let a = ring.describe(&street, Some(&pg));
        let b = ring.describe(&seen_from(&street, 1.1, [1.0, 1.0]), Some(&pg));
        let diff: f32 = a.key.iter().zip(&b.key).map(|(x, y)| (x - y).powi(2)).sum();
        let norm: f32 = a.key.iter().map(|x| x * x).sum();
        assert!(
            (diff / norm).sqrt() < 0.1,
            "key moved by {}",
            (diff / norm).sqrt()
        );
        // the road is ground: without P_G it fills cells that were empty
        let no_pg = ring.describe(&street, None);
        let occupied = |d: &RingDescriptor| d.bev.iter().map(|b| b.count_ones()).sum::<u32>();
        assert!(occupied(&no_pg) > occupied(&a));
        let spectrum = ring.spectrum_of(&a);
        assert_eq!(spectrum.len(), 60 * 30);
        let n: f32 = spectrum.iter().map(|v| v * v).sum();
        assert!((n - 1.0).abs() < 1e-4);
    }
}
