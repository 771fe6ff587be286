//! A scanline z-buffer rasterizer of boxes and cylinders with deferred shading: Lambertian
//! diffuse under a directional light plus ambient (flat per facet), Blinn-Phong specular on shiny
//! materials and additive glare spots, both evaluated per sample from the depth buffer, and a box
//! filter over `supersample x supersample` samples per pixel, so that sub-pixel offsets change
//! pixel values.
//!
//! The ID buffer keeps the front-most triangle of every sample; the semantic role bits of the
//! visible triangles give the ground-truth relevance boxes with exact occlusion ([`RoleBoxes`]).

use std::cell::RefCell;
use std::sync::OnceLock;

use actgaze_core::PixelBox;

use crate::camera::Camera;
use crate::world::{Scene, Shape, Vec3, role};

/// Distance of the near clipping plane, metres.
const NEAR: f32 = 0.003;

/// The boxes (in output pixel coordinates) that the visible samples of each role cover in one
/// view; `None` where no sample of that role is visible.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct RoleBoxes {
    /// The manipulated object's grasp region.
    pub grasp: Option<PixelBox>,
    /// The manipulated object's insertion tip or mating face.
    pub tip: Option<PixelBox>,
    /// The target opening or mating interface.
    pub target: Option<PixelBox>,
    /// The whole manipulated object ([`role::OBJECT`]); contains `grasp` and `tip`.
    pub object: Option<PixelBox>,
    /// The whole target object ([`role::FIXTURE`]); contains `target`.
    pub fixture: Option<PixelBox>,
}

/// Three rendered views.
#[derive(Debug, Clone, PartialEq)]
pub struct RenderedViews {
    /// Image side in pixels.
    pub side: usize,
    /// RGB bytes, `[views = 3, 3, side, side]`, channel-first.
    pub rgb: Vec<u8>,
    /// Per view, the visible region of each role.
    pub roles: [RoleBoxes; 3],
}

/// One triangle in world coordinates with its flat diffuse colour already lit.
#[derive(Debug, Clone, Copy)]
struct Tri {
    p: [Vec3; 3],
    n: Vec3,
    colour: [f32; 3],
    specular: f32,
    shininess: f32,
    role: u8,
}

/// Reusable scratch buffers of the rasterizer (one per thread).
#[derive(Debug, Default)]
pub struct Renderer {
    tris: Vec<Tri>,
    depth: Vec<f32>,
    ids: Vec<u32>,
    gt_depth: Vec<f32>,
    gt_ids: Vec<u32>,
}

thread_local! {
    static RENDERER: RefCell<Renderer> = RefCell::new(Renderer::default());
}

/// Renders the three views of `scene` with this thread's reusable [`Renderer`].
///
/// `side` must be the validated image side (a multiple of 16), `supersample` >= 1.
pub fn render_views(
    scene: &Scene,
    cameras: &[Camera; 3],
    side: usize,
    supersample: usize,
) -> RenderedViews {
    RENDERER.with(|r| r.borrow_mut().render(scene, cameras, side, supersample))
}

fn unit_circle(segments: u8) -> &'static [(f32, f32)] {
    static TABLES: OnceLock<Vec<Vec<(f32, f32)>>> = OnceLock::new();
    let tables = TABLES.get_or_init(|| {
        (0..=32u32)
            .map(|n| {
                (0..n.max(3))
                    .map(|i| {
                        let a = std::f32::consts::TAU * i as f32 / n.max(3) as f32;
                        (a.cos(), a.sin())
                    })
                    .collect()
            })
            .collect()
    });
    &tables[segments.clamp(3, 32) as usize]
}

impl Renderer {
    /// Renders the three views of `scene`.
    pub fn render(
        &mut self,
        scene: &Scene,
        cameras: &[Camera; 3],
        side: usize,
        supersample: usize,
    ) -> RenderedViews {
        let ss = supersample.max(1);
        let w = side * ss;
        self.tessellate(scene);
        let has_distractors = scene
            .primitives
            .iter()
            .any(|p| p.role & role::DISTRACTOR != 0);
        let mut rgb = vec![0u8; 3 * 3 * side * side];
        let mut roles = [RoleBoxes::default(); 3];
        for (v, cam) in cameras.iter().enumerate() {
            raster(&self.tris, cam, w, &mut self.depth, &mut self.ids, 0);
            let out = &mut rgb[v * 3 * side * side..(v + 1) * 3 * side * side];
            resolve(&self.tris, scene, cam, w, ss, &self.depth, &self.ids, out);
            roles[v] = if has_distractors {
                // Ground truth never sees distractors: a second, ID-only pass without them.
                raster(
                    &self.tris,
                    cam,
                    w,
                    &mut self.gt_depth,
                    &mut self.gt_ids,
                    role::DISTRACTOR,
                );
                role_boxes(&self.tris, &self.gt_ids, w, ss)
            } else {
                role_boxes(&self.tris, &self.ids, w, ss)
            };
        }
        RenderedViews { side, rgb, roles }
    }

    fn tessellate(&mut self, scene: &Scene) {
        self.tris.clear();
        let light = &scene.light;
        for prim in &scene.primitives {
            let m = &prim.material;
            let mut push = |p: [Vec3; 3], n: Vec3| {
                let lambert = n.dot(&light.direction).max(0.0);
                let colour = std::array::from_fn(|c| {
                    m.albedo[c] * (light.ambient[c] + light.colour[c] * lambert)
                });
                self.tris.push(Tri {
                    p,
                    n,
                    colour,
                    specular: m.specular,
                    shininess: m.shininess,
                    role: prim.role,
                });
            };
            let rot = prim.pose.rotation.to_rotation_matrix();
            let t = prim.pose.translation.vector;
            let tf = |x: f32, y: f32, z: f32| rot * Vec3::new(x, y, z) + t;
            match prim.shape {
                Shape::Cuboid { half: h } => {
                    let c: [Vec3; 8] = std::array::from_fn(|i| {
                        let sx = if i & 1 == 0 { -h.x } else { h.x };
                        let sy = if i & 2 == 0 { -h.y } else { h.y };
                        let sz = if i & 4 == 0 { -h.z } else { h.z };
                        tf(sx, sy, sz)
                    });
                    // Faces as corner quads, counter-clockwise seen from outside.
                    const FACES: [[usize; 4]; 6] = [
                        [0, 2, 3, 1],
                        [4, 5, 7, 6],
                        [0, 1, 5, 4],
                        [2, 6, 7, 3],
                        [0, 4, 6, 2],
                        [1, 3, 7, 5],
                    ];
                    for f in FACES {
                        let n = (c[f[1]] - c[f[0]]).cross(&(c[f[2]] - c[f[0]])).normalize();
                        push([c[f[0]], c[f[1]], c[f[2]]], n);
                        push([c[f[0]], c[f[2]], c[f[3]]], n);
                    }
                }
                Shape::Cylinder {
                    radius: r,
                    half_height: hh,
                    segments,
                } => {
                    let circle = unit_circle(segments);
                    let n_seg = circle.len();
                    let axis = rot * Vec3::z();
                    let top_c = tf(0.0, 0.0, hh);
                    let bot_c = tf(0.0, 0.0, -hh);
                    for i in 0..n_seg {
                        let (c0, s0) = circle[i];
                        let (c1, s1) = circle[(i + 1) % n_seg];
                        let b0 = tf(r * c0, r * s0, -hh);
                        let b1 = tf(r * c1, r * s1, -hh);
                        let t0 = tf(r * c0, r * s0, hh);
                        let t1 = tf(r * c1, r * s1, hh);
                        let (cm, sm) = (c0 + c1, s0 + s1);
                        let n = (rot * Vec3::new(cm, sm, 0.0)).normalize();
                        push([b0, b1, t1], n);
                        push([b0, t1, t0], n);
                        push([top_c, t0, t1], axis);
                        push([bot_c, b1, b0], -axis);
                    }
                }
            }
        }
    }
}

/// Rasterizes `tris` (skipping those whose role has a bit of `skip_roles`) into `depth`
/// (inverse camera depth, 0 = nothing) and `ids` (triangle index + 1, 0 = background).
fn raster(
    tris: &[Tri],
    cam: &Camera,
    w: usize,
    depth: &mut Vec<f32>,
    ids: &mut Vec<u32>,
    skip_roles: u8,
) {
    depth.clear();
    depth.resize(w * w, 0.0);
    ids.clear();
    ids.resize(w * w, 0);
    let f = cam.focal(w);
    let c = 0.5 * w as f32;
    let eye = cam.position.coords;
    for (k, tri) in tris.iter().enumerate() {
        if tri.role & skip_roles != 0 || tri.n.dot(&(tri.p[0] - eye)) >= 0.0 {
            continue;
        }
        let q: [Vec3; 3] = std::array::from_fn(|i| cam.rotation * (tri.p[i] - eye));
        let id = k as u32 + 1;
        let inside = q.iter().filter(|v| v.z >= NEAR).count();
        let project = |v: &Vec3| [f * v.x / v.z + c, f * v.y / v.z + c, 1.0 / v.z];
        match inside {
            0 => {}
            3 => fill(
                project(&q[0]),
                project(&q[1]),
                project(&q[2]),
                w,
                id,
                depth,
                ids,
            ),
            _ => {
                // Sutherland-Hodgman against the near plane: at most four vertices.
                let mut poly: [Vec3; 4] = [Vec3::zeros(); 4];
                let mut n = 0;
                for i in 0..3 {
                    let (a, b) = (q[i], q[(i + 1) % 3]);
                    if a.z >= NEAR {
                        poly[n] = a;
                        n += 1;
                    }
                    if (a.z >= NEAR) != (b.z >= NEAR) {
                        let t = (NEAR - a.z) / (b.z - a.z);
                        poly[n] = a + (b - a) * t;
                        n += 1;
                    }
                }
                for i in 1..n.saturating_sub(1) {
                    fill(
                        project(&poly[0]),
                        project(&poly[i]),
                        project(&poly[i + 1]),
                        w,
                        id,
                        depth,
                        ids,
                    );
                }
            }
        }
    }
}

/// Fills one screen-space triangle `(x, y, 1/z)` with sample centres at half-integers.
fn fill(
    a: [f32; 3],
    mut b: [f32; 3],
    mut c: [f32; 3],
    w: usize,
    id: u32,
    depth: &mut [f32],
    ids: &mut [u32],
) {
    let mut area = (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0]);
    if area.abs() < 1e-12 {
        return;
    }
    if area < 0.0 {
        std::mem::swap(&mut b, &mut c);
        area = -area;
    }
    let v = [a, b, c];
    // Edge k is opposite vertex k: E_k(p) = A px + B py + C, positive inside.
    let mut ea = [0.0f32; 3];
    let mut eb = [0.0f32; 3];
    let mut ec = [0.0f32; 3];
    for k in 0..3 {
        let (p, q) = (v[(k + 1) % 3], v[(k + 2) % 3]);
        ea[k] = -(q[1] - p[1]);
        eb[k] = q[0] - p[0];
        ec[k] = -ea[k] * p[0] - eb[k] * p[1];
    }
    let inv = 1.0 / area;
    let zx = (ea[0] * v[0][2] + ea[1] * v[1][2] + ea[2] * v[2][2]) * inv;
    let zy = (eb[0] * v[0][2] + eb[1] * v[1][2] + eb[2] * v[2][2]) * inv;
    let zc = (ec[0] * v[0][2] + ec[1] * v[1][2] + ec[2] * v[2][2]) * inv;
    let ymin = a[1].min(b[1]).min(c[1]);
    let ymax = a[1].max(b[1]).max(c[1]);
    let xmin = a[0].min(b[0]).min(c[0]);
    let xmax = a[0].max(b[0]).max(c[0]);
    let wf = w as f32;
    if ymax < 0.0 || xmax < 0.0 || ymin > wf || xmin > wf {
        return;
    }
    let y0 = (ymin - 0.5).ceil().max(0.0) as usize;
    let y1 = ((ymax - 0.5).floor()).min(wf - 1.0);
    if y1 < 0.0 {
        return;
    }
    let y1 = y1 as usize;
    let bx0 = (xmin - 0.5).ceil().max(0.0);
    let bx1 = (xmax - 0.5).floor().min(wf - 1.0);
    for y in y0..=y1 {
        let py = y as f32 + 0.5;
        // The span of sample centres px with every edge function >= 0.
        let (mut lo, mut hi) = (bx0 + 0.5, bx1 + 0.5);
        let mut empty = false;
        for k in 0..3 {
            let e = eb[k] * py + ec[k];
            if ea[k] > 0.0 {
                lo = lo.max(-e / ea[k]);
            } else if ea[k] < 0.0 {
                hi = hi.min(-e / ea[k]);
            } else if e < 0.0 {
                empty = true;
            }
        }
        if empty || lo > hi {
            continue;
        }
        let i0 = (lo - 0.5).ceil().max(0.0) as usize;
        let i1 = (hi - 0.5).floor();
        if i1 < 0.0 {
            continue;
        }
        let i1 = (i1 as usize).min(w - 1);
        if i0 > i1 {
            continue;
        }
        let row = y * w;
        let zrow = zy * py + zc;
        let drow = &mut depth[row + i0..=row + i1];
        let irow = &mut ids[row + i0..=row + i1];
        for (j, (d, idx)) in drow.iter_mut().zip(irow.iter_mut()).enumerate() {
            let z = zrow + zx * ((i0 + j) as f32 + 0.5);
            if z > *d {
                *d = z;
                *idx = id;
            }
        }
    }
}

/// Shades the samples and box-filters them into `out` (`[3, side, side]` bytes).
#[allow(clippy::too_many_arguments)]
fn resolve(
    tris: &[Tri],
    scene: &Scene,
    cam: &Camera,
    w: usize,
    ss: usize,
    depth: &[f32],
    ids: &[u32],
    out: &mut [u8],
) {
    let side = w / ss;
    let plane = side * side;
    let f = cam.focal(w);
    let c = 0.5 * w as f32;
    let rt = cam.rotation.transpose();
    let eye = cam.position.coords;
    let light = &scene.light;
    let norm = 255.0 / (ss * ss) as f32;
    let world_at = |sx: usize, sy: usize, iz: f32| {
        let z = 1.0 / iz;
        let q = Vec3::new(
            (sx as f32 + 0.5 - c) * z / f,
            (sy as f32 + 0.5 - c) * z / f,
            z,
        );
        rt * q + eye
    };
    for oy in 0..side {
        for ox in 0..side {
            let mut acc = [0.0f32; 3];
            for sy in oy * ss..(oy + 1) * ss {
                for sx in ox * ss..(ox + 1) * ss {
                    let i = sy * w + sx;
                    let id = ids[i];
                    if id == 0 {
                        let k = scene.texture.map_or(1.0, |t| {
                            let q = Vec3::new(
                                (sx as f32 + 0.5 - c) / f,
                                (sy as f32 + 0.5 - c) / f,
                                1.0,
                            );
                            t.backdrop(rt * q)
                        });
                        for (a, b) in acc.iter_mut().zip(scene.background) {
                            *a += b * k;
                        }
                        continue;
                    }
                    let tri = &tris[id as usize - 1];
                    let mut col = tri.colour;
                    if let Some(t) = scene.texture
                        && tri.role & role::TABLE != 0
                    {
                        let p = world_at(sx, sy, depth[i]);
                        let k = t.table(p.x, p.y);
                        for v in &mut col {
                            *v *= k;
                        }
                    }
                    if tri.specular > 0.0 || !scene.glare.is_empty() {
                        let p = world_at(sx, sy, depth[i]);
                        if tri.specular > 0.0 {
                            let view = (eye - p).normalize();
                            let h = (view + light.direction).normalize();
                            let s = tri.specular * tri.n.dot(&h).max(0.0).powf(tri.shininess);
                            for (c, l) in col.iter_mut().zip(light.colour) {
                                *c += s * l;
                            }
                        }
                        for g in &scene.glare {
                            let d2 = (p - g.centre.coords).norm_squared();
                            let add = g.strength * (-d2 / (g.radius * g.radius)).exp();
                            for v in &mut col {
                                *v += add;
                            }
                        }
                    }
                    for ch in 0..3 {
                        acc[ch] += col[ch].min(1.0);
                    }
                }
            }
            for ch in 0..3 {
                out[ch * plane + oy * side + ox] = (acc[ch] * norm).round().clamp(0.0, 255.0) as u8;
            }
        }
    }
}

/// The bounding boxes of the visible samples of each role, in output pixel coordinates. A role
/// needs at least `ss * ss / 2` visible samples (half a pixel) to count as visible.
fn role_boxes(tris: &[Tri], ids: &[u32], w: usize, ss: usize) -> RoleBoxes {
    const BITS: [u8; 5] = [
        role::GRASP,
        role::TIP,
        role::TARGET,
        role::OBJECT,
        role::FIXTURE,
    ];
    const ANY: u8 = role::GRASP | role::TIP | role::TARGET | role::OBJECT | role::FIXTURE;
    let mut lo = [[usize::MAX; 2]; BITS.len()];
    let mut hi = [[0usize; 2]; BITS.len()];
    let mut count = [0usize; BITS.len()];
    for (i, &id) in ids.iter().enumerate() {
        if id == 0 {
            continue;
        }
        let r = tris[id as usize - 1].role;
        if r & ANY == 0 {
            continue;
        }
        let (x, y) = (i % w, i / w);
        for (b, bit) in BITS.iter().enumerate() {
            if r & bit != 0 {
                count[b] += 1;
                lo[b] = [lo[b][0].min(x), lo[b][1].min(y)];
                hi[b] = [hi[b][0].max(x), hi[b][1].max(y)];
            }
        }
    }
    let s = ss as f32;
    let min_samples = (ss * ss / 2).max(1);
    let bx = |b: usize| {
        (count[b] >= min_samples).then(|| PixelBox {
            x0: lo[b][0] as f32 / s,
            y0: lo[b][1] as f32 / s,
            x1: (hi[b][0] + 1) as f32 / s,
            y1: (hi[b][1] + 1) as f32 / s,
        })
    };
    RoleBoxes {
        grasp: bx(0),
        tip: bx(1),
        target: bx(2),
        object: bx(3),
        fixture: bx(4),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::world::{Light, Material, Primitive, Pt3};

    fn scene(x: f32) -> Scene {
        Scene {
            primitives: vec![
                Primitive::cuboid(
                    Vec3::new(0.0, 0.0, -0.01),
                    0.0,
                    Vec3::new(1.0, 1.0, 0.02),
                    Material::matte([0.5; 3]),
                    role::NONE,
                ),
                Primitive::cuboid(
                    Vec3::new(x, 0.0, 0.01),
                    0.3,
                    Vec3::new(0.02, 0.02, 0.02),
                    Material::matte([0.9, 0.1, 0.1]),
                    role::TARGET,
                ),
            ],
            light: Light::default(),
            background: [0.2, 0.3, 0.4],
            glare: vec![],
            texture: None,
        }
    }

    fn top_camera() -> Camera {
        Camera::look_at(Pt3::new(0.0, 0.0, 0.3), Pt3::origin(), Vec3::y(), 0.5)
    }

    #[test]
    fn a_box_seen_from_above_is_a_red_blob_at_the_centre_with_its_target_box() {
        let cam = top_camera();
        let views = Renderer::default().render(&scene(0.0), &[cam; 3], 64, 2);
        let plane = 64 * 64;
        let centre = 32 * 64 + 32;
        assert!(
            views.rgb[centre] > 150 && views.rgb[plane + centre] < 60,
            "centre is red"
        );
        assert!(
            views.rgb[0].abs_diff(views.rgb[plane]) <= 3,
            "the table is grey"
        );
        let b = views.roles[0].target.expect("visible");
        assert!(
            b.x0 < 32.0 && b.x1 > 32.0 && b.y0 < 32.0 && b.y1 > 32.0,
            "{b:?}"
        );
        assert!(views.roles[0].grasp.is_none());
    }

    #[test]
    fn a_sub_pixel_offset_changes_pixel_values_with_supersampling() {
        let cam = top_camera();
        let mut r = Renderer::default();
        let a = r.render(&scene(0.0), &[cam; 3], 64, 4);
        let b = r.render(&scene(0.0005), &[cam; 3], 64, 4);
        // 0.5 mm is about a fifth of a pixel here.
        assert!(cam.metres_per_pixel(0.3, 64) > 0.002);
        assert_ne!(a.rgb, b.rgb);
    }

    #[test]
    fn an_occluded_target_has_no_box() {
        let mut s = scene(0.0);
        s.primitives.push(Primitive::cuboid(
            Vec3::new(0.0, 0.0, 0.1),
            0.0,
            Vec3::new(0.1, 0.1, 0.01),
            Material::matte([0.1; 3]),
            role::NONE,
        ));
        let views = Renderer::default().render(&s, &[top_camera(); 3], 64, 2);
        assert!(views.roles[0].target.is_none());
    }
}
