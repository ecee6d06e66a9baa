//! Schema 6: a placed keyframe carries the digest of its stored bytes, so
//! that listings show it without reading the payload (a page of 1000
//! keyframes once read 540 MB to hash them). This step reads each stored
//! keyframe once, inline or from its payload file, and writes its digest
//! into its placed record. Records that have one already are left alone,
//! so a step cut short by a crash resumes where it stopped.

use crate::store::blobs::Blobs;
use crate::store::records::{PlacedRecord, Record};

pub fn up(db: &sled::Db, store: &std::path::Path) -> sled::Result<()> {
    let bad = |e: String| sled::Error::Unsupported(e);
    let keyframes = db.open_tree("keyframes")?;
    let placed = db.open_tree("placed")?;
    let blobs = Blobs::open(&crate::store::payloads_dir(store)).map_err(|e| bad(e.to_string()))?;
    for item in placed.iter() {
        let (key, value) = item?;
        let mut p = PlacedRecord::decode(&value).map_err(|e| bad(e.to_string()))?;
        if p.digest.is_some() || key.len() != 16 {
            continue;
        }
        let Some(stored) = keyframes.get(&key)? else {
            continue;
        };
        let bytes = if stored.len() == crate::store::POINTER_LEN {
            let map = u64::from_be_bytes(key[..8].try_into().unwrap_or_default());
            match blobs.get(map, p.id).map_err(|e| bad(e.to_string()))? {
                Some(b) => b,
                // a missing payload stays without a digest: `verify` and
                // reads report it, as they did before
                None => continue,
            }
        } else {
            stored.to_vec()
        };
        p.digest = Some(crate::digest::digest(&bytes));
        placed.insert(key, p.encode().map_err(|e| bad(e.to_string()))?)?;
    }
    Ok(())
}
