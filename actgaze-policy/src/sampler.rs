//! Euler sampling of an action chunk from t = 1 (noise) to t = 0 (actions):
//! `x_{t + dt} = x_t + dt * v_theta(x_t, t)` with `dt = -1 / inference_steps`.
//!
//! The prefix (and the expert's per-layer prefix keys and values) is computed once per chunk;
//! [`PolicyNet::sample_uncached`] recomputes it every step on purpose, as the baseline of the
//! cache benchmark and of the test that both give the same actions.

use burn::tensor::Tensor;

use crate::error::{PolicyError, Result};
use crate::expert::PrefixCache;
use crate::flow::tensor1;
use crate::model::PolicyNet;
use crate::observation::{Observation, TokenObservation};

/// A sampled chunk.
#[derive(Debug, Clone)]
pub struct SampleOutput {
    /// Normalized actions `[batch, chunk, action_dim]`.
    pub actions: Tensor<3>,
    /// `alpha` averaged over the denoising steps `[batch, views * 256]`, rows sum to 1.
    pub alpha: Tensor<2>,
}

impl PolicyNet {
    fn check_noise(&self, noise: &Tensor<3>, batch: usize) -> Result<()> {
        let expected = [batch, self.chunk(), self.action_dim()];
        if noise.dims() != expected {
            return Err(PolicyError::shape(
                "noise",
                format!("{expected:?}"),
                noise.dims(),
            ));
        }
        Ok(())
    }

    /// Integrates from `noise` with the prefix cached once.
    fn integrate(
        &self,
        mut step_cache: impl FnMut() -> Result<PrefixCache>,
        noise: Tensor<3>,
    ) -> Result<SampleOutput> {
        let [b, _, _] = noise.dims();
        let steps = self.inference_steps();
        let dt = -1.0 / steps as f32;
        let device = noise.device();
        let mut x = noise;
        let mut alpha_sum: Option<Tensor<2>> = None;
        for i in 0..steps {
            let cache = step_cache()?;
            let t = 1.0 + i as f32 * dt;
            let out = self.velocity(&cache, x.clone(), tensor1(vec![t; b], &device))?;
            x = x + out.velocity.mul_scalar(dt);
            alpha_sum = Some(match alpha_sum {
                Some(sum) => sum + out.alpha,
                None => out.alpha,
            });
        }
        let alpha = alpha_sum
            .expect("inference_steps > 0 (validated by the config)")
            .div_scalar(steps as f32);
        Ok(SampleOutput { actions: x, alpha })
    }

    /// Samples a chunk, computing the prefix once.
    ///
    /// # Shapes
    /// - `noise`: `[batch, chunk, action_dim]`, the sample at t = 1
    /// - output actions `[batch, chunk, action_dim]`, alpha `[batch, views * 256]`
    ///
    /// # Errors
    /// [`PolicyError::Shape`] for mismatched inputs.
    pub fn sample(&self, obs: &Observation, noise: Tensor<3>) -> Result<SampleOutput> {
        let prefix = self.prefix(obs)?;
        self.check_noise(&noise, prefix.batch_size())?;
        let cache = self.cache(&prefix);
        self.integrate(|| Ok(cache.clone()), noise)
    }

    /// Samples a chunk from precomputed vision tokens.
    ///
    /// # Errors
    /// [`PolicyError::Shape`] for mismatched inputs.
    pub fn sample_from_tokens(
        &self,
        obs: &TokenObservation,
        noise: Tensor<3>,
    ) -> Result<SampleOutput> {
        let prefix = self.prefix_from_tokens(obs)?;
        self.check_noise(&noise, prefix.batch_size())?;
        let cache = self.cache(&prefix);
        self.integrate(|| Ok(cache.clone()), noise)
    }

    /// Samples a chunk recomputing the whole prefix (ViT included) at every step: deliberately
    /// slow, for the cache benchmark's ratio and the equivalence test.
    ///
    /// # Errors
    /// [`PolicyError::Shape`] for mismatched inputs.
    pub fn sample_uncached(&self, obs: &Observation, noise: Tensor<3>) -> Result<SampleOutput> {
        self.check_noise(&noise, obs.batch_size())?;
        self.integrate(|| Ok(self.cache(&self.prefix(obs)?)), noise)
    }
}
