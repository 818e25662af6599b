//! Multi-head scaled dot-product attention on plain `f32` slices, forward and backward, one
//! batch row's heads at a time.
//!
//! Layout: queries `[B, nq, H * dh]`, keys and values `[B, nk, H * dh]`, the output (and the
//! query gradient) `[B, nq, H * dh]`: the linear layers' own layout, so no head is moved
//! into a `[B, H, n, dh]` copy and back. The softmax probabilities are kept `[B, H, nq, nk]`
//! for the backward pass.
//!
//! Every sum runs in a fixed order inside its own batch row, so a row's results are the same
//! bits whatever rows are computed beside it (the policy's batch invariance, see
//! [`crate::model::MAX_DOT`]).

use rayon::prelude::*;

use super::simd;

/// The sizes of one attention call.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Dims {
    /// Batch rows.
    pub batch: usize,
    /// Query tokens a row.
    pub nq: usize,
    /// Key (and value) tokens a row.
    pub nk: usize,
    /// Heads.
    pub heads: usize,
    /// Width of one head.
    pub dh: usize,
}

impl Dims {
    /// Token width, all heads together.
    pub fn width(&self) -> usize {
        self.heads * self.dh
    }

    /// The scores' scale, `1 / sqrt(dh)`.
    pub fn scale(&self) -> f32 {
        1.0 / (self.dh as f32).sqrt()
    }

    /// Floats of the kept probabilities, `B * H * nq * nk`.
    pub fn probs_len(&self) -> usize {
        self.batch * self.heads * self.nq * self.nk
    }
}

/// One head of one row: its `dh` columns of a `[n, H * dh]` block, laid out `[dh, n]`.
fn transpose_head(rows: &[f32], n: usize, width: usize, start: usize, dh: usize, out: &mut [f32]) {
    for j in 0..n {
        let row = &rows[j * width + start..j * width + start + dh];
        for (c, &x) in row.iter().enumerate() {
            out[c * n + j] = x;
        }
    }
}

/// `out[j] += a * x[j]` (the loop the compiler vectorises).
#[inline(always)]
fn axpy(a: f32, x: &[f32], out: &mut [f32]) {
    for (o, &x) in out.iter_mut().zip(x) {
        *o += a * x;
    }
}

/// Softmax of `s` in place (the max subtracted first, as burn's `softmax`).
fn softmax(s: &mut [f32]) {
    let max = s.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    let mut sum = 0.0;
    for x in s.iter_mut() {
        *x = (*x - max).exp();
        sum += *x;
    }
    let inv = 1.0 / sum;
    for x in s.iter_mut() {
        *x *= inv;
    }
}

/// `softmax(q k^T / sqrt(dh)) v` for every row and head. Writes the probabilities to `probs`
/// when given (`Dims::probs_len` floats).
pub fn forward(q: &[f32], k: &[f32], v: &[f32], d: Dims, probs: Option<&mut [f32]>) -> Vec<f32> {
    let w = d.width();
    let mut out = vec![0.0f32; d.batch * d.nq * w];
    let rows =
        |b: usize| (&q[b * d.nq * w..][..d.nq * w], &k[b * d.nk * w..][..d.nk * w], &v[b * d.nk * w..][..d.nk * w]);
    match probs {
        Some(p) => out.par_chunks_mut(d.nq * w).zip(p.par_chunks_mut(d.heads * d.nq * d.nk)).enumerate().for_each(
            |(b, (out, probs))| {
                let (q, k, v) = rows(b);
                simd::wide(|| forward_row(q, k, v, d, out, Some(probs)))
            },
        ),
        None => out.par_chunks_mut(d.nq * w).enumerate().for_each(|(b, out)| {
            let (q, k, v) = rows(b);
            simd::wide(|| forward_row(q, k, v, d, out, None))
        }),
    }
    out
}

/// [`forward`] of one batch row: its `q: [nq, w]`, `k, v: [nk, w]`, `out: [nq, w]`, and its
/// probabilities `[H, nq, nk]`.
#[inline(always)]
fn forward_row(q: &[f32], k: &[f32], v: &[f32], d: Dims, out: &mut [f32], mut probs: Option<&mut [f32]>) {
    let w = d.width();
    let mut kt = vec![0.0f32; d.dh * d.nk];
    let mut s = vec![0.0f32; d.nk];
    for h in 0..d.heads {
        let start = h * d.dh;
        transpose_head(k, d.nk, w, start, d.dh, &mut kt);
        for i in 0..d.nq {
            s.fill(0.0);
            for (c, &x) in q[i * w + start..][..d.dh].iter().enumerate() {
                axpy(x * d.scale(), &kt[c * d.nk..][..d.nk], &mut s);
            }
            softmax(&mut s);
            let o = &mut out[i * w + start..][..d.dh];
            for (j, &p) in s.iter().enumerate() {
                axpy(p, &v[j * w + start..][..d.dh], o);
            }
            if let Some(probs) = probs.as_deref_mut() {
                probs[(h * d.nq + i) * d.nk..][..d.nk].copy_from_slice(&s);
            }
        }
    }
}

/// The gradients of `q`, `k` and `v` from the output's gradient `grad` and the kept
/// probabilities.
pub fn backward(
    q: &[f32],
    k: &[f32],
    v: &[f32],
    probs: &[f32],
    grad: &[f32],
    d: Dims,
) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
    let w = d.width();
    let (mut dq, mut dk, mut dv) =
        (vec![0.0f32; d.batch * d.nq * w], vec![0.0f32; d.batch * d.nk * w], vec![0.0f32; d.batch * d.nk * w]);
    dq.par_chunks_mut(d.nq * w).zip(dk.par_chunks_mut(d.nk * w)).zip(dv.par_chunks_mut(d.nk * w)).enumerate().for_each(
        |(b, ((dq, dk), dv))| {
            let row = Row {
                q: &q[b * d.nq * w..][..d.nq * w],
                k: &k[b * d.nk * w..][..d.nk * w],
                v: &v[b * d.nk * w..][..d.nk * w],
                probs: &probs[b * d.heads * d.nq * d.nk..][..d.heads * d.nq * d.nk],
                grad: &grad[b * d.nq * w..][..d.nq * w],
            };
            simd::wide(|| backward_row(row, d, dq, dk, dv))
        },
    );
    (dq, dk, dv)
}

/// One batch row's inputs to [`backward`].
struct Row<'a> {
    q: &'a [f32],
    k: &'a [f32],
    v: &'a [f32],
    probs: &'a [f32],
    grad: &'a [f32],
}

/// [`backward`] of one batch row, into its `dq: [nq, w]`, `dk, dv: [nk, w]` (zeroed).
#[inline(always)]
fn backward_row(r: Row<'_>, d: Dims, dq: &mut [f32], dk: &mut [f32], dv: &mut [f32]) {
    let w = d.width();
    let scale = d.scale();
    let mut vt = vec![0.0f32; d.dh * d.nk];
    let mut dp = vec![0.0f32; d.nk];
    for h in 0..d.heads {
        let start = h * d.dh;
        transpose_head(r.v, d.nk, w, start, d.dh, &mut vt);
        for i in 0..d.nq {
            let p = &r.probs[(h * d.nq + i) * d.nk..][..d.nk];
            let gi = &r.grad[i * w + start..][..d.dh];
            // dP = dO v^T, then dS = P (dP - sum_j P dP) / sqrt(dh).
            dp.fill(0.0);
            for (c, &x) in gi.iter().enumerate() {
                axpy(x, &vt[c * d.nk..][..d.nk], &mut dp);
            }
            let dot: f32 = p.iter().zip(&dp).map(|(p, g)| p * g).sum();
            for (g, &p) in dp.iter_mut().zip(p) {
                *g = p * (*g - dot) * scale;
            }
            let qi = &r.q[i * w + start..][..d.dh];
            let dqi = &mut dq[i * w + start..][..d.dh];
            for j in 0..d.nk {
                axpy(dp[j], &r.k[j * w + start..][..d.dh], dqi);
                axpy(dp[j], qi, &mut dk[j * w + start..][..d.dh]);
                axpy(p[j], gi, &mut dv[j * w + start..][..d.dh]);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The attention of one row and head written out plainly, in f64.
    fn reference(q: &[f32], k: &[f32], v: &[f32], d: Dims) -> Vec<f64> {
        let w = d.width();
        let mut out = vec![0.0f64; d.batch * d.nq * w];
        for b in 0..d.batch {
            for h in 0..d.heads {
                for i in 0..d.nq {
                    let s: Vec<f64> = (0..d.nk)
                        .map(|j| {
                            (0..d.dh)
                                .map(|c| {
                                    q[(b * d.nq + i) * w + h * d.dh + c] as f64
                                        * k[(b * d.nk + j) * w + h * d.dh + c] as f64
                                })
                                .sum::<f64>()
                                / (d.dh as f64).sqrt()
                        })
                        .collect();
                    let max = s.iter().copied().fold(f64::NEG_INFINITY, f64::max);
                    let e: Vec<f64> = s.iter().map(|x| (x - max).exp()).collect();
                    let sum: f64 = e.iter().sum();
                    for c in 0..d.dh {
                        out[(b * d.nq + i) * w + h * d.dh + c] =
                            (0..d.nk).map(|j| e[j] / sum * v[(b * d.nk + j) * w + h * d.dh + c] as f64).sum();
                    }
                }
            }
        }
        out
    }

    fn values(n: usize, seed: u32) -> Vec<f32> {
        (0..n)
            .map(|i| (((i as u32).wrapping_mul(2654435761).wrapping_add(seed * 97) >> 8) % 2001) as f32 / 1000.0 - 1.0)
            .collect()
    }

    const D: Dims = Dims { batch: 3, nq: 5, nk: 7, heads: 2, dh: 4 };

    #[test]
    fn forward_matches_the_formula() {
        let (q, k, v) = (values(3 * 5 * 8, 1), values(3 * 7 * 8, 2), values(3 * 7 * 8, 3));
        let mut probs = vec![0.0; D.probs_len()];
        let out = forward(&q, &k, &v, D, Some(&mut probs));
        for (a, b) in out.iter().zip(reference(&q, &k, &v, D)) {
            assert!((*a as f64 - b).abs() < 1e-5, "{a} against {b}");
        }
        assert_eq!(out, forward(&q, &k, &v, D, None), "the probabilities kept or not, the same output");
        for row in probs.chunks(D.nk) {
            assert!((row.iter().sum::<f32>() - 1.0).abs() < 1e-5);
        }
    }

    #[test]
    fn a_rows_output_does_not_depend_on_the_other_rows() {
        let (q, k, v) = (values(3 * 5 * 8, 4), values(3 * 7 * 8, 5), values(3 * 7 * 8, 6));
        let all = forward(&q, &k, &v, D, None);
        let one = Dims { batch: 1, ..D };
        let (qw, kw) = (5 * 8, 7 * 8);
        let last = forward(&q[2 * qw..], &k[2 * kw..], &v[2 * kw..], one, None);
        assert_eq!(&all[2 * qw..], &last[..], "bit for bit");
    }

    /// The AVX2 build of the kernels and the baseline build give the same bits.
    #[test]
    fn the_wide_and_the_baseline_kernels_agree_bit_for_bit() {
        let (q, k, v) = (values(3 * 5 * 8, 11), values(3 * 7 * 8, 12), values(3 * 7 * 8, 13));
        let g = values(3 * 5 * 8, 14);
        let mut probs = vec![0.0; D.probs_len()];
        let wide = forward(&q, &k, &v, D, Some(&mut probs));
        let (qw, kw, pw) = (5 * 8, 7 * 8, 2 * 5 * 7);
        let mut base = vec![0.0f32; wide.len()];
        let mut base_probs = vec![0.0f32; probs.len()];
        let (mut dq, mut dk, mut dv) = (vec![0.0f32; q.len()], vec![0.0f32; k.len()], vec![0.0f32; v.len()]);
        for b in 0..D.batch {
            let (qb, kb, vb) = (&q[b * qw..][..qw], &k[b * kw..][..kw], &v[b * kw..][..kw]);
            forward_row(qb, kb, vb, D, &mut base[b * qw..][..qw], Some(&mut base_probs[b * pw..][..pw]));
            let row = Row { q: qb, k: kb, v: vb, probs: &probs[b * pw..][..pw], grad: &g[b * qw..][..qw] };
            backward_row(row, D, &mut dq[b * qw..][..qw], &mut dk[b * kw..][..kw], &mut dv[b * kw..][..kw]);
        }
        assert_eq!(wide, base);
        assert_eq!(probs, base_probs);
        assert_eq!(backward(&q, &k, &v, &probs, &g, D), (dq, dk, dv));
    }

    #[test]
    fn backward_matches_finite_differences() {
        let (q, k, v) = (values(3 * 5 * 8, 7), values(3 * 7 * 8, 8), values(3 * 7 * 8, 9));
        let g = values(3 * 5 * 8, 10);
        let mut probs = vec![0.0; D.probs_len()];
        forward(&q, &k, &v, D, Some(&mut probs));
        let (dq, dk, dv) = backward(&q, &k, &v, &probs, &g, D);
        // The loss sum(g * out), in f64 from the reference, differentiated numerically.
        let loss = |q: &[f32], k: &[f32], v: &[f32]| -> f64 {
            reference(q, k, v, D).iter().zip(&g).map(|(o, g)| o * *g as f64).sum()
        };
        let eps = 1e-3f32;
        let check = |which: usize, grads: &[f32]| {
            for idx in (0..grads.len()).step_by(5) {
                let mut t = [q.clone(), k.clone(), v.clone()];
                t[which][idx] += eps;
                let up = loss(&t[0], &t[1], &t[2]);
                t[which][idx] -= 2.0 * eps;
                let down = loss(&t[0], &t[1], &t[2]);
                let numeric = (up - down) / (2.0 * eps as f64);
                assert!(
                    (grads[idx] as f64 - numeric).abs() < 1e-3,
                    "input {which} [{idx}]: {} against {numeric}",
                    grads[idx]
                );
            }
        };
        check(0, &dq);
        check(1, &dk);
        check(2, &dv);
    }
}
