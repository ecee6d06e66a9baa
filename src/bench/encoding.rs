//! `bench encoding`: what a keyframe costs on disk in each record
//! encoding, where the compact one's bytes go, and what decoding costs a
//! relocalization (it decodes its k candidates' payloads on every request).
//!
//! The keyframes are real: the scans of a folder uploaded through the
//! service to a RING map, as a mapping job would, then read back from the
//! store.

use std::path::Path;
use std::time::Instant;

use serde_json::json;

use crate::error::{Error, Result};
use crate::store::records::KeyframeRecord;
use crate::store::{SledStore, Store, compact, decode_keyframe};

/// `bench encoding --scans DIR`: every scan of DIR (KITTI `.bin`, PCD,
/// PLY) a keyframe; sizes and decode times in versions 3 and 4, and
/// version 4's size and encode time at each zstd level of `levels` (the
/// encoder's, [`compact::LEVEL`], always among them).
pub fn bench_encoding(
    scans: &Path,
    sensor: &str,
    repeat: usize,
    levels: &[i32],
    json_out: bool,
) -> Result<()> {
    let dir = tempfile::tempdir().map_err(|e| Error::io(Path::new("a temp dir"), e))?;
    let files = crate::io::scan_files(scans)?;
    {
        let svc = crate::service::MapService::open(dir.path())?;
        svc.create_map("bench", sensor)?;
        let s = svc.start_session("bench", "bench encoding")?;
        for (i, f) in files.iter().enumerate() {
            let cloud = crate::io::read_cloud(f)?;
            svc.add_keyframe(
                "bench",
                s.id,
                &cloud,
                crate::pose::Pose::identity(),
                i as f64,
            )?;
        }
        svc.complete_session("bench", s.id)?;
    }
    let store = SledStore::open(dir.path())?;
    let map = store.map("bench")?;
    let (mut v3, mut v4, mut decoded) = (Vec::new(), Vec::new(), Vec::new());
    let mut parts: Vec<(&'static str, f64)> = Vec::new();
    let mut points = 0usize;
    for p in store.placed(map.id)? {
        let bytes = store.keyframe_bytes(map.id, p.id)?;
        let kf = decode_keyframe(&bytes)?;
        points += kf.cloud.len();
        v3.push(crate::store::keyframe_value_at(&kf, 6)?);
        for (k, (name, n)) in compact::breakdown(&kf)?.into_iter().enumerate() {
            match parts.get_mut(k) {
                Some(p) => p.1 += n as f64,
                None => parts.push((name, n as f64)),
            }
        }
        v4.push(bytes.to_vec());
        decoded.push(shuffled(kf));
    }
    let n = v4.len().max(1) as f64;
    parts.iter_mut().for_each(|p| p.1 /= n);
    let mean = |v: &[Vec<u8>]| v.iter().map(Vec::len).sum::<usize>() as f64 / n;
    // decode times, best of `repeat` passes over every keyframe
    let time = |v: &[Vec<u8>]| -> Result<f64> {
        let mut best = f64::INFINITY;
        for _ in 0..repeat.max(1) {
            let t = Instant::now();
            for b in v {
                let kf: KeyframeRecord = decode_keyframe(b)?;
                std::hint::black_box(kf);
            }
            best = best.min(t.elapsed().as_secs_f64() * 1e3 / n);
        }
        Ok(best)
    };
    let (d3, d4) = (time(&v3)?, time(&v4)?);
    // encode times (what ingest pays a keyframe), best of `repeat` passes
    // as the decodes are, over the keyframes decoded above, each cloud
    // shuffled (see [`shuffled`]); and the bytes, at each level
    let mut levels = levels.to_vec();
    if !levels.contains(&compact::LEVEL) {
        levels.push(compact::LEVEL);
    }
    levels.sort_unstable();
    levels.dedup();
    let mut at_levels = Vec::new();
    for &level in &levels {
        let mut best = f64::INFINITY;
        let mut bytes = 0usize;
        for _ in 0..repeat.max(1) {
            let t = Instant::now();
            bytes = 0;
            for kf in &decoded {
                bytes += std::hint::black_box(compact::encode_at(kf, level)?).len();
            }
            best = best.min(t.elapsed().as_secs_f64() * 1e3 / n);
        }
        at_levels.push((level, bytes as f64 / n, best));
    }
    let encode_ms = at_levels
        .iter()
        .find(|l| l.0 == compact::LEVEL)
        .map_or(f64::NAN, |l| l.2);
    let t = Instant::now();
    for b in &v3 {
        std::hint::black_box(crate::store::reencoded(b)?);
    }
    let reencode_ms = t.elapsed().as_secs_f64() * 1e3 / n;
    let (b3, b4) = (mean(&v3), mean(&v4));
    if json_out {
        println!(
            "{}",
            json!({
                "keyframes": v4.len(),
                "icp_points_mean": points as f64 / n,
                "v3_bytes": b3,
                "v4_bytes": b4,
                "ratio": b3 / b4,
                "v4_parts_bytes": parts.iter().map(|p| (p.0.to_string(), json!(p.1))).collect::<serde_json::Map<_, _>>(),
                "decode_ms": {"v3": d3, "v4": d4},
                "reencode_ms": reencode_ms,
                "encode_ms": {"v4": encode_ms},
                "zstd_level": compact::LEVEL,
                "levels": at_levels.iter().map(|&(level, bytes, ms)| json!({
                    "level": level, "v4_bytes": bytes, "encode_ms": ms,
                })).collect::<Vec<_>>(),
            })
        );
    } else {
        println!(
            "{} keyframes of {} (ICP clouds of {:.0} points on average)",
            v4.len(),
            scans.display(),
            points as f64 / n
        );
        println!("| encoding | bytes a keyframe | decode (ms) |");
        println!("|---|---:|---:|");
        println!(
            "| version 3 (postcard, f32) | {:.0} ({:.1} KiB) | {d3:.2} |",
            b3,
            b3 / 1024.0
        );
        println!(
            "| version 4 (compact) | {:.0} ({:.1} KiB), {:.1}× smaller | {d4:.2} |",
            b4,
            b4 / 1024.0,
            b3 / b4
        );
        println!(
            "encoding version 4 (ingest's work): {encode_ms:.2} ms a keyframe, zstd level {}",
            compact::LEVEL
        );
        println!("| zstd level | bytes a keyframe (re-encoded) | encode (ms) |");
        println!("|---:|---:|---:|");
        for (level, bytes, ms) in &at_levels {
            println!("| {level} | {bytes:.0} | {ms:.2} |");
        }
        println!("re-encoding (v3 → v4, the migration's work): {reencode_ms:.1} ms a keyframe");
        println!("version 4's bytes, each part zstd'd alone:");
        for (name, bytes) in &parts {
            println!("  {name:<12} {bytes:>8.0}");
        }
    }
    Ok(())
}

/// `kf` with its cloud (and its normals with it) in a random order. A
/// decoded cloud is in the stored (Z) order, which a sort passes over at
/// once; ingest hands over the voxel grid's hash order, which it does not.
fn shuffled(mut kf: KeyframeRecord) -> KeyframeRecord {
    let mut rng = crate::rng::Rng::new(kf.id);
    let normals = kf.normals.len() == kf.cloud.len();
    for i in (1..kf.cloud.len()).rev() {
        let j = (rng.next_u64() % (i as u64 + 1)) as usize;
        kf.cloud.swap(i, j);
        if normals {
            kf.normals.swap(i, j);
        }
    }
    kf
}
