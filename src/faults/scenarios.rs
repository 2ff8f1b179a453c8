//! The suite's scenarios: what each injects and the reaction it declares.

use std::time::Duration;

use sim::SimFault;

/// A chunk the faulty worker sends instead of a good one.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(super) enum Poison {
    /// A NaN in one action.
    Nan,
    /// +∞ in one action.
    PosInf,
    /// One joint outside the position box.
    OutsideBox,
    /// The first action far from the pose the servo holds.
    FarFromPose,
    /// Every action already due when it arrives.
    AllPast,
    /// A sequence number older than the last accepted.
    OutOfOrder,
    /// The last accepted sequence number again.
    Duplicate,
}

/// What is injected.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(super) enum Action {
    /// The worker sends nothing for this long.
    WorkerStall(Duration),
    /// The worker thread panics.
    WorkerPanic,
    /// The worker sends one bad chunk.
    Poison(Poison),
    /// The worker sends this many chunks at once.
    Burst(usize),
    /// Every chunk flips the material condition.
    FlipCondition,
    /// A fault of the simulated controller.
    Sim(SimFault),
    /// The host stops at once: not even a stop command is sent.
    FreezeHost,
    /// A busy thread on the servo's CPU for this long.
    CpuHog(Duration),
    /// The logger drains nothing for this long.
    LoggerStall(Duration),
    /// A configuration over the UR5e's joint speed.
    ConfigVelocity,
    /// A configuration with a misspelt key.
    ConfigUnknownKey,
    /// A checkpoint path that does not exist.
    ConfigMissingCheckpoint,
}

/// The declared reaction.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(super) enum Expect {
    /// Tracking goes on; no fault.
    Tracking,
    /// The chunk is rejected with this error; tracking goes on.
    Rejected(&'static str),
    /// The servo faults with this cause within the time (s).
    Fault(&'static str, f64),
    /// The servo faults with this cause and the robot side stops by itself, within the time.
    FaultAndRobotStops(&'static str, f64),
    /// The robot side stops by itself within the time (the host is gone).
    RobotStops(f64),
    /// Refused before any motion.
    Refused,
    /// The motion slows to this share of its speed within the time (s), without a fault and
    /// without the robot falling behind the command.
    SlowsDown(f64, f64),
}

/// One fault and the reaction it must get.
pub(super) struct Scenario {
    /// Its name on the command line and in reports.
    pub(super) name: &'static str,
    /// What is injected, in words.
    pub(super) injected: &'static str,
    /// What is injected.
    pub(super) action: Action,
    /// The declared reaction.
    pub(super) expect: Expect,
}

/// Every scenario of the suite, in the order `--all` runs them.
pub(super) fn scenarios() -> Vec<Scenario> {
    use Action::*;
    use Expect::*;
    let s = |name, injected, action, expect| Scenario {
        name,
        injected,
        action,
        expect,
    };
    vec![
        s(
            "worker-stall-0.5s",
            "worker stalls 0.5 s",
            WorkerStall(Duration::from_millis(500)),
            Tracking,
        ),
        s(
            "worker-stall-3s",
            "worker stalls 3 s",
            WorkerStall(Duration::from_secs(3)),
            Fault("Starvation", 2.5),
        ),
        s(
            "worker-panic",
            "panic inside the worker thread",
            WorkerPanic,
            Fault("Starvation", 2.5),
        ),
        s(
            "chunk-nan",
            "chunk with NaN",
            Poison(self::Poison::Nan),
            Rejected("NonFinite"),
        ),
        s(
            "chunk-inf",
            "chunk with +inf",
            Poison(self::Poison::PosInf),
            Rejected("NonFinite"),
        ),
        s(
            "chunk-outside-box",
            "chunk outside the position box",
            Poison(self::Poison::OutsideBox),
            Rejected("OutsidePositionBox"),
        ),
        s(
            "chunk-far",
            "chunk starting 1 rad away",
            Poison(self::Poison::FarFromPose),
            Rejected("FarFromPose"),
        ),
        s(
            "chunk-all-past",
            "all actions in the past",
            Poison(self::Poison::AllPast),
            Rejected("AllActionsPast"),
        ),
        s(
            "chunk-out-of-order",
            "out-of-order sequence number",
            Poison(self::Poison::OutOfOrder),
            Rejected("StaleSequence"),
        ),
        s(
            "chunk-duplicate",
            "duplicated sequence number",
            Poison(self::Poison::Duplicate),
            Rejected("StaleSequence"),
        ),
        s(
            "chunk-burst",
            "burst of 12 chunks overflows the ring",
            Burst(12),
            Tracking,
        ),
        s(
            "condition-flip",
            "estimator probabilities flip every chunk",
            FlipCondition,
            Tracking,
        ),
        s(
            "link-delay-10ms",
            "output packages delayed 10 ms",
            Sim(SimFault::DelayOutputs(Duration::from_millis(10))),
            Tracking,
        ),
        s(
            "link-delay-50ms",
            "output packages delayed 50 ms (the deadline watchdog keeps the robot fed)",
            Sim(SimFault::DelayOutputs(Duration::from_millis(50))),
            Tracking,
        ),
        s(
            "link-lost-burst",
            "burst of 5 lost output packages",
            Sim(SimFault::DropOutputs(5)),
            Tracking,
        ),
        s(
            "link-dropped",
            "connection dropped",
            Sim(SimFault::DropConnections),
            FaultAndRobotStops("ConnectionLost", 0.6),
        ),
        s(
            "link-slow",
            "slow network (3 ms per write)",
            Sim(SimFault::SlowNetwork(Duration::from_millis(3))),
            Tracking,
        ),
        s(
            "host-frozen",
            "host process frozen",
            FreezeHost,
            RobotStops(0.2),
        ),
        s(
            "robot-protective-stop",
            "protective stop",
            Sim(SimFault::ProtectiveStop),
            Fault("ProtectiveStop", 0.1),
        ),
        s(
            "robot-emergency-stop",
            "emergency stop",
            Sim(SimFault::EmergencyStop(true)),
            Fault("EmergencyStop", 0.1),
        ),
        s(
            "robot-program-stopped",
            "program stopped from the dashboard",
            Sim(SimFault::StopProgram),
            Fault("ProgramNotRunning", 0.1),
        ),
        s(
            "robot-speed-slider",
            "speed slider lowered to 30 % on the pendant",
            Sim(SimFault::SpeedSlider(0.3)),
            SlowsDown(0.3, 0.1),
        ),
        s(
            "host-cpu-hog",
            "CPU hog on the servo core for 1 s",
            CpuHog(Duration::from_secs(1)),
            Tracking,
        ),
        s(
            "host-logger-stall",
            "logging sink stalled 2 s (ring holds 1 s)",
            LoggerStall(Duration::from_secs(2)),
            Tracking,
        ),
        s(
            "config-limits",
            "velocity limit above the UR5e's",
            ConfigVelocity,
            Refused,
        ),
        s(
            "config-unknown-key",
            "unknown configuration key",
            ConfigUnknownKey,
            Refused,
        ),
        s(
            "config-missing-checkpoint",
            "policy checkpoint that does not exist",
            ConfigMissingCheckpoint,
            Refused,
        ),
    ]
}

/// The declared reaction, in words.
pub(super) fn expected_text(e: &Expect) -> String {
    match e {
        Expect::Tracking => "keeps tracking, no fault".into(),
        Expect::Rejected(n) => format!("chunk rejected ({n}), keeps tracking"),
        Expect::Fault(n, w) => format!("fault {n} within {w} s"),
        Expect::FaultAndRobotStops(n, w) => format!("fault {n}, robot stops itself, within {w} s"),
        Expect::RobotStops(w) => format!("robot stops itself within {w} s"),
        Expect::Refused => "refused before any motion".into(),
        Expect::SlowsDown(s, w) => format!(
            "slows to {:.0} % within {w} s, robot keeps up, no fault",
            s * 100.0
        ),
    }
}
