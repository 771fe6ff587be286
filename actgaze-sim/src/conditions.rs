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

use actgaze_core::config::{ConditionStrengths, SceneConfig};
use actgaze_core::{Condition, TaskName};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::tasks::{LEGO_HEIGHT, Layout, hose::METAL, lego_brick};
use crate::world::{GlareSpot, Light, Material, Primitive, Pt3, SceneTexture, Vec3, pose, role};

/// Salt of the condition's random stream (kept apart from layout and expert streams).
const CONDITION_SALT: u64 = 0xC0DE_C0DE_5EED_0001;
/// Salt of the scene's stream (`[sim.scene]`): the same under every condition, so an episode
/// seed shows the same scene distractors and texture clean, cluttered or relit.
const SCENE_SALT: u64 = 0x5CE7_E000_5EED_0002;
/// Contrast of the table's grain and the backdrop's bands ([`SceneTexture`]).
const TEXTURE_CONTRAST: f32 = 0.22;

/// The per-episode visual changes of a condition, and the scene's own (`[sim.scene]`).
#[derive(Debug, Clone, PartialEq)]
pub struct ConditionVisuals {
    /// Distractor primitives: the scene's (role [`role::NONE`]: scenery, seen and occluding
    /// in every pass, never relevant) and the `clutter` condition's (role
    /// [`role::DISTRACTOR`], left out of the ground-truth pass so that S_GT's masks are the same
    /// under every condition).
    pub distractors: Vec<Primitive>,
    /// Where each distractor object stands (its base centre on the table), scene's first.
    pub distractor_centres: Vec<Vec3>,
    /// The light.
    pub light: Light,
    /// The table's and backdrop's texture.
    pub texture: Option<SceneTexture>,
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
    pub fn new(
        condition: Condition,
        seed: u64,
        layout: &Layout,
        s: &ConditionStrengths,
        scene: &SceneConfig,
    ) -> Self {
        let mut scene_rng = ChaCha8Rng::seed_from_u64(seed ^ SCENE_SALT ^ layout.task as u64);
        let mut v = ConditionVisuals {
            distractors: Vec::new(),
            distractor_centres: Vec::new(),
            light: Light::default(),
            texture: None,
            glare: Vec::new(),
        };
        if scene.textured {
            v.texture = Some(SceneTexture {
                angle: scene_rng.random_range(0.0..std::f32::consts::PI),
                phase: scene_rng.random_range(0.0..std::f32::consts::TAU),
                contrast: TEXTURE_CONTRAST,
            });
        }
        if scene.distractors > 0 {
            let n = scene_rng.random_range(0..=scene.distractors);
            let ring = SCENE_RING;
            let (prims, centres) = place(&mut scene_rng, layout, n, ring, &[]);
            v.distractors = prims;
            v.distractor_centres = centres;
        }
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ CONDITION_SALT ^ ((condition as u64) << 56));
        match condition {
            Condition::Clean => {}
            Condition::Clutter => {
                let placed = v.distractor_centres.clone();
                let (mut prims, centres) =
                    place(&mut rng, layout, s.clutter_objects, CLUTTER_RING, &placed);
                for p in &mut prims {
                    p.role = role::DISTRACTOR;
                }
                v.distractors.extend(prims);
                v.distractor_centres.extend(centres);
            }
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

/// The ring around the target, beyond its keep-out radius, where `clutter` places its
/// distractors (metres).
const CLUTTER_RING: (f32, f32) = (0.025, 0.07);
/// The wider ring of the scene's own distractors (`[sim.scene]`).
const SCENE_RING: (f32, f32) = (0.03, 0.12);

/// Distance of `p` from the segment `a`-`b` in the table plane.
fn off_segment(p: Vec3, a: Vec3, b: Vec3) -> f32 {
    let (p, a, b) = (p.xy(), a.xy(), b.xy());
    let ab = b - a;
    let t = ((p - a).dot(&ab) / ab.norm_squared().max(1e-12)).clamp(0.0, 1.0);
    (p - (a + ab * t)).norm()
}

/// Places up to `n` task-like distractors in `ring` (offsets beyond the target's keep-out
/// radius) around the target: away from the object's start, from the straight path between
/// the start and the target (so none stands where the part is carried), from `placed` and
/// from each other. Returns their primitives (role [`role::NONE`]) and base centres.
fn place(
    rng: &mut ChaCha8Rng,
    layout: &Layout,
    n: usize,
    ring: (f32, f32),
    placed: &[Vec3],
) -> (Vec<Primitive>, Vec<Vec3>) {
    let mut out = Vec::new();
    let mut centres: Vec<Vec3> = Vec::new();
    let centre = layout.target_centre;
    for _ in 0..n {
        for _attempt in 0..50 {
            let a = rng.random_range(0.0..std::f32::consts::TAU);
            let r = rng.random_range(layout.target_radius + ring.0..layout.target_radius + ring.1);
            let p = Vec3::new(centre.x + r * a.cos(), centre.y + r * a.sin(), 0.0);
            let far_from_start = (p - layout.object_start).xy().norm() > 0.06;
            let off_path = off_segment(p, layout.object_start, centre) > 0.035;
            let far_from_others = placed
                .iter()
                .chain(&centres)
                .all(|q| (p - q).xy().norm() > 0.04);
            if far_from_start && off_path && far_from_others {
                centres.push(p);
                out.extend(distractor(rng, layout.task, p));
                break;
            }
        }
    }
    for p in &mut out {
        p.role = role::NONE;
    }
    (out, centres)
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

/// A task-like distractor standing at `at`: its colour and yaw are drawn first, then the
/// task's own shape ([`straw_distractor`], [`hose_distractor`], [`lego_distractor`],
/// [`connector_distractor`]).
fn distractor(rng: &mut ChaCha8Rng, task: TaskName, at: Vec3) -> Vec<Primitive> {
    let colour = COLOURS[rng.random_range(0..COLOURS.len())];
    let yaw = rng.random_range(0.0..std::f32::consts::PI);
    match task {
        TaskName::Straw => straw_distractor(rng, at, colour, yaw),
        TaskName::Hose => hose_distractor(at, yaw),
        TaskName::Lego => lego_distractor(rng, at, colour, yaw),
        TaskName::Connector => connector_distractor(rng, at, yaw),
    }
}

/// Matte near-black: the openings of the straw task's lids and the hose's fittings.
const DARK: [f32; 3] = [0.05, 0.05, 0.06];

/// A cup with a lid and its opening (60 %), or a straw lying on the table.
fn straw_distractor(rng: &mut ChaCha8Rng, at: Vec3, colour: [f32; 3], yaw: f32) -> Vec<Primitive> {
    let dark = Material::matte(DARK);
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

/// A grey block topped by a metal plate with a fitting and its dark bore.
fn hose_distractor(at: Vec3, yaw: f32) -> Vec<Primitive> {
    let dark = Material::matte(DARK);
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
        Primitive::upright_cylinder(Vec3::new(0.008, 0.0, 0.014), 0.0055, 0.002, 12, METAL, 0)
            .transformed(&p),
        Primitive::upright_cylinder(Vec3::new(0.008, 0.0, 0.016), 0.0025, 0.0006, 10, dark, 0)
            .transformed(&p),
    ]
}

/// A LEGO brick of one of four sizes, with a 2x2 brick of another colour on top (30 %).
fn lego_distractor(rng: &mut ChaCha8Rng, at: Vec3, colour: [f32; 3], yaw: f32) -> Vec<Primitive> {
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

/// A black socket housing of random length with its grey slot (50 %), or a cream plug-like
/// block.
fn connector_distractor(rng: &mut ChaCha8Rng, at: Vec3, yaw: f32) -> Vec<Primitive> {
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
