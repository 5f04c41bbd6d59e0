//! CPU rendering of the playtable by ray casting against the physics scene's colliders.
//!
//! Every pixel casts one primary ray; the hit is shaded with Lambert + ambient under one fixed
//! directional light, and one shadow ray toward the light gives a depth cue (a gripper's
//! shadow on the table tells its height). Colours follow the collider's [`Part`] tag and, for
//! the LED and the bulb, their logical state in `scene_obs`.
//!
//! The rays are cast against the rapier colliders themselves — every frame reads each one's
//! shape and current pose — but not through rapier's `QueryPipeline`, which is too slow for the
//! frame budget (5 ms for a 128 × 128 static frame on one core, shadows included). Measured on
//! the static camera's primary rays alone: about 11 ms per frame through the world's broad
//! phase and 6.5 ms through a tight BVH of our own, where this tracer takes about 2 ms. The
//! colliders are few (31) and clustered, so it culls them in screen space instead (each
//! collider's projected AABB, one row at a time) and shadow rays in light space (each AABB seen
//! along the light, binned in a grid), pre-tests the survivors' AABBs and intersects what is
//! left in closed form. That is also more exact: parry casts rays on cylinders (the button,
//! the bulb) by GJK, which from the static camera misses parts of the button's cap and stops
//! millimetres short elsewhere. A test checks every pixel of both cameras against the query
//! pipeline, and the cylinders against sampling.

pub use disco_io::RgbImage;
use rapier3d::prelude::*;

use crate::env::PlayTable;
use crate::layout::Block;
use crate::robot;
use crate::scene::Part;

/// Default static-camera resolution (CALVIN renders 200 × 200).
pub const STATIC_SIZE: (usize, usize) = (128, 128);
/// Default gripper-camera resolution (CALVIN's 84 × 84).
pub const GRIPPER_SIZE: (usize, usize) = (84, 84);

/// Which of the playtable's two cameras (CALVIN's): the one fixed in front of the table or
/// the one on the gripper. The one camera enum of the tree: the command line, play data,
/// recorded rollouts and image policies all name cameras by it.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum CameraKind {
    /// CALVIN's static camera ([`Camera::static_calvin`]).
    Static,
    /// CALVIN's gripper camera ([`Camera::gripper`]), moving with the hand.
    Gripper,
}

impl CameraKind {
    pub const ALL: [CameraKind; 2] = [CameraKind::Static, CameraKind::Gripper];

    /// `static` or `gripper`, as the command line and configs spell it.
    pub const fn name(self) -> &'static str {
        match self {
            CameraKind::Static => "static",
            CameraKind::Gripper => "gripper",
        }
    }

    /// The dataset feature its frames are stored as (LeRobot's `observation.images.*`).
    pub fn feature(self) -> &'static str {
        match self {
            CameraKind::Static => "observation.images.static",
            CameraKind::Gripper => "observation.images.gripper",
        }
    }

    /// CALVIN's resolution: static 200 × 200, gripper 84 × 84.
    pub fn default_size(self) -> usize {
        match self {
            CameraKind::Static => 200,
            CameraKind::Gripper => 84,
        }
    }

    /// The camera, square at `size` pixels, in `env` now (the gripper camera follows the hand).
    pub fn camera(self, env: &PlayTable, size: usize) -> Camera {
        match self {
            CameraKind::Static => Camera::static_calvin(size, size),
            CameraKind::Gripper => Camera::gripper(env, size, size),
        }
    }
}

impl std::fmt::Display for CameraKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for CameraKind {
    type Err = String;

    /// A camera by its [`CameraKind::name`].
    fn from_str(s: &str) -> Result<Self, String> {
        CameraKind::ALL
            .into_iter()
            .find(|k| k.name() == s)
            .ok_or_else(|| format!("unknown camera '{s}' (known: static, gripper)"))
    }
}

/// A pinhole camera in PyBullet's `computeViewMatrix` convention: the image's right axis is
/// `forward × up`, row 0 is the top of the image, the field of view is vertical.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Camera {
    pub eye: Vector,
    pub target: Vector,
    pub up: Vector,
    /// Vertical field of view in degrees.
    pub fov_y_deg: f32,
    /// Rays end this far from the eye (metres); CALVIN's far plane.
    pub far: f32,
    pub width: usize,
    pub height: usize,
    /// A body whose colliders this camera does not see (they still cast shadows).
    pub hidden: Option<RigidBodyHandle>,
}

/// CALVIN's gripper camera sits on link `gripper_cam` = `panda_hand` + (−0.1, 0, 0) and the
/// TCP is `panda_hand` + (0, 0, 0.14); our hand frame is the TCP's (same axes), so the eye is
/// here in the TCP frame: 14 cm behind the fingertips, 10 cm to the side of the finger plane.
const GRIPPER_CAM_OFFSET: [f32; 3] = [-0.1, 0.0, -0.14];
/// The link's URDF rpy; it looks along its y axis with −z up, i.e. mostly along the approach
/// direction, tilted 15° toward the fingers so they show in the top third of the image.
const GRIPPER_CAM_RPY: [f32; 3] = [1.3, 0.0, -1.57];

impl Camera {
    /// CALVIN's static camera (`env:conf/cameras/cameras/static.yaml`): 4.2 m in front of the
    /// table, right of it and above, 10° field of view.
    pub fn static_calvin(width: usize, height: usize) -> Camera {
        Camera {
            eye: Vector::new(2.871_459, -2.166_602, 2.555_16),
            target: Vector::new(-0.026_242, -0.030_233, 0.392),
            up: Vector::new(0.404_14, 0.226_298, 0.886_262),
            fov_y_deg: 10.0,
            far: 10.0,
            width,
            height,
            hidden: None,
        }
    }

    /// CALVIN's gripper camera at the hand's current pose: 75° field of view, far plane 2 m.
    ///
    /// The palm (the hand body's collider) is hidden: it sits fixed in the camera's frame, so it
    /// only ever covers the top of the image with the same gray band, in front of what lies
    /// beyond the gripper. The fingers move relative to the camera and stay visible, showing
    /// the opening at the top of the image with the scene between and beyond them.
    pub fn gripper(env: &PlayTable, width: usize, height: usize) -> Camera {
        let scene = env.scene();
        let hand = scene.gripper.pose(&scene.world);
        let mount = hand.rotation * robot::quat_from_euler(GRIPPER_CAM_RPY);
        let eye = hand.transform_point(Vector::from_array(GRIPPER_CAM_OFFSET));
        Camera {
            eye,
            target: eye + mount * Vector::Y,
            up: -(mount * Vector::Z),
            fov_y_deg: 75.0,
            far: 2.0,
            width,
            height,
            hidden: Some(scene.gripper.hand),
        }
    }

    /// Orthonormal view basis (forward, right, up), right and up scaled to the image plane at
    /// unit distance so `forward + sx·right + sy·up` spans the frame for sx, sy ∈ [−1, 1].
    fn basis(&self) -> (Vector, Vector, Vector) {
        let f = (self.target - self.eye).normalize();
        let r = f.cross(self.up).normalize();
        let u = r.cross(f);
        let tan_y = (self.fov_y_deg.to_radians() * 0.5).tan();
        let tan_x = tan_y * self.width as f32 / self.height as f32;
        (f, r * tan_x, u * tan_y)
    }

    /// Unit direction of the ray through the centre of pixel (x, y).
    fn ray_dir(&self, basis: &(Vector, Vector, Vector), x: usize, y: usize) -> Vector {
        let (f, r, u) = *basis;
        let sx = 2.0 * (x as f32 + 0.5) / self.width as f32 - 1.0;
        let sy = 1.0 - 2.0 * (y as f32 + 0.5) / self.height as f32;
        (f + r * sx + u * sy).normalize()
    }

    /// Where a world point lands in the image, as continuous pixel coordinates (x right, y
    /// down; pixel (i, j) covers [i, i+1) × [j, j+1)). `None` behind the camera.
    pub fn project(&self, p: Vector) -> Option<[f32; 2]> {
        self.project_with(&self.basis(), p)
    }

    fn project_with(&self, basis: &(Vector, Vector, Vector), p: Vector) -> Option<[f32; 2]> {
        let (f, r, u) = *basis;
        let d = p - self.eye;
        let z = d.dot(f);
        if z <= 0.0 {
            return None;
        }
        let sx = d.dot(r) / (z * r.length_squared());
        let sy = d.dot(u) / (z * u.length_squared());
        Some([
            (sx + 1.0) * 0.5 * self.width as f32,
            (1.0 - sy) * 0.5 * self.height as f32,
        ])
    }
}

/// Surface colour of one collider; emissive surfaces (lit LED, lit bulb) ignore the light.
#[derive(Clone, Copy, Debug)]
struct Material {
    rgb: [f32; 3],
    emissive: bool,
}

const SKY: [f32; 3] = [0.68, 0.80, 0.93];
const FLOOR: [f32; 3] = [0.5, 0.5, 0.5];
/// CALVIN D's `dark_wood` texture, averaged.
const DARK_WOOD: [f32; 3] = [0.38, 0.25, 0.16];
/// Door and drawer: `dark_wood__gray_handle`, kept a shade lighter so the parts stand out.
const PART_WOOD: [f32; 3] = [0.50, 0.34, 0.22];
const HANDLE_GRAY: [f32; 3] = [0.62, 0.62, 0.62];
const BUTTON_BLACK: [f32; 3] = [0.06, 0.06, 0.06];
const SWITCH_GRAY: [f32; 3] = [0.4, 0.4, 0.4];
const LIGHT_OFF: [f32; 3] = [1.0, 1.0, 1.0];
const LED_ON: [f32; 3] = [0.0, 1.0, 0.0];
const BULB_ON: [f32; 3] = [1.0, 1.0, 0.0];
const ROBOT: [f32; 3] = [0.82, 0.82, 0.82];

/// Ambient and diffuse weights of the shading (they sum to 1: a lit face toward the light
/// shows its full colour).
const AMBIENT: f32 = 0.4;
const DIFFUSE: f32 = 0.6;
/// Shadow rays start this far off the surface (metres) so they do not hit it again.
const SHADOW_BIAS: f32 = 1e-3;
/// Nothing that can shadow the table is more than this far above it (metres).
const SHADOW_RANGE: f32 = 2.0;

/// Unit direction toward the light: high, from the front left. Tops are brightest and the
/// front and right faces the static camera sees are darker, so boxes read as solids; shadows
/// fall back and to the right, where that camera sees them; light still reaches the shelf
/// under the cabinet roof.
fn light_dir() -> Vector {
    Vector::new(-0.3, -0.6, 1.0).normalize()
}

fn material(part: Part, led_on: bool, bulb_on: bool) -> Material {
    let lit = |rgb| Material {
        rgb,
        emissive: false,
    };
    match part {
        Part::Floor => lit(FLOOR),
        Part::Table | Part::Plank => lit(DARK_WOOD),
        Part::DoorHandle | Part::DrawerHandle => lit(HANDLE_GRAY),
        Part::Door | Part::Drawer => lit(PART_WOOD),
        Part::Button => lit(BUTTON_BLACK),
        Part::Switch => lit(SWITCH_GRAY),
        Part::Led if led_on => Material {
            rgb: LED_ON,
            emissive: true,
        },
        Part::Bulb if bulb_on => Material {
            rgb: BULB_ON,
            emissive: true,
        },
        Part::Led | Part::Bulb => lit(LIGHT_OFF),
        Part::Robot => lit(ROBOT),
        Part::RedBlock => lit(Block::Red.color()),
        Part::BlueBlock => lit(Block::Blue.color()),
        Part::PinkBlock => lit(Block::Pink.color()),
    }
}

fn to_u8(c: f32) -> u8 {
    (c.clamp(0.0, 1.0) * 255.0 + 0.5) as u8
}

/// How a collider's shape is intersected: exact closed forms for the shapes the playtable is
/// built from, parry's generic ray cast for anything else.
#[derive(Clone, Copy, Debug)]
enum Kind {
    Cuboid {
        half: Vector,
    },
    /// Rapier's cylinder: axis along local y.
    Cylinder {
        half_height: f32,
        radius: f32,
    },
    Other,
}

/// One collider as the tracer sees it this frame.
#[derive(Clone, Copy, Debug)]
struct Prim {
    handle: ColliderHandle,
    part: Part,
    kind: Kind,
    /// World → shape-local rotation, and the shape's centre.
    to_local: Mat3,
    centre: Vector,
    material: Material,
    /// The floor shadows nothing: every surface lies above it and the light comes from above.
    casts_shadow: bool,
    /// A convex shape cannot shadow its own lit side (parry's other shapes may be concave).
    convex: bool,
    /// The camera's eye in the shape's frame, shared by every primary ray.
    eye_local: Vector,
    /// World AABB: the cheap test that lets most candidates be skipped.
    aabb_min: Vector,
    aabb_max: Vector,
    /// Pixels whose centre ray can hit the collider's AABB: x0, y0, x1, y1 inclusive.
    screen: [i32; 4],
    /// The AABB's extent seen from the light (coordinates on the light-space axes a, b).
    light: [f32; 4],
}

/// A ray–shape hit: distance along the (unit) ray and the normal facing the ray, in the
/// shape's frame (see [`Prim::world_normal`]).
type Hit = (f32, Vector);

/// Slab test against a centred box. From inside (the eye in a shape) the exit is the hit.
fn hit_cuboid(o: Vector, d: Vector, half: Vector, tmax: f32) -> Option<Hit> {
    let inv = d.recip();
    let t0 = (-half - o) * inv;
    let t1 = (half - o) * inv;
    let (tn, tf) = (t0.min(t1), t0.max(t1));
    let (near, far) = (tn.max_element(), tf.min_element());
    if near > far || far <= 0.0 {
        return None;
    }
    // Entering: the face of the last slab entered; from inside: of the first slab left.
    let (t, slabs) = if near > 0.0 { (near, tn) } else { (far, tf) };
    let axis = if slabs.x == t {
        0
    } else if slabs.y == t {
        1
    } else {
        2
    };
    if t > tmax {
        return None;
    }
    let mut n = Vector::ZERO;
    n[axis] = -d[axis].signum();
    Some((t, n))
}

/// Nearest positive hit on a y-axis cylinder: its side (|y| ≤ h) or one of its caps.
fn hit_cylinder(o: Vector, d: Vector, h: f32, r: f32, tmax: f32) -> Option<Hit> {
    let mut best: Option<Hit> = None;
    let mut keep = |t: f32, n: Vector| {
        if t > 0.0 && t <= best.map_or(tmax, |b| b.0) {
            best = Some((t, n));
        }
    };
    let a = d.x * d.x + d.z * d.z;
    if a > 0.0 {
        // Solved about the ray's closest approach to the axis: from the static camera's 4 m
        // the textbook b² − ac cancels away about 3e-5 m of precision.
        let tc = -(o.x * d.x + o.z * d.z) / a;
        let (x, z) = (o.x + d.x * tc, o.z + d.z * tc);
        let c = x * x + z * z - r * r;
        if c <= 0.0 {
            let s = (-c / a).sqrt();
            for t in [tc - s, tc + s] {
                let p = o + d * t;
                if p.y.abs() <= h {
                    keep(t, Vector::new(p.x, 0.0, p.z) / r);
                }
            }
        }
    }
    if d.y != 0.0 {
        for cap in [h, -h] {
            let t = (cap - o.y) / d.y;
            let p = o + d * t;
            if p.x * p.x + p.z * p.z <= r * r {
                keep(t, Vector::new(0.0, cap.signum(), 0.0));
            }
        }
    }
    best.map(|(t, n)| (t, if n.dot(d) > 0.0 { -n } else { n }))
}

impl Prim {
    /// Hit of the world-space ray from `o` (`o_local` in the shape's frame) along `d`; the
    /// normal stays in the shape's frame until [`Prim::world_normal`] is asked for it.
    fn hit(
        &self,
        world: &PhysicsWorld,
        o: Vector,
        o_local: Vector,
        d: Vector,
        tmax: f32,
    ) -> Option<Hit> {
        match self.kind {
            Kind::Cuboid { half } => hit_cuboid(o_local, self.to_local * d, half, tmax),
            Kind::Cylinder {
                half_height,
                radius,
            } => hit_cylinder(o_local, self.to_local * d, half_height, radius, tmax),
            Kind::Other => {
                let co = &world.colliders[self.handle];
                co.shape()
                    .cast_ray_and_get_normal(co.position(), &Ray::new(o, d), tmax, false)
                    .map(|h| {
                        (
                            h.time_of_impact,
                            if h.normal.dot(d) > 0.0 {
                                -h.normal
                            } else {
                                h.normal
                            },
                        )
                    })
            }
        }
    }

    /// Whether the ray from `o` with inverse direction `inv` enters the world AABB ahead of
    /// `o` and before `tmax` (a slab test, exact for the axis-aligned table boxes).
    fn may_hit(&self, o: Vector, inv: Vector, tmax: f32) -> bool {
        let (t0, t1) = ((self.aabb_min - o) * inv, (self.aabb_max - o) * inv);
        let far = t0.max(t1).min_element();
        far > 0.0 && t0.min(t1).max_element() < tmax.min(far)
    }

    fn local(&self, p: Vector) -> Vector {
        self.to_local * (p - self.centre)
    }

    fn world_normal(&self, n: Vector) -> Vector {
        match self.kind {
            Kind::Other => n,
            _ => self.to_local.transpose() * n,
        }
    }
}

/// Light-space axes: two unit vectors orthogonal to the light direction, so a shadow ray is a
/// point in (a, b) and the colliders it can meet are those whose extent contains it.
fn light_axes(light: Vector) -> (Vector, Vector) {
    let a = light.cross(Vector::Z).normalize();
    (a, light.cross(a))
}

/// A screen rectangle no pixel falls in.
const OFF_SCREEN: [i32; 4] = [0, 0, -1, -1];

/// Screen-space pixel range of an AABB: the bounding box of its projected corners, the whole
/// frame if it straddles the eye plane, empty if it lies behind the eye.
fn screen_rect(cam: &Camera, basis: &(Vector, Vector, Vector), aabb: &Aabb) -> [i32; 4] {
    let full = [0, 0, cam.width as i32 - 1, cam.height as i32 - 1];
    let corners = aabb.vertices();
    let (mut lo, mut hi) = ([f32::MAX; 2], [f32::MIN; 2]);
    let mut behind = 0;
    for c in corners {
        match cam.project_with(basis, c) {
            Some([x, y]) => {
                lo = [lo[0].min(x), lo[1].min(y)];
                hi = [hi[0].max(x), hi[1].max(y)];
            }
            None => behind += 1,
        }
    }
    if behind == corners.len() {
        return OFF_SCREEN;
    }
    if behind > 0 {
        return full;
    }
    // Pixel x's ray passes through x + 0.5.
    let r = [
        (lo[0] - 0.5).ceil() as i32,
        (lo[1] - 0.5).ceil() as i32,
        (hi[0] - 0.5).floor() as i32,
        (hi[1] - 0.5).floor() as i32,
    ];
    [
        r[0].max(full[0]),
        r[1].max(full[1]),
        r[2].min(full[2]),
        r[3].min(full[3]),
    ]
}

/// Cells per side of the light-space grid of shadow casters.
const LIGHT_GRID: usize = 16;

/// Shadow casters binned by where the light sees them. A shadow ray is a point in light space
/// (all rays toward a directional light are parallel), so it need only meet its cell's casters.
#[derive(Default)]
struct LightGrid {
    lo: [f32; 2],
    /// Cells per unit of light-space length; zero when there are no casters.
    scale: [f32; 2],
    /// Cell c's casters are `items[start[c]..start[c + 1]]`.
    start: Vec<u32>,
    items: Vec<u16>,
}

impl LightGrid {
    fn build(&mut self, prims: &[Prim]) {
        let casters = || prims.iter().enumerate().filter(|(_, p)| p.casts_shadow);
        let (mut lo, mut hi) = ([f32::MAX; 2], [f32::MIN; 2]);
        for (_, p) in casters() {
            lo = [lo[0].min(p.light[0]), lo[1].min(p.light[1])];
            hi = [hi[0].max(p.light[2]), hi[1].max(p.light[3])];
        }
        self.lo = lo;
        self.scale = [0, 1].map(|k| {
            if hi[k] > lo[k] {
                LIGHT_GRID as f32 / (hi[k] - lo[k])
            } else {
                0.0
            }
        });
        self.start.clear();
        self.start.resize(LIGHT_GRID * LIGHT_GRID + 1, 0);
        self.items.clear();
        if self.scale == [0.0; 2] {
            return;
        }
        // Count per cell, turn counts into starts, then fill each cell from its start.
        for (_, p) in casters() {
            self.for_cells(p, |c, start, _| start[c + 1] += 1);
        }
        for c in 0..LIGHT_GRID * LIGHT_GRID {
            self.start[c + 1] += self.start[c];
        }
        self.items
            .resize(self.start[LIGHT_GRID * LIGHT_GRID] as usize, 0);
        for (i, p) in casters() {
            self.for_cells(p, |c, start, items| {
                items[start[c] as usize] = i as u16;
                start[c] += 1;
            });
        }
        // Each start now holds its cell's end, which is the next cell's start.
        self.start.copy_within(0..LIGHT_GRID * LIGHT_GRID, 1);
        self.start[0] = 0;
    }

    fn index(&self, k: usize, x: f32) -> usize {
        (((x - self.lo[k]) * self.scale[k]) as usize).min(LIGHT_GRID - 1)
    }

    fn for_cells(&mut self, p: &Prim, mut f: impl FnMut(usize, &mut [u32], &mut [u16])) {
        let (u0, u1) = (self.index(0, p.light[0]), self.index(0, p.light[2]));
        let (v0, v1) = (self.index(1, p.light[1]), self.index(1, p.light[3]));
        for v in v0..=v1 {
            for u in u0..=u1 {
                f(v * LIGHT_GRID + u, &mut self.start, &mut self.items);
            }
        }
    }

    /// The casters whose light-space extent may contain (u, v).
    fn casters(&self, u: f32, v: f32) -> &[u16] {
        let inside = |k: usize, x: f32| {
            x >= self.lo[k] && x <= self.lo[k] + LIGHT_GRID as f32 / self.scale[k]
        };
        if self.scale == [0.0; 2] || !inside(0, u) || !inside(1, v) {
            return &[];
        }
        let c = self.index(1, v) * LIGHT_GRID + self.index(0, u);
        &self.items[self.start[c] as usize..self.start[c + 1] as usize]
    }
}

/// Ray-casting renderer. Holds the per-frame scratch (collider list, active-row list) so
/// repeated renders allocate nothing once it has seen the scene.
pub struct Renderer {
    prims: Vec<Prim>,
    /// Indices of the prims whose screen rectangle covers the row being traced.
    row: Vec<u16>,
    light_grid: LightGrid,
    /// Cast shadow rays (about a third of a frame's cost).
    pub shadows: bool,
}

impl Default for Renderer {
    fn default() -> Self {
        Renderer {
            prims: Vec::new(),
            row: Vec::new(),
            light_grid: LightGrid::default(),
            shadows: true,
        }
    }
}

impl Renderer {
    pub fn new() -> Renderer {
        Renderer::default()
    }

    /// Renders `env` through `cam` into a new image.
    pub fn render(&mut self, env: &PlayTable, cam: &Camera) -> RgbImage {
        let mut img = RgbImage::new(cam.width, cam.height);
        self.render_into(env, cam, &mut img);
        img
    }

    /// Renders `env` through `cam` into `out`, resizing it only if its size differs.
    pub fn render_into(&mut self, env: &PlayTable, cam: &Camera, out: &mut RgbImage) {
        out.width = cam.width;
        out.height = cam.height;
        out.rgb.resize(cam.width * cam.height * 3, 0);
        self.render_rgb(env, cam, &mut out.rgb);
    }

    /// Renders `env` through `cam` into `rgb`, row-major RGB from the top-left pixel: a slice of
    /// a caller's buffer (one row of a batch of frames, say), so a rollout can render every
    /// environment's frame into one reused buffer.
    ///
    /// # Panics
    /// If `rgb` is not `width × height × 3` bytes.
    pub fn render_rgb(&mut self, env: &PlayTable, cam: &Camera, rgb: &mut [u8]) {
        assert_eq!(
            rgb.len(),
            cam.width * cam.height * 3,
            "render_rgb: {} bytes for a {}×{} frame",
            rgb.len(),
            cam.width,
            cam.height
        );
        self.prepare(env, cam);
        let world = &env.scene().world;
        let basis = cam.basis();
        let light = light_dir();
        let axes = light_axes(light);
        for y in 0..cam.height {
            self.collect_row(y as i32);
            for x in 0..cam.width {
                let d = cam.ray_dir(&basis, x, y);
                let c = match self.trace(world, cam, x as i32, d) {
                    None => SKY,
                    Some((i, t, n)) => self.shade(world, i, cam.eye + d * t, n, light, axes),
                };
                let i = (y * cam.width + x) * 3;
                rgb[i] = to_u8(c[0]);
                rgb[i + 1] = to_u8(c[1]);
                rgb[i + 2] = to_u8(c[2]);
            }
        }
    }

    /// The part seen at pixel (x, y), or `None` for the sky. Each call prepares the scene as a
    /// frame does, so it suits occasional queries, not per-pixel loops.
    pub fn pick(&mut self, env: &PlayTable, cam: &Camera, x: usize, y: usize) -> Option<Part> {
        self.prepare(env, cam);
        self.collect_row(y as i32);
        let d = cam.ray_dir(&cam.basis(), x, y);
        self.trace(&env.scene().world, cam, x as i32, d)
            .map(|(i, _, _)| self.prims[i].part)
    }

    /// Reads every collider's shape, pose and material, and where the camera and the light see
    /// its AABB.
    fn prepare(&mut self, env: &PlayTable, cam: &Camera) {
        let world = &env.scene().world;
        let obs = env.scene_obs();
        let (led_on, bulb_on) = (obs.led() > 0.5, obs.bulb() > 0.5);
        let (a, b) = light_axes(light_dir());
        let basis = cam.basis();
        self.prims.clear();
        for (handle, co) in world.colliders.iter() {
            let part = Part::from_user_data(co.user_data);
            let shape = co.shape();
            let kind = if let Some(c) = shape.as_cuboid() {
                Kind::Cuboid {
                    half: c.half_extents,
                }
            } else if let Some(c) = shape.as_cylinder() {
                Kind::Cylinder {
                    half_height: c.half_height,
                    radius: c.radius,
                }
            } else {
                Kind::Other
            };
            let pose = co.position();
            let to_local = Mat3::from_quat(pose.rotation.inverse());
            let aabb = co.compute_aabb();
            let mut light = [f32::MAX, f32::MAX, f32::MIN, f32::MIN];
            for c in aabb.vertices() {
                let (u, v) = (c.dot(a), c.dot(b));
                light = [
                    light[0].min(u),
                    light[1].min(v),
                    light[2].max(u),
                    light[3].max(v),
                ];
            }
            self.prims.push(Prim {
                handle,
                part,
                kind,
                to_local,
                centre: pose.translation,
                convex: !matches!(kind, Kind::Other),
                eye_local: to_local * (cam.eye - pose.translation),
                aabb_min: aabb.mins,
                aabb_max: aabb.maxs,
                material: material(part, led_on, bulb_on),
                casts_shadow: part != Part::Floor,
                screen: if co.parent().is_some() && co.parent() == cam.hidden {
                    OFF_SCREEN
                } else {
                    screen_rect(cam, &basis, &aabb)
                },
                light,
            });
        }
        self.light_grid.build(&self.prims);
    }

    fn collect_row(&mut self, y: i32) {
        self.row.clear();
        let covering = self
            .prims
            .iter()
            .enumerate()
            .filter(|(_, p)| p.screen[1] <= y && y <= p.screen[3]);
        self.row.extend(covering.map(|(i, _)| i as u16));
    }

    /// Nearest hit of the primary ray through column `x` of the current row: prim index,
    /// distance, world normal facing the eye.
    fn trace(
        &self,
        world: &PhysicsWorld,
        cam: &Camera,
        x: i32,
        d: Vector,
    ) -> Option<(usize, f32, Vector)> {
        let mut best: Option<(usize, f32, Vector)> = None;
        let inv = d.recip();
        for &i in &self.row {
            let p = &self.prims[i as usize];
            if x < p.screen[0] || x > p.screen[2] {
                continue;
            }
            let tmax = best.map_or(cam.far, |b| b.1);
            if !p.may_hit(cam.eye, inv, tmax) {
                continue;
            }
            if let Some((t, n)) = p.hit(world, cam.eye, p.eye_local, d, tmax) {
                best = Some((i as usize, t, n));
            }
        }
        best.map(|(i, t, n)| (i, t, self.prims[i].world_normal(n)))
    }

    /// Ambient + Lambert colour of a hit; ambient only where something blocks the light.
    fn shade(
        &self,
        world: &PhysicsWorld,
        prim: usize,
        p: Vector,
        n: Vector,
        light: Vector,
        axes: (Vector, Vector),
    ) -> [f32; 3] {
        let m = self.prims[prim].material;
        if m.emissive {
            return m.rgb;
        }
        let mut lambert = n.dot(light).max(0.0);
        if self.shadows
            && lambert > 0.0
            && self.occluded(world, prim, p + n * SHADOW_BIAS, light, axes)
        {
            lambert = 0.0;
        }
        let k = AMBIENT + DIFFUSE * lambert;
        m.rgb.map(|c| c * k)
    }

    /// Whether any shadow caster lies on the ray from `p`, on prim `receiver`, toward the light.
    fn occluded(
        &self,
        world: &PhysicsWorld,
        receiver: usize,
        p: Vector,
        light: Vector,
        (a, b): (Vector, Vector),
    ) -> bool {
        let inv = light.recip();
        self.light_grid
            .casters(p.dot(a), p.dot(b))
            .iter()
            .any(|&i| {
                let (i, q) = (i as usize, &self.prims[i as usize]);
                !(i == receiver && q.convex)
                    && q.may_hit(p, inv, SHADOW_RANGE)
                    && q.hit(world, p, q.local(p), light, SHADOW_RANGE).is_some()
            })
    }
}

#[cfg(test)]
mod tests {
    use rand::{Rng, SeedableRng};

    use super::*;
    use crate::geometry;
    use crate::state::{BlockPose, ResetState, NEUTRAL_EULER};

    /// Blocks in clear view on the desk top, away from the static camera's centre ray; the tool
    /// high above the front of the desk.
    fn reset(led: bool) -> ResetState {
        ResetState {
            door: 0.0,
            drawer: 0.0,
            switch: 0.0,
            led,
            blocks: [
                BlockPose {
                    pos: [0.30, -0.12, 0.46],
                    yaw: 1.57,
                },
                BlockPose {
                    pos: [0.12, -0.04, 0.46],
                    yaw: 0.0,
                },
                BlockPose {
                    pos: [0.30, -0.04, 0.46],
                    yaw: 0.3,
                },
            ],
            tcp_pos: [0.1, -0.22, 0.6],
            tcp_euler: NEUTRAL_EULER,
            gripper_open: true,
        }
    }

    fn static_cam() -> Camera {
        Camera::static_calvin(STATIC_SIZE.0, STATIC_SIZE.1)
    }

    fn pixel_at(img: &RgbImage, cam: &Camera, p: [f32; 3]) -> [u8; 3] {
        let [x, y] = cam
            .project(Vector::from_array(p))
            .expect("in front of the camera");
        img.pixel(x as usize, y as usize)
    }

    /// The tracer's first hit for every pixel, row-major: collider and distance.
    fn hits(r: &mut Renderer, env: &PlayTable, cam: &Camera) -> Vec<Option<(ColliderHandle, f32)>> {
        r.prepare(env, cam);
        let basis = cam.basis();
        let world = &env.scene().world;
        let mut out = Vec::new();
        for y in 0..cam.height {
            r.collect_row(y as i32);
            for x in 0..cam.width {
                let hit = r.trace(world, cam, x as i32, cam.ray_dir(&basis, x, y));
                out.push(hit.map(|(i, t, _)| (r.prims[i].handle, t)));
            }
        }
        out
    }

    /// Reference for a y-axis cylinder that trusts no ray cast: the ray sampled every `step`
    /// through the cylinder's bounding box, up to the first sample whose inside-ness differs
    /// from the origin's. (Parry's cylinder ray cast is GJK's and is not a usable reference:
    /// from the static camera it misses the button's flat cap outright, and from nearby it
    /// stops up to 1.5 cm short.)
    fn cylinder_by_sampling(
        o: Vector,
        d: Vector,
        h: f32,
        r: f32,
        tmax: f32,
        step: f32,
    ) -> Option<f32> {
        let inside = |p: Vector| p.y.abs() <= h && p.x * p.x + p.z * p.z <= r * r;
        let half = Vector::new(r, h, r);
        let (t0, t1) = ((-half - o) / d, (half - o) / d);
        let (near, far) = (
            t0.min(t1).max_element().max(0.0),
            t0.max(t1).min_element().min(tmax),
        );
        let start = inside(o);
        // Up to a step past the box, where a ray from inside is out.
        let n = ((far - near) / step) as usize + 2;
        (0..n)
            .map(|i| near + i as f32 * step)
            .find(|&t| inside(o + d * t) != start)
    }

    /// Whether the closed-form and the sampled cylinder hits agree to the sampling step, or
    /// the ray only grazes the cylinder (passes within a step of its surface).
    fn cylinder_agrees(o: Vector, d: Vector, h: f32, r: f32, tmax: f32, step: f32) -> bool {
        let grazes = || {
            let (a, b) = (h + step, r + step);
            hit_cylinder(o, d, a, b, tmax).is_some()
                != hit_cylinder(o, d, h - step, r - step, tmax).is_some()
        };
        match (
            hit_cylinder(o, d, h, r, tmax),
            cylinder_by_sampling(o, d, h, r, tmax, step),
        ) {
            (None, None) => true,
            (Some((t, _)), Some(s)) => (t - s).abs() <= 2.0 * step || grazes(),
            _ => grazes(),
        }
    }

    #[test]
    fn static_centre_sees_the_desk_top() {
        let env = PlayTable::new(&reset(false));
        let cam = static_cam();
        let part = Renderer::new().pick(&env, &cam, cam.width / 2, cam.height / 2);
        assert_eq!(part, Some(Part::Table));
    }

    /// The culling and the closed-form intersections agree with rapier's query pipeline on
    /// every pixel of both cameras, after the world has been stepped and the gripper moved —
    /// except on cylinders, where parry's GJK ray cast is off by millimetres and sampling
    /// decides instead.
    #[test]
    fn tracer_matches_rapier_query_pipeline() {
        let mut env = PlayTable::new(&reset(true));
        for _ in 0..12 {
            env.step(&[0.2, 0.4, -0.6, 0.3, 0.0, 0.2, -1.0]).unwrap();
        }
        let world = &env.scene().world;
        let bvh = Bvh::from_iter(
            BvhBuildStrategy::Binned,
            world
                .colliders
                .iter()
                .map(|(h, c)| (h.into_raw_parts().0 as usize, c.compute_aabb())),
        );
        let mut r = Renderer::new();
        for cam in [
            static_cam(),
            Camera::gripper(&env, GRIPPER_SIZE.0, GRIPPER_SIZE.1),
        ] {
            let mut filter = QueryFilter::default();
            if let Some(body) = cam.hidden {
                filter = filter.exclude_rigid_body(body);
            }
            let qp = QueryPipeline {
                dispatcher: world.narrow_phase.query_dispatcher(),
                bvh: &bvh,
                bodies: &world.bodies,
                colliders: &world.colliders,
                filter,
            };
            let basis = cam.basis();
            let ours = hits(&mut r, &env, &cam);
            for (i, ours) in ours.into_iter().enumerate() {
                let ray = Ray::new(cam.eye, cam.ray_dir(&basis, i % cam.width, i / cam.width));
                let theirs = qp.cast_ray(&ray, cam.far, false);
                let same = match (ours, theirs) {
                    (None, None) => true,
                    (Some((h0, t0)), Some((h1, t1))) if h0 == h1 => (t0 - t1).abs() < 1e-4,
                    // Distinct colliders only where two surfaces meet at the hit.
                    (Some((_, t0)), Some((_, t1))) => (t0 - t1).abs() < 1e-5,
                    _ => false,
                };
                if same {
                    continue;
                }
                // Where they differ, a cylinder must be involved and be right on its own: ours
                // where sampling puts it, rapier's not in front of our hit.
                let ours_t = ours.map_or(cam.far, |(_, t)| t);
                let mut cylinders = 0;
                for (h, _) in [ours, theirs].into_iter().flatten() {
                    let co = &world.colliders[h];
                    let Some(c) = co.shape().as_cylinder() else {
                        continue;
                    };
                    cylinders += 1;
                    let to_local = co.position().inverse();
                    let (o, d) = (
                        to_local.transform_point(ray.origin),
                        to_local.rotation * ray.dir,
                    );
                    let (hh, rr) = (c.half_height, c.radius);
                    let ok = if ours.map(|o| o.0) == Some(h) {
                        cylinder_agrees(o, d, hh, rr, ours_t + 1e-4, 1e-5)
                    } else {
                        let before = ours_t - 1e-4;
                        hit_cylinder(o, d, hh, rr, before).is_none()
                            && cylinder_agrees(o, d, hh, rr, before, 1e-5)
                    };
                    assert!(ok, "pixel {i}: ours {ours:?}, rapier {theirs:?}");
                }
                assert!(cylinders > 0, "pixel {i}: ours {ours:?}, rapier {theirs:?}");
            }
        }
    }

    /// The light-space grid and the AABB pre-test drop no shadow caster: on every visible point
    /// of both cameras, occlusion agrees with testing every caster.
    #[test]
    fn shadow_culling_matches_brute_force() {
        let mut env = PlayTable::new(&reset(true));
        for _ in 0..12 {
            env.step(&[0.2, 0.4, -0.6, 0.3, 0.0, 0.2, -1.0]).unwrap();
        }
        let world = &env.scene().world;
        let light = light_dir();
        let mut r = Renderer::new();
        let mut shadowed = 0;
        for cam in [
            static_cam(),
            Camera::gripper(&env, GRIPPER_SIZE.0, GRIPPER_SIZE.1),
        ] {
            r.prepare(&env, &cam);
            let basis = cam.basis();
            for y in 0..cam.height {
                r.collect_row(y as i32);
                for x in 0..cam.width {
                    let d = cam.ray_dir(&basis, x, y);
                    let Some((i, t, n)) = r.trace(world, &cam, x as i32, d) else {
                        continue;
                    };
                    let p = cam.eye + d * t + n * SHADOW_BIAS;
                    let culled = r.occluded(world, i, p, light, light_axes(light));
                    let brute = r.prims.iter().enumerate().any(|(j, q)| {
                        q.casts_shadow
                            && !(j == i && q.convex)
                            && q.hit(world, p, q.local(p), light, SHADOW_RANGE).is_some()
                    });
                    assert_eq!(culled, brute, "pixel ({x}, {y}) of {cam:?}");
                    shadowed += culled as usize;
                }
            }
        }
        assert!(shadowed > 500, "{shadowed} shadowed pixels");
    }

    /// Closed-form box hits match parry's (an exact slab test too), from outside and from
    /// inside; cylinder hits match sampling, and both normals face the ray.
    #[test]
    fn shape_hits_are_exact() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        let (half, h, radius) = (Vector::new(0.3, 0.1, 0.2), 0.15, 0.25);
        let cuboid = Cuboid::new(half);
        let mut hits = [0; 2];
        for k in 0..20_000 {
            let mut v = || {
                Vector::new(
                    rng.random_range(-1.0..1.0),
                    rng.random_range(-1.0..1.0),
                    rng.random_range(-1.0..1.0),
                )
            };
            // From anywhere (inside included) toward a point in or near the shapes.
            let (o, d) = (v() * 0.8, v() * 0.3);
            let d = (d - o).normalize();
            let ours = hit_cuboid(o, d, half, 3.0);
            let theirs = cuboid.cast_local_ray_and_get_normal(&Ray::new(o, d), 3.0, false);
            match (ours, theirs) {
                (None, None) => {}
                (Some((t, n)), Some(hit)) => {
                    hits[0] += 1;
                    assert!(
                        (t - hit.time_of_impact).abs() < 1e-5,
                        "{o:?} {d:?}: {t} vs {}",
                        hit.time_of_impact
                    );
                    assert!(
                        n.dot(d) <= 0.0 && (n.dot(hit.normal).abs() - 1.0).abs() < 1e-6,
                        "{n:?} vs {:?}",
                        hit.normal
                    );
                }
                _ => panic!("{o:?} {d:?}: ours {ours:?}, parry {theirs:?}"),
            }
            // Sampling is slow: a tenth of the rays for the cylinder.
            if k % 10 == 0 {
                assert!(cylinder_agrees(o, d, h, radius, 3.0, 1e-4), "{o:?} {d:?}");
                if let Some((t, n)) = hit_cylinder(o, d, h, radius, 3.0) {
                    hits[1] += 1;
                    let p = o + d * t;
                    let on_cap = (p.y.abs() - h).abs() < 1e-5;
                    let expected = if on_cap {
                        Vector::Y * p.y.signum()
                    } else {
                        Vector::new(p.x, 0.0, p.z) / radius
                    };
                    assert!(
                        n.dot(d) <= 0.0 && (n.dot(expected).abs() - 1.0).abs() < 1e-4,
                        "{n:?} vs {expected:?}"
                    );
                }
            }
        }
        assert!(hits[0] > 10_000 && hits[1] > 1_000, "{hits:?}");
    }

    #[test]
    fn project_inverts_the_pixel_ray() {
        let cam = Camera::static_calvin(128, 96);
        let b = cam.basis();
        for (x, y) in [(0, 0), (127, 95), (40, 70)] {
            let p = cam.eye + cam.ray_dir(&b, x, y) * 3.7;
            let [u, v] = cam.project(p).unwrap();
            assert!(
                (u - (x as f32 + 0.5)).abs() < 1e-2 && (v - (y as f32 + 0.5)).abs() < 1e-2,
                "{u} {v}"
            );
        }
        assert_eq!(cam.project(cam.eye - (cam.target - cam.eye)), None);
    }

    #[test]
    fn led_colour_follows_its_state() {
        let cam = static_cam();
        let mut r = Renderer::new();
        let off = r.render(&PlayTable::new(&reset(false)), &cam);
        let on = r.render(&PlayTable::new(&reset(true)), &cam);
        // Top face of the LED box.
        let top = [
            geometry::LED_BOX.centre[0],
            geometry::LED_BOX.centre[1],
            geometry::CABINET_TOP_Z + 0.04,
        ];
        let [ro, go, bo] = pixel_at(&off, &cam, top);
        let [rn, gn, bn] = pixel_at(&on, &cam, top);
        assert!(
            gn > 200 && rn < 60 && bn < 60,
            "lit LED should be green: {:?}",
            [rn, gn, bn]
        );
        assert!(
            ro > 150 && go > 150 && bo > 150,
            "dark LED should be white: {:?}",
            [ro, go, bo]
        );
        let differing = off
            .rgb
            .chunks(3)
            .zip(on.rgb.chunks(3))
            .filter(|(a, b)| a != b)
            .count();
        assert!(
            differing > 0 && differing < 200,
            "only the LED changes: {differing} pixels"
        );
    }

    #[test]
    fn bulb_colour_follows_the_switch() {
        let cam = static_cam();
        let mut r = Renderer::new();
        let mut rs = reset(false);
        let off = r.render(&PlayTable::new(&rs), &cam);
        rs.switch = crate::layout::SWITCH_RANGE.1;
        let on = r.render(&PlayTable::new(&rs), &cam);
        let c = geometry::BULB_CENTRE;
        let top = [c[0], c[1], c[2] + geometry::BULB_HALF_HEIGHT];
        let [rn, gn, bn] = pixel_at(&on, &cam, top);
        assert!(
            rn > 200 && gn > 200 && bn < 60,
            "lit bulb should be yellow: {:?}",
            [rn, gn, bn]
        );
        assert!(
            pixel_at(&off, &cam, top).iter().all(|&v| v > 150),
            "dark bulb should be white"
        );
    }

    #[test]
    fn blocks_show_their_colour_where_they_project() {
        let env = PlayTable::new(&reset(false));
        let cam = static_cam();
        let img = Renderer::new().render(&env, &cam);
        let obs = env.scene_obs();
        for b in Block::ALL {
            let [r, g, bl] = pixel_at(&img, &cam, obs.block_pos(b));
            // Each channel the block's colour has is bright, each it lacks is dark.
            for (v, want) in [r, g, bl].into_iter().zip(b.color()) {
                assert_eq!(v > 60, want > 0.5, "{b:?} pixel {:?}", [r, g, bl]);
            }
        }
    }

    #[test]
    fn gripper_camera_sees_fingers_and_what_is_below() {
        // Tool right above the red block, looking down at it.
        let mut rs = reset(false);
        rs.tcp_pos = [0.30, -0.12, 0.56];
        let env = PlayTable::new(&rs);
        let cam = Camera::gripper(&env, GRIPPER_SIZE.0, GRIPPER_SIZE.1);
        let parts: Vec<Option<Part>> = hits(&mut Renderer::new(), &env, &cam)
            .into_iter()
            .map(|h| h.map(|(c, _)| Part::from_user_data(env.scene().world.colliders[c].user_data)))
            .collect();
        let rows_of = |part| {
            let rows: Vec<usize> = (0..parts.len())
                .filter(|&i| parts[i] == Some(part))
                .map(|i| i / cam.width)
                .collect();
            rows
        };
        let fingers = rows_of(Part::Robot);
        assert!(
            !fingers.is_empty() && fingers.iter().all(|&y| y < cam.height / 2),
            "fingers at the top: {fingers:?}"
        );
        assert!(
            !rows_of(Part::RedBlock).is_empty(),
            "the block under the fingers in view"
        );
        // The palm is hidden: the top rows between the fingers see past the hand.
        let top_centre = parts[cam.width / 2];
        assert_ne!(top_centre, Some(Part::Robot));
    }

    #[test]
    fn renders_are_deterministic_and_reuse_the_target() {
        let env = PlayTable::new(&reset(true));
        let cam = static_cam();
        let mut r = Renderer::new();
        let a = r.render(&env, &cam);
        let mut b = RgbImage::new(1, 1);
        r.render_into(&env, &cam, &mut b);
        assert_eq!(a, b);
        let ptr = b.rgb.as_ptr();
        r.render_into(&env, &cam, &mut b);
        assert_eq!(a, b);
        assert_eq!(ptr, b.rgb.as_ptr(), "same-size renders keep the buffer");
        assert_eq!(
            Renderer::new().render(&PlayTable::new(&reset(true)), &cam),
            a
        );
    }

    #[test]
    fn shadows_darken_the_table_under_the_gripper() {
        let env = PlayTable::new(&reset(false));
        let cam = static_cam();
        let mut r = Renderer::new();
        let lit = {
            r.shadows = false;
            r.render(&env, &cam)
        };
        let shadowed = {
            r.shadows = true;
            r.render(&env, &cam)
        };
        // The desk-top point whose light ray passes through the centre of the palm, 5.5 cm
        // above the tool centre point.
        let palm = Vector::from_array(reset(false).tcp_pos) + Vector::Z * 0.055;
        let below = palm - light_dir() * ((palm.z - geometry::DESK_TOP_Z) / light_dir().z);
        let [x, y] = cam.project(below).unwrap();
        let (a, b) = (
            lit.pixel(x as usize, y as usize),
            shadowed.pixel(x as usize, y as usize),
        );
        assert!(b.iter().zip(a).all(|(b, a)| *b < a), "{a:?} -> {b:?}");
        assert_eq!(
            r.pick(&env, &cam, x as usize, y as usize),
            Some(Part::Table)
        );
    }

    #[test]
    fn camera_kinds_parse_by_name_and_build_their_cameras() {
        for kind in CameraKind::ALL {
            assert_eq!(kind.name().parse::<CameraKind>(), Ok(kind));
            assert_eq!(kind.to_string(), kind.name());
            assert_eq!(kind.feature(), format!("observation.images.{kind}"));
        }
        let err = "wrist".parse::<CameraKind>().unwrap_err();
        assert_eq!(err, "unknown camera 'wrist' (known: static, gripper)");
        let env = PlayTable::new(&reset(false));
        assert_eq!(
            CameraKind::Static.camera(&env, 16),
            Camera::static_calvin(16, 16)
        );
        assert_eq!(
            CameraKind::Gripper.camera(&env, 8),
            Camera::gripper(&env, 8, 8)
        );
    }

    #[test]
    fn rendered_frame_round_trips_through_png() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("frame.png");
        let env = PlayTable::new(&reset(false));
        let img = Renderer::new().render(&env, &Camera::static_calvin(8, 6));
        img.save_png(&path).unwrap();
        let back = RgbImage::from_png(&std::fs::read(&path).unwrap()).unwrap();
        assert_eq!(back, img);
        assert_eq!(
            std::fs::read_dir(dir.path()).unwrap().count(),
            1,
            "no temp file left"
        );
    }
}
