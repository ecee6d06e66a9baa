//! Entropic unbalanced optimal transport, batched, in the log domain, on
//! burn tensors.
//!
//! The problem (NFC, after LCDNet):
//!
//! `argmin_{Z ≥ 0} Σ K∘Z + λ Σ Z(log Z − 1) + ρ (KL(Z1 | a) + KL(Zᵀ1 | b))`
//!
//! solved by Sinkhorn–Knopp scaling, written on the dual potentials
//! f = λ log u and g = λ log v so that small λ does not underflow:
//!
//! `f ← τ (λ log a − λ LSE_j((g_j − K_ij) / λ))`,
//! `g ← τ (λ log b − λ LSE_i((f_i − K_ij) / λ))`, τ = ρ / (ρ + λ),
//! and `Z = exp((f_i + g_j − K_ij) / λ)`.
//!
//! One call solves B problems at once ([B, N, M] tensors): the candidates of
//! one query, and the queries batched by the server. Problems of unequal
//! size are padded, and the padding is masked out by giving it zero mass.
//! Two engines run the same iteration ([`Engine`], chosen in [`engine`]): burn tensors, on any
//! device chosen at run time (burn's pure-Rust CPU backend, flex, or a GPU
//! through the `wgpu` feature), and a fused CPU kernel ([`fused`]) that
//! does in one pass what burn does in ten, the default on a CPU.

mod engine;
mod fused;
mod scratch;

use burn::tensor::{Tensor, TensorData};

pub use engine::{Engine, EngineChoice, cpu_device, wgpu_adapter};

use crate::error::{Error, Result};

/// Which correspondence weights multiply the plan, C′ = W ∘ C (the
/// paper's ablation). Here, below both the relocalizer that applies W
/// and the training that learns under it, so neither reaches up to the
/// other for it.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize, clap::ValueEnum,
)]
#[serde(rename_all = "lowercase")]
pub enum Weighting {
    /// LCDNet: the plan as it is.
    Uniform,
    /// Ground probability only.
    Ground,
    /// Ground plus geometric consistency, re-estimated EM style.
    Nfc,
}

/// How long to iterate.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Iterations {
    /// A fixed count, as LCDNet trains and runs (5).
    Fixed(usize),
    /// Until the potentials move less than `tol` (in units of λ), at most `max`.
    Tolerance { tol: f64, max: usize },
}

/// The solver's parameters.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct UnbalancedSinkhorn {
    /// Entropic regularisation λ (LCDNet: 0.03 + e^θ).
    pub lambda: f64,
    /// Marginal relaxation ρ.
    pub rho: f64,
    pub iterations: Iterations,
}

/// One transport problem, row-major.
#[derive(Debug, Clone, PartialEq)]
pub struct Problem {
    pub n: usize,
    pub m: usize,
    /// n × m costs.
    pub cost: Vec<f64>,
    /// Source masses (n); `None` for uniform 1/n.
    pub a: Option<Vec<f64>>,
    /// Target masses (m); `None` for uniform 1/m.
    pub b: Option<Vec<f64>>,
}

/// The largest [B, N, M] tensor a device call of [`UnbalancedSinkhorn::cosine_plans`]
/// makes (bytes): larger batches are solved in groups. 128 MiB is 32
/// problems of 1024², what `bench uot --batch 32` ran on lavapipe.
pub const DEVICE_BATCH_BYTES: usize = 128 << 20;

/// Log-mass of padding: zero mass without infinities (which would make NaN).
pub const NO_MASS: f64 = -1e20;

/// log-sum-exp over `dim`, keeping it (max + exp + sum + log: burn has no
/// public logsumexp).
fn lse(x: Tensor<3>, dim: usize) -> Tensor<3> {
    let m = x.clone().max_dim(dim);
    m.clone() + (x - m).exp().sum_dim(dim).log()
}

impl Default for UnbalancedSinkhorn {
    fn default() -> Self {
        UnbalancedSinkhorn {
            lambda: 0.03 + (-2.0f64).exp(),
            rho: 1.0,
            iterations: Iterations::Fixed(5),
        }
    }
}

impl UnbalancedSinkhorn {
    /// Solves a batch given as tensors: `cost` [B, N, M], `log_a` [B, N, 1],
    /// `log_b` [B, 1, M] (padding at `NO_MASS`). Returns the plans [B, N, M]
    /// and the iterations run.
    pub fn solve_tensors(
        &self,
        cost: Tensor<3>,
        log_a: Tensor<3>,
        log_b: Tensor<3>,
    ) -> (Tensor<3>, usize) {
        let (lam, tau) = (self.lambda, self.rho / (self.rho + self.lambda));
        let [bsz, _, m] = cost.dims();
        let neg_k = cost.neg().div_scalar(lam);
        let la = log_a.mul_scalar(lam);
        // g starts at 0, but padding starts (and stays) at no mass, so that a
        // padded problem runs exactly as it would alone
        let padding = log_b.clone().lower_elem(NO_MASS / 2.0);
        let lb = log_b.mul_scalar(lam);
        let mut g = Tensor::<3>::zeros([bsz, 1, m], (&neg_k.device(), neg_k.dtype()))
            .mask_fill(padding, NO_MASS * lam);
        let mut f;
        let (max, tol) = match self.iterations {
            Iterations::Fixed(k) => (k, None),
            Iterations::Tolerance { tol, max } => (max, Some(tol)),
        };
        let mut it = 0;
        loop {
            it += 1;
            f = (la.clone() - lse(neg_k.clone() + g.clone().div_scalar(lam), 2).mul_scalar(lam))
                .mul_scalar(tau);
            let g_new = (lb.clone()
                - lse(neg_k.clone() + f.clone().div_scalar(lam), 1).mul_scalar(lam))
            .mul_scalar(tau);
            let check = tol.is_some() && (it % 10 == 0 || it == max);
            let moved = if check {
                let d = (g_new.clone() - g.clone())
                    .abs()
                    .max()
                    .try_into_scalar::<f64>()
                    .unwrap_or(f64::INFINITY);
                Some(d / lam)
            } else {
                None
            };
            g = g_new;
            if it >= max || moved.zip(tol).is_some_and(|(d, t)| d < t) {
                break;
            }
        }
        let plan = (neg_k + f.div_scalar(lam) + g.div_scalar(lam)).exp();
        (plan, it)
    }

    /// Solves problems of any sizes in one batched call, padding to the
    /// largest; returns each plan (row-major n × m) and the iterations run.
    pub fn solve(&self, problems: &[Problem], engine: &Engine) -> Result<(Vec<Vec<f64>>, usize)> {
        if problems.is_empty() {
            return Ok((Vec::new(), 0));
        }
        self.check()?;
        let (cost, la, lb, (bsz, nmax, mmax)) = pad(problems)?;
        let (data, it) = match engine {
            Engine::Cpu => {
                let mut x: Vec<f32> = cost.iter().map(|&v| v as f32).collect();
                let f32s = |v: &[f64]| v.iter().map(|&x| x as f32).collect::<Vec<f32>>();
                let it = self.solve_cpu(&mut x, (bsz, nmax, mmax), &f32s(&la), &f32s(&lb))?;
                (x.into_iter().map(f64::from).collect::<Vec<f64>>(), it)
            }
            Engine::Tensor(device, dtype) => {
                let t = |v: Vec<f64>, shape: [usize; 3]| {
                    Tensor::<3>::from_data(TensorData::new(v, shape), (device, *dtype))
                };
                let (plan, it) = self.solve_tensors(
                    t(cost, [bsz, nmax, mmax]),
                    t(la, [bsz, nmax, 1]),
                    t(lb, [bsz, 1, mmax]),
                );
                let data = plan
                    .try_into_data()
                    .map_err(|e| Error::Internal(format!("reading the plan back: {e:?}")))?
                    .try_into_vec_as::<f64>()
                    .map_err(|e| Error::Internal(format!("reading the plan back: {e:?}")))?;
                (data, it)
            }
        };
        let plans = problems
            .iter()
            .enumerate()
            .map(|(k, p)| {
                (0..p.n)
                    .flat_map(|i| {
                        let row = (k * nmax + i) * mmax;
                        data[row..row + p.m].iter().copied()
                    })
                    .collect()
            })
            .collect();
        Ok((plans, it))
    }

    /// The plans between pairs of unit feature sets (row-major, `d` wide)
    /// under the cosine cost K = 1 − cos and uniform masses (1/n, 1/m),
    /// all in one call on `engine`: what the relocalizer solves. Each
    /// finished plan row goes through `keep(row, m)` (its real `m`
    /// columns), so that a sparse caller never holds the dense batch;
    /// returns each pair's real rows, in order. The padding to the largest
    /// pair, its zero mass, the engine's dispatch and the read-back are
    /// here, once.
    pub fn cosine_plans<T: Send>(
        &self,
        engine: &Engine,
        pairs: &[(&[f32], &[f32])],
        d: usize,
        keep: impl Fn(&[f32], usize) -> T + Sync,
    ) -> Result<Vec<Vec<T>>> {
        self.cosine_plans_in_groups(engine, pairs, d, keep, DEVICE_BATCH_BYTES)
    }

    /// [`Self::cosine_plans`] with a device tensor of at most
    /// `device_bytes` (at least one problem a call): the same plans, in as
    /// many device calls as the bound asks for. The CPU ignores it.
    pub fn cosine_plans_in_groups<T: Send>(
        &self,
        engine: &Engine,
        pairs: &[(&[f32], &[f32])],
        d: usize,
        keep: impl Fn(&[f32], usize) -> T + Sync,
        device_bytes: usize,
    ) -> Result<Vec<Vec<T>>> {
        use rayon::prelude::*;
        let rows_of = |f: &[f32]| f.len() / d.max(1);
        let n = pairs.iter().map(|p| rows_of(p.0)).max().unwrap_or(0);
        let m = pairs.iter().map(|p| rows_of(p.1)).max().unwrap_or(0);
        let b = pairs.len();
        let mut la = vec![NO_MASS as f32; b * n];
        let mut lb = vec![NO_MASS as f32; b * m];
        for (k, (fa, fb)) in pairs.iter().enumerate() {
            let (nk, mk) = (rows_of(fa), rows_of(fb));
            la[k * n..k * n + nk].fill(-(nk as f32).ln());
            lb[k * m..k * m + mk].fill(-(mk as f32).ln());
        }
        let fa: Vec<&[f32]> = pairs.iter().map(|p| p.0).collect();
        let fb: Vec<&[f32]> = pairs.iter().map(|p| p.1).collect();
        let width = |r: usize| rows_of(pairs[r / n.max(1)].1);
        let mut rows: Vec<T> = match engine {
            Engine::Cpu => {
                let marg = (la.as_slice(), lb.as_slice());
                self.solve_cpu_cosine(&fa, &fb, d, marg, |r, row| keep(row, width(r)))?
            }
            Engine::Tensor(device, dtype) => {
                let opts = (device, *dtype);
                let t = |v: Vec<f32>, shape: [usize; 3]| {
                    Tensor::<3>::from_data(TensorData::new(v, shape), opts)
                };
                let pack = |f: &[&[f32]], rows: usize| {
                    let mut out = vec![0.0f32; f.len() * rows * d];
                    for (k, f) in f.iter().enumerate() {
                        out[k * rows * d..k * rows * d + f.len()].copy_from_slice(f);
                    }
                    out
                };
                // a device's buffers are bounded: lavapipe refused the 608 MB
                // [B, N, M] of 32 batched requests (`bench serve --engine
                // wgpu`), so the problems go up in groups of at most
                // `device_bytes` a tensor (DEVICE_BATCH_BYTES). They are
                // independent, and padded alike, so the plans are those of
                // one call
                let group = (device_bytes / (n * m * 4).max(1)).max(1);
                let mut rows = Vec::with_capacity(b * n);
                for k0 in (0..b).step_by(group) {
                    let k1 = (k0 + group).min(b);
                    let bk = k1 - k0;
                    let cost = cosine_cost(
                        t(pack(&fa[k0..k1], n), [bk, n, d]),
                        t(pack(&fb[k0..k1], m), [bk, m, d]),
                    );
                    let (plan, _) = self.solve_tensors(
                        cost,
                        t(la[k0 * n..k1 * n].to_vec(), [bk, n, 1]),
                        t(lb[k0 * m..k1 * m].to_vec(), [bk, 1, m]),
                    );
                    let dense = plan
                        .try_into_data()
                        .map_err(|e| Error::Internal(format!("reading the plan back: {e:?}")))?
                        .try_into_vec_as::<f32>()
                        .map_err(|e| Error::Internal(format!("reading the plan back: {e:?}")))?;
                    rows.par_extend(
                        dense
                            .par_chunks(m.max(1))
                            .enumerate()
                            .map(|(r, row)| keep(row, width(k0 * n + r))),
                    );
                }
                rows
            }
        };
        // each pair's n padded rows, of which its own come first
        let mut out = Vec::with_capacity(b);
        for (fa, _) in pairs {
            let rest = rows.split_off(n.min(rows.len()));
            rows.truncate(rows_of(fa));
            out.push(rows);
            rows = rest;
        }
        Ok(out)
    }

    /// The fused CPU kernel on a dense batch, in place: `cost` holds K,
    /// row-major [B, N, M], and ends as the plans; `log_a` is [B, N] and
    /// `log_b` [B, M] (padding at [`NO_MASS`]). Returns the iterations run.
    pub fn solve_cpu(
        &self,
        cost: &mut [f32],
        (b, n, m): (usize, usize, usize),
        log_a: &[f32],
        log_b: &[f32],
    ) -> Result<usize> {
        self.check()?;
        if cost.len() != b * n * m || log_a.len() != b * n || log_b.len() != b * m {
            return Err(Error::InvalidArgument(format!(
                "UOT batch [{b}, {n}, {m}]: {} costs, {} + {} log-masses",
                cost.len(),
                log_a.len(),
                log_b.len()
            )));
        }
        let inv = -1.0 / self.lambda as f32;
        cost.iter_mut().for_each(|v| *v *= inv);
        let tau = (self.rho / (self.rho + self.lambda)) as f32;
        let marg = (log_a, log_b);
        Ok(fused::solve(cost, (b, n, m), marg, tau, self.iterations, |_, _| ()).0)
    }

    /// The fused kernel on cosine costs between unit feature rows: one
    /// query for every candidate (`fa.len() == 1`) or one a candidate, so
    /// several requests share a call (as [`cosine_cost_batch`] lays them out),
    /// the costs written already scaled by −1/λ. `emit(r, row)` sees each
    /// finished plan row r (of [B·N], M wide, padding included) and its
    /// results are returned in row order.
    pub fn solve_cpu_cosine<T: Send>(
        &self,
        fa: &[&[f32]],
        fb: &[&[f32]],
        d: usize,
        (log_a, log_b): (&[f32], &[f32]),
        emit: impl Fn(usize, &[f32]) -> T + Sync,
    ) -> Result<Vec<T>> {
        self.check()?;
        if fa.len() != 1 && fa.len() != fb.len() {
            return Err(Error::InvalidArgument(format!(
                "{} queries for {} candidates",
                fa.len(),
                fb.len()
            )));
        }
        let (mut x, (b, n, m)) = scaled_cosine_cost_batch(fa, fb, d, -1.0 / self.lambda as f32);
        if log_a.len() != b * n || log_b.len() != b * m {
            return Err(Error::InvalidArgument(format!(
                "UOT batch [{b}, {n}, {m}]: {} + {} log-masses",
                log_a.len(),
                log_b.len()
            )));
        }
        let tau = (self.rho / (self.rho + self.lambda)) as f32;
        let marg = (log_a, log_b);
        let rows = fused::solve(&mut x, (b, n, m), marg, tau, self.iterations, emit).1;
        scratch::give(x);
        Ok(rows)
    }

    fn check(&self) -> Result<()> {
        if self.lambda > 0.0 && self.rho > 0.0 {
            Ok(())
        } else {
            Err(Error::InvalidArgument(format!(
                "UOT needs λ > 0 and ρ > 0, got λ = {}, ρ = {}",
                self.lambda, self.rho
            )))
        }
    }
}

/// Padded batch: costs [B, N, M], log-masses [B, N] and [B, M], and the dims.
type Padded = (Vec<f64>, Vec<f64>, Vec<f64>, (usize, usize, usize));

/// Pads problems of any sizes to the largest, the padding at no mass.
fn pad(problems: &[Problem]) -> Result<Padded> {
    let nmax = problems.iter().map(|p| p.n).max().unwrap_or(0);
    let mmax = problems.iter().map(|p| p.m).max().unwrap_or(0);
    let bsz = problems.len();
    let mut cost = vec![0.0f64; bsz * nmax * mmax];
    let mut la = vec![NO_MASS; bsz * nmax];
    let mut lb = vec![NO_MASS; bsz * mmax];
    for (k, p) in problems.iter().enumerate() {
        if p.cost.len() != p.n * p.m || p.n == 0 || p.m == 0 {
            return Err(Error::InvalidArgument(format!(
                "problem {k}: {} costs for {} × {}",
                p.cost.len(),
                p.n,
                p.m
            )));
        }
        for i in 0..p.n {
            cost[(k * nmax + i) * mmax..(k * nmax + i) * mmax + p.m]
                .copy_from_slice(&p.cost[i * p.m..(i + 1) * p.m]);
            la[k * nmax + i] = p.a.as_ref().map_or(1.0 / p.n as f64, |a| a[i]).ln();
        }
        for j in 0..p.m {
            lb[k * mmax + j] = p.b.as_ref().map_or(1.0 / p.m as f64, |b| b[j]).ln();
        }
    }
    Ok((cost, la, lb, (bsz, nmax, mmax)))
}

/// Cosine cost between unit-normalised feature rows: K = 1 − F_a F_bᵀ,
/// batched ([B, N, D] × [B, M, D] → [B, N, M]).
pub fn cosine_cost(fa: Tensor<3>, fb: Tensor<3>) -> Tensor<3> {
    let norm = |x: Tensor<3>| {
        let n = x.clone().powi_scalar(2).sum_dim(2).sqrt().clamp_min(1e-12);
        x / n
    };
    norm(fa)
        .matmul(norm(fb).swap_dims(1, 2))
        .neg()
        .add_scalar(1.0)
}

/// The same cosine cost on the CPU, for the fused kernel: one query's unit
/// feature rows `fa` (N × D) against each candidate's (`fb[k]`, M_k × D),
/// into a dense [B, N, M] batch, M = max M_k (give the padding no
/// mass; it costs 1). Candidate features are transposed first, so the inner loop runs
/// along a cost row and vectorises.
pub fn cosine_cost_batch(fa: &[f32], fb: &[&[f32]], d: usize) -> (Vec<f32>, (usize, usize, usize)) {
    scaled_cosine_cost_batch(&[fa], fb, d, 1.0)
}

/// [`cosine_cost_batch`] times `scale`, in the same pass, with one query
/// per problem (`fa[k]` against `fb[k]`) or one for all (`fa.len() == 1`).
/// N = max N_k as M = max M_k; padded rows cost 1 like padded columns.
///
/// The products are a matrix multiply (matrixmultiply's packed, blocked
/// sgemm), a block of rows a task: the row-at-a-time loop it replaced
/// streamed the candidate's D × M features through L1 for every row and
/// ran at a quarter of the speed (20.5 against 5.5 ms for 5 × 1024² at
/// D = 58, `bench relocalize`, with the buffer in huge pages).
fn scaled_cosine_cost_batch(
    fa: &[&[f32]],
    fb: &[&[f32]],
    d: usize,
    scale: f32,
) -> (Vec<f32>, (usize, usize, usize)) {
    use rayon::prelude::*;
    let rows = |f: &[f32]| f.len() / d.max(1);
    let n = fa.iter().map(|f| rows(f)).max().unwrap_or(0);
    let m = fb.iter().map(|f| rows(f)).max().unwrap_or(0);
    let b = fb.len();
    // every element is written below: the padding with `scale`, the rest
    // by sgemm (β = 0) and the shift
    let mut cost = scratch::take(b * n * m);
    if m == 0 || n == 0 || d == 0 || fa.is_empty() {
        // no features: every cosine is 0 (and the buffer may hold stale values)
        cost.fill(scale);
        return (cost, (b, n, m));
    }
    cost.par_chunks_mut(n * m)
        .enumerate()
        .for_each(|(k, problem)| {
            let a = fa[if fa.len() == 1 { 0 } else { k }];
            let (nk, mk) = (rows(a), rows(fb[k]));
            problem
                .par_chunks_mut(COST_BLOCK_ROWS * m)
                .enumerate()
                .for_each(|(t, block)| {
                    let lo = t * COST_BLOCK_ROWS;
                    let hi = (lo + COST_BLOCK_ROWS).min(nk).max(lo);
                    if hi == lo || mk == 0 {
                        block.fill(scale);
                        return;
                    }
                    // C ← −scale · A Bᵀ, then + scale: scale · (1 − cos)
                    // SAFETY: A is rows lo..hi of `a` (row stride d), Bᵀ is
                    // d × mk over `fb[k]` (row stride 1, column stride d), and C
                    // the block's first hi − lo rows and mk columns (row stride
                    // m): all in bounds, and C aliases neither.
                    unsafe {
                        matrixmultiply::sgemm(
                            hi - lo,
                            d,
                            mk,
                            -scale,
                            a[lo * d..].as_ptr(),
                            d as isize,
                            1,
                            fb[k].as_ptr(),
                            1,
                            d as isize,
                            0.0,
                            block.as_mut_ptr(),
                            m as isize,
                            1,
                        );
                    }
                    // the padding (rows past nk, columns past mk) costs 1
                    for (r, row) in block.chunks_mut(m).enumerate() {
                        let real = if lo + r < nk { mk } else { 0 };
                        row[..real].iter_mut().for_each(|v| *v += scale);
                        row[real..].fill(scale);
                    }
                });
        });
    (cost, (b, n, m))
}

/// Rows of the cost batch one sgemm call computes: a task's worth, and
/// what packing B for it (D × M) is small against.
const COST_BLOCK_ROWS: usize = 64;
