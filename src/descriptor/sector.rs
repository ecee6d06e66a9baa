//! Retrieval over the observed sector: a partial view (a forward-looking
//! 120° LiDAR) compared with keyframes that saw the whole turn.
//!
//! RING and Scan Context describe a full turn. A 120° view leaves two
//! thirds of either empty, and a whole-descriptor distance then ranks on
//! the empty part: before this, the 120° ahead of an HDL-64 found its
//! place in 58 % of MulRan queries and 42 % of KITTI 08's reverse
//! revisits. So a partial query is compared only over the azimuths it
//! saw ([`AzimuthMask`]), in two stages:
//!
//! 1. **Sector ranking.** A polar occupancy grid of 20 rings (4 m) × 72
//!    sectors (5°, the mask's bins), made from the bird's-eye image every
//!    RING keyframe stores, so that no keyframe stores more. The query's
//!    seen columns are compared with the candidate's at every shift (the
//!    mean column cosine over the query's non-empty seen columns, a
//!    candidate's empty column counting 0): the shift is the yaw.
//!    RING's own invariant key describes the whole turn, so it cannot
//!    pick a partial query's candidates: up to [`SECTOR_EXHAUSTIVE`]
//!    keyframes a partial query ranks them all; past that, the
//!    [`SECTOR_KEY_CANDIDATES`] nearest by the key.
//! 2. **Sector verification.** The best [`SECTOR_VERIFIED`] (10) are described
//!    again through the query's mask, turned by their yaw: a RING of the
//!    candidate's cells in the query's view. Its correlation with the
//!    query's RING is the distance, so a partial query's score is RING's
//!    own (two views of one sector), comparable with a full view's; and
//!    the coarse pose is a phase correlation against that masked image,
//!    plus RING's 0.02 a metre of coarse translation, as a full view's
//!    verification.
//!
//! Scan Context needs no second stage: its columns are sectors already,
//! so a partial query's distance is the mean column cosine over the seen
//! columns at every shift (the sector-key alignment would align the empty
//! part), and its ring key is the mean over the seen columns.

use rayon::prelude::*;

use super::ring::{Ring, RingDescriptor, occupied};
use super::{CoarsePose, DescriptorMetric, ScanContext, ScanContextDescriptor};
use crate::error::Result;
use crate::index::{Fetch, Neighbour, PlaceIndex, QueryOptions};
use crate::math::{with_avx2, wrap_angle};
use crate::sensor::view::{AZIMUTH_BINS, AzimuthMask, bin_of};

/// A partial view's search of a place index, one implementation for the
/// service and the evaluations. A descriptor with no sector form (the
/// learned NetVLAD) ranks its whole descriptor.
pub trait SectorSearch: DescriptorMetric + Sized {
    /// The top `k` for a query that saw only `mask`, with their coarse
    /// poses; `brute_force` ranks every allowed entry; `fetch` reads the
    /// exact descriptors behind a lossy code.
    fn sector_search<const K: usize>(
        index: &PlaceIndex<Self, K>,
        query: &Self::Descriptor,
        (mask, k): (AzimuthMask, usize),
        exclude: Option<&(dyn Fn(u64) -> bool + Sync)>,
        brute_force: bool,
        fetch: Fetch<'_, Self::Descriptor>,
    ) -> Result<Vec<Neighbour>> {
        let _ = (mask, brute_force, fetch);
        Ok(index.query(
            query,
            QueryOptions {
                k,
                candidates: k,
                exclude,
            },
        ))
    }
}

/// Scan Context's key-space candidates a wanted result of a partial view
/// (at least 40): four times a full view's, the key of a third of a turn
/// being a rougher guide.
pub const SC_SECTOR_CANDIDATES_A_RESULT: usize = 8;

impl SectorSearch for ScanContext {
    fn sector_search<const K: usize>(
        index: &PlaceIndex<Self, K>,
        query: &ScanContextDescriptor,
        (mask, k): (AzimuthMask, usize),
        exclude: Option<&(dyn Fn(u64) -> bool + Sync)>,
        brute_force: bool,
        fetch: Fetch<'_, ScanContextDescriptor>,
    ) -> Result<Vec<Neighbour>> {
        let sc = &index.descriptor;
        let seen = sc.seen_columns(&mask);
        let key = (!brute_force).then(|| sc.sector_key(query, &seen));
        let wide = (k * SC_SECTOR_CANDIDATES_A_RESULT).max(40);
        // ranked by the code, the best of them again by the exact bins
        let mut found = index.rank_by(key.as_deref(), wide, exclude, k.max(sc.rescored()), |c| {
            sc.sector_distance(query, &c.descriptor(sc), &seen)
        });
        let ids: Vec<u64> = found.iter().map(|n| n.id).collect();
        for (n, exact) in found.iter_mut().zip(index.exact_many(&ids, fetch)?) {
            (n.distance, n.yaw) = sc.sector_distance(query, &exact, &seen);
            n.coarse = n.yaw.map(|yaw| sc.coarse_pose(query, &exact, yaw));
        }
        found.sort_by(Neighbour::nearest_first);
        found.truncate(k);
        Ok(found)
    }
}

impl SectorSearch for Ring {
    fn sector_search<const K: usize>(
        index: &PlaceIndex<Self, K>,
        query: &RingDescriptor,
        (mask, k): (AzimuthMask, usize),
        exclude: Option<&(dyn Fn(u64) -> bool + Sync)>,
        brute_force: bool,
        fetch: Fetch<'_, RingDescriptor>,
    ) -> Result<Vec<Neighbour>> {
        let ring = &index.descriptor;
        let q = ring.sector_query(query, mask);
        let key = (!brute_force && index.len() > SECTOR_EXHAUSTIVE).then_some(&query.key[..]);
        let mut found = index.rank_by(
            key,
            SECTOR_KEY_CANDIDATES,
            exclude,
            SECTOR_VERIFIED.max(k),
            |c| {
                let (d, yaw) = ring.sector_distance(&q, &c.polar(ring));
                (d, Some(yaw))
            },
        );
        // the exact descriptors read side by side, the verifications on
        // the compute pool, as a full view's ([`PlaceIndex::query_verified`])
        let ids: Vec<u64> = found.iter().map(|n| n.id).collect();
        let exact = index.exact_many(&ids, fetch)?;
        found.par_iter_mut().zip(exact).for_each(|(n, c)| {
            if let Some(yaw) = n.yaw {
                let (distance, coarse) = ring.sector_verify(&q, &c, yaw);
                (n.distance, n.yaw, n.coarse) = (distance, Some(coarse.yaw), Some(coarse));
            }
        });
        found.sort_by(Neighbour::nearest_first);
        found.truncate(k);
        Ok(found)
    }
}

/// Rings of the polar grid (4 m each over RING's 80 m).
pub const POLAR_RINGS: usize = 20;

/// Candidates a partial query verifies by the masked RING.
pub const SECTOR_VERIFIED: usize = 10;

/// Up to this many keyframes, a partial query ranks every one (about
/// 5 µs each in a debug build since the ranking is one pass, most of it
/// reading the candidate's grid; 20–40 µs before).
pub const SECTOR_EXHAUSTIVE: usize = 8192;

/// Past [`SECTOR_EXHAUSTIVE`], the key-space candidates a partial query
/// ranks.
pub const SECTOR_KEY_CANDIDATES: usize = 4096;

/// A partial query, ready to be compared: its RING, its mask and its
/// polar grid's seen, non-empty columns, each of unit norm.
pub struct SectorQuery<'a> {
    pub ring: &'a RingDescriptor,
    pub mask: AzimuthMask,
    /// Seen, non-empty columns.
    columns: usize,
    /// Their non-zero cells, divided by their column's norm, each with
    /// where its ring's candidate row starts at its column (see
    /// [`Ring::sector_distance`]).
    cells: Vec<(usize, f32)>,
}

impl Ring {
    /// Each cell's polar bin (sector-major: `sector * POLAR_RINGS +
    /// ring`), or None outside the disc or within 2 m.
    fn polar_bin(&self, ix: usize, iy: usize) -> Option<usize> {
        let (x, y) = self.centre(ix, iy);
        let r = x.hypot(y);
        if !(2.0..self.config.range).contains(&r) {
            return None;
        }
        let ring = ((r / self.config.range * POLAR_RINGS as f32) as usize).min(POLAR_RINGS - 1);
        Some(bin_of(y.atan2(x)) * POLAR_RINGS + ring)
    }

    /// Each cell's polar bin (`u16::MAX` for none) and each bin's cells.
    fn polar_table(&self) -> &(Vec<u16>, Vec<f32>) {
        self.polar_cache().get_or_init(|| {
            let n = self.config.cells;
            let mut cells = vec![0.0f32; POLAR_RINGS * AZIMUTH_BINS];
            let bins = (0..n * n)
                .map(|k| match self.polar_bin(k / n, k % n) {
                    Some(p) => {
                        cells[p] += 1.0;
                        p as u16
                    }
                    None => u16::MAX,
                })
                .collect();
            (bins, cells)
        })
    }

    /// The polar occupancy grid of a bird's-eye image: the share of each
    /// bin's cells that are occupied (a bin's cells grow with its radius:
    /// the share, not the count, so that the far rings do not outweigh
    /// the near ones).
    pub fn polar(&self, bev: &[u8]) -> Vec<f32> {
        let (bins, cells) = self.polar_table();
        let mut grid = vec![0.0f32; POLAR_RINGS * AZIMUTH_BINS];
        for (byte, &b) in bev.iter().enumerate() {
            let mut b = b;
            while b != 0 {
                let bit = b.trailing_zeros() as usize;
                b &= b - 1;
                if let Some(&p) = bins.get(byte * 8 + bit)
                    && p != u16::MAX
                {
                    grid[p as usize] += 1.0;
                }
            }
        }
        grid.iter_mut()
            .zip(cells)
            .for_each(|(g, c)| *g /= c.max(1.0));
        grid
    }

    /// A partial query's comparison state.
    pub fn sector_query<'a>(&self, ring: &'a RingDescriptor, mask: AzimuthMask) -> SectorQuery<'a> {
        let polar = self.polar(&ring.bev);
        let (mut columns, mut cells) = (0, Vec::new());
        for j in (0..AZIMUTH_BINS).filter(|&j| mask.has(j)) {
            let col = column(&polar, j);
            let n = norm(col);
            if n > 0.0 {
                columns += 1;
                let at = |r: usize| r * 2 * AZIMUTH_BINS + j;
                cells.extend(
                    (0..POLAR_RINGS)
                        .filter(|&r| col[r] > 0.0)
                        .map(|r| (at(r), col[r] / n)),
                );
            }
        }
        SectorQuery {
            ring,
            mask,
            columns,
            cells,
        }
    }

    /// Stage 1: the sector distance to a candidate's polar grid (1 − the
    /// mean column cosine over the query's seen columns) and the yaw
    /// (query → candidate) of the best shift.
    pub fn sector_distance(&self, q: &SectorQuery, c: &[f32]) -> (f32, f32) {
        const TWICE: usize = 2 * AZIMUTH_BINS;
        if q.columns == 0 || c.len() != POLAR_RINGS * AZIMUTH_BINS {
            return (1.0, 0.0);
        }
        // the candidate ring-major, its columns of unit norm (an empty one
        // zero) and the turn written twice: ring r's columns from j on are
        // then one slice, and every shift's sum gains a query cell's term
        // in one pass over it (a loop that vectorises, where a column at a
        // time was 72 % of a partial query's time at 10k keyframes)
        let mut rings = vec![0.0f32; POLAR_RINGS * TWICE];
        for k in 0..AZIMUTH_BINS {
            let col = column(c, k);
            let n = norm(col);
            if n > 0.0 {
                let inv = 1.0 / n;
                for (r, &v) in col.iter().enumerate() {
                    rings[r * TWICE + k] = v * inv;
                    rings[r * TWICE + AZIMUTH_BINS + k] = v * inv;
                }
            }
        }
        let sums = with_avx2(|| shift_sums(&q.cells, &rings));
        let mut best = (f32::NEG_INFINITY, 0usize);
        for (s, &sum) in sums.iter().enumerate() {
            if sum > best.0 {
                best = (sum, s);
            }
        }
        let mean = best.0 / q.columns as f32;
        let yaw = best.1 as f32 * std::f32::consts::TAU / AZIMUTH_BINS as f32;
        ((1.0 - mean).clamp(0.0, 1.0), wrap_angle(yaw))
    }

    /// A candidate seen through the query's mask turned by `yaw` (query →
    /// candidate): the RING of its cells in the query's view.
    pub fn through(&self, c: &RingDescriptor, mask: &AzimuthMask, yaw: f32) -> RingDescriptor {
        let n = self.config.cells;
        let seen = mask.turned(yaw);
        let mut bev = vec![0u8; c.bev.len()];
        let mut centres = Vec::new();
        for k in 0..n * n {
            if !occupied(&c.bev, k) {
                continue;
            }
            let (x, y) = self.centre(k / n, k % n);
            if seen.contains(y.atan2(x)) {
                bev[k / 8] |= 1 << (k % 8);
                centres.push([x, y]);
            }
        }
        self.from_parts(self.spectrum(&centres), bev)
    }

    /// Stage 2: the masked RING's distance and the coarse pose, starting
    /// from the sector ranking's yaw. RING's correlation gives the yaw mod
    /// π; the branch nearer the sector's yaw is taken.
    pub fn sector_verify(
        &self,
        q: &SectorQuery,
        c: &RingDescriptor,
        sector_yaw: f32,
    ) -> (f32, CoarsePose) {
        let seen = self.through(c, &q.mask, sector_yaw);
        let (distance, yaw) = self.distance(q.ring, &seen);
        let yaw = yaw.map_or(sector_yaw, |y| {
            let other = y + std::f32::consts::PI;
            if wrap_angle(y - sector_yaw).abs() <= wrap_angle(other - sector_yaw).abs() {
                wrap_angle(y)
            } else {
                wrap_angle(other)
            }
        });
        let ((t, peak), _) = self.phase_correlate(&self.turned(&q.ring.bev, yaw), &seen.bev, false);
        let coarse = CoarsePose {
            yaw,
            x: Some(t[0]),
            y: Some(t[1]),
            agreement: peak,
        };
        (self.verified_distance(distance, Some(&coarse)), coarse)
    }
}

/// Every shift's sum of the query's cells times the candidate's there
/// (`rings` ring-major, its turn written twice, so that the row of a
/// cell's ring from the cell's column on is one slice of it).
#[inline(always)]
fn shift_sums(cells: &[(usize, f32)], rings: &[f32]) -> [f32; AZIMUTH_BINS] {
    let mut sums = [0.0f32; AZIMUTH_BINS];
    for &(from, w) in cells {
        if let Some(row) = rings.get(from..from + AZIMUTH_BINS) {
            for (sum, &v) in sums.iter_mut().zip(row) {
                *sum += w * v;
            }
        }
    }
    sums
}

/// Column `j` of a sector-major polar grid.
fn column(grid: &[f32], j: usize) -> &[f32] {
    &grid[j * POLAR_RINGS..(j + 1) * POLAR_RINGS]
}

fn norm(v: &[f32]) -> f32 {
    v.iter().map(|x| x * x).sum::<f32>().sqrt()
}

impl ScanContext {
    /// Which of Scan Context's columns a mask saw (their centres).
    pub fn seen_columns(&self, mask: &AzimuthMask) -> Vec<bool> {
        let n = self.config.sectors;
        (0..n)
            .map(|s| mask.contains((s as f32 + 0.5) * std::f32::consts::TAU / n as f32))
            .collect()
    }

    /// A partial query's ring key: each ring's mean over the seen columns.
    pub fn sector_key(&self, q: &ScanContextDescriptor, seen: &[bool]) -> Vec<f32> {
        let (nr, ns) = (self.config.rings, self.config.sectors);
        let cols = seen.iter().filter(|&&s| s).count().max(1) as f32;
        (0..nr)
            .map(|r| {
                (0..ns)
                    .filter(|&s| seen[s])
                    .map(|s| q.desc[s * nr + r])
                    .sum::<f32>()
                    / cols
            })
            .collect()
    }

    /// A partial query's distance: the mean column cosine over its seen
    /// columns, at the best of every shift; and that shift's yaw.
    pub fn sector_distance(
        &self,
        q: &ScanContextDescriptor,
        c: &ScanContextDescriptor,
        seen: &[bool],
    ) -> (f32, Option<f32>) {
        // an unseen column counts as empty, which distance_at skips
        let mut masked = q.clone();
        for (norm, &on) in masked.col_norm.iter_mut().zip(seen) {
            if !on {
                *norm = 0.0;
            }
        }
        let n = self.config.sectors;
        let (d, s) = (0..n)
            .map(|s| (self.distance_at(&masked, c, s), s))
            .min_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)))
            .unwrap_or((1.0, 0));
        let yaw = wrap_angle(s as f32 * std::f32::consts::TAU / n as f32);
        (d, Some(yaw))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cloud::PointCloud;
    use crate::descriptor::GlobalDescriptor;

    /// Blocks and poles around a crossing, none symmetric.
    fn town(seed: u64) -> (PointCloud, Vec<f32>) {
        let mut rng = crate::rng::Rng::new(seed);
        let mut pts = Vec::new();
        for _ in 0..60 {
            let (cx, cy) = (rng.range(-70.0, 70.0), rng.range(-70.0, 70.0));
            if cx.hypot(cy) < 6.0 {
                continue;
            }
            let (w, d) = (rng.range(1.0, 8.0), rng.range(1.0, 8.0));
            for i in 0..40 {
                for k in 0..4 {
                    let f = i as f32 / 40.0;
                    pts.push([cx + w * f, cy, -1.0 + k as f32]);
                    pts.push([cx, cy + d * f, -1.0 + k as f32]);
                }
            }
        }
        let pg = vec![0.0; pts.len()];
        (PointCloud::from_points(pts), pg)
    }

    /// The scan from a sensor turned by `yaw` at `t`, seeing `fov`° ahead.
    fn seen_from(c: &PointCloud, yaw: f32, t: [f32; 2], fov: f32) -> PointCloud {
        let (s, co) = yaw.sin_cos();
        let half = fov.to_radians() / 2.0;
        PointCloud::from_points(
            c.points
                .iter()
                .map(|p| {
                    let (x, y) = (p[0] - t[0], p[1] - t[1]);
                    [co * x + s * y, -s * x + co * y, p[2]]
                })
                .filter(|p| p[1].atan2(p[0]).abs() <= half)
                .collect(),
        )
    }

    #[test]
    fn a_partial_view_finds_its_place_and_heading() {
        let ring = Ring::default();
        let places: Vec<RingDescriptor> = (0..8)
            .map(|s| {
                let (c, pg) = town(s);
                ring.describe(&c, Some(&pg))
            })
            .collect();
        let (c, _) = town(3);
        for (deg, t) in [
            (0.0f32, [0.0f32, 0.0f32]),
            (100.0, [1.5, -1.0]),
            (-150.0, [-1.0, 2.0]),
        ] {
            let yaw = deg.to_radians();
            let view = seen_from(&c, yaw, t, 120.0);
            let pg = vec![0.0; view.len()];
            let qd = ring.describe(&view, Some(&pg));
            let mask = AzimuthMask::of(&view);
            assert!(!mask.is_full() && mask.fov_deg() <= 130.0);
            let q = ring.sector_query(&qd, mask);
            let ranked: Vec<(usize, f32, f32)> = places
                .iter()
                .enumerate()
                .map(|(i, p)| {
                    // as the index ranks: by the code's 4-bit polar grid
                    let polar = crate::descriptor::code::RingCode::of(&ring, p).polar(&ring);
                    let (d, y) = ring.sector_distance(&q, &polar);
                    (i, d, y)
                })
                .collect();
            let best = ranked.iter().min_by(|a, b| a.1.total_cmp(&b.1)).unwrap();
            assert_eq!(best.0, 3, "{deg}°: {ranked:?}");
            assert!(
                wrap_angle(best.2 - yaw).abs() <= 6f32.to_radians(),
                "{deg}°: yaw {}",
                best.2.to_degrees()
            );
            let (d, pose) = ring.sector_verify(&q, &places[3], best.2);
            let (other, _) = ring.sector_verify(&q, &places[5], best.2);
            assert!(d < other, "{deg}°: {d} against {other}");
            assert!(
                wrap_angle(pose.yaw - yaw).abs() <= 3f32.to_radians(),
                "{deg}°: {}",
                pose.yaw.to_degrees()
            );
            let (x, y) = (pose.x.unwrap(), pose.y.unwrap());
            assert!(
                (x - t[0]).abs() <= 1.0 && (y - t[1]).abs() <= 1.0,
                "{deg}°: {x}, {y}"
            );
            // as comparable as a full view: the same sector of the same
            // place is near, as a full turn of it is
            assert!(d < 0.1, "{deg}°: {d}");
        }
    }

    /// The sector distance as defined: at each shift, the mean over the
    /// query's seen, non-empty columns of their cosine with the
    /// candidate's, an empty candidate column counting 0.
    fn sector_distance_by_columns(
        ring: &Ring,
        q: &RingDescriptor,
        mask: AzimuthMask,
        c: &[f32],
    ) -> (f32, usize) {
        let qp = ring.polar(&q.bev);
        let cols: Vec<usize> = (0..AZIMUTH_BINS)
            .filter(|&j| mask.has(j) && norm(column(&qp, j)) > 0.0)
            .collect();
        let mut best = (f32::NEG_INFINITY, 0);
        for s in 0..AZIMUTH_BINS {
            let mut sum = 0.0f64;
            for &j in &cols {
                let (a, b) = (column(&qp, j), column(c, (j + s) % AZIMUTH_BINS));
                if norm(b) > 0.0 {
                    let dot: f32 = a.iter().zip(b).map(|(x, y)| x * y).sum();
                    sum += (dot / (norm(a) * norm(b))) as f64;
                }
            }
            let mean = (sum / cols.len() as f64) as f32;
            if mean > best.0 {
                best = (mean, s);
            }
        }
        ((1.0 - best.0).clamp(0.0, 1.0), best.1)
    }

    #[test]
    fn the_sector_distance_is_the_mean_column_cosine_at_the_best_shift() {
        let ring = Ring::default();
        let (c, _) = town(2);
        let candidates: Vec<Vec<f32>> = (0..6)
            .map(|s| {
                let (c, pg) = town(10 + s);
                crate::descriptor::code::RingCode::of(&ring, &ring.describe(&c, Some(&pg)))
                    .polar(&ring)
            })
            .collect();
        // ahead, across the join of the turn (bins 66..71 and 0..5), one
        // with holes, a full turn but for 60°, and a full turn
        let bins_seen = |bins: &[usize]| {
            let pts = bins
                .iter()
                .flat_map(|&k| {
                    let a = (k as f32 + 0.5) * std::f32::consts::TAU / AZIMUTH_BINS as f32;
                    (0..10).map(move |i| [10.0 * a.cos(), 10.0 * a.sin(), i as f32 * 0.1])
                })
                .collect();
            AzimuthMask::of(&PointCloud::from_points(pts))
        };
        let holed: Vec<usize> = (5..35).filter(|k| ![12, 13, 20].contains(k)).collect();
        let masks = [
            AzimuthMask::sector(-1.0, 1.0),
            AzimuthMask::sector(-0.5, 0.5),
            bins_seen(&holed),
            AzimuthMask::sector(0.6, 0.6 + 300f32.to_radians()),
            AzimuthMask::full(),
        ];
        assert_eq!(masks[2].bins(), 27);
        for (m, mask) in masks.into_iter().enumerate() {
            let view = seen_from(&c, 0.4 * m as f32, [0.5, -0.5], 360.0);
            let qd = ring.describe(&view, Some(&vec![0.0; view.len()]));
            let q = ring.sector_query(&qd, mask);
            for (i, cand) in candidates.iter().enumerate() {
                let (d, yaw) = ring.sector_distance(&q, cand);
                let (want, shift) = sector_distance_by_columns(&ring, &qd, mask, cand);
                assert!(
                    (d - want).abs() < 1e-5,
                    "mask {m}, candidate {i}: {d} against {want}"
                );
                let at = shift as f32 * std::f32::consts::TAU / AZIMUTH_BINS as f32;
                assert!(
                    wrap_angle(yaw - at).abs() < 1e-4,
                    "mask {m}, candidate {i}: yaw {yaw} against shift {shift}"
                );
            }
        }
    }

    #[test]
    fn scan_context_compares_the_seen_columns() {
        let sc = ScanContext::default();
        let (c, _) = town(1);
        let full = sc.describe(&c, None);
        let view = seen_from(&c, 0.7, [0.0, 0.0], 120.0);
        let q = sc.describe(&view, None);
        let seen = sc.seen_columns(&AzimuthMask::of(&view));
        let (d, yaw) = sc.sector_distance(&q, &full, &seen);
        let other = sc.describe(&town(4).0, None);
        assert!(d < sc.sector_distance(&q, &other, &seen).0);
        assert!(
            wrap_angle(yaw.unwrap() - 0.7).abs() <= 7f32.to_radians(),
            "{}",
            yaw.unwrap()
        );
        let key = sc.sector_key(&q, &seen);
        assert_eq!(key.len(), sc.config.rings);
    }
}
