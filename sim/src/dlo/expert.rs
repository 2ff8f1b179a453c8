//! The scripted expert: lays the held DLO into the groove from its fixed end on, the way a
//! person pays a cord out of the hand into a slot.
//!
//! The part of the DLO that is not yet laid hangs between the touchdown point (where it meets the
//! board) and the gripper. The expert keeps the gripper on the groove's tangent through a laying
//! point σ (groove arclength): `g(σ) + D·t(σ) + H·e_z`, where the horizontal lead D and the
//! height H put the suspended length L − σ on a chord at the material's angle above the board
//! (`D = ratio·(L − σ)·cos α + lead`, `H = ratio·(L − σ)·sin α`). σ runs from the groove's start
//! to past its end at the material's laying speed, never more than a few centimetres ahead of
//! where the DLO really touches down (read from the world: the expert is privileged), and the
//! gripper never faster than its speed limit. Past the groove's end the tail is laid along the
//! last tangent on the board; with a short span left the gripper dwells, opens and lifts clear.
//!
//! What depends on the material is the shape of the span: a limp rope hangs close to under the
//! gripper and wants a steep chord, a stiff cord touches down tangentially far behind it and
//! wants a flat chord with an extra lead, so that the touchdown falls on the groove and, in the
//! corners, the span swings out the way a stiff cord needs. The settings per material are
//! [`ExpertSettings::for_material`]; running one material's settings on another lays it off the
//! groove (the premise the method relies on: how to act depends on what is held).
//!
//! Before laying, the gripper swings from wherever the episode starts to the first laying pose
//! around the fixed end, keeping its distance from it changing smoothly (the DLO neither goes
//! slack on the board nor is pulled).

use dlo_config::Material;

use super::rod::Vec3;
use super::world::{STEP, World};

/// How a material is laid.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ExpertSettings {
    /// How far ahead of the touchdown point, along the groove's tangent, the gripper hangs the
    /// DLO: the horizontal run the DLO needs to bend from the board up into the fingers, m.
    pub lead: f64,
    /// Height of the gripper as a share of what the suspended length would reach if it were
    /// taut (just under 1: the span is kept slightly slack, never pulled).
    pub tautness: f64,
    /// How far the span's anchor may sit from the touchdown towards the laying point, m (large:
    /// the anchor is the laying point itself, open loop along the groove).
    pub anchor_nudge: f64,
    /// Where the gripper hangs the span in a bend: 0 over the tangent at the laying point, 1 over
    /// the groove itself, `lead` further along it.
    pub groove_follow: f64,
    /// Angle below the horizontal at which the DLO leaves the fingers towards the touchdown,
    /// rad (π/2: tool down).
    pub tilt: f64,
    /// Sideways gripper move per metre the touchdown lies off the centreline.
    pub steer_gain: f64,
    /// Sideways gripper move per second per metre off, accumulated, 1/s.
    pub steer_integral: f64,
    /// How far ahead of the laying point the gripper takes the groove's direction, m.
    pub turn_ahead: f64,
    /// How much the gripper rises per metre the DLO lies down ahead of the laying point.
    pub height_gain: f64,
    /// How fast the laying point runs along the groove, m/s.
    pub lay_speed: f64,
    /// The gripper's top speed, m/s.
    pub tcp_speed: f64,
    /// How far the laying point may run ahead of the measured touchdown, m.
    pub max_ahead: f64,
    /// Suspended length left when the fingers open, m.
    pub release_span: f64,
    /// How long the gripper holds still before it opens, s.
    pub dwell: f64,
    /// The sideways corrections tried ahead of time, on a copy of the world.
    pub look_ahead: LookAhead,
    /// The material whose physics the look-ahead predicts with (the one these settings are
    /// for: on another material its predictions are wrong, as a person's expectations are).
    pub model: Material,
}

/// How the expert tries sideways corrections ahead of time: every `every` s it runs a copy of
/// the world `horizon` s ahead for each offset `bias + k·spacing`, |k| ≤ `each_side`, with the
/// DLO's physics of its [`ExpertSettings::model`], and keeps the offset whose laid part lies
/// closest to the groove. `each_side` 0 turns it off.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LookAhead {
    /// Time between decisions, s.
    pub every: f64,
    /// How far ahead each candidate is run, s.
    pub horizon: f64,
    /// Step between candidate offsets, m.
    pub spacing: f64,
    /// Candidates on each side of the current offset.
    pub each_side: usize,
}

impl LookAhead {
    /// No look-ahead.
    pub const OFF: Self = Self {
        every: 0.3,
        horizon: 0.5,
        spacing: 0.003,
        each_side: 0,
    };
}

impl ExpertSettings {
    /// The settings for `material` (found by running the expert in the simulated world).
    pub fn for_material(material: Material) -> Self {
        let base = Self {
            lead: 0.02,
            tautness: 1.0,
            anchor_nudge: 1.0,
            groove_follow: 0.0,
            tilt: std::f64::consts::FRAC_PI_2,
            steer_gain: 2.0,
            steer_integral: 5.0,
            turn_ahead: 0.0,
            height_gain: 1.0,
            lay_speed: 0.04,
            tcp_speed: 0.10,
            max_ahead: 0.03,
            release_span: 0.03,
            dwell: 0.3,
            look_ahead: LookAhead {
                each_side: 1,
                ..LookAhead::OFF
            },
            model: material,
        };
        match material {
            Material::Cotton => Self {
                lead: 0.05,
                tautness: 0.98,
                lay_speed: 0.03,
                ..base
            },
            Material::ThinAcrylic => Self {
                lead: 0.05,
                tautness: 0.98,
                lay_speed: 0.03,
                ..base
            },
            Material::ThickAcrylic => Self {
                lead: 0.05,
                tautness: 0.98,
                lay_speed: 0.03,
                release_span: 0.06,
                ..base
            },
            Material::Silicone => Self {
                lead: 0.07,
                tautness: 0.98,
                lay_speed: 0.03,
                dwell: 0.5,
                ..base
            },
        }
    }
}

/// Where the expert is in its episode.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum ExpertPhase {
    /// Swinging from the start to the first laying pose; the share of the way done.
    Approach(f64),
    /// Laying: the laying point, groove arclength, m.
    Lay(f64),
    /// Holding still before opening, time left, s.
    Dwell(f64),
    /// Fingers open, waiting for the DLO to leave them, time left, s.
    Open(f64),
    /// Lifting clear, height gained, m.
    Retract(f64),
    /// Finished: holding still, open.
    Done,
}

/// Where the DLO touches down.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Touchdown {
    /// How far along the DLO from its fixed end, m.
    pub along_dlo: f64,
    /// The groove arclength of the closest centreline point, m.
    pub along_groove: f64,
    /// How far the touchdown lies to the left of the groove's centreline (seen from above,
    /// facing along the groove), m.
    pub lateral: f64,
}

/// What the expert commands for the next step (base frame).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ExpertCommand {
    /// Where the TCP should be, m.
    pub tcp: Vec3,
    /// The tool's z axis (down, or tilted back towards the touchdown).
    pub tool_z: Vec3,
    /// Whether the fingers stay closed.
    pub closed: bool,
}

/// How far behind the end of what already lies in the groove laying starts, m.
const FIRST_MARGIN: f64 = 0.01;
/// Time constant of the smoothing of what the DLO's state feeds back, s.
const FEEDBACK_SMOOTHING: f64 = 0.3;
/// How long the laying point may stand still before the expert releases where it is, s.
const STALL_LIMIT: f64 = 3.0;
/// The largest sideways correction of the gripper, m.
const MAX_STEER: f64 = 0.05;
/// Steering stops this far before the groove's end, m.
const STEER_END: f64 = 0.01;
/// How long the fingers stay open over the DLO before lifting, s.
const OPEN_WAIT: f64 = 0.3;
/// How high the gripper lifts after release, m.
const RETRACT_HEIGHT: f64 = 0.05;
/// Stretch beyond which a look-ahead candidate counts as pulling the DLO (well below the
/// world's over-tension, 2 %).
const PULL_LIMIT: f64 = 0.015;
/// A node counts as down when it is this close above the height of a DLO lying on the board's
/// top, m (in the groove it is lower still).
const DOWN_MARGIN: f64 = 0.003;

/// The scripted expert of one episode.
#[derive(Debug, Clone)]
pub struct Expert {
    settings: ExpertSettings,
    phase: ExpertPhase,
    /// Where the gripper started, board frame.
    start: Vec3,
    /// Where laying starts: what already lies in the groove at the start, groove arclength, m.
    first: f64,
    /// Where the DLO touched down at the start, as if laid up to `first`.
    first_touchdown: Touchdown,
    /// The last commanded TCP, board frame.
    last: Vec3,
    /// The last commanded tool axis, board frame.
    last_z: Vec3,
    /// How far the DLO lies down beyond the laying point, smoothed, m.
    ahead: f64,
    /// How far the touchdown lies to the groove's left, smoothed, m.
    lateral: f64,
    /// How long the laying point has not advanced, s.
    stalled: f64,
    /// The accumulated sideways correction of the gripper (to the groove's left), m.
    steer: f64,
    /// The sideways offset the look-ahead chose (to the groove's left), m.
    bias: f64,
    /// Steps taken, and the step of the last look-ahead.
    steps: u64,
    looked: Option<u64>,
}

impl Expert {
    /// The expert for `world` with `settings`, its gripper now at `tcp` (base frame).
    pub fn new(settings: ExpertSettings, world: &World, tcp: Vec3) -> Self {
        let start = world.board().to_board(tcp);
        let first = (Self::laid_in_groove(world) - FIRST_MARGIN).max(0.0);
        Self {
            settings,
            phase: ExpertPhase::Approach(0.0),
            start,
            first,
            first_touchdown: Touchdown {
                along_dlo: first,
                along_groove: first,
                lateral: 0.0,
            },
            steer: 0.0,
            bias: 0.0,
            steps: 0,
            looked: None,
            last_z: [0.0, 0.0, -1.0],
            ahead: 0.0,
            lateral: 0.0,
            stalled: 0.0,
            last: start,
        }
    }

    /// Its settings.
    pub fn settings(&self) -> &ExpertSettings {
        &self.settings
    }

    /// Where it is.
    pub fn phase(&self) -> ExpertPhase {
        self.phase
    }

    /// The TCP it commanded last, board frame.
    pub fn commanded(&self) -> Vec3 {
        self.last
    }

    /// Whether it has finished (released and lifted clear).
    pub fn done(&self) -> bool {
        self.phase == ExpertPhase::Done
    }

    /// Where the DLO touches down: the last node of the part that lies on the board without a
    /// break from the fixed end on.
    pub fn touchdown(world: &World) -> Touchdown {
        let rod = world.rod();
        let board = world.board();
        let r = rod.params().radius();
        let down = rod
            .nodes()
            .iter()
            .take_while(|p| board.to_board(**p)[2] < r + DOWN_MARGIN)
            .count()
            .max(1);
        let p = board.to_board(rod.nodes()[down - 1]);
        let c = board.centreline.closest_exhaustive([p[0], p[1]]);
        let (_, t) = board.centreline.at(c.arclength);
        Touchdown {
            along_dlo: (down - 1) as f64 * rod.segment_length(),
            along_groove: c.arclength,
            lateral: (p[0] - c.point[0]) * -t[1] + (p[1] - c.point[1]) * t[0],
        }
    }

    /// The length laid in the groove: how far along the DLO, from its fixed end, it lies on the
    /// groove's bottom within its outline without a break, m.
    pub fn laid_in_groove(world: &World) -> f64 {
        let rod = world.rod();
        let board = world.board();
        let w = board.profile.half_width;
        let resting = -board.profile.depth + rod.params().radius();
        let inside = rod
            .nodes()
            .iter()
            .take_while(|p| {
                let b = board.to_board(**p);
                b[2] < resting + DOWN_MARGIN
                    && board.centreline.closest_exhaustive([b[0], b[1]]).distance <= w
            })
            .count();
        inside.saturating_sub(1) as f64 * rod.segment_length()
    }

    /// The gripper's laying pose for laying point `sigma` (how much of the DLO should lie down,
    /// m) with the DLO touching down at `td`, board frame: the TCP and the tool's z axis.
    fn laying_pose(&self, world: &World, sigma: f64, td: Touchdown) -> (Vec3, Vec3) {
        let ahead = self.ahead;
        let s = &self.settings;
        let line = &world.board().centreline;
        let end = line.length();
        // The gripper hangs the span along the groove's tangent where the DLO really touches
        // down, nudged towards the laying point: the laid part then bends with the groove
        // whatever the touchdown's lag.
        let anchor = td.along_dlo + (sigma - td.along_dlo).clamp(-s.anchor_nudge, s.anchor_nudge);
        let extended = |s: f64| {
            if s <= end {
                line.at(s)
            } else {
                let (p, t) = line.at(end);
                ([p[0] + (s - end) * t[0], p[1] + (s - end) * t[1]], t)
            }
        };
        let (g, _) = extended(anchor);
        // The span's plane turns ahead of the laying point: a stiff DLO laid along the tangent
        // at the touchdown would take the corner wider than the groove.
        let (_, t) = extended(anchor + s.turn_ahead);
        let dlo = world.rod().params();
        // The span runs from the touchdown to the node the fingers hold one segment below the
        // TCP (the last segment is in the fingers).
        let l = world.rod().segment_length();
        let span = (dlo.length - sigma - 2.0 * l).max(0.0);
        // The span bends from the board up into the fingers over about a quarter circle of
        // radius `lead`, then hangs straight up to them.
        // The span bends from the board up over a circular arc of radius `lead` through the
        // tilt, then runs straight at the tilt into the fingers (tool down: a quarter circle,
        // then straight up).
        let rho = s.lead.min(0.6 * span);
        let psi = s.tilt;
        let straight = s.tautness * (span - rho * psi).max(0.0);
        let d = rho * psi.sin() + straight * psi.cos();
        let floor = -world.board().profile.depth + dlo.radius();
        // Raised by as much as the DLO lies down beyond the laying point (the hanging part is
        // then that much longer), lowered by as much as it lags.
        let h = (rho * (1.0 - psi.cos()) + straight * psi.sin() + s.height_gain * ahead)
            .max(dlo.radius() + 0.005);
        // Over the tangent `d` ahead, or over the groove itself `d` further along it (inside the
        // tangent in a bend), or a blend.
        let (on, _) = extended(anchor + d);
        let b = s.groove_follow;
        // The tool points back along the span at the tilt, the DLO leaving the fingers towards
        // the touchdown.
        let (c, sn) = (psi.cos(), psi.sin());
        (
            [
                (1.0 - b) * (g[0] + d * t[0]) + b * on[0],
                (1.0 - b) * (g[1] + d * t[1]) + b * on[1],
                floor + h + l * sn,
            ],
            [-c * t[0], -c * t[1], -sn],
        )
    }

    /// The point share `u` of the way from the start to the first laying pose: the straight
    /// line between them, moved out or in from the fixed end so that the distance to it changes
    /// linearly.
    fn approach_point(&self, u: f64, first: Vec3) -> Vec3 {
        let a = self.start;
        let b = first;
        let p: Vec3 = std::array::from_fn(|k| a[k] + u * (b[k] - a[k]));
        let (ra, rb, rp) = (norm(a), norm(b), norm(p));
        let want = ra + u * (rb - ra);
        if rp < 1e-9 {
            return p;
        }
        p.map(|v| v * want / rp)
    }

    /// The command for the next step of `world`, advancing the expert by one step.
    pub fn step(&mut self, world: &World) -> ExpertCommand {
        self.steps += 1;
        let s = self.settings;
        let max_move = s.tcp_speed * STEP;
        let (target, closed) = match self.phase {
            ExpertPhase::Approach(u) => {
                // Towards the first laying pose with the DLO still as it lies at the start.
                let (first, first_z) = self.laying_pose(world, self.first, self.first_touchdown);
                let length = norm(sub(first, self.start)) * 1.5;
                let u = (u + max_move / length.max(1e-6)).min(1.0);
                self.phase = if u >= 1.0 {
                    ExpertPhase::Lay(self.first)
                } else {
                    ExpertPhase::Approach(u)
                };
                let down = [0.0, 0.0, -1.0];
                self.last_z = normalise(std::array::from_fn(|k| {
                    down[k] + u * (first_z[k] - down[k])
                }));
                (self.approach_point(u, first), true)
            }
            ExpertPhase::Lay(sigma) => {
                let dlo_length = world.rod().params().length;
                let finish = dlo_length - s.release_span;
                let td = Self::touchdown(world);
                // What the DLO's state feeds back is smoothed: the touchdown moves a node
                // (9 mm) at a time.
                let k = STEP / FEEDBACK_SMOOTHING;
                self.ahead += ((td.along_dlo - sigma).clamp(-0.03, 0.03) - self.ahead) * k;
                self.lateral += (td.lateral - self.lateral) * k;
                let cap = td.along_dlo + s.max_ahead;
                let mut next = (sigma + s.lay_speed * STEP).min(finish).min(cap.max(sigma));
                // Slower where the pose swings (the corners): the gripper's speed limit.
                let (here, _) = self.laying_pose(world, sigma, td);
                for _ in 0..20 {
                    if norm(sub(self.laying_pose(world, next, td).0, here)) <= max_move {
                        break;
                    }
                    next = sigma + 0.5 * (next - sigma);
                }
                // A laying point that cannot advance (the DLO does not come down where it is
                // laid) ends the laying: release where it is, and let the verdict say.
                self.stalled = if next - sigma < 1e-9 {
                    self.stalled + STEP
                } else {
                    0.0
                };
                self.phase = if next >= finish || self.stalled > STALL_LIMIT {
                    ExpertPhase::Dwell(s.dwell)
                } else {
                    ExpertPhase::Lay(next)
                };
                // Steer the touchdown onto the centreline: the gripper moves to the other side
                // of the groove by as much as the touchdown lies off it, and keeps what that
                // took.
                // Past the groove's end there is no centreline to steer to: the correction is
                // kept as it was (letting it go would drag the tail, and with it the laid end,
                // sideways).
                let groove_end = world.board().centreline.length();
                let side = if td.along_groove < groove_end - STEER_END {
                    self.steer = (self.steer - s.steer_integral * self.lateral * STEP)
                        .clamp(-MAX_STEER, MAX_STEER);
                    (self.steer - s.steer_gain * self.lateral).clamp(-MAX_STEER, MAX_STEER)
                } else {
                    self.steer
                };
                let side = side + self.bias;
                let (mut pose, z) = self.laying_pose(world, next, td);
                self.last_z = z;
                let (_, t) = world.board().centreline.at(next);
                pose[0] -= side * t[1];
                pose[1] += side * t[0];
                (pose, true)
            }
            ExpertPhase::Dwell(left) => {
                self.phase = if left <= STEP {
                    ExpertPhase::Open(OPEN_WAIT)
                } else {
                    ExpertPhase::Dwell(left - STEP)
                };
                (self.last, true)
            }
            ExpertPhase::Open(left) => {
                self.phase = if left <= STEP {
                    ExpertPhase::Retract(0.0)
                } else {
                    ExpertPhase::Open(left - STEP)
                };
                (self.last, false)
            }
            ExpertPhase::Retract(up) => {
                let step = max_move.min(RETRACT_HEIGHT - up);
                self.phase = if up + step >= RETRACT_HEIGHT - 1e-12 {
                    ExpertPhase::Done
                } else {
                    ExpertPhase::Retract(up + step)
                };
                ([self.last[0], self.last[1], self.last[2] + step], false)
            }
            ExpertPhase::Done => (self.last, false),
        };
        // Never faster than the speed limit, whatever the phase asked for.
        let d = sub(target, self.last);
        let len = norm(d);
        let target = if len > max_move {
            std::array::from_fn(|k| self.last[k] + d[k] * max_move / len)
        } else {
            target
        };
        self.last = target;
        ExpertCommand {
            tcp: world.board().to_base(target),
            tool_z: world.board().dir_to_base(self.last_z),
            closed,
        }
    }
}

impl Expert {
    /// How far off the groove what lies down on the board lies: over the nodes down on the
    /// board from the fixed end on (up to the groove's length), the squared distance from the
    /// centreline past `tol`, weighted 100, plus every squared distance.
    pub fn laying_error(world: &World, tol: f64) -> f64 {
        let rod = world.rod();
        let board = world.board();
        let r = rod.params().radius();
        let end = board.centreline.length();
        let l = rod.segment_length();
        let mut cost = 0.0;
        for (i, p) in rod.nodes().iter().enumerate() {
            let b = board.to_board(*p);
            if b[2] >= r + DOWN_MARGIN || i as f64 * l > end {
                break;
            }
            let d = board.centreline.closest_exhaustive([b[0], b[1]]).distance;
            cost += (d - tol).max(0.0).powi(2) * 100.0 + d * d;
        }
        cost
    }

    /// While laying, and when its settings' interval has passed: runs a copy of `world` ahead
    /// (the TCP where commanded, the DLO with the physics of the settings' model material) for
    /// each candidate sideways offset and keeps the one that lays the DLO closest to the groove.
    /// The driver calls it once per world step, before [`Expert::step`]; the expert's plans
    /// ([`Expert::plan`]) keep the offset it chose.
    pub fn look_ahead(&mut self, world: &World) {
        let la = self.settings.look_ahead;
        if la.each_side == 0 || !matches!(self.phase, ExpertPhase::Lay(_)) {
            return;
        }
        let every = (la.every / STEP).round().max(1.0) as u64;
        if self.looked.is_some_and(|at| self.steps < at + every) {
            return;
        }
        self.looked = Some(self.steps);
        let model = self.model_world(world);
        let tol = world.board().profile.half_width - 0.001;
        let horizon = (la.horizon / STEP).round() as usize;
        let n = la.each_side as i64;
        let mut best = (f64::INFINITY, self.bias);
        for k in -n..=n {
            let bias = (self.bias + k as f64 * la.spacing).clamp(-MAX_STEER, MAX_STEER);
            // Ties go to the smaller change.
            let cost = self.predicted_error(&model, bias, horizon, tol) + 1e-6 * k.abs() as f64;
            if cost < best.0 {
                best = (cost, bias);
            }
        }
        self.bias = best.1;
    }

    /// The world the look-ahead predicts in: a copy of `world` whose DLO has the physics of the
    /// material the settings are for (the world itself when that is the one held).
    fn model_world(&self, world: &World) -> World {
        if world.material() == self.settings.model {
            world.clone()
        } else {
            world.predicted_with(super::DloParams::of(self.settings.model))
        }
    }

    /// The laying error (tolerance `tol`) after running `model`, a copy of the world, `horizon`
    /// steps ahead with the sideways offset `bias`; 1 more if the DLO is pulled on the way.
    fn predicted_error(&self, model: &World, bias: f64, horizon: usize, tol: f64) -> f64 {
        let mut w = model.clone();
        let mut e = self.clone();
        e.bias = bias;
        // The copy's gripper starts where the real one is (the servo lags its commands by up
        // to a few centimetres): started at the command, the copy's first step would jerk the
        // held end there.
        e.last = model
            .board()
            .to_board(*model.rod().nodes().last().expect("nodes"));
        let mut pulled = false;
        for _ in 0..horizon {
            let c = e.step(&w);
            w.step(c.tcp, c.tool_z, c.closed);
            pulled |= w.rod().report().max_elongation > PULL_LIMIT;
        }
        Self::laying_error(&w, tol) + if pulled { 1.0 } else { 0.0 }
    }

    /// What the expert would command `count` times every `every` steps from now on, `lead`
    /// steps early (a servo's lag made up for), with the world as it is (the expert itself does
    /// not advance): the targets of an action chunk.
    pub fn plan(
        &self,
        world: &World,
        lead: usize,
        count: usize,
        every: usize,
    ) -> Vec<ExpertCommand> {
        let mut ahead = self.clone();
        for _ in 0..lead {
            ahead.step(world);
        }
        let mut out = Vec::with_capacity(count);
        for _ in 0..count {
            let mut c = None;
            for _ in 0..every.max(1) {
                c = Some(ahead.step(world));
            }
            out.extend(c);
        }
        out
    }
}

fn sub(a: Vec3, b: Vec3) -> Vec3 {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

fn normalise(v: Vec3) -> Vec3 {
    let n = norm(v).max(1e-12);
    v.map(|x| x / n)
}

fn norm(v: Vec3) -> f64 {
    (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dlo::DloParams;
    use crate::dlo::world::EpisodeStart;
    use dlo_config::Task;

    /// Runs the expert kinematically (the TCP exactly where commanded) for up to `seconds`.
    fn run(task: Task, material: Material, seconds: f64) -> (World, Expert, Vec<ExpertCommand>) {
        let home = rt_core::robot::virtual_ur5e::VirtualUr5e::home();
        let s = EpisodeStart::find(task, material, 1, [0.0, 0.0, 0.15], home).expect("reachable");
        let mut world = World::new(task, material, 1, s.tcp, s.tool_z);
        let mut expert = Expert::new(ExpertSettings::for_material(material), &world, s.tcp);
        let mut commands = Vec::new();
        for _ in 0..(seconds / STEP) as usize {
            expert.look_ahead(&world);
            let c = expert.step(&world);
            world.step(c.tcp, c.tool_z, c.closed);
            commands.push(c);
            if expert.done() && world.verdict().is_some() {
                break;
            }
        }
        (world, expert, commands)
    }

    #[test]
    fn the_script_runs_through_to_release_and_a_verdict_within_its_speed_limit() {
        for task in Task::ALL {
            let (world, expert, commands) = run(task, Material::Cotton, 60.0);
            assert!(expert.done(), "{task:?}: finished, at {:?}", expert.phase());
            assert!(!world.held(), "{task:?}: released");
            assert!(world.verdict().is_some(), "{task:?}: judged");
            let limit = expert.settings().tcp_speed * STEP + 1e-9;
            for pair in commands.windows(2) {
                assert!(
                    norm(sub(pair[1].tcp, pair[0].tcp)) <= limit,
                    "{task:?}: speed"
                );
            }
            // Closed until it opens, then open for good.
            let opened = commands.iter().position(|c| !c.closed).expect("opens");
            assert!(commands[opened..].iter().all(|c| !c.closed));
            // It never pulls the DLO longer than it is.
            assert!(
                !world
                    .events()
                    .iter()
                    .any(|e| matches!(e, crate::dlo::WorldEvent::OverTension { .. })),
                "{task:?}: {:?}",
                world.events()
            );
        }
    }

    #[test]
    fn the_touchdown_and_the_laid_length_read_the_dlo_as_it_lies() {
        let home = rt_core::robot::virtual_ur5e::VirtualUr5e::home();
        let s = EpisodeStart::find(Task::C, Material::ThinAcrylic, 2, [0.0, 0.0, 0.15], home)
            .expect("reachable");
        let world = World::new(Task::C, Material::ThinAcrylic, 2, s.tcp, s.tool_z);
        // The C start lies out straight: down on the board nearly to the gripper, in the
        // groove along its first straight (3.2 cm) and a little into the corner at most.
        let td = Expert::touchdown(&world);
        assert!(td.along_dlo > 0.3, "{td:?}");
        let laid = Expert::laid_in_groove(&world);
        assert!(laid > 0.02 && laid <= 0.08, "{laid}");
    }

    /// An expert with `model`'s settings two seconds into laying `material` on C
    /// (kinematically, looking ahead two candidates each side), and its world.
    fn laying(material: Material, model: Material) -> (World, Expert) {
        let home = rt_core::robot::virtual_ur5e::VirtualUr5e::home();
        let s =
            EpisodeStart::find(Task::C, material, 3, [0.0, 0.0, 0.15], home).expect("reachable");
        let mut world = World::new(Task::C, material, 3, s.tcp, s.tool_z);
        let mut settings = ExpertSettings::for_material(model);
        settings.look_ahead.each_side = 2;
        let mut expert = Expert::new(settings, &world, s.tcp);
        let mut laid = 0;
        while laid < 1000 {
            expert.look_ahead(&world);
            let c = expert.step(&world);
            world.step(c.tcp, c.tool_z, c.closed);
            if matches!(expert.phase(), ExpertPhase::Lay(_)) {
                laid += 1;
            }
        }
        (world, expert)
    }

    /// What the look-ahead predicts for offset `bias`.
    fn predicted(world: &World, expert: &Expert, bias: f64) -> f64 {
        let model = expert.model_world(world);
        let horizon = (expert.settings.look_ahead.horizon / STEP).round() as usize;
        expert.predicted_error(
            &model,
            bias,
            horizon,
            world.board().profile.half_width - 0.001,
        )
    }

    #[test]
    fn the_look_ahead_keeps_the_offset_its_prediction_lays_closest_and_waits_its_interval() {
        let mut moved = 0;
        for (material, model) in [
            (Material::Silicone, Material::Silicone),
            (Material::Silicone, Material::Cotton),
        ] {
            let (world, mut expert) = laying(material, model);
            // Due now: the interval has passed since the last decision.
            expert.looked = Some(expert.steps - 1000);
            let before = expert.clone();
            expert.look_ahead(&world);
            let la = expert.settings.look_ahead;
            let candidates: Vec<f64> = (-(la.each_side as i64)..=la.each_side as i64)
                .map(|k| (before.bias + k as f64 * la.spacing).clamp(-MAX_STEER, MAX_STEER))
                .collect();
            let costs: Vec<f64> = candidates
                .iter()
                .map(|b| predicted(&world, &before, *b))
                .collect();
            let best = costs.iter().cloned().fold(f64::INFINITY, f64::min);
            let chosen = candidates
                .iter()
                .position(|b| *b == expert.bias)
                .expect("one of the candidates");
            assert!(
                costs[chosen] <= best + 1e-5,
                "{material:?} by {model:?}: chose {chosen} of {costs:?}"
            );
            moved += usize::from(expert.bias != before.bias);
            // Not due again until the interval has passed.
            let mut again = expert.clone();
            again.bias += 1.0;
            again.look_ahead(&world);
            assert_eq!(again.bias, expert.bias + 1.0);
        }
        // These two cases are chosen so that one of them changes its offset.
        assert!(moved > 0, "no offset changed");
    }

    #[test]
    fn a_model_of_another_material_predicts_with_its_physics_from_the_same_state() {
        let (world, _) = laying(Material::Silicone, Material::Silicone);
        let thin = DloParams::of(Material::ThinAcrylic);
        let model = world.predicted_with(thin);
        let (a, b) = (world.rod(), model.rod());
        assert_eq!(b.params().bending_stiffness, thin.bending_stiffness);
        assert_eq!(b.params().length, a.params().length);
        assert_eq!(a.nodes(), b.nodes());
        assert_eq!(a.velocities(), b.velocities());
        assert!((0..a.nodes().len()).all(|i| a.is_pinned(i) == b.is_pinned(i)));
        // Stepped the same way, the lighter, limper cord goes elsewhere.
        let (mut w1, mut w2) = (world.clone(), model);
        let held = *a.nodes().last().expect("nodes");
        for _ in 0..250 {
            w1.step(held, [0.0, 0.0, -1.0], true);
            w2.step(held, [0.0, 0.0, -1.0], true);
        }
        let apart = w1
            .rod()
            .nodes()
            .iter()
            .zip(w2.rod().nodes())
            .map(|(p, q)| norm(sub(*p, *q)))
            .fold(0.0, f64::max);
        assert!(apart > 1e-3, "{apart}");
    }
}
