//! The ViT: patch embedding on the 16x16 grid (the convolutional stem of [`crate::stem`] or a
//! linear map of each flattened patch, `vision.stem`), learned 2-D position and view embeddings,
//! pre-norm blocks with weights shared across views, and a final LayerNorm.

use actgaze_core::config::{PositionInit, VisionConfig, VisionStem};
use actgaze_core::{GRID, PATCHES_PER_VIEW};
use burn::config::Config;
use burn::module::{Module, Param};
use burn::nn::{Initializer, LayerNorm, LayerNormConfig, Linear, LinearConfig};
use burn::tensor::{Device, Int, Tensor, TensorData};

use crate::block::{Block, BlockConfig};
use crate::error::{Result, VisionError};
use crate::fused::Kernels;
use crate::stem::{ConvStem, ConvStemConfig};

/// Configuration of a [`Vit`].
#[derive(Config, Debug)]
pub struct VitConfig {
    /// Image side in pixels; a positive multiple of 16 (patch side = side / 16).
    pub image_side: usize,
    /// Camera views the encoder has view embeddings for.
    pub views: usize,
    /// Token width.
    #[config(default = 64)]
    pub d_model: usize,
    /// Transformer blocks.
    #[config(default = 2)]
    pub layers: usize,
    /// Attention heads; must divide `d_model`.
    #[config(default = 4)]
    pub heads: usize,
    /// MLP hidden width as a multiple of `d_model`.
    #[config(default = 2)]
    pub mlp_ratio: usize,
    /// Patch embedding: the convolutional stem or the linear patch embedding.
    #[config(default = "VisionStem::Conv")]
    pub stem: VisionStem,
    /// How the position embedding starts (random rows or the 2-D sine-cosine table).
    #[config(default = "PositionInit::Random")]
    pub pos_embed: PositionInit,
}

impl VitConfig {
    /// The encoder described by the experiment's `[vision]` section.
    pub fn from_core(vision: &VisionConfig, image_side: usize, views: usize) -> Self {
        VitConfig::new(image_side, views)
            .with_d_model(vision.d_model)
            .with_layers(vision.layers)
            .with_heads(vision.heads)
            .with_mlp_ratio(vision.mlp_ratio)
            .with_stem(vision.stem)
            .with_pos_embed(vision.pos_embed)
    }

    /// Rejects configurations that cannot build an encoder.
    ///
    /// # Errors
    /// [`VisionError::ImageSide`] for a side that is not a positive multiple of 16,
    /// [`VisionError::Config`] naming the first other bad field.
    pub fn validate(&self) -> Result<()> {
        if self.image_side == 0 || !self.image_side.is_multiple_of(GRID) {
            return Err(VisionError::ImageSide {
                side: self.image_side,
            });
        }
        let positive = [
            ("views", self.views),
            ("d_model", self.d_model),
            ("heads", self.heads),
            ("mlp_ratio", self.mlp_ratio),
        ];
        for (field, value) in positive {
            if value == 0 {
                return Err(VisionError::Config {
                    field,
                    reason: "must be > 0".into(),
                });
            }
        }
        if !self.d_model.is_multiple_of(self.heads) {
            return Err(VisionError::Config {
                field: "heads",
                reason: format!("{} does not divide d_model = {}", self.heads, self.d_model),
            });
        }
        Ok(())
    }

    /// Patch side in pixels.
    pub fn patch_side(&self) -> usize {
        self.image_side / GRID
    }

    /// Builds the encoder with freshly initialized weights (from the device's RNG).
    ///
    /// # Errors
    /// See [`VitConfig::validate`].
    pub fn init(&self, device: &Device) -> Result<Vit> {
        self.validate()?;
        let p = self.patch_side();
        let d = self.d_model;
        let embed_init = Initializer::Normal {
            mean: 0.0,
            std: 0.02,
        };
        let block = BlockConfig::new(d, self.heads).with_mlp_ratio(self.mlp_ratio);
        let (patch_embed, stem) = match self.stem {
            VisionStem::Linear => (Some(LinearConfig::new(3 * p * p, d).init(device)), None),
            VisionStem::Conv => (None, Some(ConvStemConfig::new(p, d).init(device))),
        };
        Ok(Vit {
            patch_embed,
            stem,
            pos_embed: match self.pos_embed {
                PositionInit::Random => embed_init.init([PATCHES_PER_VIEW, d], device),
                PositionInit::Sincos => Param::from_tensor(Tensor::from_data(
                    TensorData::new(sincos_table(d), [PATCHES_PER_VIEW, d]),
                    device,
                )),
            },
            view_embed: embed_init.init([self.views, d], device),
            blocks: (0..self.layers).map(|_| block.init(device)).collect(),
            norm: LayerNormConfig::new(d).init(device),
            image_side: self.image_side,
            views: self.views,
            d_model: d,
            kernels: Kernels::default(),
        })
    }

    /// Estimated forward FLOPs to encode one view (multiply-adds times two): the patch
    /// embedding (see [`ConvStemConfig::flops`] for the stem) and the blocks.
    pub fn flops_per_view(&self) -> u64 {
        let p = self.patch_side();
        let patch = match self.stem {
            VisionStem::Linear => 2 * (PATCHES_PER_VIEW * 3 * p * p * self.d_model) as u64,
            VisionStem::Conv => ConvStemConfig::new(p, self.d_model).flops(),
        };
        patch + self.layers as u64 * Block::flops(self.d_model, self.mlp_ratio, PATCHES_PER_VIEW)
    }
}

/// The 2-D sine-cosine position table `[256, d]` (row-major over the grid, as MAE builds it):
/// the first `d / 2` columns code the grid row, the rest the column, each half as
/// `sin(pos * w_k)` then `cos(pos * w_k)` for `w_k = 10000^(-k / (d / 4))`, `k < d / 4`. For a
/// width that is not a multiple of 4 the last columns stay zero.
pub fn sincos_table(d: usize) -> Vec<f32> {
    let quarter = d / 4;
    let mut out = vec![0.0f32; PATCHES_PER_VIEW * d];
    for (i, row) in out.chunks_exact_mut(d).enumerate() {
        for (axis, pos) in [(0, i / GRID), (1, i % GRID)] {
            let base = axis * 2 * quarter;
            for k in 0..quarter {
                let w = 10000f64.powf(-(k as f64) / quarter.max(1) as f64);
                let a = pos as f64 * w;
                row[base + k] = a.sin() as f32;
                row[base + quarter + k] = a.cos() as f32;
            }
        }
    }
    out
}

/// ViT encoder: every view is encoded independently with the same weights, so the tokens of one
/// view can be recomputed without touching the others.
#[derive(Module, Debug)]
pub struct Vit {
    /// The linear patch embedding `[3 p^2 -> d_model]` (`vision.stem = "linear"`).
    patch_embed: Option<Linear>,
    /// The convolutional stem (`vision.stem = "conv"`).
    stem: Option<ConvStem>,
    /// Learned 2-D position embedding, one row per patch of the 16x16 grid: `[256, d_model]`.
    pos_embed: Param<Tensor<2>>,
    /// Learned view embedding: `[views, d_model]`.
    view_embed: Param<Tensor<2>>,
    blocks: Vec<Block>,
    norm: LayerNorm,
    image_side: usize,
    views: usize,
    d_model: usize,
    /// The kernels of its stem, blocks and final LayerNorm ([`Kernels::Fused`] when built;
    /// [`Vit::with_kernels`]). Not part of the record: a loaded encoder keeps its own.
    #[module(skip)]
    kernels: Kernels,
}

impl Vit {
    /// The encoder with its ops on `kernels`.
    #[must_use]
    pub fn with_kernels(mut self, kernels: Kernels) -> Self {
        self.kernels = kernels;
        self
    }

    /// The kernels its ops run on.
    pub fn kernels(&self) -> Kernels {
        self.kernels
    }

    /// Token width.
    pub fn d_model(&self) -> usize {
        self.d_model
    }

    /// Views the encoder has view embeddings for.
    pub fn views(&self) -> usize {
        self.views
    }

    /// Image side the encoder was built for.
    pub fn image_side(&self) -> usize {
        self.image_side
    }

    /// Encodes all views.
    ///
    /// # Shapes
    /// - `images`: `[batch, views, 3, height, width]`, f32 in [0, 1], `views` as configured
    /// - output: `[batch, views * 256, d_model]`, view-major (index `v * 256 + row * 16 + col`)
    ///
    /// # Errors
    /// [`VisionError::ImageSide`] or [`VisionError::Shape`] when `images` does not match the
    /// configuration.
    pub fn forward(&self, images: Tensor<5>) -> Result<Tensor<3>> {
        let [_, v, _, _, _] = images.dims();
        if v != self.views {
            return Err(VisionError::shape(
                "images",
                format!("[batch, {}, 3, {s}, {s}]", self.views, s = self.image_side),
                images.dims(),
            ));
        }
        let ids: Vec<usize> = (0..v).collect();
        self.encode_views(images, &ids)
    }

    /// Encodes a subset of views: `images[:, i]` is view `view_ids[i]` (which selects its view
    /// embedding). Used by Stage II to recompute only the view an intervention touches.
    ///
    /// # Shapes
    /// - `images`: `[batch, k, 3, height, width]` with `k = view_ids.len()`
    /// - output: `[batch, k * 256, d_model]`, in the order of `view_ids`
    ///
    /// # Errors
    /// [`VisionError::ImageSide`], [`VisionError::Shape`] or [`VisionError::ViewIndex`].
    pub fn encode_views(&self, images: Tensor<5>, view_ids: &[usize]) -> Result<Tensor<3>> {
        let [b, k, c, h, w] = images.dims();
        if h != w || !h.is_multiple_of(GRID) || h == 0 {
            return Err(VisionError::ImageSide {
                side: if h != w { h.max(w) } else { h },
            });
        }
        if c != 3 || h != self.image_side || k != view_ids.len() || k == 0 || b == 0 {
            return Err(VisionError::shape(
                "images",
                format!(
                    "[batch >= 1, {}, 3, {s}, {s}]",
                    view_ids.len(),
                    s = self.image_side
                ),
                images.dims(),
            ));
        }
        if let Some(&view) = view_ids.iter().find(|&&i| i >= self.views) {
            return Err(VisionError::ViewIndex {
                view,
                views: self.views,
            });
        }
        let d = self.d_model;
        let p = h / GRID;
        let n = PATCHES_PER_VIEW;
        let device = images.device();
        let pixels = images.mul_scalar(2.0).sub_scalar(1.0);
        let ids = Tensor::<1, Int>::from_data(
            TensorData::new(view_ids.iter().map(|&i| i as i64).collect::<Vec<_>>(), [k]),
            &device,
        );
        // burn initializes a parameter lazily, at its first use: the view and position
        // embeddings are read before the patch embedding, as they always were, so that a seeded
        // `vision.stem = "linear"` network draws exactly the weights it drew before the stem
        // existed.
        let view = self.view_embed.val().select(0, ids).reshape([1, k, 1, d]);
        let pos = self.pos_embed.val().reshape([1, 1, n, d]);
        let embedded = match (&self.stem, &self.patch_embed) {
            (Some(stem), _) => stem.forward(pixels.reshape([b * k, c, h, w]), self.kernels),
            (None, Some(linear)) => {
                // [b*k, 3, 16, p, 16, p] -> [b*k, 16, 16, 3, p, p] -> flattened patches
                let patches = pixels
                    .reshape([b * k, c, GRID, p, GRID, p])
                    .permute([0, 2, 4, 1, 3, 5])
                    .reshape([b * k, n, c * p * p]);
                linear.forward(patches)
            }
            (None, None) => unreachable!("VitConfig::init builds a stem or a patch embedding"),
        };
        let x = embedded.reshape([b, k, n, d]) + pos + view;
        let mut x = x.reshape([b * k, n, d]);
        for block in &self.blocks {
            x = block.forward(x, None, self.kernels);
        }
        Ok(crate::fused::layer_norm(&self.norm, x, self.kernels).reshape([b, k * n, d]))
    }
}

/// Replaces the tokens of one view in a full set of vision tokens.
///
/// # Shapes
/// - `tokens`: `[batch, views * 256, d_model]`
/// - `view_tokens`: `[batch, 256, d_model]`
/// - output: `[batch, views * 256, d_model]`
///
/// # Errors
/// [`VisionError::Shape`] or [`VisionError::ViewIndex`].
pub fn splice_view(tokens: Tensor<3>, view: usize, view_tokens: Tensor<3>) -> Result<Tensor<3>> {
    let [b, n, d] = tokens.dims();
    let views = n / PATCHES_PER_VIEW;
    if !n.is_multiple_of(PATCHES_PER_VIEW) {
        return Err(VisionError::shape(
            "tokens",
            "[batch, views * 256, d_model]",
            tokens.dims(),
        ));
    }
    if view >= views {
        return Err(VisionError::ViewIndex { view, views });
    }
    if view_tokens.dims() != [b, PATCHES_PER_VIEW, d] {
        return Err(VisionError::shape(
            "view_tokens",
            format!("[{b}, {PATCHES_PER_VIEW}, {d}]"),
            view_tokens.dims(),
        ));
    }
    let start = view * PATCHES_PER_VIEW;
    Ok(tokens.slice_assign([0..b, start..start + PATCHES_PER_VIEW, 0..d], view_tokens))
}
