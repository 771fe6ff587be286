//! torchvision's ResNet-18 up to `layer4` (what LeRobot's `IntermediateLayerGetter` keeps), with
//! `FrozenBatchNorm2d`: `model.backbone.{conv1, bn1, layer1..4}`.

use burn::tensor::Tensor;
use burn::tensor::activation::relu;
use burn::tensor::module::max_pool2d;
use burn::tensor::ops::MaxPoolOptions;

use crate::error::Result;
use crate::nn::{Conv2d, FrozenBatchNorm2d, Loader};
use crate::weights::StateDict;

/// torchvision's `BasicBlock`: two 3x3 convolutions and an identity or 1x1 downsample shortcut.
#[derive(Debug, Clone)]
pub struct BasicBlock {
    /// 3x3, stride 1 or 2, no bias.
    pub conv1: Conv2d,
    /// After `conv1`.
    pub bn1: FrozenBatchNorm2d,
    /// 3x3, stride 1, no bias.
    pub conv2: Conv2d,
    /// After `conv2`.
    pub bn2: FrozenBatchNorm2d,
    /// `downsample.0` (1x1 conv, no bias) and `downsample.1` (batch norm).
    pub downsample: Option<(Conv2d, FrozenBatchNorm2d)>,
}

impl BasicBlock {
    fn load(l: &Loader, name: &str, stride: usize, downsample: bool) -> Result<Self> {
        Ok(Self {
            conv1: Conv2d::load(l, &format!("{name}.conv1"), false, stride, 1)?,
            bn1: FrozenBatchNorm2d::load(l, &format!("{name}.bn1"))?,
            conv2: Conv2d::load(l, &format!("{name}.conv2"), false, 1, 1)?,
            bn2: FrozenBatchNorm2d::load(l, &format!("{name}.bn2"))?,
            downsample: if downsample {
                Some((
                    Conv2d::load(l, &format!("{name}.downsample.0"), false, stride, 0)?,
                    FrozenBatchNorm2d::load(l, &format!("{name}.downsample.1"))?,
                ))
            } else {
                None
            },
        })
    }

    fn save(&self, name: &str, out: &mut StateDict) {
        self.conv1.save(&format!("{name}.conv1"), out);
        self.bn1.save(&format!("{name}.bn1"), out);
        self.conv2.save(&format!("{name}.conv2"), out);
        self.bn2.save(&format!("{name}.bn2"), out);
        if let Some((c, b)) = &self.downsample {
            c.save(&format!("{name}.downsample.0"), out);
            b.save(&format!("{name}.downsample.1"), out);
        }
    }

    fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let out = relu(self.bn1.forward(self.conv1.forward(x.clone())));
        let out = self.bn2.forward(self.conv2.forward(out));
        let identity = match &self.downsample {
            Some((c, b)) => b.forward(c.forward(x)),
            None => x,
        };
        relu(out + identity)
    }
}

/// ResNet-18's stem and four stages; returns `layer4`'s map `[B, 512, H/32, W/32]`.
#[derive(Debug, Clone)]
pub struct ResNet18Backbone {
    /// 7x7, stride 2, padding 3, no bias.
    pub conv1: Conv2d,
    /// After `conv1`.
    pub bn1: FrozenBatchNorm2d,
    /// `layer1` .. `layer4`, two blocks each.
    pub layers: Vec<[BasicBlock; 2]>,
}

impl ResNet18Backbone {
    /// Loads it from `name` (`model.backbone`).
    ///
    /// # Errors
    /// When a tensor is missing.
    pub fn load(l: &Loader, name: &str) -> Result<Self> {
        let mut layers = Vec::with_capacity(4);
        for i in 1..=4 {
            let stride = if i == 1 { 1 } else { 2 };
            layers.push([
                BasicBlock::load(l, &format!("{name}.layer{i}.0"), stride, i > 1)?,
                BasicBlock::load(l, &format!("{name}.layer{i}.1"), 1, false)?,
            ]);
        }
        Ok(Self {
            conv1: Conv2d::load(l, &format!("{name}.conv1"), false, 2, 3)?,
            bn1: FrozenBatchNorm2d::load(l, &format!("{name}.bn1"))?,
            layers,
        })
    }

    /// Saves under `name`.
    pub fn save(&self, name: &str, out: &mut StateDict) {
        self.conv1.save(&format!("{name}.conv1"), out);
        self.bn1.save(&format!("{name}.bn1"), out);
        for (i, [a, b]) in self.layers.iter().enumerate() {
            a.save(&format!("{name}.layer{}.0", i + 1), out);
            b.save(&format!("{name}.layer{}.1", i + 1), out);
        }
    }

    /// `[B, 3, H, W]` (normalized) to `[B, 512, h, w]`.
    pub fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let x = relu(self.bn1.forward(self.conv1.forward(x)));
        let pool = MaxPoolOptions::new([3, 3])
            .with_stride([2, 2])
            .with_padding([1, 1]);
        let mut x = max_pool2d(x, pool);
        for [a, b] in &self.layers {
            x = b.forward(a.forward(x));
        }
        x
    }
}
