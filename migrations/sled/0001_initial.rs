//! Schema 1: the trees of maps, sessions, keyframes and the query log.

pub fn up(db: &sled::Db, _store: &std::path::Path) -> sled::Result<()> {
    for tree in ["maps", "sessions", "keyframes", "query_log"] {
        db.open_tree(tree)?;
    }
    Ok(())
}
