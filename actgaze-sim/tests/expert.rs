//! The scripted expert and the insertion physics: clean success rates, jams beyond the capture
//! range, self-centring within it, drops and timeouts.

use actgaze_core::config::SimConfig;
use actgaze_core::{Condition, TaskName};
use actgaze_sim::{
    ACTION_DIM, Episode, Expert, FailureReason, Outcome, Phase, Status, expert_command,
};

fn run_expert(task: TaskName, seed: u64, cfg: &SimConfig) -> Episode {
    let mut ep = Episode::new(task, Condition::Clean, seed, cfg);
    let mut expert = Expert::new(seed, cfg);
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
        // The smoke preset's 60-step limit must leave room for every successful demonstration,
        // recoveries included.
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
        let mut expert = Expert::new(seed, &cfg);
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

/// Drives the expert until the tip hovers aligned above the entry, then shifts the tip to a
/// lateral offset of `offset` metres (in the target frame's x) and descends onto the target.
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
    shift_to(&mut ep, offset, 10);
    descend(&mut ep);
    ep
}

/// `steps` small lateral corrections towards a tip offset of `offset` metres in the target
/// frame's x (several, so that the hose's lag settles there too), with no height or yaw change.
fn shift_to(ep: &mut Episode, offset: f32, steps: usize) {
    let yaw = ep.layout().target_yaw;
    for _ in 0..steps {
        let [ex, ey] = ep.tip_error();
        let (dx, dy) = (offset - ex, -ey);
        let mut a: [f32; ACTION_DIM] = expert_command(ep);
        a[0] = dx * yaw.cos() - dy * yaw.sin();
        a[1] = dx * yaw.sin() + dy * yaw.cos();
        a[2] = 0.0;
        a[3] = 0.0;
        ep.step(&a);
    }
}

/// Ten steps straight down (4 mm each), holding the object.
fn descend(ep: &mut Episode) {
    for _ in 0..10 {
        if ep.done() {
            break;
        }
        ep.step(&[0.0, 0.0, -0.004, 0.0, 0.0]);
    }
}

/// Lifts the held object 3 mm off whatever it rests on.
fn lift(ep: &mut Episode) {
    ep.step(&[0.0, 0.0, 0.003, 0.0, 0.0]);
}

#[test]
fn an_off_centre_touch_is_blocked_and_jams_only_after_jam_touches_touches() {
    let jam_touches = SimConfig::default().jam_touches;
    for task in TaskName::ALL {
        let capture = Episode::new(task, Condition::Clean, 0, &SimConfig::default())
            .layout()
            .capture_xy;
        let mut ep = descend_with_offset(task, 5, 2.0 * capture);
        // The first touch outside the capture range is blocked: the part rests on the top.
        assert_eq!(ep.status(), Status::Running, "{task}");
        assert!(ep.resting(), "{task}");
        assert_eq!(ep.touches(), 1, "{task}");
        let rest = ep.tip().z - ep.layout().entry.z;
        assert!(
            rest.abs() < 1e-4,
            "{task}: rests {rest} m from the entry height"
        );
        // Pushing down while resting is no new touch.
        descend(&mut ep);
        assert_eq!((ep.status(), ep.touches()), (Status::Running, 1), "{task}");
        for n in 2..=jam_touches {
            lift(&mut ep);
            assert!(!ep.resting(), "{task}");
            descend(&mut ep);
            assert_eq!(ep.touches(), n, "{task}");
        }
        assert_eq!(ep.status(), Status::Failed(FailureReason::Jam), "{task}");
        assert_eq!(ep.diagnostics().outcome, Outcome::Jam);
        let contact = ep.diagnostics().closest_contact.expect("it touched");
        assert!(
            (contact.lateral_mm - 2000.0 * capture).abs() < 0.3 * 1000.0 * capture,
            "{task}: contact at {} mm, offset {} mm",
            contact.lateral_mm,
            2000.0 * capture
        );
    }
}

#[test]
fn a_blocked_part_slides_into_the_capture_range_and_one_within_it_self_centres() {
    for task in TaskName::ALL {
        let capture = Episode::new(task, Condition::Clean, 0, &SimConfig::default())
            .layout()
            .capture_xy;
        let mut ep = descend_with_offset(task, 5, 2.0 * capture);
        assert!(ep.resting(), "{task}");
        // Slide on the top towards the axis while pressing down.
        for _ in 0..6 {
            let [ex, ey] = ep.tip_error();
            let yaw = ep.layout().target_yaw;
            let (dx, dy) = (-ex, -ey);
            ep.step(&[
                dx * yaw.cos() - dy * yaw.sin(),
                dx * yaw.sin() + dy * yaw.cos(),
                -0.002,
                0.0,
                0.0,
            ]);
            if ep.engaged() {
                break;
            }
        }
        assert!(ep.engaged(), "{task}: {:?}", ep.tip_error());
        descend(&mut ep);
        assert_eq!(ep.status(), Status::Success, "{task}");

        let centred = descend_with_offset(task, 5, 0.7 * capture);
        assert_eq!(
            centred.status(),
            Status::Success,
            "{task}: offset {} mm",
            700.0 * capture
        );
        assert_eq!(centred.touches(), 0);
    }
}

#[test]
fn a_yaw_error_beyond_the_capture_range_blocks_keyed_parts_until_they_jam() {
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
        // A turn of 1.5 capture ranges, in steps: one is limited to MAX_STEP_YAW.
        let mut turn = 1.5 * capture - ep.yaw_error();
        while turn.abs() > 1e-6 {
            let d = turn.clamp(
                -actgaze_sim::observation::MAX_STEP_YAW,
                actgaze_sim::observation::MAX_STEP_YAW,
            );
            ep.step(&[0.0, 0.0, 0.0, d, 0.0]);
            turn -= d;
        }
        // Re-centre the tip laterally (the turn moved it), keep the yaw error.
        shift_to(&mut ep, 0.0, 3);
        descend(&mut ep);
        assert_eq!((ep.status(), ep.touches()), (Status::Running, 1), "{task}");
        while !ep.done() {
            lift(&mut ep);
            descend(&mut ep);
        }
        assert_eq!(ep.status(), Status::Failed(FailureReason::Jam), "{task}");
        assert_eq!(ep.touches(), cfg.jam_touches, "{task}");
        let yaw = ep.diagnostics().closest_contact.expect("touched").yaw_deg;
        assert!(
            (yaw - 1.5 * capture.to_degrees()).abs() < 0.5,
            "{task}: {yaw} deg"
        );
    }
}

#[test]
fn the_grip_is_binary_and_grasps_on_any_closing_step_within_tolerance() {
    let cfg = SimConfig {
        expert_noise: 0.0,
        ..SimConfig::default()
    };
    let mut ep = Episode::new(TaskName::Straw, Condition::Clean, 2, &cfg);
    // To 10 mm beside the grasp point at its height.
    for _ in 0..40 {
        let d =
            ep.grasp_point() + actgaze_sim::world::Vec3::new(0.010, 0.0, 0.0) - ep.gripper().pos;
        ep.step(&[d.x, d.y, d.z, 0.0, 1.0]);
    }
    // A grip command of 0.49 closes; the first closing step is outside the tolerance.
    ep.step(&[0.0, 0.0, 0.0, 0.0, 0.49]);
    assert!(!ep.holding() && ep.gripper().opening < 1.0);
    // Still closing (wider than the straw): moving within tolerance grasps.
    ep.step(&[-0.008, 0.0, 0.0, 0.0, 0.0]);
    assert!(ep.holding(), "opening {}", ep.gripper().opening);
    // Grip noise below the threshold keeps the grasp; 0.5 and above opens and drops.
    ep.step(&[0.0, 0.0, 0.01, 0.0, 0.45]);
    assert!(ep.holding());
    ep.step(&[0.0, 0.0, 0.0, 0.0, 0.5]);
    assert_eq!(ep.status(), Status::Failed(FailureReason::Dropped));
    assert_eq!(ep.diagnostics().outcome, Outcome::Dropped);

    // Fingers that closed on nothing grasp nothing until they are opened again.
    let mut ep = Episode::new(TaskName::Straw, Condition::Clean, 2, &cfg);
    for _ in 0..40 {
        let d =
            ep.grasp_point() + actgaze_sim::world::Vec3::new(0.015, 0.0, 0.0) - ep.gripper().pos;
        ep.step(&[d.x, d.y, d.z, 0.0, 1.0]);
    }
    for _ in 0..4 {
        ep.step(&[0.0, 0.0, 0.0, 0.0, 0.0]);
    }
    assert!(!ep.holding() && ep.gripper().opening == 0.0);
    assert_eq!(ep.diagnostics().missed_closes, 1);
    ep.step(&[-0.015, 0.0, 0.0, 0.0, 0.0]);
    assert!(!ep.holding(), "closed fingers cannot grasp");
    assert_eq!(ep.diagnostics().outcome, Outcome::MissedGrasp);
    for _ in 0..3 {
        ep.step(&[0.0, 0.0, 0.0, 0.0, 1.0]);
    }
    ep.step(&[0.0, 0.0, 0.0, 0.0, 0.0]);
    assert!(ep.holding(), "re-opened and closed again: grasped");
}

/// Drives the open gripper onto `ep`'s grasp point with its yaw `yaw_off` away from the
/// object's, then closes it.
fn close_at_yaw_offset(ep: &mut Episode, yaw_off: f32) {
    for _ in 0..60 {
        let d = ep.grasp_point() - ep.gripper().pos;
        let dyaw = actgaze_sim::world::wrap_angle(ep.object_yaw() + yaw_off - ep.gripper().yaw);
        ep.step(&[d.x, d.y, d.z, dyaw, 1.0]);
    }
    for _ in 0..4 {
        ep.step(&[0.0, 0.0, 0.0, 0.0, 0.0]);
    }
}

#[test]
fn closing_jaws_square_up_a_flat_sided_part_within_the_grasp_yaw_tolerance() {
    use actgaze_sim::episode::GRASP_YAW_TOLERANCE;
    let cfg = SimConfig {
        expert_noise: 0.0,
        ..SimConfig::default()
    };
    for task in [TaskName::Lego, TaskName::Connector] {
        let tolerance = Episode::new(task, Condition::Clean, 3, &cfg)
            .layout()
            .grasp_yaw_tolerance;
        // The connector keeps the jaws' 23 degrees; LEGO's default is 15
        // (`sim.difficulty.tasks.lego.grasp_yaw_deg`).
        let want = match task {
            TaskName::Lego => 15f32.to_radians(),
            _ => GRASP_YAW_TOLERANCE,
        };
        assert!((tolerance - want).abs() < 1e-6, "{task}: {tolerance} rad");
        // 0.8 of the tolerance off (17 degrees for the connector, beyond a rigid 12-degree
        // rule): held, and squared up to the gripper's yaw modulo half a turn.
        let mut ep = Episode::new(task, Condition::Clean, 3, &cfg);
        let before = ep.object_yaw();
        close_at_yaw_offset(&mut ep, 0.8 * tolerance);
        assert!(ep.holding(), "{task}: 0.8 of the tolerance off is grasped");
        let g = ep.gripper().yaw;
        let off = actgaze_sim::world::wrap_angle(2.0 * (ep.object_yaw() - g)) / 2.0;
        assert!(off.abs() < 1e-4, "{task}: held {off} rad off the jaws");
        assert!(
            (actgaze_sim::world::wrap_angle(ep.object_yaw() - before)).abs() > 0.7 * tolerance,
            "{task}: the part turned"
        );
        // Beyond the tolerance the jaws close on nothing.
        let mut ep = Episode::new(task, Condition::Clean, 3, &cfg);
        close_at_yaw_offset(&mut ep, tolerance + 0.1);
        assert!(!ep.holding(), "{task}: beyond the tolerance");
        assert_eq!(ep.diagnostics().missed_closes, 1, "{task}");
    }
}

#[test]
fn capture_ranges_are_stated_in_wrist_pixels_and_the_paper_level_keeps_millimetres() {
    use actgaze_core::config::Difficulty;
    for task in TaskName::ALL {
        for side in [64, 128] {
            let cfg = SimConfig {
                image_side: side,
                ..SimConfig::default()
            };
            let ep = Episode::new(task, Condition::Clean, 4, &cfg);
            let px = ep.layout().wrist_pixel(side);
            let in_px = ep.layout().capture_xy / px;
            // Hose 2.5 px, the keyed parts 4 px: 5.4-5.6 mm at 64 px; straw 1 px, 2.3 mm (its
            // own `sim.difficulty.tasks.straw.pixels`).
            let want = match task {
                TaskName::Straw => 1.0,
                TaskName::Hose => 2.5,
                TaskName::Lego | TaskName::Connector => 4.0,
            };
            assert!((in_px - want).abs() < 1e-3, "{task} at {side}: {in_px} px");
            if side == 64 {
                let mm = 1e3 * ep.layout().capture_xy;
                let range = if task == TaskName::Straw {
                    2.2..2.4
                } else {
                    5.3..5.8
                };
                assert!(range.contains(&mm), "{task}: {mm} mm");
            }
            let paper = Episode::new(
                task,
                Condition::Clean,
                4,
                &SimConfig {
                    difficulty: Difficulty::Paper,
                    ..cfg.clone()
                },
            );
            // The paper's clearances are about one wrist pixel at 64 px.
            let paper_px = paper.layout().capture_xy / ep.layout().wrist_pixel(64);
            assert!((0.6..1.3).contains(&paper_px), "{task}: {paper_px} px");
        }
    }
}

#[test]
fn a_tasks_own_difficulty_overrides_its_capture_radius_and_grasp_tolerances_only() {
    use actgaze_core::config::{Difficulty, TaskDifficulties, TaskDifficulty};
    let shared = SimConfig::default();
    let Difficulty::WristPixels {
        pixels,
        keyed_pixels,
        tasks,
    } = shared.difficulty
    else {
        panic!("the default is wrist_pixels");
    };
    let cfg = SimConfig {
        difficulty: Difficulty::WristPixels {
            pixels,
            keyed_pixels,
            tasks: TaskDifficulties {
                hose: TaskDifficulty {
                    pixels: Some(1.5),
                    grasp_mm: Some(3.0),
                    grasp_yaw_deg: None,
                },
                connector: TaskDifficulty {
                    pixels: None,
                    grasp_mm: None,
                    grasp_yaw_deg: Some(12.0),
                },
                ..tasks
            },
        },
        ..shared.clone()
    };
    for task in TaskName::ALL {
        let base = Episode::new(task, Condition::Clean, 5, &shared);
        let own = Episode::new(task, Condition::Clean, 5, &cfg);
        let (b, o) = (base.layout(), own.layout());
        let px = o.capture_xy / o.wrist_pixel(64);
        match task {
            TaskName::Hose => {
                assert!((px - 1.5).abs() < 1e-3, "{task}: {px} px");
                assert_eq!(o.grasp_tolerance[..2], [0.003, 0.003]);
                assert!((o.grasp_tolerance[2] - 0.004).abs() < 1e-6);
                assert_eq!(o.grasp_yaw_tolerance, b.grasp_yaw_tolerance);
            }
            TaskName::Connector => {
                assert_eq!(o.capture_xy, b.capture_xy);
                assert_eq!(o.grasp_tolerance, b.grasp_tolerance);
                assert!((o.grasp_yaw_tolerance - 12f32.to_radians()).abs() < 1e-6);
            }
            _ => assert_eq!(o, b, "{task}: not overridden"),
        }
    }
    // The noisy expert still succeeds under the tighter tolerances: it closes within two thirds
    // of the lateral one and half the yaw one.
    for task in [TaskName::Hose, TaskName::Connector] {
        let ok = (0..20)
            .filter(|&seed| run_expert(task, seed, &cfg).status() == Status::Success)
            .count();
        assert!(ok >= 19, "{task}: the expert succeeded {ok}/20");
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

#[test]
fn demonstrations_contain_missed_grasps_and_off_centre_touches_that_recover() {
    let cfg = SimConfig::default();
    for task in TaskName::ALL {
        let runs: Vec<Episode> = (0..100).map(|seed| run_expert(task, seed, &cfg)).collect();
        let regrasped = runs
            .iter()
            .filter(|e| e.status() == Status::Success && e.diagnostics().missed_closes > 0)
            .count();
        let retouched = runs
            .iter()
            .filter(|e| e.status() == Status::Success && e.touches() > 0)
            .count();
        println!("{task}: {regrasped}/100 re-grasped, {retouched}/100 corrected a touch");
        // sim.missed_grasp_demos = 0.3 and sim.off_centre_touch_demos = 0.2.
        assert!((18..=42).contains(&regrasped), "{task}: {regrasped}");
        assert!((10..=32).contains(&retouched), "{task}: {retouched}");
    }
    let none = SimConfig {
        missed_grasp_demos: 0.0,
        off_centre_touch_demos: 0.0,
        ..SimConfig::default()
    };
    let clean = (0..50)
        .map(|seed| run_expert(TaskName::Lego, seed, &none))
        .filter(|e| e.diagnostics().missed_closes > 0 || e.touches() > 0)
        .count();
    assert_eq!(clean, 0);
}
