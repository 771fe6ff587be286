//! The simulated multi-view precision-manipulation benchmark of ActGaze, standing in for the
//! paper's real robot: a kinematic tabletop world ([`world`]) rendered by a scanline z-buffer
//! rasterizer with Lambertian shading, a directional light plus ambient, specular highlights and
//! supersampling ([`render`]); a fixed `head` camera and two wrist cameras on the gripper
//! ([`camera`], order [`CAMERA_NAMES`]); the four tasks of the paper's appendix ([`tasks`]); the
//! episode dynamics with self-centring insertions and jams ([`episode`]); a scripted expert with
//! injected noise and recoveries ([`expert`]); exact per-frame ground-truth relevance boxes read
//! from the renderer's ID buffer; the evaluation-time conditions ([`conditions`]); demonstration
//! datasets on disk ([`dataset`]); the closed-loop vectorized environment ([`env`]); and PNG
//! renders and contact sheets ([`viz`]).
//!
//! Main types: [`Episode`], [`Expert`], [`Observation`], [`Phase`], [`Dataset`] /
//! [`EpisodeRecord`], [`VecEnv`] / [`EpisodeOutcome`], [`SimError`].
//!
//! Architecture invariant: this crate depends on `actgaze-core` only among the actgaze crates,
//! and never on burn; it knows nothing about policies, training or evaluation reports.
//!
//! # Tasks, capture ranges and pixel scales
//!
//! | task | object into target | randomization | capture range | wrist px at 64 / 224 |
//! |---|---|---|---|---|
//! | straw | 11.8 mm straw into 13.8 mm lid opening, 20 mm deep | cup in 10 x 10 cm | 2.0 mm | 2.3 / 0.65 mm |
//! | hose | 4.6 mm compliant hose into 5.0 mm opening, 12 mm deep | base shifted <= 10 cm, rotated <= 15 deg; bend 2-6 mm | 1.5 mm | 2.2 / 0.63 mm |
//! | lego | 2x4 yellow brick onto 2x4 orange brick (1.7 mm studs) | yellow 5 x 5 cm, +-30 deg; orange 15 x 15 cm, +-15 deg | 1.6 mm, 3 deg | 1.35 / 0.38 mm |
//! | connector | 24-pin plug (52 x 10 mm) into socket, 0.4 mm clearance, 6 mm deep | plug over 10 cm, +-15 deg; board +-1.5 cm, +-5 deg | 1.2 mm, 1.5 deg | 1.4 / 0.40 mm |
//!
//! "Wrist px" is the size of one wrist-camera pixel at the target while the tip hovers 12 mm above
//! it: at the default 64 pixels every capture range is 0.7 to 1.2 wrist pixels, so success needs
//! the tip localized to about one pixel (the head camera's pixel is about 8 mm). Within the
//! capture range the tip self-centres when it reaches the entry; beyond it, or beyond the yaw
//! capture range of the keyed parts, the insertion jams and the episode fails.
//!
//! # Ground truth
//!
//! Every primitive carries role bits (grasp region, tip, target). The ground-truth boxes of a view
//! are the bounding boxes of the visible samples of the relevant roles (occlusion is exact):
//! the grasp region while approaching, grasping and lifting; the target while transporting; the
//! target and the tip while aligning and inserting; empty where none is visible. Distractors are
//! left out of a second ID pass, so no condition changes the ground truth.
//!
//! # Example
//!
//! ```
//! use actgaze_core::config::SimConfig;
//! use actgaze_core::{Condition, TaskName};
//! use actgaze_sim::{VecEnv, eval_seeds, CAMERA_NAMES};
//!
//! let cfg = SimConfig { image_side: 32, ..SimConfig::default() };
//! let seeds = eval_seeds(1_000_000, 2)?;
//! let mut env = VecEnv::new(TaskName::Lego, Condition::Clutter, &seeds, &cfg)?;
//! let obs = env.reset();
//! assert_eq!(obs[0].images.as_slice().len(), CAMERA_NAMES.len() * 3 * 32 * 32);
//! while !env.all_done() {
//!     let actions = env.expert_actions(); // the privileged oracle; a policy goes here
//!     env.step(&actions)?;
//! }
//! assert!(env.outcomes().iter().all(|o| o.success));
//! # Ok::<(), actgaze_sim::SimError>(())
//! ```

pub mod camera;
pub mod conditions;
pub mod dataset;
pub mod env;
pub mod episode;
pub mod error;
pub mod expert;
pub mod observation;
pub mod render;
pub mod tasks;
pub mod viz;
pub mod world;

pub use dataset::{
    DEMO_SEED_LIMIT, Dataset, EpisodeRecord, Manifest, Split, demo_seed, eval_seeds,
};
pub use env::{EpisodeOutcome, Transition, VecEnv};
pub use episode::{Episode, FailureReason, Frame, Status};
pub use error::{Result, SimError};
pub use expert::{Expert, ExpertAction, aligned_episodes, expert_command};
pub use observation::{ACTION_DIM, CAMERA_NAMES, Observation, Phase, STATE_DIM};
pub use render::{RenderedViews, RoleBoxes, render_views};
pub use viz::write_render;
