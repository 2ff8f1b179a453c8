//! Every thread and task of a run, its priority, where it runs and how often: the one table
//! the spawners read (RTIC-style: a static priority per task, and tasks share only through
//! rings and atomics that never block). ARCHITECTURE.md shows the same table.

use std::time::Duration;

/// A task's level: P0 never waits on P1 or P2.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Level {
    /// Hard real time: the servo tick (and the simulated controller's clock beside it).
    P0,
    /// The worker: estimation and denoising.
    P1,
    /// Everything else: recording, progress, gripper, faults, signals.
    P2,
}

/// One row of the table.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Task {
    /// What it is.
    pub name: &'static str,
    /// Its level.
    pub level: Level,
    /// SCHED_FIFO priority when permitted (None: normal scheduling).
    pub fifo: Option<i32>,
    /// Where it runs.
    pub placement: &'static str,
    /// How often it runs (None: on demand).
    pub period: Option<Duration>,
}

/// The servo thread's SCHED_FIFO priority in the built-in profiles (`rt.fifo_priority`).
pub const SERVO_FIFO: i32 = 80;
/// The simulated controller's clock: below the servo, which it clocks, and above everything
/// else on that CPU.
pub const SIM_CLOCK_FIFO: i32 = SERVO_FIFO - 10;
/// How often the supervisor drains the telemetry and event rings into the summary and the
/// recording (the telemetry ring holds well over this at 500 Hz).
pub const SUPERVISOR_DRAIN: Duration = Duration::from_millis(20);
/// How often the supervisor drains while `collect` takes a dataset on the real clock: the bound
/// on how much older a frame's state is than its images, before the capture itself.
pub const COLLECT_DRAIN: Duration = Duration::from_millis(4);
/// How often the progress line (or JSON status) is printed.
pub const PROGRESS: Duration = Duration::from_secs(1);
/// How often the gripper link sends the servo's gripper command and reads the position back
/// (25 Hz: the Robotiq socket answers each request in a few ms).
pub const GRIPPER_LINK: Duration = Duration::from_millis(40);
/// The controller's cycle (e-Series, 500 Hz).
pub const CONTROLLER_CYCLE: Duration = Duration::from_millis(2);

/// The table, highest priority first.
pub const TASKS: [Task; 7] = [
    Task {
        name: "servo tick",
        level: Level::P0,
        fifo: Some(SERVO_FIFO),
        placement: "rt.cpu, memory locked",
        period: Some(CONTROLLER_CYCLE),
    },
    Task {
        name: "simulated controller clock (sim only)",
        level: Level::P0,
        fifo: Some(SIM_CLOCK_FIFO),
        placement: "rt.cpu (a stall of that CPU pauses both alike)",
        period: Some(CONTROLLER_CYCLE),
    },
    Task {
        name: "worker (estimator, denoising)",
        level: Level::P1,
        fifo: None,
        placement: "worker.cpus (never rt.cpu)",
        period: None,
    },
    Task {
        name: "supervisor: rings to the recording",
        level: Level::P2,
        fifo: None,
        placement: "the main thread's tokio runtime",
        period: Some(SUPERVISOR_DRAIN),
    },
    Task {
        name: "supervisor: progress line",
        level: Level::P2,
        fifo: None,
        placement: "the main thread's tokio runtime",
        period: Some(PROGRESS),
    },
    Task {
        name: "gripper link",
        level: Level::P2,
        fifo: None,
        placement: "its own thread",
        period: Some(GRIPPER_LINK),
    },
    Task {
        name: "dataset collector (collect on the real clock)",
        level: Level::P2,
        fifo: None,
        placement: "its own thread, fed rows by the supervisor's drain (every 4 ms then)",
        period: None,
    },
];

impl Task {
    /// `servo tick: P0, SCHED_FIFO 80, rt.cpu…, every 2 ms`.
    pub fn describe(&self) -> String {
        let fifo = self.fifo.map_or("normal scheduling".to_string(), |p| {
            format!("SCHED_FIFO {p}")
        });
        let period = self.period.map_or("on demand".to_string(), |p| {
            format!("every {} ms", p.as_millis())
        });
        format!(
            "{}: {:?}, {fifo}, on {}, {period}",
            self.name, self.level, self.placement
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_profiles_run_the_servo_at_the_tables_priority_above_everything_else() {
        for profile in [dlo_config::Profile::Sim, dlo_config::Profile::Ur5e] {
            let c = dlo_config::Config::builtin(profile);
            assert_eq!(c.rt.fifo_priority, SERVO_FIFO, "{profile:?}");
        }
        let fifo: Vec<i32> = TASKS.iter().filter_map(|t| t.fifo).collect();
        assert_eq!(fifo.iter().max(), Some(&SERVO_FIFO));
        const { assert!(SIM_CLOCK_FIFO < SERVO_FIFO) };
        // Sorted by level, P0 first.
        let levels: Vec<Level> = TASKS.iter().map(|t| t.level).collect();
        let mut sorted = levels.clone();
        sorted.sort_by_key(|l| *l as u8);
        assert_eq!(levels, sorted);
    }
}
