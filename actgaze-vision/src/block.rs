//! A pre-norm transformer block, shared by the ViT and by the policy's optional prefix layers.
//! Its attention is [`crate::attention::attention_packed`] of the one `3 d`-wide projection:
//! burn's kernel or the fused one at inference, one fused
//! op with its own backward under autodiff on burn-flex ([`crate::fused`]); its LayerNorms and
//! GELU are the fused ones too.

use burn::config::Config;
use burn::module::Module;
use burn::nn::{LayerNorm, LayerNormConfig, Linear, LinearConfig};
use burn::tensor::{Bool, Device, Tensor};

use crate::attention::attention_packed;
use crate::fused::{Kernels, gelu, layer_norm};

/// Configuration of a [`Block`].
#[derive(Config, Debug)]
pub struct BlockConfig {
    /// Token width.
    pub d_model: usize,
    /// Attention heads; must divide `d_model`.
    pub heads: usize,
    /// MLP hidden width as a multiple of `d_model`.
    #[config(default = 2)]
    pub mlp_ratio: usize,
}

impl BlockConfig {
    /// Builds the block. `heads` must divide `d_model` (checked by the callers' configs).
    pub fn init(&self, device: &Device) -> Block {
        assert!(
            self.heads > 0 && self.d_model.is_multiple_of(self.heads),
            "BlockConfig: heads {} must divide d_model {}",
            self.heads,
            self.d_model
        );
        let d = self.d_model;
        Block {
            norm_attn: LayerNormConfig::new(d).init(device),
            qkv: LinearConfig::new(d, 3 * d).init(device),
            proj: LinearConfig::new(d, d).init(device),
            norm_mlp: LayerNormConfig::new(d).init(device),
            mlp_in: LinearConfig::new(d, self.mlp_ratio * d).init(device),
            mlp_out: LinearConfig::new(self.mlp_ratio * d, d).init(device),
            heads: self.heads,
        }
    }
}

/// `x + attn(LN(x))`, then `x + MLP(LN(x))`, with bidirectional attention.
#[derive(Module, Debug)]
pub struct Block {
    norm_attn: LayerNorm,
    qkv: Linear,
    proj: Linear,
    norm_mlp: LayerNorm,
    mlp_in: Linear,
    mlp_out: Linear,
    heads: usize,
}

impl Block {
    /// Applies the block with `kernels` (its owner's choice).
    ///
    /// # Shapes
    /// - `x`: `[batch, tokens, d_model]`
    /// - `key_padding`: `[batch, tokens]`, `true` marks a padding key no query may attend to
    /// - output: `[batch, tokens, d_model]`
    pub fn forward(
        &self,
        x: Tensor<3>,
        key_padding: Option<Tensor<2, Bool>>,
        kernels: Kernels,
    ) -> Tensor<3> {
        let qkv = self
            .qkv
            .forward(layer_norm(&self.norm_attn, x.clone(), kernels));
        let context = attention_packed(qkv, self.heads, key_padding, kernels);
        let x = x + self.proj.forward(context);
        let norm = layer_norm(&self.norm_mlp, x.clone(), kernels);
        let hidden = gelu(self.mlp_in.forward(norm), kernels);
        x + self.mlp_out.forward(hidden)
    }

    /// Forward multiply-adds times two (FLOPs) for one sequence of `tokens` tokens.
    pub fn flops(d_model: usize, mlp_ratio: usize, tokens: usize) -> u64 {
        let (d, n, r) = (d_model as u64, tokens as u64, mlp_ratio as u64);
        let projections = 2 * n * d * (3 * d + d);
        let attention = 2 * 2 * n * n * d;
        let mlp = 2 * 2 * n * d * r * d;
        projections + attention + mlp
    }
}
