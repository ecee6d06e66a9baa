//! Small numerical helpers shared by the pipeline stages.

/// atan2 to within 2e-6 rad: enough to bin sectors, several times cheaper
/// than libm's. Written with selects, not branches, so that loops over it
/// vectorise (FPFH's pair features are most of its calls).
#[inline(always)]
pub fn fast_atan2(y: f32, x: f32) -> f32 {
    use std::f32::consts::{FRAC_PI_2, PI};
    let (ax, ay) = (x.abs(), y.abs());
    let (lo, hi) = (ax.min(ay), ax.max(ay));
    // 0 / 0 (both zero) gives 0, as atan2(0, 0) is taken to be
    let a = if hi > 0.0 { lo / hi } else { 0.0 };
    let s = a * a;
    // minimax polynomial for atan on [0, 1], max error 1.7e-6 rad
    let mut r = a
        * (0.999_977_26
            + s * (-0.332_623_47
                + s * (0.193_543_46
                    + s * (-0.116_432_87 + s * (0.052_653_32 + s * -0.011_721_2)))));
    r = if ay > ax { FRAC_PI_2 - r } else { r };
    r = if x < 0.0 { PI - r } else { r };
    if y < 0.0 { -r } else { r }
}

/// e^x to a relative 3e-7 on [−86, 88], without a libm call, so loops over
/// it vectorise: Cody–Waite reduction to r ∈ [−ln2/2, ln2/2], a degree-6
/// Taylor polynomial, and 2ⁿ built in the exponent bits. Outside, x is
/// clamped: below −86 it returns e⁻⁸⁶ ≈ 4e-38, never a denormal, which
/// would cost a hundred cycles in every later multiply (the transport
/// kernel only adds such values to sums of order one).
#[inline(always)]
pub fn fast_exp(x: f32) -> f32 {
    const LOG2_E: f32 = std::f32::consts::LOG2_E;
    const LN2_HI: f32 = 0.693_145_75;
    const LN2_LO: f32 = 1.428_606_8e-6;
    // 1.5 · 2²³: adding it rounds to an integer held in the low mantissa bits
    const MAGIC: f32 = 12_582_912.0;
    let x = x.clamp(-86.0, 88.0);
    let t = x * LOG2_E + MAGIC;
    let n = t - MAGIC;
    let r = x - n * LN2_HI - n * LN2_LO;
    let p = 1.0
        + r * (1.0
            + r * (0.5
                + r * (1.0 / 6.0 + r * (1.0 / 24.0 + r * (1.0 / 120.0 + r * (1.0 / 720.0))))));
    // the low bits of t hold n (two's complement); shift it into the exponent
    let e = t.to_bits().wrapping_sub(MAGIC.to_bits()).wrapping_add(127) << 23;
    p * f32::from_bits(e)
}

/// Runs `f` in a function compiled for AVX2 and FMA when this CPU has them,
/// and as is otherwise. The release build targets baseline x86-64 (SSE2)
/// so it runs anywhere; the hot loops (`f` inlines into the wrapper) still
/// get 8-wide vectors, and `floor` becomes one instruction.
#[inline(always)]
pub fn with_avx2<R>(f: impl FnOnce() -> R) -> R {
    #[cfg(target_arch = "x86_64")]
    {
        #[target_feature(enable = "avx2,fma")]
        fn run<R>(f: impl FnOnce() -> R) -> R {
            f()
        }
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
        {
            // SAFETY: the CPU has both features, checked just above
            return unsafe { run(f) };
        }
    }
    f()
}

/// An angle (radians) brought into [0, τ], the value `rem_euclid(τ)`
/// gives, without its `fmodf` when the angle is within two turns below
/// [0, τ) (an `atan2`'s, less a seam): `fmodf` is a software loop here, and it
/// was most of the time a query's sensor inference spent on each point.
#[inline]
pub fn wrap_turn(a: f32) -> f32 {
    let t = std::f32::consts::TAU;
    if (0.0..t).contains(&a) {
        a
    } else if (-t..0.0).contains(&a) {
        a + t
    } else if (-2.0 * t..-t).contains(&a) {
        // fmodf's first step, a + τ, is exact here (Sterbenz)
        (a + t) + t
    } else {
        a.rem_euclid(t)
    }
}

/// An angle (radians) brought into (−π, π].
pub fn wrap_angle(a: f32) -> f32 {
    let t = std::f32::consts::TAU;
    let mut a = wrap_turn(a);
    if a > std::f32::consts::PI {
        a -= t;
    }
    a
}

/// An angle in degrees brought into [−180, 180).
pub fn wrap_deg(a: f64) -> f64 {
    (a + 540.0).rem_euclid(360.0) - 180.0
}

#[cfg(test)]
mod tests {
    #[test]
    fn fast_atan2_is_close() {
        for i in 0..10_000 {
            let a = i as f32 * 0.000_7 - 3.5;
            let (y, x) = (
                a.sin() * (1.0 + i as f32 * 1e-3),
                a.cos() * (1.0 + i as f32 * 1e-3),
            );
            let e = (super::fast_atan2(y, x) - y.atan2(x)).abs();
            assert!(e < 4e-6, "{a}: {e}");
        }
        assert_eq!(super::fast_atan2(0.0, 0.0), 0.0);
        assert!((super::fast_atan2(0.0, -1.0) - std::f32::consts::PI).abs() < 1e-6);
    }

    #[test]
    fn wrap_turn_is_rem_euclid() {
        let t = std::f32::consts::TAU;
        let edges = [0.0, t, -t, 2.0 * t, -2.0 * t, 3.0 * t, -3.0 * t];
        let near = edges.iter().flat_map(|&e| {
            let (up, down) = (e.next_up(), e.next_down());
            [e, up, down, e + 1e-7, e - 1e-7]
        });
        let grid = (-40_000..=40_000).map(|i| i as f32 * 0.000_47);
        for a in near
            .chain(grid)
            .chain([1e9, -1e9, f32::MIN_POSITIVE, -f32::MIN_POSITIVE])
        {
            let (got, want) = (super::wrap_turn(a), a.rem_euclid(t));
            // the same value; -0.0 for +0.0 is the only difference allowed
            assert!(got == want, "{a}: {got} vs {want}");
        }
        assert!(super::wrap_turn(f32::NAN).is_nan());
    }

    #[test]
    fn fast_exp_is_close() {
        for i in -98_850..=100_000 {
            let x = i as f32 * 0.000_87;
            let (got, want) = (super::fast_exp(x), x.exp());
            assert!(((got - want) / want).abs() < 4e-7, "{x}: {got} vs {want}");
        }
        assert!(super::fast_exp(-1e20) < 5e-38 && super::fast_exp(-1e20).is_normal());
        assert_eq!(super::fast_exp(0.0), 1.0);
        assert!(super::fast_exp(1e20).is_finite());
    }

    #[test]
    fn with_avx2_runs_the_closure() {
        let v: Vec<f32> = (0..1000).map(|i| i as f32).collect();
        assert_eq!(super::with_avx2(|| v.iter().sum::<f32>()), 499_500.0);
    }
}
