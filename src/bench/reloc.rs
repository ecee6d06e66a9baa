//! `bench relocalize`: one query against its candidates, stage by stage.

use std::path::Path;

use serde_json::json;

use crate::error::{Error, Result};
use crate::ground::GroundProbability;
use crate::io::read_cloud;
use crate::relocalize::{Relocalizer, RelocalizerConfig};
use crate::report::print_json;
use crate::stats::percentile;

pub fn bench_relocalize(
    scans: &Path,
    query: &str,
    candidates: &[String],
    keypoints: usize,
    repeat: usize,
    engine: &str,
    as_json: bool,
) -> Result<()> {
    let cfg = RelocalizerConfig {
        keypoints,
        engine: crate::uot::Engine::named(engine)?,
        ..Default::default()
    };
    let reloc = Relocalizer::new(cfg.clone());
    let read = |stem: &str| read_cloud(&scans.join(format!("{stem}.bin")));
    let mut g = GroundProbability::new(cfg.ground.clone())?;
    // the map's side, done once: what a keyframe stores
    let prepared: Vec<_> = candidates
        .iter()
        .map(|c| read(c).and_then(|cloud| reloc.prepare(&cloud, &mut g)))
        .collect::<Result<_>>()?;
    let refs: Vec<&_> = prepared.iter().collect();
    let q = read(query)?;
    let mut rows: Vec<[f64; 5]> = Vec::new();
    let mut best = None;
    for _ in 0..repeat.max(1) + 1 {
        let t = std::time::Instant::now();
        let prep = reloc.prepare(&q, &mut g)?;
        let prepare_ms = t.elapsed().as_secs_f64() * 1e3;
        let (answers, tm) = reloc.relocalize(&prep, &refs)?;
        let total = t.elapsed().as_secs_f64() * 1e3;
        rows.push([prepare_ms, tm.uot_ms, tm.pose_ms, tm.icp_ms, total]);
        best = answers.into_iter().next();
    }
    rows.remove(0); // the first warms caches and the thread pool
    let col = |k: usize| -> Vec<f64> {
        let mut v: Vec<f64> = rows.iter().map(|r| r[k]).collect();
        v.sort_by(f64::total_cmp);
        v
    };
    let names = [
        "prepare (query)",
        "UOT (all candidates)",
        "weights + EM + SVD",
        "ICP",
        "end to end",
    ];
    let stats: Vec<(&str, f64, f64, f64)> = names
        .iter()
        .enumerate()
        .map(|(k, n)| {
            let c = col(k);
            (*n, c[0], percentile(&c, 0.5), percentile(&c, 0.9))
        })
        .collect();
    let best = best.ok_or_else(|| Error::InvalidArgument("no answer".into()))?;
    let cand_name = &candidates[best.candidate];
    if as_json {
        print_json(&json!({
            "query": query, "candidates": candidates, "keypoints": keypoints, "engine": engine, "runs": cfg.engine.describe(),
            "threads": rayon::current_num_threads(), "repeat": rows.len(),
            "stages": stats.iter().map(|(n, min, p50, p90)| json!({"stage": n, "min_ms": min, "p50_ms": p50, "p90_ms": p90})).collect::<Vec<_>>(),
            "best": {"candidate": cand_name, "confidence": best.confidence, "transform": best.pose.to_kitti()},
        }));
        return Ok(());
    }
    println!(
        "relocalize {query} against {} candidates, N = {keypoints}, engine {engine} ({}), {} threads, {} runs",
        candidates.len(),
        cfg.engine.describe(),
        rayon::current_num_threads(),
        rows.len()
    );
    // the minimum is what the code can do; p50 and p90 add the machine's noise
    println!("| stage | min ms | p50 ms | p90 ms |");
    println!("|---|---|---|---|");
    for (n, min, p50, p90) in &stats {
        println!("| {n} | {min:.1} | {p50:.1} | {p90:.1} |");
    }
    println!(
        "best: {cand_name}, confidence {:.3}, yaw {:.2}°, |t| {:.2} m",
        best.confidence,
        best.pose.yaw().to_degrees(),
        best.pose.translation().norm()
    );
    Ok(())
}
