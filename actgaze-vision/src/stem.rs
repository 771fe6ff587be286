//! The convolutional stem (`vision.stem = "conv"`): pixels of one view to its 16x16 token grid.
//!
//! A linear patch embedding sees each `p x p` patch as an unordered vector and must learn from
//! scratch where an edge lies inside it; early convolutions share that work across positions and
//! learn object position far faster (Xiao et al., "Early Convolutions Help Transformers See
//! Better", 2021). The stem halves the resolution with 3x3 convolutions of stride 2 (padding 1)
//! while the remaining downsampling factor is even, then applies one convolution of the remaining
//! odd stride `s > 1` (kernel `s`, padding 0), with GELU between layers and a final 1x1 projection
//! to `d_model`. So an image of side `16 p` always gives the 16x16 grid: `p = 4` (64 px) is two
//! stride-2 layers, `p = 6` (96 px) a stride-2 and a stride-3 layer, `p = 8` (128 px) three
//! stride-2 layers, `p = 1` (16 px) the projection alone. Layer `i` has `min(16 * 2^i, d_model)`
//! output channels.

use crate::fused::{Kernels, gelu};
use actgaze_core::GRID;
use burn::config::Config;
use burn::module::Module;
use burn::nn::PaddingConfig2d;
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::tensor::{Device, Tensor};

/// Output channels of the first stem layer; each further layer doubles them up to `d_model`.
const FIRST_WIDTH: usize = 16;

/// One downsampling layer of the stem.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct StemLayer {
    /// Input channels.
    pub channels_in: usize,
    /// Output channels.
    pub channels_out: usize,
    /// Square kernel side.
    pub kernel: usize,
    /// Stride in both directions.
    pub stride: usize,
    /// Zero padding on every side.
    pub padding: usize,
}

impl StemLayer {
    /// Forward FLOPs (multiply-adds times two) for an output of `side x side` pixels.
    fn flops(&self, side: usize) -> u64 {
        let (s, k) = (side as u64, self.kernel as u64);
        2 * s * s * k * k * self.channels_in as u64 * self.channels_out as u64
    }
}

/// Configuration of a [`ConvStem`].
#[derive(Config, Debug)]
pub struct ConvStemConfig {
    /// Patch side `p = image side / 16` in pixels: the total downsampling factor.
    pub patch_side: usize,
    /// Token width.
    pub d_model: usize,
}

impl ConvStemConfig {
    /// The downsampling layers, in order (empty for `patch_side = 1`). The caller guarantees
    /// `patch_side > 0` and `d_model > 0` ([`crate::VitConfig::validate`]).
    pub fn layers(&self) -> Vec<StemLayer> {
        let mut out = Vec::new();
        let mut remaining = self.patch_side;
        let mut channels_in = 3;
        let mut push = |kernel: usize, stride: usize, padding: usize| {
            let channels_out = (FIRST_WIDTH << out.len().min(16)).min(self.d_model);
            out.push(StemLayer {
                channels_in,
                channels_out,
                kernel,
                stride,
                padding,
            });
            channels_in = channels_out;
        };
        while remaining > 1 && remaining.is_multiple_of(2) {
            push(3, 2, 1);
            remaining /= 2;
        }
        if remaining > 1 {
            push(remaining, remaining, 0);
        }
        out
    }

    /// Input channels of the final 1x1 projection.
    fn projection_in(layers: &[StemLayer]) -> usize {
        layers.last().map_or(3, |l| l.channels_out)
    }

    /// Builds the stem with freshly initialized weights (burn's default convolution init).
    pub fn init(&self, device: &Device) -> ConvStem {
        let layers = self.layers();
        let convs = layers
            .iter()
            .map(|l| {
                Conv2dConfig::new([l.channels_in, l.channels_out], [l.kernel, l.kernel])
                    .with_stride([l.stride, l.stride])
                    .with_padding(PaddingConfig2d::Explicit(
                        l.padding, l.padding, l.padding, l.padding,
                    ))
                    .init(device)
            })
            .collect();
        let proj =
            Conv2dConfig::new([Self::projection_in(&layers), self.d_model], [1, 1]).init(device);
        ConvStem {
            convs,
            proj,
            d_model: self.d_model,
        }
    }

    /// Forward FLOPs (multiply-adds times two) of one view: each layer's output pixels times
    /// `kernel^2 * channels_in * channels_out`, plus the 1x1 projection on the 256 grid cells.
    pub fn flops(&self) -> u64 {
        let layers = self.layers();
        let mut side = GRID * self.patch_side;
        let mut total = 0;
        for l in &layers {
            side /= l.stride;
            total += l.flops(side);
        }
        total
            + StemLayer {
                channels_in: Self::projection_in(&layers),
                channels_out: self.d_model,
                kernel: 1,
                stride: 1,
                padding: 0,
            }
            .flops(GRID)
    }
}

/// The convolutional stem: `[n, 3, 16 p, 16 p]` pixels to `[n, 256, d_model]` tokens.
#[derive(Module, Debug)]
pub struct ConvStem {
    /// The downsampling convolutions (3x3 stride 2, then at most one of the odd stride).
    convs: Vec<Conv2d>,
    /// The final 1x1 projection to `d_model`.
    proj: Conv2d,
    d_model: usize,
}

impl ConvStem {
    /// Applies the stem with `kernels` (its owner's choice; the side is checked by
    /// [`crate::Vit::encode_views`]).
    ///
    /// # Shapes
    /// - `images`: `[n, 3, 16 p, 16 p]` (already mapped to [-1, 1])
    /// - output: `[n, 256, d_model]`, row-major over the grid (`row * 16 + col`)
    pub fn forward(&self, images: Tensor<4>, kernels: Kernels) -> Tensor<3> {
        let n = images.dims()[0];
        let mut x = images;
        for conv in &self.convs {
            x = gelu(conv.forward(x), kernels);
        }
        let x = self.proj.forward(x);
        debug_assert_eq!(
            x.dims()[2..],
            [GRID, GRID],
            "the stem ends on the 16x16 grid"
        );
        x.reshape([n, self.d_model, GRID * GRID]).swap_dims(1, 2)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn plan(p: usize, d: usize) -> Vec<(usize, usize, usize, usize, usize)> {
        ConvStemConfig::new(p, d)
            .layers()
            .iter()
            .map(|l| (l.channels_in, l.channels_out, l.kernel, l.stride, l.padding))
            .collect()
    }

    #[test]
    fn the_layers_downsample_by_exactly_the_patch_side() {
        assert_eq!(plan(1, 64), vec![]);
        assert_eq!(plan(2, 64), vec![(3, 16, 3, 2, 1)]);
        assert_eq!(plan(4, 64), vec![(3, 16, 3, 2, 1), (16, 32, 3, 2, 1)]);
        assert_eq!(plan(6, 64), vec![(3, 16, 3, 2, 1), (16, 32, 3, 3, 0)]);
        assert_eq!(
            plan(8, 64),
            vec![(3, 16, 3, 2, 1), (16, 32, 3, 2, 1), (32, 64, 3, 2, 1)]
        );
        assert_eq!(plan(5, 64), vec![(3, 16, 5, 5, 0)]);
        // Widths stop at d_model.
        assert_eq!(
            plan(8, 24),
            vec![(3, 16, 3, 2, 1), (16, 24, 3, 2, 1), (24, 24, 3, 2, 1)]
        );
        for p in 1..=12 {
            let product: usize = ConvStemConfig::new(p, 32)
                .layers()
                .iter()
                .map(|l| l.stride)
                .product();
            assert_eq!(product, p, "p = {p}");
        }
    }

    #[test]
    fn flops_count_every_layer() {
        // p = 4, d = 64: 32x32 outputs of a 3x3 3->16 conv, 16x16 outputs of a 3x3 16->32 conv,
        // then the 1x1 32->64 projection on 256 cells.
        let expected = 2 * (32 * 32 * 9 * 3 * 16 + 16 * 16 * 9 * 16 * 32 + 256 * 32 * 64);
        assert_eq!(ConvStemConfig::new(4, 64).flops(), expected);
        assert_eq!(ConvStemConfig::new(1, 64).flops(), 2 * 256 * 3 * 64);
    }
}
