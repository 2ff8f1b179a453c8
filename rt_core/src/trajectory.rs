//! The servo's reference trajectory: piecewise polynomials through a chunk's timestamped
//! waypoints, and the splice that replaces its future without a jump.
//!
//! A splice at time `t_s` keeps the current reference up to `t_s` (the committed part), then
//! continues from the reference's own position, velocity and acceleration at `t_s` through the new
//! waypoints due after it: a natural cubic spline (clamped to the start velocity) through the
//! waypoints, whose first segment is replaced by a quintic that also matches the start
//! acceleration. The reference is therefore C² across every splice. Storage is fixed at
//! construction; splicing and evaluation never allocate.

use crate::chunk::MAX_ACTIONS;
use crate::{JOINTS, Joints};

/// Segments the reference can hold: one chunk's worth plus a committed part of fine segments.
pub const MAX_SEGMENTS: usize = 4 * MAX_ACTIONS + 2;

/// Most knots of one splice: the start plus every action of a chunk.
const MAX_KNOTS: usize = MAX_ACTIONS + 1;

/// One polynomial piece, `q(t) = Σ c[k]·(t − t0)^k` per joint.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Segment {
    t0: f64,
    t1: f64,
    c: [[f64; 6]; JOINTS],
}

const EMPTY: Segment = Segment {
    t0: 0.0,
    t1: 0.0,
    c: [[0.0; 6]; JOINTS],
};

/// The reference at one instant.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct RefSample {
    /// Position, rad.
    pub q: Joints,
    /// Velocity, rad/s.
    pub v: Joints,
    /// Acceleration, rad/s².
    pub a: Joints,
    /// Jerk, rad/s³.
    pub j: Joints,
    /// Gripper target, fraction of the stroke.
    pub gripper: f64,
    /// The instant is past the last waypoint (the reference holds the last one).
    pub exhausted: bool,
}

/// The start of a splice: where the new part begins.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SpliceStart {
    /// Time, s.
    pub t: f64,
    /// Position, rad.
    pub q: Joints,
    /// Velocity, rad/s.
    pub v: Joints,
    /// Acceleration, rad/s².
    pub a: Joints,
    /// Gripper target.
    pub gripper: f64,
}

/// A timestamped waypoint: joint targets and gripper target.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Waypoint {
    /// Due time, s.
    pub t: f64,
    /// Joint targets, rad.
    pub q: Joints,
    /// Gripper target.
    pub gripper: f64,
}

/// The reference trajectory.
#[derive(Debug, Clone)]
pub struct Reference {
    segs: Box<[Segment; MAX_SEGMENTS]>,
    len: usize,
    grip_t: [f64; MAX_KNOTS],
    grip_v: [f64; MAX_KNOTS],
    grip_len: usize,
}

impl Default for Reference {
    fn default() -> Self {
        Self::new()
    }
}

impl Reference {
    /// An empty reference (nothing to track).
    pub fn new() -> Self {
        Self {
            segs: Box::new([EMPTY; MAX_SEGMENTS]),
            len: 0,
            grip_t: [0.0; MAX_KNOTS],
            grip_v: [0.0; MAX_KNOTS],
            grip_len: 0,
        }
    }

    /// Forgets everything (the servo then holds or brakes on its own).
    pub fn clear(&mut self) {
        self.len = 0;
        self.grip_len = 0;
    }

    /// Whether there is a reference at all.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Time of the last waypoint, s.
    pub fn end_time(&self) -> Option<f64> {
        (self.len > 0).then(|| self.segs[self.len - 1].t1)
    }

    /// Evaluates the reference at `t` (binary search over the segments).
    pub fn sample(&self, t: f64) -> Option<RefSample> {
        if self.len == 0 {
            return None;
        }
        let k = self.segs[..self.len]
            .partition_point(|s| s.t1 <= t)
            .min(self.len - 1);
        let seg = &self.segs[k];
        let last = self.segs[self.len - 1];
        let mut out = RefSample {
            gripper: self.gripper_at(t),
            ..RefSample::default()
        };
        if t >= last.t1 {
            let tau = last.t1 - last.t0;
            for i in 0..JOINTS {
                out.q[i] = poly(&last.c[i], tau).0;
            }
            out.exhausted = true;
            return Some(out);
        }
        let tau = (t - seg.t0).max(0.0);
        for i in 0..JOINTS {
            let (q, v, a, j) = poly(&seg.c[i], tau);
            out.q[i] = q;
            out.v[i] = v;
            out.a[i] = a;
            out.j[i] = j;
        }
        Some(out)
    }

    fn gripper_at(&self, t: f64) -> f64 {
        let n = self.grip_len;
        if n == 0 {
            return 0.0;
        }
        if t <= self.grip_t[0] {
            return self.grip_v[0];
        }
        for k in 1..n {
            if t < self.grip_t[k] {
                let (t0, t1) = (self.grip_t[k - 1], self.grip_t[k]);
                let u = (t - t0) / (t1 - t0);
                return self.grip_v[k - 1] + u * (self.grip_v[k] - self.grip_v[k - 1]);
            }
        }
        self.grip_v[n - 1]
    }

    /// Replaces the reference after `start.t` by a C² curve through `waypoints` (strictly
    /// increasing times, all after `start.t`, at most [`MAX_ACTIONS`]). The part of the current
    /// reference between `now` and `start.t` is kept; what ended before `now` is dropped.
    pub fn splice(&mut self, now: f64, start: &SpliceStart, waypoints: &[Waypoint]) {
        let n = waypoints.len().min(MAX_ACTIONS);
        // Keep the committed part [now, start.t) of the current reference.
        let mut kept = 0;
        for k in 0..self.len {
            let seg = self.segs[k];
            if seg.t1 <= now || seg.t0 >= start.t {
                continue;
            }
            if kept + 1 + n > MAX_SEGMENTS {
                break;
            }
            self.segs[kept] = Segment {
                t1: seg.t1.min(start.t),
                ..seg
            };
            kept += 1;
        }
        if n == 0 {
            self.len = kept;
            return;
        }
        let mut x = [0.0; MAX_KNOTS];
        x[0] = start.t;
        for (k, w) in waypoints[..n].iter().enumerate() {
            x[k + 1] = w.t;
        }
        let mut y = [0.0; MAX_KNOTS];
        let mut m = [0.0; MAX_KNOTS];
        for i in 0..JOINTS {
            y[0] = start.q[i];
            for (k, w) in waypoints[..n].iter().enumerate() {
                y[k + 1] = w.q[i];
            }
            spline_second_derivatives(&x[..=n], &y[..=n], start.v[i], &mut m[..=n]);
            for k in 0..n {
                let seg = &mut self.segs[kept + k];
                let hk = x[k + 1] - x[k];
                let b = (y[k + 1] - y[k]) / hk - hk * (2.0 * m[k] + m[k + 1]) / 6.0;
                seg.t0 = x[k];
                seg.t1 = x[k + 1];
                seg.c[i] = [
                    y[k],
                    b,
                    m[k] / 2.0,
                    (m[k + 1] - m[k]) / (6.0 * hk),
                    0.0,
                    0.0,
                ];
            }
            // First piece: quintic matching (q, v, a) at both ends, so the splice is C².
            let first = &mut self.segs[kept];
            let hk = x[1] - x[0];
            let (q1, v1, a1, _) = poly(&first.c[i], hk);
            first.c[i] = quintic(start.q[i], start.v[i], start.a[i], q1, v1, a1, hk);
        }
        self.len = kept + n;
        self.grip_t[0] = start.t;
        self.grip_v[0] = start.gripper;
        for (k, w) in waypoints[..n].iter().enumerate() {
            self.grip_t[k + 1] = w.t;
            self.grip_v[k + 1] = w.gripper;
        }
        self.grip_len = n + 1;
    }
}

/// Position and its first three derivatives of `Σ c[k]·τ^k`.
#[inline]
fn poly(c: &[f64; 6], t: f64) -> (f64, f64, f64, f64) {
    let q = c[0] + t * (c[1] + t * (c[2] + t * (c[3] + t * (c[4] + t * c[5]))));
    let v = c[1] + t * (2.0 * c[2] + t * (3.0 * c[3] + t * (4.0 * c[4] + t * 5.0 * c[5])));
    let a = 2.0 * c[2] + t * (6.0 * c[3] + t * (12.0 * c[4] + t * 20.0 * c[5]));
    let j = 6.0 * c[3] + t * (24.0 * c[4] + t * 60.0 * c[5]);
    (q, v, a, j)
}

/// Quintic on `[0, t]` with the given position, velocity and acceleration at both ends.
fn quintic(q0: f64, v0: f64, a0: f64, q1: f64, v1: f64, a1: f64, t: f64) -> [f64; 6] {
    let (t2, t3) = (t * t, t * t * t);
    let dq = q1 - q0;
    [
        q0,
        v0,
        a0 / 2.0,
        (20.0 * dq - (8.0 * v1 + 12.0 * v0) * t - (3.0 * a0 - a1) * t2) / (2.0 * t3),
        (-30.0 * dq + (14.0 * v1 + 16.0 * v0) * t + (3.0 * a0 - 2.0 * a1) * t2) / (2.0 * t3 * t),
        (12.0 * dq - 6.0 * (v1 + v0) * t - (a0 - a1) * t2) / (2.0 * t3 * t2),
    ]
}

/// Second derivatives of the cubic spline through `(x, y)` with slope `v0` at the start and a
/// natural end (zero second derivative), by the Thomas algorithm on the stack.
fn spline_second_derivatives(x: &[f64], y: &[f64], v0: f64, m: &mut [f64]) {
    let n = x.len() - 1;
    let mut sub = [0.0; MAX_KNOTS];
    let mut diag = [0.0; MAX_KNOTS];
    let mut sup = [0.0; MAX_KNOTS];
    let mut rhs = [0.0; MAX_KNOTS];
    let h0 = x[1] - x[0];
    diag[0] = 2.0 * h0;
    sup[0] = h0;
    rhs[0] = 6.0 * ((y[1] - y[0]) / h0 - v0);
    for k in 1..n {
        let (hl, hr) = (x[k] - x[k - 1], x[k + 1] - x[k]);
        sub[k] = hl;
        diag[k] = 2.0 * (hl + hr);
        sup[k] = hr;
        rhs[k] = 6.0 * ((y[k + 1] - y[k]) / hr - (y[k] - y[k - 1]) / hl);
    }
    // Natural end: m[n] = 0.
    diag[n] = 1.0;
    sub[n] = 0.0;
    rhs[n] = 0.0;
    for k in 1..=n {
        let w = sub[k] / diag[k - 1];
        diag[k] -= w * sup[k - 1];
        rhs[k] -= w * rhs[k - 1];
    }
    m[n] = rhs[n] / diag[n];
    for k in (0..n).rev() {
        m[k] = (rhs[k] - sup[k] * m[k + 1]) / diag[k];
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn wp(t: f64, q: f64) -> Waypoint {
        Waypoint {
            t,
            q: [q; JOINTS],
            gripper: q,
        }
    }

    fn start(t: f64, q: f64, v: f64, a: f64) -> SpliceStart {
        SpliceStart {
            t,
            q: [q; JOINTS],
            v: [v; JOINTS],
            a: [a; JOINTS],
            gripper: 0.0,
        }
    }

    #[test]
    fn passes_through_waypoints_and_matches_start_state() {
        let mut r = Reference::new();
        let w = [wp(0.1, 0.2), wp(0.2, 0.1), wp(0.3, 0.4), wp(0.4, 0.4)];
        r.splice(0.0, &start(0.0, 0.0, 0.5, -1.0), &w);
        let s0 = r.sample(0.0).unwrap();
        assert!(
            (s0.q[0]).abs() < 1e-12 && (s0.v[0] - 0.5).abs() < 1e-9 && (s0.a[0] + 1.0).abs() < 1e-9
        );
        for p in &w[..3] {
            let s = r.sample(p.t).unwrap();
            assert!((s.q[3] - p.q[3]).abs() < 1e-9, "{} vs {}", s.q[3], p.q[3]);
        }
        let end = r.sample(0.5).unwrap();
        assert!(end.exhausted && (end.q[0] - 0.4).abs() < 1e-12 && end.v[0] == 0.0);
    }

    #[test]
    fn splice_is_c2_and_keeps_the_committed_part() {
        let mut r = Reference::new();
        let w: Vec<_> = (1..=16)
            .map(|k| wp(0.05 * k as f64, (k as f64 * 0.3).sin()))
            .collect();
        r.splice(0.0, &start(0.0, 0.0, 0.0, 0.0), &w);
        let before = r.sample(0.12).unwrap();
        let ts = 0.137;
        let at = r.sample(ts).unwrap();
        let new: Vec<_> = (1..=16)
            .map(|k| wp(0.1 + 0.05 * k as f64, 0.3 + 0.1 * (k as f64).cos()))
            .collect();
        r.splice(
            0.12,
            &SpliceStart {
                t: ts,
                q: at.q,
                v: at.v,
                a: at.a,
                gripper: at.gripper,
            },
            &new,
        );
        // Committed part unchanged.
        let again = r.sample(0.12).unwrap();
        assert!(
            (again.q[0] - before.q[0]).abs() < 1e-15 && (again.a[0] - before.a[0]).abs() < 1e-12
        );
        // C² across the splice instant.
        let (l, rr) = (r.sample(ts - 1e-12).unwrap(), r.sample(ts + 1e-12).unwrap());
        assert!((l.q[0] - rr.q[0]).abs() < 1e-8);
        assert!((l.v[0] - rr.v[0]).abs() < 1e-6);
        assert!((l.a[0] - rr.a[0]).abs() < 1e-4, "{} vs {}", l.a[0], rr.a[0]);
        for p in &new {
            assert!((r.sample(p.t).unwrap().q[1] - p.q[1]).abs() < 1e-9);
        }
    }

    #[test]
    fn single_waypoint_splice() {
        let mut r = Reference::new();
        r.splice(0.0, &start(0.0, 1.0, 0.0, 0.0), &[wp(0.1, 1.1)]);
        let s = r.sample(0.1 - 1e-12).unwrap();
        assert!((s.q[0] - 1.1).abs() < 1e-9);
        assert!((r.sample(0.05).unwrap().gripper - 0.55).abs() < 1e-12);
    }
}
