//! Global descriptors: what a whole scan looks like, for retrieval.
//!
//! Scan Context (Kim & Kim, 2018) needs no training: a polar grid of 20 rings
//! × 60 sectors out to 80 m, each bin holding the highest point above the
//! road. Its ring key (the mean of each ring) does not change when the
//! sensor turns, so a k-d tree over ring keys finds candidates at any
//! heading; the full descriptor then re-ranks them by a column-wise cosine
//! distance minimised over column shifts, and the best shift is a yaw
//! estimate. [`ring`] (RING) is the roto-translation-invariant one, whose
//! match also gives x/y; the learned NetVLAD implements the same trait.

pub mod code;
pub mod ring;
pub mod sector;

use serde::{Deserialize, Serialize};

use rayon::prelude::*;

use crate::cloud::PointCloud;
use crate::math::{fast_atan2, wrap_angle};

pub use ring::{Ring, RingConfig, RingDescriptor};

/// Where the query's scan sits in a candidate's frame, coarsely: a yaw,
/// and, when the descriptor can tell, a translation in the plane. It seeds
/// the relocalizer.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
pub struct CoarsePose {
    /// Query frame → candidate frame (radians, in (−π, π]).
    pub yaw: f32,
    /// x, y of the query's sensor in the candidate's frame (m), when the
    /// descriptor knows them.
    pub x: Option<f32>,
    pub y: Option<f32>,
    /// How strongly the descriptor agrees with this pose (RING: the phase
    /// correlation's peak; 0 when it cannot tell).
    pub agreement: f32,
}

/// A global place descriptor.
/// What the place index needs of a global descriptor: its invariant key
/// and its distances. Apart from [`GlobalDescriptor::describe`] because a
/// learned map's index ranks its keyframes whether or not the model that
/// described them is loaded (only a new scan needs the model).
pub trait DescriptorMetric: Send + Sync {
    /// The per-scan descriptor.
    type Descriptor: Clone + Send + Sync;
    /// What the place index keeps of a descriptor in memory: a compact
    /// code of it ([`code`]), ranked first, whose exact original the store
    /// keeps (see [`crate::index`]); or the descriptor itself, which
    /// [`DescriptorMetric::exact`] then gives back.
    type Code: Send + Sync;
    /// The code the index keeps of `d`.
    fn code(&self, d: Self::Descriptor) -> Self::Code;
    /// The descriptor inside a code that is the descriptor itself; None
    /// for a lossy code, whose exact descriptor is read from the store.
    fn exact<'a>(&self, code: &'a Self::Code) -> Option<&'a Self::Descriptor>;
    /// [`DescriptorMetric::distance`] to a code: the same, for a code
    /// that is the descriptor.
    fn code_distance(&self, query: &Self::Descriptor, code: &Self::Code) -> (f32, Option<f32>);
    /// How many of the code's best a query ranks again by the exact
    /// distance (0: the code is exact).
    fn rescored(&self) -> usize {
        0
    }
    /// The rotation-invariant key the index searches.
    fn key<'a>(&self, d: &'a Self::Descriptor) -> &'a [f32];
    /// Distance in [0, 1] (0: identical) and, when the descriptor knows it,
    /// the yaw (radians) that turns the query's frame into the candidate's.
    fn distance(
        &self,
        query: &Self::Descriptor,
        candidate: &Self::Descriptor,
    ) -> (f32, Option<f32>);
    /// The coarse pose behind `distance`'s yaw. Scan Context knows only
    /// the yaw; RING also resolves its π ambiguity and finds x/y.
    fn coarse_pose(
        &self,
        _query: &Self::Descriptor,
        _candidate: &Self::Descriptor,
        yaw: f32,
    ) -> CoarsePose {
        CoarsePose {
            yaw: wrap_angle(yaw),
            x: None,
            y: None,
            agreement: 0.0,
        }
    }
    /// The distance once the coarse pose is known: the descriptor's own,
    /// unless its coarse pose says more (RING's aligned images do).
    fn verified_distance(&self, distance: f32, _coarse: Option<&CoarsePose>) -> f32 {
        distance
    }
}

/// A global descriptor: how a scan is described, and (its
/// [`DescriptorMetric`]) how two descriptions compare.
pub trait GlobalDescriptor: DescriptorMetric {
    /// Describes a scan; `ground_prob` (P_G a point) lets it leave out or
    /// down-weight the ground.
    fn describe(&self, cloud: &PointCloud, ground_prob: Option<&[f32]>) -> Self::Descriptor;
}

/// Scan Context's ring key length, and RING's key length (its offset
/// frequencies): the place index's key dimensions.
pub const SC_KEY: usize = 20;
pub const RING_KEY: usize = 30;

/// Which handcrafted global descriptor a map or an evaluation uses.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum, utoipa::ToSchema,
)]
#[serde(rename_all = "kebab-case")]
pub enum DescriptorKind {
    /// RING: invariant to yaw and translation, and gives both back.
    Ring,
    /// Scan Context: invariant to yaw, gives it back.
    ScanContext,
}

impl DescriptorKind {
    /// The names requests and flags take.
    pub const NAMES: &'static str = "ring or scan-context";

    /// Its name, as flags, requests and serde spell it.
    pub fn name(self) -> &'static str {
        match self {
            DescriptorKind::Ring => "ring",
            DescriptorKind::ScanContext => "scan-context",
        }
    }

    /// Parses a request's name (clap's parser, the flags' own), with an
    /// error naming the allowed values.
    pub fn parse(s: &str) -> crate::error::Result<DescriptorKind> {
        <DescriptorKind as clap::ValueEnum>::from_str(s, false).map_err(|_| {
            crate::error::Error::InvalidArgument(format!("descriptor {s:?}: {}", Self::NAMES))
        })
    }
}

/// How the ground enters the descriptor.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum GroundMode {
    /// Every point counts (the original Scan Context).
    #[default]
    Keep,
    /// Points with P_G > 0.5 are left out.
    Drop,
    /// Each point's height is scaled by 1 − P_G.
    Weight,
}

/// Scan Context parameters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct ScanContextConfig {
    pub rings: usize,
    pub sectors: usize,
    pub max_range: f32,
    /// Added to z, so that bins hold heights above the road.
    pub sensor_height: f32,
    /// Column shifts searched either side of the sector-key alignment.
    pub search_radius: usize,
    /// Search all column shifts instead.
    pub full_search: bool,
    pub ground: GroundMode,
}

impl Default for ScanContextConfig {
    fn default() -> Self {
        ScanContextConfig {
            rings: 20,
            sectors: 60,
            max_range: 80.0,
            sensor_height: 1.73,
            search_radius: 3,
            full_search: false,
            ground: GroundMode::Keep,
        }
    }
}

impl ScanContextConfig {
    /// What maps are made with: heights weighted by 1 − P_G, which is what
    /// makes the ring-key stage work (`docs/benchmarks.md`'s place-recognition table).
    pub fn for_maps() -> ScanContextConfig {
        ScanContextConfig {
            ground: GroundMode::Weight,
            ..Default::default()
        }
    }
}

/// One scan's Scan Context.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct ScanContextDescriptor {
    /// Column-major: `desc[sector * rings + ring]`.
    pub desc: Vec<f32>,
    /// Mean of each ring (rotation invariant).
    pub ring_key: Vec<f32>,
    /// Mean of each sector (for alignment).
    pub sector_key: Vec<f32>,
    /// Norm of each sector column.
    col_norm: Vec<f32>,
}

/// The Scan Context descriptor.
#[derive(Debug, Clone, Default)]
pub struct ScanContext {
    pub config: ScanContextConfig,
}

impl ScanContext {
    pub fn new(config: ScanContextConfig) -> ScanContext {
        ScanContext { config }
    }

    /// The column shift whose sector keys agree best (least squares).
    fn align(&self, q: &ScanContextDescriptor, c: &ScanContextDescriptor) -> usize {
        let n = self.config.sectors;
        (0..n)
            .map(|s| {
                let e: f32 = (0..n)
                    .map(|j| {
                        let d = q.sector_key[j] - c.sector_key[(j + s) % n];
                        d * d
                    })
                    .sum();
                (s, e)
            })
            .min_by(|a, b| a.1.total_cmp(&b.1))
            .map_or(0, |(s, _)| s)
    }

    /// 1 − mean column cosine at column shift `s` (query column j against
    /// candidate column j + s), over columns non-empty in both.
    pub fn distance_at(
        &self,
        q: &ScanContextDescriptor,
        c: &ScanContextDescriptor,
        s: usize,
    ) -> f32 {
        let (r, n) = (self.config.rings, self.config.sectors);
        let mut sum = 0.0f32;
        let mut cols = 0usize;
        for j in 0..n {
            let k = (j + s) % n;
            let (nq, nc) = (q.col_norm[j], c.col_norm[k]);
            if nq == 0.0 || nc == 0.0 {
                continue;
            }
            let a = &q.desc[j * r..(j + 1) * r];
            let b = &c.desc[k * r..(k + 1) * r];
            let dot: f32 = a.iter().zip(b).map(|(x, y)| x * y).sum();
            sum += dot / (nq * nc);
            cols += 1;
        }
        if cols == 0 {
            1.0
        } else {
            1.0 - sum / cols as f32
        }
    }

    /// The best distance and its column shift.
    pub fn best_shift(&self, q: &ScanContextDescriptor, c: &ScanContextDescriptor) -> (f32, usize) {
        let n = self.config.sectors;
        let shifts: Box<dyn Iterator<Item = usize>> = if self.config.full_search {
            Box::new(0..n)
        } else {
            let s0 = self.align(q, c) as isize;
            let r = self.config.search_radius as isize;
            Box::new((-r..=r).map(move |d| (s0 + d).rem_euclid(n as isize) as usize))
        };
        shifts
            .map(|s| (self.distance_at(q, c, s), s))
            .min_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)))
            .unwrap_or((1.0, 0))
    }
}

/// Key candidates of a full view a Scan Context query ranks again by the
/// exact descriptor: every one it asks for by default (see
/// [`code::ScanContextCode`]).
pub const SC_RESCORED: usize = 10;

impl DescriptorMetric for ScanContext {
    type Descriptor = ScanContextDescriptor;
    type Code = code::ScanContextCode;

    fn code(&self, d: ScanContextDescriptor) -> code::ScanContextCode {
        code::ScanContextCode::of(&d)
    }

    fn exact<'a>(&self, _code: &'a code::ScanContextCode) -> Option<&'a ScanContextDescriptor> {
        None
    }

    fn code_distance(
        &self,
        q: &ScanContextDescriptor,
        c: &code::ScanContextCode,
    ) -> (f32, Option<f32>) {
        self.distance(q, &c.descriptor(self))
    }

    fn rescored(&self) -> usize {
        SC_RESCORED
    }

    fn key<'a>(&self, d: &'a ScanContextDescriptor) -> &'a [f32] {
        &d.ring_key
    }

    fn distance(&self, q: &ScanContextDescriptor, c: &ScanContextDescriptor) -> (f32, Option<f32>) {
        let (d, s) = self.best_shift(q, c);
        let n = self.config.sectors as f32;
        let mut yaw = s as f32 * std::f32::consts::TAU / n;
        if yaw > std::f32::consts::PI {
            yaw -= std::f32::consts::TAU;
        }
        (d, Some(yaw))
    }
}

impl GlobalDescriptor for ScanContext {
    fn describe(&self, cloud: &PointCloud, ground_prob: Option<&[f32]>) -> ScanContextDescriptor {
        let c = &self.config;
        let (nr, ns) = (c.rings, c.sectors);
        let ring_w = c.max_range / nr as f32;
        let sec_w = std::f32::consts::TAU / ns as f32;
        let max2 = c.max_range * c.max_range;
        // bins in parallel over chunks of points, merged by max
        let chunk = 16_384;
        let mut desc = cloud
            .points
            .par_chunks(chunk)
            .enumerate()
            .fold(
                || vec![f32::NEG_INFINITY; nr * ns],
                |mut bins, (k, pts)| {
                    for (off, p) in pts.iter().enumerate() {
                        let i = k * chunk + off;
                        let pg = ground_prob.and_then(|g| g.get(i)).copied().unwrap_or(0.0);
                        let mut h = p[2] + c.sensor_height;
                        match c.ground {
                            GroundMode::Keep => {}
                            GroundMode::Drop if pg > 0.5 => continue,
                            GroundMode::Drop => {}
                            GroundMode::Weight => h *= 1.0 - pg,
                        }
                        let r2 = p[0] * p[0] + p[1] * p[1];
                        if r2 >= max2 || r2 == 0.0 {
                            continue;
                        }
                        let mut theta = fast_atan2(p[1], p[0]);
                        if theta < 0.0 {
                            theta += std::f32::consts::TAU;
                        }
                        let ring = ((r2.sqrt() / ring_w) as usize).min(nr - 1);
                        let sector = ((theta / sec_w) as usize).min(ns - 1);
                        let bin = &mut bins[sector * nr + ring];
                        *bin = bin.max(h);
                    }
                    bins
                },
            )
            .reduce(
                || vec![f32::NEG_INFINITY; nr * ns],
                |mut a, b| {
                    a.iter_mut().zip(&b).for_each(|(x, y)| *x = x.max(*y));
                    a
                },
            );
        for v in &mut desc {
            if !v.is_finite() {
                *v = 0.0;
            }
        }
        self.from_bins(desc)
    }
}

impl ScanContext {
    /// The descriptor of its bins (`desc`, column-major): the ring and
    /// sector keys and the column norms follow from them. One way for a
    /// scan's bins and a compact code's ([`code::ScanContextCode`]).
    pub fn from_bins(&self, desc: Vec<f32>) -> ScanContextDescriptor {
        let (nr, ns) = (self.config.rings, self.config.sectors);
        let ring_key = (0..nr)
            .map(|r| (0..ns).map(|s| desc[s * nr + r]).sum::<f32>() / ns as f32)
            .collect();
        let sector_key = (0..ns)
            .map(|s| desc[s * nr..(s + 1) * nr].iter().sum::<f32>() / nr as f32)
            .collect();
        let col_norm = (0..ns)
            .map(|s| {
                desc[s * nr..(s + 1) * nr]
                    .iter()
                    .map(|v| v * v)
                    .sum::<f32>()
                    .sqrt()
            })
            .collect();
        ScanContextDescriptor {
            desc,
            ring_key,
            sector_key,
            col_norm,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A street: walls either side, a few poles, a building corner.
    fn street() -> PointCloud {
        let mut pts = Vec::new();
        for i in 0..400 {
            let x = -40.0 + i as f32 * 0.2;
            for k in 0..10 {
                pts.push([
                    x,
                    6.0,
                    -1.7 + k as f32 * 0.5 * (1.0 + (x / 7.0).sin().abs()),
                ]);
                pts.push([x, -9.0, -1.7 + k as f32 * 0.3]);
            }
        }
        for (px, py, h) in [
            (5.0f32, 3.0f32, 6.0f32),
            (-12.0, -4.0, 4.0),
            (20.0, 2.0, 8.0),
        ] {
            for k in 0..30 {
                pts.push([px, py, -1.7 + h * k as f32 / 30.0]);
            }
        }
        PointCloud::from_points(pts)
    }

    fn rotate(c: &PointCloud, yaw: f32) -> PointCloud {
        let (s, co) = yaw.sin_cos();
        PointCloud::from_points(
            c.points
                .iter()
                .map(|p| [co * p[0] - s * p[1], s * p[0] + co * p[1], p[2]])
                .collect(),
        )
    }

    #[test]
    fn invariant_to_heading_with_a_yaw_estimate() {
        let sc = ScanContext::default();
        let a = sc.describe(&street(), None);
        for deg in [0.0f32, 30.0, 90.0, 180.0, -143.0] {
            let b = sc.describe(&rotate(&street(), deg.to_radians()), None);
            let diff: f32 = a
                .ring_key
                .iter()
                .zip(&b.ring_key)
                .map(|(x, y)| (x - y) * (x - y))
                .sum();
            let norm: f32 = a.ring_key.iter().map(|x| x * x).sum();
            assert!(
                (diff / norm).sqrt() < 0.15,
                "ring key changed at {deg}°: {}",
                (diff / norm).sqrt()
            );
            // query = rotated scan, candidate = original: the yaw turns the
            // query's frame into the candidate's, i.e. −deg
            let (d, yaw) = sc.distance(&b, &a);
            assert!(d < 0.1, "{deg}°: distance {d}");
            let err = (yaw.unwrap().to_degrees() + deg + 540.0) % 360.0 - 180.0;
            assert!(
                err.abs() <= 6.0,
                "{deg}°: yaw {} off by {err}",
                yaw.unwrap().to_degrees()
            );
        }
    }

    #[test]
    fn different_places_are_far() {
        let sc = ScanContext::default();
        let a = sc.describe(&street(), None);
        let mut other = street();
        for p in &mut other.points {
            p[0] = -p[0] * 0.5 + 7.0;
            p[2] = -1.7 + (p[2] + 1.7) * 0.3;
        }
        other
            .points
            .extend((0..500).map(|i| [i as f32 * 0.1 - 25.0, -20.0, 4.0]));
        let b = sc.describe(&other, None);
        assert!(sc.distance(&a, &b).0 > sc.distance(&a, &a).0 + 0.1);
        assert!(sc.distance(&a, &a).0 < 1e-5);
    }

    #[test]
    fn descriptor_names_agree_with_serde_and_clap() {
        for kind in [DescriptorKind::Ring, DescriptorKind::ScanContext] {
            assert_eq!(DescriptorKind::parse(kind.name()).unwrap(), kind);
            assert_eq!(serde_json::to_value(kind).unwrap(), kind.name());
        }
        let e = DescriptorKind::parse("m2dp").unwrap_err().to_string();
        assert!(e.contains(DescriptorKind::NAMES), "{e}");
    }

    #[test]
    fn ground_modes() {
        let cloud =
            PointCloud::from_points(vec![[10.0, 0.0, -1.7], [10.0, 0.1, 1.0], [30.0, 0.0, -1.7]]);
        let pg = [1.0, 0.0, 0.9];
        let keep = ScanContext::default().describe(&cloud, Some(&pg));
        let drop = ScanContext::new(ScanContextConfig {
            ground: GroundMode::Drop,
            ..Default::default()
        })
        .describe(&cloud, Some(&pg));
        let nr = 20;
        let r30 = (30.0 / 4.0) as usize;
        assert!(keep.desc[r30] > 0.0);
        assert_eq!(drop.desc[r30], 0.0);
        assert!((drop.desc[10 / 4] - 2.73).abs() < 1e-5);
        assert_eq!(drop.desc.len(), nr * 60);
    }
}
