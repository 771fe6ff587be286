//! ACT's transformer: `ActEncoderLayer` / `ActDecoderLayer` (LeRobot's `ACTEncoderLayer` /
//! `ACTDecoderLayer`, post-norm or pre-norm), the stacks around them, and the 2-D sinusoidal
//! position embedding of the image feature maps (`ACTSinusoidalPositionEmbedding2d`).
//! Sequences are batch first here, `[B, S, d]` (LeRobot's are `[S, B, d]`; the arithmetic is the
//! same per token).

use burn::tensor::activation::{gelu, relu};
use burn::tensor::{Bool, Tensor};

use crate::config::{ActConfig, Activation};
use crate::error::Result;
use crate::nn::{LayerNorm, Linear, Loader, MultiheadAttention};
use crate::weights::StateDict;

fn activate(x: Tensor<3>, a: Activation) -> Tensor<3> {
    match a {
        Activation::Relu => relu(x),
        Activation::Gelu => gelu(x),
    }
}

/// LeRobot's `ACTEncoderLayer`.
#[derive(Debug, Clone)]
pub struct ActEncoderLayer {
    /// Self-attention.
    pub self_attn: MultiheadAttention,
    /// `d -> dim_feedforward`.
    pub linear1: Linear,
    /// `dim_feedforward -> d`.
    pub linear2: Linear,
    /// Around the attention.
    pub norm1: LayerNorm,
    /// Around the feed-forward.
    pub norm2: LayerNorm,
    /// Pre-norm (`true`) or post-norm.
    pub pre_norm: bool,
    /// The feed-forward activation.
    pub activation: Activation,
}

impl ActEncoderLayer {
    /// Loads it from `name`.
    ///
    /// # Errors
    /// When a tensor is missing.
    pub fn load(l: &Loader, name: &str, c: &ActConfig) -> Result<Self> {
        Ok(Self {
            self_attn: MultiheadAttention::load(l, &format!("{name}.self_attn"), c.n_heads)?,
            linear1: Linear::load(l, &format!("{name}.linear1"))?,
            linear2: Linear::load(l, &format!("{name}.linear2"))?,
            norm1: LayerNorm::load(l, &format!("{name}.norm1"))?,
            norm2: LayerNorm::load(l, &format!("{name}.norm2"))?,
            pre_norm: c.pre_norm,
            activation: c.activation(),
        })
    }

    /// Saves under `name`.
    pub fn save(&self, name: &str, out: &mut StateDict) {
        self.self_attn.save(&format!("{name}.self_attn"), out);
        self.linear1.save(&format!("{name}.linear1"), out);
        self.linear2.save(&format!("{name}.linear2"), out);
        self.norm1.save(&format!("{name}.norm1"), out);
        self.norm2.save(&format!("{name}.norm2"), out);
    }

    /// `x: [B, S, d]`, `pos: [B, S, d]`.
    pub fn forward(&self, x: Tensor<3>, pos: &Tensor<3>) -> Tensor<3> {
        self.forward_masked(x, pos, None)
    }

    /// [`Self::forward`] with the self-attention's `key_padding_mask` `[B, S]` (`true`: the
    /// token is not attended to), as LeRobot's VAE encoder passes it.
    pub fn forward_masked(
        &self,
        x: Tensor<3>,
        pos: &Tensor<3>,
        key_padding_mask: Option<&Tensor<2, Bool>>,
    ) -> Tensor<3> {
        let skip = x.clone();
        let x = if self.pre_norm {
            self.norm1.forward(x)
        } else {
            x
        };
        let qk = x.clone() + pos.clone();
        let x = skip
            + self
                .self_attn
                .forward_masked(qk.clone(), qk, x, key_padding_mask)
                .0;
        let (skip, x) = if self.pre_norm {
            (x.clone(), self.norm2.forward(x))
        } else {
            let x = self.norm1.forward(x);
            (x.clone(), x)
        };
        let x = skip
            + self
                .linear2
                .forward(activate(self.linear1.forward(x), self.activation));
        if self.pre_norm {
            x
        } else {
            self.norm2.forward(x)
        }
    }
}

/// LeRobot's `ACTEncoder`: the layers, then a final norm only with pre-norm.
#[derive(Debug, Clone)]
pub struct ActEncoder {
    /// `layers.N`.
    pub layers: Vec<ActEncoderLayer>,
    /// `norm` (pre-norm only; Identity otherwise).
    pub norm: Option<LayerNorm>,
}

impl ActEncoder {
    /// Loads `n_layers` layers from `name` (`model.encoder`).
    ///
    /// # Errors
    /// When a tensor is missing.
    pub fn load(l: &Loader, name: &str, c: &ActConfig, n_layers: usize) -> Result<Self> {
        let layers = (0..n_layers)
            .map(|i| ActEncoderLayer::load(l, &format!("{name}.layers.{i}"), c))
            .collect::<Result<_>>()?;
        let norm = if c.pre_norm {
            Some(LayerNorm::load(l, &format!("{name}.norm"))?)
        } else {
            None
        };
        Ok(Self { layers, norm })
    }

    /// Saves under `name`.
    pub fn save(&self, name: &str, out: &mut StateDict) {
        for (i, layer) in self.layers.iter().enumerate() {
            layer.save(&format!("{name}.layers.{i}"), out);
        }
        if let Some(n) = &self.norm {
            n.save(&format!("{name}.norm"), out);
        }
    }

    /// `x: [B, S, d]`, `pos: [B, S, d]`.
    pub fn forward(&self, x: Tensor<3>, pos: &Tensor<3>) -> Tensor<3> {
        self.forward_masked(x, pos, None)
    }

    /// [`Self::forward`] with a `key_padding_mask` `[B, S]` for every layer (LeRobot's
    /// `ACTEncoder.forward(x, pos_embed, key_padding_mask)`).
    pub fn forward_masked(
        &self,
        mut x: Tensor<3>,
        pos: &Tensor<3>,
        key_padding_mask: Option<&Tensor<2, Bool>>,
    ) -> Tensor<3> {
        for layer in &self.layers {
            x = layer.forward_masked(x, pos, key_padding_mask);
        }
        match &self.norm {
            Some(n) => n.forward(x),
            None => x,
        }
    }
}

/// LeRobot's `ACTDecoderLayer`.
#[derive(Debug, Clone)]
pub struct ActDecoderLayer {
    /// Self-attention over the queries.
    pub self_attn: MultiheadAttention,
    /// Cross-attention to the encoder.
    pub multihead_attn: MultiheadAttention,
    /// `d -> dim_feedforward`.
    pub linear1: Linear,
    /// `dim_feedforward -> d`.
    pub linear2: Linear,
    /// Around the self-attention.
    pub norm1: LayerNorm,
    /// Around the cross-attention.
    pub norm2: LayerNorm,
    /// Around the feed-forward.
    pub norm3: LayerNorm,
    /// Pre-norm (`true`) or post-norm.
    pub pre_norm: bool,
    /// The feed-forward activation.
    pub activation: Activation,
}

impl ActDecoderLayer {
    /// Loads it from `name`.
    ///
    /// # Errors
    /// When a tensor is missing.
    pub fn load(l: &Loader, name: &str, c: &ActConfig) -> Result<Self> {
        Ok(Self {
            self_attn: MultiheadAttention::load(l, &format!("{name}.self_attn"), c.n_heads)?,
            multihead_attn: MultiheadAttention::load(
                l,
                &format!("{name}.multihead_attn"),
                c.n_heads,
            )?,
            linear1: Linear::load(l, &format!("{name}.linear1"))?,
            linear2: Linear::load(l, &format!("{name}.linear2"))?,
            norm1: LayerNorm::load(l, &format!("{name}.norm1"))?,
            norm2: LayerNorm::load(l, &format!("{name}.norm2"))?,
            norm3: LayerNorm::load(l, &format!("{name}.norm3"))?,
            pre_norm: c.pre_norm,
            activation: c.activation(),
        })
    }

    /// Saves under `name`.
    pub fn save(&self, name: &str, out: &mut StateDict) {
        self.self_attn.save(&format!("{name}.self_attn"), out);
        self.multihead_attn
            .save(&format!("{name}.multihead_attn"), out);
        self.linear1.save(&format!("{name}.linear1"), out);
        self.linear2.save(&format!("{name}.linear2"), out);
        self.norm1.save(&format!("{name}.norm1"), out);
        self.norm2.save(&format!("{name}.norm2"), out);
        self.norm3.save(&format!("{name}.norm3"), out);
    }

    /// `x, dpos: [B, chunk, d]`; `enc, enc_pos: [B, S, d]`. Returns the layer's output and its
    /// cross-attention weights of the queries to the encoder tokens averaged over the heads,
    /// `[B, chunk, S]`.
    pub fn forward(
        &self,
        x: Tensor<3>,
        enc: &Tensor<3>,
        dpos: &Tensor<3>,
        enc_pos: &Tensor<3>,
    ) -> (Tensor<3>, Tensor<3>) {
        let skip = x.clone();
        let x = if self.pre_norm {
            self.norm1.forward(x)
        } else {
            x
        };
        let qk = x.clone() + dpos.clone();
        let x = skip + self.self_attn.forward(qk.clone(), qk, x);
        let (skip, x) = if self.pre_norm {
            (x.clone(), self.norm2.forward(x))
        } else {
            let x = self.norm1.forward(x);
            (x.clone(), x)
        };
        let (cross, weights) = self.multihead_attn.forward_weights(
            x + dpos.clone(),
            enc.clone() + enc_pos.clone(),
            enc.clone(),
        );
        let x = skip + cross;
        let (skip, x) = if self.pre_norm {
            (x.clone(), self.norm3.forward(x))
        } else {
            let x = self.norm2.forward(x);
            (x.clone(), x)
        };
        let x = skip
            + self
                .linear2
                .forward(activate(self.linear1.forward(x), self.activation));
        let x = if self.pre_norm {
            x
        } else {
            self.norm3.forward(x)
        };
        (x, weights)
    }
}

/// LeRobot's `ACTDecoder`: the layers, then `norm` (always).
#[derive(Debug, Clone)]
pub struct ActDecoder {
    /// `layers.N`.
    pub layers: Vec<ActDecoderLayer>,
    /// The final norm.
    pub norm: LayerNorm,
}

impl ActDecoder {
    /// Loads it from `name` (`model.decoder`).
    ///
    /// # Errors
    /// When a tensor is missing.
    pub fn load(l: &Loader, name: &str, c: &ActConfig) -> Result<Self> {
        let layers = (0..c.n_decoder_layers)
            .map(|i| ActDecoderLayer::load(l, &format!("{name}.layers.{i}"), c))
            .collect::<Result<_>>()?;
        Ok(Self {
            layers,
            norm: LayerNorm::load(l, &format!("{name}.norm"))?,
        })
    }

    /// Saves under `name`.
    pub fn save(&self, name: &str, out: &mut StateDict) {
        for (i, layer) in self.layers.iter().enumerate() {
            layer.save(&format!("{name}.layers.{i}"), out);
        }
        self.norm.save(&format!("{name}.norm"), out);
    }

    /// See [`ActDecoderLayer::forward`]; returns the output after the final norm and each
    /// layer's head-averaged cross-attention weights `[B, chunk, S]`.
    pub fn forward(
        &self,
        mut x: Tensor<3>,
        enc: &Tensor<3>,
        dpos: &Tensor<3>,
        enc_pos: &Tensor<3>,
    ) -> (Tensor<3>, Vec<Tensor<3>>) {
        let mut weights = Vec::with_capacity(self.layers.len());
        for layer in &self.layers {
            let (y, w) = layer.forward(x, enc, dpos, enc_pos);
            x = y;
            weights.push(w);
        }
        (self.norm.forward(x), weights)
    }
}

/// LeRobot's `ACTSinusoidalPositionEmbedding2d` for a `h x w` feature map and `dim_model`
/// channels: `[dim_model * h * w]` values, channel-major (`[dim_model, h, w]`), the `y` half
/// first. Per axis, `D = dim_model / 2`: the 1-based index `v` is normalized to
/// `v / (v_last + 1e-6) * 2 pi`, divided by `10000^(2 floor(i / 2) / D)`, and channel `i` takes
/// its `sin` when `i` is even and its `cos` when odd. Computed in f32 as torch does.
pub fn sinusoidal_2d(dim_model: usize, h: usize, w: usize) -> Vec<f32> {
    let half = dim_model / 2;
    let two_pi = (2.0 * std::f64::consts::PI) as f32;
    let inv_freq: Vec<f32> = (0..half)
        .map(|i| 10000f32.powf((2 * (i / 2)) as f32 / half as f32))
        .collect();
    let axis = |n: usize, v: usize| (v + 1) as f32 / (n as f32 + 1e-6) * two_pi;
    let mut out = vec![0f32; dim_model * h * w];
    for (i, f) in inv_freq.iter().enumerate() {
        let wave = |v: f32| {
            let p = v / f;
            if i % 2 == 0 { p.sin() } else { p.cos() }
        };
        for r in 0..h {
            for c in 0..w {
                out[(i * h + r) * w + c] = wave(axis(h, r));
                out[((half + i) * h + r) * w + c] = wave(axis(w, c));
            }
        }
    }
    out
}

/// LeRobot's `create_sinusoidal_pos_embedding(num_positions, dimension)` (the VAE encoder's
/// fixed `vae_encoder_pos_enc`): `[n * dim]` values, row-major `[n, dim]`; position `p`,
/// channel `j`: `p / 10000^(2 floor(j / 2) / dim)`, its `sin` for even `j`, `cos` for odd,
/// computed in f64 (numpy) and rounded to f32.
pub fn sinusoidal_1d(n: usize, dim: usize) -> Vec<f32> {
    let mut out = Vec::with_capacity(n * dim);
    for p in 0..n {
        for j in 0..dim {
            let angle = p as f64 / 10000f64.powf((2 * (j / 2)) as f64 / dim as f64);
            out.push(if j % 2 == 0 { angle.sin() } else { angle.cos() } as f32);
        }
    }
    out
}
