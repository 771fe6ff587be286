//! Straw insertion: an 11.8 mm straw into the 13.8 mm opening of a cup lid; the cup is placed
//! uniformly in a 10 cm x 10 cm square.

use rand_chacha::ChaCha8Rng;

use super::{Layout, YawSymmetry, sym, table};
use crate::world::{Material, Primitive, Vec3, role};
use actgaze_core::TaskName;

/// Straw diameter (paper: 11.8 mm).
pub const STRAW_DIAMETER: f32 = 0.0118;
/// Opening diameter of the lid (paper: 13.8 mm).
pub const OPENING_DIAMETER: f32 = 0.0138;
/// Straw length.
pub const STRAW_LENGTH: f32 = 0.08;
/// Nominal cup centre; the cup is drawn within +-5 cm of it in x and y (a 10 x 10 cm square).
pub const CUP_NOMINAL: [f32; 2] = [0.06, 0.05];
/// Lateral capture range: 1 mm radial clearance plus the opening's chamfer.
pub const CAPTURE_XY: f32 = 0.002;
/// Cup radius.
const CUP_RADIUS: f32 = 0.04;
/// Cup height without lid.
const CUP_HEIGHT: f32 = 0.07;

/// Draws a straw-insertion layout.
pub fn layout(rng: &mut ChaCha8Rng) -> Layout {
    let cup = Vec3::new(
        CUP_NOMINAL[0] + sym(rng, 0.05),
        CUP_NOMINAL[1] + sym(rng, 0.05),
        0.0,
    );
    let holder = Vec3::new(-0.11 + sym(rng, 0.01), -0.04 + sym(rng, 0.01), 0.0);
    let lid_top = CUP_HEIGHT + 0.004;
    let entry = Vec3::new(cup.x, cup.y, lid_top + 0.001);
    let statics = vec![
        table(),
        Primitive::upright_cylinder(
            cup,
            CUP_RADIUS,
            CUP_HEIGHT,
            24,
            Material::matte([0.70, 0.80, 0.88]),
            role::FIXTURE,
        ),
        Primitive::upright_cylinder(
            cup + Vec3::new(0.0, 0.0, CUP_HEIGHT),
            CUP_RADIUS + 0.002,
            0.004,
            24,
            Material::matte([0.92, 0.92, 0.90]),
            role::FIXTURE,
        ),
        // The chamfered rim around the opening and the opening itself (dark), both the target.
        // The cup, its lid, rim and opening are the fixture ("the cup lid"); the holder is not.
        Primitive::upright_cylinder(
            Vec3::new(cup.x, cup.y, lid_top),
            0.0115,
            0.0006,
            16,
            Material::matte([0.55, 0.57, 0.60]),
            role::TARGET | role::FIXTURE,
        ),
        Primitive::upright_cylinder(
            Vec3::new(cup.x, cup.y, lid_top),
            OPENING_DIAMETER * 0.5,
            0.001,
            16,
            Material::matte([0.05, 0.05, 0.06]),
            role::TARGET | role::FIXTURE,
        ),
        Primitive::upright_cylinder(
            holder,
            0.012,
            0.015,
            16,
            Material::matte([0.25, 0.27, 0.30]),
            role::NONE,
        ),
    ];
    let red = Material::matte([0.85, 0.18, 0.20]);
    let r = STRAW_DIAMETER * 0.5;
    let object = vec![
        Primitive::upright_cylinder(
            Vec3::new(0.0, 0.0, 0.0),
            r,
            0.012,
            12,
            red,
            role::TIP | role::OBJECT,
        ),
        Primitive::upright_cylinder(Vec3::new(0.0, 0.0, 0.012), r, 0.038, 12, red, role::OBJECT),
        Primitive::upright_cylinder(
            Vec3::new(0.0, 0.0, 0.05),
            r,
            STRAW_LENGTH - 0.05,
            12,
            red,
            role::GRASP | role::OBJECT,
        ),
    ];
    Layout {
        task: TaskName::Straw,
        statics,
        object,
        object_start: holder + Vec3::new(0.0, 0.0, 0.001),
        object_yaw: 0.0,
        grasp_offset: Vec3::new(0.0, 0.0, 0.065),
        grasp_width: STRAW_DIAMETER,
        symmetry: YawSymmetry::Any,
        entry,
        target_yaw: 0.0,
        footprint: [CUP_RADIUS + 0.002, CUP_RADIUS + 0.002],
        insert_depth: 0.02,
        capture_xy: CAPTURE_XY,
        capture_yaw: std::f32::consts::PI,
        clear_z: entry.z + 0.025,
        compliance: None,
        target_centre: cup,
        target_radius: CUP_RADIUS + 0.01,
        grasp_tolerance: crate::episode::GRASP_TOLERANCE,
        grasp_yaw_tolerance: crate::episode::GRASP_YAW_TOLERANCE,
    }
}
