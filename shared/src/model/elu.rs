//! ELU (α = 1) as one fused candle op with its backward: candle's own ELU backward is
//! several element-wise passes, and ELU runs after every hidden layer.
//! elu(x) = x for x > 0, e^x - 1 otherwise; d elu / dx = 1 for x > 0, elu(x) + 1 otherwise.

use candle_core::{CpuStorage, CustomOp1, CustomOp2, Layout, Result, Shape, Tensor};

struct Elu;
struct EluGrad;

fn contiguous<'a, T>(v: &'a [T], l: &Layout) -> Result<&'a [T]> {
    match l.contiguous_offsets() {
        Some((a, b)) => Ok(&v[a..b]),
        None => candle_core::bail!("skein-elu needs a contiguous input"),
    }
}

impl CustomOp1 for Elu {
    fn name(&self) -> &'static str {
        "skein-elu"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let out = match s {
            CpuStorage::F32(v) => {
                CpuStorage::F32(contiguous(v, l)?.iter().map(|&x| if x > 0.0 { x } else { x.exp_m1() }).collect())
            }
            CpuStorage::F64(v) => {
                CpuStorage::F64(contiguous(v, l)?.iter().map(|&x| if x > 0.0 { x } else { x.exp_m1() }).collect())
            }
            _ => candle_core::bail!("skein-elu supports f32 and f64"),
        };
        Ok((out, l.shape().clone()))
    }

    fn bwd(&self, _arg: &Tensor, res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        Ok(Some(grad.contiguous()?.apply_op2_no_bwd(&res.contiguous()?, &EluGrad)?))
    }
}

impl CustomOp2 for EluGrad {
    fn name(&self) -> &'static str {
        "skein-elu-grad"
    }

    /// s1: the incoming gradient, s2: elu(x) (positive exactly where x > 0).
    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        let out = match (s1, s2) {
            (CpuStorage::F32(g), CpuStorage::F32(y)) => CpuStorage::F32(
                contiguous(g, l1)?
                    .iter()
                    .zip(contiguous(y, l2)?)
                    .map(|(&g, &y)| if y > 0.0 { g } else { g * (y + 1.0) })
                    .collect(),
            ),
            (CpuStorage::F64(g), CpuStorage::F64(y)) => CpuStorage::F64(
                contiguous(g, l1)?
                    .iter()
                    .zip(contiguous(y, l2)?)
                    .map(|(&g, &y)| if y > 0.0 { g } else { g * (y + 1.0) })
                    .collect(),
            ),
            _ => candle_core::bail!("skein-elu-grad supports f32 and f64 of one dtype"),
        };
        Ok((out, l1.shape().clone()))
    }
}

/// ELU with α = 1, fused forward and backward.
pub fn elu(x: &Tensor) -> Result<Tensor> {
    x.contiguous()?.apply_op1(Elu)
}
