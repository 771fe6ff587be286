//! The gaze head `G_phi` of ActGaze and everything computed from its logits: an MLP over the
//! frozen policy's (detached) vision tokens, a context vector and a learned view embedding gives
//! one logit per patch ([`GazeHead`], [`GazeHeadConfig`]); their softmax jointly over all views
//! and patches is the gaze map `g_hat` ([`gaze_map`], missing views at zero mass); the candidate
//! score of a sampled 2x2 block is the log-sum-exp of its logits and `q_hat_{t,v}` the softmax over
//! the K sampled blocks of a view ([`SampledCandidates`], [`candidate_scores`]); the Stage II loss
//! `L_gaze = - sum_v w_v sum_k q_{v,k} log q_hat_{v,k}` plus the camera-mass term
//! ([`GazeLoss`], [`GazeTargets`]); the Stage III alignment term `||alpha - g_hat||^2`
//! ([`alignment_loss`]) with the joint renormalization over valid patches ([`normalize_joint`]);
//! token modulation for the "without counterfactual supervision" ablation ([`modulate_tokens`]);
//! and checkpoints ([`save_gaze_head`], [`load_gaze_head`]). Errors are [`GazeError`].
//!
//! Layouts follow the workspace: vision tokens `[batch, views * 256, d_model]` and maps
//! `[batch, views * 256]`, view-major (index `v * 256 + row * 16 + col`); validity masks
//! `[batch, views]`. The pure-Rust functions of `actgaze_core::relevance_norm` are the reference the
//! tensor code here is tested against.
//!
//! Architecture invariant: this crate imports only `actgaze-core` and burn. It reads vision
//! tokens and the context as tensors and knows nothing of the policy or the vision encoder.
//!
//! ```
//! use actgaze_core::CandidateSet;
//! use actgaze_gaze::{
//!     GazeHeadConfig, GazeInput, GazeLossConfig, GazeLossInput, GazeTargets, SampledCandidates,
//! };
//! use burn::tensor::{Device, Distribution, Tensor};
//!
//! let device = Device::flex();
//! let head = GazeHeadConfig::new(16, 8, 2).with_hidden(32).init(&device)?; // d_model, context, views
//! let tokens = Tensor::<3>::random([1, 2 * 256, 16], Distribution::Normal(0.0, 1.0), &device);
//! let context = Tensor::<2>::zeros([1, 8], &device);
//! let out = head.forward(GazeInput::new(tokens, context))?;
//! assert_eq!(out.g_hat.dims(), [1, 512]); // sums to 1 over both views
//!
//! // K = 2 sampled 2x2 blocks per view, their targets q and the camera weights w.
//! let set = CandidateSet::new(2, 2)?;
//! let sampled = SampledCandidates::new(&set, &[vec![vec![5, 40], vec![0, 63]]])?;
//! let targets = GazeTargets::new(1, 2, 2, vec![0.75, 0.25, 0.5, 0.5], vec![0.9, 0.1])?;
//! let loss = GazeLossConfig::new().init()?;
//! let l = loss.forward(GazeLossInput::new(out.logits, &sampled, &targets)?)?;
//! let value = l.loss.into_scalar::<f32>();
//! assert!(value > 0.0 && value.is_finite());
//! # Ok::<(), actgaze_gaze::GazeError>(())
//! ```

pub mod align;
pub mod candidates;
pub mod checkpoint;
pub mod error;
pub mod head;
pub mod loss;
pub mod map;
pub mod modulate;

pub use align::alignment_loss;
pub use candidates::{SampledCandidates, candidate_distribution, candidate_scores};
pub use checkpoint::{GazeCheckpointMeta, load_gaze_head, read_gaze_meta, save_gaze_head};
pub use error::{GazeError, Result};
pub use head::{GazeHead, GazeHeadConfig, GazeInput, GazeOutput};
pub use loss::{GazeLoss, GazeLossConfig, GazeLossInput, GazeLossOutput, GazeTargets};
pub use map::{gaze_map, normalize_joint, patch_validity, view_mass};
pub use modulate::modulate_tokens;
