//! Deterministic randomness: splitmix64 hashing and a small sequential
//! generator. Everything random in placemap (RANSAC's draws, the
//! simulator's worlds and scans, synthetic benchmark data) is a pure
//! function of a seed and a few integers, so a run is reproducible bit
//! for bit whatever the thread count.

/// splitmix64's finaliser: a fast, well-mixed 64-bit hash.
#[inline]
pub fn mix(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// Hash of several words.
#[inline]
pub fn hash(words: &[u64]) -> u64 {
    words.iter().fold(0x243F_6A88_85A3_08D3, |h, &w| mix(h ^ w))
}

/// A uniform float in [0, 1) from a hash.
#[inline]
pub fn unit(h: u64) -> f32 {
    (h >> 40) as f32 * (1.0 / (1u64 << 24) as f32)
}

/// A small sequential generator.
#[derive(Debug, Clone)]
pub struct Rng(u64);

impl Rng {
    pub fn new(seed: u64) -> Self {
        Rng(mix(seed))
    }

    #[inline]
    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        mix(self.0)
    }

    /// Uniform in [lo, hi).
    #[inline]
    pub fn range(&mut self, lo: f32, hi: f32) -> f32 {
        lo + (hi - lo) * unit(self.next_u64())
    }

    #[inline]
    pub fn chance(&mut self, p: f32) -> bool {
        unit(self.next_u64()) < p
    }

    /// Standard normal (Box–Muller).
    pub fn normal(&mut self) -> f32 {
        gauss(self.next_u64(), self.next_u64())
    }
}

/// Standard normal from two hashes.
#[inline]
pub fn gauss(h1: u64, h2: u64) -> f32 {
    let u1 = unit(h1).max(1e-7);
    let u2 = unit(h2);
    (-2.0 * u1.ln()).sqrt() * (std::f32::consts::TAU * u2).cos()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn draws_are_deterministic_and_normal() {
        let mut a = Rng::new(3);
        let mut b = Rng::new(3);
        assert_eq!(a.next_u64(), b.next_u64());
        let m: f32 = (0..20000).map(|_| a.normal()).sum::<f32>() / 20000.0;
        assert!(m.abs() < 0.05);
    }
}
