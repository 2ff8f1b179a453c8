//! The simulated scene's cameras: the table, the groove board with its groove, the DLO, the
//! arm's links from UR5e forward kinematics and the gripper's fingers, seen by a fixed `front`
//! camera and a wrist-mounted `hand` camera, at the sensors' 640×480 (the worker's pipeline then
//! resizes them to the policy's 160×120 exactly as it does a real camera's frames: a 5 mm DLO is
//! about one pixel wide at 160 px, and drawing it there directly would alias). Capsules with flat
//! shading and a depth buffer, but every pixel follows the simulated state, so the encoders see
//! the arm and the DLO move. The binary hands the frames to the worker as its camera source.
//!
//! On request a view also comes with the depth map a depth camera (a RealSense, MuJoCo's depth
//! render, both of which RMB records) would report: the z-depth of the surface each pixel shows,
//! ray-cast onto the same geometry (the table's and the boards' planes, the groove's floor, the
//! capsules of the DLO, the links and the fingers), 0 where nothing is hit. Asking for it never
//! changes the colours.
//!
//! With a DLO world ([`crate::dlo::World`]) the board, its groove and the DLO are the world's, and
//! the front camera looks at that board; without one a fixed crank board is drawn. All four
//! materials are drawn in the same colour by default: telling them apart from how they respond,
//! not from how they look, is the method's premise.

use nalgebra::{Isometry3, Point3, Vector3};
use rt_core::kinematics::Ur5eKinematics;

use crate::dlo::World;

/// The DLO's colour (the same for every material).
pub const DLO_COLOUR: [u8; 3] = [232, 122, 40];

/// One rendered frame: RGB, 8 bits per channel, rows top to bottom, pixels interleaved (HWC).
#[derive(Debug, Clone, PartialEq)]
pub struct Frame {
    /// Width, pixels.
    pub width: usize,
    /// Height, pixels.
    pub height: usize,
    /// `height · width · 3` bytes.
    pub rgb: Vec<u8>,
}

/// One rendered depth map, as a depth camera reports it: per pixel the distance along the
/// optical axis (z-depth, m) to the nearest surface, 0 where the ray meets nothing (a RealSense's
/// "no return"), rows top to bottom.
#[derive(Debug, Clone, PartialEq)]
pub struct DepthMap {
    /// Width, pixels.
    pub width: usize,
    /// Height, pixels.
    pub height: usize,
    /// `height · width` depths, m.
    pub metres: Vec<f32>,
}

impl DepthMap {
    /// The map at `width`×`height` by nearest sampling (each pixel takes the depth at its
    /// centre): a depth camera's own lower resolution, never a blend of a near edge with the
    /// surface behind it, which no camera would report.
    pub fn resize_nearest(&self, width: usize, height: usize) -> DepthMap {
        if (width, height) == (self.width, self.height) {
            return self.clone();
        }
        let at = |i: usize, to: usize, from: usize| ((2 * i + 1) * from / (2 * to)).min(from - 1);
        let mut metres = Vec::with_capacity(width * height);
        for y in 0..height {
            let row = at(y, height, self.height) * self.width;
            metres.extend((0..width).map(|x| self.metres[row + at(x, width, self.width)]));
        }
        DepthMap {
            width,
            height,
            metres,
        }
    }
}

/// How a drawn capsule's surface stands relative to its axis, for the depth map.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Surface {
    /// A solid tube (a link, a finger, the DLO): its near side is nearer than its axis by up to
    /// its radius.
    Tube,
    /// A channel cut into a surface (the groove): seen at the depth of its floor, this plane.
    Channel(Plane),
}

/// A plane in camera coordinates, `n·X = d`.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Plane {
    n: Vector3<f64>,
    d: f64,
}

impl Plane {
    /// The plane through three world points, seen from `cam`.
    fn through(cam: &Pinhole, p: [&Point3<f64>; 3]) -> Self {
        let c = p.map(|p| (cam.world_to_cam * p).coords);
        let n = (c[1] - c[0]).cross(&(c[2] - c[0]));
        Self { n, d: n.dot(&c[0]) }
    }

    /// The z-depth at which the ray through pixel (x, y) of a `w`×`h` image meets the plane,
    /// `X = z·((x − w/2)/f, (y − h/2)/f, 1)`; 0 where it meets it behind the camera or never.
    fn depth_at(&self, cam: &Pinhole, w: usize, h: usize, x: usize, y: usize) -> f64 {
        let z = self.d / self.n.dot(&cam.ray(w, h, x, y));
        if z.is_finite() && z > 0.0 { z } else { 0.0 }
    }
}

/// A pinhole camera.
#[derive(Debug, Clone, Copy)]
struct Pinhole {
    /// World → camera (camera looks along +z, x right, y down).
    world_to_cam: Isometry3<f64>,
    /// Focal length, pixels.
    f: f64,
}

impl Pinhole {
    fn look_at(eye: Point3<f64>, target: Point3<f64>, up: Vector3<f64>, f: f64) -> Self {
        // nalgebra's look_at_rh looks along −z with y up; flip to the vision convention.
        let view = Isometry3::look_at_rh(&eye, &target, &up);
        let flip = Isometry3::rotation(Vector3::x() * std::f64::consts::PI);
        Self {
            world_to_cam: flip * view,
            f,
        }
    }

    /// The ray through the centre of pixel (x, y) of a `w`×`h` image, in camera coordinates,
    /// scaled to z = 1 (so a distance along it is a z-depth).
    fn ray(&self, w: usize, h: usize, x: usize, y: usize) -> Vector3<f64> {
        Vector3::new(
            (x as f64 + 0.5 - w as f64 / 2.0) / self.f,
            (y as f64 + 0.5 - h as f64 / 2.0) / self.f,
            1.0,
        )
    }

    /// Pixel coordinates and depth of `p`, or None behind the camera.
    fn project(&self, p: &Point3<f64>, w: usize, h: usize) -> Option<(f64, f64, f64)> {
        let c = self.world_to_cam * p;
        (c.z > 0.02).then(|| {
            (
                w as f64 / 2.0 + self.f * c.x / c.z,
                h as f64 / 2.0 + self.f * c.y / c.z,
                c.z,
            )
        })
    }
}

/// Where the ray `t·ray` (from the camera's centre) first meets the capsule of radius `r`
/// around segment ab, as its `t`; None if it misses it or meets it behind the camera.
fn ray_capsule(ray: &Vector3<f64>, a: &Vector3<f64>, b: &Vector3<f64>, r: f64) -> Option<f64> {
    // The smaller root of A·t² + B·t + C = 0, if real and ahead.
    let first = |qa: f64, qb: f64, qc: f64| -> Option<f64> {
        let disc = qb * qb - 4.0 * qa * qc;
        (qa > 0.0 && disc >= 0.0)
            .then(|| (-qb - disc.sqrt()) / (2.0 * qa))
            .filter(|t| *t > 0.0)
    };
    let sphere = |c: &Vector3<f64>| first(ray.dot(ray), -2.0 * ray.dot(c), c.dot(c) - r * r);
    let axis = b - a;
    let len = axis.norm();
    let cylinder = (len > 0.0).then_some(()).and_then(|_| {
        let u = axis / len;
        // The ray and the offset of the camera's centre from a, less their parts along the axis.
        let dp = ray - ray.dot(&u) * u;
        let w0 = -a;
        let wp = w0 - w0.dot(&u) * u;
        let t = first(dp.dot(&dp), 2.0 * dp.dot(&wp), wp.dot(&wp) - r * r)?;
        let along = (t * ray - a).dot(&u);
        (0.0..=len).contains(&along).then_some(t)
    });
    [cylinder, sphere(a), sphere(b)]
        .into_iter()
        .flatten()
        .min_by(f64::total_cmp)
}

/// An RGB canvas with a depth buffer, and optionally the depth map a depth camera would report.
struct Canvas {
    w: usize,
    h: usize,
    rgb: Vec<u8>,
    /// Depth per pixel of what is drawn with depth (the capsules' axes), m: decides what hides
    /// what (f32: half the memory to clear and touch per frame).
    depth: Vec<f32>,
    /// The depth map, when asked for: the visible surface's z-depth per pixel, m, 0 for none.
    /// Kept apart from `depth` so that asking for it never changes the colours drawn.
    range: Option<Vec<f32>>,
    /// Per pixel, which capsule's exact ray cast its depth map value is (0: none, a plane's):
    /// each capsule is cast at a pixel once, however many of its pieces cover it.
    cast_by: Vec<u32>,
    /// The id the next capsule drawn gets.
    next_capsule: u32,
}

impl Canvas {
    fn new(w: usize, h: usize, sky: [u8; 3], with_range: bool) -> Self {
        Self {
            w,
            h,
            rgb: sky.repeat(w * h),
            depth: vec![f32::INFINITY; w * h],
            range: with_range.then(|| vec![0.0; w * h]),
            cast_by: if with_range {
                vec![0; w * h]
            } else {
                Vec::new()
            },
            next_capsule: 1,
        }
    }

    /// Draws pixel (x, y) at axis depth `z` in colour `c` if nothing nearer is there. `seen`
    /// gives the depth map's depth there (only called when a depth map is kept); `tube` is the
    /// id of the capsule whose exact ray cast that is, 0 for none: the colours go by the
    /// capsules' axes, which at the joints of a bent DLO can pick a segment whose surface lies
    /// inside its neighbour's, so where the pixel shows one object (one colour) the depth map
    /// keeps the nearest of its tubes' exact hits.
    fn plot(
        &mut self,
        x: isize,
        y: isize,
        z: f64,
        c: [u8; 3],
        tube: u32,
        seen: impl FnOnce() -> f64,
    ) {
        if x < 0 || y < 0 || x as usize >= self.w || y as usize >= self.h {
            return;
        }
        let i = y as usize * self.w + x as usize;
        let zf = z as f32;
        let won = zf < self.depth[i];
        let before = self.cast_by.get(i).copied().unwrap_or(0);
        // Whether the pixel already shows this same tube-drawn object (one colour).
        let same = tube != 0 && before != 0 && self.rgb[3 * i..3 * i + 3] == c;
        if won {
            self.depth[i] = zf;
            self.rgb[3 * i..3 * i + 3].copy_from_slice(&c);
        }
        // This capsule's cast is already there (another of its pieces covered the pixel).
        if tube != 0 && before == tube {
            return;
        }
        if let Some(r) = self.range.as_mut()
            && (won || same)
        {
            let v = seen().max(0.0) as f32;
            r[i] = if same { r[i].min(v) } else { v };
            self.cast_by[i] = tube;
        }
    }

    /// Fills the convex polygon `pts` (projected) as background: painted over earlier
    /// background, never over anything drawn with depth, and writing no depth itself (the table
    /// and the boards are flat and under everything else; one depth for a whole tilted board
    /// would hide a DLO lying on it).
    fn fill(&mut self, cam: &Pinhole, pts: &[Point3<f64>], c: [u8; 3]) {
        let proj: Option<Vec<_>> = pts.iter().map(|p| cam.project(p, self.w, self.h)).collect();
        let Some(proj) = proj else { return };
        let plane = (pts.len() >= 3).then(|| Plane::through(cam, [&pts[0], &pts[1], &pts[2]]));
        let (y0, y1) = proj
            .iter()
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), p| {
                (a.min(p.1), b.max(p.1))
            });
        for y in (y0.max(0.0) as usize)..=(y1.min(self.h as f64 - 1.0).max(0.0) as usize) {
            let yc = y as f64 + 0.5;
            let (mut xl, mut xr) = (f64::INFINITY, f64::NEG_INFINITY);
            for k in 0..proj.len() {
                let (a, b) = (proj[k], proj[(k + 1) % proj.len()]);
                if (a.1 <= yc) != (b.1 <= yc) {
                    let x = a.0 + (yc - a.1) / (b.1 - a.1) * (b.0 - a.0);
                    xl = xl.min(x);
                    xr = xr.max(x);
                }
            }
            if xl <= xr && xr >= 0.0 && xl <= self.w as f64 - 1.0 {
                // 1/z is linear across the image: n·ray / d, ray = ((x + ½ − w/2)/f, (y + ½ − h/2)/f, 1).
                let row = plane.map(|p| {
                    let ray = cam.ray(self.w, self.h, 0, y);
                    (
                        p.n.x / cam.f / p.d,
                        (p.n.x * ray.x + p.n.y * ray.y + p.n.z) / p.d,
                    )
                });
                for x in (xl.max(0.0) as usize)..=(xr.min(self.w as f64 - 1.0) as usize) {
                    let i = y * self.w + x;
                    if self.depth[i] == f32::INFINITY {
                        self.rgb[3 * i..3 * i + 3].copy_from_slice(&c);
                        if let (Some(r), Some((step, first))) = (self.range.as_mut(), row) {
                            let z = 1.0 / (first + step * x as f64);
                            r[i] = if z.is_finite() && z > 0.0 {
                                z as f32
                            } else {
                                0.0
                            };
                        }
                    }
                }
            }
        }
    }

    /// Draws the capsule of radius `radius_m` (m) around segment ab: every pixel whose centre
    /// lies within the projected radius of the projected segment, at the depth interpolated
    /// along it. The segment is cut into pieces about as long as they are wide, each filled over
    /// its own bounding box, so the work is proportional to the area drawn. `surface` says what
    /// the depth map sees there.
    #[allow(clippy::too_many_arguments)]
    fn line(
        &mut self,
        cam: &Pinhole,
        a: &Point3<f64>,
        b: &Point3<f64>,
        radius_m: f64,
        c: [u8; 3],
        surface: Surface,
    ) {
        let (Some(pa), Some(pb)) = (
            cam.project(a, self.w, self.h),
            cam.project(b, self.w, self.h),
        ) else {
            return;
        };
        let capsule = self.next_capsule;
        self.next_capsule += 1;
        // The axis in camera coordinates, for the depth map's ray casts.
        let axis = self
            .range
            .is_some()
            .then(|| ((cam.world_to_cam * a).coords, (cam.world_to_cam * b).coords));
        let limit = 0.25 * self.w.max(self.h) as f64;
        let ra = (cam.f * radius_m / pa.2).clamp(0.5, limit);
        let rb = (cam.f * radius_m / pb.2).clamp(0.5, limit);
        let len = ((pb.0 - pa.0).powi(2) + (pb.1 - pa.1).powi(2)).sqrt();
        let pieces = ((len / (2.0 * ra.min(rb)).max(2.0)).ceil() as usize).clamp(1, 4096);
        for k in 0..pieces {
            let (u0, u1) = (k as f64 / pieces as f64, (k + 1) as f64 / pieces as f64);
            let at = |u: f64| {
                (
                    pa.0 + u * (pb.0 - pa.0),
                    pa.1 + u * (pb.1 - pa.1),
                    pa.2 + u * (pb.2 - pa.2),
                    ra + u * (rb - ra),
                )
            };
            let (p0, p1) = (at(u0), at(u1));
            let r = p0.3.max(p1.3);
            let x0 = (p0.0.min(p1.0) - r).floor().max(0.0) as usize;
            let y0 = (p0.1.min(p1.1) - r).floor().max(0.0) as usize;
            let x1 = (p0.0.max(p1.0) + r).ceil().min(self.w as f64 - 1.0);
            let y1 = (p0.1.max(p1.1) + r).ceil().min(self.h as f64 - 1.0);
            if x1 < 0.0 || y1 < 0.0 {
                continue;
            }
            let (dx, dy) = (p1.0 - p0.0, p1.1 - p0.1);
            let d2 = (dx * dx + dy * dy).max(1e-12);
            for y in y0..=y1 as usize {
                let py = y as f64 + 0.5;
                for x in x0..=x1 as usize {
                    let px = x as f64 + 0.5;
                    let t = (((px - p0.0) * dx + (py - p0.1) * dy) / d2).clamp(0.0, 1.0);
                    let (qx, qy) = (p0.0 + t * dx, p0.1 + t * dy);
                    let rr = p0.3 + t * (p1.3 - p0.3);
                    let dist2 = (px - qx).powi(2) + (py - qy).powi(2);
                    if dist2 <= rr * rr {
                        let z = p0.2 + t * (p1.2 - p0.2);
                        let (w, h) = (self.w, self.h);
                        let tube = if surface == Surface::Tube { capsule } else { 0 };
                        self.plot(x as isize, y as isize, z, c, tube, || match surface {
                            // The capsule itself where the pixel's ray meets it; where the
                            // image-plane drawing covers a pixel whose ray just misses it (at
                            // its silhouette), the axis at that pixel (perspective-correct)
                            // less the radius.
                            Surface::Tube => {
                                let ray = cam.ray(w, h, x, y);
                                let (ca, cb) = axis.expect("kept with a depth map");
                                ray_capsule(&ray, &ca, &cb, radius_m).unwrap_or_else(|| {
                                    let u = u0 + t * (u1 - u0);
                                    1.0 / (1.0 / pa.2 + u * (1.0 / pb.2 - 1.0 / pa.2)) - radius_m
                                })
                            }
                            Surface::Channel(floor) => floor.depth_at(cam, w, h, x, y),
                        });
                    }
                }
            }
        }
    }
}

/// The renderer of the simulated scene's cameras.
#[derive(Debug, Clone)]
pub struct SceneRenderer {
    names: Vec<String>,
    kin: Ur5eKinematics,
    width: usize,
    height: usize,
    front_f: f64,
    hand_f: f64,
    front: Pinhole,
    dlo_colour: [u8; 3],
}

/// The cameras' sensor size, pixels (both streams of the real setup are 640×480).
pub const SENSOR_WIDTH: usize = 640;
/// See [`SENSOR_WIDTH`].
pub const SENSOR_HEIGHT: usize = 480;
/// The fixed camera's focal length at 640 px, pixels: a 60° horizontal field of view.
const FRONT_FOCAL: f64 = 560.0;
/// The wrist camera's focal length at 640 px, pixels: a 72° horizontal field of view (a short
/// close-range camera).
const HAND_FOCAL: f64 = 440.0;

/// The board's colour.
pub const BOARD_COLOUR: [u8; 3] = [225, 220, 205];
/// The groove's colour (its shadowed inside).
pub const GROOVE_COLOUR: [u8; 3] = [40, 40, 40];

/// A world's board outline in its frame, m: 70 × 45 cm from just behind the groove's start, so
/// that a DLO lying out straight from its fixed end stays on it.
pub const BOARD_OUTLINE: [[f64; 2]; 4] =
    [[-0.05, -0.15], [0.65, -0.15], [0.65, 0.30], [-0.05, 0.30]];

/// Board corners on the table, m (base frame).
const BOARD: [[f64; 2]; 4] = [[0.30, -0.25], [0.65, -0.25], [0.65, 0.25], [0.30, 0.25]];
/// The crank groove's centre line on the board, m.
const GROOVE: [[f64; 2]; 6] = [
    [0.35, -0.20],
    [0.35, -0.05],
    [0.55, -0.05],
    [0.55, 0.08],
    [0.40, 0.08],
    [0.40, 0.20],
];

impl SceneRenderer {
    /// `front` and `hand` at the sensors' 640×480, the TCP `tool_offset` from the flange (m).
    pub fn new(tool_offset: [f64; 3]) -> Self {
        Self::with_size(tool_offset, SENSOR_WIDTH, SENSOR_HEIGHT)
    }

    /// As [`SceneRenderer::new`] at `width`×`height` (the intrinsics scaled with the width: the
    /// same fields of view).
    pub fn with_size(tool_offset: [f64; 3], width: usize, height: usize) -> Self {
        let scale = width as f64 / SENSOR_WIDTH as f64;
        Self {
            names: vec!["front".into(), "hand".into()],
            kin: Ur5eKinematics::new(tool_offset),
            width,
            height,
            front_f: FRONT_FOCAL * scale,
            hand_f: HAND_FOCAL * scale,
            front: Pinhole::look_at(
                Point3::new(1.6, 0.0, 0.9),
                Point3::new(0.2, 0.0, 0.3),
                Vector3::z(),
                FRONT_FOCAL * scale,
            ),
            dlo_colour: DLO_COLOUR,
        }
    }

    /// Draws the DLO in `colour` instead of [`DLO_COLOUR`] (by default every material looks
    /// the same: the method's premise is telling them apart by how they respond).
    pub fn with_dlo_colour(mut self, colour: [u8; 3]) -> Self {
        self.dlo_colour = colour;
        self
    }

    /// The frame size, (width, height).
    pub fn size(&self) -> (usize, usize) {
        (self.width, self.height)
    }

    /// The fixed environment camera of a world: 0.9 m in front of its board (towards −y of the
    /// base) and 0.7 m above it, looking at the board's middle.
    fn front_for(&self, w: &World) -> Pinhole {
        let b = w.board();
        let pts = b.centreline.points();
        let n = pts.len() as f64;
        let (cx, cy) = pts
            .iter()
            .fold((0.0, 0.0), |(x, y), p| (x + p[0] / n, y + p[1] / n));
        let centre = b.to_base([cx, cy, 0.0]);
        let target = Point3::new(centre[0], centre[1], centre[2]);
        let eye = Point3::new(centre[0], centre[1] - 0.9, centre[2] + 0.7);
        Pinhole::look_at(eye, target, Vector3::z(), self.front_f)
    }

    /// The world's board, its groove and the DLO.
    fn draw_world(&self, c: &mut Canvas, cam: &Pinhole, w: &World) {
        let b = w.board();
        let pts = b.centreline.points();
        // The board's outline (board frame): wide enough for the whole DLO lying out straight.
        let corners: Vec<Point3<f64>> = BOARD_OUTLINE
            .iter()
            .map(|p| {
                let q = b.to_base([p[0], p[1], 0.0]);
                Point3::new(q[0], q[1], q[2])
            })
            .collect();
        c.fill(cam, &corners, BOARD_COLOUR);
        // The groove: a band of its width at its bottom (the DLO lying in it is in front).
        let bottom = -b.profile.depth;
        let floor = {
            let p = |x: f64, y: f64| {
                let q = b.to_base([x, y, bottom]);
                Point3::new(q[0], q[1], q[2])
            };
            Plane::through(cam, [&p(0.0, 0.0), &p(1.0, 0.0), &p(0.0, 1.0)])
        };
        for k in 0..pts.len() - 1 {
            let a = b.to_base([pts[k][0], pts[k][1], bottom]);
            let e = b.to_base([pts[k + 1][0], pts[k + 1][1], bottom]);
            c.line(
                cam,
                &Point3::new(a[0], a[1], a[2]),
                &Point3::new(e[0], e[1], e[2]),
                b.profile.half_width,
                GROOVE_COLOUR,
                Surface::Channel(floor),
            );
        }
        // The DLO: a tube of its radius along its nodes.
        let r = w.rod().params().radius();
        let nodes = w.rod().nodes();
        for pair in nodes.windows(2) {
            c.line(
                cam,
                &Point3::new(pair[0][0], pair[0][1], pair[0][2]),
                &Point3::new(pair[1][0], pair[1][1], pair[1][2]),
                r,
                self.dlo_colour,
                Surface::Tube,
            );
        }
    }

    /// Camera names, in the order of `which` in [`render`](Self::render).
    pub fn cameras(&self) -> &[String] {
        &self.names
    }

    /// Renders the scene at joint positions `q` and gripper opening `gripper` (0 open) through
    /// camera `which` (0 front, 1 hand), with the DLO world `world` on the table if there is one.
    pub fn render(&self, which: usize, q: &[f64; 6], gripper: f64, world: Option<&World>) -> Frame {
        self.draw(which, q, gripper, world, false).0
    }

    /// As [`render`](Self::render), with the depth map the same camera would report as a depth
    /// camera (its colours identical to `render`'s). The table and the boards are at their
    /// planes' depth, the DLO, the links and the fingers at their tubes' near sides, the groove
    /// at its floor's depth across its width (its inclined walls are not modelled), and what
    /// no surface meets (above the horizon) is 0.
    pub fn render_with_depth(
        &self,
        which: usize,
        q: &[f64; 6],
        gripper: f64,
        world: Option<&World>,
    ) -> (Frame, DepthMap) {
        let (frame, depth) = self.draw(which, q, gripper, world, true);
        (frame, depth.expect("asked for"))
    }

    /// Camera `which`'s vertical field of view, degrees (what RMB stores as
    /// `<camera>_depth_image_fovy`, from which a point cloud is made from the depth map).
    pub fn fovy_degrees(&self, which: usize) -> f64 {
        let f = if which == 0 {
            self.front_f
        } else {
            self.hand_f
        };
        (2.0 * (self.height as f64 / 2.0 / f).atan()).to_degrees()
    }

    /// Camera `which` (0 front, 1 hand) with the arm's flange at `flange`.
    fn camera(&self, which: usize, flange: &Isometry3<f64>, world: Option<&World>) -> Pinhole {
        if which == 0 {
            match world {
                Some(w) => self.front_for(w),
                None => self.front,
            }
        } else {
            // On the wrist, 7 cm off the tool axis beside the finger plane, looking along the
            // tool at the work 0.5 m ahead (the fingers stay at the image's edge). It sits on the
            // side the DLO leaves towards its fixed end (the flange's −y is the base's −x when
            // the tool points down, along the boards' grooves), so the fingers do not hide it.
            let eye = flange * Point3::new(0.0, -0.07, 0.0);
            let target = flange * Point3::new(0.0, 0.0, 0.5);
            Pinhole::look_at(eye, target, flange * Vector3::x(), self.hand_f)
        }
    }

    fn draw(
        &self,
        which: usize,
        q: &[f64; 6],
        gripper: f64,
        world: Option<&World>,
        with_depth: bool,
    ) -> (Frame, Option<DepthMap>) {
        let links = self.kin.link_frames(q);
        let flange = links[5];
        let cam = self.camera(which, &flange, world);
        let mut c = Canvas::new(self.width, self.height, [178, 190, 205], with_depth);
        let on_table = |x: f64, y: f64, z: f64| Point3::new(x, y, z);
        c.fill(
            &cam,
            &[
                on_table(-0.6, -1.0, 0.0),
                on_table(1.2, -1.0, 0.0),
                on_table(1.2, 1.0, 0.0),
                on_table(-0.6, 1.0, 0.0),
            ],
            [120, 96, 72],
        );
        match world {
            Some(w) => self.draw_world(&mut c, &cam, w),
            None => {
                let board: Vec<Point3<f64>> =
                    BOARD.iter().map(|p| on_table(p[0], p[1], 0.002)).collect();
                c.fill(&cam, &board, BOARD_COLOUR);
                let floor = Plane::through(
                    &cam,
                    [
                        &on_table(0.0, 0.0, 0.004),
                        &on_table(1.0, 0.0, 0.004),
                        &on_table(0.0, 1.0, 0.004),
                    ],
                );
                for k in 0..GROOVE.len() - 1 {
                    let (a, b) = (GROOVE[k], GROOVE[k + 1]);
                    c.line(
                        &cam,
                        &on_table(a[0], a[1], 0.004),
                        &on_table(b[0], b[1], 0.004),
                        0.006,
                        GROOVE_COLOUR,
                        Surface::Channel(floor),
                    );
                }
            }
        }
        // The arm: base column, then each link between successive frame origins.
        let mut prev = Point3::new(0.0, 0.0, 0.0);
        for (i, f) in links.iter().enumerate() {
            let p = f * Point3::origin();
            let shade = [70 + 20 * i as u8, 110, 160];
            c.line(&cam, &prev, &p, 0.045, shade, Surface::Tube);
            prev = p;
        }
        // Gripper: palm and two fingers whose gap follows the command (85 mm stroke).
        let gap = 0.0425 * (1.0 - gripper.clamp(0.0, 1.0));
        let palm = flange * Point3::new(0.0, 0.0, 0.08);
        for side in [-1.0, 1.0] {
            let base = flange * Point3::new(side * (gap + 0.01), 0.0, 0.08);
            let tip = flange * Point3::new(side * (gap + 0.005), 0.0, self.kin.tool_offset.z);
            c.line(&cam, &palm, &base, 0.012, [30, 30, 30], Surface::Tube);
            c.line(&cam, &base, &tip, 0.008, [30, 30, 30], Surface::Tube);
        }
        c.line(&cam, &prev, &palm, 0.03, [50, 50, 55], Surface::Tube);
        let depth = c.range.map(|metres| DepthMap {
            width: self.width,
            height: self.height,
            metres,
        });
        (
            Frame {
                width: self.width,
                height: self.height,
                rgb: c.rgb,
            },
            depth,
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use dlo_config::{Material, Task};

    use crate::dlo::world::EpisodeStart;

    const TOOL: [f64; 3] = [0.0, 0.0, 0.15];

    /// The world point that pixel (x, y) at depth `z` is, through `cam`.
    fn unproject(cam: &Pinhole, w: usize, h: usize, x: usize, y: usize, z: f64) -> Point3<f64> {
        let c = Point3::new(
            (x as f64 + 0.5 - w as f64 / 2.0) / cam.f * z,
            (y as f64 + 0.5 - h as f64 / 2.0) / cam.f * z,
            z,
        );
        cam.world_to_cam.inverse() * c
    }

    /// Distance from `p` to the polyline through `nodes`.
    fn to_polyline(p: &Point3<f64>, nodes: &[[f64; 3]]) -> f64 {
        nodes
            .windows(2)
            .map(|s| {
                let (a, b) = (Vector3::from(s[0]), Vector3::from(s[1]));
                let t = ((p.coords - a).dot(&(b - a)) / (b - a).norm_squared()).clamp(0.0, 1.0);
                (p.coords - (a + t * (b - a))).norm()
            })
            .fold(f64::INFINITY, f64::min)
    }

    #[test]
    fn the_depth_map_leaves_the_colours_as_they_are() {
        let cam = SceneRenderer::new(TOOL);
        let home = rt_core::robot::virtual_ur5e::VirtualUr5e::home();
        let s = EpisodeStart::find(Task::C, Material::Cotton, 3, TOOL, home).expect("reachable");
        let world = World::new(Task::C, Material::Cotton, 3, s.tcp, s.tool_z);
        for which in 0..2 {
            for w in [None, Some(&world)] {
                let plain = cam.render(which, &s.q, 1.0, w);
                let (with, depth) = cam.render_with_depth(which, &s.q, 1.0, w);
                assert_eq!(plain, with, "camera {which}");
                assert_eq!(depth.metres.len(), 640 * 480);
                assert_eq!((depth.width, depth.height), (640, 480));
            }
        }
    }

    /// Every pixel's depth, back through the camera, lands on the surface its colour says it
    /// sees: the table's and the board's planes, the groove's floor, the DLO's tube; the sky
    /// reports nothing.
    #[test]
    fn every_pixel_of_the_depth_map_lies_on_the_surface_it_shows() {
        let r = SceneRenderer::new(TOOL);
        let home = rt_core::robot::virtual_ur5e::VirtualUr5e::home();
        for task in Task::ALL {
            let m = Material::ThickAcrylic;
            let s = EpisodeStart::find(task, m, 5, TOOL, home).expect("reachable");
            let world = World::new(task, m, 5, s.tcp, s.tool_z);
            for which in 0..2 {
                let flange = r.kin.link_frames(&s.q)[5];
                let cam = r.camera(which, &flange, Some(&world));
                let (f, d) = r.render_with_depth(which, &s.q, 1.0, Some(&world));
                let board = world.board();
                let radius = world.rod().params().radius();
                let (mut seen, mut worst_dlo, mut dlo_offs) = ([0usize; 5], 0.0f64, Vec::new());
                for y in 0..f.height {
                    for x in 0..f.width {
                        let i = y * f.width + x;
                        let colour = [f.rgb[3 * i], f.rgb[3 * i + 1], f.rgb[3 * i + 2]];
                        let z = d.metres[i] as f64;
                        let p = unproject(&cam, f.width, f.height, x, y, z);
                        let on_board = board.to_board([p.x, p.y, p.z]);
                        match colour {
                            [178, 190, 205] => {
                                assert_eq!(z, 0.0, "sky at ({x}, {y})");
                                seen[0] += 1;
                            }
                            [120, 96, 72] => {
                                assert!(p.z.abs() < 1e-4, "table at ({x}, {y}): z {}", p.z);
                                seen[1] += 1;
                            }
                            BOARD_COLOUR => {
                                assert!(on_board[2].abs() < 1e-4, "board ({x}, {y}): {on_board:?}");
                                seen[2] += 1;
                            }
                            GROOVE_COLOUR => {
                                let below = on_board[2] + board.profile.depth;
                                assert!(below.abs() < 1e-3, "groove ({x}, {y}): {below}");
                                seen[3] += 1;
                            }
                            c if c == DLO_COLOUR => {
                                let off = to_polyline(&p, world.rod().nodes()) - radius;
                                // In pixels of this depth (a pixel is z/f wide there).
                                let px = off.abs() / (z / cam.f);
                                worst_dlo = worst_dlo.max(px);
                                dlo_offs.push(px);
                                seen[4] += 1;
                            }
                            _ => {}
                        }
                    }
                }
                // Both views see the board and the DLO; the front view the table, the sky and
                // the groove too.
                let wanted: &[usize] = if which == 0 {
                    &[0, 1, 2, 3, 4]
                } else {
                    &[2, 4]
                };
                assert!(
                    wanted.iter().all(|&k| seen[k] > 100),
                    "{task:?} camera {which}: pixels seen (sky, table, board, groove, DLO) {seen:?}"
                );
                // On the tube's surface: the depth map ray-casts the capsules, so what is left is
                // float32 rounding (a 20th of a pixel at most; its width at that depth is z/f).
                dlo_offs.sort_by(f64::total_cmp);
                let median = dlo_offs[dlo_offs.len() / 2];
                assert!(
                    worst_dlo < 0.05,
                    "{task:?} camera {which}: a DLO pixel {worst_dlo} pixels off its surface"
                );
                assert!(
                    median < 1e-3,
                    "{task:?} camera {which}: the median DLO pixel {median} pixels off"
                );
            }
        }
    }

    #[test]
    fn a_depth_map_is_resized_by_taking_the_depth_at_each_pixels_centre() {
        let d = DepthMap {
            width: 4,
            height: 2,
            metres: vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0],
        };
        // Halved: each output pixel's centre lies in the second of its two source pixels.
        let h = d.resize_nearest(2, 1);
        assert_eq!(
            (h.width, h.height, h.metres.clone()),
            (2, 1, vec![6.0, 8.0])
        );
        // Doubled: each source pixel twice in each direction.
        let u = d.resize_nearest(8, 4);
        assert_eq!(&u.metres[..8], &[1.0, 1.0, 2.0, 2.0, 3.0, 3.0, 4.0, 4.0]);
        assert_eq!(&u.metres[24..], &[5.0, 5.0, 6.0, 6.0, 7.0, 7.0, 8.0, 8.0]);
        assert_eq!(d.resize_nearest(4, 2), d);
    }

    #[test]
    fn the_fields_of_view_are_the_cameras_and_keep_with_the_size() {
        let r = SceneRenderer::new(TOOL);
        assert!((r.fovy_degrees(0) - 2.0 * (240.0f64 / 560.0).atan().to_degrees()).abs() < 1e-12);
        assert!((r.fovy_degrees(1) - 2.0 * (240.0f64 / 440.0).atan().to_degrees()).abs() < 1e-12);
        let small = SceneRenderer::with_size(TOOL, 160, 120);
        for which in 0..2 {
            assert!((small.fovy_degrees(which) - r.fovy_degrees(which)).abs() < 1e-12);
        }
    }
}
