//! A network's parameters as one flat f32 vector, with the names and shapes of the
//! candle `VarMap` they mirror (name order), so that the hand-differentiated networks,
//! their gradients and Adam's moments share one layout and checkpoints keep the names.

use candle_core::{Device, Result, Tensor};
use candle_nn::VarMap;
use std::ops::Range;

/// Names, shapes and offsets of a set of parameters, and their values.
#[derive(Debug, Clone, PartialEq)]
pub struct FlatParams {
    names: Vec<String>,
    shapes: Vec<Vec<usize>>,
    offsets: Vec<usize>,
    /// Every parameter, concatenated in name order.
    pub data: Vec<f32>,
}

impl FlatParams {
    /// The layout and current values of `vm`.
    pub fn from_varmap(vm: &VarMap) -> Result<Self> {
        let data = vm.data().lock().expect("varmap lock");
        let mut names: Vec<String> = data.keys().cloned().collect();
        names.sort();
        let mut shapes = Vec::with_capacity(names.len());
        let mut offsets = vec![0];
        let mut values = Vec::new();
        for name in &names {
            let t = data[name].as_tensor();
            shapes.push(t.dims().to_vec());
            values.extend(t.flatten_all()?.to_vec1::<f32>()?);
            offsets.push(values.len());
        }
        Ok(FlatParams { names, shapes, offsets, data: values })
    }

    /// Copies the values of `vm` (same layout) into `data`.
    pub fn read_from(&mut self, vm: &VarMap) -> Result<()> {
        let data = vm.data().lock().expect("varmap lock");
        for (k, name) in self.names.iter().enumerate() {
            let Some(var) = data.get(name) else { candle_core::bail!("no parameter {name} in the VarMap") };
            let v = var.as_tensor().flatten_all()?.to_vec1::<f32>()?;
            if v.len() != self.offsets[k + 1] - self.offsets[k] {
                candle_core::bail!("parameter {name} has {} values, expected {}", v.len(), self.range_of(k).len());
            }
            let r = self.range_of(k);
            self.data[r].copy_from_slice(&v);
        }
        Ok(())
    }

    /// Sets every variable of `vm` to the values in `data`.
    pub fn write_to(&self, vm: &VarMap) -> Result<()> {
        let data = vm.data().lock().expect("varmap lock");
        for (k, name) in self.names.iter().enumerate() {
            let Some(var) = data.get(name) else { candle_core::bail!("no parameter {name} in the VarMap") };
            var.set(&self.tensor_of(&self.data, k)?)?;
        }
        Ok(())
    }

    /// Parameter names in order.
    pub fn names(&self) -> &[String] {
        &self.names
    }

    /// Values in all.
    pub fn len(&self) -> usize {
        self.data.len()
    }

    /// No parameters at all.
    pub fn is_empty(&self) -> bool {
        self.data.is_empty()
    }

    /// Shape of the `k`-th parameter.
    pub fn shape_of(&self, k: usize) -> &[usize] {
        &self.shapes[k]
    }

    /// Offsets of the `k`-th parameter.
    pub fn range_of(&self, k: usize) -> Range<usize> {
        self.offsets[k]..self.offsets[k + 1]
    }

    /// Offsets of the parameter `name`, checked to have `shape`.
    pub fn range(&self, name: &str, shape: &[usize]) -> Result<Range<usize>> {
        let Ok(k) = self.names.binary_search_by(|n| n.as_str().cmp(name)) else {
            candle_core::bail!("no parameter {name}")
        };
        if self.shapes[k] != shape {
            candle_core::bail!("parameter {name} has shape {:?}, expected {shape:?}", self.shapes[k]);
        }
        Ok(self.range_of(k))
    }

    /// The `k`-th parameter's part of `values` (a vector in this layout) as a tensor.
    pub fn tensor_of(&self, values: &[f32], k: usize) -> Result<Tensor> {
        Tensor::from_slice(&values[self.range_of(k)], self.shapes[k].as_slice(), &Device::Cpu)
    }
}
