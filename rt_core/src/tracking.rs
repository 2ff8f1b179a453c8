//! The tracker: the jerk that would bring the commanded state onto the reference.
//!
//! A cascade (position → velocity → acceleration → jerk) with feed-forward of the reference's own
//! derivatives, each stage saturated at its limit, so a large error never winds up: the position
//! stage asks for at most the speed from which half the acceleration limit can still stop on the
//! target (`√(a_max·|e|)`). What the tracker asks is only a wish; the limiter decides.

use crate::limiter::axis::{AxisLimits, AxisState};

/// Cascade gains, 1/s.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrackingGains {
    /// Position error → velocity.
    pub position: f64,
    /// Velocity error → acceleration.
    pub velocity: f64,
    /// Acceleration error → jerk.
    pub acceleration: f64,
}

impl Default for TrackingGains {
    /// Bandwidths 12, 40 and 120 rad/s: separated by ~3× per stage, well inside 500 Hz.
    fn default() -> Self {
        Self {
            position: 12.0,
            velocity: 40.0,
            acceleration: 120.0,
        }
    }
}

/// Reference position and derivatives of one joint at one instant.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct RefPoint {
    /// Position, rad.
    pub q: f64,
    /// Velocity, rad/s.
    pub v: f64,
    /// Acceleration, rad/s².
    pub a: f64,
    /// Jerk, rad/s³.
    pub j: f64,
}

/// The wished jerk for one joint.
#[inline]
pub fn wished_jerk(s: &AxisState, r: &RefPoint, l: &AxisLimits, g: &TrackingGains) -> f64 {
    // Feed forward only the share of the reference the joint can reproduce. A reference that
    // needs more acceleration or jerk than the limits allow (a jittery policy) would otherwise
    // keep the acceleration stage saturated on feed-forward alone, leaving the position loop no
    // authority, and the phase lag of the saturated motion integrates into drift. Scaled down,
    // such a reference is followed by feedback, smoothed; a feasible one is fed forward whole.
    let k = feedforward_share(r, l);
    let e = r.q - s.q;
    let stop_speed = (l.a_max * e.abs()).sqrt();
    let v_fb = (g.position * e).clamp(-stop_speed, stop_speed);
    let v_des = (k * r.v + v_fb).clamp(-l.v_max, l.v_max);
    let a_des = (k * r.a + g.velocity * (v_des - s.v)).clamp(-l.a_max, l.a_max);
    k * r.j + g.acceleration * (a_des - s.a)
}

/// The share of the reference's derivatives that the limits can reproduce: 1 when its
/// acceleration and jerk are within the limits, less in proportion to the worst excess.
#[inline]
pub fn feedforward_share(r: &RefPoint, l: &AxisLimits) -> f64 {
    let mut k: f64 = 1.0;
    if r.a.abs() > l.a_max {
        k = k.min(l.a_max / r.a.abs());
    }
    if r.j.abs() > l.j_max {
        k = k.min(l.j_max / r.j.abs());
    }
    k
}
