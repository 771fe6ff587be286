//! Rendering and ground truth: determinism, boxes inside the image, the phase change from the
//! grasp region to the target, wrist views that see the tip and the target, and conditions that
//! change the images but never the ground truth.

use actgaze_core::config::SimConfig;
use actgaze_core::{Condition, PixelBox, TaskName};
use actgaze_sim::viz::expert_frames;
use actgaze_sim::world::Pt3;
use actgaze_sim::{Episode, Phase, VecEnv};

fn contains(b: &PixelBox, (x, y): (f32, f32), margin: f32) -> bool {
    b.x0 - margin <= x && x <= b.x1 + margin && b.y0 - margin <= y && y <= b.y1 + margin
}

#[test]
fn the_same_seed_gives_bit_identical_frames() {
    let cfg = SimConfig::default();
    for task in TaskName::ALL {
        let (a, _) = expert_frames(task, Condition::Glare, 11, &cfg);
        let (b, _) = expert_frames(task, Condition::Glare, 11, &cfg);
        assert_eq!(a, b, "{task}");
        let (c, _) = expert_frames(task, Condition::Glare, 12, &cfg);
        assert_ne!(
            a[0].rgb, c[0].rgb,
            "{task}: another seed is another episode"
        );
    }
}

#[test]
fn ground_truth_boxes_lie_inside_the_image_and_move_from_the_grasp_region_to_the_target() {
    let cfg = SimConfig::default();
    let side = cfg.image_side as f32;
    for task in TaskName::ALL {
        for seed in 0..3 {
            let (frames, ep) = expert_frames(task, Condition::Clean, seed, &cfg);
            for f in &frames {
                for boxes in &f.gt_boxes {
                    for b in boxes {
                        assert!(
                            b.x0 >= 0.0
                                && b.y0 >= 0.0
                                && b.x1 <= side
                                && b.y1 <= side
                                && b.area() > 0.0,
                            "{task}: {b:?}"
                        );
                    }
                }
            }
            // The head view at the last lifting frame boxes the grasp region (around the object's
            // start); at the first transport frame it boxes the target.
            let head = actgaze_sim::camera::head_camera();
            let lift = frames
                .iter()
                .rposition(|f| f.phase == Phase::Lift)
                .expect("a lift phase");
            let transport = lift + 1;
            assert_eq!(frames[transport].phase, Phase::Transport, "{task}");
            let start = head
                .project(&Pt3::from(ep.layout().object_start), cfg.image_side)
                .expect("in view");
            let entry = head
                .project(&Pt3::from(ep.layout().entry), cfg.image_side)
                .expect("in view");
            let before = &frames[lift].gt_boxes[0];
            let after = &frames[transport].gt_boxes[0];
            assert_eq!(after.len(), 1, "{task} seed {seed}");
            if task == TaskName::Hose && before.is_empty() {
                // The 4.6 mm hose is thinner than a head-view pixel and hides behind the fingers.
                continue;
            }
            assert_eq!(before.len(), 1, "{task} seed {seed}");
            let dist = |b: &PixelBox, (x, y): (f32, f32)| {
                ((b.x0 + b.x1) * 0.5 - x).hypot((b.y0 + b.y1) * 0.5 - y)
            };
            assert!(
                dist(&before[0], start) < dist(&before[0], entry)
                    && !contains(&before[0], entry, 0.0),
                "{task}: {before:?}"
            );
            assert!(
                contains(&after[0], entry, 1.0) && !contains(&after[0], start, 0.0),
                "{task}: {after:?}"
            );
        }
    }
}

#[test]
fn while_aligning_the_wrist_views_see_the_tip_and_the_target() {
    let cfg = SimConfig::default();
    for task in TaskName::ALL {
        let (frames, _) = expert_frames(task, Condition::Clean, 2, &cfg);
        let align: Vec<_> = frames.iter().filter(|f| f.phase == Phase::Align).collect();
        assert!(!align.is_empty(), "{task}");
        let seen = align
            .iter()
            .filter(|f| (1..3).all(|v| f.roles[v].target.is_some() && f.roles[v].tip.is_some()))
            .count();
        assert!(
            seen * 2 >= align.len(),
            "{task}: both wrist views see tip and target in {seen} of {} align frames",
            align.len()
        );
    }
}

#[test]
fn every_condition_changes_the_images_but_not_the_ground_truth() {
    let cfg = SimConfig::default();
    for task in TaskName::ALL {
        let (clean, _) = expert_frames(task, Condition::Clean, 4, &cfg);
        for condition in [Condition::Clutter, Condition::Lighting, Condition::Glare] {
            let (other, _) = expert_frames(task, condition, 4, &cfg);
            assert_eq!(clean.len(), other.len(), "{task} {condition}: same episode");
            let changed = clean
                .iter()
                .zip(&other)
                .filter(|(a, b)| a.rgb != b.rgb)
                .count();
            assert!(
                changed * 2 > clean.len(),
                "{task} {condition}: only {changed} frames changed"
            );
            for (a, b) in clean.iter().zip(&other) {
                assert_eq!(
                    (a.phase, a.state, &a.gt_boxes),
                    (b.phase, b.state, &b.gt_boxes),
                    "{task} {condition}"
                );
            }
        }
    }
}

#[test]
fn any_multiple_of_16_renders_and_other_sides_are_rejected() {
    for side in [32, 224] {
        let cfg = SimConfig {
            image_side: side,
            ..SimConfig::default()
        };
        let views = Episode::new(TaskName::Lego, Condition::Clean, 0, &cfg).render();
        assert_eq!(views.rgb.len(), 3 * 3 * side * side);
        assert!(views.rgb.iter().any(|&v| v > 0));
    }
    let bad = SimConfig {
        image_side: 60,
        ..SimConfig::default()
    };
    let err = VecEnv::new(TaskName::Lego, Condition::Clean, &[0], &bad)
        .expect_err("60 is not a multiple of 16");
    assert!(err.to_string().contains("sim.image_side"), "{err}");
}
