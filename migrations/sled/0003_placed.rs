//! Schema 3: `placed`, a small record a keyframe (id, session, map pose,
//! global descriptor; keys map ‖ keyframe) beside the full one, so that the
//! index rebuild at start-up reads some 5 KB a keyframe instead of its
//! features and ICP cloud (some 700 KB). Built from the keyframes stored.

use crate::store::records::{KeyframeRecord, Record};

pub fn up(db: &sled::Db, _store: &std::path::Path) -> sled::Result<()> {
    let keyframes = db.open_tree("keyframes")?;
    let placed = db.open_tree("placed")?;
    for item in keyframes.iter() {
        let (key, value) = item?;
        if value.len() < 8 {
            continue;
        }
        let kf = KeyframeRecord::decode(&value[8..])
            .map_err(|e| sled::Error::Unsupported(e.to_string()))?;
        let enc = kf
            .placed(Some(crate::digest::digest(&value)))
            .encode()
            .map_err(|e| sled::Error::Unsupported(e.to_string()))?;
        placed.insert(key, enc)?;
    }
    Ok(())
}
