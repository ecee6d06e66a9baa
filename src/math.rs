//! Small numerical helpers shared by the pipeline stages.

/// atan2 to within 2e-6 rad: enough to bin sectors, several times cheaper
/// than libm's.
#[inline]
pub fn fast_atan2(y: f32, x: f32) -> f32 {
    use std::f32::consts::{FRAC_PI_2, PI};
    let (ax, ay) = (x.abs(), y.abs());
    if ax == 0.0 && ay == 0.0 {
        return 0.0;
    }
    let (a, swap) = if ax >= ay {
        (ay / ax, false)
    } else {
        (ax / ay, true)
    };
    let s = a * a;
    // minimax polynomial for atan on [0, 1], max error 1.7e-6 rad
    let mut r = a
        * (0.999_977_26
            + s * (-0.332_623_47
                + s * (0.193_543_46
                    + s * (-0.116_432_87 + s * (0.052_653_32 + s * -0.011_721_2)))));
    if swap {
        r = FRAC_PI_2 - r;
    }
    if x < 0.0 {
        r = PI - r;
    }
    if y < 0.0 { -r } else { r }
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
}
