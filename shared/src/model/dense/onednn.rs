//! oneDNN's bf16 matrix product, loaded at run time: `dnnl_gemm_bf16bf16f32` (bf16
//! operands, f32 accumulation and output), which oneDNN runs on the CPU's matrix engine
//! (AMX) where it has one and the process may use it, else on AVX512-BF16.
//!
//! The library is opened with `dlopen` (`libloading`) the first time a product asks for
//! it, not linked: a machine without `libdnnl.so.2` (Debian's `libdnnl2.6`, pulled in by
//! `libdnnl-dev`) builds and runs skein unchanged, on the `gemm` crate's f32 kernels, and
//! says so once. `SKEIN_NO_ONEDNN=1` forces that fallback (tests, comparisons).
//!
//! Debian's build threads with OpenMP: each product runs on the calling thread only
//! (`omp_set_num_threads(1)` on it), because the learner already splits a minibatch into
//! `train.learner_shards` shards over its `train.learner_threads` threads.

use std::ffi::{c_char, c_int};
use std::sync::OnceLock;

/// `dnnl_gemm_bf16bf16f32`: row-major C = alpha op(A) op(B) + beta C with bf16 A and B
/// (their bits as u16), f32 C.
type GemmBf16 = unsafe extern "C" fn(
    transa: c_char,
    transb: c_char,
    m: i64,
    n: i64,
    k: i64,
    alpha: f32,
    a: *const u16,
    lda: i64,
    b: *const u16,
    ldb: i64,
    beta: f32,
    c: *mut f32,
    ldc: i64,
) -> c_int;

/// `omp_set_num_threads` of the OpenMP runtime oneDNN was built with.
type OmpSetNumThreads = unsafe extern "C" fn(n: c_int);

/// `dnnl_get_effective_cpu_isa`: the instruction set oneDNN dispatches to (a bit mask of
/// `dnnl_cpu_isa_t`).
type EffectiveIsa = unsafe extern "C" fn() -> c_int;

/// `dnnl_cpu_isa_avx512_core_amx` of oneDNN 2.6's `dnnl_types.h`.
const ISA_AVX512_CORE_AMX: c_int = 0x3e7;
/// `dnnl_cpu_isa_avx512_core_bf16`.
const ISA_AVX512_CORE_BF16: c_int = 0xe7;

/// The loaded library and its entry points (valid while `_lib` lives, which is forever:
/// it sits in a static).
pub struct OneDnn {
    _lib: libloading::Library,
    _omp: Option<libloading::Library>,
    gemm_bf16: GemmBf16,
    omp_set_num_threads: Option<OmpSetNumThreads>,
    isa: c_int,
}

/// Why oneDNN is not used, or the library.
static ONEDNN: OnceLock<Result<OneDnn, String>> = OnceLock::new();

/// oneDNN, opened on first use; `Err` says why it is not available.
pub fn onednn() -> Result<&'static OneDnn, &'static str> {
    ONEDNN.get_or_init(open).as_ref().map_err(|e| e.as_str())
}

fn open() -> Result<OneDnn, String> {
    if std::env::var_os("SKEIN_NO_ONEDNN").is_some_and(|v| v != "0") {
        return Err("SKEIN_NO_ONEDNN is set".into());
    }
    // SAFETY: loading a shared library runs its initialisers; libdnnl's and libgomp's
    // are the C/C++ runtime's own and have no preconditions on the caller.
    let lib = unsafe { libloading::Library::new("libdnnl.so.2") }
        .map_err(|e| format!("libdnnl.so.2 is not installed ({e}); install libdnnl-dev"))?;
    // SAFETY: the symbols are oneDNN 2.x's public C API with the signatures above
    // (dnnl.h; `dnnl_gemm_bf16bf16f32` as oneDNN's own tests declare it).
    let (gemm_bf16, isa) = unsafe {
        let bf16: GemmBf16 = *lib.get::<GemmBf16>(b"dnnl_gemm_bf16bf16f32\0").map_err(|e| e.to_string())?;
        let isa: EffectiveIsa = *lib.get::<EffectiveIsa>(b"dnnl_get_effective_cpu_isa\0").map_err(|e| e.to_string())?;
        (bf16, isa())
    };
    // SAFETY: as above; libgomp is already loaded as libdnnl's dependency.
    let omp = unsafe { libloading::Library::new("libgomp.so.1") }.ok();
    // SAFETY: `omp_set_num_threads(int)` is OpenMP's C API.
    let omp_set_num_threads =
        omp.as_ref().and_then(|l| unsafe { l.get::<OmpSetNumThreads>(b"omp_set_num_threads\0").ok().map(|s| *s) });
    Ok(OneDnn { _lib: lib, _omp: omp, gemm_bf16, omp_set_num_threads, isa })
}

/// A matrix operand as BLAS sees it: row-major data, transposed or not, leading dimension.
#[derive(Debug, Clone, Copy)]
pub struct Operand<T> {
    pub data: *const T,
    pub transposed: bool,
    pub ld: usize,
}

impl OneDnn {
    /// The instruction set oneDNN dispatches to, by `dnnl_cpu_isa_t`'s name.
    pub fn isa_name(&self) -> &'static str {
        match self.isa {
            i if i & ISA_AVX512_CORE_AMX == ISA_AVX512_CORE_AMX => "avx512_core_amx",
            i if i & ISA_AVX512_CORE_BF16 == ISA_AVX512_CORE_BF16 => "avx512_core_bf16",
            0x67 => "avx512_core_vnni",
            0x27 => "avx512_core",
            0x7 => "avx2",
            _ => "other",
        }
    }

    /// Whether oneDNN has a native bf16 path here (AMX or AVX512-BF16).
    pub fn has_bf16(&self) -> bool {
        self.isa & ISA_AVX512_CORE_BF16 == ISA_AVX512_CORE_BF16
    }

    fn one_thread(&self) {
        if let Some(f) = self.omp_set_num_threads {
            // SAFETY: sets the calling thread's OpenMP thread count; no other effect.
            unsafe { f(1) }
        }
    }

    /// c [m, n] row-major (leading dimension n) = a b, or += a b when `accumulate`, with
    /// bf16 operands and f32 accumulation and output; `(m, n, k)` = `dims`.
    ///
    /// # Safety
    /// `a` must point at m x k values laid out as its flags say (k x m when transposed),
    /// `b` at k x n (n x k), `c` at m x n writable values not aliasing either.
    pub unsafe fn gemm_bf16(
        &self,
        dims: (usize, usize, usize),
        a: Operand<u16>,
        b: Operand<u16>,
        c: *mut f32,
        accumulate: bool,
    ) {
        let (m, n, k) = dims;
        self.one_thread();
        let t = |o: bool| if o { b'T' as c_char } else { b'N' as c_char };
        let beta = if accumulate { 1.0 } else { 0.0 };
        // SAFETY: the caller's contract.
        let status = unsafe {
            (self.gemm_bf16)(
                t(a.transposed),
                t(b.transposed),
                m as i64,
                n as i64,
                k as i64,
                1.0,
                a.data,
                a.ld as i64,
                b.data,
                b.ld as i64,
                beta,
                c,
                n as i64,
            )
        };
        assert_eq!(status, 0, "dnnl_gemm_bf16bf16f32({m}, {n}, {k}) failed with status {status}");
    }
}

/// `x` rounded to bf16 (round to nearest even; NaN stays NaN), as its bits.
#[inline(always)]
pub fn to_bf16(x: f32) -> u16 {
    let b = x.to_bits();
    if x.is_nan() {
        return ((b >> 16) | 0x40) as u16;
    }
    let round = 0x7fff + ((b >> 16) & 1);
    (b.wrapping_add(round) >> 16) as u16
}

/// The f32 of bf16 bits.
#[inline(always)]
pub fn from_bf16(h: u16) -> f32 {
    f32::from_bits((h as u32) << 16)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bf16_rounds_to_nearest_even_and_keeps_nan_and_infinity() {
        assert_eq!(from_bf16(to_bf16(1.0)), 1.0);
        // 1 + 2^-8 is halfway between 1 and 1 + 2^-7: ties go to the even one, 1.
        assert_eq!(from_bf16(to_bf16(1.0 + 2f32.powi(-8))), 1.0);
        assert_eq!(from_bf16(to_bf16(1.0 + 3.0 * 2f32.powi(-8))), 1.0 + 2f32.powi(-6));
        assert!(from_bf16(to_bf16(f32::NAN)).is_nan());
        assert_eq!(from_bf16(to_bf16(f32::INFINITY)), f32::INFINITY);
        let x = 0.123_456_79_f32;
        assert!((from_bf16(to_bf16(x)) - x).abs() <= x * 2f32.powi(-8));
    }
}
