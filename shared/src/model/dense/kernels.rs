//! The dense kernels of the hand-differentiated networks: matrix products through the
//! `gemm` crate (the kernels candle itself calls, here into preallocated buffers), the
//! linear layer's forward and backward, ELU with a vectorisable exp, and buffer sizing.

use super::onednn::{self, Operand};
use crate::config::Precision;
use gemm::{Parallelism, gemm};
use std::cell::RefCell;

/// Runs `f` compiled for the widest instruction set this CPU has (AVX-512, AVX2 + FMA, or
/// the baseline), chosen at run time: the loops inlined into `f` vectorise to that width.
/// Callers mark `f` `#[inline(always)]`.
#[inline(always)]
pub fn simd<R>(f: impl FnOnce() -> R) -> R {
    pulp::Arch::new().dispatch(f)
}

/// A view of a row-major matrix, or of its transpose.
#[derive(Debug, Clone, Copy)]
pub struct Mat<'a> {
    data: &'a [f32],
    rows: usize,
    cols: usize,
    row_stride: isize,
    col_stride: isize,
}

impl<'a> Mat<'a> {
    /// The first `rows * cols` values of `data`, row-major.
    pub fn new(data: &'a [f32], rows: usize, cols: usize) -> Self {
        assert!(data.len() >= rows * cols, "matrix of {rows}x{cols} over {} values", data.len());
        Mat { data, rows, cols, row_stride: cols as isize, col_stride: 1 }
    }

    /// The transpose (no copy).
    pub fn t(self) -> Self {
        Mat { rows: self.cols, cols: self.rows, row_stride: self.col_stride, col_stride: self.row_stride, ..self }
    }
}

/// `dst` [m, n] row-major = a b (a [m, k], b [k, n]), or `dst` += a b when `accumulate`.
pub fn matmul(dst: &mut [f32], a: Mat<'_>, b: Mat<'_>, accumulate: bool) {
    assert_eq!(a.cols, b.rows, "inner dimensions of a product");
    let (m, k, n) = (a.rows, a.cols, b.cols);
    assert!(dst.len() >= m * n, "product of {m}x{n} into {} values", dst.len());
    if m == 0 || n == 0 {
        return;
    }
    if k == 0 {
        if !accumulate {
            dst[..m * n].fill(0.0);
        }
        return;
    }
    // SAFETY: every index the kernel touches lies inside the slices: the views were
    // checked to cover rows x cols values (transposing keeps the set of indices) and
    // `dst` holds m x n values with row stride n; `dst` is a unique borrow, so it does
    // not alias `a` or `b`.
    unsafe {
        gemm(
            m,
            n,
            k,
            dst.as_mut_ptr(),
            1,
            n as isize,
            accumulate,
            a.data.as_ptr(),
            a.col_stride,
            a.row_stride,
            b.data.as_ptr(),
            b.col_stride,
            b.row_stride,
            1.0,
            1.0,
            false,
            false,
            false,
            Parallelism::None,
        );
    }
}

/// `dst` = a b (or += when `accumulate`) in `precision`: f32 through [`matmul`], bf16
/// operands with f32 accumulation through oneDNN (the operands rounded to bf16 into
/// buffers this thread reuses). `Bf16` is only ever asked for where oneDNN is available
/// (see [`effective_precision`]); should it not be, the product runs in f32.
pub fn product(precision: Precision, dst: &mut [f32], a: Mat<'_>, b: Mat<'_>, accumulate: bool) {
    match (precision, onednn::onednn()) {
        (Precision::Bf16, Ok(dnn)) => matmul_bf16(dnn, dst, a, b, accumulate),
        _ => matmul(dst, a, b, accumulate),
    }
}

/// Set (to any value) in the environment of a process whose parent on the same machine
/// has already told the user why bf16 falls back to f32 there: the process then logs
/// the reason at debug level, so a run with N worker processes warns once, not N + 1
/// times.
pub const FALLBACK_NOTICE_SHOWN_ENV: &str = "SKEIN_PRECISION_NOTICE_SHOWN";

/// The precision a network of `asked` precision runs in on this machine: `Bf16` only
/// where oneDNN loads and has a bf16 path; otherwise `F32`, and the first time the reason
/// is logged (a warning, or a debug line under [`FALLBACK_NOTICE_SHOWN_ENV`]).
pub fn effective_precision(asked: Precision) -> Precision {
    static NOTICE: std::sync::Once = std::sync::Once::new();
    if asked == Precision::F32 {
        return Precision::F32;
    }
    let why = match onednn::onednn() {
        Ok(dnn) if dnn.has_bf16() => return Precision::Bf16,
        Ok(_) => "this CPU has neither AMX nor AVX512-BF16 for oneDNN".to_string(),
        Err(e) => e.to_string(),
    };
    NOTICE.call_once(|| {
        if std::env::var_os(FALLBACK_NOTICE_SHOWN_ENV).is_some() {
            tracing::debug!("train.precision = \"bf16\": {why}; the products run in f32");
        } else {
            tracing::warn!("train.precision = \"bf16\": {why}; the products run in f32");
        }
    });
    Precision::F32
}

thread_local! {
    /// bf16 copies of the two operands of the thread's last product, and of the output
    /// gradient that a layer's two backward products share (reused, grown, never shrunk).
    static BF16_OPERANDS: RefCell<[Vec<u16>; 2]> = const { RefCell::new([Vec::new(), Vec::new()]) };
    static BF16_DY: RefCell<Vec<u16>> = const { RefCell::new(Vec::new()) };
}

/// The first `rows * cols` values of `m` rounded to bf16 into `buf` (grown as needed;
/// what is there is overwritten, not zeroed first).
fn to_bf16_into<'b>(buf: &'b mut Vec<u16>, m: &Mat<'_>) -> &'b [u16] {
    let src = &m.data[..m.rows * m.cols];
    if buf.len() < src.len() {
        buf.resize(src.len(), 0);
    }
    let dst = &mut buf[..src.len()];
    simd(
        #[inline(always)]
        || {
            for (h, x) in dst.iter_mut().zip(src) {
                *h = onednn::to_bf16(*x);
            }
        },
    );
    dst
}

/// An operand of a bf16 product: an f32 view to round, or a view with its bf16 copy.
#[derive(Clone, Copy)]
enum Bf16Operand<'a> {
    Round(Mat<'a>),
    Rounded(Mat<'a>, &'a [u16]),
}

impl<'a> Bf16Operand<'a> {
    fn mat(&self) -> Mat<'a> {
        match *self {
            Bf16Operand::Round(m) | Bf16Operand::Rounded(m, _) => m,
        }
    }
}

/// A view as a BLAS operand: row-major `data` with leading dimension `ld`, transposed or
/// not.
fn blas_layout(m: &Mat<'_>) -> (bool, usize) {
    if m.col_stride == 1 && m.row_stride as usize >= m.cols.max(1) {
        (false, m.row_stride as usize)
    } else {
        (true, m.col_stride as usize)
    }
}

/// [`matmul`] with the operands rounded to bf16, accumulated in f32 by oneDNN.
fn matmul_bf16(dnn: &onednn::OneDnn, dst: &mut [f32], a: Mat<'_>, b: Mat<'_>, accumulate: bool) {
    matmul_bf16_of(dnn, dst, Bf16Operand::Round(a), Bf16Operand::Round(b), accumulate)
}

/// [`matmul_bf16`] where an operand may come rounded already.
fn matmul_bf16_of(dnn: &onednn::OneDnn, dst: &mut [f32], a: Bf16Operand<'_>, b: Bf16Operand<'_>, accumulate: bool) {
    let (am, bm) = (a.mat(), b.mat());
    assert_eq!(am.cols, bm.rows, "inner dimensions of a product");
    let (m, k, n) = (am.rows, am.cols, bm.cols);
    assert!(dst.len() >= m * n, "product of {m}x{n} into {} values", dst.len());
    if m == 0 || n == 0 || k == 0 {
        return matmul(dst, am, bm, accumulate);
    }
    BF16_OPERANDS.with(|ops| {
        let mut ops = ops.borrow_mut();
        let [ab, bb] = &mut *ops;
        let rounded = |op: Bf16Operand<'_>, buf: &mut Vec<u16>| -> *const u16 {
            match op {
                Bf16Operand::Round(v) => to_bf16_into(buf, &v).as_ptr(),
                Bf16Operand::Rounded(v, h) => {
                    assert!(h.len() >= v.rows * v.cols, "a bf16 operand of {} values for {}", h.len(), v.rows * v.cols);
                    h.as_ptr()
                }
            }
        };
        let (pa, pb) = (rounded(a, ab), rounded(b, bb));
        let ((ta, lda), (tb, ldb)) = (blas_layout(&am), blas_layout(&bm));
        // SAFETY: `pa` and `pb` point at the views' rows x cols values in bf16, in the
        // views' own layout (a view covers exactly its first rows x cols values), which
        // the (transposed, leading dimension) pairs describe; the buffers are not touched
        // until the call returns; `dst` holds m x n values and is a unique borrow, apart
        // from the operands.
        unsafe {
            dnn.gemm_bf16(
                (m, n, k),
                Operand { data: pa, transposed: ta, ld: lda },
                Operand { data: pb, transposed: tb, ld: ldb },
                dst.as_mut_ptr(),
                accumulate,
            );
        }
    });
}

/// A contiguous part of a gradient vector laid out as the parameters: the values of the
/// parameter offsets `base..base + len`. Disjoint parts can be filled in parallel.
#[derive(Debug)]
pub struct Grads<'a> {
    data: &'a mut [f32],
    base: usize,
}

impl<'a> Grads<'a> {
    /// The whole vector.
    pub fn all(data: &'a mut [f32]) -> Self {
        Grads { data, base: 0 }
    }

    /// The values at parameter offsets `r` (which must lie inside this part).
    pub fn at(&mut self, r: std::ops::Range<usize>) -> &mut [f32] {
        assert!(r.start >= self.base, "offsets {r:?} below this part ({})", self.base);
        &mut self.data[r.start - self.base..r.end - self.base]
    }

    /// This part cut at parameter offset `at`.
    pub fn split_off(self, at: usize) -> (Grads<'a>, Grads<'a>) {
        assert!(at >= self.base && at <= self.base + self.data.len(), "cut at {at} outside this part");
        let base = self.base;
        let (a, b) = self.data.split_at_mut(at - base);
        (Grads { data: a, base }, Grads { data: b, base: at })
    }

    /// Disjoint parts for the offset ranges given (`None` gives `None`); panics if two
    /// ranges overlap.
    pub fn split_many<const K: usize>(self, ranges: &[Option<std::ops::Range<usize>>; K]) -> [Option<Grads<'a>>; K] {
        let mut order: [usize; K] = std::array::from_fn(|k| k);
        order.sort_by_key(|&k| ranges[k].as_ref().map_or(usize::MAX, |r| r.start));
        let mut out: [Option<Grads<'a>>; K] = std::array::from_fn(|_| None);
        let mut rest = self;
        for k in order {
            let Some(r) = &ranges[k] else { continue };
            let (_, tail) = rest.split_off(r.start);
            let (part, tail) = tail.split_off(r.end);
            out[k] = Some(part);
            rest = tail;
        }
        out
    }
}

/// A linear layer's parameters inside a flat parameter vector: `w` [out, in] (torch's
/// and candle's layout), `b` [out].
#[derive(Debug, Clone)]
pub struct LinearSlot {
    /// Offset range of the weight.
    pub w: std::ops::Range<usize>,
    /// Offset range of the bias, if any.
    pub b: Option<std::ops::Range<usize>>,
    /// Input width.
    pub in_dim: usize,
    /// Output width.
    pub out_dim: usize,
    /// The arithmetic of its products.
    pub precision: Precision,
}

impl LinearSlot {
    /// y [rows, out] = x [rows, in] W^T + b.
    pub fn forward(&self, params: &[f32], x: &[f32], rows: usize, y: &mut [f32]) {
        self.forward_act(params, x, rows, y, false);
    }

    /// y = x W^T + b, then ELU when `elu`: the bias and the activation in one pass.
    pub fn forward_act(&self, params: &[f32], x: &[f32], rows: usize, y: &mut [f32], elu: bool) {
        let (i, o) = (self.in_dim, self.out_dim);
        let w = Mat::new(&params[self.w.clone()], o, i).t();
        product(self.precision, &mut y[..rows * o], Mat::new(x, rows, i), w, false);
        self.bias_act(params, rows, y, elu);
    }

    /// [`Self::forward_act`] that, in bf16, leaves x rounded to bf16 in `x16` for
    /// [`Self::backward_kept`] (the same product, rounded once instead of twice).
    #[allow(clippy::too_many_arguments)]
    pub fn forward_act_keeping(
        &self,
        params: &[f32],
        x: &[f32],
        rows: usize,
        y: &mut [f32],
        elu: bool,
        x16: &mut Vec<u16>,
    ) {
        let (i, o) = (self.in_dim, self.out_dim);
        let (x_m, w) = (Mat::new(x, rows, i), Mat::new(&params[self.w.clone()], o, i).t());
        match (self.precision, onednn::onednn()) {
            (Precision::Bf16, Ok(dnn)) => {
                let x16 = to_bf16_into(x16, &x_m);
                matmul_bf16_of(dnn, &mut y[..rows * o], Bf16Operand::Rounded(x_m, x16), Bf16Operand::Round(w), false);
            }
            _ => product(self.precision, &mut y[..rows * o], x_m, w, false),
        }
        self.bias_act(params, rows, y, elu);
    }

    /// y += b, then ELU when `elu`, in one pass over the first `rows` rows of y.
    fn bias_act(&self, params: &[f32], rows: usize, y: &mut [f32], elu: bool) {
        let o = self.out_dim;
        let y = &mut y[..rows * o];
        let b = self.b.as_ref().map(|b| &params[b.clone()]);
        simd(
            #[inline(always)]
            || {
                for row in y.chunks_exact_mut(o) {
                    match (b, elu) {
                        (Some(b), true) => {
                            for (v, bv) in row.iter_mut().zip(b) {
                                *v = elu_of(*v + bv);
                            }
                        }
                        (Some(b), false) => {
                            for (v, bv) in row.iter_mut().zip(b) {
                                *v += bv;
                            }
                        }
                        (None, true) => {
                            for v in row.iter_mut() {
                                *v = elu_of(*v);
                            }
                        }
                        (None, false) => {}
                    }
                }
            },
        )
    }

    /// Accumulates dW += dy^T x and db += Σ_rows dy into `grads`, and writes dx = dy W
    /// when asked.
    pub fn backward(
        &self,
        params: &[f32],
        x: &[f32],
        rows: usize,
        dy: &[f32],
        grads: &mut Grads<'_>,
        dx: Option<&mut [f32]>,
    ) {
        self.backward_kept(params, (x, &[]), rows, dy, grads, dx)
    }

    /// [`Self::backward`] after [`Self::forward_act_keeping`] on the same x: `x.1` is
    /// x rounded to bf16 there (ignored in f32; rounded afresh when it is too short).
    pub fn backward_kept(
        &self,
        params: &[f32],
        x: (&[f32], &[u16]),
        rows: usize,
        dy: &[f32],
        grads: &mut Grads<'_>,
        dx: Option<&mut [f32]>,
    ) {
        let (x, x16) = x;
        let (i, o) = (self.in_dim, self.out_dim);
        let dy = &dy[..rows * o];
        if let Some(b) = &self.b {
            add_rows(grads.at(b.clone()), dy);
        }
        let (dy_m, x_m, w_m) = (Mat::new(dy, rows, o), Mat::new(x, rows, i), Mat::new(&params[self.w.clone()], o, i));
        if let (Precision::Bf16, Ok(dnn)) = (self.precision, onednn::onednn()) {
            // dy rounded once for both products; x as the forward rounded it.
            let x_op = if x16.len() >= rows * i { Bf16Operand::Rounded(x_m, x16) } else { Bf16Operand::Round(x_m) };
            return BF16_DY.with(|buf| {
                let mut buf = buf.borrow_mut();
                let dy16 = to_bf16_into(&mut buf, &dy_m);
                let dw = grads.at(self.w.clone());
                matmul_bf16_of(dnn, dw, Bf16Operand::Rounded(dy_m.t(), dy16), x_op, true);
                if let Some(dx) = dx {
                    let dx = &mut dx[..rows * i];
                    matmul_bf16_of(dnn, dx, Bf16Operand::Rounded(dy_m, dy16), Bf16Operand::Round(w_m), false);
                }
            });
        }
        product(self.precision, grads.at(self.w.clone()), dy_m.t(), x_m, true);
        if let Some(dx) = dx {
            product(self.precision, &mut dx[..rows * i], dy_m, w_m, false);
        }
    }
}

const LOG2E: f32 = std::f32::consts::LOG2_E;
const LN2_HI: f32 = 0.693_359_4;
const LN2_LO: f32 = -2.121_944_4e-4;

/// e^x for x <= 0 (inputs below -87 give e^-87), within ~2 ulp: Cephes' expf with the
/// rounding done by the 1.5 * 2^23 trick, so that a loop over it vectorises (libm's
/// expf does not, and ELU spends most of its time there).
#[inline(always)]
pub fn exp_nonpositive(x: f32) -> f32 {
    let x = x.clamp(-87.0, 0.0);
    const MAGIC: f32 = 12_582_912.0;
    let t = x * LOG2E + MAGIC;
    let n = t - MAGIC;
    let r = x - n * LN2_HI - n * LN2_LO;
    let p = 1.987_569_1e-4f32;
    let p = p * r + 1.398_199_9e-3;
    let p = p * r + 8.333_452e-3;
    let p = p * r + 4.166_579_6e-2;
    let p = p * r + 0.166_666_66;
    let p = p * r + 0.5;
    let e = p * r * r + r + 1.0;
    let bits = (t.to_bits() as i32 - MAGIC.to_bits() as i32 + 127) << 23;
    e * f32::from_bits(bits as u32)
}

/// ln(1 + u) for u in [0, 1] (within ~2e-7): 2 atanh(s) with s = u / (2 + u) <= 1/3,
/// summed to s^13; no cancellation near 0 and, unlike libm's log1pf, vectorisable.
#[inline(always)]
pub fn ln_1p_unit(u: f32) -> f32 {
    let s = u / (2.0 + u);
    let s2 = s * s;
    let p = 1.0 / 13.0f32;
    let p = p * s2 + 1.0 / 11.0;
    let p = p * s2 + 1.0 / 9.0;
    let p = p * s2 + 1.0 / 7.0;
    let p = p * s2 + 1.0 / 5.0;
    let p = p * s2 + 1.0 / 3.0;
    let p = p * s2 + 1.0;
    2.0 * s * p
}

/// softplus(x) = ln(1 + e^x) = max(x, 0) + ln(1 + e^{-|x|}), vectorisable.
#[inline(always)]
pub fn softplus(x: f32) -> f32 {
    x.max(0.0) + ln_1p_unit(exp_nonpositive(-x.abs()))
}

/// ln x for a positive normal float (x = m 2^e, m in [√½, √2)), vectorisable; relative
/// error ~1e-7. Not for 0, subnormals, infinities or NaN.
#[inline(always)]
pub fn ln_positive(x: f32) -> f32 {
    let bits = x.to_bits();
    let mut e = ((bits >> 23) & 0xff) as i32 - 127;
    let mut m = f32::from_bits((bits & 0x007f_ffff) | 0x3f80_0000);
    if m > std::f32::consts::SQRT_2 {
        m *= 0.5;
        e += 1;
    }
    e as f32 * LN2_HI + (ln_1p_unit(m - 1.0) + e as f32 * LN2_LO)
}

/// tanh x = sign(x) (1 - e^{-2|x|}) / (1 + e^{-2|x|}), vectorisable; absolute error
/// ~1e-7 (libm's tanhf is a scalar call through expm1f).
#[inline(always)]
pub fn tanh(x: f32) -> f32 {
    let e = exp_nonpositive(-2.0 * x.abs());
    ((1.0 - e) / (1.0 + e)).copysign(x)
}

/// The logistic sigmoid 1 / (1 + e^{-x}), vectorisable.
#[inline(always)]
pub fn sigmoid(x: f32) -> f32 {
    let e = exp_nonpositive(-x.abs());
    let r = 1.0 / (1.0 + e);
    if x >= 0.0 { r } else { e * r }
}

/// ELU (α = 1): x for x > 0, e^x - 1 otherwise, as max(x, 0) + (e^min(x, 0) - 1): for
/// x > 0 the second term is exactly 0 (`exp_nonpositive(0) = 1`), for x <= 0 the first
/// is, so the values are the select's, bit for bit (NaN stays NaN).
///
/// Written as the select `if x > 0 { x } else { e }`, a loop that stores the result
/// over its input (`*v = elu_of(*v)`) keeps the positive lanes as they are, and LLVM
/// vectorises that on AVX2 to a masked store of the negative lanes (`vmaskmovps`),
/// microcoded and slow on AMD's cores; the sum is a new value in every lane, a plain
/// store.
#[inline(always)]
pub fn elu_of(x: f32) -> f32 {
    let e = exp_nonpositive(x) - 1.0;
    (if x > 0.0 { x } else { 0.0 }) + e
}

/// ELU (α = 1) in place: x for x > 0, e^x - 1 otherwise.
pub fn elu_inplace(v: &mut [f32]) {
    simd(
        #[inline(always)]
        || {
            for x in v {
                *x = elu_of(*x);
            }
        },
    )
}

/// dy *= elu'(x) given y = elu(x): 1 where y > 0, y + 1 otherwise.
pub fn elu_backward_inplace(dy: &mut [f32], y: &[f32]) {
    simd(
        #[inline(always)]
        || {
            for (d, &y) in dy.iter_mut().zip(y) {
                *d *= if y > 0.0 { 1.0 } else { y + 1.0 };
            }
        },
    )
}

/// acc[c] += Σ_rows m[row][c] for `m` of rows of acc.len() values.
pub fn add_rows(acc: &mut [f32], m: &[f32]) {
    let w = acc.len();
    simd(
        #[inline(always)]
        || {
            for row in m.chunks_exact(w) {
                for (a, v) in acc.iter_mut().zip(row) {
                    *a += v;
                }
            }
        },
    )
}

/// dst += src.
pub fn add_into(dst: &mut [f32], src: &[f32]) {
    simd(
        #[inline(always)]
        || {
            for (d, s) in dst.iter_mut().zip(src) {
                *d += s;
            }
        },
    )
}

/// Grows `v` to at least `n` values (never shrinks, so buffers stop allocating after
/// the largest batch) and returns its first `n`.
pub fn sized(v: &mut Vec<f32>, n: usize) -> &mut [f32] {
    if v.len() < n {
        v.resize(n, 0.0);
    }
    &mut v[..n]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn elu_as_a_sum_is_the_select_bit_for_bit() {
        let select = |x: f32| if x > 0.0 { x } else { exp_nonpositive(x) - 1.0 };
        let mut xs = vec![0.0, -0.0, f32::MIN_POSITIVE, -f32::MIN_POSITIVE, 1e-40, -1e-40, f32::INFINITY];
        xs.extend([f32::NEG_INFINITY, f32::MAX, f32::MIN, -87.0, -88.0, -1000.0, 1.0, -1.0]);
        xs.extend((-20_000..20_000).map(|i| i as f32 * 1e-3));
        for x in xs {
            assert_eq!(elu_of(x).to_bits(), select(x).to_bits(), "elu({x:e})");
        }
        assert!(elu_of(f32::NAN).is_nan());
        let mut v: Vec<f32> = (-300..300).map(|i| i as f32 * 0.01).collect();
        let want: Vec<u32> = v.iter().map(|&x| select(x).to_bits()).collect();
        elu_inplace(&mut v);
        assert_eq!(v.iter().map(|x| x.to_bits()).collect::<Vec<_>>(), want);
    }

    #[test]
    fn exp_matches_libm_over_the_negative_range() {
        let mut worst = 0f32;
        for k in 0..200_000 {
            let x = -87.0 * k as f32 / 200_000.0;
            let (a, b) = (exp_nonpositive(x), x.exp());
            worst = worst.max((a - b).abs() / b.max(f32::MIN_POSITIVE));
        }
        assert!(worst < 4e-7, "relative error {worst}");
        assert_eq!(exp_nonpositive(-1000.0), exp_nonpositive(-87.0));
        assert_eq!(exp_nonpositive(0.0), 1.0);
    }

    #[test]
    fn softplus_and_sigmoid_match_their_definitions() {
        for k in -4000..=4000 {
            let x = k as f32 / 100.0;
            let (sp, sg) = ((x as f64).exp().ln_1p(), 1.0 / (1.0 + (-x as f64).exp()));
            assert!((softplus(x) as f64 - sp).abs() < 3e-7 * (1.0 + sp), "softplus({x}) = {} vs {sp}", softplus(x));
            assert!((sigmoid(x) as f64 - sg).abs() < 3e-7, "sigmoid({x})");
        }
        assert!(ln_1p_unit(1e-9) > 0.0 && (ln_1p_unit(1.0) - std::f32::consts::LN_2).abs() < 2e-7);
    }

    #[test]
    fn ln_and_tanh_match_libm() {
        let mut worst_ln = 0f64;
        for k in 0..100_000 {
            // 1e-6 .. 1e6, log-uniformly.
            let x = 10f64.powf(-6.0 + 12.0 * k as f64 / 100_000.0) as f32;
            let err = (ln_positive(x) as f64 - (x as f64).ln()).abs() / (x as f64).ln().abs().max(1.0);
            worst_ln = worst_ln.max(err);
        }
        assert!(worst_ln < 3e-7, "ln relative error {worst_ln}");
        assert_eq!(ln_positive(1.0), 0.0);
        let mut worst_tanh = 0f64;
        for k in -100_000..=100_000 {
            let x = k as f32 / 2000.0;
            worst_tanh = worst_tanh.max((tanh(x) as f64 - (x as f64).tanh()).abs());
        }
        assert!(worst_tanh < 2e-7, "tanh absolute error {worst_tanh}");
        assert_eq!(tanh(0.0), 0.0);
        assert_eq!(tanh(100.0), 1.0);
        assert_eq!(tanh(-100.0), -1.0);
    }

    #[test]
    fn matmul_of_transposed_views() {
        // a [2, 3], b [3, 2].
        let a = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0];
        let b = [7.0, 8.0, 9.0, 10.0, 11.0, 12.0];
        let mut c = [0.0; 4];
        matmul(&mut c, Mat::new(&a, 2, 3), Mat::new(&b, 3, 2), false);
        assert_eq!(c, [58.0, 64.0, 139.0, 154.0]);
        // a^T a [3, 3] accumulated onto ones.
        let mut d = [1.0; 9];
        matmul(&mut d, Mat::new(&a, 2, 3).t(), Mat::new(&a, 2, 3), true);
        assert_eq!(d, [18.0, 23.0, 28.0, 23.0, 30.0, 37.0, 28.0, 37.0, 46.0]);
    }
}
