//! Floating-point reproducibility across machines: what fixes the bits of every product the
//! planners compute, and which machines share them.
//!
//! Every matmul of training and inference, candle's and the project's own ([`crate::fused`]),
//! runs in the `gemm` crate. Upstream `gemm-common` 0.19 derives the depth `kc` of one reduction
//! block from the L1 data cache it reads from `/sys` at run time (512 on a 32 KiB 8-way L1, 1024
//! on a 48 KiB 12-way one), so every product with K > 512 summed its terms in a CPU-dependent
//! order: the same seed trained other weights on an AMD EPYC than on an Intel Xeon, and the
//! leaderboard's learned rows moved by up to 15 driving-score points. The workspace patches the
//! crate (`vendor/gemm-common`, `[patch.crates-io]` in the root `Cargo.toml`) so that K is cut
//! into `ceil(K / MATMUL_REDUCTION_BLOCK)` blocks of equal depth on every machine; the row and
//! column tiling still follows the machine's L2 and L3, which changes no element's order of
//! summation. The constant is what upstream chose on the Intel machines the committed results
//! were made on, so those results stand.
//!
//! What else could differ, and why it does not on x86-64 with AVX2 + FMA:
//! - **the kernel**: gemm picks its FMA kernel on every CPU with AVX2 + FMA; its AVX-512 kernel
//!   sits behind the `x86-v4` feature, which this workspace does not enable, so Intel AVX-512
//!   machines run the same kernel as AMD AVX2 ones. A CPU without FMA runs the scalar kernel
//!   and gets other bits ([`check`] says so);
//! - **threads**: gemm splits the output, never K, across threads, and the project's own
//!   parallel loops write disjoint rows, so 1, 2 or 3 threads give the same bits (tested);
//! - **candle's CPU kernels**: elementwise ops are plain loops compiled for the baseline target;
//!   its f32 dot products and row sums (softmax, convolutions) pick an AVX2 version at run time
//!   when the CPU has AVX2 and have no AVX-512 version, so every machine of the class runs the
//!   same code;
//! - **libm** (`exp`, `tanh`, `ln` through glibc): glibc picks its FMA variants on every such CPU.
//!
//! On aarch64 the NEON kernels and glibc's aarch64 routines round differently: results are
//! reproducible from one aarch64 machine to another of the same kind but are not expected to
//! equal the committed x86-64 rows. The agent-core `determinism` tests prove the independence
//! from the cache sizes on a single machine by running the same training with another
//! machine's cache parameters ([`CACHE_INFO_ENV`]) and 1, 2 and 3 threads, and pin its digest.

/// Runs `f` compiled for AVX2 where the CPU has it, else as it is: for the project's own
/// elementwise loops (Adam's passes, Polyak averaging, the GRU's gates), which the compiler
/// then vectorises 8 lanes wide instead of the baseline's 4 (Adam's pass over the 0.5 M weights
/// of IQL's networks took 1.6× less time). The bits do not change: every lane does the same
/// IEEE operations in the same order (Rust never fuses a multiply and an add by itself, and
/// LLVM keeps float sums in their order), so machines with and without AVX2 agree on them.
#[inline]
pub fn vectorised<R>(f: impl FnOnce() -> R) -> R {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        #[target_feature(enable = "avx2")]
        fn with_avx2<R>(f: impl FnOnce() -> R) -> R {
            f()
        }
        // SAFETY: the CPU has AVX2 (checked above).
        return unsafe { with_avx2(f) };
    }
    f()
}

/// The largest depth of one reduction block of every blocked f32 product, the same on every
/// machine (products with m ≤ 64 and n ≤ 64 use gemm's fixed 512).
pub const MATMUL_REDUCTION_BLOCK: usize = gemm_common::cache::REPRODUCIBLE_KC;

/// The environment variable that makes the kernels use another machine's cache sizes
/// (`L1_BYTES/WAYS,L2_BYTES/WAYS,L3_BYTES/WAYS`), for tests; read once per process.
pub const CACHE_INFO_ENV: &str = gemm_common::cache::CACHE_INFO_ENV;

/// The tile of gemm's x86-64 FMA f32 kernel (rows × columns of one micro-kernel call).
const FMA_F32_TILE: (usize, usize) = (16, 6);

/// The depth of one reduction block that the blocked kernel uses for an (m × k)·(k × n) f32
/// product with m > 64 or n > 64, on this machine, with its detected (or overridden) caches.
pub fn matmul_reduction_depth(m: usize, n: usize, k: usize) -> usize {
    let (mr, nr) = FMA_F32_TILE;
    gemm_common::cache::kernel_params(m, n, k, mr, nr, std::mem::size_of::<f32>()).kc
}

/// The class of machine whose floating-point results this one shares.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum NumericsClass {
    /// x86-64 with AVX2 and FMA: the committed results' class.
    X86Fma,
    /// x86-64 without FMA: gemm's scalar kernel, other bits.
    X86Scalar,
    /// aarch64 (NEON kernels, other libm rounding).
    Aarch64,
    /// Anything else.
    Other,
}

impl NumericsClass {
    /// This machine's class.
    pub fn detect() -> Self {
        #[cfg(target_arch = "x86_64")]
        {
            if std::arch::is_x86_feature_detected!("avx2")
                && std::arch::is_x86_feature_detected!("fma")
            {
                NumericsClass::X86Fma
            } else {
                NumericsClass::X86Scalar
            }
        }
        #[cfg(target_arch = "aarch64")]
        {
            NumericsClass::Aarch64
        }
        #[cfg(not(any(target_arch = "x86_64", target_arch = "aarch64")))]
        {
            NumericsClass::Other
        }
    }

    /// A short name for logs.
    pub fn name(self) -> &'static str {
        match self {
            NumericsClass::X86Fma => "x86-64 AVX2+FMA",
            NumericsClass::X86Scalar => "x86-64 without FMA",
            NumericsClass::Aarch64 => "aarch64",
            NumericsClass::Other => "other architecture",
        }
    }
}

/// `Ok` when this machine computes the committed results' bits; otherwise the reason, for a
/// warning (training still runs, it is deterministic on this machine, only other bits).
pub fn check() -> Result<(), String> {
    let class = NumericsClass::detect();
    if class != NumericsClass::X86Fma {
        return Err(format!(
            "this machine ({}) rounds differently from x86-64 AVX2+FMA: trained planners will not \
             reproduce the committed rows bit for bit (the Expert's rows will)",
            class.name()
        ));
    }
    Ok(())
}
