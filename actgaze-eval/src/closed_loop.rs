//! Closed-loop evaluation: a policy drives the simulator's vectorized environment over seeded
//! episodes. Episodes are defined by their seeds alone, so two policies evaluated on the same
//! seed list meet identical episodes (paired evaluation).

use actgaze_core::config::SimConfig;
use actgaze_core::{Condition, TaskName};
use actgaze_policy::{Frame, Policy};
use actgaze_sim::{ACTION_DIM, EpisodeOutcome, Observation, VecEnv};

use crate::error::{EvalError, Result};

/// The policy's view of the environments' observations (borrowed, nothing copied).
pub fn policy_frames(obs: &[Observation]) -> Vec<Frame<'_>> {
    obs.iter()
        .map(|o| Frame {
            images: &o.images,
            state: &o.state,
            instruction: &o.instruction,
        })
        .collect()
}

/// Runs `policy` on every seed of `seeds` (in groups of `parallel` environments stepped
/// together) and returns one outcome per seed, in seed order.
///
/// # Errors
/// Simulator and policy errors; [`EvalError::Invalid`] for no seeds or `parallel == 0`.
pub fn evaluate(
    policy: &mut Policy,
    task: TaskName,
    condition: Condition,
    seeds: &[u64],
    sim: &SimConfig,
    parallel: usize,
) -> Result<Vec<EpisodeOutcome>> {
    if seeds.is_empty() || parallel == 0 {
        return Err(EvalError::Invalid(
            "closed-loop evaluation needs seeds and parallel > 0".into(),
        ));
    }
    let mut outcomes = Vec::with_capacity(seeds.len());
    for group in seeds.chunks(parallel) {
        let mut env = VecEnv::new(task, condition, group, sim)?;
        let mut obs = env.reset();
        policy.reset();
        while !env.all_done() {
            let frames = policy_frames(&obs);
            let actions = policy.select_action(&frames)?;
            let actions: Vec<[f32; ACTION_DIM]> = actions
                .iter()
                .map(|a| {
                    let mut out = [0.0; ACTION_DIM];
                    for (o, v) in out.iter_mut().zip(a) {
                        *o = *v;
                    }
                    out
                })
                .collect();
            obs = env
                .step(&actions)?
                .into_iter()
                .map(|t| t.observation)
                .collect();
        }
        outcomes.extend(env.outcomes());
    }
    Ok(outcomes)
}
