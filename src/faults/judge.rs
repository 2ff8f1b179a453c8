//! The fault suite's verdicts: what a scenario observed, in words, and whether that is the
//! reaction it declared, with the limits audited over every tick.

use rt_core::chunk::ChunkError;
use rt_core::servo::ServoParams;
use rt_core::telemetry::{FaultCause, ServoEvent, ServoState, TickTelemetry};

use super::collector::Collected;
use super::scenarios::{Action, Expect, Scenario};

/// What one scenario measured.
#[derive(Debug, Clone, Default)]
pub(super) struct Outcome {
    /// What happened, in words.
    pub(super) observed: String,
    /// From the injection to the declared safe state, s.
    pub(super) time_to_safe_s: Option<f64>,
    /// Peak commands.
    pub(super) peaks: rt_core::audit::Peaks,
    /// Smallest distance to the position box, rad.
    pub(super) box_margin: f64,
    /// Limit violations found by the audit (the first five).
    pub(super) violations: Vec<String>,
    /// Where the reaction differs from the declared one.
    pub(super) failures: Vec<String>,
}

impl Outcome {
    /// No failure and no violation.
    pub(super) fn passed(&self) -> bool {
        self.failures.is_empty() && self.violations.is_empty()
    }
}

/// What a scenario saw, for the judge.
pub(super) struct Seen {
    /// The logger's telemetry and events.
    pub(super) collected: Collected,
    /// Servo time of the injection, s.
    pub(super) t_inject: f64,
    /// When the simulated controller stopped by itself, s after the injection.
    pub(super) robot_stopped_after: Option<f64>,
    /// The worker's panic message, if it panicked.
    pub(super) worker_panic: Option<String>,
    /// Whether the host was frozen (the RT thread halted without a last command).
    pub(super) host_frozen: bool,
    /// The servo's state at the end.
    pub(super) final_state: ServoState,
    /// Ticks the deadline watchdog ran.
    pub(super) watchdog_ticks: u64,
    /// The simulated controller's log.
    pub(super) controller_log: Vec<String>,
}

/// Judges one scenario run: fills `out` with the observation, the audit and the failures.
pub(super) fn judge(sc: &Scenario, true_params: &ServoParams, seen: &Seen, out: &mut Outcome) {
    let telemetry = &seen.collected.telemetry;
    check_limits(true_params, telemetry, out);
    let faults: Vec<(f64, FaultCause)> = seen
        .collected
        .events
        .iter()
        .filter_map(ServoEvent::fault)
        .collect();
    let rejected: Vec<ChunkError> = seen
        .collected
        .events
        .iter()
        .filter_map(ServoEvent::rejection)
        .collect();
    let final_state = seen.final_state;
    let mut observed = Vec::new();
    if let Some(p) = &seen.worker_panic {
        observed.push(format!("worker panicked ({p})"));
    }
    for (t, c) in &faults {
        observed.push(format!(
            "fault {} after {:.3} s",
            c.kind(),
            t - seen.t_inject
        ));
    }
    if let Some(e) = rejected.first() {
        observed.push(format!("rejected {}", e.kind()));
    }
    if seen.host_frozen
        || matches!(
            sc.expect,
            Expect::FaultAndRobotStops(..) | Expect::RobotStops(_)
        )
    {
        match seen.robot_stopped_after {
            Some(s) => observed.push(format!("robot stopped itself after {s:.3} s")),
            None => observed.push("robot did not stop".into()),
        }
    }
    if seen.collected.dropped > 0 {
        observed.push(format!(
            "{} telemetry samples dropped",
            seen.collected.dropped
        ));
    }
    if seen.watchdog_ticks > 0 {
        observed.push(format!("{} deadline-watchdog ticks", seen.watchdog_ticks));
    }
    observed.push(format!("final {final_state:?}"));
    // What the controller itself said about it (protective stops name their reason).
    for line in &seen.controller_log {
        if line.starts_with("protective stop") {
            observed.push(format!("controller: {line}"));
        }
    }
    out.observed = observed.join("; ");

    let fault_within = |name: &str, within: f64| {
        faults
            .iter()
            .find(|(_, c)| c.kind() == name)
            .map(|(t, _)| t - seen.t_inject)
            .filter(|dt| *dt <= within)
    };
    match sc.expect {
        Expect::Tracking => {
            if !faults.is_empty() {
                out.failures.push("faulted".into());
            }
            if final_state != ServoState::Tracking {
                out.failures
                    .push(format!("ended {final_state:?}, not tracking"));
            }
        }
        Expect::Rejected(name) => {
            if !rejected.iter().any(|e| e.kind() == name) {
                out.failures.push(format!("no {name} rejection"));
            }
            if !faults.is_empty() || final_state != ServoState::Tracking {
                out.failures
                    .push(format!("did not keep tracking ({final_state:?})"));
            }
            out.time_to_safe_s = Some(0.0);
        }
        Expect::Fault(name, within) => match fault_within(name, within) {
            Some(dt) => out.time_to_safe_s = Some(dt),
            None => out
                .failures
                .push(format!("no {name} fault within {within} s")),
        },
        Expect::FaultAndRobotStops(name, within) => {
            match fault_within(name, within) {
                Some(dt) => {
                    out.time_to_safe_s = Some(dt.max(seen.robot_stopped_after.unwrap_or(0.0)))
                }
                None => out
                    .failures
                    .push(format!("no {name} fault within {within} s")),
            }
            if !seen.robot_stopped_after.is_some_and(|s| s <= within) {
                out.failures
                    .push(format!("robot did not stop within {within} s"));
            }
        }
        Expect::RobotStops(within) => match seen.robot_stopped_after {
            Some(s) if s <= within => out.time_to_safe_s = Some(s),
            _ => out
                .failures
                .push(format!("robot did not stop within {within} s")),
        },
        Expect::Refused => unreachable!("configuration scenarios return early"),
        Expect::SlowsDown(scale, within) => {
            if !faults.is_empty() || final_state != ServoState::Tracking {
                out.failures
                    .push(format!("did not keep tracking ({final_state:?})"));
            }
            let slowed = slow_down(telemetry, seen.t_inject, scale, within);
            match slowed.taken_after {
                Some(dt) => out.time_to_safe_s = Some(dt),
                None => out.failures.push(format!(
                    "the servo did not take the {:.0} % speed scale within {within} s",
                    scale * 100.0
                )),
            }
            observed.clear();
            observed.push(format!(
                "reference clock ran at {:.1} % of robot time; robot behind the command by ≤ {:.2} mrad (≤ {:.2} before)",
                slowed.rate * 100.0,
                slowed.lag_after * 1e3,
                slowed.lag_before * 1e3
            ));
            out.observed = observed.join("; ");
            if (slowed.rate - scale).abs() > 0.02 {
                out.failures.push(format!(
                    "reference clock at {:.1} %, not {:.0} %",
                    slowed.rate * 100.0,
                    scale * 100.0
                ));
            }
            // Unscaled, servoj's lag grows by 1/scale: the tracking error builds up.
            if slowed.lag_after > 1.5 * slowed.lag_before + 1e-3 {
                out.failures.push(format!(
                    "the robot fell behind the command: {:.2} mrad after, {:.2} before",
                    slowed.lag_after * 1e3,
                    slowed.lag_before * 1e3
                ));
            }
        }
    }
    if matches!(sc.action, Action::LoggerStall(_)) && seen.collected.dropped == 0 {
        out.failures
            .push("the stalled logger dropped nothing (was it stalled?)".into());
    }
}

/// Audits the recorded stream against the configured limits (not the sabotaged ones).
fn check_limits(params: &ServoParams, samples: &[TickTelemetry], out: &mut Outcome) {
    let audit = rt_core::audit::Audit::of(&params.limits, samples);
    out.peaks = audit.peaks;
    out.box_margin = audit.box_margin;
    out.violations = audit.violations;
    out.violations.truncate(5);
}

/// What a lowered speed slider did to the stream.
#[derive(Debug, Clone, Copy)]
struct SlowDown {
    /// When the servo's speed scale first reached the slider's, s after the injection.
    taken_after: Option<f64>,
    /// Trajectory time per robot time once it had.
    rate: f64,
    /// Largest |commanded − measured| over any joint in the second before the injection, rad.
    lag_before: f64,
    /// The same from the injection on.
    lag_after: f64,
}

fn slow_down(telemetry: &[TickTelemetry], t_inject: f64, scale: f64, within: f64) -> SlowDown {
    let lag = |t: &TickTelemetry| {
        (0..rt_core::contract::JOINTS)
            .map(|i| (t.cmd_q[i] - t.measured_q[i]).abs())
            .fold(0.0, f64::max)
    };
    let streamed = || telemetry.iter().filter(|t| t.streaming);
    let lag_before = streamed()
        .filter(|t| t.t > t_inject - 1.0 && t.t <= t_inject)
        .map(lag)
        .fold(0.0, f64::max);
    let lag_after = streamed()
        .filter(|t| t.t > t_inject)
        .map(lag)
        .fold(0.0, f64::max);
    let taken = telemetry
        .iter()
        .find(|t| t.t > t_inject && t.speed_scale <= scale + 1e-9);
    let taken_after = taken.map(|t| t.t - t_inject).filter(|dt| *dt <= within);
    let rate = match (taken, telemetry.last()) {
        (Some(a), Some(b)) if b.t > a.t => (b.t_traj - a.t_traj) / (b.t - a.t),
        _ => 1.0,
    };
    SlowDown {
        taken_after,
        rate,
        lag_before,
        lag_after,
    }
}
