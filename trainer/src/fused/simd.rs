//! Runs a kernel compiled for AVX2 where the CPU has it.
//!
//! The workspace builds for the baseline x86-64 (SSE2), where the kernels' loops vectorise
//! four floats wide. [`wide`] runs a closure inside a function compiled with AVX2 enabled,
//! so the loops inlined into it vectorise eight wide. Results are the same bits either way:
//! the kernels' loops are elementwise or sum in one fixed order, and no multiply and add is
//! fused into one rounding (FMA is not enabled).

#![allow(unsafe_code)]

/// `f()`, compiled for AVX2 when this CPU has it. `f` must be a closure whose work is
/// inlined into it (the kernels' per-row bodies are `#[inline(always)]`), or it runs as
/// compiled for the baseline.
#[inline(always)]
pub fn wide<R>(f: impl FnOnce() -> R) -> R {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: `avx2` only needs the CPU to have AVX2, which was checked just above.
        return unsafe { avx2(f) };
    }
    f()
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn avx2<R>(f: impl FnOnce() -> R) -> R {
    f()
}
