//! LeRobot 0.4.4's ACT policy (Action Chunking Transformer, Zhao et al. 2023) in burn.
//!
//! It reads the directory LeRobot writes for a trained policy, `pretrained_model/`:
//! `config.json` ([`config::ActConfig`]; what this crate does not build is refused with an error
//! naming the key) and `model.safetensors` (the torch state dict, `model.*` keys), and predicts
//! action chunks from camera images and the robot state as LeRobot's `predict_action_chunk`
//! does at inference, with the VAE's prior latent (zeros). The VAE encoder
//! ([`model::ActVaeEncoder`]) runs in the training forward ([`Act::forward_train`]), and
//! [`train`] has LeRobot's loss, the weights as trainable tensors on burn's autodiff backend and
//! its AdamW step.
//!
//! The network: a torchvision ResNet-18 backbone with frozen batch norms per camera, a
//! transformer encoder over a latent token, the state token(s) and the image feature maps
//! (1-D learned and 2-D sinusoidal position embeddings), and a transformer decoder whose
//! `chunk_size` queries cross-attend to the encoder; a linear head gives the actions.
//! Modules are named after LeRobot's (`ActEncoderLayer` ~ `ACTEncoderLayer`, ...).
//!
//! [`explain`] measures the counterfactual relevance of one frame (how much the chunk changes
//! when a camera is removed or a block of a view blurred) beside the policy's own attention
//! ([`ActTrace::image_attention`]).

pub mod config;
pub mod error;
pub mod explain;

pub use config::ActConfig;
pub use error::{ActError, Result};
pub mod backbone;
pub mod model;
pub mod nn;
pub mod normalize;
pub mod policy;
pub mod train;
pub mod transformer;
pub mod weights;

pub use model::{Act, ActTrace, ActTrainOutput, ActVaeEncoder};
pub use policy::ActPolicy;
