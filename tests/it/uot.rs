//! The UOT solver reproduces POT's plans (`../shared/fixtures`).

use crate::common;

use burn::tensor::DType;
use placemap::uot::{Engine, Iterations, Problem, UnbalancedSinkhorn, cpu_device};

/// (name, problem, λ, ρ, POT's plan)
pub(crate) type Case = (String, Problem, f64, f64, Vec<f64>);

pub(crate) fn cases() -> Option<Vec<Case>> {
    let data = common::shared_data()?;
    let path = data.join("../fixtures/uot_pot_reference.json");
    let v: serde_json::Value = serde_json::from_slice(&std::fs::read(path).unwrap()).unwrap();
    let nums = |x: &serde_json::Value| {
        x.as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_f64().unwrap())
            .collect::<Vec<_>>()
    };
    Some(
        v["cases"]
            .as_array()
            .unwrap()
            .iter()
            .map(|c| {
                let (n, m) = (
                    c["n"].as_u64().unwrap() as usize,
                    c["m"].as_u64().unwrap() as usize,
                );
                let p = Problem {
                    n,
                    m,
                    cost: nums(&c["cost"]),
                    a: Some(nums(&c["a"])),
                    b: Some(nums(&c["b"])),
                };
                (
                    c["name"].as_str().unwrap().to_string(),
                    p,
                    c["lam"].as_f64().unwrap(),
                    c["rho"].as_f64().unwrap(),
                    nums(&c["plan"]),
                )
            })
            .collect(),
    )
}

pub(crate) fn rel_frobenius(a: &[f64], b: &[f64]) -> f64 {
    let num: f64 = a.iter().zip(b).map(|(x, y)| (x - y).powi(2)).sum();
    let den: f64 = b.iter().map(|y| y * y).sum();
    (num / den).sqrt()
}

#[test]
fn reproduces_pot_in_f64_and_f32_on_both_engines() {
    let Some(cases) = cases() else { return };
    assert_eq!(cases.len(), 6);
    let engines = [
        (
            "burn f64",
            Engine::Tensor(cpu_device(), DType::F64),
            1e-6,
            1e-13,
        ),
        (
            "burn f32",
            Engine::Tensor(cpu_device(), DType::F32),
            1e-3,
            1e-6,
        ),
        ("fused f32", Engine::Cpu, 1e-3, 1e-6),
    ];
    for (engine_name, engine, limit, tol) in engines {
        for (name, p, lam, rho, want) in &cases {
            let solver = UnbalancedSinkhorn {
                lambda: *lam,
                rho: *rho,
                iterations: Iterations::Tolerance { tol, max: 20_000 },
            };
            let (plans, it) = solver.solve(std::slice::from_ref(p), &engine).unwrap();
            let err = rel_frobenius(&plans[0], want);
            eprintln!(
                "{name} {engine_name}: relative Frobenius error {err:.2e} after {it} iterations"
            );
            assert!(
                err <= limit,
                "{name} {engine_name}: relative error {err:e} after {it} iterations"
            );
        }
    }
}

#[test]
fn one_padded_batch_equals_separate_solves() {
    let Some(cases) = cases() else { return };
    let engine = Engine::Tensor(cpu_device(), DType::F64);
    // the same λ, ρ for all, so one batch can hold every case
    let solver = UnbalancedSinkhorn {
        lambda: 0.1,
        rho: 1.0,
        iterations: Iterations::Fixed(50),
    };
    let problems: Vec<Problem> = cases.iter().map(|c| c.1.clone()).collect();
    let (batched, _) = solver.solve(&problems, &engine).unwrap();
    let (fused, _) = solver.solve(&problems, &Engine::Cpu).unwrap();
    for (k, p) in problems.iter().enumerate() {
        let (alone, _) = solver.solve(std::slice::from_ref(p), &engine).unwrap();
        assert_eq!(batched[k].len(), p.n * p.m);
        assert!(rel_frobenius(&batched[k], &alone[0]) < 1e-12, "case {k}");
        // the fused kernel's padded batch matches too, to f32 precision
        let e = rel_frobenius(&fused[k], &alone[0]);
        assert!(e < 1e-4, "case {k}: fused batch off by {e:e}");
    }
}

#[test]
fn the_fused_kernel_matches_burn_on_a_large_sharp_batch() {
    // relocalizer-like: cosine-range costs, small λ, unequal sizes
    let solver = UnbalancedSinkhorn {
        lambda: 0.01,
        rho: 1.0,
        iterations: Iterations::Fixed(5),
    };
    let mut seed = 12345u64;
    let mut rnd = move || {
        seed = seed
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (seed >> 40) as f64 / (1u64 << 24) as f64
    };
    let problems: Vec<Problem> = [(300, 257), (300, 300), (300, 64)]
        .iter()
        .map(|&(n, m)| Problem {
            n,
            m,
            cost: (0..n * m).map(|_| 2.0 * rnd()).collect(),
            a: None,
            b: None,
        })
        .collect();
    let (want, _) = solver
        .solve(&problems, &Engine::Tensor(cpu_device(), DType::F64))
        .unwrap();
    let (got, it) = solver.solve(&problems, &Engine::Cpu).unwrap();
    assert_eq!(it, 5);
    for k in 0..problems.len() {
        let e = rel_frobenius(&got[k], &want[k]);
        assert!(e < 1e-3, "problem {k}: fused off by {e:e}");
    }
}

#[test]
fn bad_problems_are_refused() {
    let engine = Engine::Tensor(cpu_device(), DType::F32);
    let s = UnbalancedSinkhorn::default();
    let p = Problem {
        n: 2,
        m: 2,
        cost: vec![0.0; 3],
        a: None,
        b: None,
    };
    assert!(s.solve(std::slice::from_ref(&p), &engine).is_err());
    assert!(s.solve(&[p], &Engine::Cpu).is_err());
    let bad = UnbalancedSinkhorn { lambda: 0.0, ..s };
    let p = Problem {
        n: 1,
        m: 1,
        cost: vec![0.0],
        a: None,
        b: None,
    };
    assert!(bad.solve(std::slice::from_ref(&p), &engine).is_err());
    assert!(bad.solve(&[p], &Engine::Cpu).is_err());
}

/// Masses far from balanced (a sums to 1, b to 1e-12), costs in [0, 1):
/// with a small λ, the fused kernel's log-domain case, and the wgpu
/// engine's (`gpu.rs`).
pub(crate) fn far_from_balanced() -> Problem {
    let (n, m) = (40, 30);
    let mut seed = 99u64;
    let mut rnd = move || {
        seed = seed
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (seed >> 40) as f64 / (1u64 << 24) as f64
    };
    Problem {
        n,
        m,
        cost: (0..n * m).map(|_| rnd()).collect(),
        a: None,
        b: Some(vec![1e-12 / m as f64; m]),
    }
}

#[test]
fn the_fused_kernel_falls_back_to_the_log_domain_and_still_agrees() {
    // masses far from balanced (a sums to 1, b to 1e-12) and a small λ:
    // the scaling factors must move by e^±30 and more, so the fused kernel
    // drops those steps and iterates in the log domain instead
    let p = far_from_balanced();
    for iterations in [
        Iterations::Fixed(8),
        Iterations::Tolerance {
            tol: 1e-6,
            max: 5000,
        },
    ] {
        let solver = UnbalancedSinkhorn {
            lambda: 0.02,
            rho: 0.5,
            iterations,
        };
        let (want, _) = solver
            .solve(
                std::slice::from_ref(&p),
                &Engine::Tensor(cpu_device(), DType::F64),
            )
            .unwrap();
        let (got, _) = solver
            .solve(std::slice::from_ref(&p), &Engine::Cpu)
            .unwrap();
        let e = rel_frobenius(&got[0], &want[0]);
        assert!(e < 1e-3, "{iterations:?}: fused off by {e:e}");
        assert!(got[0].iter().all(|v| v.is_finite() && *v >= 0.0));
    }
}
