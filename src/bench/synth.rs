//! Keyframes made from real ones, for benchmarks at sizes no simulation
//! here reaches (a million HDL-64 scans would take days to render and
//! prepare). One way, shared by `bench ring`, `bench scan-context` and
//! `bench scale`:
//!
//! - a descriptor is a real one turned to another heading, each value
//!   scaled by a factor in [0.7, 1.3] (and RING's spectrum nudged by
//!   ±0.005), so that keys spread as a large map's do rather than piling
//!   onto the few real ones;
//! - a whole keyframe ([`keyframe_like`]) is a real one seen in a mirror
//!   (y → −y: its cloud, normals and keypoints, and its descriptors as the
//!   mirrored scan gives them), then perturbed as above, its cloud
//!   jittered within ±1 cm and each feature within ±10 %. It is
//!   real-sized and compresses as a real one does.
//!
//! Why the mirror: the first try, the real keyframe jittered in place, was
//! the same place again. On sled at 3000 keyframes (1514 real, 1486 made)
//! real queries relocalized onto a made twin in another tile as readily as
//! onto their own keyframe: 60 % succeeded, where 100 % did against the
//! real map alone. A mirrored place keeps every local shape, its features
//! and its invariant key (what makes it a hard candidate), but no rigid
//! motion lays it onto the original, as no rigid motion lays one real
//! street onto another.
use crate::cloud::PointCloud;
use crate::descriptor::{
    GlobalDescriptor, Ring, RingDescriptor, ScanContext, ScanContextDescriptor,
};
use crate::rng::Rng;
use crate::store::{KeyframeMeta, KeyframeRecord};

/// A RING like `base` (mirrored when `mirror`: what the scan seen in a
/// mirror, y → −y, would give), its spectrum rolled by `shift` angle bins.
pub fn ring_like(
    r: &Ring,
    base: &RingDescriptor,
    (mirror, shift): (bool, usize),
    rng: &mut Rng,
) -> RingDescriptor {
    let angles = r.config.angles;
    let base_spectrum = r.spectrum_of(base);
    // the projection on direction θ of the mirrored scan is the original's
    // on −θ (≡ π − θ, the offsets reversed, which the spectrum's magnitude
    // does not see): angle bin a, centred on πa/n, becomes bin n − a
    let from = |a: usize| {
        let a = (a + shift) % angles;
        if mirror { (angles - a) % angles } else { a }
    };
    let spectrum = (0..base_spectrum.len())
        .map(|k| {
            let (f, a) = (k / angles, k % angles);
            base_spectrum[f * angles + from(a)] * rng.range(0.7, 1.3) + rng.range(-0.005, 0.005)
        })
        .collect();
    // the image (what a verification costs) is the real one's, mirrored
    // about the x axis (cell `ix * n + iy` from `ix * n + n − 1 − iy`)
    let bev = if mirror {
        let n = r.config.cells;
        let bit = |k: usize| base.bev.get(k / 8).is_some_and(|b| b >> (k % 8) & 1 == 1);
        let mut bev = vec![0u8; base.bev.len()];
        for ix in 0..n {
            for iy in 0..n {
                if bit(ix * n + n - 1 - iy) {
                    let k = ix * n + iy;
                    bev[k / 8] |= 1 << (k % 8);
                }
            }
        }
        bev
    } else {
        base.bev.clone()
    };
    r.from_parts(spectrum, bev)
}

/// A Scan Context like `base` (mirrored when `mirror`), rolled by `shift`
/// sectors: its non-empty bins as points at their bins' centres, heights
/// scaled, described again (the descriptor's norms are its own to
/// compute).
pub fn scan_context_like(
    sc: &ScanContext,
    base: &ScanContextDescriptor,
    (mirror, shift): (bool, usize),
    rng: &mut Rng,
) -> ScanContextDescriptor {
    let c = &sc.config;
    let (rings, sectors) = (c.rings, c.sectors);
    let ring_w = c.max_range / rings as f32;
    let mut pts = Vec::new();
    for s in 0..sectors {
        let from = (s + shift) % sectors;
        let from = if mirror { sectors - 1 - from } else { from };
        for r in 0..rings {
            let v = base.desc.get(from * rings + r).copied().unwrap_or(0.0);
            if v > 0.0 {
                let h = (v * rng.range(0.7, 1.3)).max(0.01);
                let range = (r as f32 + 0.5) * ring_w;
                let a = (s as f32 + 0.5) * std::f32::consts::TAU / sectors as f32;
                pts.push([range * a.cos(), range * a.sin(), h - c.sensor_height]);
            }
        }
    }
    sc.describe(&PointCloud::from_points(pts), None)
}

/// A keyframe like `base`, under `meta` (its id, session and pose): seen
/// in a mirror and perturbed (see the module doc). Its index code is left
/// for the map to make, as ingest leaves it.
pub fn keyframe_like(
    base: &KeyframeRecord,
    meta: KeyframeMeta,
    (ring, sc): (&Ring, &ScanContext),
    rng: &mut Rng,
) -> KeyframeRecord {
    let mut kf = base.clone();
    kf.id = meta.id;
    kf.map = meta.map;
    kf.session = meta.session;
    kf.pose = meta.pose.to_kitti();
    kf.time = meta.time;
    kf.index_code = None;
    if !base.descriptor.desc.is_empty() {
        kf.descriptor = scan_context_like(sc, &base.descriptor, (true, 0), rng);
    }
    kf.ring = base
        .ring
        .as_ref()
        .map(|d| ring_like(ring, d, (true, 0), rng));
    // keypoints are cloud points (the compact encoding keeps indices):
    // each follows its point
    let at: std::collections::HashMap<[u32; 3], usize, foldhash::fast::FixedState> = base
        .cloud
        .iter()
        .enumerate()
        .map(|(i, p)| (p.map(f32::to_bits), i))
        .collect();
    for p in kf.cloud.iter_mut() {
        p[1] = -p[1];
        p.iter_mut().for_each(|v| *v += rng.range(-0.01, 0.01));
    }
    kf.normals.iter_mut().for_each(|n| n[1] = -n[1]);
    for (k, p) in kf.keypoints.iter_mut().zip(&base.keypoints) {
        match at.get(&p.map(f32::to_bits)) {
            Some(&i) => *k = kf.cloud[i],
            None => *k = [p[0], -p[1], p[2]],
        }
    }
    kf.features
        .iter_mut()
        .for_each(|v| *v *= rng.range(0.9, 1.1));
    kf
}
