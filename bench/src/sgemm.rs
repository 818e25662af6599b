//! The host's single-precision matrix-multiply rate, the yardstick the training benchmark is
//! measured against: the `gemm` crate (what burn's `flex` backend calls for every matrix
//! product) and OpenBLAS's `cblas_sgemm` (Debian's `libopenblas0`, opened at run time where it
//! is installed), each at 1 thread and at every core, at 1024^3 and at the model's own shapes.
// Both libraries are reached through raw pointers: the `gemm` crate's API is `unsafe fn`, and
// OpenBLAS is a C library opened with `dlopen`.
#![allow(unsafe_code)]

use std::time::{Duration, Instant};

use serde::Serialize;

use trainer::config::{Conditioning, ModelConfig};

/// A product `[m, k] x [k, n]`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct Shape {
    /// What it is (`1024^3`, `vit qkv`, ...).
    pub name: &'static str,
    /// Rows of the left operand and of the output.
    pub m: usize,
    /// Columns of the right operand and of the output.
    pub n: usize,
    /// The dot-product length.
    pub k: usize,
}

impl Shape {
    /// Floating-point operations of one product (2 per multiply-add).
    pub fn flops(&self) -> f64 {
        2.0 * (self.m * self.n * self.k) as f64
    }
}

/// The square yardstick every host is compared at.
pub const SQUARE: Shape = Shape { name: "1024^3", m: 1024, n: 1024, k: 1024 };

/// The products that dominate the model's FLOPs at `batch` samples of `group` an episode:
/// the ViT's linear layers over every frame's tokens (the conditioning videos' and the robot
/// frames').
pub fn model_shapes(m: &ModelConfig, batch: usize, group: usize) -> Vec<Shape> {
    let frames = batch as f64 * m.frames_per_sample(Conditioning::Video, group);
    let tokens = frames as usize * m.frame_tokens();
    let d = m.width;
    vec![
        Shape { name: "vit qkv", m: tokens, n: 3 * d, k: d },
        Shape { name: "vit mlp in", m: tokens, n: m.mlp_ratio * d, k: d },
        Shape { name: "vit mlp out", m: tokens, n: d, k: m.mlp_ratio * d },
    ]
}

/// One measured rate.
#[derive(Debug, Clone, Serialize)]
pub struct Rate {
    /// `gemm` (the crate `flex` uses) or `openblas`.
    pub library: &'static str,
    /// Threads it ran on.
    pub threads: usize,
    /// The product.
    pub shape: Shape,
    /// Median GFLOP/s.
    pub gflops: f64,
}

/// The median of `v` (NaN when empty).
pub(crate) fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v.get(v.len() / 2).copied().unwrap_or(f64::NAN)
}

/// Median GFLOP/s of `run` (one product of `shape` per call) over `repeats` timings, each of
/// enough calls to last at least 20 ms, after one warm-up call.
fn time(shape: Shape, repeats: usize, mut run: impl FnMut()) -> f64 {
    run();
    let t = Instant::now();
    run();
    let once = t.elapsed().max(Duration::from_micros(1));
    let calls = (Duration::from_millis(20).as_secs_f64() / once.as_secs_f64()).ceil().max(1.0) as usize;
    let rates = (0..repeats.max(1))
        .map(|_| {
            let t = Instant::now();
            for _ in 0..calls {
                run();
            }
            shape.flops() * calls as f64 / t.elapsed().as_secs_f64() / 1e9
        })
        .collect();
    median(rates)
}

/// Operands of `shape`, filled with small deterministic values.
fn operands(shape: Shape) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
    let fill = |len: usize, salt: usize| (0..len).map(|i| ((i * 31 + salt) % 17) as f32 / 17.0 - 0.5).collect();
    (fill(shape.m * shape.k, 1), fill(shape.k * shape.n, 2), vec![0.0; shape.m * shape.n])
}

/// The `gemm` crate's rate on `threads` threads of the current rayon pool (1: no rayon).
pub fn gemm_crate(shape: Shape, threads: usize, repeats: usize) -> Rate {
    let (a, b, mut c) = operands(shape);
    let Shape { m, n, k, .. } = shape;
    let parallelism = if threads > 1 { gemm::Parallelism::Rayon(threads) } else { gemm::Parallelism::None };
    let gflops = time(shape, repeats, || {
        // SAFETY: the three buffers are row-major `[m, k]`, `[k, n]` and `[m, n]`, live for the
        // call, and the output does not alias the inputs.
        unsafe {
            gemm::gemm(
                m,
                n,
                k,
                c.as_mut_ptr(),
                1,
                n as isize,
                false,
                a.as_ptr(),
                1,
                k as isize,
                b.as_ptr(),
                1,
                n as isize,
                0.0f32,
                1.0f32,
                false,
                false,
                false,
                parallelism,
            );
        }
    });
    std::hint::black_box(&c);
    Rate { library: "gemm", threads, shape, gflops }
}

type CblasSgemm =
    unsafe extern "C" fn(i32, i32, i32, i32, i32, i32, f32, *const f32, i32, *const f32, i32, f32, *mut f32, i32);
type SetThreads = unsafe extern "C" fn(i32);

const CBLAS_ROW_MAJOR: i32 = 101;
const CBLAS_NO_TRANS: i32 = 111;

/// OpenBLAS, opened from the system's library path.
pub struct OpenBlas {
    sgemm: CblasSgemm,
    set_threads: SetThreads,
    // Kept open for as long as the function pointers above are used.
    _lib: libloading::Library,
}

/// The file names tried, in order: Debian's `libopenblas0` (any threading flavour) provides
/// the first through its alternatives.
const OPENBLAS_NAMES: &[&str] = &["libopenblas.so.0", "libopenblas.so"];

impl OpenBlas {
    /// Opens OpenBLAS; the error says how to install it.
    pub fn open() -> Result<Self, String> {
        let mut last = String::new();
        for name in OPENBLAS_NAMES {
            // SAFETY: loading OpenBLAS runs its initialisers, which only set up its thread pool.
            match unsafe { libloading::Library::new(name) } {
                Ok(lib) => {
                    // SAFETY: the symbols have these C signatures in every OpenBLAS since 0.2.
                    let found = unsafe {
                        let sgemm = lib.get::<CblasSgemm>(b"cblas_sgemm\0").map(|s| *s);
                        let threads = lib.get::<SetThreads>(b"openblas_set_num_threads\0").map(|s| *s);
                        sgemm.and_then(|s| threads.map(|t| (s, t)))
                    };
                    return match found {
                        Ok((sgemm, set_threads)) => Ok(OpenBlas { sgemm, set_threads, _lib: lib }),
                        Err(e) => Err(format!("{name} has no cblas_sgemm or openblas_set_num_threads: {e}")),
                    };
                }
                Err(e) => last = e.to_string(),
            }
        }
        Err(format!(
            "OpenBLAS is not installed ({last}); `make setup` installs it (Debian: apt-get install libopenblas0-pthread)"
        ))
    }

    /// Its rate on `threads` threads.
    pub fn rate(&self, shape: Shape, threads: usize, repeats: usize) -> Rate {
        let (a, b, mut c) = operands(shape);
        let Shape { m, n, k, .. } = shape;
        let dim = |v: usize| i32::try_from(v).unwrap_or(i32::MAX);
        // SAFETY: a plain setter of OpenBLAS's thread count.
        unsafe { (self.set_threads)(dim(threads)) };
        let gflops = time(shape, repeats, || {
            // SAFETY: row-major `[m, k] x [k, n] -> [m, n]` with leading dimensions k, n and n,
            // buffers of exactly those sizes that live for the call; the output aliases nothing.
            unsafe {
                (self.sgemm)(
                    CBLAS_ROW_MAJOR,
                    CBLAS_NO_TRANS,
                    CBLAS_NO_TRANS,
                    dim(m),
                    dim(n),
                    dim(k),
                    1.0,
                    a.as_ptr(),
                    dim(k),
                    b.as_ptr(),
                    dim(n),
                    0.0,
                    c.as_mut_ptr(),
                    dim(n),
                );
            }
        });
        std::hint::black_box(&c);
        Rate { library: "openblas", threads, shape, gflops }
    }
}

/// Every rate of the yardstick: each library (OpenBLAS where installed) at each of `threads`,
/// at [`SQUARE`] and at `shapes`; and why OpenBLAS is missing, if it is.
pub fn measure(shapes: &[Shape], threads: &[usize], repeats: usize) -> (Vec<Rate>, Option<String>) {
    let blas = OpenBlas::open();
    let mut out = Vec::new();
    for &t in threads {
        for &shape in std::iter::once(&SQUARE).chain(shapes) {
            out.push(gemm_crate(shape, t, repeats));
            if let Ok(b) = &blas {
                out.push(b.rate(shape, t, repeats));
            }
        }
    }
    (out, blas.err())
}

/// The fastest rate at [`SQUARE`] on `threads` threads: the limit a share is taken of.
pub fn best_square(rates: &[Rate], threads: usize) -> Option<&Rate> {
    rates.iter().filter(|r| r.threads == threads && r.shape == SQUARE).max_by(|a, b| a.gflops.total_cmp(&b.gflops))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The product of [`operands`] by a plain loop.
    fn by_hand(shape: Shape) -> Vec<f32> {
        let (a, b, _) = operands(shape);
        let Shape { m, n, k, .. } = shape;
        (0..m * n).map(|i| (0..k).map(|p| a[(i / n) * k + p] * b[p * n + i % n]).sum()).collect()
    }

    fn assert_close(got: &[f32], want: &[f32], what: &str) {
        assert_eq!(got.len(), want.len());
        for (i, (g, w)) in got.iter().zip(want).enumerate() {
            assert!((g - w).abs() < 1e-4, "{what} entry {i}: {g} against {w}");
        }
    }

    #[test]
    fn both_libraries_compute_the_product_they_are_timed_on() {
        let shape = Shape { name: "odd", m: 33, n: 17, k: 65 };
        let want = by_hand(shape);
        let (a, b, mut c) = operands(shape);
        // SAFETY: as in `gemm_crate`.
        unsafe {
            gemm::gemm(
                33,
                17,
                65,
                c.as_mut_ptr(),
                1,
                17,
                false,
                a.as_ptr(),
                1,
                65,
                b.as_ptr(),
                1,
                17,
                0.0f32,
                1.0f32,
                false,
                false,
                false,
                gemm::Parallelism::None,
            );
        }
        assert_close(&c, &want, "gemm");
        assert!(gemm_crate(shape, 1, 1).gflops > 0.0);
        // OpenBLAS where it is installed (`make setup` installs it).
        let Ok(blas) = OpenBlas::open() else { return };
        let mut c = vec![0.0; 33 * 17];
        // SAFETY: as in `OpenBlas::rate`.
        unsafe {
            (blas.sgemm)(
                CBLAS_ROW_MAJOR,
                CBLAS_NO_TRANS,
                CBLAS_NO_TRANS,
                33,
                17,
                65,
                1.0,
                a.as_ptr(),
                65,
                b.as_ptr(),
                17,
                0.0,
                c.as_mut_ptr(),
                17,
            );
        }
        assert_close(&c, &want, "openblas");
        assert!(blas.rate(shape, 1, 1).gflops > 0.0);
    }

    #[test]
    fn the_model_shapes_follow_the_configuration() {
        let m = trainer::TrainerConfig::named_or_file("tiny").expect("tiny").model;
        let s = model_shapes(&m, 8, 1);
        // 8 samples x 24 frames x 16 patches, 64 wide.
        assert_eq!((s[0].m, s[0].n, s[0].k), (3072, 192, 64));
        assert_eq!((s[2].m, s[2].n, s[2].k), (3072, 64, 128));
        // 2 episodes of 4 samples: 16 video frames and 8 + 3 robot frames each.
        assert_eq!(model_shapes(&m, 8, 4)[0].m, 2 * 27 * 16);
    }
}
