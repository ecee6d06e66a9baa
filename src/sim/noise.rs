//! Deterministic randomness for the simulator.
//!
//! Everything random in a simulated world or scan is a pure function of the
//! seed and a few integers (frame, ray, object), so a run is reproducible
//! bit for bit whatever the thread count, and two visits to one place see
//! the same world.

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

/// A small sequential generator for world building.
#[derive(Debug, Clone)]
pub struct SimRng(u64);

impl SimRng {
    pub fn new(seed: u64) -> Self {
        SimRng(mix(seed))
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

/// Smooth value noise in [0, 1] on a unit lattice.
pub fn value_noise(seed: u64, x: f32, y: f32) -> f32 {
    let (xi, yi) = (x.floor(), y.floor());
    let (fx, fy) = (x - xi, y - yi);
    let (xi, yi) = (xi as i64 as u64, yi as i64 as u64);
    let at = |dx: u64, dy: u64| unit(hash(&[seed, xi.wrapping_add(dx), yi.wrapping_add(dy)]));
    let s = |t: f32| t * t * (3.0 - 2.0 * t);
    let (sx, sy) = (s(fx), s(fy));
    let a = at(0, 0) + (at(1, 0) - at(0, 0)) * sx;
    let b = at(0, 1) + (at(1, 1) - at(0, 1)) * sx;
    a + (b - a) * sy
}

/// Fractal value noise in [0, 1]: `octaves` layers, each half the scale.
pub fn fbm(seed: u64, x: f32, y: f32, octaves: u32) -> f32 {
    let (mut sum, mut amp, mut norm, mut f) = (0.0, 1.0, 0.0, 1.0);
    for o in 0..octaves {
        sum += amp * value_noise(seed.wrapping_add(o as u64 * 7919), x * f, y * f);
        norm += amp;
        amp *= 0.5;
        f *= 2.0;
    }
    sum / norm
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn noise_is_bounded_and_deterministic() {
        for i in 0..1000 {
            let (x, y) = (i as f32 * 0.37 - 100.0, i as f32 * 0.11);
            let v = fbm(5, x, y, 4);
            assert!((0.0..=1.0).contains(&v));
            assert_eq!(v, fbm(5, x, y, 4));
        }
        let mut a = SimRng::new(3);
        let mut b = SimRng::new(3);
        assert_eq!(a.next_u64(), b.next_u64());
        let m: f32 = (0..20000).map(|_| a.normal()).sum::<f32>() / 20000.0;
        assert!(m.abs() < 0.05);
    }
}
