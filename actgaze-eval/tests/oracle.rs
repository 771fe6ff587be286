//! Rung 1 of the learning ladder: the loop a policy acts through loses nothing. The expert's
//! 8-step chunks, normalized with a dataset's statistics and denormalized as the policy's
//! output is, go through the policy's own action queue (`execute_steps` = 2, as the presets)
//! into `VecEnv`, and succeed on at least 98 % of evaluation seeds of every task.

use actgaze_core::config::SimConfig;
use actgaze_core::{Condition, NormKind, TaskName};
use actgaze_policy::ActionQueue;
use actgaze_sim::dataset::{fit_norm_stats, record_episode};
use actgaze_sim::{ACTION_DIM, VecEnv, eval_seeds, expert_chunk};

#[test]
fn the_experts_chunks_through_normalization_and_the_policy_queue_succeed_on_every_task() {
    let cfg = SimConfig {
        image_side: 32,
        ..SimConfig::default()
    };
    let seeds = eval_seeds(1_000_000, 50).expect("evaluation seeds");
    for task in TaskName::ALL {
        let demos: Vec<_> = (0..6).map(|s| record_episode(task, s, &cfg)).collect();
        let norm = fit_norm_stats(&demos, NormKind::ZScore).expect("statistics");
        let mut env = VecEnv::new(task, Condition::Clean, &seeds, &cfg).expect("env");
        env.reset();
        let mut queue = ActionQueue::new(2);
        let mut planned = 0;
        while !env.all_done() {
            let actions = queue
                .next(seeds.len(), |empty| {
                    planned += empty.len();
                    Ok(empty
                        .iter()
                        .map(|&i| {
                            let mut flat: Vec<f32> = expert_chunk(&env.episodes()[i], 8)
                                .into_iter()
                                .flatten()
                                .collect();
                            // What the network is trained to output, and what the policy
                            // turns its output back into.
                            norm.action.normalize(&mut flat);
                            norm.action.denormalize(&mut flat);
                            flat.chunks(ACTION_DIM).map(<[f32]>::to_vec).collect()
                        })
                        .collect())
                })
                .expect("queue");
            let actions: Vec<[f32; ACTION_DIM]> = actions
                .iter()
                .map(|a| std::array::from_fn(|k| a[k]))
                .collect();
            env.step(&actions).expect("step");
        }
        let outcomes = env.outcomes();
        let ok = outcomes.iter().filter(|o| o.success).count();
        let steps: usize = outcomes.iter().map(|o| o.steps).sum();
        println!("{task}: {ok}/{} chunk-oracle successes", seeds.len());
        assert!(ok * 100 >= 98 * seeds.len(), "{task}: {ok}/{}", seeds.len());
        // One plan per two executed steps (the queue really replans every execute_steps).
        assert!(
            planned * 2 >= steps && planned <= steps,
            "{task}: {planned} plans for {steps} steps"
        );
    }
}

#[test]
fn the_queue_keeps_execute_steps_actions_and_refuses_a_changed_environment_count() {
    let mut queue = ActionQueue::new(2);
    let chunk = |v: f32| (0..8).map(|k| vec![v + k as f32]).collect::<Vec<_>>();
    let first = queue
        .next(2, |empty| {
            Ok(empty.iter().map(|&i| chunk(10.0 * i as f32)).collect())
        })
        .expect("plan");
    assert_eq!(first, vec![vec![0.0], vec![10.0]]);
    let second = queue
        .next(2, |_| panic!("no environment needs a plan"))
        .expect("queued");
    assert_eq!(second, vec![vec![1.0], vec![11.0]]);
    queue.clear_env(1);
    let third = queue
        .next(2, |empty| {
            assert_eq!(empty, [0, 1]);
            Ok(empty.iter().map(|_| chunk(100.0)).collect())
        })
        .expect("replanned");
    assert_eq!(third, vec![vec![100.0], vec![100.0]]);
    assert!(queue.next(3, |_| Ok(vec![])).is_err());
    queue.clear();
    assert!(
        queue
            .next(3, |e| Ok(e.iter().map(|_| chunk(0.0)).collect()))
            .is_ok()
    );
}
