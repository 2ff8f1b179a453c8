//! The real-time thread that runs the servo.
//!
//! Set-up (each step is attempted; what the process may not do is reported once and the thread
//! runs anyway, recording what it got): SCHED_FIFO at the configured priority, pinning to the
//! configured CPU, `mlockall(MCL_CURRENT | MCL_FUTURE)`, and `/dev/cpu_dma_latency` held at 0
//! while running (keeps the CPUs out of deep idle states; measured: it halves the tick period's p99 on the development VM).
//!
//! Clocking: absolute deadlines on CLOCK_MONOTONIC with `clock_nanosleep(TIMER_ABSTIME)`; or the
//! robot's packets, when the backend blocks until the controller's next cycle. A tick that ends
//! after the next deadline is an overrun: it is counted and the schedule re-phased to the next
//! future deadline, so missed periods are skipped, never made up in a burst. Per-tick timings go
//! to fixed-range histograms (allocated before the loop; recording never allocates).

use std::fs::File;
use std::io::Write;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::thread::JoinHandle;

use hdrhistogram::Histogram;

use crate::robot::{BackendError, RobotBackend};
use crate::servo::{RobotFeedback, Servo};

/// How the servo thread is set up.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RtSettings {
    /// Tick period, ns.
    pub period_ns: u64,
    /// SCHED_FIFO priority (1–99); 0 keeps the normal scheduler.
    pub fifo_priority: i32,
    /// CPU to pin to.
    pub cpu: Option<usize>,
    /// `mlockall` all memory.
    pub lock_memory: bool,
    /// Hold `/dev/cpu_dma_latency` at 0.
    pub hold_dma_latency: bool,
    /// Who paces the loop.
    pub clocking: Clocking,
}

impl RtSettings {
    /// Settings from the validated configuration.
    pub fn from_config(config: &dlo_config::Config) -> Self {
        Self {
            period_ns: (config.servo.period_s * 1e9).round() as u64,
            fifo_priority: config.rt.fifo_priority,
            cpu: config.rt.cpu,
            lock_memory: config.rt.lock_memory,
            hold_dma_latency: config.rt.hold_dma_latency,
            clocking: Clocking::Deadline,
        }
    }
}

/// Who paces the servo loop.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Clocking {
    /// Absolute deadlines on the host's monotonic clock.
    Deadline,
    /// The backend's `receive` blocks until the robot's next cycle (its own timeout is the
    /// watchdog).
    Robot,
}

/// What the set-up obtained: `None` when granted, or why not.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct RtSetup {
    /// SCHED_FIFO refusal.
    pub fifo: Option<String>,
    /// Pinning refusal.
    pub pinning: Option<String>,
    /// `mlockall` refusal.
    pub memory_lock: Option<String>,
    /// `/dev/cpu_dma_latency` refusal.
    pub dma_latency: Option<String>,
}

impl RtSetup {
    /// Everything asked for was granted.
    pub fn all_granted(&self) -> bool {
        self.fifo.is_none()
            && self.pinning.is_none()
            && self.memory_lock.is_none()
            && self.dma_latency.is_none()
    }
}

/// Timing of the loop, in ns.
#[derive(Debug, Clone)]
pub struct TimingStats {
    /// Wake-up minus deadline (deadline clocking only).
    pub wake_latency: Histogram<u64>,
    /// Interval between consecutive wake-ups (robot clocking: between package arrivals).
    pub period: Histogram<u64>,
    /// Time from wake-up (robot clocking: package arrival) to the end of the tick.
    pub work: Histogram<u64>,
    /// Ticks that ended after the next deadline.
    pub overruns: u64,
    /// Deadlines skipped by re-phasing.
    pub missed_periods: u64,
    /// Robot clocking: ticks the deadline watchdog ran because the robot's package was late.
    pub watchdog_ticks: u64,
    /// Ticks run.
    pub ticks: u64,
}

/// Robot clocking: the watchdog ticks on its own only while the newest robot package is at most
/// this many cycles old (20 ms at 500 Hz, the servo program's dead-reckoning bound).
pub const MAX_STALE_CYCLES: u32 = 10;

/// Largest value the histograms hold, ns (values above are clamped).
const HIST_MAX_NS: u64 = 1_000_000_000;

impl TimingStats {
    /// Empty histograms (this allocates; do it before the loop).
    pub fn new() -> Self {
        let h = || Histogram::new_with_bounds(1, HIST_MAX_NS, 3).expect("static histogram bounds");
        Self {
            wake_latency: h(),
            period: h(),
            work: h(),
            overruns: 0,
            missed_periods: 0,
            watchdog_ticks: 0,
            ticks: 0,
        }
    }

    #[inline]
    fn record(h: &mut Histogram<u64>, ns: u64) {
        // Cannot fail: the value is clamped into the fixed range, so nothing resizes.
        let _ = h.record(ns.clamp(1, HIST_MAX_NS));
    }
}

impl Default for TimingStats {
    fn default() -> Self {
        Self::new()
    }
}

/// What the servo thread hands back when it stops.
pub struct RunOutcome<B> {
    /// The servo, with its counters and final state.
    pub servo: Servo,
    /// The backend.
    pub backend: B,
    /// Loop timing.
    pub timing: TimingStats,
    /// What the set-up obtained.
    pub setup: RtSetup,
    /// The last link error (the loop then waited for a re-arm or the stop), if any.
    pub error: Option<BackendError>,
}

/// Restricts the calling thread to `cpus` (the one pinning call of the project: the servo, the
/// simulated controller's clock, the worker and candle's pool all pin through it).
pub fn pin_current_thread(cpus: &[usize]) -> std::io::Result<()> {
    if let Some(&c) = cpus.iter().find(|&&c| c >= libc::CPU_SETSIZE as usize) {
        return Err(std::io::Error::new(
            std::io::ErrorKind::InvalidInput,
            format!(
                "CPU {c} is beyond the {} a CPU set holds",
                libc::CPU_SETSIZE
            ),
        ));
    }
    // SAFETY: a zeroed cpu_set_t is a valid empty set, and every index is below CPU_SETSIZE
    // (checked above), so CPU_SET stays inside it.
    let rc = unsafe {
        let mut set: libc::cpu_set_t = std::mem::zeroed();
        for &c in cpus {
            libc::CPU_SET(c, &mut set);
        }
        libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &set)
    };
    if rc != 0 {
        return Err(std::io::Error::last_os_error());
    }
    Ok(())
}

/// Monotonic clock, ns.
#[inline]
pub fn now_ns() -> u64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: `ts` is a valid out-pointer; CLOCK_MONOTONIC always exists on Linux.
    unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
}

/// Sleeps until the absolute monotonic time `deadline_ns` (retries on signals).
#[inline]
pub fn sleep_until(deadline_ns: u64) {
    let ts = libc::timespec {
        tv_sec: (deadline_ns / 1_000_000_000) as libc::time_t,
        tv_nsec: (deadline_ns % 1_000_000_000) as libc::c_long,
    };
    loop {
        // SAFETY: valid timespec; a null remainder is allowed with TIMER_ABSTIME.
        let rc = unsafe {
            libc::clock_nanosleep(
                libc::CLOCK_MONOTONIC,
                libc::TIMER_ABSTIME,
                &ts,
                std::ptr::null_mut(),
            )
        };
        if rc != libc::EINTR {
            return;
        }
    }
}

/// Applies SCHED_FIFO, pinning and memory locking to the calling thread; returns what was refused.
/// The DMA latency request is returned as an open file that must stay open while running.
pub fn prepare_current_thread(s: &RtSettings) -> (RtSetup, Option<File>) {
    let mut setup = RtSetup::default();
    if s.fifo_priority > 0 {
        let param = libc::sched_param {
            sched_priority: s.fifo_priority,
        };
        // SAFETY: valid param for the calling thread.
        let rc =
            unsafe { libc::pthread_setschedparam(libc::pthread_self(), libc::SCHED_FIFO, &param) };
        if rc != 0 {
            setup.fifo = Some(format!(
                "SCHED_FIFO {} refused ({}): run as root or grant rtprio in /etc/security/limits.conf",
                s.fifo_priority,
                std::io::Error::from_raw_os_error(rc)
            ));
        }
    }
    if let Some(cpu) = s.cpu
        && let Err(e) = pin_current_thread(&[cpu])
    {
        setup.pinning = Some(format!("pinning to CPU {cpu} refused ({e})"));
    }
    if s.lock_memory {
        // SAFETY: plain syscall.
        let rc = unsafe { libc::mlockall(libc::MCL_CURRENT | libc::MCL_FUTURE) };
        if rc != 0 {
            setup.memory_lock = Some(format!(
                "mlockall refused ({}): raise memlock in /etc/security/limits.conf",
                std::io::Error::last_os_error()
            ));
        }
    }
    let dma = if s.hold_dma_latency {
        match File::options()
            .write(true)
            .open("/dev/cpu_dma_latency")
            .and_then(|mut f| f.write_all(&0i32.to_ne_bytes()).map(|_| f))
        {
            Ok(f) => Some(f),
            Err(e) => {
                setup.dma_latency = Some(format!("/dev/cpu_dma_latency not held at 0 ({e})"));
                None
            }
        }
    } else {
        None
    };
    for refusal in [
        &setup.fifo,
        &setup.pinning,
        &setup.memory_lock,
        &setup.dma_latency,
    ]
    .into_iter()
    .flatten()
    {
        tracing::warn!("servo thread: {refusal}; running anyway");
    }
    (setup, dma)
}

/// Spawns the servo thread. It runs until `stop` is set or the backend fails, then returns the
/// servo, the backend and the timing.
pub fn spawn<B: RobotBackend + Send + 'static>(
    servo: Servo,
    backend: B,
    settings: RtSettings,
    stop: Arc<AtomicBool>,
) -> std::io::Result<JoinHandle<RunOutcome<B>>> {
    std::thread::Builder::new()
        .name("dlo-servo-rt".into())
        .spawn(move || {
            let (setup, dma) = prepare_current_thread(&settings);
            let outcome = run_loop(servo, backend, settings, &stop, setup);
            drop(dma);
            outcome
        })
}

/// A lost link: tells the servo (it faults if armed), then waits (off the tick, polling every
/// 50 ms) for `stop` or an arm request; on an arm request it reconnects the backend, and the
/// next tick re-arms from the measured pose. A lost link is never retried silently. Returns
/// whether the loop should go on.
fn link_lost<B: RobotBackend>(
    servo: &mut Servo,
    backend: &mut B,
    last: Option<RobotFeedback>,
    stop: &AtomicBool,
) -> bool {
    if let Some(mut fb) = last {
        fb.safety.connected = false;
        let _ = servo.tick(&fb);
    }
    while !stop.load(Ordering::Relaxed) {
        if servo.arm_requested() {
            match backend.reconnect() {
                Ok(()) => return true,
                Err(e) => tracing::warn!("re-arm: {e}"),
            }
        }
        std::thread::sleep(std::time::Duration::from_millis(50));
    }
    false
}

/// The loop itself (on the calling thread).
pub fn run_loop<B: RobotBackend>(
    mut servo: Servo,
    mut backend: B,
    s: RtSettings,
    stop: &AtomicBool,
    setup: RtSetup,
) -> RunOutcome<B> {
    let mut timing = TimingStats::new();
    let period = s.period_ns.max(1);
    let mut next = now_ns();
    let mut last_wake: Option<u64> = None;
    let mut last_fb: Option<RobotFeedback> = None;
    let mut last_ticked_t: Option<f64> = None;
    let period_s = period as f64 * 1e-9;
    let mut error = None;
    while !stop.load(Ordering::Relaxed) {
        next += period;
        if s.clocking == Clocking::Deadline {
            sleep_until(next);
        }
        let mut wake = now_ns();
        if s.clocking == Clocking::Deadline {
            TimingStats::record(&mut timing.wake_latency, wake.saturating_sub(next));
        }
        let received = match s.clocking {
            Clocking::Deadline => backend.receive().map(Some),
            // Robot clocking, with a deadline watchdog: wait for the package at most 1.5 periods.
            Clocking::Robot => {
                backend.receive_within(std::time::Duration::from_nanos(period * 3 / 2))
            }
        };
        let fb = match received {
            Ok(Some(fb)) => {
                last_fb = Some(fb);
                if last_ticked_t.is_some_and(|t| fb.t <= t + 0.5 * period_s) {
                    // A late package of a cycle the watchdog already ticked: fresher measurements,
                    // no second command for the same cycle.
                    continue;
                }
                fb
            }
            Ok(None) => {
                // The package is late: tick on our own deadline so the robot still gets a target
                // every cycle, while the newest measurements are at most MAX_STALE_CYCLES old.
                let (Some(fresh), Some(t)) = (last_fb, last_ticked_t) else {
                    continue;
                };
                if t + period_s - fresh.t > MAX_STALE_CYCLES as f64 * period_s {
                    continue;
                }
                timing.watchdog_ticks += 1;
                RobotFeedback {
                    t: t + period_s,
                    extrapolated_cycles: 0,
                    ..fresh
                }
            }
            Err(e) => {
                error = Some(e);
                if !link_lost(&mut servo, &mut backend, last_fb, stop) {
                    break;
                }
                next = now_ns();
                last_wake = None;
                last_ticked_t = None;
                continue;
            }
        };
        if s.clocking == Clocking::Robot {
            // The package's arrival (or the watchdog) is the wake-up.
            wake = now_ns();
        }
        if let Some(prev) = last_wake {
            TimingStats::record(&mut timing.period, wake - prev);
        }
        last_wake = Some(wake);
        let mut fb = fb;
        if let Some(t) = last_ticked_t {
            // Cycles since our last command that got no command of ours: the robot dead-reckoned
            // them (as far as it does), and the servo's commanded state follows it there.
            let missed = ((fb.t - t) / period_s).round() - 1.0;
            if missed >= 1.0 && missed.is_finite() {
                fb.extrapolated_cycles = (missed as u32).min(backend.max_dead_reckoning());
            }
        }
        last_ticked_t = Some(fb.t);
        let out = servo.tick(&fb);
        if let Err(e) = backend.send(&out) {
            error = Some(e);
            if !link_lost(&mut servo, &mut backend, Some(fb), stop) {
                break;
            }
            next = now_ns();
            last_wake = None;
            last_ticked_t = None;
            continue;
        }
        timing.ticks += 1;
        let done = now_ns();
        TimingStats::record(&mut timing.work, done - wake);
        if s.clocking == Clocking::Robot {
            next = wake;
        } else if done > next + period {
            let missed = (done - next) / period;
            timing.overruns += 1;
            timing.missed_periods += missed;
            next += missed * period;
        }
    }
    RunOutcome {
        servo,
        backend,
        timing,
        setup,
        error,
    }
}
