//! Flow matching in openpi's convention (t = 1 is noise):
//! `x_t = t * noise + (1 - t) * actions`, target velocity `u = noise - actions`,
//! `t ~ Beta(a, b) * (1 - t_min) + t_min` (openpi: a = 1.5, b = 1, t_min = 0.001), and the
//! per-sample loss `mean_{h, a} (v_theta(x_t, t) - u)^2`.
//!
//! `t` and `noise` are explicit inputs of the loss so that Stage II can evaluate clean and
//! intervened observations under identical flow time, noise, noisy action and target velocity.
//! burn has no Beta distribution: they are drawn on the host and uploaded.

use actgaze_core::config::PolicyConfig;
use burn::tensor::{Device, Tensor, TensorData};
use rand::Rng;
use rand_distr::{Beta, Distribution, StandardNormal};

use crate::error::{PolicyError, Result};

/// One draw of the flow-matching variables for a batch.
#[derive(Debug, Clone)]
pub struct FlowSample {
    /// Normalized target actions `[batch, chunk, action_dim]`.
    pub actions: Tensor<3>,
    /// Flow time `[batch]`, in `[t_min, 1]`.
    pub t: Tensor<1>,
    /// Gaussian noise `[batch, chunk, action_dim]`.
    pub noise: Tensor<3>,
}

/// Draws `batch` flow times `t ~ Beta(a, b) * (1 - t_min) + t_min` on the host.
///
/// # Errors
/// [`PolicyError::Config`] when the Beta parameters are not positive.
pub fn sample_time<R: Rng + ?Sized>(
    cfg: &PolicyConfig,
    batch: usize,
    rng: &mut R,
) -> Result<Vec<f32>> {
    let beta = Beta::new(cfg.time_beta_a, cfg.time_beta_b)
        .map_err(|e| PolicyError::config("policy.time_beta_a", e.to_string()))?;
    Ok((0..batch)
        .map(|_| beta.sample(rng) * (1.0 - cfg.time_min) + cfg.time_min)
        .collect())
}

/// Draws `len` standard-normal values on the host.
pub fn sample_noise<R: Rng + ?Sized>(len: usize, rng: &mut R) -> Vec<f32> {
    (0..len).map(|_| StandardNormal.sample(rng)).collect()
}

impl FlowSample {
    /// Draws `t` and `noise` for `actions` from `rng`.
    ///
    /// # Errors
    /// [`PolicyError::Config`] for bad Beta parameters.
    pub fn draw<R: Rng + ?Sized>(
        actions: Tensor<3>,
        cfg: &PolicyConfig,
        rng: &mut R,
    ) -> Result<Self> {
        let [b, h, a] = actions.dims();
        let device = actions.device();
        let t = tensor1(sample_time(cfg, b, rng)?, &device);
        let noise = Tensor::from_data(
            TensorData::new(sample_noise(b * h * a, rng), [b, h, a]),
            &device,
        );
        Ok(FlowSample { actions, t, noise })
    }

    /// Batch size.
    pub fn batch_size(&self) -> usize {
        self.actions.dims()[0]
    }

    /// The same draw repeated `times` times as whole blocks (Stage II's variant layout).
    pub fn repeat_batch(&self, times: usize) -> Self {
        FlowSample {
            actions: self.actions.clone().repeat_dim(0, times),
            t: self.t.clone().repeat_dim(0, times),
            noise: self.noise.clone().repeat_dim(0, times),
        }
    }

    /// `x_t = t * noise + (1 - t) * actions`, `[batch, chunk, action_dim]`.
    pub fn noisy_actions(&self) -> Tensor<3> {
        let [b] = self.t.dims();
        let t = self.t.clone().reshape([b, 1, 1]);
        self.noise.clone() * t.clone() + self.actions.clone() * t.neg().add_scalar(1.0)
    }

    /// `u = noise - actions`, `[batch, chunk, action_dim]`.
    pub fn target_velocity(&self) -> Tensor<3> {
        self.noise.clone() - self.actions.clone()
    }

    pub(crate) fn check(&self, chunk: usize, action_dim: usize, batch: usize) -> Result<()> {
        let expected = [batch, chunk, action_dim];
        if self.actions.dims() != expected {
            return Err(PolicyError::shape(
                "flow.actions",
                format!("{expected:?}"),
                self.actions.dims(),
            ));
        }
        if self.noise.dims() != expected {
            return Err(PolicyError::shape(
                "flow.noise",
                format!("{expected:?}"),
                self.noise.dims(),
            ));
        }
        if self.t.dims() != [batch] {
            return Err(PolicyError::shape(
                "flow.t",
                format!("[{batch}]"),
                self.t.dims(),
            ));
        }
        Ok(())
    }
}

/// Per-sample flow-matching loss `mean_{h, a} (v - u)^2`.
///
/// # Shapes
/// - `velocity`, `target`: `[batch, chunk, action_dim]`
/// - output: `[batch]`
pub fn flow_loss(velocity: Tensor<3>, target: Tensor<3>) -> Tensor<1> {
    let [b, h, a] = velocity.dims();
    (velocity - target)
        .square()
        .reshape([b, h * a])
        .mean_dim(1)
        .reshape([b])
}

pub(crate) fn tensor1(values: Vec<f32>, device: &Device) -> Tensor<1> {
    let n = values.len();
    Tensor::from_data(TensorData::new(values, [n]), device)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn flow_time_lies_in_range_and_leans_towards_noise() {
        let cfg = PolicyConfig::default();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
        let t = sample_time(&cfg, 4000, &mut rng).expect("valid Beta");
        assert!(t.iter().all(|&x| (cfg.time_min..=1.0).contains(&x)));
        // E[Beta(1.5, 1)] = 0.6
        let mean = t.iter().sum::<f32>() / t.len() as f32;
        assert!((mean - 0.6).abs() < 0.02, "{mean}");
    }

    #[test]
    fn interpolation_hits_actions_at_zero_and_noise_at_one() {
        let device = Device::flex();
        let actions =
            Tensor::<3>::from_data(TensorData::new(vec![1.0f32, 2.0], [2, 1, 1]), &device);
        let noise = Tensor::<3>::from_data(TensorData::new(vec![5.0f32, 7.0], [2, 1, 1]), &device);
        let flow = FlowSample {
            actions,
            t: tensor1(vec![0.0, 1.0], &device),
            noise,
        };
        let x: Vec<f32> = flow.noisy_actions().try_into_vec_as::<f32>().expect("f32");
        assert_eq!(x, vec![1.0, 7.0]);
        let u: Vec<f32> = flow
            .target_velocity()
            .try_into_vec_as::<f32>()
            .expect("f32");
        assert_eq!(u, vec![4.0, 5.0]);
    }
}
