//! One episode's DLO world: a board with its groove, a DLO with one end fixed at the groove's
//! start and the other in the gripper, stepped from the gripper's pose, judged after release.
//!
//! The world is placed around the gripper's pose at the start of the episode (the robot starts
//! where it starts; the board is put where that start makes sense for the task), from a seeded,
//! documented distribution: the same seed gives the same board pose and the same initial DLO for
//! every policy ("approximately matched" trials), and a new seed a new draw. Board frame: +x
//! along the groove's first tangent, z up, origin at the groove's start on the board's top.
//!
//! - **C** (crank board) and **SH** (S board): the DLO starts lying out straight from its fixed
//!   end along +x, its other end in the gripper 2–4 cm above the board, 90–96 % of the DLO's
//!   length away, up to 2 cm to either side.
//! - **SV** (S board): the DLO starts hanging down from the gripper, held 82–88 % of its length
//!   above the fixed end, swayed up to 2 cm in x and y.
//! - The board's yaw is drawn within ±3° and its position within ±1 cm around that placement.
//!
//! The drawn shape is settled for three seconds with both ends held (the first under heavy
//! air damping)
//! before the episode starts, so the first state a policy sees is at rest.

use dlo_config::{Material, Task, WorldConfig};
use rt_core::contract::{JOINTS, Joints};
use rt_core::kinematics::Ur5eKinematics;

use super::board::{Board, crank_centreline, s_centreline};
use super::material::DloParams;
use super::rod::{Rod, RodSettings, Vec3};
use super::success::{Settling, Verdict, judge};

/// The controller's period, the world's step, s.
pub const STEP: f64 = 0.002;

/// How long the drawn start settles under heavy damping (twice as long again under light
/// damping), s.
const SETTLE_TIME: f64 = 1.0;

/// Air damping while the drawn start settles, 1/s.
const SETTLE_AIR_DAMPING: f64 = 20.0;

/// Elongation above which the DLO counts as over-tensioned (the gripper pulls it longer than it
/// is).
pub const OVER_TENSION_STRAIN: f64 = 0.02;

/// The seeded draw of an episode's start, in the board frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct InitialState {
    /// Board yaw about the vertical, rad (relative to the gripper's frame at the start).
    pub board_yaw: f64,
    /// Board position jitter, m (x, y).
    pub board_shift: [f64; 2],
    /// Where the held end starts, board frame, m.
    pub held_end: Vec3,
}

/// SplitMix64: the world's seeded numbers (documented, portable, no dependency).
#[derive(Debug, Clone)]
pub(crate) struct SplitMix(pub(crate) u64);

impl SplitMix {
    pub(crate) fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in [lo, hi).
    pub(crate) fn uniform(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * (self.next() >> 11) as f64 / (1u64 << 53) as f64
    }
}

impl InitialState {
    /// The draw for `task` with a DLO of `length`, from `seed`.
    pub fn draw(task: Task, length: f64, seed: u64) -> Self {
        // The task enters the stream so that the three tasks' draws are independent.
        let mut r = SplitMix(seed ^ (0xD10_u64 << 32) ^ task.index() as u64);
        let board_yaw = r.uniform(-3.0, 3.0).to_radians();
        let board_shift = [r.uniform(-0.01, 0.01), r.uniform(-0.01, 0.01)];
        let held_end = match task {
            Task::C | Task::SH => [
                r.uniform(0.90, 0.96) * length,
                r.uniform(-0.02, 0.02),
                r.uniform(0.02, 0.04),
            ],
            Task::SV => [
                r.uniform(-0.02, 0.02),
                r.uniform(-0.02, 0.02),
                r.uniform(0.82, 0.88) * length,
            ],
        };
        Self {
            board_yaw,
            board_shift,
            held_end,
        }
    }
}

/// Where each task's board nominally lies in the robot's base frame (its groove's start, on the
/// board's top, m): in front of the UR5e at table height, within comfortable reach of the whole
/// groove and of the start pose (the hanging start of SV needs the gripper half a metre up).
pub fn nominal_board_origin(task: Task) -> Vec3 {
    match task {
        Task::C | Task::SH => [-0.60, -0.35, 0.02],
        Task::SV => [-0.45, -0.45, 0.02],
    }
}

impl InitialState {
    /// Where the gripper's TCP starts (base frame, m): the drawn held end over the board at its
    /// nominal place. The robot is put there (tool down) before the episode; [`World::new`]
    /// then puts the board at its nominal place plus the drawn shift.
    pub fn start_tcp(&self, task: Task) -> Vec3 {
        let o = nominal_board_origin(task);
        let (s, c) = self.board_yaw.sin_cos();
        let h = self.held_end;
        [
            o[0] + c * h[0] - s * h[1],
            o[1] + s * h[0] + c * h[1],
            o[2] + h[2],
        ]
    }
}

/// Where an episode starts: the arm tool down at the drawn start, its TCP and tool axis.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EpisodeStart {
    /// The arm's joints.
    pub q: Joints,
    /// The TCP (fingertip centre), base frame, m.
    pub tcp: Vec3,
    /// The tool's z axis, base frame.
    pub tool_z: Vec3,
}

impl EpisodeStart {
    /// The start of `task` with `material` drawn from `seed`, the TCP `tool_offset` from the
    /// flange, the inverse kinematics started from `near`; None when it is out of reach.
    pub fn find(
        task: Task,
        material: Material,
        seed: u64,
        tool_offset: [f64; 3],
        near: Joints,
    ) -> Option<Self> {
        let draw = InitialState::draw(task, DloParams::of(material).length, seed);
        let kin = Ur5eKinematics::new(tool_offset);
        let q = crate::ik::tool_down(&kin, near, draw.start_tcp(task))?;
        let flange = kin.link_frames(&q)[JOINTS - 1];
        let tcp = flange * nalgebra::Point3::from(kin.tool_offset);
        let z = flange.rotation * nalgebra::Vector3::z();
        Some(Self {
            q,
            tcp: [tcp.x, tcp.y, tcp.z],
            tool_z: [z.x, z.y, z.z],
        })
    }
}

/// Something the world noticed.
#[derive(Debug, Clone, PartialEq)]
pub enum WorldEvent {
    /// The DLO was stretched beyond [`OVER_TENSION_STRAIN`] (the first step of a stretch).
    OverTension {
        /// World time, s.
        t: f64,
        /// The elongation.
        strain: f64,
        /// The tension, N.
        tension: f64,
    },
    /// The gripper opened: the held end is free.
    Released {
        /// World time, s.
        t: f64,
    },
    /// The DLO settled after release and was judged.
    Judged {
        /// World time, s.
        t: f64,
        /// The verdict.
        verdict: Verdict,
    },
}

/// The DLO world of one episode.
#[derive(Debug, Clone)]
pub struct World {
    task: Task,
    material: Material,
    initial: InitialState,
    board: Board,
    rod: Rod,
    held: bool,
    t: f64,
    settling: Option<Settling>,
    over_tension: bool,
    events: Vec<WorldEvent>,
}

/// The board of a task.
fn centreline(task: Task) -> Vec<[f64; 2]> {
    match task {
        Task::C => crank_centreline(),
        Task::SV | Task::SH => s_centreline(),
    }
}

/// Points along a circular arc of length `length` from `a` to `b` bulging towards `side` (its
/// part perpendicular to b − a), `count` of them, evenly spaced; a straight line when the chord
/// is as long as the arc.
fn arc_between(a: Vec3, b: Vec3, length: f64, side: Vec3, count: usize) -> Vec<Vec3> {
    let chord_v = [b[0] - a[0], b[1] - a[1], b[2] - a[2]];
    let chord = (chord_v.iter().map(|v| v * v).sum::<f64>()).sqrt();
    let ratio = (chord / length).min(1.0);
    // sin(θ/2)/(θ/2) = chord/length, θ ∈ (0, 2π): bisection on the monotone sinc.
    let (mut lo, mut hi) = (1e-9, std::f64::consts::TAU - 1e-9);
    for _ in 0..100 {
        let mid = 0.5 * (lo + hi);
        let sinc = (mid / 2.0).sin() / (mid / 2.0);
        if sinc > ratio { lo = mid } else { hi = mid }
    }
    let theta = 0.5 * (lo + hi);
    let u = chord_v.map(|v| v / chord.max(1e-12));
    // The bulge direction made perpendicular to the chord.
    let along_u = side[0] * u[0] + side[1] * u[1] + side[2] * u[2];
    let side = normalise([
        side[0] - along_u * u[0],
        side[1] - along_u * u[1],
        side[2] - along_u * u[2],
    ]);
    (0..count)
        .map(|i| {
            let f = i as f64 / (count - 1) as f64;
            if ratio > 1.0 - 1e-12 {
                return [
                    a[0] + f * chord_v[0],
                    a[1] + f * chord_v[1],
                    a[2] + f * chord_v[2],
                ];
            }
            let radius = length / theta;
            // Angle along the arc from its start, measured from the chord's middle.
            let phi = -theta / 2.0 + f * theta;
            let along = chord / 2.0 + radius * phi.sin();
            let off = radius * (phi.cos() - (theta / 2.0).cos());
            [
                a[0] + along * u[0] + off * side[0],
                a[1] + along * u[1] + off * side[1],
                a[2] + along * u[2] + off * side[2],
            ]
        })
        .collect()
}

impl World {
    /// The world of `task` with `material`, drawn from `seed`, placed around the gripper's TCP
    /// at `tcp` with its tool axis `tool_z` (base frame), settled with both ends held.
    pub fn new(task: Task, material: Material, seed: u64, tcp: Vec3, tool_z: Vec3) -> Self {
        Self::with_params(task, material, DloParams::of(material), seed, tcp, tool_z)
    }

    /// As [`World::new`] with the DLO's parameters given (a material's varied within its
    /// tolerance, say); `material` labels it.
    pub fn with_params(
        task: Task,
        material: Material,
        params: DloParams,
        seed: u64,
        tcp: Vec3,
        tool_z: Vec3,
    ) -> Self {
        let settings = RodSettings::default();
        let initial = InitialState::draw(task, params.length, seed);
        let yaw = initial.board_yaw;
        let (s, c) = yaw.sin_cos();
        // The board origin such that the held end sits at the TCP: origin = tcp − R·held + shift.
        let h = initial.held_end;
        let origin = [
            tcp[0] - (c * h[0] - s * h[1]) + initial.board_shift[0],
            tcp[1] - (s * h[0] + c * h[1]) + initial.board_shift[1],
            tcp[2] - h[2],
        ];
        let board = Board::new(origin, yaw, centreline(task));
        let n = settings.segments + 1;
        let l = params.length / settings.segments as f64;
        let floor = -board.profile.depth + params.radius();
        // Fixed end: two nodes on the groove's bottom along its first tangent.
        let fixed = [[0.0, 0.0, floor], [l, 0.0, floor]];
        // The arc ends one segment short of the TCP, where the fingers hold the DLO along the
        // tool axis.
        let z = normalise(tool_z);
        let held = board.to_board([tcp[0] + l * z[0], tcp[1] + l * z[1], tcp[2] + l * z[2]]);
        let side = match task {
            Task::C | Task::SH => [0.0, 0.0, 1.0],
            Task::SV => [1.0, 0.0, 0.0],
        };
        let mut path = vec![fixed[0]];
        path.extend(arc_between(
            fixed[1],
            held,
            params.length - 2.0 * l,
            side,
            n - 2,
        ));
        path.push(board.to_board(tcp));
        let nodes: Vec<Vec3> = path.iter().map(|p| board.to_base(*p)).collect();
        let mut rod = Rod::from_nodes(params, settings, nodes);
        rod.pin(0, Some(board.to_base(fixed[0])));
        rod.pin(1, Some(board.to_base(fixed[1])));
        let mut world = Self {
            task,
            material,
            initial,
            board,
            rod,
            held: true,
            t: 0.0,
            settling: None,
            over_tension: false,
            events: Vec::new(),
        };
        world.hold(tcp, tool_z);
        // Settled under heavy air damping (a drawn shape would otherwise ring for seconds),
        // then the material's own damping for the episode.
        let air = world.rod.settings().air_damping;
        world.rod.set_air_damping(SETTLE_AIR_DAMPING);
        for _ in 0..(SETTLE_TIME / STEP) as usize {
            world.rod.step(STEP, &world.board);
        }
        // Then lightly damped, so that what still hangs falls into place at once.
        world.rod.set_air_damping(SETTLE_AIR_DAMPING / 4.0);
        for _ in 0..(2.0 * SETTLE_TIME / STEP) as usize {
            world.rod.step(STEP, &world.board);
        }
        world.rod.set_air_damping(air);
        world
    }

    /// Pins the held end to the gripper: the last node at the TCP, the one before it one
    /// segment along the tool axis (the DLO leaves the fingers along it).
    fn hold(&mut self, tcp: Vec3, tool_z: Vec3) {
        let n = self.rod.nodes().len();
        let l = self.rod.segment_length();
        let z = normalise(tool_z);
        self.rod.pin(n - 1, Some(tcp));
        self.rod.pin(
            n - 2,
            Some([tcp[0] + l * z[0], tcp[1] + l * z[1], tcp[2] + l * z[2]]),
        );
    }

    /// Advances one controller period with the gripper's TCP at `tcp`, tool axis `tool_z`, its
    /// fingers closed (holding) or not. Opening the fingers releases the DLO for good; it is
    /// judged once it has settled.
    pub fn step(&mut self, tcp: Vec3, tool_z: Vec3, fingers_closed: bool) {
        if self.held && fingers_closed {
            self.hold(tcp, tool_z);
        } else if self.held {
            let n = self.rod.nodes().len();
            self.rod.pin(n - 1, None);
            self.rod.pin(n - 2, None);
            self.held = false;
            self.settling = Some(Settling::new());
            self.events.push(WorldEvent::Released { t: self.t });
        }
        self.rod.step(STEP, &self.board);
        self.t += STEP;
        let r = self.rod.report();
        let over = r.max_elongation > OVER_TENSION_STRAIN;
        if over && !self.over_tension {
            self.events.push(WorldEvent::OverTension {
                t: self.t,
                strain: r.max_elongation,
                tension: r.max_tension,
            });
        }
        self.over_tension = over;
        if let Some(s) = self.settling.as_mut()
            && !s.settled()
            && s.step(STEP, self.rod.velocities())
        {
            let verdict = judge(&self.board, self.rod.nodes(), self.rod.params().radius());
            self.events.push(WorldEvent::Judged { t: self.t, verdict });
        }
    }

    /// This world as it is now with the DLO's physics replaced by `params` (same shape, motion
    /// and grasp): what a model of another material predicts from here.
    pub fn predicted_with(&self, params: DloParams) -> World {
        let mut w = self.clone();
        w.rod = self.rod.with_params(params);
        w
    }

    /// The task.
    pub fn task(&self) -> Task {
        self.task
    }

    /// The material.
    pub fn material(&self) -> Material {
        self.material
    }

    /// The seeded start.
    pub fn initial(&self) -> &InitialState {
        &self.initial
    }

    /// What the DLO puts on the gripper while the fingers hold it: `[fx, fy, fz, tx, ty, tz]`,
    /// N and N·m, in the base frame, the moment about the TCP (where the held end is): the
    /// force the UR5e's tool force/torque sensor reads of the DLO (`actual_TCP_force`, the
    /// gripper's own weight compensated as the payload). A DLO hanging still weighs `fz = −m·g`
    /// on it. None once the fingers have let go.
    pub fn grip_wrench(&self) -> Option<[f64; 6]> {
        if !self.held {
            return None;
        }
        use nalgebra::Vector3;
        let nodes = self.rod.nodes();
        let forces = self.rod.pin_forces();
        let n = nodes.len();
        let tcp = Vector3::from(nodes[n - 1]);
        let (mut force, mut moment) = (Vector3::zeros(), Vector3::zeros());
        for i in [n - 2, n - 1] {
            let f = Vector3::from(forces[i]);
            force += f;
            moment += (Vector3::from(nodes[i]) - tcp).cross(&f);
        }
        Some([force.x, force.y, force.z, moment.x, moment.y, moment.z])
    }

    /// The board.
    pub fn board(&self) -> &Board {
        &self.board
    }

    /// Turns the DLO's contact with itself on or off (off as placed; see
    /// [`RodSettings::self_contact`]), e.g. for a limp DLO that may coil on the board.
    pub fn set_self_contact(&mut self, on: bool) {
        self.rod.set_self_contact(on);
    }

    /// Turns the DLO's plastic set on or off (off as placed; see
    /// [`RodSettings::plastic_set`]): with it, cotton keeps the bends the groove gave it.
    pub fn set_plastic_set(&mut self, on: bool) {
        self.rod.set_plastic_set(on);
    }

    /// Sets both optional physics as a configuration's `[world]` says.
    pub fn set_physics(&mut self, physics: &WorldConfig) {
        self.set_self_contact(physics.self_contact);
        self.set_plastic_set(physics.plastic_set);
    }

    /// The DLO.
    pub fn rod(&self) -> &Rod {
        &self.rod
    }

    /// Whether the gripper still holds it.
    pub fn held(&self) -> bool {
        self.held
    }

    /// World time since the episode started, s.
    pub fn time(&self) -> f64 {
        self.t
    }

    /// What happened, in order.
    pub fn events(&self) -> &[WorldEvent] {
        &self.events
    }

    /// The verdict, once released and settled.
    pub fn verdict(&self) -> Option<&Verdict> {
        self.events.iter().find_map(|e| match e {
            WorldEvent::Judged { verdict, .. } => Some(verdict),
            _ => None,
        })
    }
}

fn normalise(v: Vec3) -> Vec3 {
    let l = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt().max(1e-12);
    [v[0] / l, v[1] / l, v[2] / l]
}

#[cfg(test)]
mod tests {
    use super::*;

    const TCP: Vec3 = [-0.49, -0.13, 0.34];
    const DOWN: Vec3 = [0.0, 0.0, -1.0];

    #[test]
    fn the_draw_depends_on_the_seed_and_the_task_and_stays_in_its_ranges() {
        let a = InitialState::draw(Task::C, 0.50, 7);
        assert_eq!(a, InitialState::draw(Task::C, 0.50, 7));
        assert_ne!(a, InitialState::draw(Task::C, 0.50, 8));
        assert_ne!(a, InitialState::draw(Task::SH, 0.50, 7));
        for seed in 0..200 {
            for task in Task::ALL {
                let d = InitialState::draw(task, 0.50, seed);
                assert!(d.board_yaw.abs() <= 3f64.to_radians());
                assert!(d.board_shift.iter().all(|v| v.abs() <= 0.01));
                let h = d.held_end;
                match task {
                    Task::SV => assert!((0.82 * 0.50..=0.88 * 0.50).contains(&h[2])),
                    _ => assert!((0.02..=0.04).contains(&h[2]) && h[1].abs() <= 0.02),
                }
            }
        }
    }

    #[test]
    fn every_cell_starts_settled_with_its_ends_in_place() {
        for task in Task::ALL {
            for m in Material::ALL {
                let w = World::new(task, m, 3, TCP, DOWN);
                let nodes = w.rod().nodes();
                let last = *nodes.last().unwrap();
                assert!(
                    (0..3).all(|k| (last[k] - TCP[k]).abs() < 1e-9),
                    "{task:?} {m:?}: held end at the TCP"
                );
                let start = w.board().to_board(nodes[0]);
                assert!(
                    start[0].abs() < 1e-9 && start[1].abs() < 1e-9,
                    "fixed at the start"
                );
                let fastest = w
                    .rod()
                    .velocities()
                    .iter()
                    .map(|v| (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt())
                    .fold(0.0, f64::max);
                assert!(
                    fastest < 0.05,
                    "{task:?} {m:?}: still moving at {fastest} m/s, {:?}",
                    w.rod().report()
                );
                assert!(nodes.iter().flatten().all(|v| v.is_finite()));
                // Not stretched; compressed at most by what a stiff DLO bent sharply near the
                // fingers pushes back with (EA × strain, a newton or two for silicone).
                let r = w.rod().report();
                assert!(
                    r.max_elongation < 0.01 && r.max_strain < 0.03,
                    "{task:?} {m:?}: {r:?}"
                );
            }
        }
    }

    #[test]
    fn a_released_limp_dlo_with_self_contact_never_passes_through_itself() {
        // Cotton released from the SV start (hanging from the gripper) piles on the board and
        // crosses itself: with self-contact on, no two strands come closer than 90 % of its
        // diameter; off, they pass through one another.
        let closest = |on: bool| {
            let mut w = World::new(Task::SV, Material::Cotton, 1, TCP, DOWN);
            w.set_self_contact(on);
            assert_eq!(w.rod().settings().self_contact, on);
            let r = w.rod().params().radius();
            let gap = crate::dlo::self_contact::first_gap(r, w.rod().segment_length());
            let mut closest = f64::INFINITY;
            for k in 0..(2.0 / STEP) as usize {
                w.step(TCP, DOWN, k < 100);
                let now = crate::dlo::self_contact::min_distance(w.rod().nodes(), gap);
                closest = closest.min(now);
            }
            assert!(!w.held());
            assert!(w.rod().nodes().iter().flatten().all(|v| v.is_finite()));
            (closest, r)
        };
        let (with, r) = closest(true);
        assert!(
            with > 1.8 * r,
            "strands {with} m apart, diameter {}",
            2.0 * r
        );
        let (without, _) = closest(false);
        assert!(
            without < r,
            "without self-contact the strands came within {without} m"
        );
    }

    #[test]
    fn with_plastic_set_cotton_takes_on_the_bends_it_is_held_in_and_without_it_none() {
        // The C start holds cotton bent between the groove's start and the gripper.
        for on in [true, false] {
            let mut w = World::new(Task::C, Material::Cotton, 1, TCP, DOWN);
            w.set_plastic_set(on);
            for _ in 0..(2.0 / STEP) as usize {
                w.step(TCP, DOWN, true);
            }
            let l2 = w.rod().segment_length().powi(2);
            let set = w
                .rod()
                .rest_bends()
                .iter()
                .map(|b| (b[0] * b[0] + b[1] * b[1] + b[2] * b[2]).sqrt() / l2)
                .fold(0.0, f64::max);
            assert!(w.rod().rest_bends().iter().flatten().all(|v| v.is_finite()));
            if on {
                // Set beyond cotton's 5 1/m yield somewhere along it.
                assert!(set > 5.0, "largest rest curvature {set} 1/m");
            } else {
                assert_eq!(set, 0.0);
            }
        }
    }

    #[test]
    fn opening_the_fingers_releases_and_the_settled_dlo_is_judged_once() {
        let mut w = World::new(Task::SH, Material::Cotton, 1, TCP, DOWN);
        for _ in 0..50 {
            w.step(TCP, DOWN, true);
        }
        assert!(w.held() && w.verdict().is_none());
        for _ in 0..(4.0 / STEP) as usize {
            w.step(TCP, DOWN, false);
        }
        assert!(!w.held());
        let judged = w
            .events()
            .iter()
            .filter(|e| matches!(e, WorldEvent::Judged { .. }))
            .count();
        assert_eq!(judged, 1);
        assert!(matches!(w.events()[0], WorldEvent::Released { .. }));
        let v = w.verdict().unwrap();
        assert!(v.samples > 100, "{v:?}");
    }

    #[test]
    fn pulling_the_held_end_away_is_an_over_tension_event_and_nothing_explodes() {
        let mut w = World::new(Task::C, Material::ThickAcrylic, 2, TCP, DOWN);
        let mut tcp = TCP;
        for _ in 0..1000 {
            tcp[0] += 0.0004;
            w.step(tcp, DOWN, true);
        }
        assert!(
            w.events()
                .iter()
                .any(|e| matches!(e, WorldEvent::OverTension { .. })),
            "{:?}",
            w.rod().report()
        );
        assert!(w.rod().nodes().iter().flatten().all(|v| v.is_finite()));
    }
}
