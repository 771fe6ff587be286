//! The ActGaze VLA policy (burn): a small pi0.5-shaped network and the stateful policy around it.
//!
//! - **Prefix** ([`prefix`]): ViT vision tokens (from `actgaze-vision`), embedded instruction
//!   tokens ([`Tokenizer`]), a state token (MLP on the normalized state), and optional
//!   bidirectional prefix layers. Order `[vision | language | state]`.
//! - **Action expert** ([`expert`]): own weights; action-chunk tokens (with an embedding of the
//!   normalized state added to each, `policy.state_to_actions`) attend, in one softmax, to the
//!   prefix and to each other; the prefix never attends to actions, so the expert's per-layer
//!   prefix keys/values and the state embedding are computed once per chunk ([`PrefixCache`]).
//! - **Flow matching** ([`flow`]) in openpi's convention (t = 1 is noise) with explicit `t` and
//!   `noise` ([`FlowSample`]); [`PolicyNet::loss`], the one loss entry point, returns per-sample
//!   losses and `alpha` (action attention to vision tokens, differentiable), from the images or
//!   from a step of their encoding the caller holds ([`LossInput`]: cached vision tokens, a
//!   prefix, the expert's prefix cache), as Stage II's counterfactual variants do.
//! - **Grounding baselines** ([`grounding`], Table III): their parts of the network and their
//!   own training losses ([`grounding::cot_loss`], [`grounding::implicit_loss`]).
//! - **Sampler** ([`sampler`]): Euler from t = 1 to 0, prefix cached per chunk.
//! - **Policy** ([`Policy`]): action queues, `reset`, `select_action`, normalization with
//!   `actgaze_core::NormStats`; **checkpoints** ([`checkpoint`]): safetensors + JSON, atomic.
//!
//! Architecture invariant: this crate imports `actgaze-vision` and `actgaze-core` only (no gaze,
//! simulator or trainer); training loops, run directories and resume live in `actgaze-train`.
//!
//! ```
//! use actgaze_core::config::{PolicyConfig, VisionConfig};
//! use actgaze_policy::{FlowSample, PolicyNetConfig, Tokenizer, build_observation, Frame};
//! use actgaze_core::{MultiViewImage, Normalizer};
//! use burn::tensor::{Device, Tensor};
//! use rand::SeedableRng;
//!
//! let device = Device::flex();
//! let tokenizer = Tokenizer::fit(&["insert the straw"], 4);
//! let vision = VisionConfig {
//!     d_model: 16, layers: 1, heads: 2, mlp_ratio: 2, ..VisionConfig::default()
//! };
//! let policy = PolicyConfig {
//!     chunk: 4, execute_steps: 2, expert_d_model: 16, expert_layers: 1, expert_heads: 2,
//!     max_language_tokens: 4, inference_steps: 2, ..PolicyConfig::default()
//! };
//! let cfg = PolicyNetConfig::new(vision, policy, 32, 2, 3, 2, tokenizer.vocab_size());
//! let net = cfg.init(&device)?;
//!
//! let image = MultiViewImage::zeros(2, 32)?;
//! let frame = Frame { images: &image, state: &[0.1, 0.2, 0.3], instruction: "insert the straw" };
//! let obs = build_observation(&[frame], &tokenizer, &Normalizer::identity(3), &device)?;
//! let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
//! let flow = FlowSample::draw(Tensor::zeros([1, 4, 2], &device), &cfg.policy, &mut rng)?;
//! let loss = net.loss(&obs, &flow)?;
//! assert_eq!(loss.per_sample.dims(), [1]);
//! assert_eq!(loss.alpha.dims(), [1, 2 * 256]);
//! let chunk = net.sample(&obs, Tensor::zeros([1, 4, 2], &device))?;
//! assert_eq!(chunk.actions.dims(), [1, 4, 2]);
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```

pub mod checkpoint;
pub mod config;
pub mod error;
pub mod expert;
pub mod flow;
pub mod grounding;
pub mod model;
pub mod observation;
pub mod policy;
pub mod prefix;
pub mod sampler;
pub mod tokenizer;

pub use checkpoint::{
    CheckpointContents, CheckpointMeta, load_checkpoint, read_meta, save_checkpoint,
};
pub use config::PolicyNetConfig;
pub use error::{PolicyError, Result};
pub use expert::{ExpertOutput, PrefixCache, ViewChange};
pub use flow::{FlowSample, flow_loss, sample_noise, sample_time};
pub use grounding::{
    BoxPrediction, BoxTargets, CropTargets, GroundingKind, GroundingNetConfig, box_loss, cot_loss,
    crop_pixels, implicit_loss, recon_loss,
};
pub use model::{FlopEstimate, LossInput, LossOutput, PolicyNet};
pub use observation::{Frame, LanguageTokens, Observation, TokenObservation, build_observation};
pub use policy::{ActionQueue, ChunkPrediction, Policy};
pub use prefix::{Prefix, PrefixLayout};
pub use sampler::SampleOutput;
pub use tokenizer::Tokenizer;
