//! The store's schema steps, numbered, applied at start-up in order, each
//! once (`src/store/migrate.rs` runs them and records the version reached).
//!
//! A step must be safe to run again: a crash between a step and the version
//! it records re-runs that step at the next start.

#[path = "0007_compact_keyframes.rs"]
mod compact_keyframes;
#[path = "0005_descriptor_kind.rs"]
mod descriptor_kind;
#[path = "0001_initial.rs"]
mod initial;
#[path = "0004_payload_files.rs"]
mod payload_files;
#[path = "0003_placed.rs"]
mod placed;
#[path = "0006_placed_digests.rs"]
mod placed_digests;
#[path = "0002_session_keyframes.rs"]
mod session_keyframes;

/// A step: the version it brings the store to, a name, and the work (on
/// the database, and the store's folder for what lives beside it).
pub type Step = (
    u32,
    &'static str,
    fn(&sled::Db, &std::path::Path) -> sled::Result<()>,
);

/// Every step, oldest first.
pub const STEPS: &[Step] = &[
    (1, "initial trees", initial::up),
    (2, "keyframes indexed by session", session_keyframes::up),
    (3, "placed keyframes for a fast index rebuild", placed::up),
    (4, "keyframe payloads to files", payload_files::up),
    (
        5,
        "map parameters name their descriptor",
        descriptor_kind::up,
    ),
    (
        6,
        "placed keyframes carry their digests",
        placed_digests::up,
    ),
    (
        7,
        "keyframes in the compact encoding",
        compact_keyframes::up,
    ),
];
