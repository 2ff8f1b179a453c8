//! The simulated scene's cameras: the table, the groove board with its groove, the DLO, the
//! arm's links from UR5e forward kinematics and the gripper's fingers, seen by a fixed `front`
//! camera and a wrist-mounted `hand` camera, at the sensors' 640×480 (the worker's pipeline then
//! resizes them to the policy's 160×120 exactly as it does a real camera's frames: a 5 mm DLO is
//! about one pixel wide at 160 px, and drawing it there directly would alias). Capsules with flat
//! shading and a depth buffer, but every pixel follows the simulated state, so the encoders see
//! the arm and the DLO move. The binary hands the frames to the worker as its camera source.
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

/// An RGB canvas with a depth buffer.
struct Canvas {
    w: usize,
    h: usize,
    rgb: Vec<u8>,
    /// Depth per pixel, m (f32: half the memory to clear and touch per frame).
    depth: Vec<f32>,
}

impl Canvas {
    fn new(w: usize, h: usize, sky: [u8; 3]) -> Self {
        Self {
            w,
            h,
            rgb: sky.repeat(w * h),
            depth: vec![f32::INFINITY; w * h],
        }
    }

    fn plot(&mut self, x: isize, y: isize, z: f64, c: [u8; 3]) {
        if x < 0 || y < 0 || x as usize >= self.w || y as usize >= self.h {
            return;
        }
        let i = y as usize * self.w + x as usize;
        let z = z as f32;
        if z < self.depth[i] {
            self.depth[i] = z;
            self.rgb[3 * i..3 * i + 3].copy_from_slice(&c);
        }
    }

    /// Fills the convex polygon `pts` (projected) as background: painted over earlier
    /// background, never over anything drawn with depth, and writing no depth itself (the table
    /// and the boards are flat and under everything else; one depth for a whole tilted board
    /// would hide a DLO lying on it).
    fn fill(&mut self, cam: &Pinhole, pts: &[Point3<f64>], c: [u8; 3]) {
        let proj: Option<Vec<_>> = pts.iter().map(|p| cam.project(p, self.w, self.h)).collect();
        let Some(proj) = proj else { return };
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
                for x in (xl.max(0.0) as usize)..=(xr.min(self.w as f64 - 1.0) as usize) {
                    let i = y * self.w + x;
                    if self.depth[i] == f32::INFINITY {
                        self.rgb[3 * i..3 * i + 3].copy_from_slice(&c);
                    }
                }
            }
        }
    }

    /// Draws the capsule of radius `radius_m` (m) around segment ab: every pixel whose centre
    /// lies within the projected radius of the projected segment, at the depth interpolated
    /// along it. The segment is cut into pieces about as long as they are wide, each filled over
    /// its own bounding box, so the work is proportional to the area drawn.
    fn line(&mut self, cam: &Pinhole, a: &Point3<f64>, b: &Point3<f64>, radius_m: f64, c: [u8; 3]) {
        let (Some(pa), Some(pb)) = (
            cam.project(a, self.w, self.h),
            cam.project(b, self.w, self.h),
        ) else {
            return;
        };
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
                    if (px - qx).powi(2) + (py - qy).powi(2) <= rr * rr {
                        self.plot(x as isize, y as isize, p0.2 + t * (p1.2 - p0.2), c);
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
        for k in 0..pts.len() - 1 {
            let a = b.to_base([pts[k][0], pts[k][1], bottom]);
            let e = b.to_base([pts[k + 1][0], pts[k + 1][1], bottom]);
            c.line(
                cam,
                &Point3::new(a[0], a[1], a[2]),
                &Point3::new(e[0], e[1], e[2]),
                b.profile.half_width,
                GROOVE_COLOUR,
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
        let links = self.kin.link_frames(q);
        let flange = links[5];
        let cam = if which == 0 {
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
        };
        let mut c = Canvas::new(self.width, self.height, [178, 190, 205]);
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
                for k in 0..GROOVE.len() - 1 {
                    let (a, b) = (GROOVE[k], GROOVE[k + 1]);
                    c.line(
                        &cam,
                        &on_table(a[0], a[1], 0.004),
                        &on_table(b[0], b[1], 0.004),
                        0.006,
                        GROOVE_COLOUR,
                    );
                }
            }
        }
        // The arm: base column, then each link between successive frame origins.
        let mut prev = Point3::new(0.0, 0.0, 0.0);
        for (i, f) in links.iter().enumerate() {
            let p = f * Point3::origin();
            let shade = [70 + 20 * i as u8, 110, 160];
            c.line(&cam, &prev, &p, 0.045, shade);
            prev = p;
        }
        // Gripper: palm and two fingers whose gap follows the command (85 mm stroke).
        let gap = 0.0425 * (1.0 - gripper.clamp(0.0, 1.0));
        let palm = flange * Point3::new(0.0, 0.0, 0.08);
        for side in [-1.0, 1.0] {
            let base = flange * Point3::new(side * (gap + 0.01), 0.0, 0.08);
            let tip = flange * Point3::new(side * (gap + 0.005), 0.0, self.kin.tool_offset.z);
            c.line(&cam, &palm, &base, 0.012, [30, 30, 30]);
            c.line(&cam, &base, &tip, 0.008, [30, 30, 30]);
        }
        c.line(&cam, &prev, &palm, 0.03, [50, 50, 55]);
        Frame {
            width: self.width,
            height: self.height,
            rgb: c.rgb,
        }
    }
}
