//! The four precision tasks: their objects, sizes, clearances, randomization ranges, capture
//! ranges and instructions (the paper's appendix `app:tasks`).
//!
//! Every task is a [`Layout`] drawn from a seeded RNG: static scenery placed in the world, the
//! manipulated object's parts in its own frame (origin at the centre of its insertion tip or
//! mating face, z up), where to grasp it, and the target's entry point with the capture range
//! within which the chamfered (compliant) insertion self-centres.

pub mod connector;
pub mod hose;
pub mod lego;
pub mod straw;

use actgaze_core::TaskName;
use actgaze_core::config::Difficulty;
use rand::Rng;
use rand_chacha::ChaCha8Rng;

use crate::camera::wrist_camera;
use crate::world::{Gripper, Material, Primitive, Pt3, Vec3, role, rot_z, wrap_angle};

/// Height of the tip above the entry at which the wrist pixel of [`Layout::wrist_pixel`] is
/// measured (the expert's hover height while aligning), metres.
pub const WRIST_PIXEL_HOVER: f32 = 0.012;

/// Which rotations of the object about z fit the target.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum YawSymmetry {
    /// Round parts: any yaw fits.
    Any,
    /// Parts symmetric under a half turn (a 2x4 LEGO brick on a 2x4 brick).
    Half,
    /// Keyed parts: only one yaw fits (the ATX connector's latch).
    Full,
}

impl YawSymmetry {
    /// The smallest rotation that takes yaw `from` onto a yaw that fits `to`.
    pub fn error(self, from: f32, to: f32) -> f32 {
        match self {
            YawSymmetry::Any => 0.0,
            YawSymmetry::Full => wrap_angle(to - from),
            YawSymmetry::Half => {
                let d = wrap_angle(to - from);
                let half = std::f32::consts::FRAC_PI_2;
                if d > half {
                    d - std::f32::consts::PI
                } else if d <= -half {
                    d + std::f32::consts::PI
                } else {
                    d
                }
            }
        }
    }
}

/// The compliant part of the hose: the tip's offset from where a rigid hose would be.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Compliance {
    /// Resting bend of the tip in the gripper frame (x, y; z = 0), metres; differs per episode.
    pub rest_offset: Vec3,
    /// Lag of the tip per metre of gripper motion in one step (bends against the motion).
    pub lag_gain: f32,
    /// Largest lag, metres.
    pub max_lag: f32,
    /// Per-step decay factor of the lag.
    pub lag_decay: f32,
    /// Length of the hose from its tip to its top end, metres.
    pub length: f32,
    /// Radius of the hose.
    pub radius: f32,
    /// Height of the holder top: the bend appears as the tip leaves the holder.
    pub holder_top: f32,
}

/// One task instance: scenery, object, grasp, target and capture range.
#[derive(Debug, Clone, PartialEq)]
pub struct Layout {
    /// The task.
    pub task: TaskName,
    /// Static scenery in world coordinates (holders, cup, plate, board, socket, mating brick).
    pub statics: Vec<Primitive>,
    /// The manipulated object's parts in its own frame (unused for the compliant hose, which is
    /// drawn from its current shape).
    pub object: Vec<Primitive>,
    /// Start position of the object's origin (tip centre) in the world.
    pub object_start: Vec3,
    /// Start yaw of the object.
    pub object_yaw: f32,
    /// TCP position for grasping, in the object frame.
    pub grasp_offset: Vec3,
    /// Finger gap while holding the object, metres.
    pub grasp_width: f32,
    /// Rotational symmetry of the object against the target.
    pub symmetry: YawSymmetry,
    /// Centre of the opening at contact height, world; the tip touches the target here.
    pub entry: Vec3,
    /// Yaw of the target.
    pub target_yaw: f32,
    /// Half extents (x, y) in the target frame of the region where the tip meets the target top.
    pub footprint: [f32; 2],
    /// How far below `entry` the tip must go for success, metres.
    pub insert_depth: f32,
    /// Lateral capture range of the self-centring insertion (radius), metres.
    pub capture_xy: f32,
    /// Yaw capture range, radians (unused for [`YawSymmetry::Any`]).
    pub capture_yaw: f32,
    /// Height of the tip during transport (clears scenery and target), metres.
    pub clear_z: f32,
    /// The hose's compliance; `None` for rigid objects.
    pub compliance: Option<Compliance>,
    /// A point near the target around which clutter and glare are placed.
    pub target_centre: Vec3,
    /// Radius of the target's keep-out zone for clutter, metres.
    pub target_radius: f32,
    /// Largest offset of the grasp point from the TCP (x, y in the gripper frame; z) at which
    /// closing the fingers grasps the object, metres.
    pub grasp_tolerance: [f32; 3],
    /// Largest yaw offset at which closing grasps a flat-sided (keyed) part, radians.
    pub grasp_yaw_tolerance: f32,
}

impl Layout {
    /// Draws the layout of `task` from `rng`, with the paper's millimetre capture ranges.
    pub fn sample(task: TaskName, rng: &mut ChaCha8Rng) -> Layout {
        match task {
            TaskName::Straw => straw::layout(rng),
            TaskName::Hose => hose::layout(rng),
            TaskName::Lego => lego::layout(rng),
            TaskName::Connector => connector::layout(rng),
        }
    }

    /// The size of one wrist-camera pixel at the entry, metres, for images of `side` pixels,
    /// while the held tip hovers [`WRIST_PIXEL_HOVER`] above the entry at the target's yaw
    /// (the mean of the two wrist cameras' depths to the entry).
    pub fn wrist_pixel(&self, side: usize) -> f32 {
        let yaw = self.target_yaw;
        let tcp =
            self.entry + Vec3::new(0.0, 0.0, WRIST_PIXEL_HOVER) + rot_z(self.grasp_offset, yaw);
        let gripper = Gripper {
            pos: tcp,
            yaw,
            opening: self.grasp_width / crate::world::MAX_GAP,
        };
        let entry = Pt3::from(self.entry);
        let mpp: f32 = [-1.0f32, 1.0]
            .iter()
            .map(|&s| {
                let cam = wrist_camera(&gripper, s);
                cam.metres_per_pixel(cam.to_camera(&entry).z.abs(), side)
            })
            .sum();
        0.5 * mpp
    }

    /// Sets the capture ranges for `difficulty` at images of `side` pixels: for
    /// [`Difficulty::WristPixels`] the lateral range becomes the task's own `tasks` entry in
    /// wrist pixels, or else `pixels` (`keyed_pixels` for the keyed parts), and the yaw range of
    /// keyed parts grows by the same factor, and a task's `grasp_mm` and `grasp_yaw_deg` set its
    /// grasp tolerances;
    /// [`Difficulty::Paper`] keeps the paper's millimetres and the default grasp tolerance.
    pub fn apply_difficulty(&mut self, difficulty: Difficulty, side: usize) {
        if let Difficulty::WristPixels {
            pixels,
            keyed_pixels,
            tasks,
        } = difficulty
        {
            let own = tasks.get(self.task);
            if let Some(mm) = own.grasp_mm {
                let [x, _, z] = crate::episode::GRASP_TOLERANCE;
                let xy = 1e-3 * mm;
                self.grasp_tolerance = [xy, xy, xy * z / x];
            }
            if let Some(deg) = own.grasp_yaw_deg {
                self.grasp_yaw_tolerance = deg.to_radians();
            }
            let pixels = own.pixels.unwrap_or(match self.symmetry {
                YawSymmetry::Any => pixels,
                _ => keyed_pixels,
            });
            let xy = pixels * self.wrist_pixel(side);
            let scale = xy / self.capture_xy;
            self.capture_xy = xy;
            if self.symmetry != YawSymmetry::Any {
                self.capture_yaw *= scale;
            }
        }
    }
}

/// The language instruction of `task`.
pub fn instruction(task: TaskName) -> &'static str {
    match task {
        TaskName::Straw => "insert the straw into the opening of the cup lid",
        TaskName::Hose => "insert the drain hose into the opening in the metal plate",
        TaskName::Lego => "assemble the yellow LEGO brick onto the orange brick",
        TaskName::Connector => "plug the 24-pin connector into the motherboard socket",
    }
}

/// A uniform draw from `[-half, half]`.
pub(crate) fn sym(rng: &mut ChaCha8Rng, half: f32) -> f32 {
    if half <= 0.0 {
        0.0
    } else {
        rng.random_range(-half..=half)
    }
}

/// The wooden table top (top face at z = 0).
pub(crate) fn table() -> Primitive {
    Primitive::cuboid(
        Vec3::new(0.0, 0.05, -0.02),
        0.0,
        Vec3::new(0.9, 0.7, 0.04),
        Material::matte([0.62, 0.48, 0.33]),
        role::TABLE,
    )
}

/// LEGO dimensions: stud pitch, brick height (without studs), stud radius and height, metres.
pub(crate) const LEGO_PITCH: f32 = 0.008;
/// Height of a LEGO brick without studs.
pub(crate) const LEGO_HEIGHT: f32 = 0.0096;
/// Stud radius (4.8 mm studs).
pub(crate) const STUD_RADIUS: f32 = 0.0024;
/// Stud height.
pub(crate) const STUD_HEIGHT: f32 = 0.0017;

/// The primitives of a `nx` x `ny` LEGO brick whose bottom centre is at the origin, body with
/// role `body_role` and studs with role `stud_role`.
pub(crate) fn lego_brick(
    nx: usize,
    ny: usize,
    colour: [f32; 3],
    body_role: u8,
    stud_role: u8,
) -> Vec<Primitive> {
    let m = Material::shiny(colour, 0.15, 12.0);
    let (lx, ly) = (
        nx as f32 * LEGO_PITCH - 0.0002,
        ny as f32 * LEGO_PITCH - 0.0002,
    );
    let mut out = vec![Primitive::cuboid(
        Vec3::new(0.0, 0.0, LEGO_HEIGHT * 0.5),
        0.0,
        Vec3::new(lx, ly, LEGO_HEIGHT),
        m,
        body_role,
    )];
    for i in 0..nx {
        for j in 0..ny {
            let x = (i as f32 - (nx as f32 - 1.0) * 0.5) * LEGO_PITCH;
            let y = (j as f32 - (ny as f32 - 1.0) * 0.5) * LEGO_PITCH;
            out.push(Primitive::upright_cylinder(
                Vec3::new(x, y, LEGO_HEIGHT),
                STUD_RADIUS,
                STUD_HEIGHT,
                8,
                m,
                stud_role,
            ));
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn half_turn_symmetry_takes_the_nearest_fit() {
        let s = YawSymmetry::Half;
        assert!((s.error(0.0, 3.0) - (3.0 - std::f32::consts::PI)).abs() < 1e-5);
        assert!((s.error(0.2, 0.1) + 0.1).abs() < 1e-5);
        assert!((YawSymmetry::Full.error(0.0, 3.0) - 3.0).abs() < 1e-5);
        assert_eq!(YawSymmetry::Any.error(0.0, 3.0), 0.0);
    }

    #[test]
    fn layouts_respect_the_papers_randomization_ranges() {
        for seed in 0..200 {
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            let s = Layout::sample(TaskName::Straw, &mut rng);
            assert!(
                (s.entry.x - straw::CUP_NOMINAL[0]).abs() <= 0.05
                    && (s.entry.y - straw::CUP_NOMINAL[1]).abs() <= 0.05
            );
            let h = Layout::sample(TaskName::Hose, &mut rng);
            // The opening sits 1.8 cm from the base centre, which moves by up to 10 cm.
            let shift =
                h.entry - Vec3::new(hose::BASE_NOMINAL[0], hose::BASE_NOMINAL[1], h.entry.z);
            assert!(
                shift.xy().norm() <= 0.118 + 1e-6
                    && h.target_yaw.abs() <= 15f32.to_radians() + 1e-6
            );
            let l = Layout::sample(TaskName::Lego, &mut rng);
            assert!(l.object_yaw.abs() <= 30f32.to_radians() + 1e-6);
            assert!((l.object_start.x - lego::YELLOW_NOMINAL[0]).abs() <= 0.025);
            assert!((l.entry.x - lego::ORANGE_NOMINAL[0]).abs() <= 0.075);
            let c = Layout::sample(TaskName::Connector, &mut rng);
            assert!((c.object_start.x - connector::PLUG_NOMINAL[0]).abs() <= 0.05);
        }
    }
}
