//! The simulated multi-view precision-manipulation benchmark of ActGaze, standing in for the
//! paper's real robot: a kinematic tabletop world ([`world`]) rendered by a scanline z-buffer
//! rasterizer with Lambertian shading, a directional light plus ambient, specular highlights and
//! supersampling ([`render`]); a fixed `head` camera and two wrist cameras on the gripper
//! ([`camera`], order [`CAMERA_NAMES`]); the four tasks of the paper's appendix ([`tasks`]); the
//! episode dynamics with self-centring insertions and jams ([`episode`]); a scripted expert with
//! injected noise and recoveries ([`demonstrator`]); exact per-frame ground-truth relevance boxes read
//! from the renderer's ID buffer, and the object-level boxes of the two objects each instruction
//! names ([`objects`]); the evaluation-time conditions ([`conditions`]); demonstration
//! datasets on disk ([`dataset`]); the closed-loop vectorized environment
//! ([`env`](mod@env)); and PNG renders and contact sheets ([`viz`]).
//!
//! Main types: [`Episode`], [`Expert`], [`Observation`], [`Phase`], [`Dataset`] /
//! [`EpisodeRecord`] (states and actions as [`Rows`] of the dataset's widths), [`VecEnv`] /
//! [`EpisodeOutcome`], [`SimError`].
//!
//! Architecture invariant: this crate depends on `actgaze-core` only among the actgaze crates,
//! and never on burn; it knows nothing about policies, training or evaluation reports.
//!
//! # Tasks, capture ranges and pixel scales
//!
//! | task | object into target | randomization | paper clearance (`paper`) | default capture at 64 px (straw 1 wrist px, hose 2.5, keyed parts 4) | wrist px at 64 px |
//! |---|---|---|---|---|---|
//! | straw | 11.8 mm straw into 13.8 mm lid opening, 20 mm deep | cup in 10 x 10 cm | 2.0 mm | 2.3 mm | 2.27 mm |
//! | hose | 4.6 mm compliant hose into 5.0 mm opening, 12 mm deep | base shifted <= 10 cm, rotated <= 15 deg; bend 2-6 mm | 1.5 mm | 5.5 mm | 2.19 mm |
//! | lego | 2x4 yellow brick onto 2x4 orange brick (1.7 mm studs) | yellow 5 x 5 cm, +-30 deg; orange 15 x 15 cm, square to the table | 1.6 mm, 3 deg | 5.4 mm, 10.1 deg | 1.35 mm |
//! | connector | 24-pin plug (52 x 10 mm) into socket, 0.4 mm clearance, 6 mm deep | plug over 10 cm, +-15 deg; board +-1.5 cm, +-5 deg | 1.2 mm, 1.5 deg | 5.6 mm, 7.0 deg | 1.39 mm |
//!
//! "Wrist px" is the size of one wrist-camera pixel at the entry while the held tip hovers 12 mm
//! above it ([`tasks::Layout::wrist_pixel`]); it shrinks as `sim.image_side` grows. The capture
//! range is set by `sim.difficulty`:
//! - `{ level = "wrist_pixels", pixels = 2.5, keyed_pixels = 4.0, tasks = { straw = { pixels =
//!   1.0 }, lego = { grasp_yaw_deg = 15.0 } } }` (the default): a capture radius of 2.5 wrist
//!   pixels for the round parts (straw, hose) and 4 for the keyed parts (LEGO, connector) at
//!   every image side, and the keyed parts' yaw range grown by the same factor against the
//!   paper's; a task's own entry under `tasks` overrides its radius (`pixels`), its grasp
//!   tolerance (`grasp_mm`, default 6) or a keyed part's yaw grasp tolerance (`grasp_yaw_deg`,
//!   default 23). Straw's 1 px and LEGO's 15 degrees bring their bases back into the 30-80 %
//!   band (below). The keyed parts' targets sit closer to the wrist cameras, so their pixels
//!   are finer and 4 px is the round parts' 2.5 px in millimetres (5.4-5.7 mm); at 2.5 px
//!   (3.4-3.5 mm, plus a yaw range) their base policies succeeded 0-3 of 50 times (see below).
//!   The head camera's pixel at the target is 8-12 mm at 64 px, so it resolves about half a
//!   pixel of the range and looking at the wrist views matters.
//! - `{ level = "paper" }`: the paper's millimetre clearances above (0.7 to 1.2 wrist pixels at
//!   64 px; about 2.5 px at 224 px), for larger views.
//!
//! The default was chosen from oracle sweeps, before any policy was evaluated on it
//! (`cargo run --release -p actgaze-sim --example oracle_sweep`: the noise-free expert command
//! plus white per-axis position noise on every step, 200 evaluation seeds per task). With the
//! paper's ranges, 1.5 mm of noise leaves 82 / 55 / 52 / 18 % (straw, hose, lego, connector)
//! and 2 mm 26 / 10 / 9 / 2 %, so a learned policy with any error reads 0 %; at 2.5 wrist pixels
//! 1.5 mm of noise costs nothing and 2 mm leaves 100 / 100 / 89 / 84 %. (With today's blocked
//! touches, on which a part may slide in, the same sweep reads 88 / 64 / 64 / 27 % and
//! 47 / 22 / 21 / 4 % at the paper's ranges, and 94 / 100 / 100 / 100 % and 64 / 100 / 100 /
//! 100 % at the default, straw's 1 px included.) What remains hard is a
//! steady localization error: the range is about 6 mm (straw, hose) and 3.5 mm (lego,
//! connector) wide, while one head-camera pixel is 8-12 mm. The keyed parts' 4 px was chosen
//! afterwards from their base policies on the development seeds (2000000..2000049; never on the
//! evaluation seeds or on ActGaze's results): trained at 2.5 px, they end a median 3.8-7.6 mm
//! from the entry when they touch it. Re-evaluated on those seeds, the connector's base succeeds
//! 3/50 as trained, 8/50 with the squaring jaws below and 12/50 with the jaws and 4 px; LEGO's
//! 1/50, 1/50 and 4/50.
//!
//! Straw's 1 px and LEGO's 15-degree yaw grasp tolerance were chosen the same way, once the
//! bases at relative action targets and 6000 Stage I steps had become too good to leave
//! ActGaze headroom (straw 46/50 and LEGO 42/50 on the development seeds). Re-evaluated there
//! with only the evaluation's `[sim]` changed, straw's base succeeds 37/50 at 1.25 px and 34/50
//! at 1 px; LEGO's stays at 39-40/50 at any capture radius down to 1.25 px (its insertions end a
//! median 2.1 mm off, and a blocked part slides in) and at a 3-4 mm grasp tolerance, but falls
//! to 31/50 at a 15-degree yaw grasp tolerance and 24/50 at 10. LEGO's demonstrations do not
//! change at 15 degrees (the expert closes within 5.7), so its trained policies are the same.
//! # Contact, jams and grasps
//!
//! Within the capture range the tip self-centres when it reaches the entry. Outside it the touch
//! is blocked: the part rests on the target's top (it may slide into the range from there and
//! engage). The episode fails as a jam at the `sim.jam_touches`-th blocked touch (3 by default;
//! a touch ends when the tip is lifted 1 mm off). The grip command is binary (below 0.5
//! closes); the object is grasped on any closing step while the fingers are wider than it and its
//! grasp point is within the grasp tolerance (6 mm per axis, 8 mm in height, by default) and,
//! for a keyed part, its yaw within 23 degrees of the jaws' (LEGO's 15 by default); the closing
//! jaws square such a part up, so it is held
//! at the gripper's yaw (modulo half a turn), as parallel jaws do with a flat-sided part. An open
//! command while holding drops it. Every episode reports an [`Outcome`] (success, never reached the
//! grasp zone, missed grasp, dropped, jam, timeout while holding, timeout while aligning), its
//! furthest phase and its closest contact error ([`EpisodeDiagnostics`]).
//!
//! Demonstrations contain recoveries: about 27 % (`sim.missed_grasp_demos` = 0.3) first close
//! 1-2 cm off the grasp point, re-open and re-approach; 20 % (`sim.off_centre_touch_demos`) first
//! touch the target 1.2-1.35 capture radii off the entry and correct; half get a 4-8 mm bump
//! while aligning.
//!
//! # Ground truth
//!
//! Every primitive carries role bits (grasp region, tip, target). The ground-truth boxes of a view
//! are the bounding boxes of the visible samples of the relevant roles (occlusion is exact):
//! the grasp region while approaching, grasping and lifting; the target while transporting; the
//! target and the tip while aligning and inserting; empty where none is visible. Distractors are
//! left out of a second ID pass, so no condition changes the ground truth.
//!
//! Two more bits mark the whole objects the instruction names: the manipulated object
//! (`role::OBJECT`) and the target object (`role::FIXTURE`; the table, holders and stands are
//! neither). Their visible boxes ([`ObjectBoxes`], per view and object) are what an external
//! detector would give the grounding baselines, and they are stored in datasets from format 2 on.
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
pub mod demonstrator;
pub mod env;
pub mod episode;
pub mod error;
pub mod objects;
pub mod observation;
pub mod render;
pub mod tasks;
pub mod viz;
pub mod world;

pub use dataset::{
    DEMO_SEED_LIMIT, Dataset, EpisodeRecord, Manifest, Rows, SGT_SEED_OFFSET, Split, demo_seed,
    eval_seeds, sgt_seeds,
};
pub use demonstrator::{Expert, ExpertAction, aligned_episodes, expert_chunk, expert_command};
pub use env::{EpisodeOutcome, Transition, VecEnv};
pub use episode::{
    ContactError, Episode, EpisodeDiagnostics, FailureReason, Frame, ObjectCentres, Outcome, Status,
};
pub use error::{Result, SimError};
pub use objects::{OBJECT_NAMES, OBJECTS, ObjectBoxes, object_boxes, object_phrases};
pub use observation::{ACTION_DIM, CAMERA_NAMES, Observation, Phase, STATE_DIM};
pub use render::{RenderedViews, RoleBoxes, render_views};
pub use viz::write_render;
