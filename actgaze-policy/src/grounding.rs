//! The two visual-grounding baselines of the paper's Table III, as optional parts of a
//! [`crate::PolicyNet`]:
//!
//! - **CoT grounding** ([`CotGrounding`], [`cot_loss`]; ECoT / GraspVLA style): the network first predicts,
//!   per view and per object named in the instruction, a bounding box and whether the object is
//!   visible; the action expert is conditioned on that prediction through an embedding `e_b`
//!   added to every action token (beside the state embedding `e_s`). In training the condition
//!   is the label boxes (teacher forcing, [`BoxTargets`]); at inference it is the network's own
//!   prediction ([`crate::PolicyNet::cache`]). Loss: `L_act + box_weight * L_box`.
//! - **Implicit grounding** ([`CropDecoder`], [`implicit_loss`]; ReconVLA style): an auxiliary decoder reconstructs
//!   the crop of each named object's box from the policy's vision representation during
//!   training only; the acting policy never calls it. Loss: `L_act + recon_weight * L_recon`.
//!
//! Both read the vision tokens as the action expert sees them: the first expert layer's prefix
//! values `W_v LN(tokens)` over the vision tokens ([`crate::PolicyNet::grounding_features`]).
//! With the ViT frozen (`stage1.freeze_vision`) that projection is the trained representation
//! between the frozen encoder and the actions, so the auxiliary losses reach the acting policy;
//! with the ViT trained they reach the ViT as well. Per view, a learned query per object
//! attends over that view's 256 features ([`SlotReadout`]).
//!
//! Boxes are normalized `(cx, cy, w, h)` in `[0, 1]` of their view
//! (`actgaze_core::NormBox`).

pub use actgaze_core::config::GroundingKind;
use actgaze_vision::{Kernels, gelu, layer_norm, softmax};
use burn::config::Config;
use burn::module::{Module, Param};
use burn::nn::{Initializer, LayerNorm, LayerNormConfig, Linear, LinearConfig};
use burn::tensor::activation::{sigmoid, silu};
use burn::tensor::{Device, Tensor, TensorData};

use crate::error::{PolicyError, Result};
use crate::flow::FlowSample;
use crate::model::{LossOutput, PolicyNet};
use crate::observation::Observation;

/// Values per object and view in the expert's box condition: visible, cx, cy, w, h.
pub const BOX_VALUES: usize = 5;

/// The grounding part of a policy network (saved in the checkpoint's config).
#[derive(Config, Debug, PartialEq)]
pub struct GroundingNetConfig {
    /// The baseline.
    pub kind: GroundingKind,
    /// Objects per view (the manipulated object and the target).
    pub objects: usize,
    /// Width of the readout and of the heads.
    pub hidden: usize,
    /// Side of the reconstructed crop in pixels (implicit grounding).
    #[config(default = 16)]
    pub crop_side: usize,
}

/// Per view, one learned query per object attends over that view's features.
#[derive(Module, Debug)]
pub struct SlotReadout {
    norm: LayerNorm,
    key: Linear,
    value: Linear,
    /// `[objects, hidden]`.
    queries: Param<Tensor<2>>,
    /// `[views, hidden]`, added to each view's pooled features.
    view_embed: Param<Tensor<2>>,
}

impl SlotReadout {
    fn init(d_in: usize, hidden: usize, objects: usize, views: usize, device: &Device) -> Self {
        let normal = Initializer::Normal {
            mean: 0.0,
            std: 0.02,
        };
        SlotReadout {
            norm: LayerNormConfig::new(d_in).init(device),
            key: LinearConfig::new(d_in, hidden).init(device),
            value: LinearConfig::new(d_in, hidden).init(device),
            queries: normal.init([objects, hidden], device),
            view_embed: normal.init([views, hidden], device),
        }
    }

    /// The per-object readout, its ops on `kernels`.
    ///
    /// # Shapes
    /// - `features`: `[batch, views * 256, d_in]`
    /// - output: `[batch, views, objects, hidden]`
    pub fn forward(&self, features: Tensor<3>, kernels: Kernels) -> Tensor<4> {
        let [b, n, d] = features.dims();
        let [views, hidden] = self.view_embed.dims();
        let [objects, _] = self.queries.dims();
        let p = n / views;
        let x = layer_norm(&self.norm, features, kernels).reshape([b * views, p, d]);
        let k = self.key.forward(x.clone());
        let v = self.value.forward(x);
        let q = self
            .queries
            .val()
            .mul_scalar(1.0 / (hidden as f32).sqrt())
            .reshape([1, objects, hidden])
            .expand([b * views, objects, hidden]);
        let attention = softmax(q.matmul(k.swap_dims(1, 2)), 2, kernels);
        attention.matmul(v).reshape([b, views, objects, hidden])
            + self.view_embed.val().reshape([1, views, 1, hidden])
    }
}

/// A predicted box per view and object.
#[derive(Debug, Clone)]
pub struct BoxPrediction {
    /// `(cx, cy, w, h)` in `[0, 1]`: `[batch, views, objects, 4]`.
    pub boxes: Tensor<4>,
    /// Logit of "visible": `[batch, views, objects]`.
    pub visible_logit: Tensor<3>,
}

impl BoxPrediction {
    /// The prediction as the expert's condition: visible where the logit is positive, boxes
    /// zeroed where not visible, `[batch, views * objects * 5]`.
    pub fn condition(&self) -> Tensor<2> {
        let visible = self.visible_logit.clone().greater_elem(0.0).float();
        condition(visible, self.boxes.clone())
    }
}

/// Label boxes of a batch.
#[derive(Debug, Clone)]
pub struct BoxTargets {
    /// `(cx, cy, w, h)`, zeros where not visible: `[batch, views, objects, 4]`.
    pub boxes: Tensor<4>,
    /// 1 where the object is labelled visible, else 0: `[batch, views, objects]`.
    pub visible: Tensor<3>,
    /// The count `L_box`'s L1 term is normalized by: the visible labels of the whole batch,
    /// times the share of it this (micro-)batch holds ([`BoxTargets::slice`]), so that the
    /// micro-batch losses, weighted by their share, sum to the whole batch's.
    pub count: f32,
}

impl BoxTargets {
    /// Targets from host boxes: `labels[i][v][o]` is frame `i`'s box of object `o` in view `v`
    /// as `[cx, cy, w, h]`, `None` when not visible.
    pub fn from_host<const V: usize, const O: usize>(
        labels: &[[[Option<[f32; 4]>; O]; V]],
        device: &Device,
    ) -> Self {
        let b = labels.len();
        let mut boxes = vec![0.0f32; b * V * O * 4];
        let mut visible = vec![0.0f32; b * V * O];
        let mut count = 0.0;
        for (i, frame) in labels.iter().enumerate() {
            for (v, view) in frame.iter().enumerate() {
                for (o, label) in view.iter().enumerate() {
                    if let Some(values) = label {
                        let at = (i * V + v) * O + o;
                        visible[at] = 1.0;
                        boxes[at * 4..at * 4 + 4].copy_from_slice(values);
                        count += 1.0;
                    }
                }
            }
        }
        BoxTargets {
            boxes: Tensor::from_data(TensorData::new(boxes, [b, V, O, 4]), device),
            visible: Tensor::from_data(TensorData::new(visible, [b, V, O]), device),
            count,
        }
    }

    /// Frames `start..start + len` of a batch of `batch`.
    pub fn slice(&self, start: usize, len: usize, batch: usize) -> BoxTargets {
        BoxTargets {
            boxes: self.boxes.clone().narrow(0, start, len),
            visible: self.visible.clone().narrow(0, start, len),
            count: self.count * len as f32 / batch as f32,
        }
    }

    /// The labels as the expert's condition (teacher forcing), `[batch, views * objects * 5]`.
    pub fn condition(&self) -> Tensor<2> {
        condition(self.visible.clone(), self.boxes.clone())
    }
}

/// `[visible, visible * (cx, cy, w, h)]` per view and object, flattened per sample.
fn condition(visible: Tensor<3>, boxes: Tensor<4>) -> Tensor<2> {
    let [b, v, o, _] = boxes.dims();
    let visible = visible.reshape([b, v, o, 1]);
    Tensor::cat(vec![visible.clone(), boxes * visible], 3).reshape([b, v * o * BOX_VALUES])
}

/// `L_box`: binary cross-entropy of visibility (mean over views and objects) plus the L1 error
/// of the four box values over the visible labels (mean per value), `[1]`.
pub fn box_loss(prediction: &BoxPrediction, targets: &BoxTargets) -> Tensor<1> {
    let z = prediction.visible_logit.clone();
    let y = targets.visible.clone();
    // softplus(z) - y z, written stably: relu(z) + log(1 + exp(-|z|)) - y z.
    let bce = z.clone().clamp_min(0.0) + z.clone().abs().neg().exp().log1p() - y.clone() * z;
    let [b, v, o] = y.dims();
    let l1 = (prediction.boxes.clone() - targets.boxes.clone()).abs() * y.reshape([b, v, o, 1]);
    let denom = (4.0 * targets.count).max(1.0);
    bce.mean() + l1.sum().div_scalar(denom)
}

/// CoT grounding: the box head and the box embedding `e_b` added to every action token.
#[derive(Module, Debug)]
pub struct CotGrounding {
    readout: SlotReadout,
    hidden: Linear,
    out: Linear,
    embed_in: Linear,
    /// Zero-initialized, so the network starts as the policy it was added to.
    embed_out: Linear,
}

impl CotGrounding {
    /// The box prediction from the grounding features, its ops on `kernels`.
    ///
    /// # Shapes
    /// - `features`: `[batch, views * 256, d_in]`
    /// - output boxes `[batch, views, objects, 4]`, logits `[batch, views, objects]`
    pub fn predict(&self, features: Tensor<3>, kernels: Kernels) -> BoxPrediction {
        let pooled = self.readout.forward(features, kernels);
        let out = self.out.forward(gelu(self.hidden.forward(pooled), kernels));
        let [b, v, o, _] = out.dims();
        BoxPrediction {
            boxes: sigmoid(out.clone().narrow(3, 1, 4)),
            visible_logit: out.narrow(3, 0, 1).reshape([b, v, o]),
        }
    }

    /// `e_b` of a condition `[batch, views * objects * 5]`, `[batch, 1, d_expert]`.
    pub fn embed(&self, condition: Tensor<2>) -> Tensor<3> {
        let [b, _] = condition.dims();
        let e = self
            .embed_out
            .forward(silu(self.embed_in.forward(condition)));
        let d = e.dims()[1];
        e.reshape([b, 1, d])
    }
}

/// The reconstructed crops of a batch.
#[derive(Debug, Clone)]
pub struct CropTargets {
    /// RGB in `[0, 1]`, channel-first, zeros where not visible:
    /// `[batch, views, objects, 3 * crop * crop]`.
    pub pixels: Tensor<4>,
    /// 1 where the object's box is labelled, else 0: `[batch, views, objects]`.
    pub visible: Tensor<3>,
    /// The count `L_recon` is normalized by (see [`BoxTargets::count`]).
    pub count: f32,
}

impl CropTargets {
    /// Frames `start..start + len` of a batch of `batch`.
    pub fn slice(&self, start: usize, len: usize, batch: usize) -> CropTargets {
        CropTargets {
            pixels: self.pixels.clone().narrow(0, start, len),
            visible: self.visible.clone().narrow(0, start, len),
            count: self.count * len as f32 / batch as f32,
        }
    }
}

/// Implicit grounding's training-only decoder of the objects' crops.
#[derive(Module, Debug)]
pub struct CropDecoder {
    readout: SlotReadout,
    hidden: Linear,
    out: Linear,
    crop_side: usize,
}

impl CropDecoder {
    /// Side of the reconstructed crop.
    pub fn crop_side(&self) -> usize {
        self.crop_side
    }

    /// The reconstruction, in `[0, 1]`, its ops on `kernels`.
    ///
    /// # Shapes
    /// - `features`: `[batch, views * 256, d_in]`
    /// - output: `[batch, views, objects, 3 * crop * crop]`
    pub fn forward(&self, features: Tensor<3>, kernels: Kernels) -> Tensor<4> {
        let pooled = self.readout.forward(features, kernels);
        sigmoid(self.out.forward(gelu(self.hidden.forward(pooled), kernels)))
    }
}

/// `L_recon`: the mean squared error over the labelled crops' pixels, `[1]`.
pub fn recon_loss(reconstruction: Tensor<4>, targets: &CropTargets) -> Tensor<1> {
    let [b, v, o, p] = reconstruction.dims();
    let mask = targets.visible.clone().reshape([b, v, o, 1]);
    let diff = (reconstruction - targets.pixels.clone()) * mask;
    diff.powf_scalar(2.0)
        .sum()
        .div_scalar((targets.count * p as f32).max(1.0))
}

/// CoT grounding's training losses: `L_act` with the expert conditioned on the label boxes
/// (teacher forcing) and `L_box` of the network's own prediction against them. The acting path
/// ([`crate::PolicyNet::loss`], the sampler) conditions on the prediction instead.
///
/// # Errors
/// [`PolicyError::Config`] for a network without CoT grounding, shape errors.
pub fn cot_loss(
    net: &PolicyNet,
    obs: &Observation,
    flow: &FlowSample,
    labels: &BoxTargets,
) -> Result<(LossOutput, Tensor<1>)> {
    let cot = net
        .grounding
        .as_ref()
        .and_then(|g| g.cot.as_ref())
        .ok_or_else(|| PolicyError::config("grounding", "the network has no CoT grounding"))?;
    let prefix = net.prefix(obs)?;
    net.check_flow(flow, prefix.batch_size())?;
    let mut cache = net.expert.cache(&prefix, net.kernels());
    let predicted = cot.predict(PolicyNet::grounding_features(&cache), net.kernels());
    cache.box_embedding = Some(cot.embed(labels.condition()));
    Ok((net.expert_loss(&cache, flow), box_loss(&predicted, labels)))
}

/// Implicit grounding's training losses: `L_act` (the acting path unchanged) and `L_recon` of
/// the decoder's crops against `crops`.
///
/// # Errors
/// [`PolicyError::Config`] for a network without the decoder, shape errors.
pub fn implicit_loss(
    net: &PolicyNet,
    obs: &Observation,
    flow: &FlowSample,
    crops: &CropTargets,
) -> Result<(LossOutput, Tensor<1>)> {
    let decoder = net
        .grounding
        .as_ref()
        .and_then(|g| g.recon.as_ref())
        .ok_or_else(|| {
            PolicyError::config("grounding", "the network has no reconstruction decoder")
        })?;
    let prefix = net.prefix(obs)?;
    net.check_flow(flow, prefix.batch_size())?;
    let cache = net.cache(&prefix);
    let reconstruction = decoder.forward(PolicyNet::grounding_features(&cache), net.kernels());
    Ok((
        net.expert_loss(&cache, flow),
        recon_loss(reconstruction, crops),
    ))
}

/// The grounding part of a network.
#[derive(Module, Debug)]
pub struct Grounding {
    /// CoT grounding's box head and embedding.
    pub cot: Option<CotGrounding>,
    /// Implicit grounding's decoder.
    pub recon: Option<CropDecoder>,
}

impl GroundingNetConfig {
    /// Builds the part for features of width `d_in`, `views` views and an expert of width
    /// `d_expert`.
    pub fn init(&self, d_in: usize, views: usize, d_expert: usize, device: &Device) -> Grounding {
        let (h, o) = (self.hidden, self.objects);
        let readout = || SlotReadout::init(d_in, h, o, views, device);
        match self.kind {
            GroundingKind::Cot => Grounding {
                cot: Some(CotGrounding {
                    readout: readout(),
                    hidden: LinearConfig::new(h, h).init(device),
                    out: LinearConfig::new(h, 1 + 4).init(device),
                    embed_in: LinearConfig::new(views * o * BOX_VALUES, d_expert).init(device),
                    embed_out: LinearConfig::new(d_expert, d_expert)
                        .with_initializer(Initializer::Zeros)
                        .init(device),
                }),
                recon: None,
            },
            GroundingKind::Implicit => Grounding {
                cot: None,
                recon: Some(CropDecoder {
                    readout: readout(),
                    hidden: LinearConfig::new(h, h).init(device),
                    out: LinearConfig::new(h, 3 * self.crop_side * self.crop_side).init(device),
                    crop_side: self.crop_side,
                }),
            },
        }
    }
}

/// The `crop x crop` crop of `box_px` (pixel coordinates `[x0, y0, x1, y1]`) of one channel-first
/// RGB view `[3, side, side]`, bilinear at the crop's pixel centres, in `[0, 1]`, channel-first.
pub fn crop_pixels(view: &[u8], side: usize, box_px: [f32; 4], crop: usize) -> Vec<f32> {
    let plane = side * side;
    let [x0, y0, x1, y1] = box_px;
    let at = |c: usize, x: f32, y: f32| {
        // Pixel centres sit at integer + 0.5.
        let (fx, fy) = (
            (x - 0.5).clamp(0.0, (side - 1) as f32),
            (y - 0.5).clamp(0.0, (side - 1) as f32),
        );
        let (ix, iy) = (fx.floor() as usize, fy.floor() as usize);
        let (jx, jy) = ((ix + 1).min(side - 1), (iy + 1).min(side - 1));
        let (ax, ay) = (fx - ix as f32, fy - iy as f32);
        let p = |x: usize, y: usize| f32::from(view[c * plane + y * side + x]) / 255.0;
        (1.0 - ay) * ((1.0 - ax) * p(ix, iy) + ax * p(jx, iy))
            + ay * ((1.0 - ax) * p(ix, jy) + ax * p(jx, jy))
    };
    let mut out = Vec::with_capacity(3 * crop * crop);
    for c in 0..3 {
        for r in 0..crop {
            let y = y0 + (r as f32 + 0.5) / crop as f32 * (y1 - y0);
            for q in 0..crop {
                let x = x0 + (q as f32 + 0.5) / crop as f32 * (x1 - x0);
                out.push(at(c, x, y));
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use actgaze_core::PATCHES_PER_VIEW;
    use actgaze_vision::to_vec;
    use burn::tensor::Distribution;

    #[test]
    fn a_crop_of_a_uniform_region_is_that_colour_and_a_gradient_is_sampled_in_order() {
        let side = 8;
        let mut view = vec![0u8; 3 * side * side];
        for y in 0..side {
            for x in 0..side {
                view[y * side + x] = (x * 30) as u8;
                view[side * side + y * side + x] = 200;
            }
        }
        let crop = crop_pixels(&view, side, [2.0, 2.0, 6.0, 6.0], 4);
        assert_eq!(crop.len(), 3 * 16);
        // Channel 1 is uniform.
        assert!(
            crop[16..32]
                .iter()
                .all(|&v| (v - 200.0 / 255.0).abs() < 1e-6)
        );
        // Channel 0 increases along x: the crop's pixel centres are at x = 2.5 .. 5.5, i.e. the
        // source pixels 2 .. 5.
        let row: Vec<f32> = crop[0..4].to_vec();
        let expect: Vec<f32> = (2..6).map(|x| (x * 30) as f32 / 255.0).collect();
        for (a, b) in row.iter().zip(&expect) {
            assert!((a - b).abs() < 1e-6, "{row:?} vs {expect:?}");
        }
    }

    #[test]
    fn the_box_loss_is_low_for_the_labels_and_ignores_invisible_boxes() {
        let device = Device::flex();
        let labels = [[[Some([0.5, 0.5, 0.2, 0.2]), None]; 2]; 3];
        let targets = BoxTargets::from_host(&labels, &device);
        assert_eq!(targets.count, 6.0);
        let logit: Vec<f32> = (0..3 * 2 * 2)
            .map(|i| if i % 2 == 0 { 20.0 } else { -20.0 })
            .collect();
        let mut boxes = to_vec(targets.boxes.clone());
        // Garbage where the label is invisible must not count.
        for (i, b) in boxes.iter_mut().enumerate() {
            if (i / 4) % 2 == 1 {
                *b = 0.9;
            }
        }
        let right = BoxPrediction {
            boxes: Tensor::from_data(TensorData::new(boxes, [3, 2, 2, 4]), &device),
            visible_logit: Tensor::from_data(TensorData::new(logit.clone(), [3, 2, 2]), &device),
        };
        let loss = to_vec(box_loss(&right, &targets))[0];
        assert!(loss < 1e-6, "{loss}");
        let flipped: Vec<f32> = logit.iter().map(|v| -v).collect();
        let wrong = BoxPrediction {
            boxes: right.boxes.clone(),
            visible_logit: Tensor::from_data(TensorData::new(flipped, [3, 2, 2]), &device),
        };
        assert!(to_vec(box_loss(&wrong, &targets))[0] > 10.0);
        // The condition carries the visibility flag and the zeroed boxes.
        let c = to_vec(right.condition());
        assert_eq!(c.len(), 3 * 2 * 2 * BOX_VALUES);
        assert_eq!(
            &c[0..10],
            &[1.0, 0.5, 0.5, 0.2, 0.2, 0.0, 0.0, 0.0, 0.0, 0.0]
        );
        assert_eq!(to_vec(targets.condition()), c);
    }

    #[test]
    fn the_readout_pools_each_view_apart_and_the_box_embedding_starts_at_zero() {
        let device = Device::flex();
        device.seed(5);
        let cfg = GroundingNetConfig::new(GroundingKind::Cot, 2, 8);
        let g = cfg.init(6, 3, 10, &device);
        let cot = g.cot.expect("cot");
        let features = Tensor::<3>::random(
            [2, 3 * PATCHES_PER_VIEW, 6],
            Distribution::Normal(0.0, 1.0),
            &device,
        );
        let p = cot.predict(features.clone(), Kernels::Fused);
        assert_eq!(p.boxes.dims(), [2, 3, 2, 4]);
        assert_eq!(p.visible_logit.dims(), [2, 3, 2]);
        let e = cot.embed(p.condition());
        assert_eq!(e.dims(), [2, 1, 10]);
        assert!(to_vec(e).iter().all(|&v| v == 0.0));
        // Changing view 2's features (negated: LayerNorm ignores a scale) changes only its prediction.
        let changed = Tensor::cat(
            vec![
                features.clone().narrow(1, 0, 2 * PATCHES_PER_VIEW),
                features
                    .clone()
                    .narrow(1, 2 * PATCHES_PER_VIEW, PATCHES_PER_VIEW)
                    .neg(),
            ],
            1,
        );
        let q = cot.predict(changed, Kernels::Fused);
        let (a, b) = (to_vec(p.boxes), to_vec(q.boxes));
        let per_view = 2 * 4;
        for v in 0..3 {
            let diff = (0..2)
                .flat_map(|s| (0..per_view).map(move |k| (s * 3 + v) * per_view + k))
                .map(|i| (a[i] - b[i]).abs())
                .fold(0.0, f32::max);
            if v == 2 {
                assert!(diff > 1e-4, "view 2 changed");
            } else {
                assert!(diff < 1e-6, "view {v} unchanged: {diff}");
            }
        }
    }

    #[test]
    fn the_reconstruction_loss_counts_labelled_crops_only() {
        let device = Device::flex();
        let p = 3 * 2 * 2;
        let pixels = vec![0.5f32; 2 * 2 * p];
        let targets = CropTargets {
            pixels: Tensor::from_data(TensorData::new(pixels, [2, 1, 2, p]), &device),
            visible: Tensor::from_data(
                TensorData::new(vec![1.0, 0.0, 1.0, 0.0], [2, 1, 2]),
                &device,
            ),
            count: 2.0,
        };
        let mut rec = vec![0.5f32; 2 * 2 * p];
        // Errors of 0.1 on every pixel of the labelled crops, 1.0 on the others (ignored).
        for (i, r) in rec.iter_mut().enumerate() {
            *r += if (i / p) % 2 == 0 { 0.1 } else { -0.5 };
        }
        let rec = Tensor::<4>::from_data(TensorData::new(rec, [2, 1, 2, p]), &device);
        let loss = to_vec(recon_loss(rec, &targets))[0];
        assert!((loss - 0.01).abs() < 1e-6, "{loss}");
    }
}
