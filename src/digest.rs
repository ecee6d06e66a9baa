//! Fingerprints of stored bytes: what a client compares to tell that a
//! keyframe is byte-identical to the one it was acknowledged as, and what
//! names a learned model's weights. FNV-1a: not cryptographic (nothing
//! here defends against a forger), fast, and stable across builds.

/// FNV-1a over bytes, 64 bits, as 16 hex digits.
pub fn digest(bytes: &[u8]) -> String {
    let h = bytes.iter().fold(0xcbf2_9ce4_8422_2325u64, |h, &b| {
        (h ^ b as u64).wrapping_mul(0x0000_0100_0000_01b3)
    });
    format!("{h:016x}")
}
