//! The prefix: vision tokens, instruction-token embeddings and a state token, optionally mixed by
//! bidirectional prefix transformer layers. The prefix never sees action tokens, so it is computed
//! once per chunk and cached by the expert ([`crate::expert::PrefixCache`]).
//!
//! Token order (so vision keys are a contiguous leading block): `[vision (views * 256),
//! language (max_language_tokens), state (1)]`.

use actgaze_vision::{Block, BlockConfig, Kernels, Vit};
use burn::config::Config;
use burn::module::{Module, Param};
use burn::nn::{Embedding, EmbeddingConfig, Initializer, Linear, LinearConfig};
use burn::tensor::activation::silu;
use burn::tensor::{Bool, Device, Tensor, TensorData};

use crate::config::PolicyNetConfig;
use crate::error::Result;
use crate::tokenizer::LanguageTokens;

/// Lengths of the three segments of a prefix, in token order.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PrefixLayout {
    /// Vision tokens (`views * 256`), first.
    pub vision: usize,
    /// Instruction tokens, second.
    pub language: usize,
    /// State tokens (1), last.
    pub state: usize,
}

impl PrefixLayout {
    /// Total prefix length.
    pub fn len(&self) -> usize {
        self.vision + self.language + self.state
    }

    /// Whether the prefix is empty (never, for a built network).
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// The encoded prefix of a batch.
#[derive(Debug, Clone)]
pub struct Prefix {
    /// Prefix tokens `[batch, prefix_len, d_vision]` (after the prefix layers, if any).
    pub tokens: Tensor<3>,
    /// `[batch, prefix_len]`, `true` at padding keys (padded instruction positions).
    pub key_padding: Tensor<2, Bool>,
    /// Segment lengths.
    pub layout: PrefixLayout,
    /// The normalized robot state the state token was made from, `[batch, state_dim]`: the
    /// input of the action expert's state embedding (`policy.state_to_actions`).
    pub state: Tensor<2>,
}

impl Prefix {
    /// Batch size.
    pub fn batch_size(&self) -> usize {
        self.tokens.dims()[0]
    }

    /// The vision segment `[batch, views * 256, d_vision]`.
    pub fn vision_tokens(&self) -> Tensor<3> {
        self.tokens.clone().narrow(1, 0, self.layout.vision)
    }

    /// A context vector per sample: the mean of the non-padding instruction tokens concatenated
    /// with the state token, `[batch, 2 * d_vision]` (an input for the gaze head).
    pub fn context(&self) -> Tensor<2> {
        let [b, _, d] = self.tokens.dims();
        let l = self.layout;
        let language = self.tokens.clone().narrow(1, l.vision, l.language);
        let keep = self
            .key_padding
            .clone()
            .narrow(1, l.vision, l.language)
            .bool_not()
            .float()
            .reshape([b, l.language, 1]);
        let count = keep.clone().sum_dim(1).clamp_min(1.0);
        let pooled = (language * keep).sum_dim(1).div(count).reshape([b, d]);
        let state = self
            .tokens
            .clone()
            .narrow(1, l.vision + l.language, l.state)
            .mean_dim(1)
            .reshape([b, d]);
        Tensor::cat(vec![pooled, state], 1)
    }
}

/// Configuration of a [`PrefixEncoder`] (derived from a [`PolicyNetConfig`]).
#[derive(Config, Debug)]
pub struct PrefixEncoderConfig {
    /// Prefix width (the ViT's `d_model`).
    pub d_model: usize,
    /// Heads of the prefix layers.
    pub heads: usize,
    /// MLP ratio of the prefix layers.
    pub mlp_ratio: usize,
    /// Prefix transformer layers (0 = none).
    pub layers: usize,
    /// Robot state dimension.
    pub state_dim: usize,
    /// Instruction length in tokens.
    pub language_len: usize,
    /// Language vocabulary size.
    pub vocab_size: usize,
}

impl PrefixEncoderConfig {
    /// The prefix of a network configuration.
    pub fn from_net(cfg: &PolicyNetConfig) -> Self {
        PrefixEncoderConfig::new(
            cfg.vision.d_model,
            cfg.vision.heads,
            cfg.vision.mlp_ratio,
            cfg.policy.prefix_layers,
            cfg.state_dim,
            cfg.policy.max_language_tokens,
            cfg.vocab_size,
        )
    }

    /// Builds the language and state embeddings and the prefix layers (the ViT is passed in).
    pub fn init(&self, vit: Vit, device: &Device) -> PrefixEncoder {
        let d = self.d_model;
        let block = BlockConfig::new(d, self.heads).with_mlp_ratio(self.mlp_ratio);
        PrefixEncoder {
            vit,
            language: EmbeddingConfig::new(self.vocab_size, d)
                .with_initializer(Initializer::Normal {
                    mean: 0.0,
                    std: 0.02,
                })
                .init(device),
            language_pos: Initializer::Normal {
                mean: 0.0,
                std: 0.02,
            }
            .init([self.language_len, d], device),
            state_in: LinearConfig::new(self.state_dim, d).init(device),
            state_out: LinearConfig::new(d, d).init(device),
            layers: (0..self.layers).map(|_| block.init(device)).collect(),
            language_len: self.language_len,
        }
    }
}

/// Vision encoder, language embedding, state MLP and optional prefix layers.
#[derive(Module, Debug)]
pub struct PrefixEncoder {
    /// The ViT.
    pub vit: Vit,
    language: Embedding,
    /// Learned position embedding of instruction tokens `[language_len, d_vision]`.
    language_pos: Param<Tensor<2>>,
    state_in: Linear,
    state_out: Linear,
    layers: Vec<Block>,
    language_len: usize,
}

impl PrefixEncoder {
    /// Whether prefix transformer layers mix the tokens (then the prefix's vision segment differs
    /// from the ViT output).
    pub fn has_layers(&self) -> bool {
        !self.layers.is_empty()
    }

    /// Builds the prefix from vision tokens (shapes are checked by the caller), the prefix
    /// layers on `kernels`.
    ///
    /// # Shapes
    /// - `vision_tokens`: `[batch, views * 256, d_vision]`
    /// - `state`: `[batch, state_dim]` (normalized)
    /// - `language`: `[batch, language_len]`
    pub fn forward(
        &self,
        vision_tokens: Tensor<3>,
        state: Tensor<2>,
        language: &LanguageTokens,
        kernels: Kernels,
    ) -> Result<Prefix> {
        let [b, nv, d] = vision_tokens.dims();
        let l = self.language_len;
        let device = vision_tokens.device();
        let lang = self.language.forward(language.ids.clone())
            + self.language_pos.val().reshape([1, l, d]);
        let state_token = self
            .state_out
            .forward(silu(self.state_in.forward(state.clone())))
            .reshape([b, 1, d]);
        let mut tokens = Tensor::cat(vec![vision_tokens, lang, state_token], 1);
        let no_pad = |n: usize| {
            Tensor::<2, Bool>::from_data(TensorData::new(vec![false; b * n], [b, n]), &device)
        };
        let key_padding = Tensor::cat(vec![no_pad(nv), language.padding.clone(), no_pad(1)], 1);
        for layer in &self.layers {
            tokens = layer.forward(tokens, Some(key_padding.clone()), kernels);
        }
        Ok(Prefix {
            tokens,
            key_padding,
            layout: PrefixLayout {
                vision: nv,
                language: l,
                state: 1,
            },
            state,
        })
    }
}
