//! Range checks of every configured value, each naming the key, the value, the allowed range and
//! the source of the bound.

use std::fmt;

use crate::Config;
use crate::ur5e;

/// One configured value that breaks a bound.
#[derive(Debug, Clone, PartialEq)]
pub struct Violation {
    /// Dotted key, with an index for arrays: `servo.limits.velocity[2]`.
    pub key: String,
    /// The value as configured, with its unit.
    pub value: String,
    /// What is wrong and what is allowed, with the source of the bound.
    pub message: String,
}

impl fmt::Display for Violation {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{} = {} {}", self.key, self.value, self.message)
    }
}

pub(crate) fn list(violations: &[Violation]) -> String {
    violations
        .iter()
        .map(|v| format!("  {v}"))
        .collect::<Vec<_>>()
        .join("\n")
}

/// Collects violations with a uniform message format.
struct Checker {
    found: Vec<Violation>,
}

impl Checker {
    fn push(&mut self, key: String, value: f64, unit: &str, message: String) {
        self.found.push(Violation {
            key,
            value: format!("{value} {unit}").trim_end().to_string(),
            message,
        });
    }

    /// `low < value <= high` (or `low <= value` with `low_inclusive`), finite.
    fn range(
        &mut self,
        key: String,
        value: f64,
        unit: &str,
        low: (f64, bool),
        high: f64,
        bound: &str,
    ) {
        let (low, low_inclusive) = (low.0, low.1);
        if !value.is_finite() {
            self.push(
                key,
                value,
                unit,
                format!(
                    "is not a finite number: give a value in {}",
                    range_text(low, low_inclusive, high, unit)
                ),
            );
        } else if value > high {
            self.push(key, value, unit, exceeds(bound, high, unit));
        } else if value < low || (!low_inclusive && value == low) {
            let relation = if low_inclusive {
                "at least"
            } else {
                "greater than"
            };
            self.push(
                key,
                value,
                unit,
                format!("must be {relation} {} {unit}", fmt_num(low)),
            );
        }
    }

    fn per_joint(
        &mut self,
        key: &str,
        values: &[f64; ur5e::JOINTS],
        unit: &str,
        low: (f64, bool),
        high: f64,
        source: &str,
    ) {
        for (i, &v) in values.iter().enumerate() {
            self.range(format!("{key}[{i}]"), v, unit, low, high, source);
        }
    }
}

/// "exceeds the UR5e maximum of 3.1416 rad/s (UR5e User Manual: …)": `bound` may carry its source
/// after a `|`.
fn exceeds(bound: &str, high: f64, unit: &str) -> String {
    let (name, source) = bound.split_once('|').unwrap_or((bound, ""));
    let unit_sep = if unit.is_empty() { "" } else { " " };
    let mut s = format!("exceeds the {name} of {}{unit_sep}{unit}", fmt_num(high));
    if !source.is_empty() {
        s.push_str(&format!(" ({source})"));
    }
    s
}

fn fmt_num(x: f64) -> String {
    let s = format!("{x:.4}");
    let s = s.trim_end_matches('0').trim_end_matches('.');
    s.to_string()
}

fn range_text(low: f64, low_inclusive: bool, high: f64, unit: &str) -> String {
    let open = if low_inclusive { '[' } else { '(' };
    format!("{open}{}, {}] {unit}", fmt_num(low), fmt_num(high))
}

/// Every violation in `config`, in file order.
pub(crate) fn check(config: &Config) -> Vec<Violation> {
    let mut c = Checker { found: Vec::new() };
    let s = &config.servo;
    let dlo = "dlo-servo maximum";

    let period = s.period_s;
    if !(period == ur5e::PERIOD_E_SERIES || period == ur5e::PERIOD_CB3) {
        c.push(
            "servo.period_s".into(),
            period,
            "s",
            format!(
                "is not a UR controller period: use {} (e-Series, 500 Hz) or {} (CB3, 125 Hz)",
                ur5e::PERIOD_E_SERIES,
                ur5e::PERIOD_CB3
            ),
        );
    }
    let period_low = if period.is_finite() && period > 0.0 {
        period
    } else {
        ur5e::PERIOD_E_SERIES
    };
    c.range(
        "servo.commit_horizon_s".into(),
        s.commit_horizon_s,
        "s",
        (period_low, true),
        0.5,
        dlo,
    );
    c.range(
        "servo.starvation_timeout_s".into(),
        s.starvation_timeout_s,
        "s",
        (0.0, false),
        10.0,
        dlo,
    );
    c.range(
        "servo.max_tracking_deviation_rad".into(),
        s.max_tracking_deviation_rad,
        "rad",
        (0.0, false),
        1.0,
        dlo,
    );
    c.range(
        "servo.max_chunk_start_deviation_rad".into(),
        s.max_chunk_start_deviation_rad,
        "rad",
        (0.0, false),
        0.5,
        dlo,
    );
    c.range(
        "servo.max_chunk_age_s".into(),
        s.max_chunk_age_s,
        "s",
        (0.0, false),
        5.0,
        dlo,
    );
    c.range(
        "servo.max_clock_skew_s".into(),
        s.max_clock_skew_s,
        "s",
        (0.0, true),
        0.1,
        dlo,
    );
    c.range(
        "servo.chunk_ring_capacity".into(),
        s.chunk_ring_capacity as f64,
        "",
        (1.0, true),
        64.0,
        dlo,
    );

    let l = &s.limits;
    for i in 0..ur5e::JOINTS {
        let (lo, hi) = (l.position_min[i], l.position_max[i]);
        let max = ur5e::POSITION_MAX;
        let source = format!("UR5e range|{}", ur5e::POSITION_SOURCE);
        c.range(
            format!("servo.limits.position_min[{i}]"),
            lo,
            "rad",
            (-max, true),
            max,
            &source,
        );
        c.range(
            format!("servo.limits.position_max[{i}]"),
            hi,
            "rad",
            (-max, true),
            max,
            &source,
        );
        if lo.is_finite() && hi.is_finite() && lo >= hi {
            c.push(
                format!("servo.limits.position_max[{i}]"),
                hi,
                "rad",
                format!(
                    "must be greater than servo.limits.position_min[{i}] = {} rad",
                    fmt_num(lo)
                ),
            );
        }
    }
    c.per_joint(
        "servo.limits.velocity",
        &l.velocity,
        "rad/s",
        (0.0, false),
        ur5e::VELOCITY_MAX,
        &format!("UR5e maximum|{}", ur5e::VELOCITY_SOURCE),
    );
    c.per_joint(
        "servo.limits.acceleration",
        &l.acceleration,
        "rad/s²",
        (ur5e::ACCELERATION_MIN, true),
        ur5e::ACCELERATION_MAX,
        &format!("maximum|{}", ur5e::ACCELERATION_SOURCE),
    );
    c.per_joint(
        "servo.limits.jerk",
        &l.jerk,
        "rad/s³",
        (ur5e::JERK_MIN, true),
        ur5e::JERK_MAX,
        &format!("maximum|{}", ur5e::JERK_SOURCE),
    );
    c.range(
        "servo.limits.gripper_rate".into(),
        l.gripper_rate,
        "1/s",
        (0.0, false),
        10.0,
        dlo,
    );

    let w = &s.workspace;
    for (axis, name) in ["x", "y", "z"].iter().enumerate() {
        let reach = 2.0;
        let src = "dlo-servo bound (twice the UR5e reach)";
        c.range(
            format!("servo.workspace.min[{axis}]"),
            w.min[axis],
            "m",
            (-reach, true),
            reach,
            src,
        );
        c.range(
            format!("servo.workspace.max[{axis}]"),
            w.max[axis],
            "m",
            (-reach, true),
            reach,
            src,
        );
        if w.min[axis].is_finite() && w.max[axis].is_finite() && w.min[axis] >= w.max[axis] {
            c.push(
                format!("servo.workspace.max[{axis}]"),
                w.max[axis],
                "m",
                format!("must be greater than servo.workspace.min[{axis}] = {} m (the {name} extent of the box is empty)", fmt_num(w.min[axis])),
            );
        }
        c.range(
            format!("servo.workspace.tool_offset[{axis}]"),
            w.tool_offset[axis],
            "m",
            (-0.5, true),
            0.5,
            "dlo-servo maximum tool length",
        );
    }

    if config.robot.kind == crate::RobotKind::Ur5e && config.robot.host.trim().is_empty() {
        c.found.push(Violation {
            key: "robot.host".into(),
            value: "\"\"".into(),
            message: "is empty: a real UR5e needs the controller's address (set robot.host or pass --robot-ip)".into(),
        });
    }

    c.range(
        "robot.port_offset".into(),
        config.robot.port_offset as f64,
        "",
        (0.0, true),
        2000.0,
        "dlo-servo maximum (keeps the gripper port 63352 + offset valid)",
    );

    let wk = &config.worker;
    c.range(
        "worker.replan_horizon_s".into(),
        wk.replan_horizon_s,
        "s",
        (0.0, false),
        2.0,
        dlo,
    );
    c.range(
        "worker.execute_actions".into(),
        wk.execute_actions as f64,
        "",
        (1.0, true),
        32.0,
        "a chunk's capacity",
    );
    if let Some(cpu) = config.rt.cpu
        && wk.cpus.contains(&cpu)
    {
        c.push(
            "worker.cpus".into(),
            cpu as f64,
            "",
            format!("includes rt.cpu = {cpu}: the servo's core is its own; list the other CPUs"),
        );
    }
    c.range(
        "worker.threads".into(),
        wk.threads as f64,
        "",
        (0.0, true),
        256.0,
        dlo,
    );

    for (i, part) in wk.state_layout.iter().enumerate() {
        if wk.state_layout[..i].contains(part) {
            c.found.push(Violation {
                key: format!("worker.state_layout[{i}]"),
                value: format!("\"{}\"", part.name()),
                message: "is listed twice: name each part of the state once".into(),
            });
        }
    }
    if !wk.state_layout.is_empty() && !wk.state_layout.contains(&crate::StatePart::Joints) {
        c.found.push(Violation {
            key: "worker.state_layout".into(),
            value: format!(
                "{:?}",
                wk.state_layout.iter().map(|p| p.name()).collect::<Vec<_>>()
            ),
            message:
                "has no \"joints\": every policy this runtime drives observes the arm's joints"
                    .into(),
        });
    }

    for (name, cam) in &config.cameras {
        let key = |k: &str| format!("cameras.{name}.{k}");
        if cam.device.trim().is_empty() {
            c.found.push(Violation {
                key: key("device"),
                value: "\"\"".into(),
                message: "is empty: give the camera's device node, e.g. \"/dev/video4\" (`v4l2-ctl --list-devices` lists them)".into(),
            });
        }
        c.range(
            key("width"),
            cam.width as f64,
            "px",
            (16.0, true),
            4096.0,
            dlo,
        );
        c.range(
            key("height"),
            cam.height as f64,
            "px",
            (16.0, true),
            4096.0,
            dlo,
        );
        c.range(key("fps"), cam.fps as f64, "", (1.0, true), 240.0, dlo);
        c.range(
            key("max_frame_age_s"),
            cam.max_frame_age_s,
            "s",
            (0.0, false),
            2.0,
            dlo,
        );
    }

    let rt = &config.rt;
    c.range(
        "rt.fifo_priority".into(),
        rt.fifo_priority as f64,
        "",
        (1.0, true),
        99.0,
        "Linux SCHED_FIFO maximum",
    );
    c.found
}
