//! Softmax of scaled rows on plain `f32` slices, forward and backward: attention's
//! `softmax(scores / sqrt(dh))` over the last dimension, one op instead of burn's division,
//! maximum, subtraction, exponential, sum and division (each with a backward step of its own).
//!
//! Each row is computed on its own, in a fixed order, so a row's result does not depend on
//! the rows beside it.

use rayon::prelude::*;

use super::{math, simd};

/// Rows a parallel job takes.
const BLOCK: usize = 64;

/// `softmax(x * scale)` of each row of `n` floats of `x`.
pub fn forward(x: &[f32], n: usize, scale: f32) -> Vec<f32> {
    let mut y = vec![0.0f32; x.len()];
    y.par_chunks_mut(n * BLOCK).zip(x.par_chunks(n * BLOCK)).for_each(|(y, x)| forward_rows_wide(x, n, scale, y));
    y
}

/// The input gradient `scale * y * (g - sum(g y))` of each row from the output `y` and its
/// gradient `grad`.
pub fn backward(y: &[f32], grad: &[f32], n: usize, scale: f32) -> Vec<f32> {
    let mut dx = vec![0.0f32; y.len()];
    dx.par_chunks_mut(n * BLOCK)
        .zip(y.par_chunks(n * BLOCK))
        .zip(grad.par_chunks(n * BLOCK))
        .for_each(|((dx, y), g)| backward_rows_wide(y, g, n, scale, dx));
    dx
}

/// Softmax of `s` in place (the maximum subtracted first, as burn's `softmax`): the row of
/// [`forward`], and of the fused attention's kernel.
#[inline(always)]
pub fn in_place(s: &mut [f32]) {
    let max = s.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    let mut sum = 0.0;
    for x in s.iter_mut() {
        *x = math::exp(*x - max);
        sum += *x;
    }
    let inv = 1.0 / sum;
    for x in s.iter_mut() {
        *x *= inv;
    }
}

simd::kernel! {
    /// [`forward`] of a block of rows into `out`.
    fn forward_rows / forward_rows_wide(x: &[f32], n: usize, scale: f32, out: &mut [f32]) {
        for (x, y) in x.chunks_exact(n).zip(out.chunks_exact_mut(n)) {
            for (y, &x) in y.iter_mut().zip(x) {
                *y = x * scale;
            }
            in_place(y);
        }
    }
}

simd::kernel! {
    /// [`backward`] of a block of rows into `dx`.
    fn backward_rows / backward_rows_wide(y: &[f32], grad: &[f32], n: usize, scale: f32, dx: &mut [f32]) {
        for ((y, g), dx) in y.chunks_exact(n).zip(grad.chunks_exact(n)).zip(dx.chunks_exact_mut(n)) {
            let dot: f32 = y.iter().zip(g).map(|(y, g)| y * g).sum();
            for ((dx, &y), &g) in dx.iter_mut().zip(y).zip(g) {
                *dx = scale * y * (g - dot);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Softmax of `x * scale` in f64.
    fn reference(x: &[f32], n: usize, scale: f32) -> Vec<f64> {
        x.chunks(n)
            .flat_map(|row| {
                let s: Vec<f64> = row.iter().map(|&v| v as f64 * scale as f64).collect();
                let max = s.iter().copied().fold(f64::NEG_INFINITY, f64::max);
                let e: Vec<f64> = s.iter().map(|v| (v - max).exp()).collect();
                let sum: f64 = e.iter().sum();
                e.into_iter().map(move |v| v / sum)
            })
            .collect()
    }

    fn values(len: usize, seed: u32) -> Vec<f32> {
        (0..len)
            .map(|i| (((i as u32).wrapping_mul(2654435761).wrapping_add(seed * 97) >> 8) % 4001) as f32 / 400.0 - 5.0)
            .collect()
    }

    #[test]
    fn forward_matches_the_formula_and_a_row_is_computed_alone() {
        let (n, rows, scale) = (13, 150, 0.25);
        let x = values(n * rows, 3);
        let y = forward(&x, n, scale);
        for (a, b) in y.iter().zip(reference(&x, n, scale)) {
            assert!((*a as f64 - b).abs() < 1e-6, "{a} against {b}");
        }
        let last = &x[(rows - 1) * n..];
        assert_eq!(&y[(rows - 1) * n..], &forward(last, n, scale)[..], "bit for bit");
    }

    #[test]
    fn backward_matches_finite_differences() {
        let (n, rows, scale) = (7, 5, 0.5);
        let (x, g) = (values(n * rows, 1), values(n * rows, 2));
        let dx = backward(&forward(&x, n, scale), &g, n, scale);
        let loss = |x: &[f32]| -> f64 { reference(x, n, scale).iter().zip(&g).map(|(y, g)| y * *g as f64).sum() };
        let eps = 1e-3f32;
        for i in 0..x.len() {
            let (mut up, mut down) = (x.clone(), x.clone());
            up[i] += eps;
            down[i] -= eps;
            let numeric = (loss(&up) - loss(&down)) / (2.0 * eps as f64);
            assert!((dx[i] as f64 - numeric).abs() < 1e-3, "[{i}]: {} against {numeric}", dx[i]);
        }
    }

    /// The AVX2 build of the kernels and the baseline build give the same bits.
    #[test]
    fn the_wide_and_the_baseline_kernels_agree_bit_for_bit() {
        let (n, rows, scale) = (16, 70, 0.25);
        let (x, g) = (values(n * rows, 5), values(n * rows, 6));
        let mut y = vec![0.0f32; x.len()];
        forward_rows(&x, n, scale, &mut y);
        assert_eq!(forward(&x, n, scale), y);
        let mut dx = vec![0.0f32; x.len()];
        backward_rows(&y, &g, n, scale, &mut dx);
        assert_eq!(backward(&y, &g, n, scale), dx);
    }
}
