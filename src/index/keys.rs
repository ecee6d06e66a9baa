//! The place index's first stage: the keys nearest a query's, exactly, by
//! one pass over byte codes of every key.
//!
//! Why not the k-d tree (kiddo) this replaced: at a million RING
//! keyframes its search for the 500 nearest 30-d keys took 8.4 ms at p50,
//! 15 at p90 and 21.6 at most (`bench ring --sizes 1000000`, debug
//! build), the tail of the whole query. Past twenty-odd dimensions a tree
//! prunes little, and how much depends on where the query falls. A pass
//! over every key costs the same for every query, and in bytes it reads a
//! quarter of the f32 keys (30 MB at 1M, some 5 ms on one core measured
//! against 14 ms in f32), split over the compute pool. It also needs no
//! rebuild: a key is coded as it arrives, where the immutable tree was
//! rebuilt off the lock once its buffer outgrew an eighth of it.
//!
//! Each key is kept twice: exact (f32), and as a byte a value on a grid
//! per dimension, whose range grows as keys arrive. The codes of 64 keys
//! lie value-major in one block, so that the pass is 64 lanes of the same
//! arithmetic (the loop vectorizer's form). A code lies within `err` of
//! its key (the farthest any key lies from its code), so the distance from
//! the query to a code is within `err` of its distance to the key: a key
//! among the n nearest has a code within the n-th nearest code's distance
//! plus 2·err. Those are rescored exactly, and their n nearest are a
//! linear f32 search's, ties by position.

use std::collections::BinaryHeap;

use rayon::prelude::*;

/// Keys a block, value-major.
const LANES: usize = 64;

/// Blocks one task of the pass takes at least (the pass of 100k keys is
/// some 0.5 ms: below that, splitting costs more than it saves).
const TASK_BLOCKS: usize = 1024;

/// Every key, exact and coded, by position.
pub struct KeyScan<const K: usize> {
    exact: Vec<[f32; K]>,
    /// Blocks of `K × LANES` codes: value `d` of key `l` of block `b` at
    /// `(b·K + d)·LANES + l`.
    codes: Vec<u8>,
    /// Each value's grid: origin and step (a code `c` stands for
    /// `lo + step·c`).
    lo: [f32; K],
    step: [f32; K],
    /// The farthest any key lies from its code.
    err: f32,
}

impl<const K: usize> Default for KeyScan<K> {
    fn default() -> Self {
        KeyScan {
            exact: Vec::new(),
            codes: Vec::new(),
            lo: [0.0; K],
            step: [0.0; K],
            err: 0.0,
        }
    }
}

/// The squared Euclidean distance, summed in order (the rescoring's and a
/// linear search's, so that they agree to the bit).
pub fn key_distance<const K: usize>(a: &[f32; K], b: &[f32; K]) -> f32 {
    a.iter().zip(b).map(|(x, y)| (x - y) * (x - y)).sum()
}

impl<const K: usize> KeyScan<K> {
    pub fn len(&self) -> usize {
        self.exact.len()
    }

    pub fn is_empty(&self) -> bool {
        self.exact.is_empty()
    }

    /// Appends a key (finite values), growing a value's grid when the key
    /// falls outside it: to twice the span it needs, so that the codes are
    /// made again (every key's, as long as [`KeyScan::fit`]: 0.24–0.40 s
    /// at 1M, debug build) a few times in all.
    pub fn push(&mut self, key: [f32; K]) {
        let mut grown = false;
        for (d, &x) in key.iter().enumerate() {
            let (lo, hi) = (self.lo[d], self.lo[d] + 255.0 * self.step[d]);
            if self.exact.is_empty() {
                self.lo[d] = x;
            } else if x < lo || x > hi {
                let span = 2.0 * (hi.max(x) - lo.min(x));
                self.lo[d] = if x < lo { hi - span } else { lo };
                self.step[d] = span / 255.0;
                grown = true;
            }
        }
        self.exact.push(key);
        if grown {
            self.code_all();
        } else {
            let at = self.exact.len() - 1;
            if at.is_multiple_of(LANES) {
                self.codes.resize(self.codes.len() + K * LANES, 0);
            }
            let e = self.code(at);
            self.err = self.err.max(e);
        }
    }

    /// Fits each value's grid to the keys held (from their least to their
    /// greatest, where growing left up to twice that) and codes every key
    /// again: at start-up, once the stored keyframes are in.
    pub fn fit(&mut self) {
        let Some(first) = self.exact.first() else {
            return;
        };
        let (mut lo, mut hi) = (*first, *first);
        for key in &self.exact {
            for (d, &x) in key.iter().enumerate() {
                lo[d] = lo[d].min(x);
                hi[d] = hi[d].max(x);
            }
        }
        self.lo = lo;
        self.step = std::array::from_fn(|d| (hi[d] - lo[d]) / 255.0);
        self.code_all();
    }

    /// Codes key `at` (its block already there); its distance from its
    /// code.
    fn code(&mut self, at: usize) -> f32 {
        let (block, lane) = (at / LANES, at % LANES);
        let key = &self.exact[at];
        let mut e = 0.0;
        for (d, &x) in key.iter().enumerate() {
            let (lo, step) = (self.lo[d], self.step[d]);
            let c = match step > 0.0 {
                true => ((x - lo) / step).round().clamp(0.0, 255.0),
                false => 0.0,
            };
            self.codes[(block * K + d) * LANES + lane] = c as u8;
            let off = x - (lo + step * c);
            e += off * off;
        }
        e.sqrt()
    }

    fn code_all(&mut self) {
        self.codes = vec![0; self.exact.len().div_ceil(LANES) * K * LANES];
        self.err = (0..self.exact.len())
            .map(|at| self.code(at))
            .fold(0.0, f32::max);
    }

    /// The `n` allowed keys nearest `query`: (position, squared distance),
    /// nearest first, ties by position.
    pub fn nearest(
        &self,
        query: &[f32; K],
        n: usize,
        allowed: impl Fn(usize) -> bool + Sync,
    ) -> Vec<(usize, f32)> {
        if n == 0 || self.is_empty() {
            return Vec::new();
        }
        // the query on each value's grid, less the origin
        let shifted: [f32; K] = std::array::from_fn(|d| query[d] - self.lo[d]);
        let blocks = self.exact.len().div_ceil(LANES);
        let tasks = (blocks / TASK_BLOCKS).clamp(1, rayon::current_num_threads());
        let per = blocks.div_ceil(tasks);
        let scan = |t: usize| {
            let from = t * per;
            crate::math::with_avx2(|| {
                self.pass(&shifted, from..(from + per).min(blocks), n, &allowed)
            })
        };
        let passes: Vec<Pass> = match tasks {
            1 => vec![scan(0)],
            _ => (0..tasks).into_par_iter().map(scan).collect(),
        };
        // the n-th nearest code of all, from each part's n nearest
        let mut best: Vec<u32> = passes
            .iter()
            .flat_map(|p| p.best.iter().map(|b| b.0))
            .collect();
        let cut = match best.len() >= n {
            true => self.cut(f32::from_bits(*best.select_nth_unstable(n - 1).1)),
            false => f32::INFINITY,
        };
        let mut found: Vec<(usize, f32)> = passes
            .iter()
            .flat_map(|p| &p.near)
            .filter(|&&(_, d)| d <= cut)
            .map(|&(at, _)| (at as usize, key_distance(query, &self.exact[at as usize])))
            .collect();
        found.sort_by(|a, b| a.1.total_cmp(&b.1).then(a.0.cmp(&b.0)));
        found.truncate(n);
        found
    }

    /// The farthest a code's squared distance may lie when the n-th
    /// nearest code's is `nth`: (√nth + 2·err)², with room for the f32
    /// arithmetic's rounding.
    fn cut(&self, nth: f32) -> f32 {
        let r = nth.sqrt() * (1.0 + 1e-5) + 2.0 * self.err * (1.0 + 1e-5) + 1e-6;
        r * r
    }

    /// One part's pass over blocks `blocks`: its `n` nearest codes, and
    /// every allowed key whose code came within the cut of the `n` nearest
    /// seen so far (the cut only shrinks, so the final one's are all in).
    #[inline(always)]
    fn pass(
        &self,
        shifted: &[f32; K],
        blocks: std::ops::Range<usize>,
        n: usize,
        allowed: &(impl Fn(usize) -> bool + Sync),
    ) -> Pass {
        let mut best: BinaryHeap<(u32, u32)> = BinaryHeap::with_capacity(n + 1);
        let mut near = Vec::new();
        let mut cut = f32::INFINITY;
        for b in blocks {
            let codes = &self.codes[b * K * LANES..(b + 1) * K * LANES];
            let mut acc = [0.0f32; LANES];
            for d in 0..K {
                let (q, s) = (shifted[d], self.step[d]);
                let col = &codes[d * LANES..(d + 1) * LANES];
                for (a, &c) in acc.iter_mut().zip(col) {
                    let t = q - s * c as f32;
                    *a += t * t;
                }
            }
            let base = b * LANES;
            let lanes = LANES.min(self.exact.len() - base);
            for (l, &d) in acc[..lanes].iter().enumerate() {
                if d > cut || !allowed(base + l) {
                    continue;
                }
                near.push(((base + l) as u32, d));
                // squared distances are never negative: their bits order
                // them
                let bits = d.to_bits();
                if best.len() < n {
                    best.push((bits, (base + l) as u32));
                } else if best.peek().is_some_and(|top| bits < top.0) {
                    best.pop();
                    best.push((bits, (base + l) as u32));
                }
                if best.len() == n {
                    cut = best
                        .peek()
                        .map_or(f32::INFINITY, |t| self.cut(f32::from_bits(t.0)));
                }
            }
        }
        Pass {
            best: best.into_vec(),
            near,
        }
    }
}

/// What one part of the pass found.
struct Pass {
    /// Its `n` nearest codes: (squared distance's bits, position).
    best: Vec<(u32, u32)>,
    /// Positions whose codes came within its cut, with their distances.
    near: Vec<(u32, f32)>,
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::Rng;

    /// The linear f32 search the pass must equal.
    fn linear<const K: usize>(keys: &[[f32; K]], q: &[f32; K], n: usize) -> Vec<(usize, f32)> {
        let mut all: Vec<(usize, f32)> = keys
            .iter()
            .enumerate()
            .map(|(p, k)| (p, key_distance(q, k)))
            .collect();
        all.sort_by(|a, b| a.1.total_cmp(&b.1).then(a.0.cmp(&b.0)));
        all.truncate(n);
        all
    }

    #[test]
    fn the_pass_over_codes_finds_what_a_linear_search_finds() {
        let mut rng = Rng::new(3);
        // clustered keys, some values constant, and ranges that keep
        // growing as keys arrive (the grid grows several times)
        let mut scan = KeyScan::<12>::default();
        let mut keys = Vec::new();
        // past 2 × TASK_BLOCKS blocks: the pass is split in parts
        for i in 0..140_000 {
            let grow = 1.0 + i as f32 / 7000.0;
            let centre = (i % 37) as f32 * 0.1;
            let key: [f32; 12] = std::array::from_fn(|d| match d {
                0 => 0.25,
                _ => centre + grow * rng.range(-0.05, 0.05) * d as f32,
            });
            scan.push(key);
            keys.push(key);
        }
        let exclude = |p: usize| !p.is_multiple_of(3);
        for round in 0..2 {
            for t in 0..12 {
                let q = keys[t * 11_003];
                let q: [f32; 12] = std::array::from_fn(|d| q[d] + 0.01 * rng.range(-1.0, 1.0));
                for n in [1, 10, 500, 4096] {
                    assert_eq!(scan.nearest(&q, n, |_| true), linear(&keys, &q, n), "n {n}");
                }
                let allowed: Vec<[f32; 12]> = (0..keys.len())
                    .map(|p| if exclude(p) { keys[p] } else { [f32::MAX; 12] })
                    .collect();
                assert_eq!(scan.nearest(&q, 50, exclude), linear(&allowed, &q, 50));
            }
            // the same after the grids are fitted to the keys, which
            // brings the codes nearer
            let grown = scan.err;
            scan.fit();
            assert!(
                round == 1 || scan.err < grown,
                "err {} from {grown}",
                scan.err
            );
        }
        // fewer keys than asked: all of them, nearest first
        let few = KeyScan::<12>::default();
        assert!(few.nearest(&keys[0], 5, |_| true).is_empty());
        let mut few = KeyScan::<12>::default();
        keys[..3].iter().for_each(|k| few.push(*k));
        assert_eq!(
            few.nearest(&keys[1], 5, |_| true),
            linear(&keys[..3], &keys[1], 5)
        );
    }
}
