//! Typed inputs of the network: an [`Observation`] (images, state, instruction tokens), the same
//! with precomputed vision tokens ([`TokenObservation`]), and [`Frame`], one host-side frame from
//! which both the trainer and the stateful policy build tensors.

use actgaze_core::{MultiViewImage, Normalizer, PATCHES_PER_VIEW};
use burn::tensor::{Device, Tensor, TensorData};

use crate::error::{PolicyError, Result};
pub use crate::tokenizer::LanguageTokens;
use crate::tokenizer::Tokenizer;

/// One batch of observations for the network.
#[derive(Debug, Clone)]
pub struct Observation {
    /// Camera images `[batch, views, 3, height, width]`, f32 in [0, 1].
    pub images: Tensor<5>,
    /// Normalized robot state `[batch, state_dim]`.
    pub state: Tensor<2>,
    /// Instruction tokens `[batch, max_language_tokens]`.
    pub language: LanguageTokens,
}

/// An observation whose images were already encoded (Stage II splices recomputed views into the
/// clean tokens and feeds them here).
#[derive(Debug, Clone)]
pub struct TokenObservation {
    /// Vision tokens `[batch, views * 256, d_model]`, view-major.
    pub vision_tokens: Tensor<3>,
    /// Normalized robot state `[batch, state_dim]`.
    pub state: Tensor<2>,
    /// Instruction tokens `[batch, max_language_tokens]`.
    pub language: LanguageTokens,
}

impl Observation {
    /// Batch size.
    pub fn batch_size(&self) -> usize {
        self.images.dims()[0]
    }

    /// The same observation with its images replaced by `vision_tokens`.
    pub fn with_tokens(&self, vision_tokens: Tensor<3>) -> TokenObservation {
        TokenObservation {
            vision_tokens,
            state: self.state.clone(),
            language: self.language.clone(),
        }
    }
}

impl TokenObservation {
    /// Batch size.
    pub fn batch_size(&self) -> usize {
        self.vision_tokens.dims()[0]
    }
}

/// One host-side frame: what an environment or a dataset yields per time step.
#[derive(Debug, Clone, Copy)]
pub struct Frame<'a> {
    /// All camera views, `[views, 3, side, side]`.
    pub images: &'a MultiViewImage,
    /// Raw (unnormalized) robot state `[state_dim]`.
    pub state: &'a [f32],
    /// The task instruction.
    pub instruction: &'a str,
}

/// Builds a batch [`Observation`] from host frames: stacks images, normalizes states with
/// `state_norm`, and tokenizes instructions.
///
/// # Errors
/// [`PolicyError::Shape`] when frames disagree in views, side or state length, or when the batch
/// is empty.
pub fn build_observation(
    frames: &[Frame<'_>],
    tokenizer: &Tokenizer,
    state_norm: &Normalizer,
    device: &Device,
) -> Result<Observation> {
    let first = frames
        .first()
        .ok_or_else(|| PolicyError::shape("frames", "at least 1", 0))?;
    let (views, side, s) = (first.images.views(), first.images.side(), state_norm.dims());
    let mut pixels = Vec::with_capacity(frames.len() * first.images.as_slice().len());
    let mut state = Vec::with_capacity(frames.len() * s);
    for (i, f) in frames.iter().enumerate() {
        if f.images.views() != views || f.images.side() != side {
            return Err(PolicyError::shape(
                format!("frames[{i}].images"),
                format!("[{views}, 3, {side}, {side}]"),
                [f.images.views(), 3, f.images.side(), f.images.side()],
            ));
        }
        if f.state.len() != s {
            return Err(PolicyError::shape(
                format!("frames[{i}].state"),
                format!("[{s}]"),
                [f.state.len()],
            ));
        }
        pixels.extend_from_slice(f.images.as_slice());
        let mut row = f.state.to_vec();
        state_norm.normalize(&mut row);
        state.extend(row);
    }
    let b = frames.len();
    let instructions: Vec<&str> = frames.iter().map(|f| f.instruction).collect();
    Ok(Observation {
        images: Tensor::from_data(TensorData::new(pixels, [b, views, 3, side, side]), device),
        state: Tensor::from_data(TensorData::new(state, [b, s]), device),
        language: tokenizer.encode_batch(&instructions, device),
    })
}

/// The expected dimensions the network checks observations against.
#[derive(Debug, Clone, Copy)]
pub(crate) struct ExpectedDims {
    pub views: usize,
    pub image_side: usize,
    pub d_vision: usize,
    pub state_dim: usize,
    pub language_len: usize,
}

impl ExpectedDims {
    fn check_state_language(
        &self,
        b: usize,
        state: &Tensor<2>,
        language: &LanguageTokens,
    ) -> Result<()> {
        if state.dims() != [b, self.state_dim] {
            return Err(PolicyError::shape(
                "observation.state",
                format!("[{b}, {}]", self.state_dim),
                state.dims(),
            ));
        }
        for (what, dims) in [
            ("observation.language.ids", language.ids.dims()),
            ("observation.language.padding", language.padding.dims()),
        ] {
            if dims != [b, self.language_len] {
                return Err(PolicyError::shape(
                    what,
                    format!("[{b}, {}]", self.language_len),
                    dims,
                ));
            }
        }
        Ok(())
    }

    pub fn check_observation(&self, obs: &Observation) -> Result<usize> {
        let [b, v, c, h, w] = obs.images.dims();
        if b == 0 || v != self.views || c != 3 || h != self.image_side || w != self.image_side {
            return Err(PolicyError::shape(
                "observation.images",
                format!(
                    "[batch >= 1, {}, 3, {s}, {s}]",
                    self.views,
                    s = self.image_side
                ),
                obs.images.dims(),
            ));
        }
        self.check_state_language(b, &obs.state, &obs.language)?;
        Ok(b)
    }

    pub fn check_tokens(&self, obs: &TokenObservation) -> Result<usize> {
        let [b, n, d] = obs.vision_tokens.dims();
        if b == 0 || n != self.views * PATCHES_PER_VIEW || d != self.d_vision {
            return Err(PolicyError::shape(
                "observation.vision_tokens",
                format!(
                    "[batch >= 1, {}, {}]",
                    self.views * PATCHES_PER_VIEW,
                    self.d_vision
                ),
                obs.vision_tokens.dims(),
            ));
        }
        self.check_state_language(b, &obs.state, &obs.language)?;
        Ok(b)
    }
}
