//! The stateful policy: action queue, replanning every `execute_steps`, reset, normalization,
//! and save/load.

mod common;

use actgaze_policy::Policy;
use burn::tensor::Device;
use common::*;

#[test]
fn select_action_replans_every_execute_steps_and_reset_clears_the_queue() {
    let device = Device::flex();
    let net = config(0).init(&device).expect("valid config");
    let frames = Frames::random(2, 40);
    let mut policy = Policy::new(&net, config(0), tokenizer(), identity_norm(), 1).expect("fits");
    let mut twin = Policy::new(&net, config(0), tokenizer(), identity_norm(), 1).expect("fits");
    let plan = twin.predict_chunk(&frames.frames()).expect("plans");
    let execute = config(0).policy.execute_steps;
    for step in 0..execute {
        let actions = policy.select_action(&frames.frames()).expect("acts");
        assert_eq!(actions.len(), 2);
        assert_eq!(
            actions[0], plan.actions[0][step],
            "step {step} comes from the first chunk"
        );
        assert_eq!(actions[1], plan.actions[1][step]);
    }
    assert_eq!(
        policy.chunks_planned(),
        2,
        "one chunk per environment so far"
    );
    policy.select_action(&frames.frames()).expect("acts");
    assert_eq!(
        policy.chunks_planned(),
        4,
        "replanned after execute_steps actions"
    );
    let alpha = policy.last_alpha(0).expect("planned");
    assert_eq!(alpha.len(), VIEWS * 256);
    policy.reset();
    policy
        .select_action(&frames.frames()[..1])
        .expect("a new batch size after reset");
    assert_eq!(policy.chunks_planned(), 5);
    assert!(
        policy.select_action(&frames.frames()).is_err(),
        "batch size changed without reset"
    );
}

#[test]
fn an_execute_steps_override_sets_the_replanning_and_is_checked_against_the_chunk() {
    let device = Device::flex();
    let net = config(0).init(&device).expect("valid config");
    let frames = Frames::random(1, 43);
    let mut policy = Policy::new(&net, config(0), tokenizer(), identity_norm(), 1).expect("fits");
    let chunk = config(0).policy.chunk;
    assert_ne!(
        config(0).policy.execute_steps,
        1,
        "the override must change something"
    );
    for bad in [0, chunk + 1] {
        let err = policy.set_execute_steps(bad).expect_err("out of range");
        assert!(
            err.to_string().contains("policy.execute_steps"),
            "{bad}: {err}"
        );
    }
    policy.set_execute_steps(1).expect("in range");
    assert_eq!(policy.config().policy.execute_steps, 1);
    for step in 1..=3 {
        policy.select_action(&frames.frames()).expect("acts");
        assert_eq!(policy.chunks_planned(), step, "a new chunk on every step");
    }
    policy.set_execute_steps(chunk).expect("in range");
    for _ in 0..chunk {
        policy.select_action(&frames.frames()).expect("acts");
    }
    assert_eq!(policy.chunks_planned(), 4, "one chunk for the whole of it");
}

#[test]
fn actions_are_denormalized_with_the_checkpoint_statistics() {
    let device = Device::flex();
    let net = config(0).init(&device).expect("valid config");
    let frames = Frames::random(1, 41);
    let mut plain = Policy::new(&net, config(0), tokenizer(), identity_norm(), 2).expect("fits");
    let mut shifted =
        Policy::new(&net, config(0), tokenizer(), fitted_norm(100.0), 2).expect("fits");
    let a = plain.predict_chunk(&frames.frames()).expect("plans");
    let b = shifted.predict_chunk(&frames.frames()).expect("plans");
    // fitted_norm(100): mean 100, std 1 per action dimension.
    for (x, y) in a.actions[0]
        .iter()
        .flatten()
        .zip(b.actions[0].iter().flatten())
    {
        assert!((y - (x + 100.0)).abs() < 1e-3, "{x} -> {y}");
    }
}

#[test]
fn policy_save_and_load_round_trip() {
    let device = Device::flex();
    let dir = std::env::temp_dir().join(format!("actgaze-policy-stateful-{}", std::process::id()));
    let (weights, meta) = (dir.join("p.safetensors"), dir.join("p.json"));
    let net = config(0).init(&device).expect("valid config");
    let frames = Frames::random(2, 42);
    let mut policy = Policy::new(&net, config(0), tokenizer(), fitted_norm(5.0), 3).expect("fits");
    policy.save(&weights, &meta).expect("saves");
    let mut loaded = Policy::load(&weights, &meta, &device, 3).expect("loads");
    assert_eq!(loaded.norm(), policy.norm());
    assert_eq!(loaded.tokenizer(), policy.tokenizer());
    assert_eq!(
        policy.predict_chunk(&frames.frames()).expect("plans"),
        loaded.predict_chunk(&frames.frames()).expect("plans")
    );
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_policy_wraps_a_network_being_trained_on_an_autodiff_device() {
    let device = Device::flex().autodiff();
    let net = config(0).init(&device).expect("valid config");
    let frames = Frames::random(1, 43);
    let mut policy = Policy::new(&net, config(0), tokenizer(), identity_norm(), 4).expect("fits");
    let plan = policy
        .predict_chunk(&frames.frames())
        .expect("plans on the inference copy");
    assert_eq!(plan.actions[0].len(), CHUNK);
    assert!(plan.actions[0].iter().flatten().all(|a| a.is_finite()));
}

#[test]
fn target_action_spaces_become_deltas_against_the_state_at_execution() {
    use actgaze_core::config::{ABSOLUTE_DIMS, ActionSpace};
    let device = Device::flex();
    let net = config(0).init(&device).expect("valid config");
    let planned = Frames::random(1, 42);
    // The robot moved between the planning step and the next one.
    let mut moved = Frames::random(1, 42);
    for v in &mut moved.states[0] {
        *v += 0.25;
    }
    for space in [
        ActionSpace::Delta,
        ActionSpace::Absolute,
        ActionSpace::Relative,
    ] {
        let mut cfg = config(0);
        cfg.policy.action_space = space;
        let mut policy =
            Policy::new(&net, cfg.clone(), tokenizer(), identity_norm(), 3).expect("fits");
        let mut twin = Policy::new(&net, cfg, tokenizer(), identity_norm(), 3).expect("fits");
        let plan = twin.predict_chunk(&planned.frames()).expect("plans");
        let first = policy.select_action(&planned.frames()).expect("acts");
        let second = policy.select_action(&moved.frames()).expect("acts");
        let (s_plan, s_now) = (&planned.states[0], &moved.states[0]);
        for (k, (got, state)) in [(first, s_plan), (second, s_now)].iter().enumerate() {
            for (d, &v) in got[0].iter().enumerate() {
                let p = plan.actions[0][k][d];
                let expect = match space {
                    _ if d >= ABSOLUTE_DIMS => p,
                    ActionSpace::Delta => p,
                    ActionSpace::Absolute => p - state[d],
                    ActionSpace::Relative => p + s_plan[d] - state[d],
                };
                assert!(
                    (v - expect).abs() < 1e-5,
                    "{space:?} step {k} dim {d}: {v} against {expect}"
                );
            }
        }
    }
}
