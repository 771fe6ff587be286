//! The closed-loop vectorized environment: N seeded episodes of one task under one condition,
//! stepped together (in parallel over episodes), with observations in the dataset's layout and
//! per-episode outcomes. The episode of a seed depends only on (task, condition, seed, config), so
//! two policies evaluated on the same seed list meet identical episodes.

use actgaze_core::config::SimConfig;
use actgaze_core::{Condition, TaskName};
use rayon::prelude::*;

use crate::demonstrator::expert_command;
use crate::episode::{Episode, EpisodeDiagnostics, FailureReason, Frame, Status};
use crate::error::{Result, SimError};
use crate::observation::{ACTION_DIM, Observation, image_from_bytes};

/// The outcome of one episode.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct EpisodeOutcome {
    /// The episode seed.
    pub seed: u64,
    /// Whether the insertion or assembly was completed within the step limit.
    pub success: bool,
    /// Why it failed; `None` on success or while still running.
    pub failure: Option<FailureReason>,
    /// Steps taken.
    pub steps: usize,
    /// How it went: the finer outcome, furthest phase, closest contact, touches.
    pub diagnostics: EpisodeDiagnostics,
}

/// One episode's result of a [`VecEnv::step`].
#[derive(Debug, Clone, PartialEq)]
pub struct Transition {
    /// The observation after the step (for a finished episode: its final observation).
    pub observation: Observation,
    /// Whether the episode has ended.
    pub done: bool,
}

/// N seeded episodes stepped together.
#[derive(Debug)]
pub struct VecEnv {
    task: TaskName,
    condition: Condition,
    cfg: SimConfig,
    seeds: Vec<u64>,
    episodes: Vec<Episode>,
    last: Vec<Option<Observation>>,
}

impl VecEnv {
    /// An environment over the episodes `seeds` of `task` under `condition`; call
    /// [`VecEnv::reset`] before stepping.
    ///
    /// # Errors
    /// [`SimError::Core`] for an invalid config, [`SimError::InvalidArgument`] for no seeds.
    pub fn new(
        task: TaskName,
        condition: Condition,
        seeds: &[u64],
        cfg: &SimConfig,
    ) -> Result<Self> {
        cfg.validate()?;
        if seeds.is_empty() {
            return Err(SimError::invalid("seeds", "at least one seed is needed"));
        }
        let mut env = VecEnv {
            task,
            condition,
            cfg: cfg.clone(),
            seeds: seeds.to_vec(),
            episodes: Vec::new(),
            last: Vec::new(),
        };
        env.rebuild();
        Ok(env)
    }

    fn rebuild(&mut self) {
        self.episodes = self
            .seeds
            .iter()
            .map(|&s| Episode::new(self.task, self.condition, s, &self.cfg))
            .collect();
        self.last = vec![None; self.seeds.len()];
    }

    /// Number of episodes.
    pub fn len(&self) -> usize {
        self.episodes.len()
    }

    /// Whether there are no episodes (never: construction needs a seed).
    pub fn is_empty(&self) -> bool {
        self.episodes.is_empty()
    }

    /// The seeds.
    pub fn seeds(&self) -> &[u64] {
        &self.seeds
    }

    /// The episodes (privileged state, for analysis and tests).
    pub fn episodes(&self) -> &[Episode] {
        &self.episodes
    }

    /// Restarts every episode from its seed and returns the first observations.
    pub fn reset(&mut self) -> Vec<Observation> {
        self.rebuild();
        let instruction = self.episodes[0].instruction();
        let side = self.cfg.image_side;
        let obs: Vec<Observation> = self
            .episodes
            .par_iter()
            .map(|e| observation(e.frame(), side, instruction))
            .collect();
        self.last = obs.iter().cloned().map(Some).collect();
        obs
    }

    /// Applies one action per episode (`[dx, dy, dz, dyaw, grip]`; ignored for finished episodes)
    /// and returns the new observations.
    ///
    /// # Errors
    /// [`SimError::InvalidArgument`] when the number of actions differs from the number of
    /// episodes.
    pub fn step(&mut self, actions: &[[f32; ACTION_DIM]]) -> Result<Vec<Transition>> {
        if actions.len() != self.episodes.len() {
            return Err(SimError::invalid(
                "actions",
                format!(
                    "{} actions for {} episodes",
                    actions.len(),
                    self.episodes.len()
                ),
            ));
        }
        let instruction = self.episodes[0].instruction();
        let side = self.cfg.image_side;
        let out: Vec<Transition> = self
            .episodes
            .par_iter_mut()
            .zip(self.last.par_iter_mut())
            .zip(actions.par_iter())
            .map(|((ep, last), a)| {
                let was_done = ep.done();
                ep.step(a);
                let observation = match (was_done, last.as_ref()) {
                    (true, Some(o)) => o.clone(),
                    _ => observation(ep.frame(), side, instruction),
                };
                *last = Some(observation.clone());
                Transition {
                    observation,
                    done: ep.done(),
                }
            })
            .collect();
        Ok(out)
    }

    /// Whether every episode has ended.
    pub fn all_done(&self) -> bool {
        self.episodes.iter().all(Episode::done)
    }

    /// The noise-free scripted expert's action for every episode (an oracle reference policy).
    pub fn expert_actions(&self) -> Vec<[f32; ACTION_DIM]> {
        self.episodes.iter().map(expert_command).collect()
    }

    /// The outcome of every episode so far.
    pub fn outcomes(&self) -> Vec<EpisodeOutcome> {
        self.episodes
            .iter()
            .map(|e| EpisodeOutcome {
                seed: e.seed(),
                success: e.status() == Status::Success,
                failure: match e.status() {
                    Status::Failed(r) => Some(r),
                    _ => None,
                },
                steps: e.steps(),
                diagnostics: e.diagnostics(),
            })
            .collect()
    }
}

fn observation(frame: Frame, side: usize, instruction: &str) -> Observation {
    Observation {
        images: image_from_bytes(&frame.rgb, side)
            .expect("the renderer writes [3, 3, side, side] for a validated side"),
        state: frame.state,
        instruction: instruction.to_string(),
        phase: frame.phase,
        gt_boxes: frame.gt_boxes,
    }
}
