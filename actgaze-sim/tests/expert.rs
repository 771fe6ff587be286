//! The scripted expert and the insertion physics: clean success rates, jams beyond the capture
//! range, self-centring within it, drops and timeouts.

use actgaze_core::config::SimConfig;
use actgaze_core::{Condition, TaskName};
use actgaze_sim::{ACTION_DIM, Episode, Expert, FailureReason, Phase, Status, expert_command};

fn run_expert(task: TaskName, seed: u64, cfg: &SimConfig) -> Episode {
    let mut ep = Episode::new(task, Condition::Clean, seed, cfg);
    let mut expert = Expert::new(seed, cfg.expert_noise);
    while !ep.done() {
        let a = expert.act(&ep);
        ep.step(&a.executed);
    }
    ep
}

#[test]
fn the_expert_succeeds_on_at_least_98_percent_of_clean_episodes_of_every_task() {
    let cfg = SimConfig::default();
    for task in TaskName::ALL {
        let runs: Vec<Episode> = (0..200).map(|seed| run_expert(task, seed, &cfg)).collect();
        let ok = runs
            .iter()
            .filter(|e| e.status() == Status::Success)
            .count();
        let longest = runs.iter().map(Episode::steps).max().unwrap_or(0);
        println!("{task}: {ok}/200 clean expert successes, longest episode {longest} steps");
        assert!(ok * 100 >= 98 * runs.len(), "{task}: {ok}/200");
        // The smoke preset's 60-step limit must leave room for every successful demonstration.
        assert!(longest <= 60, "{task}: {longest} steps");
    }
}

#[test]
fn demonstrations_contain_recoveries_from_injected_disturbances() {
    // In some episodes the tip is pushed away while aligning and the expert brings it back.
    let cfg = SimConfig::default();
    let mut recovered = 0;
    for seed in 0..20 {
        let mut ep = Episode::new(TaskName::Lego, Condition::Clean, seed, &cfg);
        let mut expert = Expert::new(seed, cfg.expert_noise);
        let mut worst_after_align = 0.0f32;
        while !ep.done() {
            let a = expert.act(&ep);
            ep.step(&a.executed);
            if ep.phase() == Phase::Align
                || ep.phase() == Phase::Transport && worst_after_align > 0.0
            {
                let [x, y] = ep.tip_error();
                worst_after_align = worst_after_align
                    .max((x * x + y * y).sqrt().min(0.02))
                    .max(1e-9);
            }
        }
        if ep.status() == Status::Success && worst_after_align > 0.004 {
            recovered += 1;
        }
    }
    assert!(
        recovered >= 3,
        "only {recovered} of 20 episodes recovered from a disturbance"
    );
}

/// Drives the expert until the tip hovers aligned above the entry, then descends with a lateral
/// offset of `offset` metres (in the target frame's x).
fn descend_with_offset(task: TaskName, seed: u64, offset: f32) -> Episode {
    let cfg = SimConfig {
        expert_noise: 0.0,
        ..SimConfig::default()
    };
    let mut ep = Episode::new(task, Condition::Clean, seed, &cfg);
    while !(ep.done() || ep.phase() == Phase::Align && ep.tip().z < ep.layout().entry.z + 0.015) {
        ep.step(&expert_command(&ep));
    }
    assert_eq!(
        ep.status(),
        Status::Running,
        "{task}: the expert reached the hover pose"
    );
    let yaw = ep.layout().target_yaw;
    // Several small corrections, so that the hose's lag settles at the offset too.
    for _ in 0..10 {
        let [ex, ey] = ep.tip_error();
        let (dx, dy) = (offset - ex, -ey);
        let world = [
            dx * yaw.cos() - dy * yaw.sin(),
            dx * yaw.sin() + dy * yaw.cos(),
        ];
        let mut a: [f32; ACTION_DIM] = expert_command(&ep);
        a[0] = world[0];
        a[1] = world[1];
        a[2] = 0.0;
        ep.step(&a);
    }
    for _ in 0..10 {
        if ep.done() {
            break;
        }
        ep.step(&[0.0, 0.0, -0.004, 0.0, 0.0]);
    }
    ep
}

#[test]
fn an_offset_insertion_jams_and_one_within_the_capture_range_self_centres() {
    for task in TaskName::ALL {
        let capture = Episode::new(task, Condition::Clean, 0, &SimConfig::default())
            .layout()
            .capture_xy;
        let jammed = descend_with_offset(task, 5, 2.0 * capture);
        assert_eq!(
            jammed.status(),
            Status::Failed(FailureReason::Jam),
            "{task}: offset {} mm",
            2000.0 * capture
        );
        let centred = descend_with_offset(task, 5, 0.7 * capture);
        assert_eq!(
            centred.status(),
            Status::Success,
            "{task}: offset {} mm",
            700.0 * capture
        );
    }
}

#[test]
fn a_yaw_error_beyond_the_capture_range_jams_keyed_parts() {
    let cfg = SimConfig {
        expert_noise: 0.0,
        ..SimConfig::default()
    };
    for task in [TaskName::Lego, TaskName::Connector] {
        let mut ep = Episode::new(task, Condition::Clean, 3, &cfg);
        while !(ep.done() || ep.phase() == Phase::Align && ep.tip().z < ep.layout().entry.z + 0.015)
        {
            ep.step(&expert_command(&ep));
        }
        let capture = ep.layout().capture_yaw;
        ep.step(&[0.0, 0.0, 0.0, 2.0 * capture - ep.yaw_error(), 0.0]);
        // Re-centre the tip laterally (the turn moved it), keep the yaw error.
        for _ in 0..3 {
            let mut a = expert_command(&ep);
            a[2] = 0.0;
            a[3] = 0.0;
            ep.step(&a);
        }
        while !ep.done() {
            ep.step(&[0.0, 0.0, -0.004, 0.0, 0.0]);
        }
        assert_eq!(ep.status(), Status::Failed(FailureReason::Jam), "{task}");
    }
}

#[test]
fn opening_the_gripper_in_mid_air_drops_the_object_and_idling_times_out() {
    let cfg = SimConfig {
        expert_noise: 0.0,
        ..SimConfig::default()
    };
    let mut ep = Episode::new(TaskName::Straw, Condition::Clean, 1, &cfg);
    while !ep.done() && ep.phase() != Phase::Transport {
        ep.step(&expert_command(&ep));
    }
    assert!(ep.holding());
    ep.step(&[0.0, 0.0, 0.0, 0.0, 1.0]);
    assert_eq!(ep.status(), Status::Failed(FailureReason::Dropped));

    let cfg = SimConfig {
        max_steps: 7,
        ..SimConfig::default()
    };
    let mut ep = Episode::new(TaskName::Hose, Condition::Clean, 1, &cfg);
    while !ep.done() {
        ep.step(&[0.0; ACTION_DIM]);
    }
    assert_eq!(
        (ep.status(), ep.steps()),
        (Status::Failed(FailureReason::Timeout), 7)
    );
}

#[test]
fn the_hose_tip_bends_differently_per_episode_and_lags_behind_motion() {
    let cfg = SimConfig {
        expert_noise: 0.0,
        ..SimConfig::default()
    };
    let bends: Vec<f32> = (0..6)
        .map(|seed| {
            let mut ep = Episode::new(TaskName::Hose, Condition::Clean, seed, &cfg);
            while ep.phase() != Phase::Transport {
                ep.step(&expert_command(&ep));
            }
            // Let the lag settle, then measure the tip's offset from the gripper axis.
            for _ in 0..8 {
                ep.step(&[0.0, 0.0, 0.0, 0.0, 0.0]);
            }
            let still = (ep.tip() - ep.gripper().pos).xy().norm();
            ep.step(&[0.02, 0.0, 0.0, 0.0, 0.0]);
            let moving = ep.lag().norm();
            assert!(moving > 0.002, "seed {seed}: lag {moving}");
            still
        })
        .collect();
    assert!(
        bends.iter().all(|&b| (0.001..0.008).contains(&b)),
        "{bends:?}"
    );
    let spread = bends.iter().cloned().fold(f32::MIN, f32::max)
        - bends.iter().cloned().fold(f32::MAX, f32::min);
    assert!(spread > 0.001, "{bends:?}");
}
