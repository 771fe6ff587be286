//! [`PolicyNet`]: the pure network (prefix encoder + action expert) and its flow-matching loss.
//! It holds no state between calls; the stateful policy is [`crate::Policy`].

use actgaze_core::PATCHES_PER_VIEW;
use actgaze_vision::Kernels;
use burn::module::Module;
use burn::tensor::{Device, Tensor};

use crate::config::PolicyNetConfig;
use crate::error::{PolicyError, Result};
use crate::expert::{ActionExpert, ActionExpertConfig, ExpertOutput, PrefixCache, ViewChange};
use crate::flow::{FlowSample, flow_loss};
use crate::grounding::{Grounding, GroundingNetConfig};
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
    /// The predicted velocity `v_theta` `[batch, chunk, action_dim]` (the prediction-change
    /// relevance estimator compares it across variants).
    pub velocity: Tensor<3>,
}

impl LossOutput {
    /// The batch mean of the per-sample loss, `[1]`.
    pub fn mean(&self) -> Tensor<1> {
        self.per_sample.clone().mean()
    }
}

/// What a [`PolicyNet::loss`] pass starts from: the camera images, or a step of their encoding
/// already done, the fast paths of the stages: a frozen ViT's cached vision tokens (Stage I with
/// `stage1.freeze_vision`, Stage II's modulated tokens), an encoded prefix, or the expert's
/// prefix cache (counterfactual variants that share one clean prefix).
#[derive(Debug, Clone, Copy)]
pub enum LossInput<'a> {
    /// The observation's images: the ViT runs.
    Images(&'a Observation),
    /// Vision tokens in place of the images.
    Tokens(&'a TokenObservation),
    /// An encoded prefix ([`PolicyNet::prefix`], [`PolicyNet::prefix_from_tokens`]); the
    /// expert's cache is built from it ([`PolicyNet::cache`]).
    Prefix(&'a Prefix),
    /// The expert's per-layer prefix keys and values ([`PolicyNet::cache`],
    /// [`PolicyNet::variant_cache`]), used as given.
    Cache(&'a PrefixCache),
}

impl<'a> From<&'a Observation> for LossInput<'a> {
    fn from(obs: &'a Observation) -> Self {
        LossInput::Images(obs)
    }
}

impl<'a> From<&'a TokenObservation> for LossInput<'a> {
    fn from(obs: &'a TokenObservation) -> Self {
        LossInput::Tokens(obs)
    }
}

impl<'a> From<&'a Prefix> for LossInput<'a> {
    fn from(prefix: &'a Prefix) -> Self {
        LossInput::Prefix(prefix)
    }
}

impl<'a> From<&'a PrefixCache> for LossInput<'a> {
    fn from(cache: &'a PrefixCache) -> Self {
        LossInput::Cache(cache)
    }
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

    /// The network with every op (ViT, prefix layers, expert, grounding part) on `kernels`; a
    /// network is built and loaded with [`Kernels::Fused`]. Its ViT holds the choice.
    #[must_use]
    pub fn with_kernels(mut self, kernels: Kernels) -> Self {
        self.prefix.vit = self.prefix.vit.with_kernels(kernels);
        self
    }

    /// The kernels the network's ops run on ([`PolicyNet::with_kernels`]).
    pub fn kernels(&self) -> Kernels {
        self.prefix.vit.kernels()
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
            .forward(vision, obs.state.clone(), &obs.language, self.kernels())
    }

    /// Encodes the prefix from precomputed vision tokens.
    ///
    /// # Errors
    /// [`PolicyError::Shape`] when the observation does not match the network.
    pub fn prefix_from_tokens(&self, obs: &TokenObservation) -> Result<Prefix> {
        self.dims().check_tokens(obs)?;
        self.prefix.forward(
            obs.vision_tokens.clone(),
            obs.state.clone(),
            &obs.language,
            self.kernels(),
        )
    }

    /// The expert's per-layer prefix keys and values (once per chunk); under CoT grounding also
    /// the embedding of the network's own box prediction.
    pub fn cache(&self, prefix: &Prefix) -> PrefixCache {
        let mut cache = self.expert.cache(prefix, self.kernels());
        if let Some(cot) = self.grounding.as_ref().and_then(|g| g.cot.as_ref()) {
            let predicted = cot.predict(Self::grounding_features(&cache), self.kernels());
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
        Ok(self.expert.forward(cache, x_t, t, self.kernels()))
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
        Ok(self
            .expert
            .variant_cache(&self.cache(clean), changes, self.kernels()))
    }

    /// The flow-matching action loss `L_act` per sample and the action-to-vision attention
    /// `alpha` of the same pass, from `input`: the images, or a step of their encoding that the
    /// caller already holds ([`LossInput`]; every path gives the same numbers up to float
    /// rounding).
    ///
    /// # Shapes
    /// - `Images`: `obs.images` `[batch, views, 3, height, width]`; `Tokens`: `vision_tokens`
    ///   `[batch, views * 256, d_vision]`; `flow`: see [`FlowSample`]
    /// - output per-sample loss `[batch]`, alpha `[batch, views * 256]`, velocity
    ///   `[batch, chunk, action_dim]`
    ///
    /// # Errors
    /// [`PolicyError::Shape`] when the input or `flow` does not match the network.
    pub fn loss<'a>(
        &self,
        input: impl Into<LossInput<'a>>,
        flow: &FlowSample,
    ) -> Result<LossOutput> {
        match input.into() {
            LossInput::Images(obs) => self.loss_from_prefix(&self.prefix(obs)?, flow),
            LossInput::Tokens(obs) => self.loss_from_prefix(&self.prefix_from_tokens(obs)?, flow),
            LossInput::Prefix(prefix) => self.loss_from_prefix(prefix, flow),
            LossInput::Cache(cache) => {
                self.check_flow(flow, cache.batch_size())?;
                Ok(self.expert_loss(cache, flow))
            }
        }
    }

    fn loss_from_prefix(&self, prefix: &Prefix, flow: &FlowSample) -> Result<LossOutput> {
        self.check_flow(flow, prefix.batch_size())?;
        Ok(self.expert_loss(&self.cache(prefix), flow))
    }

    /// `L_act`, `alpha` and the velocity of one expert pass on `cache` at `flow`'s draw (the
    /// common tail of every loss path; `flow` already checked against the cache).
    pub(crate) fn expert_loss(&self, cache: &PrefixCache, flow: &FlowSample) -> LossOutput {
        let out = self
            .expert
            .forward(cache, flow.noisy_actions(), flow.t.clone(), self.kernels());
        LossOutput {
            per_sample: flow_loss(out.velocity.clone(), flow.target_velocity()),
            alpha: out.alpha,
            velocity: out.velocity,
        }
    }

    /// The batch size and shapes of `flow` against the network, for a pass over `batch` frames.
    pub(crate) fn check_flow(&self, flow: &FlowSample, batch: usize) -> Result<()> {
        flow.check(self.chunk, self.action_dim, batch)
    }
}
