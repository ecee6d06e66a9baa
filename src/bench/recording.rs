//! `placemap bench recording`: how fast a ROS 2 bag is read into
//! keyframes (the poses' pass, then the scans' decode), beside the same
//! scans read as a KITTI folder's `.bin` files in the same run.

use std::path::Path;
use std::time::Instant;

use serde_json::json;

use crate::dataset::Dataset;
use crate::error::Result;
use crate::recording::{DEFAULT_MAX_GAP_S, PoseSource, Recording, RecordingSpec, Step};
use crate::report::print_json;

/// Seconds of each of `repeat` runs of `f`, best first.
fn timed(repeat: usize, mut f: impl FnMut() -> Result<()>) -> Result<Vec<f64>> {
    let mut v = Vec::new();
    for _ in 0..repeat.max(1) {
        let t = Instant::now();
        f()?;
        v.push(t.elapsed().as_secs_f64());
    }
    v.sort_by(f64::total_cmp);
    Ok(v)
}

pub fn bench_recording(
    bag: &Path,
    topic: Option<String>,
    pose_topic: Option<String>,
    folder: Option<&Path>,
    repeat: usize,
    as_json: bool,
) -> Result<()> {
    let spec = RecordingSpec {
        bag: bag.to_path_buf(),
        topic,
        poses: pose_topic.map_or(PoseSource::Auto, PoseSource::Topic),
        frames: None,
        extrinsic: None,
        every: None,
        max_gap: DEFAULT_MAX_GAP_S,
        salvage: false,
    };
    let bytes = std::fs::metadata(bag)
        .map_err(|e| crate::error::Error::io(bag, e))?
        .len();
    let mut rec = None;
    let open = timed(repeat, || {
        rec = Some(Recording::open(spec.clone())?);
        Ok(())
    })?;
    let rec = rec.ok_or_else(|| crate::error::Error::Internal("no run".into()))?;
    let (mut scans, mut points) = (0usize, 0usize);
    let read = timed(repeat, || {
        (scans, points) = (0, 0);
        rec.for_each(|s| {
            if let Step::Keyframe(k) = s {
                scans += 1;
                points += k.cloud.len();
                std::hint::black_box(&k);
            }
            Ok(true)
        })
    })?;
    let folder_s = match folder {
        None => None,
        Some(dir) => {
            let ds = Dataset::open(dir, None)?;
            Some(timed(repeat, || {
                for f in ds.frames() {
                    std::hint::black_box(f?);
                }
                Ok(())
            })?)
        }
    };
    let per_s = |s: f64| scans as f64 / s.max(1e-9);
    if as_json {
        print_json(&json!({
            "bag": bag, "bytes": bytes, "scans": scans, "points": points,
            "open_s": open[0], "read_s": read[0],
            "scans_per_s": per_s(open[0] + read[0]),
            "mb_per_s": bytes as f64 / 1e6 / (open[0] + read[0]).max(1e-9),
            "folder_read_s": folder_s.as_ref().map(|v| v[0]),
        }));
        return Ok(());
    }
    println!(
        "| {} ({:.0} MB, {scans} scans, best of {repeat}) | s | scans/s |",
        bag.display(),
        bytes as f64 / 1e6
    );
    println!("|---|---|---|");
    println!("| poses pass (open) | {:.3} | |", open[0]);
    println!(
        "| scans pass (decode) | {:.3} | {:.0} |",
        read[0],
        per_s(read[0])
    );
    println!(
        "| both | {:.3} | {:.0} |",
        open[0] + read[0],
        per_s(open[0] + read[0])
    );
    if let Some(v) = folder_s {
        println!(
            "| the same scans as .bin files | {:.3} | {:.0} |",
            v[0],
            per_s(v[0])
        );
    }
    Ok(())
}
