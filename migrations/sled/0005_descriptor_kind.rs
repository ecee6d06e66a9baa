//! Schema 5: a map's parameters name their global descriptor. Maps made
//! before RING hold a `[descriptor]` table of Scan Context's settings
//! without a `kind`; this step writes `kind = "scan-context"` into it, so
//! that every stored map says what it retrieves by. Maps whose parameters
//! are empty (made before parameters were stored) stay empty: they read as
//! this build's Scan Context defaults, which made them.

use crate::store::records::{MapRecord, Record};

pub fn up(db: &sled::Db, _store: &std::path::Path) -> sled::Result<()> {
    let bad = |e: String| sled::Error::Unsupported(e);
    let maps = db.open_tree("maps")?;
    for item in maps.iter() {
        let (key, value) = item?;
        let mut map = MapRecord::decode(&value).map_err(|e| bad(e.to_string()))?;
        if map.params.trim().is_empty() {
            continue;
        }
        let mut params: toml::Table = toml::from_str(&map.params)
            .map_err(|e| bad(format!("map {:?}: parameters: {e}", map.name)))?;
        let Some(toml::Value::Table(descriptor)) = params.get_mut("descriptor") else {
            continue;
        };
        if descriptor.contains_key("kind") {
            continue;
        }
        descriptor.insert("kind".into(), toml::Value::String("scan-context".into()));
        map.params = toml::to_string(&params).map_err(|e| bad(e.to_string()))?;
        maps.insert(key, map.encode().map_err(|e| bad(e.to_string()))?)?;
    }
    Ok(())
}
