//! Schema 2: keyframes indexed by session (`session_keyframes`, keys
//! map ‖ session ‖ keyframe, empty values), so a session's keyframes are
//! listed without a scan of the whole map. Built from the keyframes already
//! stored; keyframe keys are map ‖ keyframe, and the session id is read from
//! the record's fixed-width prefix (see `src/store/records.rs`).

pub fn up(db: &sled::Db, _store: &std::path::Path) -> sled::Result<()> {
    let keyframes = db.open_tree("keyframes")?;
    let index = db.open_tree("session_keyframes")?;
    for item in keyframes.iter() {
        let (key, value) = item?;
        if key.len() != 16 || value.len() < 8 {
            continue;
        }
        let mut k = Vec::with_capacity(24);
        k.extend_from_slice(&key[..8]);
        k.extend_from_slice(&value[..8]);
        k.extend_from_slice(&key[8..]);
        index.insert(k, &[])?;
    }
    Ok(())
}
