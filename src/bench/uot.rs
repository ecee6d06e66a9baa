//! `bench uot`: the transport solver's engines against the memory
//! bandwidth floor.

use serde_json::json;

use crate::error::Result;
use crate::report::print_json;

/// Memory read bandwidth (GB/s), best of three streams over 256 MiB on
/// every thread, summed in lanes so the adds are not the limit: the floor
/// the UOT table compares against.
fn read_bandwidth_gbps() -> f64 {
    use rayon::prelude::*;
    let buf = vec![1.0f32; 64 << 20];
    let mut best = 0.0f64;
    for _ in 0..3 {
        let t = std::time::Instant::now();
        let s: f32 = buf
            .par_chunks(1 << 16)
            .map(|c| {
                let mut l = [0.0f32; 8];
                for x in c.chunks_exact(8) {
                    for k in 0..8 {
                        l[k] += x[k];
                    }
                }
                l.iter().sum::<f32>()
            })
            .sum();
        std::hint::black_box(s);
        best = best.max(buf.len() as f64 * 4.0 / t.elapsed().as_secs_f64() / 1e9);
    }
    best
}

pub fn bench_uot(
    batch: &[usize],
    size: &[usize],
    iterations: usize,
    repeat: usize,
    max_gib: f64,
    engines: &[String],
    as_json: bool,
) -> Result<()> {
    use crate::uot::{Engine, Iterations, UnbalancedSinkhorn};
    use burn::tensor::{Tensor, TensorData};
    let engines: Vec<(String, Engine)> = engines
        .iter()
        .map(|n| Engine::named(n).map(|e| (n.clone(), e)))
        .collect::<Result<_>>()?;
    let bw = read_bandwidth_gbps();
    let solver = UnbalancedSinkhorn {
        lambda: 0.05,
        rho: 1.0,
        iterations: Iterations::Fixed(iterations),
    };
    let mut rows = Vec::new();
    for &b in batch {
        for &n in size {
            let elems = (b * n * n) as f64;
            // burn: cost, its negation and about three temporaries live at
            // once; the fused kernel: the cost alone
            for (name, engine) in &engines {
                let copies = if matches!(engine, Engine::Cpu) {
                    2.0
                } else {
                    5.0
                };
                let gib = elems * 4.0 * copies / (1u64 << 30) as f64;
                if gib > max_gib {
                    rows.push(json!({"engine": name, "batch": b, "n": n, "skipped": format!("working set {gib:.1} GiB > {max_gib} GiB")}));
                    continue;
                }
                let mut rng = crate::rng::Rng::new(7);
                let cost: Vec<f32> = (0..b * n * n).map(|_| rng.range(0.0, 2.0)).collect();
                let la = vec![-(n as f32).ln(); b * n];
                let mut times = Vec::new();
                for _ in 0..repeat.max(1) {
                    let sec = match engine {
                        Engine::Cpu => {
                            let mut x = cost.clone();
                            let t = std::time::Instant::now();
                            solver.solve_cpu(&mut x, (b, n, n), &la, &la)?;
                            std::hint::black_box(x.iter().step_by(4096).sum::<f32>());
                            t.elapsed().as_secs_f64()
                        }
                        Engine::Tensor(dev, dtype) => {
                            let opts = (dev, *dtype);
                            let k = Tensor::<3>::from_data(
                                TensorData::new(cost.clone(), [b, n, n]),
                                opts,
                            );
                            let a = Tensor::<3>::from_data(
                                TensorData::new(la.clone(), [b, n, 1]),
                                opts,
                            );
                            let bb = Tensor::<3>::from_data(
                                TensorData::new(la.clone(), [b, 1, n]),
                                opts,
                            );
                            let t = std::time::Instant::now();
                            let (plan, _) = solver.solve_tensors(k, a, bb);
                            std::hint::black_box(
                                plan.sum().try_into_scalar::<f64>().unwrap_or(0.0),
                            );
                            t.elapsed().as_secs_f64()
                        }
                    };
                    times.push(sec);
                }
                times.sort_by(f64::total_cmp);
                let sec = times[times.len() / 2];
                // per element and iteration: two log-sum-exps of ~5 flops and an exp each
                let flops = elems * iterations as f64 * 12.0 + elems * 3.0;
                // the least traffic: K read twice an iteration, the plan written once
                let floor_bytes = elems * 4.0 * (2.0 * iterations as f64 + 1.0);
                rows.push(json!({
                    "engine": name, "batch": b, "n": n, "ms": sec * 1e3,
                    "gflops": flops / sec / 1e9,
                    "gbps_at_floor_traffic": floor_bytes / sec / 1e9,
                    "floor_ms": floor_bytes / (bw * 1e9) * 1e3,
                }));
            }
        }
    }
    let runs: Vec<_> = engines
        .iter()
        .map(|(name, e)| json!({"engine": name, "runs": e.describe()}))
        .collect();
    if as_json {
        print_json(
            &json!({"iterations": iterations, "bandwidth_gbps": bw, "engines": runs, "rows": rows}),
        );
        return Ok(());
    }
    println!("UOT, {iterations} iterations, f32; streaming bandwidth {bw:.1} GB/s");
    for (name, e) in &engines {
        println!("engine {name}: {}", e.describe());
    }
    println!("| engine | B | N = M | ms | GFLOP/s | GB/s (floor traffic) | floor ms | × floor |");
    println!("|---|---|---|---|---|---|---|---|");
    for r in &rows {
        let name = r["engine"].as_str().unwrap_or_default();
        if let Some(s) = r.get("skipped") {
            println!(
                "| {name} | {} | {} | skipped: {} | | | | |",
                r["batch"],
                r["n"],
                s.as_str().unwrap_or_default()
            );
            continue;
        }
        let (ms, floor) = (
            r["ms"].as_f64().unwrap_or(0.0),
            r["floor_ms"].as_f64().unwrap_or(1.0),
        );
        println!(
            "| {name} | {} | {} | {:.1} | {:.2} | {:.2} | {:.1} | {:.1} |",
            r["batch"],
            r["n"],
            ms,
            r["gflops"].as_f64().unwrap_or(0.0),
            r["gbps_at_floor_traffic"].as_f64().unwrap_or(0.0),
            floor,
            ms / floor
        );
    }
    Ok(())
}
