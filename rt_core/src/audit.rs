//! Audit of a recorded command stream against the limits: what tests, the fault suite and
//! `inspect`-style tools use to prove a run stayed safe. Works on telemetry after the fact (it
//! allocates; never call it in the tick).

use crate::JOINTS;
use crate::limiter::Limits;
use crate::telemetry::TickTelemetry;

/// Tolerance of the limit checks (absolute; jerk also relative).
pub const TOLERANCE: f64 = 1e-9;

/// The largest commanded |velocity|, |acceleration| and |jerk| over any joint of the streamed
/// samples seen so far: the one place peaks are taken (the audit, the run's summary and the
/// fault suite's table all read it). Non-finite commands are left out (the audit reports them).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Peaks {
    /// Largest commanded |velocity|, rad/s.
    pub v: f64,
    /// Largest commanded |acceleration|, rad/s².
    pub a: f64,
    /// Largest commanded |jerk|, rad/s³.
    pub j: f64,
}

impl Peaks {
    /// Takes in one tick (a tick that streamed nothing changes nothing).
    pub fn record(&mut self, t: &TickTelemetry) {
        if !t.streaming {
            return;
        }
        for i in 0..JOINTS {
            let (v, a, j) = (t.cmd_v[i], t.cmd_a[i], t.cmd_j[i]);
            if v.is_finite() && a.is_finite() && j.is_finite() && t.cmd_q[i].is_finite() {
                self.v = self.v.max(v.abs());
                self.a = self.a.max(a.abs());
                self.j = self.j.max(j.abs());
            }
        }
    }
}

/// What an audit found.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Audit {
    /// Every violation, as text naming the joint and the robot time.
    pub violations: Vec<String>,
    /// Peak commands.
    pub peaks: Peaks,
    /// Smallest distance of any commanded joint to its box, rad (∞ when nothing was streamed).
    pub box_margin: f64,
    /// Streamed samples audited.
    pub samples: usize,
}

impl Audit {
    /// `Ok` when something was streamed and nothing broke a limit; else what went wrong, with
    /// the first violations.
    pub fn verdict(&self) -> Result<(), String> {
        if self.samples == 0 {
            Err("nothing was streamed".into())
        } else if !self.violations.is_empty() {
            Err(format!(
                "{} violations, first: {:?}",
                self.violations.len(),
                &self.violations[..self.violations.len().min(5)]
            ))
        } else {
            Ok(())
        }
    }

    /// Audits the streamed samples: finite, inside the position and workspace boxes, within the
    /// velocity, acceleration and jerk limits, and continuous between consecutive controller
    /// cycles (Δq/h = v, Δv/h = a). Across a gap in robot time (the robot dead-reckoned while the
    /// host was absent) continuity is not asked for.
    pub fn of(limits: &Limits, samples: &[TickTelemetry]) -> Self {
        let h = limits.period;
        let tol = TOLERANCE;
        let mut a = Audit {
            box_margin: f64::INFINITY,
            ..Audit::default()
        };
        let mut prev: Option<&TickTelemetry> = None;
        for t in samples {
            if !t.streaming {
                prev = None;
                continue;
            }
            a.samples += 1;
            a.peaks.record(t);
            for i in 0..JOINTS {
                let l = &limits.axes[i];
                let (q, v, acc, j) = (t.cmd_q[i], t.cmd_v[i], t.cmd_a[i], t.cmd_j[i]);
                if !(q.is_finite() && v.is_finite() && acc.is_finite() && j.is_finite()) {
                    a.violations
                        .push(format!("joint {i}: non-finite command at t = {:.4} s", t.t));
                    continue;
                }
                a.box_margin = a.box_margin.min(q - l.q_min).min(l.q_max - q);
                if q < l.q_min - tol || q > l.q_max + tol {
                    a.violations.push(format!(
                        "joint {i}: position {q:.6} outside its box at t = {:.4} s",
                        t.t
                    ));
                }
                if v.abs() > l.v_max + tol {
                    a.violations.push(format!(
                        "joint {i}: velocity {v:.6} over the limit at t = {:.4} s",
                        t.t
                    ));
                }
                if acc.abs() > l.a_max + tol {
                    a.violations.push(format!(
                        "joint {i}: acceleration {acc:.6} over the limit at t = {:.4} s",
                        t.t
                    ));
                }
                if j.abs() > l.j_max * (1.0 + tol) + tol {
                    a.violations.push(format!(
                        "joint {i}: jerk {j:.3} over the limit at t = {:.4} s",
                        t.t
                    ));
                }
                if let Some(p) = prev.filter(|p| p.tick + 1 == t.tick && t.t - p.t < 1.5 * h) {
                    if ((q - p.cmd_q[i]) / h - v).abs() > 1e-9 {
                        a.violations
                            .push(format!("joint {i}: position jump at t = {:.4} s", t.t));
                    }
                    if ((v - p.cmd_v[i]) / h - acc).abs() > 1e-7 {
                        a.violations
                            .push(format!("joint {i}: velocity jump at t = {:.4} s", t.t));
                    }
                }
            }
            let p = limits.kinematics.tcp(&t.cmd_q);
            if limits.workspace.margin(&p) < -tol {
                a.violations.push(format!(
                    "TCP ({:.4}, {:.4}, {:.4}) outside the workspace at t = {:.4} s",
                    p.x, p.y, p.z, t.t
                ));
            }
            prev = Some(t);
        }
        a
    }
}
