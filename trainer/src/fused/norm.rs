//! Layer normalisation over the last dimension on plain `f32` slices, forward and backward.
//!
//! Each row's mean and variance are summed in a fixed order inside the row, so a row's result
//! does not depend on the rows beside it. The parameters' gradients are summed over blocks of
//! [`BLOCK`] rows, then block by block in order: the same bits whatever the thread count.

use rayon::prelude::*;

use super::simd;

/// Rows a parallel job takes.
const BLOCK: usize = 64;

/// The normalised rows `(x - mean) / sqrt(var + eps) * gamma + beta`, with each row's mean
/// and reciprocal standard deviation (kept for the backward pass).
pub fn forward(x: &[f32], gamma: &[f32], beta: &[f32], eps: f32) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
    let d = gamma.len();
    let rows = x.len() / d;
    let (mut y, mut mean, mut rstd) = (vec![0.0f32; x.len()], vec![0.0f32; rows], vec![0.0f32; rows]);
    y.par_chunks_mut(d * BLOCK).zip(mean.par_chunks_mut(BLOCK)).zip(rstd.par_chunks_mut(BLOCK)).enumerate().for_each(
        |(block, ((y, mean), rstd))| {
            let x = &x[block * BLOCK * d..][..y.len()];
            forward_block_wide(x, gamma, beta, eps, y, mean, rstd)
        },
    );
    (y, mean, rstd)
}

simd::kernel! {
    /// [`forward`] of one block of rows: their `x`, the scale and shift, epsilon, and their
    /// output, means and reciprocal standard deviations.
    fn forward_block / forward_block_wide(
        x: &[f32],
        gamma: &[f32],
        beta: &[f32],
        eps: f32,
        y: &mut [f32],
        mean: &mut [f32],
        rstd: &mut [f32],
    ) {
        let d = gamma.len();
        for (r, (x, y)) in x.chunks(d).zip(y.chunks_mut(d)).enumerate() {
            let m = x.iter().sum::<f32>() / d as f32;
            let var = x.iter().map(|&v| (v - m) * (v - m)).sum::<f32>() / d as f32;
            let s = 1.0 / (var + eps).sqrt();
            for c in 0..d {
                y[c] = (x[c] - m) * s * gamma[c] + beta[c];
            }
            mean[r] = m;
            rstd[r] = s;
        }
    }
}

/// The gradients of the input, `gamma` and `beta` from the output's gradient `grad`.
pub fn backward(x: &[f32], gamma: &[f32], mean: &[f32], rstd: &[f32], grad: &[f32]) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
    let d = gamma.len();
    let mut dx = vec![0.0f32; x.len()];
    let partials: Vec<(Vec<f32>, Vec<f32>)> = dx
        .par_chunks_mut(d * BLOCK)
        .enumerate()
        .map(|(block, dx)| {
            let (start, rows) = (block * BLOCK, dx.len() / d);
            let (x, g) = (&x[start * d..][..rows * d], &grad[start * d..][..rows * d]);
            backward_block_wide(x, g, gamma, &mean[start..][..rows], &rstd[start..][..rows], dx)
        })
        .collect();
    let (mut dgamma, mut dbeta) = (vec![0.0f32; d], vec![0.0f32; d]);
    for (pg, pb) in partials {
        for c in 0..d {
            dgamma[c] += pg[c];
            dbeta[c] += pb[c];
        }
    }
    (dx, dgamma, dbeta)
}

simd::kernel! {
    /// [`backward`] of one block of rows: their `x` and output gradient, the scale, their
    /// means and reciprocal standard deviations, and their input gradient to write; the
    /// block's sums of the scale's and the shift's gradients.
    fn backward_block / backward_block_wide(
        x: &[f32],
        grad: &[f32],
        gamma: &[f32],
        mean: &[f32],
        rstd: &[f32],
        dx: &mut [f32],
    ) -> (Vec<f32>, Vec<f32>) {
        let d = gamma.len();
        let (mut dgamma, mut dbeta) = (vec![0.0f32; d], vec![0.0f32; d]);
        let mut xhat = vec![0.0f32; d];
        for (r, dx) in dx.chunks_mut(d).enumerate() {
            let (x, g) = (&x[r * d..][..d], &grad[r * d..][..d]);
            let (m, s) = (mean[r], rstd[r]);
            let (mut a, mut b) = (0.0f32, 0.0f32);
            for c in 0..d {
                xhat[c] = (x[c] - m) * s;
                let gc = g[c] * gamma[c];
                a += gc;
                b += gc * xhat[c];
                dgamma[c] += g[c] * xhat[c];
                dbeta[c] += g[c];
            }
            let (a, b) = (a / d as f32, b / d as f32);
            for c in 0..d {
                dx[c] = s * (g[c] * gamma[c] - a - xhat[c] * b);
            }
        }
        (dgamma, dbeta)
    }
}
