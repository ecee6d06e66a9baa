//! Smooth noise for the simulator's worlds (on [`crate::rng`]'s hashes).
//!
//! Everything random in a simulated world or scan is a pure function of the
//! seed and a few integers (frame, ray, object), so a run is reproducible
//! bit for bit whatever the thread count, and two visits to one place see
//! the same world.

use crate::rng::{hash, unit};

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
    }
}
