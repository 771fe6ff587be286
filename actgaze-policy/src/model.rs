//! [`PolicyNet`]: the pure network (prefix encoder + action expert) and its flow-matching loss.
//! It holds no state between calls; the stateful policy is [`crate::Policy`].

use actgaze_core::PATCHES_PER_VIEW;
use burn::module::Module;
use burn::tensor::{Device, Tensor};

use crate::config::PolicyNetConfig;
use crate::error::{PolicyError, Result};
use crate::expert::{ActionExpert, ActionExpertConfig, ExpertOutput, PrefixCache, ViewChange};
use crate::flow::{FlowSample, flow_loss};
use crate::grounding::{
    BoxTargets, CropTargets, Grounding, GroundingNetConfig, box_loss, recon_loss,
};
use crate::observation::{ExpectedDims, Observation, TokenObservation};
use crate::prefix::{Prefix, PrefixEncoder, PrefixEncoderConfig};

/// Per-sample action loss and the attention map that comes with it.
#[derive(Debug, Clone)]
pub struct LossOutput {
    /// `L_act` per sample `[batch]`: mean of `(v - u)^2` over horizon and action dims.
    pub per_sample: Tensor<1>,
    /// `alpha` `[batch, views * 256]`: action-query attention to vision keys, averaged over heads,
    /// layers and queries, renormalized over vision tokens (rows sum to 1; differentiable).
    pub alpha: Tensor<2>,
}

impl LossOutput {
    /// The batch mean of the per-sample loss, `[1]`.
    pub fn mean(&self) -> Tensor<1> {
        self.per_sample.clone().mean()
    }
}

/// Everything one training forward pass produces.
#[derive(Debug, Clone)]
pub struct ForwardOutput {
    /// Loss and alpha.
    pub loss: LossOutput,
    /// Predicted velocity `[batch, chunk, action_dim]`.
    pub velocity: Tensor<3>,
    /// The prefix the expert attended to.
    pub prefix: Prefix,
    /// The ViT output `[batch, views * 256, d_vision]` (before any prefix layers), reusable
    /// with [`PolicyNet::loss_from_tokens`].
    pub vision_tokens: Tensor<3>,
}

/// Estimated forward FLOPs of one sample (multiply-adds times two).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FlopEstimate {
    /// The ViT over all views.
    pub vision: u64,
    /// Prefix layers, the expert's per-layer prefix keys/values and its state embedding (once
    /// per chunk).
    pub prefix: u64,
    /// One expert evaluation (one denoising step).
    pub expert_step: u64,
    /// One training forward pass (vision + prefix + one expert step).
    pub train_forward: u64,
    /// Forward + backward of one training sample, estimated as 3x the forward.
    pub train_step: u64,
    /// One sampled chunk: the prefix once and `inference_steps` expert steps.
    pub inference: u64,
}

impl PolicyNetConfig {
    fn expert_config(&self) -> ActionExpertConfig {
        ActionExpertConfig::new(
            self.vision.d_model,
            self.policy.expert_d_model,
            self.policy.expert_layers,
            self.policy.expert_heads,
            self.expert_mlp_ratio,
            self.policy.chunk,
            self.action_dim,
        )
        .with_state_dim(self.policy.state_to_actions.then_some(self.state_dim))
    }

    /// Prefix length: `views * 256 + max_language_tokens + 1`.
    pub fn prefix_len(&self) -> usize {
        self.views * PATCHES_PER_VIEW + self.policy.max_language_tokens + 1
    }

    /// Builds the network with freshly initialized weights (from the device's RNG: call
    /// `device.seed(..)` first for a reproducible initialization).
    ///
    /// # Errors
    /// See [`PolicyNetConfig::validate`].
    pub fn init(&self, device: &Device) -> Result<PolicyNet> {
        self.validate()?;
        let vit = self.vit().init(device)?;
        let grounding = self.grounding.as_ref().map(|g| {
            g.init(
                self.policy.expert_d_model,
                self.views,
                self.policy.expert_d_model,
                device,
            )
        });
        Ok(PolicyNet {
            prefix: PrefixEncoderConfig::from_net(self).init(vit, device),
            expert: self.expert_config().init(device),
            grounding,
            views: self.views,
            image_side: self.image_side,
            d_vision: self.vision.d_model,
            state_dim: self.state_dim,
            language_len: self.policy.max_language_tokens,
            chunk: self.policy.chunk,
            action_dim: self.action_dim,
            inference_steps: self.policy.inference_steps,
        })
    }

    /// Estimated forward FLOPs per sample.
    pub fn flops(&self) -> FlopEstimate {
        let vision = self.views as u64 * self.vit().flops_per_view();
        let np = self.prefix_len();
        let layers = self.policy.prefix_layers as u64
            * actgaze_vision::Block::flops(self.vision.d_model, self.vision.mlp_ratio, np);
        let (kv, expert_step) = ActionExpert::flops(&self.expert_config(), np);
        let prefix = layers + kv;
        let train_forward = vision + prefix + expert_step;
        FlopEstimate {
            vision,
            prefix,
            expert_step,
            train_forward,
            train_step: 3 * train_forward,
            inference: vision + prefix + self.policy.inference_steps as u64 * expert_step,
        }
    }
}

/// The VLA network: prefix (ViT vision tokens, instruction tokens, state token, optional prefix
/// layers) and the flow-matching action expert.
#[derive(Module, Debug)]
pub struct PolicyNet {
    /// Vision, language and state tokens.
    pub prefix: PrefixEncoder,
    /// The action expert.
    pub expert: ActionExpert,
    /// A visual-grounding baseline's part (Table III, [`crate::grounding`]), `None` for the
    /// base and ActGaze policies.
    pub grounding: Option<Grounding>,
    views: usize,
    image_side: usize,
    d_vision: usize,
    state_dim: usize,
    language_len: usize,
    chunk: usize,
    action_dim: usize,
    inference_steps: usize,
}

impl PolicyNet {
    pub(crate) fn dims(&self) -> ExpectedDims {
        ExpectedDims {
            views: self.views,
            image_side: self.image_side,
            d_vision: self.d_vision,
            state_dim: self.state_dim,
            language_len: self.language_len,
        }
    }

    /// Action chunk length `H`.
    pub fn chunk(&self) -> usize {
        self.chunk
    }

    /// Action dimension `A`.
    pub fn action_dim(&self) -> usize {
        self.action_dim
    }

    /// Camera views.
    pub fn views(&self) -> usize {
        self.views
    }

    /// Euler steps of the sampler.
    pub fn inference_steps(&self) -> usize {
        self.inference_steps
    }

    /// Encodes all views.
    ///
    /// # Shapes
    /// - `images`: `[batch, views, 3, height, width]`
    /// - output: `[batch, views * 256, d_vision]`, view-major
    ///
    /// # Errors
    /// [`PolicyError::Vision`] for a mismatched image tensor.
    pub fn encode_vision(&self, images: Tensor<5>) -> Result<Tensor<3>> {
        Ok(self.prefix.vit.forward(images)?)
    }

    /// Encodes a subset of views (see [`actgaze_vision::Vit::encode_views`]); splice the result
    /// into clean tokens with [`actgaze_vision::splice_view`].
    ///
    /// # Shapes
    /// - `images`: `[batch, k, 3, height, width]`, `k = view_ids.len()`
    /// - output: `[batch, k * 256, d_vision]`
    ///
    /// # Errors
    /// [`PolicyError::Vision`].
    pub fn encode_views(&self, images: Tensor<5>, view_ids: &[usize]) -> Result<Tensor<3>> {
        Ok(self.prefix.vit.encode_views(images, view_ids)?)
    }

    /// Encodes the prefix of an observation.
    ///
    /// # Shapes
    /// - output tokens: `[batch, views * 256 + language_len + 1, d_vision]`
    ///
    /// # Errors
    /// [`PolicyError::Shape`] when the observation does not match the network.
    pub fn prefix(&self, obs: &Observation) -> Result<Prefix> {
        self.dims().check_observation(obs)?;
        let vision = self.encode_vision(obs.images.clone())?;
        self.prefix
            .forward(vision, obs.state.clone(), &obs.language)
    }

    /// Encodes the prefix from precomputed vision tokens.
    ///
    /// # Errors
    /// [`PolicyError::Shape`] when the observation does not match the network.
    pub fn prefix_from_tokens(&self, obs: &TokenObservation) -> Result<Prefix> {
        self.dims().check_tokens(obs)?;
        self.prefix
            .forward(obs.vision_tokens.clone(), obs.state.clone(), &obs.language)
    }

    /// The expert's per-layer prefix keys and values (once per chunk); under CoT grounding also
    /// the embedding of the network's own box prediction.
    pub fn cache(&self, prefix: &Prefix) -> PrefixCache {
        let mut cache = self.expert.cache(prefix);
        if let Some(cot) = self.grounding.as_ref().and_then(|g| g.cot.as_ref()) {
            let predicted = cot.predict(Self::grounding_features(&cache));
            cache.box_embedding = Some(cot.embed(predicted.condition()));
        }
        cache
    }

    /// The network with a freshly initialized grounding part `cfg` (its other weights kept), for
    /// a grounding baseline that starts from a trained policy.
    pub fn with_grounding(mut self, cfg: &GroundingNetConfig, device: &Device) -> PolicyNet {
        let d = self.expert.d_model();
        self.grounding = Some(cfg.init(d, self.views, d, device));
        self
    }

    /// The vision tokens as the action expert sees them, which the grounding baselines read:
    /// the first expert layer's prefix values `W_v LN(tokens)` over the vision tokens.
    ///
    /// # Shapes
    /// - output: `[batch, views * 256, d_expert]`
    pub fn grounding_features(cache: &PrefixCache) -> Tensor<3> {
        let value = cache.layers[0].value.clone();
        let [b, h, _, dk] = value.dims();
        value
            .narrow(2, 0, cache.vision_len)
            .swap_dims(1, 2)
            .reshape([b, cache.vision_len, h * dk])
    }

    /// CoT grounding's training losses: `L_act` with the expert conditioned on the label boxes
    /// (teacher forcing) and `L_box` of the network's prediction against them.
    ///
    /// # Errors
    /// [`PolicyError::Config`] for a network without CoT grounding, shape errors.
    pub fn cot_loss(
        &self,
        obs: &Observation,
        flow: &FlowSample,
        labels: &BoxTargets,
    ) -> Result<(LossOutput, Tensor<1>)> {
        let cot = self
            .grounding
            .as_ref()
            .and_then(|g| g.cot.as_ref())
            .ok_or_else(|| PolicyError::config("grounding", "the network has no CoT grounding"))?;
        let prefix = self.prefix(obs)?;
        flow.check(self.chunk, self.action_dim, prefix.batch_size())?;
        let mut cache = self.expert.cache(&prefix);
        let predicted = cot.predict(Self::grounding_features(&cache));
        cache.box_embedding = Some(cot.embed(labels.condition()));
        let (loss, _) = self.loss_and_velocity(&cache, flow)?;
        Ok((loss, box_loss(&predicted, labels)))
    }

    /// Implicit grounding's training losses: `L_act` (the acting path unchanged) and `L_recon`
    /// of the decoder's crops against `crops`.
    ///
    /// # Errors
    /// [`PolicyError::Config`] for a network without the decoder, shape errors.
    pub fn implicit_loss(
        &self,
        obs: &Observation,
        flow: &FlowSample,
        crops: &CropTargets,
    ) -> Result<(LossOutput, Tensor<1>)> {
        let decoder = self
            .grounding
            .as_ref()
            .and_then(|g| g.recon.as_ref())
            .ok_or_else(|| {
                PolicyError::config("grounding", "the network has no reconstruction decoder")
            })?;
        let prefix = self.prefix(obs)?;
        flow.check(self.chunk, self.action_dim, prefix.batch_size())?;
        let cache = self.cache(&prefix);
        let reconstruction = decoder.forward(Self::grounding_features(&cache));
        let (loss, _) = self.loss_and_velocity(&cache, flow)?;
        Ok((loss, recon_loss(reconstruction, crops)))
    }

    /// One expert evaluation.
    ///
    /// # Shapes
    /// - `x_t`: `[batch, chunk, action_dim]`, `t`: `[batch]`
    /// - output velocity `[batch, chunk, action_dim]`, alpha `[batch, views * 256]`
    ///
    /// # Errors
    /// [`PolicyError::Shape`] when `x_t` or `t` do not match the cache and the network.
    pub fn velocity(
        &self,
        cache: &PrefixCache,
        x_t: Tensor<3>,
        t: Tensor<1>,
    ) -> Result<ExpertOutput> {
        let b = cache.batch_size();
        if x_t.dims() != [b, self.chunk, self.action_dim] {
            return Err(PolicyError::shape(
                "x_t",
                format!("[{b}, {}, {}]", self.chunk, self.action_dim),
                x_t.dims(),
            ));
        }
        if t.dims() != [b] {
            return Err(PolicyError::shape("t", format!("[{b}]"), t.dims()));
        }
        Ok(self.expert.forward(cache, x_t, t))
    }

    /// The flow-matching loss given an encoded prefix (the common tail of every loss variant).
    ///
    /// # Shapes
    /// - output per-sample loss `[batch]`, alpha `[batch, views * 256]`, velocity
    ///   `[batch, chunk, action_dim]`
    ///
    /// # Errors
    /// [`PolicyError::Shape`] when `flow` does not match the prefix batch and the network.
    pub fn loss_from_prefix(
        &self,
        prefix: &Prefix,
        flow: &FlowSample,
    ) -> Result<(LossOutput, Tensor<3>)> {
        flow.check(self.chunk, self.action_dim, prefix.batch_size())?;
        self.loss_and_velocity(&self.cache(prefix), flow)
    }

    fn loss_and_velocity(
        &self,
        cache: &PrefixCache,
        flow: &FlowSample,
    ) -> Result<(LossOutput, Tensor<3>)> {
        let out = self
            .expert
            .forward(cache, flow.noisy_actions(), flow.t.clone());
        let per_sample = flow_loss(out.velocity.clone(), flow.target_velocity());
        Ok((
            LossOutput {
                per_sample,
                alpha: out.alpha,
            },
            out.velocity,
        ))
    }

    /// The flow-matching loss given the expert's prefix cache (from [`PolicyNet::cache`] or
    /// [`PolicyNet::variant_cache`]).
    ///
    /// # Errors
    /// [`PolicyError::Shape`] when `flow` does not match the cache's batch and the network.
    pub fn loss_from_cache(&self, cache: &PrefixCache, flow: &FlowSample) -> Result<LossOutput> {
        flow.check(self.chunk, self.action_dim, cache.batch_size())?;
        Ok(self.loss_and_velocity(cache, flow)?.0)
    }

    /// [`PolicyNet::loss_from_cache`] with the predicted velocity `[batch, chunk, action_dim]`
    /// (for the prediction-change relevance estimator).
    ///
    /// # Errors
    /// [`PolicyError::Shape`] when `flow` does not match the cache's batch and the network.
    pub fn loss_and_velocity_from_cache(
        &self,
        cache: &PrefixCache,
        flow: &FlowSample,
    ) -> Result<(LossOutput, Tensor<3>)> {
        flow.check(self.chunk, self.action_dim, cache.batch_size())?;
        self.loss_and_velocity(cache, flow)
    }

    /// Whether the expert's prefix keys and values are token-local, a function of each prefix
    /// token alone: true without prefix layers. Then [`PolicyNet::variant_cache`] can reuse the
    /// clean keys of the views an intervention does not touch.
    pub fn token_local_prefix(&self) -> bool {
        !self.prefix.has_layers()
    }

    /// The prefix cache of `1 + changes.len()` stacked variants of a batch: the clean prefix,
    /// then one per change with that view's vision tokens replaced (see
    /// [`ActionExpert::variant_cache`]). The same as [`PolicyNet::cache`] of the spliced
    /// prefixes, at the cost of the changed tokens' keys and values only.
    ///
    /// # Shapes
    /// - `clean`: the prefix of a batch of `B`
    /// - `changes[i].tokens`: `[B or 1, 256, d_vision]`
    /// - output: batch `(1 + changes.len()) * B`
    ///
    /// # Errors
    /// [`PolicyError::Config`] when the network has prefix layers (keys are not token-local),
    /// [`PolicyError::Shape`] for a view out of range or tokens of the wrong shape.
    pub fn variant_cache(&self, clean: &Prefix, changes: &[ViewChange]) -> Result<PrefixCache> {
        if !self.token_local_prefix() {
            return Err(PolicyError::config(
                "policy.prefix_layers",
                "variant caches need token-local prefix keys (no prefix layers)",
            ));
        }
        let b = clean.batch_size();
        for (i, change) in changes.iter().enumerate() {
            let dims = change.tokens.dims();
            let batch_ok = dims[0] == b || dims[0] == 1;
            if change.view >= self.views
                || !batch_ok
                || dims[1..] != [PATCHES_PER_VIEW, self.d_vision]
            {
                return Err(PolicyError::shape(
                    format!("changes[{i}] (view {})", change.view),
                    format!(
                        "view < {} and tokens [{b} or 1, {PATCHES_PER_VIEW}, {}]",
                        self.views, self.d_vision
                    ),
                    dims,
                ));
            }
        }
        Ok(self.expert.variant_cache(&self.cache(clean), changes))
    }

    /// The full training forward pass from images.
    ///
    /// # Errors
    /// [`PolicyError::Shape`] for mismatched inputs.
    pub fn forward(&self, obs: &Observation, flow: &FlowSample) -> Result<ForwardOutput> {
        self.dims().check_observation(obs)?;
        let vision_tokens = self.encode_vision(obs.images.clone())?;
        let prefix =
            self.prefix
                .forward(vision_tokens.clone(), obs.state.clone(), &obs.language)?;
        let (loss, velocity) = self.loss_from_prefix(&prefix, flow)?;
        Ok(ForwardOutput {
            loss,
            velocity,
            prefix,
            vision_tokens,
        })
    }

    /// `L_act` per sample and `alpha`, from images.
    ///
    /// # Shapes
    /// - `obs.images`: `[batch, views, 3, height, width]`; `flow`: see [`FlowSample`]
    /// - output per-sample loss `[batch]`, alpha `[batch, views * 256]`
    ///
    /// # Errors
    /// [`PolicyError::Shape`] for mismatched inputs.
    pub fn loss(&self, obs: &Observation, flow: &FlowSample) -> Result<LossOutput> {
        Ok(self.forward(obs, flow)?.loss)
    }

    /// Like [`PolicyNet::loss`], also returning the vision tokens `[batch, views * 256, d_vision]`
    /// so that intervention variants can reuse the views they do not touch.
    ///
    /// # Errors
    /// [`PolicyError::Shape`] for mismatched inputs.
    pub fn loss_with_tokens(
        &self,
        obs: &Observation,
        flow: &FlowSample,
    ) -> Result<(LossOutput, Tensor<3>)> {
        let out = self.forward(obs, flow)?;
        Ok((out.loss, out.vision_tokens))
    }

    /// `L_act` per sample and `alpha` from precomputed vision tokens.
    ///
    /// # Shapes
    /// - `obs.vision_tokens`: `[batch, views * 256, d_vision]`
    /// - output per-sample loss `[batch]`, alpha `[batch, views * 256]`
    ///
    /// # Errors
    /// [`PolicyError::Shape`] for mismatched inputs.
    pub fn loss_from_tokens(
        &self,
        obs: &TokenObservation,
        flow: &FlowSample,
    ) -> Result<LossOutput> {
        let prefix = self.prefix_from_tokens(obs)?;
        Ok(self.loss_from_prefix(&prefix, flow)?.0)
    }
}
