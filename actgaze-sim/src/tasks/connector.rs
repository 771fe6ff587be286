//! Connector plug-in: a keyed 24-pin ATX plug (2 x 12 pins at 4.2 mm pitch) into its motherboard
//! socket with 0.4 mm clearance. The board is shifted by up to +-1.5 cm (3 cm range) and the plug
//! over a 10 cm horizontal range; x, y and yaw must all align.

use rand_chacha::ChaCha8Rng;

use super::{Layout, YawSymmetry, sym, table};
use crate::world::{Iso3, Material, Primitive, Vec3, pose, role};
use actgaze_core::TaskName;

/// Plug housing length x width x height.
pub const PLUG: [f32; 3] = [0.052, 0.010, 0.014];
/// Socket cavity: the plug plus 0.4 mm clearance in x and y.
pub const CAVITY: [f32; 2] = [PLUG[0] + 0.0004, PLUG[1] + 0.0004];
/// Nominal plug position; x is drawn over a 10 cm range.
pub const PLUG_NOMINAL: [f32; 2] = [-0.11, -0.06];
/// Nominal board centre (+-1.5 cm).
pub const BOARD_NOMINAL: [f32; 2] = [0.06, 0.05];
/// Lateral capture range of the housing's lead-in chamfer.
pub const CAPTURE_XY: f32 = 0.0012;
/// Yaw capture range (1.5 degrees: 0.7 mm at the plug's end).
pub const CAPTURE_YAW_DEG: f32 = 1.5;

/// Position of the latch (and the socket's key) along the plug, clear of the fingers.
const LATCH_X: f32 = 0.016;
/// Height of the socket's walls' top above the table (the entry's height).
const SOCKET_TOP: f32 = 0.012;

/// Draws a connector plug-in layout.
pub fn layout(rng: &mut ChaCha8Rng) -> Layout {
    let plug = Vec3::new(
        PLUG_NOMINAL[0] + sym(rng, 0.05),
        PLUG_NOMINAL[1] + sym(rng, 0.01),
        0.0,
    );
    let plug_yaw = sym(rng, 15f32.to_radians());
    let board = Vec3::new(
        BOARD_NOMINAL[0] + sym(rng, 0.015),
        BOARD_NOMINAL[1] + sym(rng, 0.015),
        0.0,
    );
    let board_yaw = sym(rng, 5f32.to_radians());
    let b = pose(board, board_yaw);
    let mut statics = vec![table()];
    statics.extend(board_and_socket(&b));
    let object = plug_primitives();
    let socket_centre = b * nalgebra::Point3::new(0.0, 0.0, 0.0);
    let entry = Vec3::new(socket_centre.x, socket_centre.y, SOCKET_TOP);
    Layout {
        task: TaskName::Connector,
        statics,
        object,
        object_start: plug,
        object_yaw: plug_yaw,
        grasp_offset: Vec3::new(0.0, 0.0, 0.008),
        grasp_width: PLUG[1],
        symmetry: YawSymmetry::Full,
        entry,
        target_yaw: board_yaw,
        footprint: [0.055, 0.014],
        insert_depth: 0.006,
        capture_xy: CAPTURE_XY,
        capture_yaw: CAPTURE_YAW_DEG.to_radians(),
        clear_z: entry.z + 0.03,
        compliance: None,
        target_centre: entry,
        target_radius: 0.04,
        grasp_tolerance: crate::episode::GRASP_TOLERANCE,
        grasp_yaw_tolerance: crate::episode::GRASP_YAW_TOLERANCE,
    }
}

/// The motherboard under board pose `b`: the board itself, then the socket's floor, walls and
/// key, then its 2 x 12 pins. The socket and its pins are the fixture ("the motherboard
/// socket"); the board around it is not.
fn board_and_socket(b: &Iso3) -> Vec<Primitive> {
    let black = Material::matte([0.10, 0.10, 0.11]);
    let wall = 0.0024;
    let (cx, cy) = (CAVITY[0] * 0.5, CAVITY[1] * 0.5);
    let (board_top, floor_top) = (0.003, 0.005);
    let wall_h = SOCKET_TOP - board_top;
    let mut statics = vec![
        Primitive::cuboid(
            Vec3::new(0.0, 0.0, 0.0015),
            0.0,
            Vec3::new(0.15, 0.10, 0.003),
            Material::matte([0.10, 0.42, 0.22]),
            role::NONE,
        )
        .transformed(b),
    ];
    let socket = [
        (
            Vec3::new(0.0, 0.0, 0.004),
            Vec3::new(CAVITY[0], CAVITY[1], 0.002),
            Material::matte([0.16, 0.16, 0.17]),
        ),
        (
            Vec3::new(0.0, cy + wall * 0.5, board_top + wall_h * 0.5),
            Vec3::new(CAVITY[0] + 2.0 * wall, wall, wall_h),
            black,
        ),
        (
            Vec3::new(0.0, -cy - wall * 0.5, board_top + wall_h * 0.5),
            Vec3::new(CAVITY[0] + 2.0 * wall, wall, wall_h),
            black,
        ),
        (
            Vec3::new(cx + wall * 0.5, 0.0, board_top + wall_h * 0.5),
            Vec3::new(wall, CAVITY[1], wall_h),
            black,
        ),
        (
            Vec3::new(-cx - wall * 0.5, 0.0, board_top + wall_h * 0.5),
            Vec3::new(wall, CAVITY[1], wall_h),
            black,
        ),
        // The key: a catch on the +y wall that the plug's latch clips onto.
        (
            Vec3::new(LATCH_X, cy + wall + 0.001, SOCKET_TOP - 0.002),
            Vec3::new(0.007, 0.002, 0.004),
            black,
        ),
    ];
    for (c, s, m) in socket {
        statics.push(Primitive::cuboid(c, 0.0, s, m, role::TARGET | role::FIXTURE).transformed(b));
    }
    let pin = Material::matte([0.70, 0.62, 0.35]);
    for i in 0..12 {
        for j in 0..2 {
            let x = (i as f32 - 5.5) * 0.0042;
            let y = (j as f32 - 0.5) * 0.0042;
            statics.push(
                Primitive::cuboid(
                    Vec3::new(x, y, floor_top + 0.0003),
                    0.0,
                    Vec3::new(0.0014, 0.0014, 0.0006),
                    pin,
                    role::TARGET | role::FIXTURE,
                )
                .transformed(b),
            );
        }
    }
    statics
}

/// The plug in its own frame: the housing (grasped, its tip the inserted end), the latch that
/// matches the socket's key, and the cable bundle.
fn plug_primitives() -> Vec<Primitive> {
    let cream = Material::matte([0.90, 0.88, 0.80]);
    vec![
        Primitive::cuboid(
            Vec3::new(0.0, 0.0, PLUG[2] * 0.5),
            0.0,
            Vec3::new(PLUG[0], PLUG[1], PLUG[2]),
            cream,
            role::GRASP | role::TIP | role::OBJECT,
        ),
        // Latch on the +y side, matching the socket's key.
        Primitive::cuboid(
            Vec3::new(LATCH_X, PLUG[1] * 0.5 + 0.0015, 0.009),
            0.0,
            Vec3::new(0.006, 0.003, 0.01),
            cream,
            role::OBJECT,
        ),
        // The cable bundle leaving the top.
        Primitive::cuboid(
            Vec3::new(0.0, 0.0, PLUG[2] + 0.006),
            0.0,
            Vec3::new(0.046, 0.008, 0.012),
            Material::matte([0.08, 0.08, 0.09]),
            role::OBJECT,
        ),
    ]
}
