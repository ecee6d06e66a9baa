//! Schema 7: every keyframe payload re-encoded compactly (record version
//! 4, `src/store/compact.rs`: some 50 KiB where version 3 took 490), and
//! each placed record's digest moved to the new bytes.
//!
//! One keyframe at a time, each durable before the next: the new payload
//! replaces the old atomically (a temporary file, fsynced, renamed, its
//! folder fsynced), so a crash leaves every keyframe either old or new,
//! never half of either. A re-run after a crash skips the payloads
//! already new and still moves their digests, which is what a crash
//! between a payload and its placed record leaves behind; so the step
//! resumes where it stopped, and the progress it logs counts from there.

use std::time::{Duration, Instant};

use crate::store::blobs::Blobs;
use crate::store::records::{PlacedRecord, Record};

/// Placed records rewritten a flush.
const BATCH: usize = 256;

/// How often the step says how far it is.
const EVERY: Duration = Duration::from_secs(5);

pub fn up(db: &sled::Db, store: &std::path::Path) -> sled::Result<()> {
    let bad = |e: crate::error::Error| sled::Error::Unsupported(e.to_string());
    let blobs = Blobs::open(&crate::store::payloads_dir(store)).map_err(bad)?;
    let keyframes = db.open_tree("keyframes")?;
    let placed = db.open_tree("placed")?;
    let total = keyframes.len();
    let (t0, mut said) = (Instant::now(), Instant::now());
    let (mut seen, mut encoded, mut moved) = (0usize, 0usize, 0usize);
    let mut batch = sled::Batch::default();
    let mut pending = 0;
    for item in keyframes.iter() {
        let (key, value) = item?;
        seen += 1;
        if key.len() != 16 || value.len() != crate::store::POINTER_LEN {
            // schema 4 moved every payload to a file
            continue;
        }
        let word =
            |r: std::ops::Range<usize>| u64::from_be_bytes(key[r].try_into().unwrap_or([0; 8]));
        let (map, id) = (word(0..8), word(8..16));
        // a missing payload stays missing: reads and `verify` report it
        let Some(mut bytes) = blobs.get(map, id).map_err(bad)? else {
            continue;
        };
        let old_digest = crate::digest::digest(&bytes);
        // a payload already compact was re-encoded before a crash, whose
        // placed record may still name the old bytes: its digest moves
        let mut moves = true;
        match crate::store::reencoded(&bytes) {
            Ok(Some(fresh)) => {
                blobs.put(map, id, &fresh).map_err(bad)?;
                bytes = fresh;
                encoded += 1;
                moves = false;
            }
            Ok(None) => {}
            Err(e) => {
                // it stays as it is: reads and `verify` report it as before
                tracing::warn!(map, id, error = %e, "a payload that cannot be re-encoded");
                continue;
            }
        }
        if let Some(raw) = placed.get(&key)? {
            let mut p = PlacedRecord::decode(&raw).map_err(bad)?;
            let digest = crate::digest::digest(&bytes);
            // a digest that did not match the old bytes stays, so that
            // `verify` still reports the damage it would have
            let matched = p.digest.as_deref() == Some(old_digest.as_str());
            if p.digest.as_deref() != Some(digest.as_str()) && (moves || matched) {
                p.digest = Some(digest);
                batch.insert(&key[..], p.encode().map_err(bad)?);
                pending += 1;
                moved += 1;
            }
        }
        if pending >= BATCH {
            placed.apply_batch(std::mem::take(&mut batch))?;
            db.flush()?;
            pending = 0;
        }
        if said.elapsed() >= EVERY {
            said = Instant::now();
            let rate = seen as f64 / t0.elapsed().as_secs_f64();
            tracing::info!(
                done = seen,
                of = total,
                encoded,
                per_second = rate.round(),
                eta_s = ((total.saturating_sub(seen)) as f64 / rate).round(),
                "re-encoding keyframes compactly"
            );
        }
    }
    placed.apply_batch(batch)?;
    db.flush()?;
    tracing::info!(
        keyframes = seen,
        encoded,
        digests_moved = moved,
        seconds = t0.elapsed().as_secs_f64(),
        "keyframes re-encoded compactly"
    );
    Ok(())
}
