//! The safety layer: the last stage before the wire.
//!
//! Each tick it takes the commanded state of all joints and the jerk the tracker would like, and
//! returns the next commanded state, as close to that wish as the limits allow:
//! jerk → acceleration → velocity are clamped per tick, then the position box and the TCP
//! workspace box are protected by planning the braking ahead (see [`axis`]): a next state is only
//! accepted when braking from it stays inside both boxes. When the wish is not acceptable the
//! limiter bisects between it and the braking step, which is always acceptable.

pub mod axis;

use axis::{AxisLimits, AxisState};

use crate::JOINTS;
use crate::kinematics::{Ur5eKinematics, WorkspaceBox};

/// Bisection steps between the braking step and the wish (2⁻¹² of the difference).
const BISECTION_STEPS: usize = 12;

/// Which limits shaped a tick's command (a bit set, for telemetry).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct ActiveLimits(pub u8);

impl ActiveLimits {
    /// The jerk limit clipped the wish.
    pub const JERK: u8 = 1;
    /// The acceleration limit clipped the wish.
    pub const ACCELERATION: u8 = 2;
    /// The velocity limit clipped the wish.
    pub const VELOCITY: u8 = 4;
    /// Planning the braking ahead (to stay inside the position box, or under the velocity
    /// limit once the acceleration is turned round) shaped the command.
    pub const AHEAD: u8 = 8;
    /// Braking ahead of the TCP workspace box shaped the command.
    pub const WORKSPACE: u8 = 16;

    /// Whether `flag` is set.
    pub fn has(self, flag: u8) -> bool {
        self.0 & flag != 0
    }
}

/// Everything the limiter enforces.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Limits {
    /// Per-joint limits.
    pub axes: [AxisLimits; JOINTS],
    /// TCP box.
    pub workspace: WorkspaceBox,
    /// Kinematics used to place the TCP.
    pub kinematics: Ur5eKinematics,
    /// Tick period, s.
    pub period: f64,
}

impl Limits {
    /// Limits from the validated configuration.
    pub fn from_config(servo: &dlo_config::ServoConfig) -> Self {
        let l = &servo.limits;
        Self {
            axes: std::array::from_fn(|i| AxisLimits {
                q_min: l.position_min[i],
                q_max: l.position_max[i],
                v_max: l.velocity[i],
                a_max: l.acceleration[i],
                j_max: l.jerk[i],
            }),
            workspace: WorkspaceBox {
                min: servo.workspace.min,
                max: servo.workspace.max,
            },
            kinematics: Ur5eKinematics::new(servo.workspace.tool_offset),
            period: servo.period_s,
        }
    }
}

/// Draws the joint position boxes `q ± joint_half` and the TCP workspace box `tcp(q) ± tcp_half`
/// into a servo configuration: a tight operating envelope around a pose (tests and benches use
/// it to make the limiter work).
pub fn boxes_around(
    servo: &mut dlo_config::ServoConfig,
    q: &[f64; JOINTS],
    joint_half: &[f64; JOINTS],
    tcp_half: &[f64; 3],
) {
    for i in 0..JOINTS {
        servo.limits.position_min[i] = q[i] - joint_half[i];
        servo.limits.position_max[i] = q[i] + joint_half[i];
    }
    let tcp = Ur5eKinematics::new(servo.workspace.tool_offset).tcp(q);
    for k in 0..3 {
        servo.workspace.min[k] = tcp[k] - tcp_half[k];
        servo.workspace.max[k] = tcp[k] + tcp_half[k];
    }
}

/// Why a pose cannot be commanded at rest (arming from it is refused).
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum PoseError {
    /// A joint value is NaN or infinite.
    #[error("joint {joint} position is not finite ({value})")]
    NonFinite {
        /// Joint index.
        joint: usize,
        /// The value.
        value: f64,
    },
    /// A joint lies outside the configured position box.
    #[error(
        "joint {joint} is at {value:.4} rad, outside the configured box [{min:.4}, {max:.4}] rad: move it inside (freedrive or the teach pendant) before arming"
    )]
    OutsidePositionBox {
        /// Joint index.
        joint: usize,
        /// The value.
        value: f64,
        /// Lower end of the box.
        min: f64,
        /// Upper end of the box.
        max: f64,
    },
    /// The TCP lies outside the configured workspace box.
    #[error("the TCP is at ({:.3}, {:.3}, {:.3}) m, outside the configured workspace box: move the robot inside or widen servo.workspace", .tcp[0], .tcp[1], .tcp[2])]
    OutsideWorkspace {
        /// TCP position, m.
        tcp: [f64; 3],
    },
}

/// The result of one limited tick.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LimitedStep {
    /// Next commanded state of every joint.
    pub next: [AxisState; JOINTS],
    /// The jerk applied, rad/s³.
    pub jerk: [f64; JOINTS],
    /// Which limits shaped the command.
    pub active: ActiveLimits,
}

/// The limiter. Built once; [`Limiter::limit`] never allocates.
#[derive(Debug, Clone)]
pub struct Limiter {
    limits: Limits,
    max_ticks: usize,
    lever_arms: [f64; JOINTS],
}

impl Limiter {
    /// A limiter enforcing `limits`.
    pub fn new(limits: Limits) -> Self {
        let max_ticks = limits
            .axes
            .iter()
            .map(|a| axis::max_brake_ticks(a, limits.period))
            .max()
            .unwrap_or(1);
        Self {
            lever_arms: limits.kinematics.lever_arms(),
            max_ticks,
            limits,
        }
    }

    /// The limits enforced.
    pub fn limits(&self) -> &Limits {
        &self.limits
    }

    /// Most braking ticks any joint needs to stop (bounds the limiter's work per tick).
    pub fn max_brake_ticks(&self) -> usize {
        self.max_ticks
    }

    /// Checks that `q` may be commanded at rest: finite, inside the box and the workspace.
    pub fn check_pose(&self, q: &[f64; JOINTS]) -> Result<(), PoseError> {
        for (joint, (&value, l)) in q.iter().zip(&self.limits.axes).enumerate() {
            if !value.is_finite() {
                return Err(PoseError::NonFinite { joint, value });
            }
            if value < l.q_min || value > l.q_max {
                return Err(PoseError::OutsidePositionBox {
                    joint,
                    value,
                    min: l.q_min,
                    max: l.q_max,
                });
            }
        }
        let p = self.limits.kinematics.tcp(q);
        if !self.limits.workspace.contains(&p) {
            return Err(PoseError::OutsideWorkspace {
                tcp: [p.x, p.y, p.z],
            });
        }
        Ok(())
    }

    /// One braking tick of every joint (always acceptable from an accepted state).
    pub fn brake(&self, s: &[AxisState; JOINTS]) -> LimitedStep {
        let h = self.limits.period;
        let next: [AxisState; JOINTS] =
            std::array::from_fn(|i| axis::brake_step(s[i], &self.limits.axes[i], h));
        let jerk = std::array::from_fn(|i| (next[i].a - s[i].a) / h);
        LimitedStep {
            next,
            jerk,
            active: ActiveLimits::default(),
        }
    }

    /// Whether every joint may brake to rest inside its box and the TCP inside the workspace.
    pub fn is_feasible(&self, s: &[AxisState; JOINTS]) -> bool {
        let h = self.limits.period;
        s.iter()
            .zip(&self.limits.axes)
            .all(|(s, l)| axis::is_feasible(s, l, h, self.max_ticks))
            && self.workspace_feasible(s)
    }

    /// The next commanded state, as close to `wish` (jerk per joint) as the limits allow.
    /// `s` must be an accepted state (the previous output, or rest inside both boxes).
    pub fn limit(&self, s: &[AxisState; JOINTS], wish: &[f64; JOINTS]) -> LimitedStep {
        let h = self.limits.period;
        let mut active = 0u8;
        let braking = self.brake(s);
        let mut next = [AxisState::default(); JOINTS];
        let mut jerk = [0.0; JOINTS];
        for i in 0..JOINTS {
            let (l, si) = (&self.limits.axes[i], s[i]);
            let jb = braking.jerk[i];
            let (j, flags) = clamp_jerk(wish[i], &si, l, h);
            active |= flags;
            let j = if j.is_nan() { jb } else { j };
            let candidate = axis::step(si, j, h);
            if axis::is_feasible(&candidate, l, h, self.max_ticks) {
                next[i] = candidate;
                jerk[i] = j;
                continue;
            }
            active |= ActiveLimits::AHEAD;
            // Bisect on the blend between braking (lo, acceptable) and the wish (hi, not).
            let (mut lo, mut hi) = (0.0f64, 1.0f64);
            let mut best = (braking.next[i], jb);
            for _ in 0..BISECTION_STEPS {
                let mid = 0.5 * (lo + hi);
                let jm = jb + mid * (j - jb);
                let c = axis::step(si, jm, h);
                if axis::is_feasible(&c, l, h, self.max_ticks) {
                    lo = mid;
                    best = (c, jm);
                } else {
                    hi = mid;
                }
            }
            next[i] = best.0;
            jerk[i] = best.1;
        }
        if !self.workspace_feasible(&next) {
            active |= ActiveLimits::WORKSPACE;
            let wished = (next, jerk);
            next = braking.next;
            jerk = braking.jerk;
            let (mut lo, mut hi) = (0.0f64, 1.0f64);
            for _ in 0..BISECTION_STEPS {
                let mid = 0.5 * (lo + hi);
                let c: [AxisState; JOINTS] = std::array::from_fn(|i| {
                    axis::step(
                        s[i],
                        braking.jerk[i] + mid * (wished.1[i] - braking.jerk[i]),
                        h,
                    )
                });
                if self.is_feasible(&c) {
                    lo = mid;
                    next = c;
                    jerk = std::array::from_fn(|i| {
                        braking.jerk[i] + mid * (wished.1[i] - braking.jerk[i])
                    });
                } else {
                    hi = mid;
                }
            }
        }
        LimitedStep {
            next,
            jerk,
            active: ActiveLimits(active),
        }
    }

    /// Braking every joint from `s` keeps the TCP inside the workspace box.
    fn workspace_feasible(&self, s: &[AxisState; JOINTS]) -> bool {
        let lim = &self.limits;
        let q: [f64; JOINTS] = std::array::from_fn(|i| s[i].q);
        let mut margin = lim.workspace.margin(&lim.kinematics.tcp(&q));
        if margin < 0.0 || margin.is_nan() {
            return false;
        }
        let h = lim.period;
        let bound: f64 = (0..JOINTS)
            .map(|i| self.lever_arms[i] * axis::brake_travel_bound(&s[i], &lim.axes[i], h))
            .sum();
        if margin > bound {
            return true;
        }
        // Roll braking out, placing the TCP again only when the joints may have moved it as far
        // as the last known margin (the lever arms bound TCP motion per radian of each joint).
        let mut s = *s;
        let mut moved = 0.0;
        for _ in 0..self.max_ticks {
            if s.iter().all(AxisState::is_rest) {
                return true;
            }
            for ((si, l), arm) in s.iter_mut().zip(&lim.axes).zip(&self.lever_arms) {
                let n = axis::brake_step(*si, l, h);
                moved += arm * (n.q - si.q).abs();
                *si = n;
            }
            if moved >= margin {
                let q: [f64; JOINTS] = std::array::from_fn(|i| s[i].q);
                margin = lim.workspace.margin(&lim.kinematics.tcp(&q));
                if margin < 0.0 {
                    return false;
                }
                moved = 0.0;
            }
        }
        s.iter().all(AxisState::is_rest)
    }
}

/// Clamps a wished jerk to the jerk limit and to what keeps the next acceleration and velocity
/// inside their limits; returns the jerk and the limits that clipped it. NaN when the interval is
/// empty or the wish is not finite (the caller then brakes).
fn clamp_jerk(wish: f64, s: &AxisState, l: &AxisLimits, h: f64) -> (f64, u8) {
    if !wish.is_finite() {
        return (f64::NAN, 0);
    }
    let mut flags = 0;
    let acc_lo = (-l.a_max - s.a) / h;
    let acc_hi = (l.a_max - s.a) / h;
    let vel_lo = ((-l.v_max - s.v) / h - s.a) / h;
    let vel_hi = ((l.v_max - s.v) / h - s.a) / h;
    let lo = (-l.j_max).max(acc_lo).max(vel_lo);
    let hi = l.j_max.min(acc_hi).min(vel_hi);
    if lo > hi {
        return (f64::NAN, ActiveLimits::VELOCITY);
    }
    let j = wish.clamp(lo, hi);
    if j != wish {
        flags |= if wish.abs() > l.j_max && (j == l.j_max || j == -l.j_max) {
            ActiveLimits::JERK
        } else if j == acc_lo || j == acc_hi {
            ActiveLimits::ACCELERATION
        } else {
            ActiveLimits::VELOCITY
        };
    }
    (j, flags)
}
