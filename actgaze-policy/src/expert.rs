//! The flow-matching action expert (pi0-style, own weights).
//!
//! Action-chunk tokens are `MLP([W_a x_t, sincos(t)]) + pos_h`. Every expert layer is pre-norm
//! attention followed by an MLP. Its attention is one softmax over the keys
//! `[prefix keys; action keys]`: action queries attend to the prefix (cross-attention) and to each
//! other (bidirectional within the chunk), while the prefix never attends to action tokens — the
//! prefix keys and values of layer `l` are `W_kv^l LN(prefix)`, a function of the prefix alone.
//! They are therefore computed once per chunk ([`PrefixCache`], one key/value pair per expert
//! layer) and reused by every denoising step.
//!
//! The attention probabilities are explicit (not fused) because `alpha` comes from them:
//! `alpha = renorm_vision( mean_{layers, heads, action queries} P[query, vision key] )`.

use burn::config::Config;
use burn::module::{Module, Param};
use burn::nn::{Initializer, LayerNorm, LayerNormConfig, Linear, LinearConfig};
use burn::tensor::activation::{gelu, silu, softmax};
use burn::tensor::{Device, Tensor, TensorData};

use crate::prefix::Prefix;

/// Additive score of a padding key: `exp` underflows to exactly 0 after the softmax's max shift.
const MASKED_SCORE: f32 = -1.0e9;
/// openpi's sin-cos time embedding periods.
const MIN_PERIOD: f64 = 4e-3;
const MAX_PERIOD: f64 = 4.0;

/// Configuration of an [`ActionExpert`].
#[derive(Config, Debug)]
pub struct ActionExpertConfig {
    /// Width of the prefix tokens it attends to.
    pub d_prefix: usize,
    /// Expert width.
    pub d_model: usize,
    /// Expert layers.
    pub layers: usize,
    /// Heads; must divide `d_model`.
    pub heads: usize,
    /// MLP hidden width as a multiple of `d_model`.
    pub mlp_ratio: usize,
    /// Action chunk length `H`.
    pub chunk: usize,
    /// Action dimension `A`.
    pub action_dim: usize,
}

impl ActionExpertConfig {
    /// Builds the expert.
    pub fn init(&self, device: &Device) -> ActionExpert {
        let d = self.d_model;
        let layer = |_| ExpertLayer {
            prefix_norm: LayerNormConfig::new(self.d_prefix).init(device),
            prefix_kv: LinearConfig::new(self.d_prefix, 2 * d).init(device),
            norm_attn: LayerNormConfig::new(d).init(device),
            qkv: LinearConfig::new(d, 3 * d).init(device),
            proj: LinearConfig::new(d, d).init(device),
            norm_mlp: LayerNormConfig::new(d).init(device),
            mlp_in: LinearConfig::new(d, self.mlp_ratio * d).init(device),
            mlp_out: LinearConfig::new(self.mlp_ratio * d, d).init(device),
            heads: self.heads,
        };
        ActionExpert {
            action_in: LinearConfig::new(self.action_dim, d).init(device),
            time_in: LinearConfig::new(2 * d, d).init(device),
            time_out: LinearConfig::new(d, d).init(device),
            pos: Initializer::Normal {
                mean: 0.0,
                std: 0.02,
            }
            .init([self.chunk, d], device),
            layers: (0..self.layers).map(layer).collect(),
            norm_out: LayerNormConfig::new(d).init(device),
            action_out: LinearConfig::new(d, self.action_dim).init(device),
            d_model: d,
            heads: self.heads,
        }
    }
}

/// One expert layer.
#[derive(Module, Debug)]
pub struct ExpertLayer {
    prefix_norm: LayerNorm,
    prefix_kv: Linear,
    norm_attn: LayerNorm,
    qkv: Linear,
    proj: Linear,
    norm_mlp: LayerNorm,
    mlp_in: Linear,
    mlp_out: Linear,
    heads: usize,
}

/// The flow-matching action expert.
#[derive(Module, Debug)]
pub struct ActionExpert {
    action_in: Linear,
    time_in: Linear,
    time_out: Linear,
    /// Learned position embedding of the chunk's steps `[chunk, d_model]`.
    pos: Param<Tensor<2>>,
    layers: Vec<ExpertLayer>,
    norm_out: LayerNorm,
    action_out: Linear,
    d_model: usize,
    heads: usize,
}

/// Keys and values of the prefix for one expert layer, `[batch, heads, prefix_len, d_head]`.
#[derive(Debug, Clone)]
pub struct LayerKeyValue {
    /// Keys.
    pub key: Tensor<4>,
    /// Values.
    pub value: Tensor<4>,
}

/// What the expert needs from the prefix, computed once per chunk.
#[derive(Debug, Clone)]
pub struct PrefixCache {
    /// One key/value pair per expert layer.
    pub layers: Vec<LayerKeyValue>,
    /// Additive score bias over `[prefix keys; action keys]`: `[batch, 1, 1, prefix_len + chunk]`,
    /// 0 where attended and a large negative value at padding keys.
    pub key_bias: Tensor<4>,
    /// Vision tokens at the start of the prefix.
    pub vision_len: usize,
}

impl PrefixCache {
    /// Batch size.
    pub fn batch_size(&self) -> usize {
        self.key_bias.dims()[0]
    }
}

/// The expert's prediction for one `(x_t, t)`.
#[derive(Debug, Clone)]
pub struct ExpertOutput {
    /// Predicted velocity `v_theta(x_t, t)` `[batch, chunk, action_dim]`.
    pub velocity: Tensor<3>,
    /// Attention of the action queries to the vision keys `[batch, views * 256]`, rows sum to 1.
    pub alpha: Tensor<2>,
}

/// The sin-cos embedding of the flow time (openpi's `posemb_sincos`).
///
/// # Shapes
/// - `t`: `[batch]`
/// - output: `[batch, dim]` (`[sin | cos]`)
pub fn time_embedding(t: Tensor<1>, dim: usize) -> Tensor<2> {
    let half = dim / 2;
    let freq: Vec<f32> = (0..half)
        .map(|i| {
            let fraction = if half > 1 {
                i as f64 / (half - 1) as f64
            } else {
                0.0
            };
            let period = MIN_PERIOD * (MAX_PERIOD / MIN_PERIOD).powf(fraction);
            (2.0 * std::f64::consts::PI / period) as f32
        })
        .collect();
    let [b] = t.dims();
    let freq = Tensor::<2>::from_data(TensorData::new(freq, [1, half]), &t.device());
    let angle = t.reshape([b, 1]) * freq;
    Tensor::cat(vec![angle.clone().sin(), angle.cos()], 1)
}

impl ExpertLayer {
    fn key_value(&self, prefix: Tensor<3>) -> LayerKeyValue {
        let [b, n, _] = prefix.dims();
        let d = self.proj.weight.dims()[0];
        let (h, dk) = (self.heads, d / self.heads);
        let kv = self
            .prefix_kv
            .forward(self.prefix_norm.forward(prefix))
            .reshape([b, n, 2, h, dk])
            .permute([2, 0, 3, 1, 4]);
        LayerKeyValue {
            key: kv.clone().narrow(0, 0, 1).reshape([b, h, n, dk]),
            value: kv.narrow(0, 1, 1).reshape([b, h, n, dk]),
        }
    }

    /// Returns the updated action tokens and this layer's vision attention `[batch, vision_len]`
    /// (mean over heads and queries, not yet renormalized).
    fn forward(
        &self,
        x: Tensor<3>,
        kv: &LayerKeyValue,
        key_bias: Tensor<4>,
        vision_len: usize,
    ) -> (Tensor<3>, Tensor<2>) {
        let [b, n, d] = x.dims();
        let (h, dk) = (self.heads, d / self.heads);
        let qkv = self
            .qkv
            .forward(self.norm_attn.forward(x.clone()))
            .reshape([b, n, 3, h, dk])
            .permute([2, 0, 3, 1, 4]);
        let part = |i: usize| qkv.clone().narrow(0, i, 1).reshape([b, h, n, dk]);
        let keys = Tensor::cat(vec![kv.key.clone(), part(1)], 2);
        let values = Tensor::cat(vec![kv.value.clone(), part(2)], 2);
        let scores = part(0)
            .matmul(keys.swap_dims(2, 3))
            .mul_scalar(1.0 / (dk as f32).sqrt())
            + key_bias;
        let probs = softmax(scores, 3); // [b, h, n, prefix + n]
        let alpha = probs
            .clone()
            .narrow(3, 0, vision_len)
            .mean_dim(1)
            .mean_dim(2)
            .reshape([b, vision_len]);
        let context = probs.matmul(values).swap_dims(1, 2).reshape([b, n, d]);
        let x = x + self.proj.forward(context);
        let hidden = gelu(self.mlp_in.forward(self.norm_mlp.forward(x.clone())));
        (x + self.mlp_out.forward(hidden), alpha)
    }

    fn flops(
        d_prefix: usize,
        d: usize,
        mlp_ratio: usize,
        prefix_len: usize,
        chunk: usize,
    ) -> (u64, u64) {
        let (dp, d, r, np, n) = (
            d_prefix as u64,
            d as u64,
            mlp_ratio as u64,
            prefix_len as u64,
            chunk as u64,
        );
        let prefix = 2 * np * dp * 2 * d;
        let step = 2 * n * d * 4 * d + 2 * 2 * n * (np + n) * d + 2 * 2 * n * d * r * d;
        (prefix, step)
    }
}

impl ActionExpert {
    /// Computes the per-layer prefix keys and values: once per chunk.
    ///
    /// # Shapes
    /// - `prefix.tokens`: `[batch, prefix_len, d_prefix]`
    /// - cache keys/values: `[batch, heads, prefix_len, d_head]` per layer
    pub fn cache(&self, prefix: &Prefix) -> PrefixCache {
        let [b, np, _] = prefix.tokens.dims();
        let chunk = self.pos.dims()[0];
        let device = prefix.tokens.device();
        let prefix_bias = prefix.key_padding.clone().float().mul_scalar(MASKED_SCORE);
        let key_bias = Tensor::cat(vec![prefix_bias, Tensor::zeros([b, chunk], &device)], 1)
            .reshape([b, 1, 1, np + chunk]);
        PrefixCache {
            layers: self
                .layers
                .iter()
                .map(|l| l.key_value(prefix.tokens.clone()))
                .collect(),
            key_bias,
            vision_len: prefix.layout.vision,
        }
    }

    /// Predicts the velocity for noisy actions `x_t` at flow time `t` (shapes checked by
    /// [`crate::PolicyNet::velocity`]).
    ///
    /// # Shapes
    /// - `x_t`: `[batch, chunk, action_dim]`
    /// - `t`: `[batch]`
    /// - output velocity `[batch, chunk, action_dim]`, alpha `[batch, views * 256]`
    pub fn forward(&self, cache: &PrefixCache, x_t: Tensor<3>, t: Tensor<1>) -> ExpertOutput {
        let [b, n, _] = x_t.dims();
        let d = self.d_model;
        let time = time_embedding(t, d).reshape([b, 1, d]).expand([b, n, d]);
        let tokens = Tensor::cat(vec![self.action_in.forward(x_t), time], 2);
        let mut x = self.time_out.forward(silu(self.time_in.forward(tokens)))
            + self.pos.val().reshape([1, n, d]);
        let mut alpha_sum: Option<Tensor<2>> = None;
        for (layer, kv) in self.layers.iter().zip(&cache.layers) {
            let (next, alpha) = layer.forward(x, kv, cache.key_bias.clone(), cache.vision_len);
            x = next;
            alpha_sum = Some(match alpha_sum {
                Some(sum) => sum + alpha,
                None => alpha,
            });
        }
        let alpha = alpha_sum.expect("the expert has at least one layer (validated by the config)");
        // Mean over layers, then renormalized over the vision keys (the 1/layers cancels).
        let alpha = alpha.clone().div(alpha.sum_dim(1));
        ExpertOutput {
            velocity: self.action_out.forward(self.norm_out.forward(x)),
            alpha,
        }
    }

    /// Forward FLOPs: `(per chunk for the prefix keys/values, per denoising step)`.
    pub fn flops(cfg: &ActionExpertConfig, prefix_len: usize) -> (u64, u64) {
        let (p, s) = ExpertLayer::flops(
            cfg.d_prefix,
            cfg.d_model,
            cfg.mlp_ratio,
            prefix_len,
            cfg.chunk,
        );
        let (d, n, a) = (cfg.d_model as u64, cfg.chunk as u64, cfg.action_dim as u64);
        let io = 2 * n * (a * d + 2 * d * d + d * d + d * a);
        (cfg.layers as u64 * p, cfg.layers as u64 * s + io)
    }
}
