//! Schema 4: each keyframe's payload (its record, some 540 KB) moves out
//! of sled into `payloads/MAP/ID`, and sled keeps its session alone; sled
//! holds every value it touches in memory (see `src/store/blobs.rs`).
//! Each file is durable before its record shrinks, so a crash mid-way
//! re-runs the step over the records still whole.

use crate::store::blobs::Blobs;
use crate::store::payloads_dir;

pub fn up(db: &sled::Db, store: &std::path::Path) -> sled::Result<()> {
    let unsupported = |e: crate::error::Error| sled::Error::Unsupported(e.to_string());
    let blobs = Blobs::open(&payloads_dir(store)).map_err(unsupported)?;
    let keyframes = db.open_tree("keyframes")?;
    // records shrink a batch at a time: each change to a tree node that
    // still holds whole records rewrites it, and sled keeps the old
    // versions until it cleans their segments
    let mut batch = sled::Batch::default();
    let mut pending = 0usize;
    for item in keyframes.iter() {
        let (key, value) = item?;
        if value.len() <= 8 || key.len() < 16 {
            continue;
        }
        let id =
            |r: std::ops::Range<usize>| u64::from_be_bytes(key[r].try_into().unwrap_or([0; 8]));
        blobs
            .put(id(0..8), id(8..16), &value)
            .map_err(unsupported)?;
        batch.insert(&key, &value[..8]);
        pending += 1;
        if pending == BATCH {
            keyframes.apply_batch(std::mem::take(&mut batch))?;
            db.flush()?;
            pending = 0;
        }
    }
    keyframes.apply_batch(batch)?;
    Ok(())
}

/// Records shrunk in one batch (some 140 MB of payloads).
const BATCH: usize = 256;
