//! Pinhole cameras: the fixed `head` camera and the two wrist cameras rigidly mounted on the
//! gripper, in the fixed order of [`crate::CAMERA_NAMES`].

use nalgebra::Matrix3;

use crate::world::{Gripper, Pt3, Vec3, WRIST_LOOK_AT, WRIST_MOUNT, rot_z};

/// A pinhole camera. Camera frame: x right, y down, z forward (the optical axis).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Camera {
    /// Optical centre in the world.
    pub position: Pt3,
    /// Rotation from world to camera coordinates (rows: right, down, forward).
    pub rotation: Matrix3<f32>,
    /// Full field of view across the (square) image, radians.
    pub fov: f32,
}

/// Field of view of the head camera, degrees.
pub const HEAD_FOV_DEG: f32 = 46.0;
/// Field of view of each wrist camera, degrees.
pub const WRIST_FOV_DEG: f32 = 56.0;

impl Camera {
    /// A camera at `eye` looking at `target` with `up` pointing towards the image top.
    pub fn look_at(eye: Pt3, target: Pt3, up: Vec3, fov: f32) -> Self {
        let forward = (target - eye).normalize();
        let right = forward.cross(&up).normalize();
        let down = forward.cross(&right);
        let rotation =
            Matrix3::from_rows(&[right.transpose(), down.transpose(), forward.transpose()]);
        Camera {
            position: eye,
            rotation,
            fov,
        }
    }

    /// Focal length in pixels for an image of `width` pixels.
    pub fn focal(&self, width: usize) -> f32 {
        0.5 * width as f32 / (0.5 * self.fov).tan()
    }

    /// Camera-frame coordinates of a world point.
    pub fn to_camera(&self, p: &Pt3) -> Vec3 {
        self.rotation * (p - self.position)
    }

    /// Pixel coordinates `(x, y)` of a world point in an image of `side` pixels (pixel centres at
    /// half-integers), or `None` behind the camera.
    pub fn project(&self, p: &Pt3, side: usize) -> Option<(f32, f32)> {
        let q = self.to_camera(p);
        if q.z <= 1e-4 {
            return None;
        }
        let f = self.focal(side);
        let c = 0.5 * side as f32;
        Some((f * q.x / q.z + c, f * q.y / q.z + c))
    }

    /// Metres per pixel at `distance` along the optical axis for an image of `side` pixels.
    pub fn metres_per_pixel(&self, distance: f32, side: usize) -> f32 {
        distance / self.focal(side)
    }
}

/// The fixed head camera: above and in front of the table, seeing the whole workspace.
pub fn head_camera() -> Camera {
    Camera::look_at(
        Pt3::new(0.0, -0.40, 0.44),
        Pt3::new(0.0, 0.02, 0.0),
        Vec3::z(),
        HEAD_FOV_DEG.to_radians(),
    )
}

/// The wrist camera on side `side` (-1 = left, +1 = right) of the gripper, looking at the
/// region just below the held object's tip.
pub fn wrist_camera(gripper: &Gripper, side: f32) -> Camera {
    let mount = Vec3::new(side * WRIST_MOUNT.x, WRIST_MOUNT.y, WRIST_MOUNT.z);
    let eye = gripper.pos + rot_z(mount, gripper.yaw);
    let target = gripper.pos + rot_z(WRIST_LOOK_AT, gripper.yaw);
    Camera::look_at(
        Pt3::from(eye),
        Pt3::from(target),
        Vec3::z(),
        WRIST_FOV_DEG.to_radians(),
    )
}

/// The three cameras in [`crate::CAMERA_NAMES`] order for the gripper pose `gripper`.
pub fn cameras(gripper: &Gripper) -> [Camera; 3] {
    [
        head_camera(),
        wrist_camera(gripper, -1.0),
        wrist_camera(gripper, 1.0),
    ]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_look_at_point_projects_to_the_image_centre() {
        let g = Gripper {
            pos: Vec3::new(0.03, -0.02, 0.1),
            yaw: 0.4,
            opening: 1.0,
        };
        for cam in cameras(&g).iter().skip(1) {
            let t = Pt3::from(g.pos + rot_z(WRIST_LOOK_AT, g.yaw));
            let (x, y) = cam.project(&t, 64).expect("in front");
            assert!(
                (x - 32.0).abs() < 1e-3 && (y - 32.0).abs() < 1e-3,
                "{x} {y}"
            );
        }
        // A point above the look-at point appears higher in the image (smaller y).
        let cam = head_camera();
        let (_, y0) = cam.project(&Pt3::new(0.0, 0.0, 0.0), 64).expect("in front");
        let (_, y1) = cam
            .project(&Pt3::new(0.0, 0.0, 0.05), 64)
            .expect("in front");
        assert!(y1 < y0);
    }
}
