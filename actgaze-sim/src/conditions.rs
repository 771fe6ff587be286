//! Evaluation-time visual conditions. A condition changes only what is rendered: the episode's
//! layout, dynamics, expert and ground truth are drawn from separate random streams and never
//! see it (distractors are excluded from the ground-truth ID pass).
//!
//! - `clutter`: `clutter_objects` distractors of task-like shapes and colours (cups with lids and
//!   openings, plates with holes, LEGO bricks of other colours, sockets and plugs) placed in a ring
//!   around the target;
//! - `lighting`: the light's direction (low, from a random side), intensity (much brighter or
//!   dimmer) and colour change, scaled by `lighting_strength`;
//! - `glare`: `glare_spots` bright spots of strength `glare_strength` on the surfaces around the
//!   target that drift from step to step.

use actgaze_core::config::ConditionStrengths;
use actgaze_core::{Condition, TaskName};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::tasks::{LEGO_HEIGHT, Layout, hose::METAL, lego_brick};
use crate::world::{GlareSpot, Light, Material, Primitive, Pt3, Vec3, pose, role};

/// Salt of the condition's random stream (kept apart from layout and expert streams).
const CONDITION_SALT: u64 = 0xC0DE_C0DE_5EED_0001;

/// The per-episode visual changes of a condition.
#[derive(Debug, Clone, PartialEq)]
pub struct ConditionVisuals {
    /// Distractor primitives (role [`role::DISTRACTOR`]).
    pub distractors: Vec<Primitive>,
    /// The light.
    pub light: Light,
    glare: Vec<GlarePath>,
}

#[derive(Debug, Clone, Copy, PartialEq)]
struct GlarePath {
    anchor: Vec3,
    amplitude: f32,
    speed: f32,
    phase: f32,
    radius: f32,
    strength: f32,
}

impl ConditionVisuals {
    /// The visuals of `condition` for the episode `seed` of `layout`.
    pub fn new(condition: Condition, seed: u64, layout: &Layout, s: &ConditionStrengths) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ CONDITION_SALT ^ ((condition as u64) << 56));
        let mut v = ConditionVisuals {
            distractors: Vec::new(),
            light: Light::default(),
            glare: Vec::new(),
        };
        match condition {
            Condition::Clean => {}
            Condition::Clutter => v.distractors = clutter(&mut rng, layout, s.clutter_objects),
            Condition::Lighting => v.light = lighting(&mut rng, s.lighting_strength),
            Condition::Glare => {
                v.glare = (0..s.glare_spots)
                    .map(|k| {
                        let a = rng.random_range(0.0..std::f32::consts::TAU);
                        let r = rng.random_range(0.0..0.04);
                        let z = if k % 2 == 0 { layout.entry.z } else { 0.0 };
                        GlarePath {
                            anchor: Vec3::new(
                                layout.target_centre.x + r * a.cos(),
                                layout.target_centre.y + r * a.sin(),
                                z,
                            ),
                            amplitude: rng.random_range(0.015..0.035),
                            speed: rng.random_range(0.12..0.3),
                            phase: rng.random_range(0.0..std::f32::consts::TAU),
                            radius: rng.random_range(0.008..0.016),
                            strength: s.glare_strength,
                        }
                    })
                    .collect()
            }
        }
        v
    }

    /// The glare spots at control step `step`.
    pub fn glare_at(&self, step: usize) -> Vec<GlareSpot> {
        self.glare
            .iter()
            .map(|g| {
                let a = g.phase + g.speed * step as f32;
                let c =
                    g.anchor + Vec3::new(g.amplitude * a.cos(), g.amplitude * (1.3 * a).sin(), 0.0);
                GlareSpot {
                    centre: Pt3::from(c),
                    radius: g.radius,
                    strength: g.strength,
                }
            })
            .collect()
    }
}

fn lighting(rng: &mut ChaCha8Rng, s: f32) -> Light {
    let base = Light::default();
    let azimuth = rng.random_range(0.0..std::f32::consts::TAU);
    let elevation = rng.random_range(15f32..40.0).to_radians();
    let low = Vec3::new(
        elevation.cos() * azimuth.cos(),
        elevation.cos() * azimuth.sin(),
        elevation.sin(),
    );
    let direction = (base.direction * (1.0 - s) + low * s).normalize();
    let gain = if rng.random_bool(0.5) {
        1.0 + 1.4 * s
    } else {
        1.0 - 0.65 * s
    };
    let hue = rng.random_range(0.0..std::f32::consts::TAU);
    let tint: [f32; 3] = std::array::from_fn(|c| {
        let phase = hue + c as f32 * std::f32::consts::TAU / 3.0;
        1.0 + 0.45 * s * phase.cos()
    });
    let ambient_gain = 1.0 - 0.4 * s * rng.random::<f32>();
    Light {
        direction,
        colour: std::array::from_fn(|c| base.colour[c] * gain * tint[c]),
        ambient: std::array::from_fn(|c| {
            base.ambient[c] * ambient_gain * (1.0 + 0.5 * (tint[c] - 1.0))
        }),
    }
}

/// Places `n` task-like distractors in a ring around the target, away from the target, the
/// object's start and each other.
fn clutter(rng: &mut ChaCha8Rng, layout: &Layout, n: usize) -> Vec<Primitive> {
    let mut out = Vec::new();
    let mut placed: Vec<Vec3> = Vec::new();
    let centre = layout.target_centre;
    for _ in 0..n {
        for _attempt in 0..50 {
            let a = rng.random_range(0.0..std::f32::consts::TAU);
            let r = rng.random_range(layout.target_radius + 0.025..layout.target_radius + 0.07);
            let p = Vec3::new(centre.x + r * a.cos(), centre.y + r * a.sin(), 0.0);
            let far_from_start = (p - layout.object_start).xy().norm() > 0.06;
            let far_from_others = placed.iter().all(|q| (p - q).xy().norm() > 0.04);
            if far_from_start && far_from_others {
                placed.push(p);
                out.extend(distractor(rng, layout.task, p));
                break;
            }
        }
    }
    for p in &mut out {
        p.role = role::DISTRACTOR;
    }
    out
}

const COLOURS: [[f32; 3]; 7] = [
    [0.85, 0.15, 0.15],
    [0.15, 0.35, 0.85],
    [0.15, 0.65, 0.25],
    [0.95, 0.75, 0.10],
    [0.95, 0.50, 0.10],
    [0.90, 0.90, 0.90],
    [0.55, 0.20, 0.70],
];

fn distractor(rng: &mut ChaCha8Rng, task: TaskName, at: Vec3) -> Vec<Primitive> {
    let colour = COLOURS[rng.random_range(0..COLOURS.len())];
    let yaw = rng.random_range(0.0..std::f32::consts::PI);
    let dark = Material::matte([0.05, 0.05, 0.06]);
    match task {
        TaskName::Straw => {
            if rng.random_bool(0.6) {
                let (r, h) = (
                    rng.random_range(0.022..0.032),
                    rng.random_range(0.035..0.06),
                );
                vec![
                    Primitive::upright_cylinder(at, r, h, 16, Material::matte(colour), 0),
                    Primitive::upright_cylinder(
                        at + Vec3::new(0.0, 0.0, h),
                        r + 0.002,
                        0.003,
                        16,
                        Material::matte([0.92; 3]),
                        0,
                    ),
                    Primitive::upright_cylinder(
                        at + Vec3::new(0.0, 0.0, h + 0.003),
                        0.0069,
                        0.001,
                        12,
                        dark,
                        0,
                    ),
                ]
            } else {
                let d = Vec3::new(yaw.cos(), yaw.sin(), 0.0) * 0.04;
                let lift = Vec3::new(0.0, 0.0, 0.006);
                vec![Primitive::cylinder_between(
                    at - d + lift,
                    at + d + lift,
                    0.0059,
                    12,
                    Material::matte(colour),
                    0,
                )]
            }
        }
        TaskName::Hose => {
            let p = pose(at, yaw);
            vec![
                Primitive::cuboid(
                    Vec3::new(0.0, 0.0, 0.006),
                    0.0,
                    Vec3::new(0.04, 0.03, 0.012),
                    Material::matte([0.25; 3]),
                    0,
                )
                .transformed(&p),
                Primitive::cuboid(
                    Vec3::new(0.0, 0.0, 0.013),
                    0.0,
                    Vec3::new(0.036, 0.026, 0.002),
                    METAL,
                    0,
                )
                .transformed(&p),
                Primitive::upright_cylinder(
                    Vec3::new(0.008, 0.0, 0.014),
                    0.0055,
                    0.002,
                    12,
                    METAL,
                    0,
                )
                .transformed(&p),
                Primitive::upright_cylinder(
                    Vec3::new(0.008, 0.0, 0.016),
                    0.0025,
                    0.0006,
                    10,
                    dark,
                    0,
                )
                .transformed(&p),
            ]
        }
        TaskName::Lego => {
            let (nx, ny) = [(2, 2), (4, 2), (3, 2), (2, 1)][rng.random_range(0..4)];
            let p = pose(at, yaw);
            let mut bricks = lego_brick(nx, ny, colour, 0, 0);
            if rng.random_bool(0.3) {
                bricks.extend(
                    lego_brick(2, 2, COLOURS[rng.random_range(0..COLOURS.len())], 0, 0)
                        .into_iter()
                        .map(|b| b.transformed(&pose(Vec3::new(0.0, 0.0, LEGO_HEIGHT), 0.0))),
                );
            }
            bricks.into_iter().map(|b| b.transformed(&p)).collect()
        }
        TaskName::Connector => {
            let p = pose(at, yaw);
            let black = Material::matte([0.10, 0.10, 0.11]);
            if rng.random_bool(0.5) {
                let len = rng.random_range(0.02..0.05);
                vec![
                    Primitive::cuboid(
                        Vec3::new(0.0, 0.0, 0.0045),
                        0.0,
                        Vec3::new(len + 0.005, 0.015, 0.009),
                        black,
                        0,
                    )
                    .transformed(&p),
                    Primitive::cuboid(
                        Vec3::new(0.0, 0.0, 0.0091),
                        0.0,
                        Vec3::new(len, 0.010, 0.0002),
                        Material::matte([0.16; 3]),
                        0,
                    )
                    .transformed(&p),
                ]
            } else {
                vec![
                    Primitive::cuboid(
                        Vec3::new(0.0, 0.0, 0.005),
                        0.0,
                        Vec3::new(0.03, 0.01, 0.01),
                        Material::matte([0.9, 0.88, 0.8]),
                        0,
                    )
                    .transformed(&p),
                ]
            }
        }
    }
}
