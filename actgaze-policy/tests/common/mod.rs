//! Tiny configurations and synthetic data shared by the integration tests (and by xtask's wgpu
//! tests, through `#[path]`).
#![allow(dead_code)]

use actgaze_core::config::{PolicyConfig, VisionConfig};
use actgaze_core::{MultiViewImage, NormKind, NormStats, Normalizer};
use actgaze_policy::{
    FlowSample, Frame, Observation, PolicyNetConfig, Tokenizer, build_observation,
};
pub use actgaze_vision::to_vec;
use burn::tensor::{Device, Tensor, TensorData};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

pub const VIEWS: usize = 2;
pub const SIDE: usize = 32;
pub const STATE: usize = 3;
pub const ACTION: usize = 2;
pub const CHUNK: usize = 4;
pub const INSTRUCTIONS: [&str; 2] = ["insert the straw into the cup", "plug the connector"];

pub fn tokenizer() -> Tokenizer {
    Tokenizer::fit(&INSTRUCTIONS, 6)
}

pub fn config(prefix_layers: usize) -> PolicyNetConfig {
    let vision = VisionConfig {
        d_model: 16,
        layers: 1,
        heads: 2,
        mlp_ratio: 2,
        ..VisionConfig::default()
    };
    let policy = PolicyConfig {
        chunk: CHUNK,
        execute_steps: 2,
        expert_d_model: 16,
        expert_layers: 2,
        expert_heads: 2,
        prefix_layers,
        max_language_tokens: 6,
        inference_steps: 3,
        ..PolicyConfig::default()
    };
    PolicyNetConfig::new(
        vision,
        policy,
        SIDE,
        VIEWS,
        STATE,
        ACTION,
        tokenizer().vocab_size(),
    )
}

pub fn identity_norm() -> NormStats {
    NormStats {
        state: Normalizer::identity(STATE),
        action: Normalizer::identity(ACTION),
    }
}

/// Host frames with random images and states.
pub struct Frames {
    pub images: Vec<MultiViewImage>,
    pub states: Vec<Vec<f32>>,
    pub instructions: Vec<&'static str>,
}

impl Frames {
    pub fn random(batch: usize, seed: u64) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let images = (0..batch)
            .map(|_| {
                let data = (0..VIEWS * 3 * SIDE * SIDE)
                    .map(|_| rng.random::<f32>())
                    .collect();
                MultiViewImage::from_vec(VIEWS, SIDE, data).expect("valid image")
            })
            .collect();
        let states = (0..batch)
            .map(|_| (0..STATE).map(|_| rng.random_range(-1.0..1.0)).collect())
            .collect();
        let instructions = (0..batch).map(|i| INSTRUCTIONS[i % 2]).collect();
        Frames {
            images,
            states,
            instructions,
        }
    }

    pub fn frames(&self) -> Vec<Frame<'_>> {
        (0..self.images.len())
            .map(|i| Frame {
                images: &self.images[i],
                state: &self.states[i],
                instruction: self.instructions[i],
            })
            .collect()
    }

    pub fn observation(&self, device: &Device) -> Observation {
        build_observation(
            &self.frames(),
            &tokenizer(),
            &Normalizer::identity(STATE),
            device,
        )
        .expect("valid frames")
    }
}

pub fn flow(batch: usize, seed: u64, device: &Device) -> FlowSample {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let actions: Vec<f32> = (0..batch * CHUNK * ACTION)
        .map(|_| rng.random_range(-1.0..1.0))
        .collect();
    let actions = Tensor::<3>::from_data(TensorData::new(actions, [batch, CHUNK, ACTION]), device);
    FlowSample::draw(actions, &config(0).policy, &mut rng).expect("valid Beta")
}

pub fn max_abs_diff<const D: usize>(a: Tensor<D>, b: Tensor<D>) -> f32 {
    to_vec(a)
        .iter()
        .zip(to_vec(b))
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}

pub fn fitted_norm(offset: f32) -> NormStats {
    let rows: Vec<Vec<f32>> = vec![vec![offset - 1.0; ACTION], vec![offset + 1.0; ACTION]];
    NormStats {
        state: Normalizer::identity(STATE),
        action: Normalizer::fit(NormKind::ZScore, &rows, ACTION).expect("fits"),
    }
}
