//! Training LeRobot's ACT: the loss of `ACTPolicy.forward`, the weights as trainable tensors on
//! burn's autodiff backend ([`ActParams`]), and one step of LeRobot's training loop
//! (`update_policy` in `lerobot/scripts/lerobot_train.py`): backward, the global gradient-norm
//! clip (`torch.nn.utils.clip_grad_norm_`, `grad_clip_norm` 10) and AdamW with ACT's optimizer
//! preset ([`AdamW`], torch's `torch.optim.AdamW` over `ACTPolicy.get_optim_params`' two groups).
//!
//! Dropout is not applied (see [`Act::forward_train`]): LeRobot trains with dropout 0.1 in train
//! mode; its loss and gradients equal these with its dropout at `p = 0`.

use std::collections::BTreeMap;
use std::path::Path;

use burn::tensor::{Bool, Device, Gradients, Tensor};

use crate::config::ActConfig;
use crate::error::{ActError, Result};
use crate::model::{Act, ActTrainOutput};
use crate::nn::Loader;
use crate::weights::{RawTensor, StateDict};

/// One training batch, already through LeRobot's preprocessor (normalized).
#[derive(Debug, Clone)]
pub struct TrainBatch {
    /// Per camera, in `input_features` order, `[B, 3, H, W]`.
    pub images: Vec<Tensor<4>>,
    /// `observation.state` `[B, S]`, when the config has one.
    pub state: Option<Tensor<2>>,
    /// `observation.environment_state` `[B, E]`, when the config has one.
    pub env_state: Option<Tensor<2>>,
    /// The target chunk `action` `[B, chunk, action_dim]` (LeRobot's `delta_timestamps` of the
    /// chunk's steps; steps past an episode's end repeat its last action and are padded).
    pub actions: Tensor<3>,
    /// `action_is_pad` `[B, chunk]`, `true` where a step lies past the episode's end.
    pub action_is_pad: Option<Tensor<2, Bool>>,
}

/// The loss of LeRobot's `ACTPolicy.forward`, with the forward's outputs.
#[derive(Debug, Clone)]
pub struct ActLoss {
    /// The masked L1 ([`masked_l1`]), `[1]`.
    pub l1: Tensor<1>,
    /// The KL divergence to the prior ([`kl_divergence`]), `[1]`; `None` without the VAE.
    pub kld: Option<Tensor<1>>,
    /// `l1 + kl_weight * kld` (`l1` without the VAE), `[1]`.
    pub total: Tensor<1>,
    /// The forward: the trace (the predicted chunk, the decoder's cross-attention for an
    /// alignment term) and `mu`, `log_sigma_x2`.
    pub output: ActTrainOutput,
}

/// LeRobot's L1 term: `(l1_loss(target, predicted, reduction="none") * ~is_pad[..., None])
/// .mean()`, the mean over every batch entry, step and action dimension, padded steps counting
/// zero but still counted in the mean. `[1]`.
///
/// # Errors
/// [`ActError::Input`] when the shapes differ.
pub fn masked_l1(
    predicted: Tensor<3>,
    target: Tensor<3>,
    is_pad: Option<Tensor<2, Bool>>,
) -> Result<Tensor<1>> {
    Ok(crate::policy::l1_chunk_loss(predicted, target, is_pad)?.mean())
}

/// LeRobot's KL term: `(-0.5 * (1 + log_sigma_x2 - mu^2 - exp(log_sigma_x2))).sum(-1).mean()`,
/// the KL divergence of `N(mu, sigma^2)` to `N(0, 1)` summed over the latent dimensions and
/// averaged over the batch. `[1]`.
pub fn kl_divergence(mu: Tensor<2>, log_sigma_x2: Tensor<2>) -> Tensor<1> {
    let [b, _] = mu.dims();
    let terms = (log_sigma_x2.clone() + 1.0 - mu.powi_scalar(2) - log_sigma_x2.exp()) * -0.5;
    terms.sum_dim(1).reshape([b]).mean()
}

/// LeRobot's `ACTPolicy.forward` on a normalized batch, with the VAE's noise `eps`
/// `[B, latent_dim]` given (see [`Act::forward_train`]): the L1, the KL and
/// `l1 + kl_weight * kld`.
///
/// # Errors
/// [`ActError::Input`] when the batch does not fit the configuration.
pub fn act_loss(model: &Act, batch: &TrainBatch, eps: Tensor<2>) -> Result<ActLoss> {
    let output = model.forward_train(
        &batch.images,
        batch.state.clone(),
        batch.env_state.clone(),
        batch.actions.clone(),
        batch.action_is_pad.as_ref(),
        eps,
    )?;
    let l1 = masked_l1(
        output.trace.actions.clone(),
        batch.actions.clone(),
        batch.action_is_pad.clone(),
    )?;
    let kld = match (&output.mu, &output.log_sigma_x2) {
        (Some(mu), Some(lv)) => Some(kl_divergence(mu.clone(), lv.clone())),
        _ => None,
    };
    let total = match &kld {
        Some(k) => l1.clone() + k.clone() * model.config.kl_weight,
        None => l1.clone(),
    };
    Ok(ActLoss {
        l1,
        kld,
        total,
        output,
    })
}

/// Whether state-dict key `key` is a torch parameter (trained) rather than a buffer: the
/// backbone's `FrozenBatchNorm2d` statistics and affine (`bn*`, `downsample.1`) and the VAE's
/// position encoding are buffers; everything else is a parameter.
pub fn is_trainable(key: &str) -> bool {
    if key == "model.vae_encoder_pos_enc" {
        return false;
    }
    if key.starts_with("model.backbone.") {
        return ["conv1.weight", "conv2.weight", "downsample.0.weight"]
            .iter()
            .any(|c| key.ends_with(c));
    }
    true
}

/// Whether `key` is in `ACTPolicy.get_optim_params`' backbone group (`model.backbone.*`, which
/// gets `optimizer_lr_backbone`).
pub fn is_backbone(key: &str) -> bool {
    key.starts_with("model.backbone")
}

/// The weights of an ACT as flat leaf tensors on an autodiff device, the trainable ones
/// ([`is_trainable`]) marked `require_grad`, the buffers not (they get no gradient and stay
/// as they are). [`ActParams::model`] builds the network from them, so that a loss computed
/// with it reaches them in `backward`.
#[derive(Debug, Clone)]
pub struct ActParams {
    /// The configuration.
    pub config: ActConfig,
    /// The shapes (and the values as they were read; only the shapes are used).
    pub shapes: StateDict,
    /// Key to flat tensor `[n]`, on `device`.
    pub tensors: BTreeMap<String, Tensor<1>>,
    /// The autodiff device they are on.
    pub device: Device,
}

/// A key's gradient, flat, as [`ActParams::gradients`] gives it.
pub type Grads = BTreeMap<String, Tensor<1>>;

impl ActParams {
    /// The weights of `model`, on `device` made an autodiff device (`device.autodiff()`).
    pub fn new(model: &Act, device: &Device) -> Self {
        let device = device.clone().autodiff();
        let shapes = model.state_dict();
        let tensors = shapes
            .iter()
            .map(|(k, t)| {
                let flat = Tensor::<1>::from_data(
                    burn::tensor::TensorData::new(t.data.clone(), [t.data.len()]),
                    &device,
                );
                let flat = if is_trainable(k) {
                    flat.require_grad()
                } else {
                    flat
                };
                (k.clone(), flat)
            })
            .collect();
        Self {
            config: model.config.clone(),
            shapes,
            tensors,
            device,
        }
    }

    /// The network, a function of these tensors.
    ///
    /// # Errors
    /// [`ActError::Weights`] when a tensor is missing (not after [`ActParams::new`]).
    pub fn model(&self) -> Result<Act> {
        let loader = Loader {
            dict: &self.shapes,
            device: self.device.clone(),
            path: Path::new("(params)"),
            live: Some(&self.tensors),
        };
        Act::load(&self.config, &loader)
    }

    /// The state dict of the current values, LeRobot's keys and shapes.
    pub fn state_dict(&self) -> StateDict {
        self.tensors
            .iter()
            .map(|(k, t)| {
                let mut raw = RawTensor::from_tensor(t.clone().inner());
                raw.shape.clone_from(&self.shapes[k].shape);
                (k.clone(), raw)
            })
            .collect()
    }

    /// Every trainable tensor's gradient in `grads` (flat, without autodiff); a trainable
    /// tensor the loss does not reach is absent, as are the buffers.
    pub fn gradients(&self, grads: &Gradients) -> Grads {
        self.tensors
            .iter()
            .filter(|(k, _)| is_trainable(k))
            .filter_map(|(k, t)| t.grad(grads).map(|g| (k.clone(), g)))
            .collect()
    }
}

/// The global L2 norm of all gradients (`clip_grad_norm_`'s total norm: the norm of the
/// per-tensor norms), in f32.
pub fn grad_norm(grads: &Grads) -> f32 {
    let per_tensor: Vec<f32> = grads
        .values()
        .map(|g| g.clone().powi_scalar(2).sum().sqrt().into_scalar::<f32>())
        .collect();
    per_tensor.iter().map(|n| n * n).sum::<f32>().sqrt()
}

/// `torch.nn.utils.clip_grad_norm_(params, max_norm)`: scales every gradient by
/// `min(1, max_norm / (total_norm + 1e-6))` and returns the total norm before clipping.
pub fn clip_grad_norm(grads: &mut Grads, max_norm: f32) -> f32 {
    let total = grad_norm(grads);
    let coef = (max_norm / (total + 1e-6)).min(1.0);
    for g in grads.values_mut() {
        *g = g.clone() * coef;
    }
    total
}

/// `torch.optim.AdamW` over an [`ActParams`] with LeRobot's two parameter groups, and the
/// global gradient clip LeRobot's training step applies before it.
#[derive(Debug, Clone)]
pub struct AdamW {
    /// Learning rate outside the backbone (`optimizer_lr`).
    pub lr: f64,
    /// Learning rate of `model.backbone.*` (`optimizer_lr_backbone`).
    pub lr_backbone: f64,
    /// Decoupled weight decay (`optimizer_weight_decay`), every parameter.
    pub weight_decay: f64,
    /// `(beta1, beta2)`, torch's `(0.9, 0.999)`.
    pub betas: (f64, f64),
    /// torch's `eps`, 1e-8.
    pub eps: f64,
    /// The global gradient-norm clip (LeRobot's `AdamWConfig.grad_clip_norm`, 10); `None`: none.
    pub grad_clip_norm: Option<f32>,
    /// Steps taken.
    pub step: u32,
    /// First moments, per key (without autodiff).
    pub exp_avg: Grads,
    /// Second moments, per key.
    pub exp_avg_sq: Grads,
}

/// What one [`AdamW::step`] measured.
#[derive(Debug, Clone, Copy)]
pub struct StepReport {
    /// The global gradient norm before clipping.
    pub grad_norm: f32,
}

impl AdamW {
    /// LeRobot's ACT preset (`ACTConfig.get_optimizer_preset`, `AdamWConfig`'s defaults
    /// otherwise): `optimizer_lr`, `optimizer_lr_backbone` for the backbone,
    /// `optimizer_weight_decay`, betas (0.9, 0.999), eps 1e-8, gradient clip 10.
    pub fn lerobot(config: &ActConfig) -> Self {
        Self {
            lr: config.optimizer_lr,
            lr_backbone: config.optimizer_lr_backbone,
            weight_decay: config.optimizer_weight_decay,
            betas: (0.9, 0.999),
            eps: 1e-8,
            grad_clip_norm: Some(10.0),
            step: 0,
            exp_avg: Grads::new(),
            exp_avg_sq: Grads::new(),
        }
    }

    /// Clips `grads` (when [`AdamW::grad_clip_norm`]) and updates every parameter that has a
    /// gradient, as torch's single-tensor AdamW does: `p *= 1 - lr * wd`;
    /// `m = lerp(m, g, 1 - beta1)`; `v = beta2 v + (1 - beta2) g^2`;
    /// `p -= lr / (1 - beta1^t) * m / (sqrt(v) / sqrt(1 - beta2^t) + eps)`. The new values are
    /// fresh leaves (`require_grad`).
    ///
    /// # Errors
    /// [`ActError::Input`] when a gradient names no parameter or has another size.
    pub fn step(&mut self, params: &mut ActParams, mut grads: Grads) -> Result<StepReport> {
        let grad_norm = match self.grad_clip_norm {
            Some(max) => clip_grad_norm(&mut grads, max),
            None => grad_norm(&grads),
        };
        self.step += 1;
        let t = f64::from(self.step);
        let (b1, b2) = self.betas;
        let bc1 = 1.0 - b1.powf(t);
        let bc2_sqrt = (1.0 - b2.powf(t)).sqrt();
        for (key, g) in grads {
            let p = params
                .tensors
                .get(&key)
                .ok_or_else(|| ActError::Input(format!("a gradient for `{key}`, no parameter")))?
                .clone()
                .inner();
            if p.dims() != g.dims() {
                return Err(ActError::Input(format!(
                    "`{key}`: gradient {:?} for {:?}",
                    g.dims(),
                    p.dims()
                )));
            }
            let lr = if is_backbone(&key) {
                self.lr_backbone
            } else {
                self.lr
            };
            let p = p * (1.0 - lr * self.weight_decay);
            let m = match self.exp_avg.remove(&key) {
                Some(m) => m.clone() + (g.clone() - m) * (1.0 - b1),
                None => g.clone() * (1.0 - b1),
            };
            let v = match self.exp_avg_sq.remove(&key) {
                Some(v) => v * b2 + g.clone() * g * (1.0 - b2),
                None => g.clone() * g * (1.0 - b2),
            };
            let denom = v.clone().sqrt() / bc2_sqrt + self.eps;
            let p = p - m.clone() / denom * (lr / bc1);
            params
                .tensors
                .insert(key.clone(), p.autodiff().require_grad());
            self.exp_avg.insert(key.clone(), m);
            self.exp_avg_sq.insert(key, v);
        }
        Ok(StepReport { grad_norm })
    }
}

/// One training step: the loss of `batch` with noise `eps`, its gradients, and an optimizer
/// step. Returns the loss (its tensors computed before the step) and the step's report.
///
/// # Errors
/// [`ActError::Input`] when the batch does not fit.
pub fn train_step(
    params: &mut ActParams,
    optimizer: &mut AdamW,
    batch: &TrainBatch,
    eps: Tensor<2>,
) -> Result<(ActLoss, StepReport)> {
    let model = params.model()?;
    let loss = act_loss(&model, batch, eps)?;
    let grads = loss.total.backward();
    let grads = params.gradients(&grads);
    let report = optimizer.step(params, grads)?;
    Ok((loss, report))
}
