//! Expert demonstration datasets: generation (deterministic in the seed, parallel over episodes),
//! the in-memory layout, train/validation splits by episode, state/action statistics, and the
//! on-disk format ([`io`]: a JSON manifest plus checksummed safetensors shards).
//!
//! Seeds: demonstration episode `k` of a dataset with seed `s` uses the episode seed
//! [`demo_seed`]`(s, k)`, which always lies below [`DEMO_SEED_LIMIT`] = 1,000,000; evaluation uses
//! seeds from `eval.seed_start` (default 1,000,000) upwards, which [`eval_seeds`] enforces, so no
//! evaluation episode is ever a demonstration.

pub mod io;
mod rows;

use actgaze_core::config::SimConfig;
use actgaze_core::{
    Condition, MultiViewImage, NormKind, NormStats, Normalizer, PixelBox, TaskName,
};
use rayon::prelude::*;

use crate::demonstrator::Expert;
use crate::episode::{Episode, Status};
use crate::error::{Result, SimError};
use crate::objects::ObjectBoxes;
use crate::observation::{
    ACTION_DIM, ACTION_NAMES, Observation, Phase, STATE_DIM, STATE_NAMES, VIEWS, image_from_bytes,
};
use crate::tasks::instruction;

pub use io::{EpisodeEntry, FORMAT_VERSION, Manifest, ShardEntry};
pub use rows::Rows;

/// Every demonstration episode seed lies below this; evaluation seeds start at or above it.
pub const DEMO_SEED_LIMIT: u64 = 1_000_000;

/// The episode seed of candidate `k` of the demonstration dataset with seed `seed`; always below
/// [`DEMO_SEED_LIMIT`], and distinct for distinct `k < DEMO_SEED_LIMIT`.
pub fn demo_seed(seed: u64, k: u64) -> u64 {
    (seed.wrapping_mul(100_003) % DEMO_SEED_LIMIT + k) % DEMO_SEED_LIMIT
}

/// How far above the closed-loop evaluation seeds the held-out S_GT episodes start
/// ([`sgt_seeds`]): more than any evaluation run's episodes, so the two never overlap.
pub const SGT_SEED_OFFSET: u64 = 500_000;

/// The `n` seeds of the held-out expert episodes whose frames S_GT scores, for closed-loop
/// evaluation seeds from `eval_start`: `eval_start + SGT_SEED_OFFSET + i`.
pub fn sgt_seeds(eval_start: u64, n: usize) -> Vec<u64> {
    (0..n as u64)
        .map(|i| eval_start + SGT_SEED_OFFSET + i)
        .collect()
}

/// The `n` evaluation seeds `start, start + 1, ...`.
///
/// # Errors
/// [`SimError::InvalidArgument`] when `start` is below [`DEMO_SEED_LIMIT`] (the seeds would
/// overlap demonstrations).
pub fn eval_seeds(start: u64, n: usize) -> Result<Vec<u64>> {
    if start < DEMO_SEED_LIMIT {
        return Err(SimError::invalid(
            "eval.seed_start",
            format!("{start} is below {DEMO_SEED_LIMIT}, where demonstration seeds live"),
        ));
    }
    Ok((0..n as u64).map(|i| start + i).collect())
}

/// One demonstration episode of `T` steps.
#[derive(Debug, Clone, PartialEq)]
pub struct EpisodeRecord {
    /// The episode seed.
    pub seed: u64,
    /// The instruction this episode follows: its task's for the simulator's demonstrations,
    /// the episode's task string for a LeRobot dataset of several tasks. Usually
    /// [`Dataset::instruction`]; the on-disk manifest records it only where it differs.
    pub instruction: String,
    /// Whether the expert completed the task.
    pub success: bool,
    /// Images `[T, views = 3, 3, side, side]`, bytes (value / 255 is the f32 image).
    pub images: Vec<u8>,
    /// Robot states `[T, state width]`: the simulator's [`STATE_DIM`] (`[x, y, z, yaw,
    /// opening]`), or a foreign dataset's own width ([`Dataset::state_names`]).
    pub states: Rows,
    /// Expert action labels `[T, action width]`: the simulator's [`ACTION_DIM`] (`[dx, dy, dz,
    /// dyaw, grip]`), or a foreign dataset's own width ([`Dataset::action_names`]).
    pub actions: Rows,
    /// Phases `[T]`.
    pub phases: Vec<Phase>,
    /// Ground-truth relevance boxes `[T][views]`, pixel coordinates of each view.
    pub gt_boxes: Vec<[Vec<PixelBox>; VIEWS]>,
    /// Object-level boxes `[T][views][objects]` (the manipulated object, then the target
    /// object); empty for an episode read from a LeRobot dataset that does not carry them (one
    /// not exported by actgaze).
    pub object_boxes: Vec<ObjectBoxes>,
}

impl EpisodeRecord {
    /// Number of steps `T`.
    pub fn len(&self) -> usize {
        self.states.len()
    }

    /// Whether the episode has no steps.
    pub fn is_empty(&self) -> bool {
        self.states.is_empty()
    }

    /// Whether the episode carries object boxes, one per step (false for an episode read from a
    /// LeRobot dataset without them, which the grounding baselines and the writers refuse).
    pub fn has_object_boxes(&self) -> bool {
        self.object_boxes.len() == self.len()
    }

    /// The episode's S_GT frames: `per_episode` steps spread evenly over it (`t = i * len /
    /// take`), each with its relevant-patch mask over the views on `grid` (a patch counts when
    /// the boxes cover [`actgaze_core::sgt::MIN_PATCH_COVERAGE`] of it), the steps with nothing
    /// relevant in any view left out. The one rule the report's S_GT and the teacher's ceiling
    /// share.
    pub fn sgt_frames(
        &self,
        per_episode: usize,
        grid: actgaze_core::PatchGrid,
    ) -> Vec<(usize, Vec<bool>)> {
        use actgaze_core::sgt::{MIN_PATCH_COVERAGE, boxes_to_patch_mask};
        let n = self.len();
        let take = per_episode.min(n);
        (0..take)
            .map(|i| i * n / take)
            .filter_map(|t| {
                let mask: Vec<bool> = self.gt_boxes[t]
                    .iter()
                    .flat_map(|boxes| boxes_to_patch_mask(boxes, grid, MIN_PATCH_COVERAGE))
                    .collect();
                mask.iter().any(|&m| m).then_some((t, mask))
            })
            .collect()
    }

    /// The bytes of frame `t`, `[views, 3, side, side]`.
    ///
    /// # Panics
    /// When `t >= len()`.
    pub fn frame_bytes(&self, t: usize, side: usize) -> &[u8] {
        let n = VIEWS * 3 * side * side;
        &self.images[t * n..(t + 1) * n]
    }

    /// Frame `t` as a [`MultiViewImage`] `[views = 3, 3, side, side]` in [0, 1].
    ///
    /// # Errors
    /// [`SimError::InvalidArgument`] when `t` is out of range; core errors for a bad side.
    pub fn frame_image(&self, t: usize, side: usize) -> Result<MultiViewImage> {
        if t >= self.len() {
            return Err(SimError::invalid(
                "t",
                format!("frame {t} of an episode of {} steps", self.len()),
            ));
        }
        Ok(image_from_bytes(self.frame_bytes(t, side), side)?)
    }

    /// Frame `t` as the [`Observation`] the closed-loop environment would give.
    ///
    /// # Errors
    /// As [`EpisodeRecord::frame_image`]; [`SimError::InvalidArgument`] when the states are not
    /// the simulator's [`STATE_DIM`] wide (a foreign dataset's).
    pub fn observation(&self, t: usize, side: usize, instruction: &str) -> Result<Observation> {
        let images = self.frame_image(t, side)?;
        let state = <[f32; STATE_DIM]>::try_from(&self.states[t]).map_err(|_| {
            SimError::invalid(
                "states",
                format!(
                    "{} wide; the simulator's observation holds {STATE_DIM}",
                    self.states.width()
                ),
            )
        })?;
        Ok(Observation {
            images,
            state,
            instruction: instruction.to_string(),
            phase: self.phases[t],
            gt_boxes: self.gt_boxes[t].clone(),
        })
    }
}

/// A demonstration dataset of one task.
#[derive(Debug, Clone, PartialEq)]
pub struct Dataset {
    /// The task.
    pub task: TaskName,
    /// The dataset's instruction: the task's for the simulator's demonstrations, the first
    /// task (the lowest `task_index`) of a LeRobot dataset. Each episode carries its own
    /// ([`EpisodeRecord::instruction`], which the trainer feeds the policy); for a dataset of
    /// one task they are all this one ([`Dataset::instructions`]).
    pub instruction: String,
    /// The name of each state dimension, so its length is the state width of every episode:
    /// the simulator's [`STATE_NAMES`], or a foreign dataset's.
    pub state_names: Vec<String>,
    /// The name of each action dimension, so its length is the action width of every episode:
    /// the simulator's [`ACTION_NAMES`], or a foreign dataset's.
    pub action_names: Vec<String>,
    /// The dataset seed.
    pub seed: u64,
    /// The simulator settings it was generated with.
    pub sim: SimConfig,
    /// State and action statistics over all frames of all episodes.
    pub norm_stats: NormStats,
    /// The episodes, in seed order.
    pub episodes: Vec<EpisodeRecord>,
    /// Episodes per shard file when written.
    pub episodes_per_shard: usize,
}

/// Episode indices of a train/validation split.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Split {
    /// Training episodes.
    pub train: Vec<usize>,
    /// Validation episodes.
    pub val: Vec<usize>,
}

/// Records one clean expert episode (the demonstrations never see a visual condition):
/// [`record_episode_under`] with [`Condition::Clean`].
pub fn record_episode(task: TaskName, seed: u64, cfg: &SimConfig) -> EpisodeRecord {
    record_episode_under(task, Condition::Clean, seed, cfg)
}

/// Records the expert episode `seed` of `task` rendered under `condition`: the held-out frames
/// that S_GT scores under a visual condition. A condition changes only what the cameras see
/// (its visuals come from their own random stream), so the layout, the expert's actions, the
/// states, the phases and the ground-truth boxes are those of the clean episode of the same
/// seed; only the images differ. Distractors never count as relevant: the boxes come from an
/// ID pass without them ([`crate::render`]). Demonstrations stay clean ([`record_episode`]).
pub fn record_episode_under(
    task: TaskName,
    condition: Condition,
    seed: u64,
    cfg: &SimConfig,
) -> EpisodeRecord {
    let mut ep = Episode::new(task, condition, seed, cfg);
    let mut expert = Expert::new(seed, cfg);
    let mut rec = EpisodeRecord {
        seed,
        instruction: instruction(task).to_string(),
        success: false,
        images: Vec::new(),
        states: Rows::new(STATE_DIM),
        actions: Rows::new(ACTION_DIM),
        phases: Vec::new(),
        gt_boxes: Vec::new(),
        object_boxes: Vec::new(),
    };
    while !ep.done() {
        let frame = ep.frame();
        let action = expert.act(&ep);
        rec.images.extend_from_slice(&frame.rgb);
        rec.states.push(&frame.state);
        rec.actions.push(&action.label);
        rec.phases.push(frame.phase);
        rec.gt_boxes.push(frame.gt_boxes);
        rec.object_boxes.push(frame.object_boxes);
        ep.step(&action.executed);
    }
    rec.success = ep.status() == Status::Success;
    rec
}

/// Fits the state and action normalizers of `kind` over every frame of `episodes`, at the
/// episodes' state and action widths (the first episode's; every other must have the same).
///
/// # Errors
/// [`SimError::InvalidArgument`] for episodes of different widths; core errors for no frames
/// or non-finite values.
pub fn fit_norm_stats<'a>(
    episodes: impl IntoIterator<Item = &'a EpisodeRecord>,
    kind: NormKind,
) -> Result<NormStats> {
    let (mut s, mut a): (Vec<&[f32]>, Vec<&[f32]>) = (Vec::new(), Vec::new());
    let mut widths = None;
    for (i, e) in episodes.into_iter().enumerate() {
        let w = (e.states.width(), e.actions.width());
        let first = *widths.get_or_insert(w);
        if first != w {
            return Err(SimError::invalid(
                "episodes",
                format!(
                    "episode {i} has states {} and actions {} wide, the first episode {} and {}",
                    w.0, w.1, first.0, first.1
                ),
            ));
        }
        s.extend(e.states.iter());
        a.extend(e.actions.iter());
    }
    // No episodes: no frames, which the fit refuses.
    let (ws, wa) = widths.unwrap_or((STATE_DIM, ACTION_DIM));
    Ok(NormStats {
        state: Normalizer::fit(kind, &s, ws)?,
        action: Normalizer::fit(kind, &a, wa)?,
    })
}

impl Dataset {
    /// Generates `episodes` successful clean expert demonstrations of `task`, in parallel over
    /// episodes and deterministic in `seed` (independent of the thread count). Candidates whose
    /// expert run fails are replaced by the next seeds.
    ///
    /// # Errors
    /// [`SimError::Core`] for an invalid config, [`SimError::InvalidArgument`] for zero episodes,
    /// [`SimError::ExpertFailed`] when more candidates fail than `episodes + 10`.
    pub fn generate(
        task: TaskName,
        episodes: usize,
        seed: u64,
        cfg: &SimConfig,
        norm: NormKind,
    ) -> Result<Dataset> {
        cfg.validate()?;
        if episodes == 0 {
            return Err(SimError::invalid("episodes", "must be > 0"));
        }
        let mut kept: Vec<EpisodeRecord> = Vec::with_capacity(episodes);
        let mut next = 0u64;
        let mut failed = 0usize;
        while kept.len() < episodes {
            let want = episodes - kept.len();
            let batch: Vec<EpisodeRecord> = (next..next + want as u64)
                .into_par_iter()
                .map(|k| record_episode(task, demo_seed(seed, k), cfg))
                .collect();
            next += want as u64;
            for rec in batch {
                if rec.success {
                    kept.push(rec);
                } else {
                    failed += 1;
                }
            }
            if failed > episodes + 10 {
                return Err(SimError::ExpertFailed {
                    task,
                    failed,
                    tried: next as usize,
                    seed,
                });
            }
        }
        let norm_stats = fit_norm_stats(&kept, norm)?;
        Ok(Dataset {
            task,
            instruction: instruction(task).to_string(),
            state_names: STATE_NAMES.map(String::from).to_vec(),
            action_names: ACTION_NAMES.map(String::from).to_vec(),
            seed,
            sim: cfg.clone(),
            norm_stats,
            episodes: kept,
            episodes_per_shard: 10,
        })
    }

    /// Image side in pixels.
    pub fn image_side(&self) -> usize {
        self.sim.image_side
    }

    /// Frames per second of the recordings (the control frequency).
    pub fn fps(&self) -> f32 {
        self.sim.control_hz
    }

    /// Values per state: the length of [`Dataset::state_names`].
    pub fn state_dim(&self) -> usize {
        self.state_names.len()
    }

    /// Values per action: the length of [`Dataset::action_names`].
    pub fn action_dim(&self) -> usize {
        self.action_names.len()
    }

    /// Whether states and actions have the simulator's widths ([`STATE_DIM`], [`ACTION_DIM`]),
    /// so the simulator's action transforms (`policy.action_space`: targets from its `[x, y,
    /// z, yaw]` state and `[dx, dy, dz, dyaw]` deltas) apply to them.
    pub fn has_sim_widths(&self) -> bool {
        self.state_dim() == STATE_DIM && self.action_dim() == ACTION_DIM
    }

    /// Every distinct instruction: the dataset's first, then the episodes' others in the order
    /// they first appear.
    pub fn instructions(&self) -> Vec<&str> {
        let mut out = vec![self.instruction.as_str()];
        for e in &self.episodes {
            if !out.contains(&e.instruction.as_str()) {
                out.push(&e.instruction);
            }
        }
        out
    }

    /// Total number of frames.
    pub fn frames(&self) -> usize {
        self.episodes.iter().map(EpisodeRecord::len).sum()
    }

    /// Splits the episodes by episode: the last `round(n * val_fraction)` episodes (at least one,
    /// and at least one left for training when there are two or more) are validation.
    pub fn split(&self, val_fraction: f32) -> Split {
        let n = self.episodes.len();
        let val = if n < 2 {
            0
        } else {
            ((n as f32 * val_fraction).round() as usize).clamp(1, n - 1)
        };
        Split {
            train: (0..n - val).collect(),
            val: (n - val..n).collect(),
        }
    }
}
