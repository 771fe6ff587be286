//! LEGO assembly: an eight-stud (2x4) yellow brick, drawn within a 5 x 5 cm square with a yaw of
//! up to +-30 degrees, assembled onto an orange 2x4 brick drawn within a 15 x 15 cm square, as in
//! the paper (which randomizes the orange brick's position only, so it sits square to the table):
//! the yellow brick's yaw must be seen to grasp it, and the held brick turned square to place it.

use rand_chacha::ChaCha8Rng;

use super::{LEGO_HEIGHT, Layout, STUD_HEIGHT, YawSymmetry, lego_brick, sym, table};
use crate::world::{Vec3, role};
use actgaze_core::TaskName;

/// Nominal centre of the yellow brick (+-2.5 cm).
pub const YELLOW_NOMINAL: [f32; 2] = [-0.10, -0.04];
/// Nominal centre of the orange brick (+-7.5 cm).
pub const ORANGE_NOMINAL: [f32; 2] = [0.06, 0.05];
/// Lateral capture range of the studs' lead-in.
pub const CAPTURE_XY: f32 = 0.0016;
/// Yaw capture range (3 degrees: 0.8 mm at the brick's end).
pub const CAPTURE_YAW_DEG: f32 = 3.0;
/// Yellow.
pub const YELLOW: [f32; 3] = [0.95, 0.80, 0.10];
/// Orange.
pub const ORANGE: [f32; 3] = [0.95, 0.45, 0.08];

/// Draws a LEGO-assembly layout.
pub fn layout(rng: &mut ChaCha8Rng) -> Layout {
    let yellow = Vec3::new(
        YELLOW_NOMINAL[0] + sym(rng, 0.025),
        YELLOW_NOMINAL[1] + sym(rng, 0.025),
        0.0,
    );
    let yellow_yaw = sym(rng, 30f32.to_radians());
    let orange = Vec3::new(
        ORANGE_NOMINAL[0] + sym(rng, 0.075),
        ORANGE_NOMINAL[1] + sym(rng, 0.075),
        0.0,
    );
    // The paper randomizes the mating brick's position only. An earlier calibration also turned
    // it by up to +-15 degrees, which made the held brick's rotation depend on two yaws seen at
    // 64 px; the base policy then never learned to turn it (see README, "lego's mating brick").
    let orange_yaw = 0.0;
    let mut statics = vec![table()];
    let place = crate::world::pose(orange, orange_yaw);
    statics.extend(
        lego_brick(
            4,
            2,
            ORANGE,
            role::TARGET | role::FIXTURE,
            role::TARGET | role::FIXTURE,
        )
        .into_iter()
        .map(|p| p.transformed(&place)),
    );
    let object = lego_brick(
        4,
        2,
        YELLOW,
        role::GRASP | role::TIP | role::OBJECT,
        role::GRASP | role::OBJECT,
    );
    let entry = Vec3::new(orange.x, orange.y, LEGO_HEIGHT + STUD_HEIGHT);
    Layout {
        task: TaskName::Lego,
        statics,
        object,
        object_start: yellow,
        object_yaw: yellow_yaw,
        grasp_offset: Vec3::new(0.0, 0.0, 0.005),
        grasp_width: 2.0 * super::LEGO_PITCH - 0.0002,
        symmetry: YawSymmetry::Half,
        entry,
        target_yaw: orange_yaw,
        footprint: [0.032, 0.016],
        insert_depth: STUD_HEIGHT,
        capture_xy: CAPTURE_XY,
        capture_yaw: CAPTURE_YAW_DEG.to_radians(),
        clear_z: entry.z + 0.025,
        compliance: None,
        target_centre: orange,
        target_radius: 0.025,
        grasp_tolerance: crate::episode::GRASP_TOLERANCE,
        grasp_yaw_tolerance: crate::episode::GRASP_YAW_TOLERANCE,
    }
}
