//! [`PolicyNetConfig`]: everything needed to build the network, serialized into every
//! checkpoint's JSON so that a checkpoint rebuilds exactly the network it was saved from.

use actgaze_core::ExperimentConfig;
use actgaze_core::config::{PolicyConfig, VisionConfig};
use actgaze_vision::VitConfig;
use burn::config::Config;

use crate::error::{PolicyError, Result};
use crate::grounding::GroundingNetConfig;

/// Configuration of a [`crate::PolicyNet`]: the experiment's `[vision]` and `[policy]` sections
/// plus the dimensions the data fixes (views, image side, state and action sizes, vocabulary).
#[derive(Config, Debug, PartialEq)]
pub struct PolicyNetConfig {
    /// ViT sizes (`[vision]`); the prefix width is `vision.d_model`.
    pub vision: VisionConfig,
    /// Prefix, expert, flow-time and sampler settings (`[policy]`).
    pub policy: PolicyConfig,
    /// Side of every camera image; a positive multiple of 16.
    pub image_side: usize,
    /// Camera views.
    pub views: usize,
    /// Robot state dimension `S`.
    pub state_dim: usize,
    /// Action dimension `A`.
    pub action_dim: usize,
    /// Rows of the language embedding table ([`crate::Tokenizer::vocab_size`]).
    pub vocab_size: usize,
    /// MLP hidden width of the action expert as a multiple of `policy.expert_d_model`.
    /// `PolicyConfig` has no such field; [`PolicyNetConfig::from_experiment`] uses
    /// `vision.mlp_ratio`.
    #[config(default = 2)]
    pub expert_mlp_ratio: usize,
    /// The visual-grounding baseline's part (Table III), `None` for the base and ActGaze
    /// policies.
    #[config(default = "None")]
    pub grounding: Option<GroundingNetConfig>,
}

impl PolicyNetConfig {
    /// The network of an experiment, given the dimensions its data fixes.
    pub fn from_experiment(
        cfg: &ExperimentConfig,
        views: usize,
        state_dim: usize,
        action_dim: usize,
        vocab_size: usize,
    ) -> Self {
        PolicyNetConfig::new(
            cfg.vision.clone(),
            cfg.policy.clone(),
            cfg.sim.image_side,
            views,
            state_dim,
            action_dim,
            vocab_size,
        )
        .with_expert_mlp_ratio(cfg.vision.mlp_ratio)
    }

    /// The ViT part.
    pub fn vit(&self) -> VitConfig {
        VitConfig::from_core(&self.vision, self.image_side, self.views)
    }

    /// Rejects configurations that cannot build a network, naming the field.
    ///
    /// # Errors
    /// [`PolicyError::Vision`] for the ViT part, [`PolicyError::Config`] otherwise.
    pub fn validate(&self) -> Result<()> {
        self.vit().validate()?;
        let p = &self.policy;
        let positive = [
            ("policy.chunk", p.chunk),
            ("policy.execute_steps", p.execute_steps),
            ("policy.expert_d_model", p.expert_d_model),
            ("policy.expert_layers", p.expert_layers),
            ("policy.expert_heads", p.expert_heads),
            ("policy.max_language_tokens", p.max_language_tokens),
            ("policy.inference_steps", p.inference_steps),
            ("state_dim", self.state_dim),
            ("action_dim", self.action_dim),
            ("vocab_size", self.vocab_size),
            ("expert_mlp_ratio", self.expert_mlp_ratio),
        ];
        for (field, value) in positive {
            if value == 0 {
                return Err(PolicyError::config(field, "must be > 0"));
            }
        }
        if p.execute_steps > p.chunk {
            return Err(PolicyError::config(
                "policy.execute_steps",
                format!("{} exceeds policy.chunk = {}", p.execute_steps, p.chunk),
            ));
        }
        if !p.expert_d_model.is_multiple_of(p.expert_heads) {
            return Err(PolicyError::config(
                "policy.expert_heads",
                format!(
                    "{} does not divide policy.expert_d_model = {}",
                    p.expert_heads, p.expert_d_model
                ),
            ));
        }
        if !p.expert_d_model.is_multiple_of(2) {
            return Err(PolicyError::config(
                "policy.expert_d_model",
                "must be even (the sin-cos time embedding has a sine and a cosine half)",
            ));
        }
        if !(p.time_beta_a > 0.0 && p.time_beta_b > 0.0) {
            return Err(PolicyError::config(
                "policy.time_beta_a",
                "Beta parameters must be > 0",
            ));
        }
        if !(0.0..1.0).contains(&p.time_min) {
            return Err(PolicyError::config("policy.time_min", "must lie in [0, 1)"));
        }
        if let Some(g) = &self.grounding {
            for (field, value) in [
                ("grounding.objects", g.objects),
                ("grounding.hidden", g.hidden),
                ("grounding.crop_side", g.crop_side),
            ] {
                if value == 0 {
                    return Err(PolicyError::config(field, "must be > 0"));
                }
            }
        }
        Ok(())
    }
}
