//! `bench rebuild`: how long a server takes to open a big store.

use std::path::Path;

use serde_json::json;

use crate::descriptor::{GlobalDescriptor, GroundMode, ScanContext, ScanContextConfig};
use crate::error::{Error, Result};
use crate::ground::GroundProbability;
use crate::io::read_cloud;
use crate::relocalize::{Relocalizer, RelocalizerConfig};

/// `bench rebuild`: a store of `n` keyframes cloned from a real KITTI scan
/// (full size: features, P_G and the ICP cloud), each with its own
/// descriptor, then `MapService::open` timed three times.
pub fn bench_rebuild(n: usize, store: &Path, json_out: bool) -> Result<()> {
    use crate::store::records::KeyframeMeta;
    use crate::store::{SledStore, Store};
    let marker = store.join("placemap-bench-complete");
    if !marker.is_file() {
        let _ = std::fs::remove_dir_all(store);
        let cloud = read_cloud(Path::new("../shared/data/kitti/00/velodyne/000000.bin"))?;
        let reloc = Relocalizer::new(RelocalizerConfig::default());
        let mut g = GroundProbability::new(reloc.config.ground.clone())?;
        let pg = g.estimate(&cloud);
        let prepared = reloc.prepare(&cloud, &mut g)?;
        let sc = ScanContext::new(ScanContextConfig {
            ground: GroundMode::Weight,
            ..Default::default()
        });
        let base = sc.describe(&cloud, Some(&pg));
        let s = SledStore::open(store)?;
        let map = s.create_map("bench", "hdl64", "")?;
        let session = s.create_session(map.id, "bench rebuild", crate::store::Frame::Map)?;
        let t = std::time::Instant::now();
        let bar = crate::report::progress_bar(n as u64, true);
        let mut rng = crate::rng::Rng::new(3);
        for i in 0..n {
            let mut d = base.clone();
            // each keyframe its own place: the rings shuffled a little
            d.ring_key
                .iter_mut()
                .for_each(|v| *v *= rng.range(0.8, 1.2));
            let meta = KeyframeMeta {
                id: s.next_id()?,
                map: map.id,
                session: session.id,
                pose: crate::pose::Pose::identity(),
                time: i as f64 * 0.1,
            };
            s.add_keyframe(&prepared.to_keyframe(meta, (d, None), Vec::new()))?;
            bar.inc(1);
        }
        bar.finish_and_clear();
        s.complete_session(map.id, session.id)?;
        eprintln!("wrote {n} keyframes in {:.0} s", t.elapsed().as_secs_f64());
        drop(s);
        std::fs::write(&marker, b"").map_err(|e| Error::io(&marker, e))?;
    }
    let bytes: u64 = walk_size(store);
    let mut times = Vec::new();
    let mut count = 0;
    for _ in 0..3 {
        let svc = crate::service::MapService::open(store)?;
        times.push(svc.opened.0);
        count = svc.opened.1;
    }
    times.sort_by(f64::total_cmp);
    if json_out {
        println!(
            "{}",
            json!({"keyframes": count, "store_bytes": bytes, "rebuild_ms": times})
        );
    } else {
        println!(
            "index rebuild over {count} keyframes ({:.1} GB store): {:.0} ms (best of 3; all {:?})",
            bytes as f64 / 1e9,
            times[0],
            times.iter().map(|t| t.round()).collect::<Vec<_>>()
        );
    }
    Ok(())
}

pub(super) fn walk_size(p: &Path) -> u64 {
    match std::fs::metadata(p) {
        Ok(m) if m.is_dir() => std::fs::read_dir(p)
            .map(|d| d.flatten().map(|e| walk_size(&e.path())).sum())
            .unwrap_or(0),
        Ok(m) => m.len(),
        Err(_) => 0,
    }
}
