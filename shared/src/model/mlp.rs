//! A multilayer perceptron with ELU between layers.

use super::affine::Affine;
use super::elu::elu;
use candle_core::{Result, Tensor};
use candle_nn::VarBuilder;

/// Linear layers `dims[0] -> dims[1] -> ... -> dims[n]`, ELU after every hidden layer
/// (and after the last one too when `elu_out`).
#[derive(Debug, Clone)]
pub struct Mlp {
    layers: Vec<Affine>,
    elu_out: bool,
}

impl Mlp {
    /// Builds the layers under `vb` as `l0`, `l1`, ....
    pub fn new(dims: &[usize], elu_out: bool, vb: VarBuilder) -> Result<Self> {
        let layers = dims
            .windows(2)
            .enumerate()
            .map(|(k, w)| Affine::new(w[0], w[1], vb.pp(format!("l{k}"))))
            .collect::<Result<_>>()?;
        Ok(Mlp { layers, elu_out })
    }

    /// Applies the layers to `x` [.., dims[0]].
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let mut h = x.clone();
        let last = self.layers.len() - 1;
        for (k, l) in self.layers.iter().enumerate() {
            h = l.forward(&h)?;
            if k < last || self.elu_out {
                h = elu(&h)?;
            }
        }
        Ok(h)
    }
}
