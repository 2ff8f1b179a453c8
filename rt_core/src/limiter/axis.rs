//! One joint's commanded dynamics, its braking law, and the feasibility test built on it.
//!
//! The commanded stream is a discrete triple integrator, advanced once per tick of length `h` with
//! the semi-implicit Euler rule `a' = a + h·j, v' = v + h·a', q' = q + h·v'`. With this rule the
//! finite differences of the positions on the wire *are* the commanded velocity and acceleration
//! (up to rounding), so the limits hold for what the robot receives, not for an internal model.
//!
//! Safety rests on one invariant: a state is *feasible* when braking from it with
//! [`brake_step`] reaches rest without leaving the position box or exceeding any limit. Braking is
//! a feedback law, so the braking trajectory from the next braking state is the rest of the
//! current one: if the current state is feasible, its braking successor is too. The limiter
//! therefore always has a feasible choice, and only ever picks feasible states.

/// Limits of one joint, in rad, rad/s, rad/s², rad/s³.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AxisLimits {
    /// Lower end of the position box.
    pub q_min: f64,
    /// Upper end of the position box.
    pub q_max: f64,
    /// Maximum |velocity|.
    pub v_max: f64,
    /// Maximum |acceleration|.
    pub a_max: f64,
    /// Maximum |jerk|.
    pub j_max: f64,
}

/// Commanded position, velocity and acceleration of one joint.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct AxisState {
    /// Position, rad.
    pub q: f64,
    /// Velocity, rad/s.
    pub v: f64,
    /// Acceleration, rad/s².
    pub a: f64,
}

impl AxisState {
    /// At rest at `q`.
    pub fn rest(q: f64) -> Self {
        Self { q, v: 0.0, a: 0.0 }
    }

    /// Exactly at rest (braking keeps such a state where it is forever).
    pub fn is_rest(&self) -> bool {
        self.v == 0.0 && self.a == 0.0
    }
}

/// One tick of the commanded dynamics under jerk `j`.
#[inline]
pub fn step(s: AxisState, j: f64, h: f64) -> AxisState {
    let a = s.a + h * j;
    let v = s.v + h * a;
    AxisState {
        q: s.q + h * v,
        v,
        a,
    }
}

/// The state satisfies the position box and the velocity and acceleration limits.
#[inline]
pub fn within(s: &AxisState, l: &AxisLimits) -> bool {
    s.q >= l.q_min && s.q <= l.q_max && s.v.abs() <= l.v_max && s.a.abs() <= l.a_max
}

/// The braking law: one tick towards rest, within the jerk and acceleration limits.
///
/// Far from rest it follows the switching curve `a = −sign(v)·min(a_max, √(j_max·|v|))`, which
/// needs only half the jerk limit, so the other half absorbs the discretisation. Close to rest it
/// lands exactly: `v' = 0` now and `a' = 0` on the next tick, which makes rest reachable in finite
/// time and keeps it (the state is then bit-exactly still).
#[inline]
pub fn brake_step(s: AxisState, l: &AxisLimits, h: f64) -> AxisState {
    if s.is_rest() {
        return s;
    }
    // Landing: choose a' so that v' = v + h·a' is exactly zero, then a'' = 0 next tick.
    let a_land = -s.v / h;
    if a_land.abs() <= l.a_max
        && ((a_land - s.a) / h).abs() <= l.j_max
        && (a_land / h).abs() <= l.j_max
    {
        return AxisState {
            q: s.q,
            v: 0.0,
            a: a_land,
        };
    }
    let curve = (l.j_max * s.v.abs()).sqrt().min(l.a_max);
    let target = if s.v > 0.0 {
        -curve
    } else if s.v < 0.0 {
        curve
    } else {
        0.0
    };
    let j = ((target - s.a) / h).clamp(-l.j_max, l.j_max);
    step(s, j, h)
}

/// Most ticks braking can take from any state within the limits before it is at rest.
///
/// Braking first turns the acceleration round (at most `2·a_max/j_max`), then sheds the peak
/// velocity at `a_max` or along the √ curve (`v_peak/a_max + 2·a_max/j_max`); twice that, plus a
/// margin of ticks for the landing, bounds it. The unit test `braking_lands_within_bound` checks it.
pub fn max_brake_ticks(l: &AxisLimits, h: f64) -> usize {
    let v_peak = l.v_max + l.a_max * l.a_max / (2.0 * l.j_max);
    let t = 2.0 * (4.0 * l.a_max / l.j_max + v_peak / l.a_max);
    (t / h).ceil() as usize + 64
}

/// An upper bound on the total distance the joint travels while braking from `s` (used to skip
/// the braking roll-out when the box is far away; `bound_covers_braking_travel` checks it).
#[inline]
pub fn brake_travel_bound(s: &AxisState, l: &AxisLimits, h: f64) -> f64 {
    // Whichever way the acceleration points, turning it round adds at most a²/2j of speed (when
    // it points against v, the joint may reverse and travel that far the other way).
    let v_peak = s.v.abs() + s.a * s.a / (2.0 * l.j_max) + 2.0 * l.j_max * h * h + l.a_max * h;
    let t = (s.a.abs() + l.a_max) / l.j_max + v_peak / l.a_max + 2.0 * l.a_max / l.j_max + 8.0 * h;
    1.25 * v_peak * t + 1e-9
}

/// An upper bound on |v| while braking from `s` (`bound_covers_braking_travel` checks it).
#[inline]
pub fn brake_speed_bound(s: &AxisState, l: &AxisLimits, h: f64) -> f64 {
    // Acceleration along v adds up to a²/2j (+ one tick's discretisation) before it is turned
    // round; acceleration against v may reverse the joint, to at most a²/2j the other way.
    let a_away = if s.v >= 0.0 {
        s.a.max(0.0)
    } else {
        (-s.a).max(0.0)
    };
    let slack = l.a_max * h;
    let along = s.v.abs() + a_away * a_away / (2.0 * l.j_max) + slack;
    let reverse = s.a * s.a / (2.0 * l.j_max) + slack;
    along.max(reverse)
}

/// Whether braking from `s` stays inside the limits until rest. Cheap when the box is further
/// than [`brake_travel_bound`]; otherwise a roll-out of at most `max_ticks` braking steps.
#[inline]
pub fn is_feasible(s: &AxisState, l: &AxisLimits, h: f64, max_ticks: usize) -> bool {
    if !within(s, l) {
        return false;
    }
    let d = brake_travel_bound(s, l, h);
    if s.q - d >= l.q_min && s.q + d <= l.q_max && brake_speed_bound(s, l, h) <= l.v_max {
        return true;
    }
    brake_rollout_ok(*s, l, h, max_ticks)
}

/// Rolls braking out from `s` and reports whether it reaches rest inside the limits.
pub fn brake_rollout_ok(mut s: AxisState, l: &AxisLimits, h: f64, max_ticks: usize) -> bool {
    for _ in 0..max_ticks {
        if s.is_rest() {
            return true;
        }
        s = brake_step(s, l, h);
        if !within(&s, l) {
            return false;
        }
    }
    s.is_rest()
}

#[cfg(test)]
mod tests {
    use super::*;

    const H: f64 = 0.002;

    fn lim() -> AxisLimits {
        AxisLimits {
            q_min: -3.0,
            q_max: 3.0,
            v_max: 3.0,
            a_max: 5.0,
            j_max: 100.0,
        }
    }

    /// Deterministic pseudo-random states spread over the limits (and at their edges).
    fn states(l: &AxisLimits, n: usize) -> impl Iterator<Item = AxisState> + '_ {
        let mut x: u64 = 0x9E37_79B9_7F4A_7C15;
        let mut next = move || {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            (x >> 11) as f64 / (1u64 << 53) as f64 * 2.0 - 1.0
        };
        (0..n).map(move |i| {
            let edge = |u: f64| if i % 7 == 0 { u.signum() } else { u };
            AxisState {
                q: 0.0,
                v: edge(next()) * l.v_max,
                a: edge(next()) * l.a_max,
            }
        })
    }

    #[test]
    fn braking_lands_within_bound_and_respects_jerk_and_acceleration() {
        for l in [
            lim(),
            AxisLimits {
                a_max: 0.5,
                j_max: 10.0,
                ..lim()
            },
            AxisLimits {
                a_max: 40.0,
                j_max: 1000.0,
                ..lim()
            },
        ] {
            let n_max = max_brake_ticks(&l, H);
            let l_free = AxisLimits {
                q_min: -1e9,
                q_max: 1e9,
                v_max: 1e9,
                ..l
            };
            for s0 in states(&l, 20_000) {
                let mut s = s0;
                let mut ticks = 0;
                while !s.is_rest() {
                    let n = brake_step(s, &l, H);
                    let j = (n.a - s.a) / H;
                    assert!(j.abs() <= l.j_max * (1.0 + 1e-12), "jerk {j} from {s:?}");
                    assert!(n.a.abs() <= l.a_max, "acc {} from {s:?}", n.a);
                    s = n;
                    ticks += 1;
                    assert!(
                        ticks <= n_max,
                        "no rest after {n_max} ticks from {s0:?} ({l:?})"
                    );
                }
                assert!(brake_rollout_ok(s0, &l_free, H, n_max));
            }
        }
    }

    #[test]
    fn bound_covers_braking_travel() {
        let l = lim();
        let n_max = max_brake_ticks(&l, H);
        for s0 in states(&l, 20_000) {
            let bound = brake_travel_bound(&s0, &l, H);
            let speed_bound = brake_speed_bound(&s0, &l, H);
            let (mut s, mut travel, mut speed) = (s0, 0.0, s0.v.abs());
            for _ in 0..n_max {
                let n = brake_step(s, &l, H);
                travel += (n.q - s.q).abs();
                speed = f64::max(speed, n.v.abs());
                s = n;
            }
            assert!(
                travel <= bound,
                "travel {travel} > bound {bound} from {s0:?}"
            );
            assert!(
                speed <= speed_bound,
                "speed {speed} > bound {speed_bound} from {s0:?}"
            );
        }
    }

    #[test]
    fn braking_successor_of_a_feasible_state_is_feasible() {
        let l = AxisLimits {
            q_min: -0.2,
            q_max: 0.2,
            ..lim()
        };
        let n_max = max_brake_ticks(&l, H);
        for mut s in states(&l, 5_000) {
            s.q = 0.19;
            if !is_feasible(&s, &l, H, n_max) {
                continue;
            }
            for _ in 0..n_max {
                s = brake_step(s, &l, H);
                assert!(is_feasible(&s, &l, H, n_max), "{s:?}");
            }
        }
    }

    #[test]
    fn moving_towards_a_near_wall_is_infeasible_and_rest_inside_is_feasible() {
        let l = lim();
        let n = max_brake_ticks(&l, H);
        assert!(!is_feasible(
            &AxisState {
                q: 2.9,
                v: 3.0,
                a: 0.0
            },
            &l,
            H,
            n
        ));
        assert!(is_feasible(&AxisState::rest(2.999), &l, H, n));
        assert!(!is_feasible(&AxisState::rest(3.001), &l, H, n));
        assert!(
            !is_feasible(
                &AxisState {
                    q: 0.0,
                    v: 3.1,
                    a: 5.0
                },
                &l,
                H,
                n
            ),
            "velocity would overshoot"
        );
    }
}
