//! The groove boards: a flat board whose top is z = 0 in its own frame, with a groove cut along
//! a planar centreline (the crank of task C, the S of tasks SV and SH), and its analytic signed
//! distance for contact.
//!
//! The groove's cross-section is the same all along: a circular bottom with inclined walls, 14 mm
//! wide at the top and 10 mm deep (the thickest DLO, the 8 mm silicone tube, sits below the top),
//! walls 10° from vertical. A point's distance to the board is the 2-D distance, in the plane of
//! (distance to the centreline, height), to that profile: exact on the top, the walls and the
//! bottom where the centreline is straight, and a close bound in the corners. The centreline's
//! ends round the groove off (the distance to a finite polyline), so it is closed at both ends.
//!
//! The real boards' dimensions are not published; these are stated assumptions (docs/dlo_world.md).

use super::rod::{LOCALE_MARGIN, Locale, Obstacle, Vec3};

/// The groove's cross-section.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Profile {
    /// Half the width at the board's top, m.
    pub half_width: f64,
    /// Depth below the top, m.
    pub depth: f64,
    /// Angle of the walls from vertical, rad.
    pub wall_angle: f64,
    /// Radius of the circular bottom (derived: the walls are tangent to it), m.
    bottom_radius: f64,
    /// Where the wall meets the bottom, (distance from the centreline, height), m.
    tangent: [f64; 2],
}

impl Profile {
    /// A profile `2·half_width` wide at the top, `depth` deep, walls `wall_angle` from vertical
    /// tangent to a circular bottom. None when the walls would cross before the bottom.
    pub fn new(half_width: f64, depth: f64, wall_angle: f64) -> Option<Self> {
        let (s, c, t) = (wall_angle.sin(), wall_angle.cos(), wall_angle.tan());
        let radius = (half_width - depth * t) * c / (1.0 - s);
        if !(radius > 0.0 && radius.is_finite() && radius < depth) {
            return None;
        }
        let centre_z = -depth + radius;
        Some(Self {
            half_width,
            depth,
            wall_angle,
            bottom_radius: radius,
            tangent: [radius * c, centre_z - radius * s],
        })
    }

    /// The boards' profile: 14 mm wide, 10 mm deep, walls 10° from vertical.
    pub fn standard() -> Self {
        Self::new(0.007, 0.010, 10f64.to_radians()).expect("a valid profile")
    }

    /// Radius of the circular bottom, m.
    pub fn bottom_radius(&self) -> f64 {
        self.bottom_radius
    }

    /// Height of the surface at distance `d` from the centreline (0 on the top).
    pub fn surface(&self, d: f64) -> f64 {
        let d = d.abs();
        let [dt, zt] = self.tangent;
        if d >= self.half_width {
            0.0
        } else if d >= dt {
            zt - (d - dt) * zt / (self.half_width - dt)
        } else {
            let cz = -self.depth + self.bottom_radius;
            cz - (self.bottom_radius.powi(2) - d * d).max(0.0).sqrt()
        }
    }

    /// Signed distance of (d, z) to the profile (d ≥ 0 the distance to the centreline; negative
    /// inside the wood) and the outward unit normal in the (d, z) plane.
    pub fn distance(&self, d: f64, z: f64) -> (f64, [f64; 2]) {
        let d = d.abs();
        let [dt, zt] = self.tangent;
        let w = self.half_width;
        let mut best = f64::INFINITY;
        let mut at = [0.0, 0.0];
        let mut consider = |q: [f64; 2]| {
            let dist = ((d - q[0]).powi(2) + (z - q[1]).powi(2)).sqrt();
            if dist < best {
                best = dist;
                at = q;
            }
        };
        // The top, d ≥ w.
        consider([d.max(w), 0.0]);
        // The wall, from the tangent point to the top's edge.
        let (ex, ez) = (w - dt, -zt);
        let u = (((d - dt) * ex + (z - zt) * ez) / (ex * ex + ez * ez)).clamp(0.0, 1.0);
        consider([dt + u * ex, zt + u * ez]);
        // The bottom arc, between its lowest point and the tangent point.
        let cz = -self.depth + self.bottom_radius;
        let (ux, uz) = (d, z - cz);
        // Within the arc's sector (from straight down to the tangent point, d ≥ 0): on the
        // bottom's side of the ray through the tangent point.
        if ux * (zt - cz) - uz * dt >= 0.0 {
            let r = (ux * ux + uz * uz).sqrt().max(1e-15);
            consider([
                ux / r * self.bottom_radius,
                cz + uz / r * self.bottom_radius,
            ]);
        } else {
            consider([dt, zt]);
            consider([0.0, cz - self.bottom_radius]);
        }
        let inside = z < self.surface(d);
        let (nx, nz) = if best > 1e-12 {
            ((d - at[0]) / best, (z - at[1]) / best)
        } else {
            (0.0, 1.0)
        };
        if inside {
            (-best, [-nx, -nz])
        } else {
            (best, [nx, nz])
        }
    }
}

/// A planar polyline (board frame, m) with its arclength, and a bucket grid that finds the
/// segments near a point without looking at all of them.
#[derive(Debug, Clone)]
pub struct Centreline {
    points: Vec<[f64; 2]>,
    arclength: Vec<f64>,
    grid: Buckets,
}

/// Which segments lie within `reach` of each cell of a grid over the centreline's surroundings.
#[derive(Debug, Clone)]
struct Buckets {
    origin: [f64; 2],
    cell: f64,
    cols: usize,
    rows: usize,
    reach: f64,
    /// Per cell, a range into `segments`.
    ranges: Vec<(u32, u32)>,
    segments: Vec<u32>,
}

/// The closest point of a centreline to a query point.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Closest {
    /// 2-D distance, m.
    pub distance: f64,
    /// The closest point, board frame, m.
    pub point: [f64; 2],
    /// Its arclength from the centreline's start, m.
    pub arclength: f64,
    /// The segment it lies on.
    pub segment: usize,
}

/// The squared distance from `p` to segment ab, the closest point and its parameter on ab.
fn closest_on_segment(p: [f64; 2], a: [f64; 2], b: [f64; 2]) -> (f64, [f64; 2], f64) {
    let (ex, ey) = (b[0] - a[0], b[1] - a[1]);
    let len2 = ex * ex + ey * ey;
    let u = if len2 > 0.0 {
        (((p[0] - a[0]) * ex + (p[1] - a[1]) * ey) / len2).clamp(0.0, 1.0)
    } else {
        0.0
    };
    let q = [a[0] + u * ex, a[1] + u * ey];
    ((p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2), q, u)
}

impl Centreline {
    /// A centreline through `points`, queried exactly within `reach` of it.
    pub fn new(points: Vec<[f64; 2]>, reach: f64) -> Self {
        let mut arclength = vec![0.0; points.len()];
        for i in 1..points.len() {
            let (a, b) = (points[i - 1], points[i]);
            arclength[i] =
                arclength[i - 1] + ((b[0] - a[0]).powi(2) + (b[1] - a[1]).powi(2)).sqrt();
        }
        let grid = Buckets::new(&points, reach);
        Self {
            points,
            arclength,
            grid,
        }
    }

    /// Its points.
    pub fn points(&self) -> &[[f64; 2]] {
        &self.points
    }

    /// Its length, m.
    pub fn length(&self) -> f64 {
        *self.arclength.last().unwrap_or(&0.0)
    }

    /// The point at arclength `s` (clamped to the ends) and the unit tangent there.
    pub fn at(&self, s: f64) -> ([f64; 2], [f64; 2]) {
        let s = s.clamp(0.0, self.length());
        let i = match self.arclength.binary_search_by(|v| v.total_cmp(&s)) {
            Ok(i) => i.min(self.points.len() - 2),
            Err(i) => i.saturating_sub(1).min(self.points.len() - 2),
        };
        let (a, b) = (self.points[i], self.points[i + 1]);
        let seg = self.arclength[i + 1] - self.arclength[i];
        let u = if seg > 0.0 {
            (s - self.arclength[i]) / seg
        } else {
            0.0
        };
        let t = [
            (b[0] - a[0]) / seg.max(1e-15),
            (b[1] - a[1]) / seg.max(1e-15),
        ];
        ([a[0] + u * (b[0] - a[0]), a[1] + u * (b[1] - a[1])], t)
    }

    /// The closest point within the reach it was built with (None: farther).
    pub fn closest(&self, p: [f64; 2]) -> Option<Closest> {
        self.closest_segment(p).map(|k| self.closest_near(p, k, 0))
    }

    /// The index of the segment closest to `p`, within the reach it was built with.
    pub fn closest_segment(&self, p: [f64; 2]) -> Option<usize> {
        let mut best: Option<(f64, usize)> = None;
        for &k in self.grid.candidates(p) {
            let k = k as usize;
            let (d2, _, _) = closest_on_segment(p, self.points[k], self.points[k + 1]);
            if best.is_none_or(|b| d2 < b.0) {
                best = Some((d2, k));
            }
        }
        best.filter(|b| b.0 <= self.grid.reach * self.grid.reach)
            .map(|b| b.1)
    }

    /// The closest point near segment `k`: from it, along the centreline in each direction
    /// while the distance keeps falling, at most `window` segments away.
    pub fn closest_near(&self, p: [f64; 2], k: usize, window: usize) -> Closest {
        let last = self.points.len() - 2;
        let k = k.min(last);
        let at = |j: usize| {
            let (d2, q, u) = closest_on_segment(p, self.points[j], self.points[j + 1]);
            (d2, j, q, u)
        };
        let mut best = at(k);
        let mut j = k;
        while j > 0 && k - j < window {
            let c = at(j - 1);
            if c.0 >= best.0 {
                break;
            }
            best = c;
            j -= 1;
        }
        let mut j = k;
        while j < last && j - k < window {
            let c = at(j + 1);
            if c.0 >= best.0 {
                break;
            }
            best = c;
            j += 1;
        }
        let (d2, j, q, u) = best;
        Closest {
            distance: d2.sqrt(),
            point: q,
            arclength: self.arclength[j] + u * (self.arclength[j + 1] - self.arclength[j]),
            segment: j,
        }
    }

    /// The closest point by looking at every segment (the reference the grid is tested against).
    pub fn closest_exhaustive(&self, p: [f64; 2]) -> Closest {
        let mut best = Closest {
            distance: f64::INFINITY,
            point: self.points[0],
            arclength: 0.0,
            segment: 0,
        };
        for k in 0..self.points.len() - 1 {
            let (d2, q, u) = closest_on_segment(p, self.points[k], self.points[k + 1]);
            let d = d2.sqrt();
            if d < best.distance {
                best = Closest {
                    distance: d,
                    point: q,
                    arclength: self.arclength[k] + u * (self.arclength[k + 1] - self.arclength[k]),
                    segment: k,
                };
            }
        }
        best
    }
}

impl Buckets {
    fn new(points: &[[f64; 2]], reach: f64) -> Self {
        let cell = 0.005;
        let (mut lo, mut hi) = ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]);
        for p in points {
            for ax in 0..2 {
                lo[ax] = lo[ax].min(p[ax]);
                hi[ax] = hi[ax].max(p[ax]);
            }
        }
        let origin = [lo[0] - reach - cell, lo[1] - reach - cell];
        let cols = (((hi[0] + reach + cell) - origin[0]) / cell).ceil() as usize + 1;
        let rows = (((hi[1] + reach + cell) - origin[1]) / cell).ceil() as usize + 1;
        let mut lists: Vec<Vec<u32>> = vec![Vec::new(); cols * rows];
        for k in 0..points.len().saturating_sub(1) {
            let (a, b) = (points[k], points[k + 1]);
            // Every cell whose square comes within `reach` of the segment's bounding box.
            let x0 = ((a[0].min(b[0]) - reach - origin[0]) / cell)
                .floor()
                .max(0.0) as usize;
            let x1 = ((a[0].max(b[0]) + reach - origin[0]) / cell).floor() as usize;
            let y0 = ((a[1].min(b[1]) - reach - origin[1]) / cell)
                .floor()
                .max(0.0) as usize;
            let y1 = ((a[1].max(b[1]) + reach - origin[1]) / cell).floor() as usize;
            for y in y0..=y1.min(rows - 1) {
                for x in x0..=x1.min(cols - 1) {
                    lists[y * cols + x].push(k as u32);
                }
            }
        }
        let mut ranges = Vec::with_capacity(lists.len());
        let mut segments = Vec::new();
        for l in lists {
            let start = segments.len() as u32;
            segments.extend_from_slice(&l);
            ranges.push((start, segments.len() as u32));
        }
        Self {
            origin,
            cell,
            cols,
            rows,
            reach,
            ranges,
            segments,
        }
    }

    fn candidates(&self, p: [f64; 2]) -> &[u32] {
        let x = (p[0] - self.origin[0]) / self.cell;
        let y = (p[1] - self.origin[1]) / self.cell;
        // Truncation is the floor for the non-negative values that get past this test.
        if !(x >= 0.0 && y >= 0.0) || x as usize >= self.cols || y as usize >= self.rows {
            return &[];
        }
        let (a, b) = self.ranges[y as usize * self.cols + x as usize];
        &self.segments[a as usize..b as usize]
    }
}

/// A board: its pose in the robot's base frame and its groove.
#[derive(Debug, Clone)]
pub struct Board {
    /// The board frame's origin (on its top face) in the base frame, m.
    origin: Vec3,
    /// Rotation of the board frame about the base frame's z axis, rad.
    yaw: f64,
    /// sin and cos of `yaw`.
    rotation: (f64, f64),
    /// The groove's cross-section.
    pub profile: Profile,
    /// The groove's centreline, board frame.
    pub centreline: Centreline,
}

/// How far from the centreline the groove's distance is computed exactly; beyond it the
/// surface within any DLO's radius is the flat top (half the groove's width, the thickest DLO's
/// radius, and the margin a sample may move within a step).
const GROOVE_REACH: f64 = 0.007 + 0.004 + LOCALE_MARGIN;

impl Board {
    /// A board at `origin`/`yaw` with the standard profile along `centreline` (board frame, m).
    pub fn new(origin: Vec3, yaw: f64, centreline: Vec<[f64; 2]>) -> Self {
        Self {
            origin,
            yaw,
            rotation: yaw.sin_cos(),
            profile: Profile::standard(),
            centreline: Centreline::new(centreline, GROOVE_REACH),
        }
    }

    /// The board frame's origin in the base frame, m.
    pub fn origin(&self) -> Vec3 {
        self.origin
    }

    /// The board frame's rotation about the base frame's z axis, rad.
    pub fn yaw(&self) -> f64 {
        self.yaw
    }

    /// A base-frame point in the board frame.
    pub fn to_board(&self, p: Vec3) -> Vec3 {
        let (s, c) = self.rotation;
        let (dx, dy) = (p[0] - self.origin[0], p[1] - self.origin[1]);
        [c * dx + s * dy, -s * dx + c * dy, p[2] - self.origin[2]]
    }

    /// A board-frame point in the base frame.
    pub fn to_base(&self, p: Vec3) -> Vec3 {
        let (s, c) = self.rotation;
        [
            self.origin[0] + c * p[0] - s * p[1],
            self.origin[1] + s * p[0] + c * p[1],
            self.origin[2] + p[2],
        ]
    }

    /// A board-frame direction in the base frame.
    pub fn dir_to_base(&self, v: Vec3) -> Vec3 {
        let (s, c) = self.rotation;
        [c * v[0] - s * v[1], s * v[0] + c * v[1], v[2]]
    }
}

/// The locale of a point over the flat top, away from the groove.
const FLAT_TOP: Locale = Locale(u32::MAX);

/// Segments on each side of a located one that a pass still looks at (the arcs' segments are
/// 2 mm, so ±8 mm of centreline: more than a sample moves in a step).
const LOCALE_WINDOW: usize = 4;

impl Board {
    /// The groove's contribution at board-frame point `q` whose closest centreline point is `c`.
    fn groove_distance(&self, q: Vec3, c: Closest) -> (f64, Vec3) {
        let (phi, [nd, nz]) = self.profile.distance(c.distance, q[2]);
        let (ex, ey) = if c.distance > 1e-12 {
            (
                (q[0] - c.point[0]) / c.distance,
                (q[1] - c.point[1]) / c.distance,
            )
        } else {
            (0.0, 0.0)
        };
        let n = [nd * ex, nd * ey, nz];
        let l = (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt().max(1e-15);
        (phi, self.dir_to_base([n[0] / l, n[1] / l, n[2] / l]))
    }
}

impl Obstacle for Board {
    fn locate(&self, p: Vec3, reach: f64, previous: Option<Locale>) -> Option<Locale> {
        let q = self.to_board(p);
        // Above the top by more than the reach: nothing to touch (the groove is below the top).
        if q[2] > reach {
            return None;
        }
        let xy = [q[0], q[1]];
        // From last step's segment, downhill along the centreline (a sample moves millimetres
        // per step; the groove's branches are centimetres apart, farther than the reach).
        if let Some(prev) = previous.filter(|l| *l != FLAT_TOP) {
            let c = self
                .centreline
                .closest_near(xy, prev.0 as usize, 2 * LOCALE_WINDOW);
            if c.distance <= self.centreline.grid.reach {
                return Some(Locale(c.segment as u32));
            }
        }
        Some(match self.centreline.closest_segment(xy) {
            Some(k) => Locale(k as u32),
            None => FLAT_TOP,
        })
    }

    fn is_flat(&self, locale: Locale) -> bool {
        locale == FLAT_TOP
    }

    fn distance_at(&self, p: Vec3, locale: Locale) -> (f64, Vec3) {
        let q = self.to_board(p);
        if locale == FLAT_TOP {
            return (q[2], [0.0, 0.0, 1.0]);
        }
        let c = self
            .centreline
            .closest_near([q[0], q[1]], locale.0 as usize, LOCALE_WINDOW);
        if c.distance > self.centreline.grid.reach {
            return (q[2], [0.0, 0.0, 1.0]);
        }
        self.groove_distance(q, c)
    }
}

/// A polyline of straight runs and arcs (arcs sampled every `step` metres).
#[derive(Debug, Clone)]
pub struct PathBuilder {
    points: Vec<[f64; 2]>,
    heading: f64,
    step: f64,
}

impl PathBuilder {
    /// Starts at `start` heading `heading` (rad from +x); arcs are sampled every `step` m.
    pub fn new(start: [f64; 2], heading: f64, step: f64) -> Self {
        Self {
            points: vec![start],
            heading,
            step,
        }
    }

    fn last(&self) -> [f64; 2] {
        *self.points.last().expect("never empty")
    }

    /// A straight run of `length` m (one segment: a straight line needs no sampling).
    pub fn straight(mut self, length: f64) -> Self {
        let p0 = self.last();
        let (s, c) = self.heading.sin_cos();
        self.points.push([p0[0] + length * c, p0[1] + length * s]);
        self
    }

    /// An arc of `radius` m turning by `angle` rad (positive: left).
    pub fn arc(mut self, radius: f64, angle: f64) -> Self {
        let n = (radius * angle.abs() / self.step).ceil().max(1.0) as usize;
        let p0 = self.last();
        let side = angle.signum();
        // The centre is to the left of the heading for a left turn.
        let (s, c) = self.heading.sin_cos();
        let centre = [p0[0] - side * radius * s, p0[1] + side * radius * c];
        let start = self.heading - side * std::f64::consts::FRAC_PI_2;
        for i in 1..=n {
            let a = start + angle * i as f64 / n as f64;
            self.points
                .push([centre[0] + radius * a.cos(), centre[1] + radius * a.sin()]);
        }
        self.heading += angle;
        self
    }

    /// The points.
    pub fn build(self) -> Vec<[f64; 2]> {
        self.points
    }
}

/// The crank groove of task C: 3.2 cm straight, a left 90° corner, 3 cm, a right 90° corner,
/// 3.2 cm; corners of 8 cm radius (34.5 cm in all). Starts at the board frame's origin heading
/// +x. The radius is what the two stiff DLOs can be laid around by a gripper holding one end
/// (docs/dlo_world.md: at 4 cm no motion the expert found seated them).
pub fn crank_centreline() -> Vec<[f64; 2]> {
    use std::f64::consts::FRAC_PI_2;
    PathBuilder::new([0.0, 0.0], 0.0, 0.002)
        .straight(0.032)
        .arc(0.08, FRAC_PI_2)
        .straight(0.03)
        .arc(0.08, -FRAC_PI_2)
        .straight(0.032)
        .build()
}

/// The S groove of tasks SV and SH: 3 cm straight, a left and a right quarter circle of 8 cm
/// radius, 3 cm straight (31.1 cm in all): an S-bend whose ends are offset by 16 cm sideways.
/// Starts at the board frame's origin heading +x.
pub fn s_centreline() -> Vec<[f64; 2]> {
    use std::f64::consts::FRAC_PI_2;
    PathBuilder::new([0.0, 0.0], 0.0, 0.002)
        .straight(0.03)
        .arc(0.08, FRAC_PI_2)
        .arc(0.08, -FRAC_PI_2)
        .straight(0.03)
        .build()
}
