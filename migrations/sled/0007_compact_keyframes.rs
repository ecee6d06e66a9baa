//! Schema 7: every keyframe payload re-encoded compactly (record version
//! 4, `src/store/compact.rs`: 86 KiB a real HDL-64 keyframe where version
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

/// One keyframe's outcome.
struct Done {
    key: sled::IVec,
    /// Re-encoded by this run.
    encoded: bool,
    /// The payload's digest now.
    digest: String,
    /// The old bytes' digest, when this run re-encoded them.
    old: Option<String>,
}

/// Re-encodes one payload (if it is older), durably; what its placed
/// record needs: (new digest, the old bytes' digest when this run changed
/// them). None: no payload, or one that cannot be re-encoded.
fn one(
    blobs: &Blobs,
    map: u64,
    id: u64,
) -> crate::error::Result<Option<(String, Option<String>, bool)>> {
    // a missing payload stays missing: reads and `verify` report it
    let Some(bytes) = blobs.get(map, id)? else {
        return Ok(None);
    };
    match crate::store::reencoded(&bytes) {
        Ok(Some(fresh)) => {
            blobs.put(map, id, &fresh)?;
            let old = crate::digest::digest(&bytes);
            Ok(Some((crate::digest::digest(&fresh), Some(old), true)))
        }
        Ok(None) => Ok(Some((crate::digest::digest(&bytes), None, false))),
        Err(e) => {
            // it stays as it is: reads and `verify` report it as before
            tracing::warn!(map, id, error = %e, "a payload that cannot be re-encoded");
            Ok(None)
        }
    }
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
        let word = |k: &[u8], r: std::ops::Range<usize>| {
            u64::from_be_bytes(k[r].try_into().unwrap_or([0; 8]))
        };
        let done: Vec<Done> = chunk
            .into_par_iter()
            .map(|key| {
                let (map, id) = (word(&key, 0..8), word(&key, 8..16));
                Ok(one(&blobs, map, id)?.map(|(digest, old, encoded)| Done {
                    key,
                    encoded,
                    digest,
                    old,
                }))
            })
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
            // a payload found already compact was re-encoded before a
            // crash, and its placed record may still name the old bytes:
            // its digest moves. One re-encoded now moves only from the old
            // bytes' digest: a digest that did not match them stays, so
            // that `verify` still reports the damage it would have.
            let moves = match &d.old {
                Some(old) => p.digest.as_deref() == Some(old.as_str()),
                None => true,
            };
            if moves && p.digest.as_deref() != Some(d.digest.as_str()) {
                p.digest = Some(d.digest.clone());
                batch.insert(&d.key[..], p.encode().map_err(bad)?);
                moved += 1;
            }
        }
        placed.apply_batch(batch)?;
        db.flush()?;
        progress.add(taken, done.iter().filter(|d| d.encoded).count() as u64);
    }
    progress.finish(moved);
    Ok(())
}
