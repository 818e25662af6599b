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

use super::{simd, softmax};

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

/// Calls the kernel `$f` with its arguments and the head width `$dh`, as a constant where it
/// is one of the usual widths, so that the loops over a head's columns inlined into `$f` are
/// unrolled for it. (A macro, not a function taking a closure: a closure is inlined only when
/// the compiler finds it small, and the kernels' were not, so they ran as compiled for the
/// baseline CPU; see [`simd::kernel`].)
macro_rules! with_head_width {
    ($dh:expr, $f:ident($($arg:expr),* $(,)?)) => {
        match $dh {
            8 => $f($($arg,)* 8),
            16 => $f($($arg,)* 16),
            32 => $f($($arg,)* 32),
            64 => $f($($arg,)* 64),
            dh => $f($($arg,)* dh),
        }
    };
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
                forward_row_wide(q, k, v, d, out, Some(probs))
            },
        ),
        None => out.par_chunks_mut(d.nq * w).enumerate().for_each(|(b, out)| {
            let (q, k, v) = rows(b);
            forward_row_wide(q, k, v, d, out, None)
        }),
    }
    out
}

simd::kernel! {
    /// [`forward`] of one batch row: its `q: [nq, w]`, `k, v: [nk, w]`, `out: [nq, w]`, and
    /// its probabilities `[H, nq, nk]` when kept.
    fn forward_row / forward_row_wide(
        q: &[f32],
        k: &[f32],
        v: &[f32],
        d: Dims,
        out: &mut [f32],
        probs: Option<&mut [f32]>,
    ) {
        with_head_width!(d.dh, forward_heads(q, k, v, d, out, probs))
    }
}

/// [`forward_row`] for heads of width `dh` (`d.dh`).
#[inline(always)]
fn forward_heads(q: &[f32], k: &[f32], v: &[f32], d: Dims, out: &mut [f32], mut probs: Option<&mut [f32]>, dh: usize) {
    let (w, nk, scale) = (d.width(), d.nk, d.scale());
    // One head's keys transposed `[dh, nk]` and values `[nk, dh]`, gathered once a head.
    let (mut kt, mut vh) = (vec![0.0f32; dh * nk], vec![0.0f32; nk * dh]);
    let (mut s, mut o) = (vec![0.0f32; nk], vec![0.0f32; dh]);
    for h in 0..d.heads {
        let cols = h * dh..(h + 1) * dh;
        for (j, (kr, vr)) in k.chunks_exact(w).zip(v.chunks_exact(w)).enumerate() {
            for (c, &x) in kr[cols.clone()].iter().enumerate() {
                kt[c * nk + j] = x;
            }
            vh[j * dh..(j + 1) * dh].copy_from_slice(&vr[cols.clone()]);
        }
        for (i, (qr, or)) in q.chunks_exact(w).zip(out.chunks_exact_mut(w)).enumerate() {
            s.fill(0.0);
            for (&x, ktc) in qr[cols.clone()].iter().zip(kt.chunks_exact(nk)) {
                let a = x * scale;
                for (sj, &y) in s.iter_mut().zip(ktc) {
                    *sj += a * y;
                }
            }
            softmax::in_place(&mut s);
            o.fill(0.0);
            for (&p, vj) in s.iter().zip(vh.chunks_exact(dh)) {
                for (oc, &y) in o.iter_mut().zip(vj) {
                    *oc += p * y;
                }
            }
            or[cols.clone()].copy_from_slice(&o);
            if let Some(probs) = probs.as_deref_mut() {
                probs[(h * d.nq + i) * nk..][..nk].copy_from_slice(&s);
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
            backward_row_wide(row, d, dq, dk, dv)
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

simd::kernel! {
    /// [`backward`] of one batch row, into its `dq: [nq, w]`, `dk, dv: [nk, w]`.
    fn backward_row / backward_row_wide(r: Row<'_>, d: Dims, dq: &mut [f32], dk: &mut [f32], dv: &mut [f32]) {
        with_head_width!(d.dh, backward_heads(r, d, dq, dk, dv))
    }
}

/// [`backward_row`] for heads of width `dh` (`d.dh`).
#[inline(always)]
fn backward_heads(r: Row<'_>, d: Dims, dq: &mut [f32], dk: &mut [f32], dv: &mut [f32], dh: usize) {
    let (w, nk, scale) = (d.width(), d.nk, d.scale());
    // One head's keys `[nk, dh]`, values transposed `[dh, nk]`, and the gradients of its
    // keys and values `[nk, dh]`, summed over the queries.
    let (mut kh, mut vt) = (vec![0.0f32; nk * dh], vec![0.0f32; dh * nk]);
    let (mut dkh, mut dvh) = (vec![0.0f32; nk * dh], vec![0.0f32; nk * dh]);
    let (mut dp, mut dqi) = (vec![0.0f32; nk], vec![0.0f32; dh]);
    for h in 0..d.heads {
        let cols = h * dh..(h + 1) * dh;
        for (j, (kr, vr)) in r.k.chunks_exact(w).zip(r.v.chunks_exact(w)).enumerate() {
            kh[j * dh..(j + 1) * dh].copy_from_slice(&kr[cols.clone()]);
            for (c, &x) in vr[cols.clone()].iter().enumerate() {
                vt[c * nk + j] = x;
            }
        }
        dkh.fill(0.0);
        dvh.fill(0.0);
        let rows = r.q.chunks_exact(w).zip(r.grad.chunks_exact(w)).zip(dq.chunks_exact_mut(w));
        for (i, ((qr, gr), dqr)) in rows.enumerate() {
            let p = &r.probs[(h * d.nq + i) * nk..][..nk];
            let (qi, gi) = (&qr[cols.clone()], &gr[cols.clone()]);
            // dP = dO v^T, then dS = P (dP - sum_j P dP) / sqrt(dh).
            dp.fill(0.0);
            for (&x, vtc) in gi.iter().zip(vt.chunks_exact(nk)) {
                for (g, &y) in dp.iter_mut().zip(vtc) {
                    *g += x * y;
                }
            }
            let dot: f32 = p.iter().zip(&dp).map(|(p, g)| p * g).sum();
            for (g, &p) in dp.iter_mut().zip(p) {
                *g = p * (*g - dot) * scale;
            }
            dqi.fill(0.0);
            let keys = kh.chunks_exact(dh).zip(dkh.chunks_exact_mut(dh)).zip(dvh.chunks_exact_mut(dh));
            for (((kj, dkj), dvj), (&ds, &pj)) in keys.zip(dp.iter().zip(p)) {
                for ((((dqc, dkc), dvc), &kc), (&qc, &gc)) in
                    dqi.iter_mut().zip(dkj.iter_mut()).zip(dvj.iter_mut()).zip(kj).zip(qi.iter().zip(gi))
                {
                    *dqc += ds * kc;
                    *dkc += ds * qc;
                    *dvc += pj * gc;
                }
            }
            dqr[cols.clone()].copy_from_slice(&dqi);
        }
        for ((dkr, dvr), (dkj, dvj)) in
            dk.chunks_exact_mut(w).zip(dv.chunks_exact_mut(w)).zip(dkh.chunks_exact(dh).zip(dvh.chunks_exact(dh)))
        {
            dkr[cols.clone()].copy_from_slice(dkj);
            dvr[cols.clone()].copy_from_slice(dvj);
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

    /// A head width the kernels take as it comes, and one they unroll for.
    const SIZES: [Dims; 2] =
        [Dims { batch: 3, nq: 5, nk: 7, heads: 2, dh: 4 }, Dims { batch: 2, nq: 3, nk: 6, heads: 2, dh: 16 }];

    /// Queries, keys, values and an output gradient of `d`'s sizes.
    fn inputs(d: Dims, seed: u32) -> [Vec<f32>; 4] {
        let (qn, kn) = (d.batch * d.nq * d.width(), d.batch * d.nk * d.width());
        [values(qn, seed), values(kn, seed + 1), values(kn, seed + 2), values(qn, seed + 3)]
    }

    #[test]
    fn forward_matches_the_formula() {
        for d in SIZES {
            let [q, k, v, _] = inputs(d, 1);
            let mut probs = vec![0.0; d.probs_len()];
            let out = forward(&q, &k, &v, d, Some(&mut probs));
            for (a, b) in out.iter().zip(reference(&q, &k, &v, d)) {
                assert!((*a as f64 - b).abs() < 1e-5, "{d:?}: {a} against {b}");
            }
            assert_eq!(out, forward(&q, &k, &v, d, None), "the probabilities kept or not, the same output");
            for row in probs.chunks(d.nk) {
                assert!((row.iter().sum::<f32>() - 1.0).abs() < 1e-5);
            }
        }
    }

    #[test]
    fn a_rows_output_does_not_depend_on_the_other_rows() {
        for d in SIZES {
            let [q, k, v, _] = inputs(d, 4);
            let all = forward(&q, &k, &v, d, None);
            let one = Dims { batch: 1, ..d };
            let (qw, kw, last) = (d.nq * d.width(), d.nk * d.width(), d.batch - 1);
            let alone = forward(&q[last * qw..], &k[last * kw..], &v[last * kw..], one, None);
            assert_eq!(&all[last * qw..], &alone[..], "bit for bit");
        }
    }

    /// The AVX2 build of the kernels and the baseline build give the same bits.
    #[test]
    fn the_wide_and_the_baseline_kernels_agree_bit_for_bit() {
        for d in SIZES {
            let [q, k, v, g] = inputs(d, 11);
            let mut probs = vec![0.0; d.probs_len()];
            let wide = forward(&q, &k, &v, d, Some(&mut probs));
            let (qw, kw, pw) = (d.nq * d.width(), d.nk * d.width(), d.heads * d.nq * d.nk);
            let mut base = vec![0.0f32; wide.len()];
            let mut base_probs = vec![0.0f32; probs.len()];
            let (mut dq, mut dk, mut dv) = (vec![0.0f32; q.len()], vec![0.0f32; k.len()], vec![0.0f32; v.len()]);
            for b in 0..d.batch {
                let (qb, kb, vb) = (&q[b * qw..][..qw], &k[b * kw..][..kw], &v[b * kw..][..kw]);
                forward_row(qb, kb, vb, d, &mut base[b * qw..][..qw], Some(&mut base_probs[b * pw..][..pw]));
                let row = Row { q: qb, k: kb, v: vb, probs: &probs[b * pw..][..pw], grad: &g[b * qw..][..qw] };
                backward_row(row, d, &mut dq[b * qw..][..qw], &mut dk[b * kw..][..kw], &mut dv[b * kw..][..kw]);
            }
            assert_eq!(wide, base);
            assert_eq!(probs, base_probs);
            assert_eq!(backward(&q, &k, &v, &probs, &g, d), (dq, dk, dv));
        }
    }

    #[test]
    fn backward_matches_finite_differences() {
        for d in SIZES {
            let [q, k, v, g] = inputs(d, 7);
            let mut probs = vec![0.0; d.probs_len()];
            forward(&q, &k, &v, d, Some(&mut probs));
            let (dq, dk, dv) = backward(&q, &k, &v, &probs, &g, d);
            // The loss sum(g * out), in f64 from the reference, differentiated numerically.
            let loss = |q: &[f32], k: &[f32], v: &[f32]| -> f64 {
                reference(q, k, v, d).iter().zip(&g).map(|(o, g)| o * *g as f64).sum()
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
                        "{d:?}, input {which} [{idx}]: {} against {numeric}",
                        grads[idx]
                    );
                }
            };
            check(0, &dq);
            check(1, &dk);
            check(2, &dv);
        }
    }
}
