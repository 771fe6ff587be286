//! The closed-loop vectorized environment.

use actgaze_core::config::SimConfig;
use actgaze_core::{Condition, TaskName};
use actgaze_sim::{ACTION_DIM, FailureReason, VecEnv, eval_seeds};

fn rollout(env: &mut VecEnv) -> Vec<Vec<f32>> {
    let mut trace = Vec::new();
    let obs = env.reset();
    trace.extend(obs.iter().map(|o| o.images.as_slice().to_vec()));
    while !env.all_done() {
        let actions = env.expert_actions();
        for t in env.step(&actions).expect("one action per episode") {
            trace.push(
                t.observation
                    .images
                    .as_slice()
                    .iter()
                    .step_by(97)
                    .copied()
                    .collect(),
            );
        }
    }
    trace
}

#[test]
fn the_oracle_expert_succeeds_in_closed_loop_and_equal_seeds_give_equal_episodes() {
    let cfg = SimConfig::default();
    let seeds = eval_seeds(1_000_000, 4).expect("valid");
    for task in TaskName::ALL {
        let mut a = VecEnv::new(task, Condition::Clutter, &seeds, &cfg).expect("valid");
        let mut b = VecEnv::new(task, Condition::Clutter, &seeds, &cfg).expect("valid");
        assert_eq!(rollout(&mut a), rollout(&mut b), "{task}");
        for o in a.outcomes() {
            assert!(
                o.success && o.failure.is_none() && o.steps > 10,
                "{task}: {o:?}"
            );
        }
    }
}

#[test]
fn observations_have_the_dataset_layout_and_failures_are_reported() {
    let cfg = SimConfig {
        max_steps: 5,
        ..SimConfig::default()
    };
    let mut env = VecEnv::new(
        TaskName::Straw,
        Condition::Clean,
        &[1_000_000, 1_000_001],
        &cfg,
    )
    .expect("valid");
    let obs = env.reset();
    assert_eq!(obs.len(), 2);
    assert_eq!(obs[0].images.views(), 3);
    assert_eq!(obs[0].images.side(), 64);
    assert!(
        obs[0]
            .images
            .as_slice()
            .iter()
            .all(|v| (v * 255.0 - (v * 255.0).round()).abs() < 1e-3)
    );
    assert_eq!(
        obs[0].instruction,
        "insert the straw into the opening of the cup lid"
    );
    assert!(
        env.step(&[[0.0; ACTION_DIM]]).is_err(),
        "one action per episode"
    );
    while !env.all_done() {
        env.step(&[[0.0; ACTION_DIM]; 2]).expect("valid");
    }
    for o in env.outcomes() {
        assert_eq!(
            (o.success, o.failure, o.steps),
            (false, Some(FailureReason::Timeout), 5)
        );
    }
    // Reset restarts the same episodes.
    assert_eq!(env.reset(), obs);
}

#[test]
fn the_experts_chunks_executed_open_loop_in_part_succeed_on_every_task() {
    // The expert's 8-step chunk, of which the first 2 actions are executed before replanning
    // (the presets' execute_steps), through VecEnv: the loop itself loses nothing. The same
    // oracle through the policy's normalization and action queue is tested in actgaze-eval.
    let cfg = actgaze_core::config::SimConfig {
        image_side: 32,
        ..actgaze_core::config::SimConfig::default()
    };
    for task in actgaze_core::TaskName::ALL {
        let seeds = eval_seeds(1_000_000, 50).expect("eval seeds");
        let mut env = VecEnv::new(task, actgaze_core::Condition::Clean, &seeds, &cfg).expect("env");
        env.reset();
        let mut queues: Vec<std::collections::VecDeque<[f32; ACTION_DIM]>> =
            vec![Default::default(); seeds.len()];
        while !env.all_done() {
            let actions: Vec<[f32; ACTION_DIM]> = env
                .episodes()
                .iter()
                .zip(queues.iter_mut())
                .map(|(ep, q)| {
                    if q.is_empty() {
                        q.extend(actgaze_sim::expert_chunk(ep, 8).into_iter().take(2));
                    }
                    q.pop_front().expect("refilled")
                })
                .collect();
            env.step(&actions).expect("step");
        }
        let ok = env.outcomes().iter().filter(|o| o.success).count();
        assert!(ok * 100 >= 98 * seeds.len(), "{task}: {ok}/50");
    }
}
