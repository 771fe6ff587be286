//! The kinematic tabletop world as the renderer sees it: shapes (boxes and cylinders), materials,
//! semantic roles, the directional light and glare spots, and the gripper's geometry.
//!
//! Units are metres and radians; the world frame has `z` up and the table top at `z = 0`.

use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};

/// A 3-vector in metres.
pub type Vec3 = Vector3<f32>;
/// A point in metres.
pub type Pt3 = Point3<f32>;
/// A rigid pose.
pub type Iso3 = Isometry3<f32>;

/// The geometry of one primitive in its own frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Shape {
    /// An axis-aligned box centred on the origin with the given half extents.
    Cuboid {
        /// Half extents along x, y, z.
        half: Vec3,
    },
    /// A cylinder around the local z axis, centred on the origin.
    Cylinder {
        /// Radius.
        radius: f32,
        /// Half of the height.
        half_height: f32,
        /// Facets around the axis (8, 12, 16 or 24).
        segments: u8,
    },
}

/// Surface appearance: Lambertian albedo plus an optional Blinn-Phong specular lobe.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Material {
    /// Diffuse colour, linear RGB in [0, 1].
    pub albedo: [f32; 3],
    /// Specular strength (0 = matte).
    pub specular: f32,
    /// Blinn-Phong exponent of the specular lobe.
    pub shininess: f32,
}

impl Material {
    /// A matte material of colour `albedo`.
    pub const fn matte(albedo: [f32; 3]) -> Self {
        Material {
            albedo,
            specular: 0.0,
            shininess: 1.0,
        }
    }

    /// A shiny (metal-like) material.
    pub const fn shiny(albedo: [f32; 3], specular: f32, shininess: f32) -> Self {
        Material {
            albedo,
            specular,
            shininess,
        }
    }
}

/// Semantic role bits of a primitive, written into the renderer's ID buffer; the ground-truth
/// relevance boxes and the object boxes are read from these bits, so occlusion is exact. Bits
/// combine (`role::TIP | role::OBJECT`) and never change a pixel: only the ID-buffer read-out
/// (and the distractor-free ground-truth pass) looks at them.
///
/// The phase-specific relevance regions are [`GRASP`](role::GRASP), [`TIP`](role::TIP) and
/// [`TARGET`](role::TARGET); the object-level bits [`OBJECT`](role::OBJECT) and
/// [`FIXTURE`](role::FIXTURE) mark the two whole objects an instruction names, as an external
/// detector would box them.
pub mod role {
    /// Not relevant.
    pub const NONE: u8 = 0;
    /// The grasp region of the manipulated object.
    pub const GRASP: u8 = 1;
    /// The insertion tip (or mating face) of the manipulated object.
    pub const TIP: u8 = 2;
    /// The target opening or mating interface.
    pub const TARGET: u8 = 4;
    /// A distractor placed by the `clutter` condition (never relevant).
    pub const DISTRACTOR: u8 = 8;
    /// Every primitive of the manipulated object named in the instruction (the straw, the hose,
    /// the yellow LEGO brick, the 24-pin plug), a superset of its grasp region and tip.
    pub const OBJECT: u8 = 16;
    /// Every primitive of the target object named in the instruction (the cup with its lid, the
    /// metal plate, the orange brick, the motherboard socket), a superset of the target region;
    /// the table, holders and stands are neither.
    pub const FIXTURE: u8 = 32;
    /// The table top: it takes the scene's texture ([`super::SceneTexture`]); never relevant.
    pub const TABLE: u8 = 64;
}

/// One renderable primitive: a shape at a world pose with a material and role bits.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Primitive {
    /// The geometry in its own frame.
    pub shape: Shape,
    /// Pose of the shape's frame in the world.
    pub pose: Iso3,
    /// Appearance.
    pub material: Material,
    /// Bits of [`role`].
    pub role: u8,
}

impl Primitive {
    /// A box of full size `size`, centred at `centre`, rotated by `yaw` about z.
    pub fn cuboid(centre: Vec3, yaw: f32, size: Vec3, material: Material, role: u8) -> Self {
        Primitive {
            shape: Shape::Cuboid { half: size * 0.5 },
            pose: pose(centre, yaw),
            material,
            role,
        }
    }

    /// An upright cylinder of `radius` whose base centre is `base` and top is `height` above it.
    pub fn upright_cylinder(
        base: Vec3,
        radius: f32,
        height: f32,
        segments: u8,
        material: Material,
        role: u8,
    ) -> Self {
        let centre = base + Vec3::new(0.0, 0.0, height * 0.5);
        Primitive {
            shape: Shape::Cylinder {
                radius,
                half_height: height * 0.5,
                segments,
            },
            pose: pose(centre, 0.0),
            material,
            role,
        }
    }

    /// A cylinder of `radius` whose axis runs from `a` to `b`.
    pub fn cylinder_between(
        a: Vec3,
        b: Vec3,
        radius: f32,
        segments: u8,
        material: Material,
        role: u8,
    ) -> Self {
        let axis = b - a;
        let len = axis.norm().max(1e-6);
        let rot =
            UnitQuaternion::rotation_between(&Vec3::z(), &(axis / len)).unwrap_or_else(|| {
                UnitQuaternion::from_axis_angle(&Vec3::x_axis(), std::f32::consts::PI)
            });
        Primitive {
            shape: Shape::Cylinder {
                radius,
                half_height: len * 0.5,
                segments,
            },
            pose: Isometry3::from_parts(Translation3::from((a + b) * 0.5), rot),
            material,
            role,
        }
    }

    /// This primitive moved by the rigid transform `by` (applied after its own pose).
    pub fn transformed(mut self, by: &Iso3) -> Self {
        self.pose = by * self.pose;
        self
    }
}

/// The pose with translation `t` and rotation `yaw` about z.
pub fn pose(t: Vec3, yaw: f32) -> Iso3 {
    Isometry3::from_parts(
        Translation3::from(t),
        UnitQuaternion::from_axis_angle(&Vec3::z_axis(), yaw),
    )
}

/// Rotates `v` about z by `yaw`.
pub fn rot_z(v: Vec3, yaw: f32) -> Vec3 {
    let (s, c) = yaw.sin_cos();
    Vec3::new(c * v.x - s * v.y, s * v.x + c * v.y, v.z)
}

/// Wraps an angle into `(-pi, pi]`.
pub fn wrap_angle(a: f32) -> f32 {
    let two_pi = std::f32::consts::TAU;
    let mut a = a % two_pi;
    if a > std::f32::consts::PI {
        a -= two_pi;
    } else if a <= -std::f32::consts::PI {
        a += two_pi;
    }
    a
}

/// A directional light plus ambient term.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Light {
    /// Unit vector from the surface towards the light.
    pub direction: Vec3,
    /// Colour of the directional light (linear RGB), already scaled by its intensity.
    pub colour: [f32; 3],
    /// Ambient light (linear RGB).
    pub ambient: [f32; 3],
}

impl Default for Light {
    /// The demonstrations' light: from above, slightly front-left, warm white.
    fn default() -> Self {
        Light {
            direction: Vec3::new(-0.35, -0.45, 0.82).normalize(),
            colour: [0.72, 0.70, 0.66],
            ambient: [0.36, 0.37, 0.40],
        }
    }
}

/// A glare spot: additive white light on every surface point within about `radius` of `centre`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GlareSpot {
    /// Centre in the world.
    pub centre: Pt3,
    /// Gaussian radius in metres.
    pub radius: f32,
    /// Peak added brightness.
    pub strength: f32,
}

/// Everything one frame renders: primitives, light, background colour and glare spots.
#[derive(Debug, Clone, PartialEq)]
pub struct Scene {
    /// The primitives.
    pub primitives: Vec<Primitive>,
    /// The light.
    pub light: Light,
    /// Colour of pixels that see no surface.
    pub background: [f32; 3],
    /// Glare spots (empty outside the `glare` condition).
    pub glare: Vec<GlareSpot>,
    /// The table's and the backdrop's texture (`[sim.scene] textured`); `None` is flat colour.
    pub texture: Option<SceneTexture>,
}

/// A procedural texture of the table top (wood grain: stripes along a random direction, bent
/// by a slow wave, with planks of slightly different tone) and of the backdrop (soft vertical
/// bands), drawn per episode so that the policy cannot learn one fixed pattern.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SceneTexture {
    /// Direction of the grain on the table, radians.
    pub angle: f32,
    /// Phase of the grain and of the bands, radians.
    pub phase: f32,
    /// Contrast of the grain (a relative change of brightness, in [0, 1)).
    pub contrast: f32,
}

impl SceneTexture {
    /// Brightness factor of the table top at world `(x, y)`.
    pub fn table(&self, x: f32, y: f32) -> f32 {
        let (c, s) = (self.angle.cos(), self.angle.sin());
        let (u, v) = (c * x + s * y, -s * x + c * y);
        let tau = std::f32::consts::TAU;
        // Planks 6 cm wide, each a little lighter or darker; grain of 7 mm bent by 2 mm.
        let plank = (v / 0.06).floor();
        let tone = 0.5
            * ((plank * 12.9898 + self.phase).sin() * 43_758.547)
                .fract()
                .abs()
            - 0.25;
        let bend = 0.002 * (tau * u / 0.11 + self.phase).sin();
        let grain = (tau * (v + bend) / 0.007 + 2.0 * self.phase).sin();
        1.0 + self.contrast * (0.6 * grain + tone)
    }

    /// Brightness factor of the backdrop along a view ray of world direction `d`.
    pub fn backdrop(&self, d: Vec3) -> f32 {
        let azimuth = d.y.atan2(d.x);
        1.0 + 0.8 * self.contrast * (9.0 * azimuth + self.phase).sin()
    }
}

/// Largest finger gap of the gripper, metres.
pub const MAX_GAP: f32 = 0.06;

/// The gripper's pose and opening. Its frame (the TCP) sits between the fingertips; the fingers
/// close along the gripper's local y axis and the wrist cameras sit on its local x axis.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Gripper {
    /// TCP position.
    pub pos: Vec3,
    /// Rotation about z.
    pub yaw: f32,
    /// Opening in [0, 1] (fraction of [`MAX_GAP`]).
    pub opening: f32,
}

impl Gripper {
    /// The TCP pose.
    pub fn pose(&self) -> Iso3 {
        pose(self.pos, self.yaw)
    }

    /// Appends the gripper's primitives (palm, two fingers, camera housings) to `out`.
    pub fn primitives(&self, out: &mut Vec<Primitive>) {
        let steel = Material::matte([0.55, 0.56, 0.60]);
        let dark = Material::matte([0.16, 0.16, 0.18]);
        let p = self.pose();
        let half_gap = 0.5 * self.opening.clamp(0.0, 1.0) * MAX_GAP;
        for side in [-1.0f32, 1.0] {
            let finger = Vec3::new(0.0, side * (half_gap + 0.003), 0.02);
            out.push(
                Primitive::cuboid(
                    finger,
                    0.0,
                    Vec3::new(0.014, 0.006, 0.04),
                    steel,
                    role::NONE,
                )
                .transformed(&p),
            );
            let housing = Vec3::new(side * WRIST_MOUNT.x, 0.0, WRIST_MOUNT.z + 0.004);
            out.push(
                Primitive::cuboid(
                    housing,
                    0.0,
                    Vec3::new(0.016, 0.02, 0.014),
                    dark,
                    role::NONE,
                )
                .transformed(&p),
            );
        }
        let palm = Vec3::new(0.0, 0.0, 0.048);
        out.push(
            Primitive::cuboid(
                palm,
                0.0,
                Vec3::new(0.03, MAX_GAP + 0.024, 0.016),
                dark,
                role::NONE,
            )
            .transformed(&p),
        );
        let arm = Vec3::new(0.0, 0.0, 0.048);
        out.push(
            Primitive::cuboid(arm, 0.0, Vec3::new(0.11, 0.02, 0.008), dark, role::NONE)
                .transformed(&p),
        );
        out.push(
            Primitive::upright_cylinder(
                Vec3::new(0.0, 0.0, 0.056),
                0.018,
                0.25,
                12,
                steel,
                role::NONE,
            )
            .transformed(&p),
        );
    }
}

/// Where the wrist cameras sit in the TCP frame (mirrored in x for `wrist_left`, `wrist_right`).
pub const WRIST_MOUNT: Vec3 = Vec3::new(0.05, 0.0, 0.05);
/// The TCP-frame point both wrist cameras look at: just below the held object's tip.
pub const WRIST_LOOK_AT: Vec3 = Vec3::new(0.0, 0.0, -0.07);
