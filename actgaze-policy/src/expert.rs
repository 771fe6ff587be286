//! The flow-matching action expert (pi0-style, own weights).
//!
//! Action-chunk tokens are `MLP([W_a x_t, sincos(t)]) + pos_h + e_s`, where
//! `e_s = W_2 silu(W_1 s)` embeds the normalized robot state `s` (`policy.state_to_actions`;
//! without it the tokens are `MLP([W_a x_t, sincos(t)]) + pos_h` and the expert has no such
//! weights). The state also reaches the expert as the prefix's state token, but that is one key
//! among about 785 (768 of them vision tokens at three views), and closed-loop policies trained
//! with it alone were measured to end 6-20 mm from where they should grasp: they hardly act on
//! the state. Adding `e_s` to every action token gives each query the state directly. `e_s`
//! depends on the prefix's inputs only, so it is computed once per chunk and kept in the
//! [`PrefixCache`].
//!
//! Every expert layer is pre-norm attention followed by an MLP. Its attention is one softmax over
//! the keys `[prefix keys; action keys]`: action queries attend to the prefix (cross-attention)
//! and to each other (bidirectional within the chunk), while the prefix never attends to action
//! tokens — the prefix keys and values of layer `l` are `W_kv^l LN(prefix)`, a function of the
//! prefix alone. They are therefore computed once per chunk ([`PrefixCache`], one key/value pair
//! per expert layer) and reused by every denoising step.
//!
//! The attention probabilities are explicit (not fused) because `alpha` comes from them:
//! `alpha = renorm_vision( mean_{layers, heads, action queries} P[query, vision key] )`.

use actgaze_core::PATCHES_PER_VIEW;
use actgaze_vision::{Kernels, MASKED_SCORE, gelu, layer_norm, softmax};
use burn::config::Config;
use burn::module::{Module, Param};
use burn::nn::{Initializer, LayerNorm, LayerNormConfig, Linear, LinearConfig};
use burn::tensor::activation::silu;
use burn::tensor::{Device, Tensor, TensorData};

use crate::prefix::Prefix;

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
    /// Robot state dimension `S` of the state embedding added to every action token
    /// (`policy.state_to_actions`); `None` builds the expert without one.
    pub state_dim: Option<usize>,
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
            state_embed: self.state_dim.map(|s| StateEmbedding {
                input: LinearConfig::new(s, d).init(device),
                output: LinearConfig::new(d, d).init(device),
            }),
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

/// The state embedding `e_s = W_2 silu(W_1 s)` added to every action token.
#[derive(Module, Debug)]
pub struct StateEmbedding {
    input: Linear,
    output: Linear,
}

impl StateEmbedding {
    /// `e_s` of each sample.
    ///
    /// # Shapes
    /// - `state`: `[batch, state_dim]` (normalized)
    /// - output: `[batch, 1, d_model]`
    fn forward(&self, state: Tensor<2>) -> Tensor<3> {
        let [b, _] = state.dims();
        let e = self.output.forward(silu(self.input.forward(state)));
        let d = e.dims()[1];
        e.reshape([b, 1, d])
    }
}

/// The flow-matching action expert.
#[derive(Module, Debug)]
pub struct ActionExpert {
    action_in: Linear,
    time_in: Linear,
    time_out: Linear,
    /// Learned position embedding of the chunk's steps `[chunk, d_model]`.
    pos: Param<Tensor<2>>,
    /// The state embedding added to every action token (`policy.state_to_actions`).
    state_embed: Option<StateEmbedding>,
    layers: Vec<ExpertLayer>,
    norm_out: LayerNorm,
    action_out: Linear,
    d_model: usize,
    heads: usize,
}

/// Keys and values of the prefix for one expert layer. The keys are stored transposed, so the
/// score product needs no transposed copy.
#[derive(Debug, Clone)]
pub struct LayerKeyValue {
    /// Keys, transposed: `[batch, heads, d_head, prefix_len]`.
    pub key_t: Tensor<4>,
    /// Values: `[batch, heads, prefix_len, d_head]`.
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
    /// The state embedding `e_s` added to every action token, `[batch, 1, d_model]`; `None`
    /// when the expert has none (`policy.state_to_actions = false`).
    pub state_embedding: Option<Tensor<3>>,
    /// CoT grounding's box embedding `e_b` added to every action token, `[batch, 1, d_model]`
    /// (`crate::grounding`); `None` for other networks.
    pub box_embedding: Option<Tensor<3>>,
}

impl PrefixCache {
    /// Batch size.
    pub fn batch_size(&self) -> usize {
        self.key_bias.dims()[0]
    }
}

/// New vision tokens for one view of a batch (an intervention variant's, see
/// [`ActionExpert::variant_cache`]).
#[derive(Debug, Clone)]
pub struct ViewChange {
    /// The view whose tokens are replaced.
    pub view: usize,
    /// Its new tokens `[batch or 1, 256, d_prefix]`.
    pub tokens: Tensor<3>,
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
    fn key_value(&self, prefix: Tensor<3>, kernels: Kernels) -> LayerKeyValue {
        let [b, n, _] = prefix.dims();
        let d = self.proj.weight.dims()[0];
        let (h, dk) = (self.heads, d / self.heads);
        let kv = self
            .prefix_kv
            .forward(layer_norm(&self.prefix_norm, prefix, kernels))
            .reshape([b, n, 2, h, dk]);
        LayerKeyValue {
            key_t: kv
                .clone()
                .narrow(2, 0, 1)
                .permute([2, 0, 3, 4, 1])
                .reshape([b, h, dk, n]),
            value: kv
                .narrow(2, 1, 1)
                .permute([2, 0, 3, 1, 4])
                .reshape([b, h, n, dk]),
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
        kernels: Kernels,
    ) -> (Tensor<3>, Tensor<2>) {
        let [b, n, d] = x.dims();
        let (h, dk) = (self.heads, d / self.heads);
        let qkv = self
            .qkv
            .forward(layer_norm(&self.norm_attn, x.clone(), kernels))
            .reshape([b, n, 3, h, dk])
            .permute([2, 0, 3, 1, 4]);
        let part = |i: usize| qkv.clone().narrow(0, i, 1).reshape([b, h, n, dk]);
        // One softmax over [prefix keys; action keys]. The scores of the two key sets are
        // computed apart and only the (small) scores are concatenated, never the prefix keys
        // and values; the query is scaled instead of the wider scores.
        let np = kv.value.dims()[2];
        let q = part(0).mul_scalar(1.0 / (dk as f32).sqrt());
        let scores = Tensor::cat(
            vec![
                q.clone().matmul(kv.key_t.clone()),
                q.matmul(part(1).swap_dims(2, 3)),
            ],
            3,
        ) + key_bias;
        // [b, h, n, prefix + n]; the fused softmax on burn-flex (`actgaze_vision::fused`).
        let probs = softmax(scores, 3, kernels);
        let alpha = probs
            .clone()
            .narrow(3, 0, vision_len)
            .mean_dim(1)
            .mean_dim(2)
            .reshape([b, vision_len]);
        let context = probs.clone().narrow(3, 0, np).matmul(kv.value.clone())
            + probs.narrow(3, np, n).matmul(part(2));
        let context = context.swap_dims(1, 2).reshape([b, n, d]);
        let x = x + self.proj.forward(context);
        let norm = layer_norm(&self.norm_mlp, x.clone(), kernels);
        let hidden = gelu(self.mlp_in.forward(norm), kernels);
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
    /// Whether the expert adds a state embedding to every action token
    /// (`policy.state_to_actions`).
    pub fn has_state_embedding(&self) -> bool {
        self.state_embed.is_some()
    }

    /// Expert width.
    pub fn d_model(&self) -> usize {
        self.d_model
    }

    /// Computes the per-layer prefix keys and values and the state embedding: once per chunk.
    ///
    /// # Shapes
    /// - `prefix.tokens`: `[batch, prefix_len, d_prefix]`; `prefix.state`: `[batch, state_dim]`
    /// - cache keys (transposed) `[batch, heads, d_head, prefix_len]` and values
    ///   `[batch, heads, prefix_len, d_head]` per layer; state embedding `[batch, 1, d_model]`
    pub fn cache(&self, prefix: &Prefix, kernels: Kernels) -> PrefixCache {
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
                .map(|l| l.key_value(prefix.tokens.clone(), kernels))
                .collect(),
            key_bias,
            vision_len: prefix.layout.vision,
            state_embedding: self
                .state_embed
                .as_ref()
                .map(|e| e.forward(prefix.state.clone())),
            box_embedding: None,
        }
    }

    /// The cache of `1 + changes.len()` stacked copies of a batch of `B` prefixes: the clean
    /// one first, then copy `i` with the vision tokens of view `changes[i].view` replaced by
    /// `changes[i].tokens`. Only the replaced tokens get new keys and values; the others are the
    /// clean cache's, and the state embedding (which no view change touches) is the clean one's,
    /// repeated like the key bias. This equals [`ActionExpert::cache`] of the spliced prefixes
    /// because the prefix keys and values are token-local (`W_kv LN(token)`), which holds when
    /// the prefix has no prefix layers (the caller checks; see
    /// [`crate::PolicyNet::variant_cache`]).
    ///
    /// # Shapes
    /// - `clean`: batch `B`, vision tokens `views * 256` at the start of the prefix
    /// - `changes[i].tokens`: `[B or 1, 256, d_prefix]` (a batch of 1 is shared by all frames)
    /// - output: batch `(1 + changes.len()) * B`, in the order clean, `changes[0]`, ...
    pub fn variant_cache(
        &self,
        clean: &PrefixCache,
        changes: &[ViewChange],
        kernels: Kernels,
    ) -> PrefixCache {
        let b = clean.batch_size();
        let n = 1 + changes.len();
        let layers = self
            .layers
            .iter()
            .zip(&clean.layers)
            .map(|(layer, kv)| {
                let np = kv.value.dims()[2];
                let mut keys = vec![kv.key_t.clone()];
                let mut values = vec![kv.value.clone()];
                for change in changes {
                    let fresh = layer.key_value(change.tokens.clone(), kernels);
                    let start = change.view * PATCHES_PER_VIEW;
                    // The prefix axis is 3 for the transposed keys and 2 for the values.
                    let splice = |clean: &Tensor<4>, fresh: Tensor<4>, axis: usize| {
                        let fresh = if fresh.dims()[0] == b {
                            fresh
                        } else {
                            fresh.repeat_dim(0, b)
                        };
                        let mut parts = Vec::with_capacity(3);
                        if start > 0 {
                            parts.push(clean.clone().narrow(axis, 0, start));
                        }
                        parts.push(fresh);
                        let end = start + PATCHES_PER_VIEW;
                        if end < np {
                            parts.push(clean.clone().narrow(axis, end, np - end));
                        }
                        Tensor::cat(parts, axis)
                    };
                    keys.push(splice(&kv.key_t, fresh.key_t, 3));
                    values.push(splice(&kv.value, fresh.value, 2));
                }
                LayerKeyValue {
                    key_t: Tensor::cat(keys, 0),
                    value: Tensor::cat(values, 0),
                }
            })
            .collect();
        PrefixCache {
            layers,
            key_bias: clean.key_bias.clone().repeat_dim(0, n),
            vision_len: clean.vision_len,
            state_embedding: clean
                .state_embedding
                .as_ref()
                .map(|e| e.clone().repeat_dim(0, n)),
            box_embedding: clean
                .box_embedding
                .as_ref()
                .map(|e| e.clone().repeat_dim(0, n)),
        }
    }

    /// Predicts the velocity for noisy actions `x_t` at flow time `t` (shapes checked by
    /// [`crate::PolicyNet::velocity`]).
    ///
    /// # Shapes
    /// - `x_t`: `[batch, chunk, action_dim]`
    /// - `t`: `[batch]`
    /// - output velocity `[batch, chunk, action_dim]`, alpha `[batch, views * 256]`
    pub fn forward(
        &self,
        cache: &PrefixCache,
        x_t: Tensor<3>,
        t: Tensor<1>,
        kernels: Kernels,
    ) -> ExpertOutput {
        let [b, n, _] = x_t.dims();
        let d = self.d_model;
        let time = time_embedding(t, d).reshape([b, 1, d]).expand([b, n, d]);
        let tokens = Tensor::cat(vec![self.action_in.forward(x_t), time], 2);
        let mut x = self.time_out.forward(silu(self.time_in.forward(tokens)))
            + self.pos.val().reshape([1, n, d]);
        if let Some(state) = &cache.state_embedding {
            // [batch, 1, d] on every action token.
            x = x + state.clone();
        }
        if let Some(boxes) = &cache.box_embedding {
            x = x + boxes.clone();
        }
        let mut alpha_sum: Option<Tensor<2>> = None;
        for (layer, kv) in self.layers.iter().zip(&cache.layers) {
            let (next, alpha) =
                layer.forward(x, kv, cache.key_bias.clone(), cache.vision_len, kernels);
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
            velocity: self
                .action_out
                .forward(layer_norm(&self.norm_out, x, kernels)),
            alpha,
        }
    }

    /// Forward FLOPs: `(per chunk for the prefix keys/values and the state embedding, per
    /// denoising step)`.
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
        let state = cfg.state_dim.map_or(0, |s| 2 * (s as u64 * d + d * d));
        (cfg.layers as u64 * p + state, cfg.layers as u64 * s + io)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use actgaze_vision::to_vec;
    use burn::tensor::Distribution;

    /// The layer's attention written the straightforward way: prefix and action keys and values
    /// concatenated, one product, scores scaled after it, burn's own softmax.
    fn reference(
        layer: &ExpertLayer,
        prefix: Tensor<3>,
        x: Tensor<3>,
        bias: Tensor<4>,
    ) -> Tensor<3> {
        let [b, np, _] = prefix.dims();
        let [_, n, d] = x.dims();
        let (h, dk) = (layer.heads, d / layer.heads);
        let kv = layer
            .prefix_kv
            .forward(layer.prefix_norm.forward(prefix))
            .reshape([b, np, 2, h, dk])
            .permute([2, 0, 3, 1, 4]);
        let qkv = layer
            .qkv
            .forward(layer.norm_attn.forward(x.clone()))
            .reshape([b, n, 3, h, dk])
            .permute([2, 0, 3, 1, 4]);
        let part = |t: &Tensor<5>, i: usize, len: usize| {
            t.clone().narrow(0, i, 1).reshape([b, h, len, dk])
        };
        let keys = Tensor::cat(vec![part(&kv, 0, np), part(&qkv, 1, n)], 2);
        let values = Tensor::cat(vec![part(&kv, 1, np), part(&qkv, 2, n)], 2);
        let scores = part(&qkv, 0, n)
            .matmul(keys.swap_dims(2, 3))
            .mul_scalar(1.0 / (dk as f32).sqrt())
            + bias;
        let probs = burn::tensor::activation::softmax(scores, 3);
        let context = probs.matmul(values).swap_dims(1, 2).reshape([b, n, d]);
        let x = x + layer.proj.forward(context);
        let hidden =
            burn::tensor::activation::gelu(layer.mlp_in.forward(layer.norm_mlp.forward(x.clone())));
        x + layer.mlp_out.forward(hidden)
    }

    fn max_diff(a: Vec<f32>, b: Vec<f32>) -> f32 {
        a.iter()
            .zip(&b)
            .map(|(x, y)| (x - y).abs())
            .fold(0.0, f32::max)
    }

    #[test]
    fn the_layer_equals_the_straightforward_attention_in_value_and_gradient() {
        let device = Device::flex().autodiff();
        device.seed(3);
        let cfg = ActionExpertConfig::new(8, 8, 1, 2, 2, 3, 2);
        let expert = cfg.init(&device);
        let layer = &expert.layers[0];
        let (b, np, n) = (2, 7, 3);
        let prefix =
            Tensor::<3>::random([b, np, 8], Distribution::Normal(0.0, 1.0), &device).require_grad();
        let x =
            Tensor::<3>::random([b, n, 8], Distribution::Normal(0.0, 1.0), &device).require_grad();
        // The last prefix key of sample 1 is padding.
        let mut bias = vec![0.0f32; b * (np + n)];
        bias[(np + n) + np - 1] = MASKED_SCORE;
        let bias = Tensor::<4>::from_data(TensorData::new(bias, [b, 1, 1, np + n]), &device);
        let weights = Tensor::<3>::random([b, n, 8], Distribution::Normal(0.0, 1.0), &device);
        let grads_of = |out: Tensor<3>| {
            let g = (out * weights.clone()).sum().backward();
            (
                to_vec(prefix.grad(&g).expect("prefix gradient")),
                to_vec(x.grad(&g).expect("x gradient")),
            )
        };
        let (fast, _) = layer.forward(
            x.clone(),
            &layer.key_value(prefix.clone(), Kernels::Fused),
            bias.clone(),
            np - 1,
            Kernels::Fused,
        );
        let slow = reference(layer, prefix.clone(), x.clone(), bias);
        assert!(max_diff(to_vec(fast.clone()), to_vec(slow.clone())) < 1e-5);
        let (gp_fast, gx_fast) = grads_of(fast);
        let (gp_slow, gx_slow) = grads_of(slow);
        assert!(max_diff(gp_fast.clone(), gp_slow) < 1e-5);
        assert!(max_diff(gx_fast, gx_slow) < 1e-5);
        assert!(
            gp_fast.iter().any(|g| g.abs() > 1e-4),
            "the prefix gets a gradient"
        );
    }
}
