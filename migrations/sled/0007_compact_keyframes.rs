//! Schema 7: every keyframe payload re-encoded compactly (record version
//! 4, `src/store/compact.rs`: 69 KiB a real HDL-64 keyframe where version
//! 3 took 486), and
//! each placed record's digest moved to the new bytes.
//!
//! A batch of keyframes at a time, re-encoded on every core, each payload
//! durable before its placed record moves: the new payload replaces the
//! old atomically (a temporary file, fsynced, renamed, its folder
//! fsynced), so a crash leaves every keyframe either old or new, never
//! half of either. A re-run after a crash skips the payloads
//! already new and still moves their digests, which is what a crash
//! between a payload and its placed record leaves behind; so the step
//! resumes where it stopped, and the progress it logs counts from there.

use crate::store::blobs::Blobs;
use crate::store::records::{PlacedRecord, Record};

/// Keyframes a batch: re-encoded together, their placed records
/// rewritten in one flush.
const BATCH: usize = 64;

/// One payload's outcome.
struct Done {
    key: sled::IVec,
    /// The payload's digest now.
    digest: String,
    /// The old bytes' digest, when this run re-encoded them.
    old: Option<String>,
}

/// Re-encodes one payload (if it is older), durably. None: no payload,
/// or one that cannot be re-encoded.
fn one(blobs: &Blobs, key: sled::IVec) -> crate::error::Result<Option<Done>> {
    let word = |r: std::ops::Range<usize>| u64::from_be_bytes(key[r].try_into().unwrap_or([0; 8]));
    let (map, id) = (word(0..8), word(8..16));
    // a missing payload stays missing: reads and `verify` report it
    let Some(bytes) = blobs.get(map, id)? else {
        return Ok(None);
    };
    let (digest, old) = match crate::store::reencoded(&bytes) {
        Ok(Some(fresh)) => {
            blobs.put(map, id, &fresh)?;
            let old = crate::digest::digest(&bytes);
            (crate::digest::digest(&fresh), Some(old))
        }
        Ok(None) => (crate::digest::digest(&bytes), None),
        Err(e) => {
            // it stays as it is: reads and `verify` report it as before
            tracing::warn!(map, id, error = %e, "a payload that cannot be re-encoded");
            return Ok(None);
        }
    };
    Ok(Some(Done { key, digest, old }))
}

pub fn up(db: &sled::Db, store: &std::path::Path) -> sled::Result<()> {
    use rayon::prelude::*;
    let bad = |e: crate::error::Error| sled::Error::Unsupported(e.to_string());
    let blobs = Blobs::open(&crate::store::payloads_dir(store)).map_err(bad)?;
    let keyframes = db.open_tree("keyframes")?;
    let placed = db.open_tree("placed")?;
    let mut progress = crate::store::Reencoding::new(keyframes.len() as u64);
    let mut moved = 0;
    let mut iter = keyframes.iter();
    loop {
        // a batch of pointers, re-encoded on every core (decoding and
        // encoding are some 4 ms a keyframe), then their placed records
        // in one sled batch, flushed
        let mut chunk = Vec::with_capacity(BATCH);
        let mut taken = 0;
        for item in iter.by_ref().take(BATCH) {
            let (key, value) = item?;
            taken += 1;
            // schema 4 moved every payload to a file
            if key.len() == 16 && value.len() == crate::store::POINTER_LEN {
                chunk.push(key);
            }
        }
        if taken == 0 {
            break;
        }
        let done: Vec<Done> = chunk
            .into_par_iter()
            .map(|key| one(&blobs, key))
            .collect::<crate::error::Result<Vec<Option<Done>>>>()
            .map_err(bad)?
            .into_iter()
            .flatten()
            .collect();
        let mut batch = sled::Batch::default();
        for d in &done {
            let Some(raw) = placed.get(&d.key)? else {
                continue;
            };
            let mut p = PlacedRecord::decode(&raw).map_err(bad)?;
            if crate::store::move_digest(&mut p, &d.digest, d.old.as_deref()) {
                batch.insert(&d.key[..], p.encode().map_err(bad)?);
                moved += 1;
            }
        }
        placed.apply_batch(batch)?;
        db.flush()?;
        progress.add(
            taken,
            done.iter().filter(|d| d.old.is_some()).count() as u64,
        );
    }
    progress.finish(moved);
    Ok(())
}
