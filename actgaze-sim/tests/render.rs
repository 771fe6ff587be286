//! Rendering and ground truth: determinism, boxes inside the image, the phase change from the
//! grasp region to the target, wrist views that see the tip and the target, conditions that
//! change the images but never the ground truth, object boxes that contain their relevance
//! regions, and role bits that never change a pixel.

use actgaze_core::config::{SceneConfig, SimConfig};
use actgaze_core::{Condition, PixelBox, TaskName};
use actgaze_sim::render::render_views;
use actgaze_sim::viz::expert_frames;
use actgaze_sim::world::Pt3;
use actgaze_sim::world::{role, rot_z};
use actgaze_sim::{Episode, OBJECTS, Phase, VecEnv};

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

fn scened() -> SimConfig {
    SimConfig {
        scene: SceneConfig {
            distractors: 4,
            textured: true,
        },
        ..SimConfig::default()
    }
}

#[test]
fn every_condition_changes_the_images_but_not_the_ground_truth() {
    for cfg in [SimConfig::default(), scened()] {
        conditions_keep_the_ground_truth(&cfg);
    }
}

fn conditions_keep_the_ground_truth(cfg: &SimConfig) {
    let cfg = cfg.clone();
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
                    (a.phase, a.state, &a.gt_boxes, a.object_boxes),
                    (b.phase, b.state, &b.gt_boxes, b.object_boxes),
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

fn contains_box(outer: &PixelBox, inner: &PixelBox) -> bool {
    outer.x0 <= inner.x0 && outer.y0 <= inner.y0 && inner.x1 <= outer.x1 && inner.y1 <= outer.y1
}

#[test]
fn object_boxes_contain_their_relevance_regions_and_both_objects_are_in_the_first_head_view() {
    let cfg = SimConfig::default();
    let side = cfg.image_side as f32;
    for task in TaskName::ALL {
        for seed in 0..3 {
            let (frames, ep) = expert_frames(task, Condition::Clean, seed, &cfg);
            let mut larger = 0;
            for (t, f) in frames.iter().enumerate() {
                for (v, r) in f.roles.iter().enumerate() {
                    assert_eq!(f.object_boxes[v], [r.object, r.fixture], "{task} {t} {v}");
                    for b in f.object_boxes[v].iter().flatten() {
                        assert!(
                            b.x0 >= 0.0 && b.y0 >= 0.0 && b.x1 <= side && b.y1 <= side,
                            "{task}: {b:?}"
                        );
                    }
                    for part in [r.grasp, r.tip].into_iter().flatten() {
                        let o = r.object.expect("a visible part makes its object visible");
                        assert!(contains_box(&o, &part), "{task} seed {seed} t {t} view {v}");
                        larger += usize::from(o.area() > part.area());
                    }
                    if let Some(target) = r.target {
                        let fx = r
                            .fixture
                            .expect("a visible target makes its fixture visible");
                        assert!(
                            contains_box(&fx, &target),
                            "{task} seed {seed} t {t} view {v}"
                        );
                    }
                }
            }
            assert!(larger > 0, "{task}: the object box is more than its parts");
            // At the first frame the head camera sees both objects, around the object's grasp
            // point and the target's entry.
            let head = actgaze_sim::camera::head_camera();
            let [object, target] = frames[0].object_boxes[0];
            let (object, target) = (
                object.expect("the object is in the first head view"),
                target.expect("the target is in the first head view"),
            );
            let l = ep.layout();
            let grasp = l.object_start + rot_z(l.grasp_offset, l.object_yaw);
            let start = head
                .project(&Pt3::from(grasp), cfg.image_side)
                .expect("in view");
            let entry = head
                .project(&Pt3::from(l.entry), cfg.image_side)
                .expect("in view");
            assert!(
                contains(&object, start, 1.0),
                "{task}: {object:?} {start:?}"
            );
            assert!(
                contains(&target, entry, 1.0),
                "{task}: {target:?} {entry:?}"
            );
            assert!(!contains(&object, entry, 0.0), "{task}: {object:?}");
            assert_eq!(OBJECTS, frames[0].object_boxes[0].len());
        }
    }
}

#[test]
fn role_bits_never_change_a_pixel() {
    let cfg = SimConfig::default();
    for task in TaskName::ALL {
        let (_, mut ep) = expert_frames(task, Condition::Clutter, 5, &cfg);
        // The final frame (object on the target) and the first one of a fresh episode.
        for _ in 0..2 {
            let scene = ep.scene();
            assert!(
                scene.primitives.iter().any(|p| p.role & role::OBJECT != 0)
                    && scene.primitives.iter().any(|p| p.role & role::FIXTURE != 0),
                "{task}: both objects are tagged"
            );
            let mut bare = scene.clone();
            for p in &mut bare.primitives {
                p.role = role::NONE;
            }
            let cams = ep.cameras();
            let tagged = render_views(&scene, &cams, cfg.image_side, cfg.supersample);
            let untagged = render_views(&bare, &cams, cfg.image_side, cfg.supersample);
            assert!(
                tagged.rgb == untagged.rgb,
                "{task}: role bits changed pixels"
            );
            assert!(
                untagged
                    .roles
                    .iter()
                    .all(|r| r.object.is_none() && r.fixture.is_none())
            );
            ep = Episode::new(task, Condition::Clutter, 5, &cfg);
        }
    }
}

#[test]
fn scene_distractors_stand_in_every_condition_and_the_texture_changes_only_pixels() {
    let cfg = scened();
    let flat = SimConfig {
        scene: SceneConfig {
            textured: false,
            ..cfg.scene
        },
        ..cfg.clone()
    };
    let bare = SimConfig::default();
    for task in TaskName::ALL {
        let mut counts = Vec::new();
        for seed in 0..12 {
            let clean = Episode::new(task, Condition::Clean, seed, &cfg);
            let clutter = Episode::new(task, Condition::Clutter, seed, &cfg);
            let scenery = Episode::new(task, Condition::Clean, seed, &bare).object_centres();
            let (c, k) = (clean.object_centres(), clutter.object_centres());
            // The scene's distractors come after the scenery, the same under every condition;
            // clutter adds its own after them.
            let n = c.others.len() - scenery.others.len();
            assert!(n <= cfg.scene.distractors, "{task} seed {seed}: {n}");
            assert_eq!(
                k.others[..c.others.len()],
                c.others[..],
                "{task} seed {seed}"
            );
            assert!(
                k.others.len() > c.others.len(),
                "{task} seed {seed}: clutter adds some"
            );
            for d in &c.others[scenery.others.len()..] {
                let from_start = (d - clean.layout().object_start).xy().norm();
                assert!(
                    from_start > 0.06,
                    "{task} seed {seed}: a distractor at the start"
                );
            }
            counts.push(n);
            // The texture changes pixels, never the ground truth.
            let (a, b) = (
                clean.frame(),
                Episode::new(task, Condition::Clean, seed, &flat).frame(),
            );
            assert_ne!(a.rgb, b.rgb, "{task} seed {seed}: texture");
            assert_eq!(a.gt_boxes, b.gt_boxes, "{task} seed {seed}");
        }
        let (lo, hi) = (counts.iter().min(), counts.iter().max());
        assert!(
            lo < hi,
            "{task}: the number of distractors varies ({counts:?})"
        );
        assert!(hi > Some(&0), "{task}: {counts:?}");
    }
}
