//! Training of ActGaze: the Stage I, II and III loops, counterfactual relevance estimation
//! `r_t(S)`, PCGrad, checkpoints, resume, run directories and metric logs.
//!
//! - [`data`]: demonstrations (generated on first use, cached), split by episode, batches with
//!   normalized action chunks.
//! - [`stage_loop`]: the one training loop (resume, progress, metrics, validation, checkpoints,
//!   NaN stop, summary); each training method is a [`stage_loop::Method`] with its own step.
//! - [`recipe`]: which stages a run trains, from which checkpoints, in what order.
//! - [`pretrain`]: perception pretraining of the ViT before Stage I.
//! - [`policy_stage`]: the policy stages' step — Stage I with the `eps_act` stopping rule, the
//!   base continuation, and Stage III.
//! - [`relevance`] (eq. 2, `r_t(S)`), [`stage2`] (eq. 3, the gaze-head distillation, and the
//!   action-only ablation of Stage II).
//! - [`stage3`] (eq. 4): the refinement objective `L_act + lambda_align ||alpha - g_hat||^2`,
//!   its guidance `g_hat` and its PCGrad gradient ([`pcgrad`]).
//! - [`joint`]: the "without staged training" ablation (head and policy trained together).
//! - [`parallel`]: micro-batches of the policy steps, run on OS threads and summed in a fixed
//!   order (the same gradient as the whole batch, whatever the thread count).
//! - [`state`]: resumable state (network, optimizer, RNG, step) in alternating slots.
//! - [`grads`]: whole-model gradient arithmetic (norms, dot products, clipping, combinations).
//!
//! Demonstrations come from the simulator or, with `data.source`, from a LeRobot v3.0 dataset
//! read by `actgaze-lerobot` ([`DataSource`]); the format itself lives there, not here.
//!
//! Architecture invariant: imports policy, gaze, vision, sim, lerobot and core, never eval or
//! xtask; the
//! run-directory layout it writes is defined in `actgaze_core::run` so that eval reads runs
//! without depending on this crate.
//!
//! ```no_run
//! use actgaze_core::{ExperimentConfig, Stage};
//! use actgaze_train::{RunInfo, TrainContext, recipe};
//! use burn::tensor::Device;
//!
//! let cfg = ExperimentConfig::load("configs/smoke.toml".as_ref())?;
//! let info = RunInfo { git_commit: "unknown".into(), backend: "flex".into(), device: "cpu".into(), threads: 2 };
//! let mut ctx = TrainContext::prepare(cfg, "runs/smoke".as_ref(), Device::flex(), &info, false, true)?;
//! let stage1 = recipe::ensure(&mut ctx, Stage::Stage1, false)?;
//! println!("Stage I: {} steps, validation loss {}", stage1.summary().steps, stage1.summary().val_loss);
//! # Ok::<(), actgaze_train::TrainError>(())
//! ```

pub mod context;
pub mod data;
pub mod error;
pub mod grads;
pub mod grounding;
pub mod ids;
pub mod joint;
pub mod metrics;
pub mod parallel;
pub mod pcgrad;
pub mod policy_stage;
pub mod pretrain;
pub mod recipe;
pub mod relevance;
pub mod schedule;
pub mod stage2;
pub mod stage3;
pub mod stage_loop;
pub mod state;
pub mod teacher;
pub mod token_cache;

pub use context::{DataSource, RunInfo, TrainContext, VIEWS};
pub use error::{Result, TrainError};
