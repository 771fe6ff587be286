//! The leaf modules, with torch's parameter layout (a `Linear` weight is `[out, in]`) so that a
//! state dict loads and saves without any transposition: `Linear`, `LayerNorm`, `Conv2d`,
//! torchvision's `FrozenBatchNorm2d` and torch's `MultiheadAttention` (packed `in_proj`).

use std::collections::BTreeMap;

use burn::tensor::activation;
use burn::tensor::module::conv2d;
use burn::tensor::ops::ConvOptions;
use burn::tensor::{Bool, Device, Tensor};

use crate::error::{ActError, Result};
use crate::weights::{RawTensor, StateDict};

/// Reads tensors of a state dict onto a device.
pub struct Loader<'a> {
    /// The state dict.
    pub dict: &'a StateDict,
    /// Where tensors go.
    pub device: Device,
    /// The file the state dict came from (for errors).
    pub path: &'a std::path::Path,
    /// Flat tensors that take the place of the state dict's values (their shapes still come
    /// from `dict`): a model built from them is a function of them, so that autodiff reaches
    /// them (what `train::ActParams` does). `None` reads the values of `dict`.
    pub live: Option<&'a BTreeMap<String, Tensor<1>>>,
}

impl<'a> Loader<'a> {
    /// A loader of `dict`'s values onto `device`.
    pub fn new(dict: &'a StateDict, device: Device, path: &'a std::path::Path) -> Self {
        Self {
            dict,
            device,
            path,
            live: None,
        }
    }

    /// The tensor `key`, of rank `D`.
    ///
    /// # Errors
    /// [`ActError::Weights`] when it is missing or of another rank.
    pub fn get<const D: usize>(&self, key: &str) -> Result<Tensor<D>> {
        let raw = self
            .dict
            .get(key)
            .ok_or_else(|| ActError::weights(self.path, format!("missing `{key}`")))?;
        let rank = || ActError::weights(self.path, format!("`{key}` is not of rank {D}"));
        if let Some(flat) = self.live.and_then(|m| m.get(key)) {
            let shape: [usize; D] = raw.shape.clone().try_into().map_err(|_| rank())?;
            return Ok(flat.clone().reshape(shape));
        }
        raw.to_tensor::<D>(&self.device).ok_or_else(rank)
    }
}

/// Stores `t` under `key`.
pub fn put<const D: usize>(out: &mut StateDict, key: String, t: &Tensor<D>) {
    out.insert(key, RawTensor::from_tensor(t.clone()));
}

/// `nn.Linear`: `y = x W^T + b`, `W: [out, in]`.
#[derive(Debug, Clone)]
pub struct Linear {
    /// `[out, in]`.
    pub weight: Tensor<2>,
    /// `[out]`.
    pub bias: Tensor<1>,
}

impl Linear {
    /// Loads `{name}.weight` and `{name}.bias`.
    ///
    /// # Errors
    /// When a tensor is missing.
    pub fn load(l: &Loader, name: &str) -> Result<Self> {
        Ok(Self {
            weight: l.get(&format!("{name}.weight"))?,
            bias: l.get(&format!("{name}.bias"))?,
        })
    }

    /// Saves under `name`.
    pub fn save(&self, name: &str, out: &mut StateDict) {
        put(out, format!("{name}.weight"), &self.weight);
        put(out, format!("{name}.bias"), &self.bias);
    }

    /// Applies it over the last dimension of `x: [..., in]`.
    pub fn forward<const D: usize>(&self, x: Tensor<D>) -> Tensor<D> {
        linear(x, &self.weight, &self.bias)
    }
}

/// `x W^T + b` over the last dimension.
fn linear<const D: usize>(x: Tensor<D>, weight: &Tensor<2>, bias: &Tensor<1>) -> Tensor<D> {
    let mut dims = x.dims();
    let d_in = dims[D - 1];
    let [d_out, _] = weight.dims();
    let n = dims[..D - 1].iter().product::<usize>();
    let y = x.reshape([n, d_in]).matmul(weight.clone().transpose()) + bias.clone().unsqueeze_dim(0);
    dims[D - 1] = d_out;
    y.reshape(dims)
}

/// `nn.LayerNorm` over the last dimension, eps 1e-5.
#[derive(Debug, Clone)]
pub struct LayerNorm {
    /// Scale `[d]`.
    pub weight: Tensor<1>,
    /// Shift `[d]`.
    pub bias: Tensor<1>,
}

impl LayerNorm {
    /// torch's default epsilon.
    pub const EPS: f32 = 1e-5;

    /// Loads `{name}.weight` and `{name}.bias`.
    ///
    /// # Errors
    /// When a tensor is missing.
    pub fn load(l: &Loader, name: &str) -> Result<Self> {
        Ok(Self {
            weight: l.get(&format!("{name}.weight"))?,
            bias: l.get(&format!("{name}.bias"))?,
        })
    }

    /// Saves under `name`.
    pub fn save(&self, name: &str, out: &mut StateDict) {
        put(out, format!("{name}.weight"), &self.weight);
        put(out, format!("{name}.bias"), &self.bias);
    }

    /// Normalizes `x: [B, S, d]` over `d` (biased variance).
    pub fn forward(&self, x: Tensor<3>) -> Tensor<3> {
        let (var, mean) = x.clone().var_mean_bias(2);
        let y = (x - mean) / (var + Self::EPS).sqrt();
        y * self
            .weight
            .clone()
            .unsqueeze_dim::<2>(0)
            .unsqueeze_dim::<3>(0)
            + self
                .bias
                .clone()
                .unsqueeze_dim::<2>(0)
                .unsqueeze_dim::<3>(0)
    }
}

/// `nn.Conv2d` (no groups).
#[derive(Debug, Clone)]
pub struct Conv2d {
    /// `[out, in, kh, kw]`.
    pub weight: Tensor<4>,
    /// `[out]`, when the convolution has one.
    pub bias: Option<Tensor<1>>,
    /// Stride.
    pub stride: usize,
    /// Zero padding on each side.
    pub padding: usize,
}

impl Conv2d {
    /// Loads `{name}.weight` (and `{name}.bias` when `bias`).
    ///
    /// # Errors
    /// When a tensor is missing.
    pub fn load(l: &Loader, name: &str, bias: bool, stride: usize, padding: usize) -> Result<Self> {
        Ok(Self {
            weight: l.get(&format!("{name}.weight"))?,
            bias: if bias {
                Some(l.get(&format!("{name}.bias"))?)
            } else {
                None
            },
            stride,
            padding,
        })
    }

    /// Saves under `name`.
    pub fn save(&self, name: &str, out: &mut StateDict) {
        put(out, format!("{name}.weight"), &self.weight);
        if let Some(b) = &self.bias {
            put(out, format!("{name}.bias"), b);
        }
    }

    /// Convolves `x: [B, in, H, W]`.
    pub fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let options = ConvOptions::new([self.stride; 2], [self.padding; 2], [1, 1], 1);
        conv2d(x, self.weight.clone(), self.bias.clone(), options)
    }
}

/// torchvision's `FrozenBatchNorm2d`: fixed statistics and affine, eps 1e-5, computed as
/// torchvision does: `scale = weight * rsqrt(running_var + eps)`,
/// `y = x * scale + (bias - running_mean * scale)`.
#[derive(Debug, Clone)]
pub struct FrozenBatchNorm2d {
    /// `weight`, `bias`, `running_mean`, `running_var`, each `[C]`.
    pub buffers: [Tensor<1>; 4],
}

impl FrozenBatchNorm2d {
    const NAMES: [&str; 4] = ["weight", "bias", "running_mean", "running_var"];
    /// torchvision's epsilon.
    pub const EPS: f32 = 1e-5;

    /// Loads the four buffers under `name`.
    ///
    /// # Errors
    /// When a tensor is missing.
    pub fn load(l: &Loader, name: &str) -> Result<Self> {
        let get = |b: &str| l.get::<1>(&format!("{name}.{b}"));
        Ok(Self {
            buffers: [
                get(Self::NAMES[0])?,
                get(Self::NAMES[1])?,
                get(Self::NAMES[2])?,
                get(Self::NAMES[3])?,
            ],
        })
    }

    /// Saves under `name`.
    pub fn save(&self, name: &str, out: &mut StateDict) {
        for (b, t) in Self::NAMES.iter().zip(&self.buffers) {
            put(out, format!("{name}.{b}"), t);
        }
    }

    /// Applies it to `x: [B, C, H, W]`.
    pub fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let [w, b, mean, var] = self.buffers.clone();
        let c = w.dims()[0];
        let scale = w * (var + Self::EPS).sqrt().recip();
        let shift = b - mean * scale.clone();
        x * scale.reshape([1, c, 1, 1]) + shift.reshape([1, c, 1, 1])
    }
}

/// torch's `nn.MultiheadAttention` (batch first here): `in_proj_weight [3d, d]` holds the q, k, v
/// projections in that order; heads of `d / n_heads`, `q` scaled by `sqrt(1 / d_head)` (torch's
/// order of operations).
#[derive(Debug, Clone)]
pub struct MultiheadAttention {
    /// `[3d, d]`.
    pub in_proj_weight: Tensor<2>,
    /// `[3d]`.
    pub in_proj_bias: Tensor<1>,
    /// The output projection.
    pub out_proj: Linear,
    /// Heads.
    pub n_heads: usize,
}

impl MultiheadAttention {
    /// Loads it from `name`.
    ///
    /// # Errors
    /// When a tensor is missing.
    pub fn load(l: &Loader, name: &str, n_heads: usize) -> Result<Self> {
        Ok(Self {
            in_proj_weight: l.get(&format!("{name}.in_proj_weight"))?,
            in_proj_bias: l.get(&format!("{name}.in_proj_bias"))?,
            out_proj: Linear::load(l, &format!("{name}.out_proj"))?,
            n_heads,
        })
    }

    /// Saves under `name`.
    pub fn save(&self, name: &str, out: &mut StateDict) {
        put(out, format!("{name}.in_proj_weight"), &self.in_proj_weight);
        put(out, format!("{name}.in_proj_bias"), &self.in_proj_bias);
        self.out_proj.save(&format!("{name}.out_proj"), out);
    }

    fn project(&self, x: Tensor<3>, which: usize) -> Tensor<4> {
        let [b, n, d] = x.dims();
        let w = self.in_proj_weight.clone().narrow(0, which * d, d);
        let bias = self.in_proj_bias.clone().narrow(0, which * d, d);
        let h = self.n_heads;
        linear(x, &w, &bias)
            .reshape([b, n, h, d / h])
            .swap_dims(1, 2)
    }

    /// Attends `query: [B, Lq, d]` to `key`, `value: [B, Lk, d]`; returns `[B, Lq, d]`.
    pub fn forward(&self, query: Tensor<3>, key: Tensor<3>, value: Tensor<3>) -> Tensor<3> {
        self.forward_weights(query, key, value).0
    }

    /// [`Self::forward`] with the attention weights averaged over the heads, `[B, Lq, Lk]`
    /// (each row sums to 1; torch's `average_attn_weights=True`).
    pub fn forward_weights(
        &self,
        query: Tensor<3>,
        key: Tensor<3>,
        value: Tensor<3>,
    ) -> (Tensor<3>, Tensor<3>) {
        self.forward_masked(query, key, value, None)
    }

    /// [`Self::forward_weights`] with torch's `key_padding_mask`: `[B, Lk]`, `true` where a key
    /// is ignored (its score set to `-inf` before the softmax, so it gets weight 0).
    pub fn forward_masked(
        &self,
        query: Tensor<3>,
        key: Tensor<3>,
        value: Tensor<3>,
        key_padding_mask: Option<&Tensor<2, Bool>>,
    ) -> (Tensor<3>, Tensor<3>) {
        let [b, lq, d] = query.dims();
        let lk = key.dims()[1];
        let d_head = d / self.n_heads;
        let q = self.project(query, 0) * (1.0 / d_head as f64).sqrt();
        let k = self.project(key, 1);
        let v = self.project(value, 2);
        let mut scores = q.matmul(k.swap_dims(2, 3));
        if let Some(mask) = key_padding_mask {
            let mask = mask
                .clone()
                .reshape([b, 1, 1, lk])
                .expand([b, self.n_heads, lq, lk]);
            scores = scores.mask_fill(mask, f32::NEG_INFINITY);
        }
        let p = activation::softmax(scores, 3);
        let o = p.clone().matmul(v).swap_dims(1, 2).reshape([b, lq, d]);
        let weights = p.mean_dim(1).squeeze_dim::<3>(1);
        (self.out_proj.forward(o), weights)
    }
}
