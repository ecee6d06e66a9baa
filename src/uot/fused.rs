//! The CPU kernel: the same iteration as the tensor path, on plain slices.
//!
//! burn's CPU backend runs each tensor op as its own pass over [B, N, M]
//! with a fresh buffer, about ten passes a half-step. Here:
//!
//! - a log-domain iteration is one pass: each row's log-sum-exp with the
//!   row in L1, and, on the same visit, that row's share of every column's
//!   log-sum-exp (against the previous column maxima, checked afterwards);
//! - after it, the potentials are absorbed into a kernel K̃ = exp(X + f + g)
//!   (the current plan, well scaled), and the next iterations are plain
//!   scaling, u ← (a / K̃v)^τ, v ← (b / K̃ᵀu)^τ: two multiply-adds an entry
//!   instead of two `exp`s. Entries too small for f32 in K̃ are plans
//!   below 1e-38, which a few iterations cannot revive; should u or v still
//!   leave [e⁻³⁰, e³⁰], they are absorbed and a log-domain iteration runs.
//!
//! - the first iteration (from g = 0) writes K̃ in the pass that sums the
//!   columns, and leaves the rest of g in the scaling v: two passes, where
//!   a log iteration and an absorption take three ([`first_iteration`]).
//!
//! That is the stabilised scaling of Schmitzer (2019), exact in exact
//! arithmetic. Everything is in units of λ: X = −K/λ, potentials f/λ, g/λ.
//!
//! Measured on `bench relocalize` (5 × 1024², 2 cores): 58 ms before the
//! first-iteration pass, the matrix-multiply cost, the huge pages and the
//! branch-free selects; 31 ms after.

use rayon::prelude::*;

use super::Iterations;
use crate::math::{fast_exp, with_avx2};

/// Lanes the reductions keep apart, so they vectorise (a float sum in one
/// accumulator is a dependency chain the compiler may not reorder).
const L: usize = 8;

/// |log u|, |log v| past which scaling hands back to the log domain.
const ABSORB_AT: f32 = 30.0;

/// log of the smallest plan entry kept; below, an entry is 0 (no mass),
/// never a denormal.
const TINY: f32 = -80.0;

/// In Tolerance mode, absorb at least this often.
const ABSORB_EVERY: usize = 50;

/// Σ_j x_j y_j, in lanes.
fn dot(x: &[f32], y: &[f32]) -> f32 {
    let body = x.len() / L * L;
    let mut s = [0.0f32; L];
    for (a, b) in x[..body].chunks_exact(L).zip(y[..body].chunks_exact(L)) {
        for l in 0..L {
            s[l] += a[l] * b[l];
        }
    }
    let mut sum: f32 = s.iter().sum();
    for j in body..x.len() {
        sum += x[j] * y[j];
    }
    sum
}

/// log Σ_j exp(x_j + y_j), in lanes: the maximum, then the shifted sum.
fn row_lse(x: &[f32], y: &[f32]) -> f32 {
    let body = x.len() / L * L;
    let mut mx = [f32::NEG_INFINITY; L];
    for (a, b) in x[..body].chunks_exact(L).zip(y[..body].chunks_exact(L)) {
        for l in 0..L {
            mx[l] = mx[l].max(a[l] + b[l]);
        }
    }
    let mut top = mx.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    for j in body..x.len() {
        top = top.max(x[j] + y[j]);
    }
    let mut s = [0.0f32; L];
    for (a, b) in x[..body].chunks_exact(L).zip(y[..body].chunks_exact(L)) {
        for l in 0..L {
            s[l] += fast_exp(a[l] + b[l] - top);
        }
    }
    let mut sum: f32 = s.iter().sum();
    for j in body..x.len() {
        sum += fast_exp(x[j] + y[j] - top);
    }
    top + sum.ln()
}

/// The shape of a batch, and how its rows are split among threads.
#[derive(Clone, Copy)]
struct Shape {
    b: usize,
    n: usize,
    m: usize,
    blocks: usize,
    rows_per: usize,
}

impl Shape {
    /// Work item `t`: its problem and its rows.
    fn block(&self, t: usize) -> (usize, std::ops::Range<usize>) {
        let (k, blk) = (t / self.blocks, t % self.blocks);
        let lo = (blk * self.rows_per).min(self.n);
        (k, lo..((blk + 1) * self.rows_per).min(self.n))
    }

    /// Visits every row once, a block of rows per task: `visit(acc, k, r)`
    /// returns row r's value (of problem k) and folds the row into the
    /// task's accumulator. Returns the row values in order, and the
    /// accumulators grouped by problem.
    fn pass<A: Send>(
        &self,
        init: impl Fn() -> A + Sync,
        visit: impl Fn(&mut A, usize, usize) -> f32 + Sync,
    ) -> (Vec<f32>, Vec<Vec<A>>) {
        let parts: Vec<(Vec<f32>, A)> = (0..self.b * self.blocks)
            .into_par_iter()
            .map(|t| {
                with_avx2(|| {
                    let (k, rows) = self.block(t);
                    let mut acc = init();
                    let vals = rows.map(|i| visit(&mut acc, k, k * self.n + i)).collect();
                    (vals, acc)
                })
            })
            .collect();
        let mut values = Vec::with_capacity(self.b * self.n);
        let mut out: Vec<Vec<A>> = (0..self.b).map(|_| Vec::new()).collect();
        for (t, (vals, a)) in parts.into_iter().enumerate() {
            values.extend(vals);
            out[t / self.blocks].push(a);
        }
        (values, out)
    }
}

/// One log-domain iteration: f from g, then g from the new f, in one pass:
/// each row's log-sum-exp, then, on the same visit, the row's share of the
/// column log-sum-exps, taken against `shift` (last iteration's column
/// maxima). Columns whose true maximum strays more than 60 from the shift
/// (all of them, the first time) are summed again in a second pass.
fn log_iteration(
    x: &[f32],
    sh: Shape,
    marg: (&[f32], &[f32]),
    tau: f32,
    f: &mut [f32],
    g: &mut [f32],
    shift: &mut [f32],
) {
    let m = sh.m;
    let (log_a, log_b) = marg;
    let (g_ro, shift_ro): (&[f32], &[f32]) = (g, shift);
    let first = shift_ro.iter().all(|c| c.is_infinite());
    let (new_f, parts) = sh.pass(
        || (vec![f32::NEG_INFINITY; m], vec![0.0f32; m]),
        |(mx, s), k, r| {
            let row = &x[r * m..(r + 1) * m];
            let fi = tau * (log_a[r] - row_lse(row, &g_ro[k * m..(k + 1) * m]));
            let c = &shift_ro[k * m..(k + 1) * m];
            if first {
                // no shift yet: maxima only, the sums come in the second pass
                mx.iter_mut()
                    .zip(row)
                    .for_each(|(mx, &v)| *mx = mx.max(v + fi));
            } else {
                for (((mx, s), &v), &c) in mx.iter_mut().zip(s.iter_mut()).zip(row).zip(c) {
                    let e = v + fi;
                    *mx = mx.max(e);
                    *s += fast_exp((e - c).min(80.0));
                }
            }
            fi
        },
    );
    f.copy_from_slice(&new_f);
    let mut mx = vec![f32::NEG_INFINITY; sh.b * m];
    let mut sum = vec![0.0f32; sh.b * m];
    for (k, parts) in parts.into_iter().enumerate() {
        for (pm, ps) in parts {
            mx[k * m..(k + 1) * m]
                .iter_mut()
                .zip(&pm)
                .for_each(|(a, &b)| *a = a.max(b));
            sum[k * m..(k + 1) * m]
                .iter_mut()
                .zip(&ps)
                .for_each(|(a, &b)| *a += b);
        }
    }
    let redo = mx
        .iter()
        .zip(shift.iter())
        .any(|(t, c)| (t - c).abs() > 60.0);
    if redo {
        let f: &[f32] = f;
        let top: &[f32] = &mx;
        let (_, parts) = sh.pass(
            || vec![0.0f32; m],
            |s, k, r| {
                let row = &x[r * m..(r + 1) * m];
                let t = &top[k * m..(k + 1) * m];
                s.iter_mut()
                    .zip(row)
                    .zip(t)
                    .for_each(|((s, &v), &t)| *s += fast_exp(v + f[r] - t));
                0.0
            },
        );
        for (k, parts) in parts.into_iter().enumerate() {
            for j in 0..m {
                let idx = k * m + j;
                if (mx[idx] - shift[idx]).abs() > 60.0 {
                    sum[idx] = parts.iter().map(|p| p[j]).sum();
                    shift[idx] = mx[idx];
                }
            }
        }
    }
    for j in 0..sh.b * m {
        g[j] = tau * (log_b[j] - (shift[j] + sum[j].ln()));
        shift[j] = mx[j];
    }
}

/// The first iteration, from g = 0, leaving the kernel K̃ absorbed for
/// the scaling that follows, in two passes where a log iteration and an
/// absorption take three:
///
/// 1. each row's f_i = τ (log a_i − LSE_j X_ij), and the column maxima
///    c_j = max_i (X_ij + f_i);
/// 2. K̃_ij = exp(X_ij + f_i − c_j), written out, and its column sums S_j.
///
/// Then g_j = τ (log b_j − c_j − log S_j), and K̃ carries potentials f and
/// −c: `g` is left at −c (the absorbed potential) and `v` at
/// exp(g_j + c_j), the scaling that makes up the difference, which stays
/// near 1 since τ is (τ = 0.99 at λ = 0.01: v ≈ b_j e^{0.01 c_j} / S_j).
/// Every column holds its maximum at exp(0), so none is empty. Returns
/// the true g, for the convergence test.
#[allow(clippy::too_many_arguments)]
fn first_iteration(
    x: &[f32],
    sh: Shape,
    (log_a, log_b): (&[f32], &[f32]),
    tau: f32,
    padded: &[bool],
    f: &mut [f32],
    g: &mut [f32],
    kt: &mut [f32],
    v: &mut [f32],
) -> Vec<f32> {
    let m = sh.m;
    let g_ro: &[f32] = g;
    let (new_f, parts) = sh.pass(
        || vec![f32::NEG_INFINITY; m],
        |mx, k, r| {
            let row = &x[r * m..(r + 1) * m];
            let fi = tau * (log_a[r] - row_lse(row, &g_ro[k * m..(k + 1) * m]));
            mx.iter_mut()
                .zip(row)
                .for_each(|(mx, &v)| *mx = mx.max(v + fi));
            fi
        },
    );
    f.copy_from_slice(&new_f);
    let mut top = vec![f32::NEG_INFINITY; sh.b * m];
    for (k, parts) in parts.into_iter().enumerate() {
        for pm in parts {
            top[k * m..(k + 1) * m]
                .iter_mut()
                .zip(&pm)
                .for_each(|(a, &b)| *a = a.max(b));
        }
    }
    top.iter_mut()
        .zip(padded)
        .filter(|(_, p)| **p)
        .for_each(|(c, _)| *c = f32::INFINITY);
    // pass 2: each task writes its own rows of K̃ and sums their columns
    let (f_ro, top_ro): (&[f32], &[f32]) = (f, &top);
    let mut slices: Vec<(usize, &mut [f32])> = Vec::with_capacity(sh.b * sh.blocks);
    let mut rest: &mut [f32] = kt;
    for t in 0..sh.b * sh.blocks {
        let (_, rows) = sh.block(t);
        let (mine, tail) = std::mem::take(&mut rest).split_at_mut(rows.len() * m);
        slices.push((t, mine));
        rest = tail;
    }
    let parts: Vec<Vec<f32>> = slices
        .into_par_iter()
        .map(|(t, out)| {
            let (k, rows) = sh.block(t);
            let mut sum = vec![0.0f32; m];
            let c = &top_ro[k * m..(k + 1) * m];
            with_avx2(|| {
                for (i, o) in rows.zip(out.chunks_mut(m)) {
                    let r = k * sh.n + i;
                    let (row, fi) = (&x[r * m..(r + 1) * m], f_ro[r]);
                    for ((o, s), (&xv, &cj)) in
                        o.iter_mut().zip(sum.iter_mut()).zip(row.iter().zip(c))
                    {
                        // padding's c is +∞: a select, no branch
                        let e = xv + fi - cj;
                        let z = if e < TINY { 0.0 } else { fast_exp(e) };
                        *o = z;
                        *s += z;
                    }
                }
            });
            sum
        })
        .collect();
    let mut sum = vec![0.0f32; sh.b * m];
    for (t, part) in parts.into_iter().enumerate() {
        let k = t / sh.blocks;
        sum[k * m..(k + 1) * m]
            .iter_mut()
            .zip(&part)
            .for_each(|(a, &b)| *a += b);
    }
    let mut g_true = g.to_vec();
    for j in 0..sh.b * m {
        if padded[j] {
            continue;
        }
        g_true[j] = tau * (log_b[j] - (top[j] + sum[j].ln()));
        g[j] = -top[j];
        v[j] = (g_true[j] + top[j]).exp();
    }
    g_true
}

/// Solves `b` problems of `n` × `m` in place: `x` holds −K/λ, row-major
/// [b, n, m], and ends as the plans. `log_a` is [b, n] and `log_b` [b, m]
/// (padding at `NO_MASS`); `tau` = ρ / (ρ + λ). `emit(r, row)` sees each
/// finished plan row while it is still in cache (the relocalizer keeps a
/// sparse copy there, sparing a pass). Returns the iterations run, and what
/// `emit` returned for each row.
pub(super) fn solve<T: Send>(
    x: &mut [f32],
    (b, n, m): (usize, usize, usize),
    (log_a, log_b): (&[f32], &[f32]),
    tau: f32,
    iterations: Iterations,
    emit: impl Fn(usize, &[f32]) -> T + Sync,
) -> (usize, Vec<T>) {
    debug_assert_eq!(x.len(), b * n * m);
    if b * n * m == 0 {
        return (0, Vec::new());
    }
    let blocks = (rayon::current_num_threads() * 2).clamp(1, n);
    let sh = Shape {
        b,
        n,
        m,
        blocks,
        rows_per: n.div_ceil(blocks),
    };
    let no_mass = super::NO_MASS as f32;
    let padded: Vec<bool> = log_b.iter().map(|&l| l < no_mass / 2.0).collect();
    // padded rows take no part in the scaling (u = 0), so that a batch of
    // unequal problems scales as each would alone
    let padded_row: Vec<bool> = log_a.iter().map(|&l| l < no_mass / 2.0).collect();
    let mut f = vec![0.0f32; b * n];
    // g starts at 0, padding at no mass (as the tensor path does)
    let mut g: Vec<f32> = padded
        .iter()
        .map(|&p| if p { no_mass } else { 0.0 })
        .collect();
    let mut shift = vec![f32::INFINITY; b * m];
    let (max, tol) = match iterations {
        Iterations::Fixed(k) => (k, None),
        Iterations::Tolerance { tol, max } => (max, Some(tol as f32)),
    };
    // how far g moved in the last iteration (padding excluded)
    let moved = |old: &[f32], new: &[f32]| {
        old.iter()
            .zip(new)
            .zip(&padded)
            .filter(|(_, p)| !**p)
            .map(|((a, b), _)| (a - b).abs())
            .fold(0.0f32, f32::max)
    };
    // folds scalings u, v back into the potentials f, g
    let fold = |f: &mut [f32], g: &mut [f32], u: &[f32], v: &[f32]| {
        f.iter_mut()
            .zip(u)
            .zip(&padded_row)
            .filter(|(_, p)| !**p)
            .for_each(|((f, u), _)| *f += u.ln());
        g.iter_mut()
            .zip(v)
            .zip(&padded)
            .for_each(|((g, v), p)| *g = if *p { no_mass } else { *g + v.ln() });
    };
    // every element is written before it is read: by the first iteration's
    // second pass, or by an absorption
    let mut kt: Vec<f32> = super::scratch::take(if max > 1 { x.len() } else { 0 });
    let (mut u, mut v) = (vec![1.0f32; b * n], vec![1.0f32; b * m]);
    let mut it = 0;
    let mut first = max > 1;
    // a scaling f32 holds comfortably
    let in_range = |x: &f32| x.ln().abs() <= ABSORB_AT;
    'outer: while it < max {
        let g_old = g.clone();
        // the first iteration leaves K̃ absorbed and v set, unless v is out
        // of range (costs far from the cosine's); later ones, after scaling
        // left f32's range, run in the log domain and absorb anew
        let absorbed = if std::mem::take(&mut first) {
            let marg = (log_a, log_b);
            let g_new = first_iteration(x, sh, marg, tau, &padded, &mut f, &mut g, &mut kt, &mut v);
            it += 1;
            let done = it >= max || tol.is_some_and(|t| moved(&g_old, &g_new) < t);
            let v_in_range = v.iter().all(in_range);
            if done || !v_in_range {
                g = g_new;
            }
            if done {
                break;
            }
            v_in_range
        } else {
            log_iteration(x, sh, (log_a, log_b), tau, &mut f, &mut g, &mut shift);
            it += 1;
            if it >= max || tol.is_some_and(|t| moved(&g_old, &g) < t) {
                break;
            }
            false
        };
        if !absorbed {
            // absorb: K̃ = exp(X + f + g), then scale from u = v = 1
            kt.par_chunks_mut(m)
                .zip(x.par_chunks(m))
                .enumerate()
                .for_each(|(r, (kr, xr))| {
                    let (k, fi) = (r / n, f[r]);
                    let gk = &g[k * m..(k + 1) * m];
                    with_avx2(|| {
                        for ((o, &xv), &gj) in kr.iter_mut().zip(xr).zip(gk) {
                            // below e⁻⁸⁰ an entry is no mass; a true 0 also
                            // keeps the products below out of denormals
                            let e = xv + fi + gj;
                            *o = if e < TINY { 0.0 } else { fast_exp(e) };
                        }
                    })
                });
            v.iter_mut().for_each(|x| *x = 1.0);
        }
        u.iter_mut().for_each(|x| *x = 1.0);
        // with f and g absorbed in K̃, the update f + log u = τ(log a −
        // LSE(X + g + log v)) reads u = (a / K̃v)^τ · e^{−(1−τ) f}; the
        // second factor folds into the masses
        let a_mass: Vec<f32> = log_a
            .iter()
            .zip(&f)
            .map(|(&l, &fi)| (l - (1.0 - tau) / tau * fi).exp())
            .collect();
        let b_mass: Vec<f32> = log_b
            .iter()
            .zip(&g)
            .map(|(&l, &gj)| (l - (1.0 - tau) / tau * gj).exp())
            .collect();
        let mut since = 0;
        loop {
            // rows: u_i = (a_i / Σ_j K̃_ij v_j)^τ; then, on the same visit,
            // the row's share of K̃ᵀu with the new u_i
            let (kt_ro, v_ro): (&[f32], &[f32]) = (&kt, &v);
            let (new_u, parts) = sh.pass(
                || vec![0.0f32; m],
                |acc, k, r| {
                    let row = &kt_ro[r * m..(r + 1) * m];
                    let s = dot(row, &v_ro[k * m..(k + 1) * m]);
                    // an empty row (all its mass below e⁻⁸⁰) marks itself with
                    // u = ∞, and the log domain takes over
                    let ui = if padded_row[r] {
                        0.0
                    } else if s > 0.0 {
                        (a_mass[r] / s).powf(tau)
                    } else {
                        f32::INFINITY
                    };
                    acc.iter_mut().zip(row).for_each(|(a, &kv)| *a += ui * kv);
                    ui
                },
            );
            let mut new_v = v.clone();
            let mut step = 0.0f32;
            for (k, parts) in parts.into_iter().enumerate() {
                for j in 0..m {
                    let idx = k * m + j;
                    if padded[idx] {
                        continue;
                    }
                    let s: f32 = parts.iter().map(|p| p[j]).sum();
                    new_v[idx] = if s > 0.0 {
                        (b_mass[idx] / s).powf(tau)
                    } else {
                        f32::INFINITY
                    };
                    step = step.max((new_v[idx].ln() - v[idx].ln()).abs());
                }
            }
            let rows_in_range = new_u
                .iter()
                .zip(&padded_row)
                .all(|(u, &p)| p || in_range(u));
            if !(rows_in_range && new_v.iter().all(in_range)) {
                // this step would leave f32's comfortable range (or found an
                // empty row or column): drop it, fold the last good u, v
                // into the potentials, and go back to the log domain
                fold(&mut f, &mut g, &u, &v);
                continue 'outer;
            }
            u.copy_from_slice(&new_u);
            v = new_v;
            it += 1;
            since += 1;
            let done = it >= max || tol.is_some_and(|t| step < t);
            if done || since >= ABSORB_EVERY {
                // fold u, v back into the potentials
                fold(&mut f, &mut g, &u, &v);
                if done {
                    // the plan is K̃ scaled by u and v; padding gets v = 0
                    let v_out: Vec<f32> = v
                        .iter()
                        .zip(&padded)
                        .map(|(&v, &p)| if p { 0.0 } else { v })
                        .collect();
                    let out = x
                        .par_chunks_mut(m)
                        .zip(kt.par_chunks(m))
                        .enumerate()
                        .map(|(r, (xr, kr))| {
                            let (k, ui) = (r / n, u[r]);
                            let vk = &v_out[k * m..(k + 1) * m];
                            let tiny = TINY.exp();
                            // a select, no branch: the loop vectorises
                            with_avx2(|| {
                                for ((o, &kv), &vj) in xr.iter_mut().zip(kr).zip(vk) {
                                    let z = kv * ui * vj;
                                    *o = if z < tiny { 0.0 } else { z };
                                }
                            });
                            emit(r, xr)
                        })
                        .collect();
                    super::scratch::give(kt);
                    return (it, out);
                }
                continue 'outer;
            }
        }
    }
    // ended on a log-domain iteration: Z_ij = exp(X_ij + f_i + g_j)
    let out = x
        .par_chunks_mut(m)
        .enumerate()
        .map(|(r, row)| {
            let (k, fi) = (r / n, f[r]);
            let gk = &g[k * m..(k + 1) * m];
            with_avx2(|| {
                row.iter_mut()
                    .zip(gk)
                    .for_each(|(v, &gj)| *v = fast_exp(*v + fi + gj))
            });
            emit(r, row)
        })
        .collect();
    super::scratch::give(kt);
    (it, out)
}
