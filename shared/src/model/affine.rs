//! A linear layer y = x W^T + b computed as one product [x, 1] [W^T; b], so that its
//! backward is all matrix products: candle's broadcast bias add reduces the bias gradient
//! over the batch with a slow strided sum, which dominated the learner step.

use candle_core::{D, DType, Result, Tensor};
use candle_nn::{Linear, VarBuilder};

/// A linear layer with the parameters of `candle_nn::Linear` (`weight` [out, in], `bias`
/// [out]), so checkpoints and parameter counts are those of the usual layer.
#[derive(Debug, Clone)]
pub struct Affine {
    weight: Tensor,
    bias: Option<Tensor>,
}

impl Affine {
    /// With bias, initialised as `candle_nn::linear`.
    pub fn new(in_dim: usize, out_dim: usize, vb: VarBuilder) -> Result<Self> {
        let l = candle_nn::linear(in_dim, out_dim, vb)?;
        Ok(Self::from_linear(&l))
    }

    /// Without bias.
    pub fn no_bias(in_dim: usize, out_dim: usize, vb: VarBuilder) -> Result<Self> {
        let l = candle_nn::linear_no_bias(in_dim, out_dim, vb)?;
        Ok(Self::from_linear(&l))
    }

    fn from_linear(l: &Linear) -> Self {
        Affine { weight: l.weight().clone(), bias: l.bias().cloned() }
    }

    /// y = x W^T + b for x [.., in].
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let dims = x.dims().to_vec();
        let in_dim = *dims.last().expect("at least one dim");
        let rows = x.elem_count() / in_dim.max(1);
        let x2 = x.reshape((rows, in_dim))?;
        let y = match &self.bias {
            Some(b) => {
                let ones = Tensor::ones((rows, 1), x.dtype(), x.device())?;
                let xa = Tensor::cat(&[&x2, &ones], 1)?;
                let wa = Tensor::cat(&[&self.weight.t()?, &b.unsqueeze(0)?], 0)?;
                xa.matmul(&wa)?
            }
            None => x2.matmul(&self.weight.t()?)?,
        };
        let mut out = dims;
        *out.last_mut().expect("at least one dim") = y.dim(D::Minus1)?;
        y.reshape(out)
    }

    /// The parameters' dtype.
    pub fn dtype(&self) -> DType {
        self.weight.dtype()
    }
}
