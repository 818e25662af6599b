//! Runs a kernel compiled for AVX2 where the CPU has it.
//!
//! The workspace builds for the baseline x86-64 (SSE2), where the kernels' loops vectorise
//! four floats wide. [`kernel`] defines a kernel that runs inside a function compiled with
//! AVX2 enabled, so its loops vectorise eight wide. Results are the same bits either way:
//! the kernels' loops are elementwise or sum in one fixed order, and no multiply and add is
//! fused into one rounding (FMA is not enabled).

/// Defines a kernel twice: `$name`, compiled for the baseline and inlined where it is called,
/// and `$wide`, the same body compiled inside a function with AVX2 enabled when this CPU has
/// it, the baseline's otherwise. The body is inlined into the AVX2 function by a direct call
/// to an `#[inline(always)]` function: a closure (or a function passed as a value, through
/// its `FnOnce` shim) is inlined only when the compiler finds it small, and a kernel left out
/// of line runs as compiled for the baseline, four floats wide or one at a time (GELU's
/// backward pass was 22% of a `tiny` training step so; docs/training_speed.md).
macro_rules! kernel {
    (
        $(#[$meta:meta])*
        fn $name:ident / $wide:ident ($($arg:ident: $ty:ty),* $(,)?) $(-> $ret:ty)? $body:block
    ) => {
        $(#[$meta])*
        #[inline(always)]
        fn $name($($arg: $ty),*) $(-> $ret)? $body

        #[doc = concat!("[`", stringify!($name), "`], compiled for AVX2 when this CPU has it.")]
        #[allow(unsafe_code)]
        fn $wide($($arg: $ty),*) $(-> $ret)? {
            #[cfg(target_arch = "x86_64")]
            #[target_feature(enable = "avx2")]
            fn avx2($($arg: $ty),*) $(-> $ret)? {
                $name($($arg),*)
            }
            #[cfg(target_arch = "x86_64")]
            if std::arch::is_x86_feature_detected!("avx2") {
                // SAFETY: `avx2` only needs the CPU to have AVX2, which was checked just above.
                return unsafe { avx2($($arg),*) };
            }
            $name($($arg),*)
        }
    };
}
pub(crate) use kernel;
