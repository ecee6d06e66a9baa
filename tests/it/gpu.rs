//! The GPU engine, executed: burn's wgpu backend on whatever adapter the
//! machine has. CI has no GPU; it installs Mesa's lavapipe (a conformant
//! Vulkan device on the CPU), so these run there, slowly but for real.
//! Each test is held to the reference its CPU twin in `uot.rs` or
//! `relocalize.rs` meets, at the tolerance of the f32 CPU engine.
//!
//! Run them alone with `cargo test --features wgpu --test it gpu::`.

use crate::common;
use crate::uot::{cases, far_from_balanced, rel_frobenius};

use burn::tensor::DType;
use common::server::{Server, kitti_bytes, pose_param};
use placemap::ground::{GroundConfig, GroundProbability};
use placemap::io::read_kitti_bin;
use placemap::relocalize::{Relocalizer, RelocalizerConfig};
use placemap::uot::{Engine, Iterations, Problem, UnbalancedSinkhorn, cpu_device};

/// The wgpu engine, or `None` (said) where this machine has no adapter;
/// under `CI=true` a missing adapter fails, as missing data does: CI
/// installs one, and a silent skip would hide that it stopped working.
fn wgpu() -> Option<Engine> {
    match Engine::named("wgpu") {
        Ok(e) => {
            eprintln!("wgpu: {}", e.describe());
            Some(e)
        }
        Err(e) if std::env::var("CI").is_ok_and(|v| v == "true" || v == "1") => {
            panic!("CI=true but the wgpu engine is not there: {e}")
        }
        Err(e) => {
            eprintln!("skipping: {e}");
            None
        }
    }
}

#[test]
fn the_adapter_is_named_and_the_engine_says_where_it_runs() {
    let Some(engine) = wgpu() else { return };
    let adapter = placemap::uot::wgpu_adapter().unwrap();
    assert!(!adapter.is_empty());
    assert_eq!(engine.name(), "wgpu");
    assert!(
        engine.describe().contains(&adapter),
        "{}",
        engine.describe()
    );
    // a server asked for it runs on it, with no fallback
    let choice = Engine::choose("wgpu").unwrap();
    assert!(choice.fallback.is_none(), "{choice:?}");
    assert_eq!(choice.engine.name(), "wgpu");
}

#[test]
fn reproduces_pot_in_f32_on_wgpu() {
    let Some(engine) = wgpu() else { return };
    let Some(cases) = cases() else { return };
    for (name, p, lam, rho, want) in &cases {
        let solver = UnbalancedSinkhorn {
            lambda: *lam,
            rho: *rho,
            iterations: Iterations::Tolerance {
                tol: 1e-6,
                max: 20_000,
            },
        };
        let (plans, it) = solver.solve(std::slice::from_ref(p), &engine).unwrap();
        let err = rel_frobenius(&plans[0], want);
        eprintln!("{name} wgpu f32: relative Frobenius error {err:.2e} after {it} iterations");
        // the f32 CPU engines' bound (`uot::reproduces_pot_in_f64_and_f32_on_both_engines`)
        assert!(err <= 1e-3, "{name}: relative error {err:e} after {it}");
    }
}

#[test]
fn a_padded_batch_on_wgpu_equals_separate_solves() {
    let Some(engine) = wgpu() else { return };
    let Some(cases) = cases() else { return };
    let solver = UnbalancedSinkhorn {
        lambda: 0.1,
        rho: 1.0,
        iterations: Iterations::Fixed(50),
    };
    let problems: Vec<Problem> = cases.iter().map(|c| c.1.clone()).collect();
    let (batched, _) = solver.solve(&problems, &engine).unwrap();
    let reference = Engine::Tensor(cpu_device(), DType::F64);
    for (k, p) in problems.iter().enumerate() {
        let (alone, _) = solver.solve(std::slice::from_ref(p), &engine).unwrap();
        let (exact, _) = solver.solve(std::slice::from_ref(p), &reference).unwrap();
        assert_eq!(batched[k].len(), p.n * p.m);
        // the padding changes nothing but the order of f32 sums
        let e = rel_frobenius(&batched[k], &alone[0]);
        assert!(e < 1e-5, "case {k}: batched against alone {e:e}");
        // and both are the f64 plan to f32 precision, as the fused batch is
        let e = rel_frobenius(&batched[k], &exact[0]);
        assert!(e < 1e-4, "case {k}: wgpu batch against f64 {e:e}");
    }
}

#[test]
fn far_from_balanced_masses_stay_finite_on_wgpu() {
    // the fused kernel's log-domain fallback case (`uot::the_fused_kernel_
    // falls_back_to_the_log_domain_and_still_agrees`): b sums to 1e-12 and
    // λ is small. The tensor engine iterates in the log domain throughout,
    // so on wgpu this holds its LSE and padding masks to the same answer
    let Some(engine) = wgpu() else { return };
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
        let reference = Engine::Tensor(cpu_device(), DType::F64);
        let (want, _) = solver.solve(std::slice::from_ref(&p), &reference).unwrap();
        let (got, _) = solver.solve(std::slice::from_ref(&p), &engine).unwrap();
        assert!(got[0].iter().all(|v| v.is_finite() && *v >= 0.0));
        let e = rel_frobenius(&got[0], &want[0]);
        assert!(e < 1e-3, "{iterations:?}: wgpu off by {e:e}");
    }
}

#[test]
fn a_real_pair_relocalizes_through_wgpu_as_on_the_cpu() {
    let Some(engine) = wgpu() else { return };
    let Some(data) = common::shared_data() else {
        return;
    };
    let read = |f: &str| read_kitti_bin(&data.join(format!("kitti/00/velodyne/{f}.bin"))).unwrap();
    let cpu = Relocalizer::new(RelocalizerConfig::default());
    let gpu = Relocalizer::new(RelocalizerConfig {
        engine,
        ..Default::default()
    });
    let mut g = GroundProbability::new(GroundConfig::default()).unwrap();
    // preparation is the CPU's in both: the same prepared scans
    let query = cpu.prepare(&read("000095"), &mut g).unwrap();
    let candidates: Vec<_> = ["000094", "000198", "000010"]
        .iter()
        .map(|f| cpu.prepare(&read(f), &mut g).unwrap())
        .collect();
    let refs: Vec<_> = candidates.iter().collect();
    let (want, _) = cpu.relocalize(&query, &refs).unwrap();
    let (got, timings) = gpu.relocalize(&query, &refs).unwrap();
    eprintln!("wgpu: UOT {:.1} ms", timings.uot_ms);
    assert_eq!(got.len(), want.len());
    assert_eq!(got[0].candidate, 0, "{got:?}");
    for (a, b) in got.iter().zip(&want) {
        assert_eq!(a.candidate, b.candidate);
        let d = a.pose.inverse() * b.pose;
        let (rot, t) = (d.rotation_angle_deg().to_radians(), d.translation().norm());
        eprintln!(
            "candidate {}: {rot:.2e} rad, {t:.2e} m and confidence {:.2e} from the CPU's",
            a.candidate,
            (a.confidence - b.confidence).abs()
        );
        assert!(
            rot < 1e-4 && t < 1e-4,
            "candidate {}: wgpu's pose is {rot:e} rad, {t:e} m from the CPU's",
            a.candidate
        );
        assert!(
            (a.confidence - b.confidence).abs() < 1e-4,
            "candidate {}: confidence {} on wgpu, {} on the CPU",
            a.candidate,
            a.confidence,
            b.confidence
        );
    }
}

/// Real KITTI 00 scans 94, 198 and 10 as a map, over REST.
fn real_map(server: &Server, data: &std::path::Path) {
    let t = common::kitti_lidar_poses(data, "00");
    let made = server.http(
        "POST",
        "/v1/maps",
        Some("application/json"),
        br#"{"name": "real", "sensor": "hdl64"}"#,
    );
    assert_eq!(made.status, 201, "{}", String::from_utf8_lossy(&made.body));
    let s = server
        .http("POST", "/v1/maps/real/sessions", None, b"")
        .json()
        .unwrap()["session"]
        .as_u64()
        .unwrap();
    for i in [94, 198, 10] {
        let cloud = read_kitti_bin(&data.join(format!("kitti/00/velodyne/{i:06}.bin"))).unwrap();
        let path = format!(
            "/v1/maps/real/sessions/{s}/keyframes?pose={}&time={i}",
            pose_param(&t.poses[i])
        );
        let r = server.post_scan(&path, &kitti_bytes(&cloud));
        assert_eq!(r.status, 201, "{}", String::from_utf8_lossy(&r.body));
    }
    let done = server.http(
        "POST",
        &format!("/v1/maps/real/sessions/{s}/complete"),
        None,
        b"",
    );
    assert_eq!(done.status, 200);
}

/// `/readyz`'s text, and the relocalization of scan 95 (pose, confidence).
fn ready_and_relocalize(server: &Server, query: &[u8]) -> (String, Vec<f64>, f64) {
    let ready = String::from_utf8(server.http("GET", "/readyz", None, b"").body).unwrap();
    let r = server.post_scan("/v1/maps/real/relocalize?k=3", query);
    assert_eq!(r.status, 200, "{}", String::from_utf8_lossy(&r.body));
    let r = r.json().unwrap();
    let pose = serde_json::from_value(r["pose"].clone()).unwrap();
    (ready, pose, r["confidence"].as_f64().unwrap())
}

#[test]
fn serve_engine_wgpu_answers_as_the_cpu_and_falls_back_when_no_adapter_is_found() {
    let Some(data) = common::shared_data() else {
        return;
    };
    if wgpu().is_none() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let query = kitti_bytes(&read_kitti_bin(&data.join("kitti/00/velodyne/000095.bin")).unwrap());
    let server = Server::start(dir.path(), &[]);
    real_map(&server, &data);
    let (ready, cpu_pose, cpu_conf) = ready_and_relocalize(&server, &query);
    assert!(ready.contains("UOT on cpu (fused kernel)"), "{ready}");
    server.stop();

    // the same store, the server on wgpu: every batch through the device
    let server = Server::start(dir.path(), &[("PLACEMAP_ENGINE", "wgpu")]);
    let (ready, pose, conf) = ready_and_relocalize(&server, &query);
    assert!(ready.contains("UOT on wgpu"), "{ready}");
    assert!(!ready.contains("fallback"), "{ready}");
    assert_eq!(
        server.metric(r#"placemap_uot_engine{asked="wgpu",runs="wgpu"}"#),
        1.0
    );
    let truth = common::kitti_lidar_poses(&data, "00").poses[95];
    let (rot, t) = common::pose_error(&pose, &truth);
    assert!(rot < 1.0 && t < 0.3, "off by {rot:.3}°, {t:.3} m");
    let cpu_answer = placemap::Pose::from_kitti(&cpu_pose.as_slice().try_into().unwrap());
    let (rot, t) = common::pose_error(&pose, &cpu_answer);
    eprintln!(
        "serve --engine wgpu: {:.2e} rad, {t:.2e} m and confidence {:.2e} from the CPU's",
        rot.to_radians(),
        (conf - cpu_conf).abs()
    );
    assert!(
        rot.to_radians() < 1e-4 && t < 1e-4,
        "wgpu's answer is {rot:e}°, {t:e} m from the CPU's"
    );
    assert!(
        (conf - cpu_conf).abs() < 1e-4,
        "confidence {conf} against {cpu_conf}"
    );
    server.stop();

    // asked for a discrete GPU this machine lacks: the CPU, said so
    if placemap::uot::wgpu_adapter().is_ok_and(|a| a.contains("DiscreteGpu")) {
        eprintln!("this machine has a discrete GPU: the fallback is not tried");
        return;
    }
    let server = Server::start(
        dir.path(),
        &[
            ("PLACEMAP_ENGINE", "wgpu"),
            ("CUBECL_WGPU_DEFAULT_DEVICE", "DiscreteGpu(0)"),
        ],
    );
    let (ready, pose, conf) = ready_and_relocalize(&server, &query);
    assert!(
        ready.contains("UOT on cpu (fused kernel), the CPU fallback: wgpu was asked for"),
        "{ready}"
    );
    assert_eq!(
        server.metric(r#"placemap_uot_engine{asked="wgpu",runs="cpu"}"#),
        1.0
    );
    // the CPU's answer again, up to the order of its threads' sums
    let (rot, t) = common::pose_error(&pose, &cpu_answer);
    assert!(rot < 1e-6 && t < 1e-6, "{rot:e}°, {t:e} m from the CPU's");
    assert!((conf - cpu_conf).abs() < 1e-9, "{conf} against {cpu_conf}");
    server.stop();

    // a name no build knows is refused at start, not run on the CPU
    let said = common::server::serve_refuses(dir.path(), &[("PLACEMAP_ENGINE", "tpu")]);
    assert!(said.contains("engine \"tpu\""), "{said}");
}

#[test]
fn a_batch_larger_than_a_device_buffer_is_solved_in_groups_as_one() {
    // 5 problems of up to 256 × 256 under a bound of two problems' plans:
    // three device calls, the last of one problem, each padded to the
    // batch's largest pair. (It was 33 of 1024 × 1024 against the real
    // DEVICE_BATCH_BYTES, 32 s on lavapipe, the same grouping.)
    let Some(engine) = wgpu() else { return };
    let (n, d) = (256, 8);
    let sizes = [(256, 256), (200, 256), (256, 180), (131, 97), (256, 256)];
    let bound = 2 * n * n * 4;
    let mut rng = placemap::rng::Rng::new(5);
    let mut unit = |rows: usize| {
        let mut f: Vec<f32> = (0..rows * d).map(|_| rng.range(-1.0, 1.0)).collect();
        for row in f.chunks_mut(d) {
            let norm = row.iter().map(|v| v * v).sum::<f32>().sqrt();
            row.iter_mut().for_each(|v| *v /= norm);
        }
        f
    };
    let sets: Vec<(Vec<f32>, Vec<f32>)> = sizes.iter().map(|&(a, b)| (unit(a), unit(b))).collect();
    let pairs: Vec<(&[f32], &[f32])> = sets.iter().map(|(a, b)| (&a[..], &b[..])).collect();
    let solver = UnbalancedSinkhorn {
        lambda: 0.05,
        rho: 1.0,
        iterations: Iterations::Fixed(5),
    };
    let sum = |row: &[f32], m: usize| row[..m].iter().map(|&v| v as f64).sum::<f64>();
    let want = solver.cosine_plans(&Engine::Cpu, &pairs, d, sum).unwrap();
    let whole = solver.cosine_plans(&engine, &pairs, d, sum).unwrap();
    let grouped = solver
        .cosine_plans_in_groups(&engine, &pairs, d, sum, bound)
        .unwrap();
    assert_eq!(grouped.len(), sizes.len());
    for (k, ((g, w), one)) in grouped.iter().zip(&want).zip(&whole).enumerate() {
        assert_eq!(g.len(), sizes[k].0);
        let e = rel_frobenius(g, w);
        assert!(e < 1e-4, "problem {k}: row masses off the CPU's by {e:e}");
        let e = rel_frobenius(g, one);
        assert!(e < 1e-6, "problem {k}: off the one call's by {e:e}");
    }
}
