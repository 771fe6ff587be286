//! Hose insertion: a compliant 4.6 mm drain hose into a 5.0 mm opening in a shiny metal plate.
//! The opening's base is shifted by up to 10 cm and rotated by up to 15 degrees; the hose's tip
//! hangs off its rigid line by a per-episode bend and lags behind the gripper's motion.

use rand::Rng;
use rand_chacha::ChaCha8Rng;

use super::{Compliance, Layout, YawSymmetry, sym, table};
use crate::world::{Material, Primitive, Vec3, role, rot_z};
use actgaze_core::TaskName;

/// Hose diameter (paper: 4.6 mm).
pub const HOSE_DIAMETER: f32 = 0.0046;
/// Opening diameter (paper: 5.0 mm).
pub const OPENING_DIAMETER: f32 = 0.005;
/// Nominal base centre; the base is shifted uniformly within a disk of radius 10 cm.
pub const BASE_NOMINAL: [f32; 2] = [0.05, 0.05];
/// Lateral capture range: 0.2 mm radial clearance plus the collar's chamfer.
pub const CAPTURE_XY: f32 = 0.0015;
/// Range of the per-episode resting bend of the tip, metres.
pub const BEND_RANGE: [f32; 2] = [0.002, 0.006];
/// Hose length.
const LENGTH: f32 = 0.085;
/// Holder height.
const HOLDER: f32 = 0.025;
/// Metal-plate material: strongly specular, so the light makes a glare patch around the opening.
pub const METAL: Material = Material::shiny([0.55, 0.57, 0.60], 0.9, 24.0);

/// Draws a hose-insertion layout.
pub fn layout(rng: &mut ChaCha8Rng) -> Layout {
    let (radius, angle) = (
        0.1 * rng.random::<f32>().sqrt(),
        rng.random_range(0.0..std::f32::consts::TAU),
    );
    let base = Vec3::new(
        BASE_NOMINAL[0] + radius * angle.cos(),
        BASE_NOMINAL[1] + radius * angle.sin(),
        0.0,
    );
    let yaw = sym(rng, 15f32.to_radians());
    let opening = base + rot_z(Vec3::new(0.018, 0.0, 0.0), yaw);
    let plate_top = 0.022;
    let collar_top = plate_top + 0.002;
    let holder = Vec3::new(-0.11 + sym(rng, 0.01), -0.05 + sym(rng, 0.01), 0.0);
    // The metal plate with its collar and opening is the fixture ("the metal plate"); the dark
    // base it sits on and the holder are stands.
    let statics = vec![
        table(),
        Primitive::cuboid(
            base + Vec3::new(0.0, 0.0, 0.01),
            yaw,
            Vec3::new(0.08, 0.06, 0.02),
            Material::matte([0.22, 0.23, 0.26]),
            role::NONE,
        ),
        Primitive::cuboid(
            base + Vec3::new(0.0, 0.0, 0.021),
            yaw,
            Vec3::new(0.07, 0.05, 0.002),
            METAL,
            role::FIXTURE,
        ),
        Primitive::upright_cylinder(
            Vec3::new(opening.x, opening.y, plate_top),
            0.0055,
            0.002,
            16,
            Material::shiny([0.45, 0.46, 0.48], 0.6, 30.0),
            role::TARGET | role::FIXTURE,
        ),
        Primitive::upright_cylinder(
            Vec3::new(opening.x, opening.y, collar_top),
            OPENING_DIAMETER * 0.5,
            0.0006,
            12,
            Material::matte([0.03, 0.03, 0.04]),
            role::TARGET | role::FIXTURE,
        ),
        Primitive::cuboid(
            holder + Vec3::new(0.0, 0.0, HOLDER * 0.5),
            0.0,
            Vec3::new(0.022, 0.022, HOLDER),
            Material::matte([0.30, 0.32, 0.36]),
            role::NONE,
        ),
    ];
    let (bend, dir) = (
        rng.random_range(BEND_RANGE[0]..=BEND_RANGE[1]),
        rng.random_range(0.0..std::f32::consts::TAU),
    );
    let compliance = Compliance {
        rest_offset: Vec3::new(bend * dir.cos(), bend * dir.sin(), 0.0),
        lag_gain: 0.15,
        max_lag: 0.004,
        lag_decay: 0.5,
        length: LENGTH,
        radius: HOSE_DIAMETER * 0.5,
        holder_top: HOLDER,
    };
    let entry = Vec3::new(opening.x, opening.y, collar_top + 0.0006);
    Layout {
        task: TaskName::Hose,
        statics,
        object: Vec::new(),
        object_start: holder + Vec3::new(0.0, 0.0, 0.002),
        object_yaw: 0.0,
        grasp_offset: Vec3::new(0.0, 0.0, 0.06),
        grasp_width: HOSE_DIAMETER,
        symmetry: YawSymmetry::Any,
        entry,
        target_yaw: yaw,
        footprint: [0.035, 0.025],
        insert_depth: 0.012,
        capture_xy: CAPTURE_XY,
        capture_yaw: std::f32::consts::PI,
        clear_z: entry.z + 0.03,
        compliance: Some(compliance),
        target_centre: opening,
        target_radius: 0.05,
        grasp_tolerance: crate::episode::GRASP_TOLERANCE,
        grasp_yaw_tolerance: crate::episode::GRASP_YAW_TOLERANCE,
    }
}

/// The hose's primitives: a straight grasped section from the top down to just below the
/// fingertips at `tcp` (the rigid line), then a straight bent section to the tip at `tip`.
pub fn hose_primitives(c: &Compliance, rigid_tip: Vec3, tip: Vec3, out: &mut Vec<Primitive>) {
    let white = Material::matte([0.90, 0.90, 0.86]);
    let top = rigid_tip + Vec3::new(0.0, 0.0, c.length);
    let joint = rigid_tip + Vec3::new(0.0, 0.0, c.length * 0.6);
    let tip_len = 0.01;
    let along = (joint - tip).normalize();
    let tip_top = tip + along * tip_len;
    out.push(Primitive::cylinder_between(
        joint,
        top,
        c.radius,
        10,
        white,
        role::GRASP | role::OBJECT,
    ));
    out.push(Primitive::cylinder_between(
        tip_top,
        joint,
        c.radius,
        10,
        white,
        role::OBJECT,
    ));
    out.push(Primitive::cylinder_between(
        tip,
        tip_top,
        c.radius,
        10,
        white,
        role::TIP | role::OBJECT,
    ));
}
