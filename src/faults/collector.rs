//! The fault suite's logger: drains telemetry and events into memory every 5 ms, and can be
//! stalled (the logger-stall scenario) to show that a full ring costs the servo nothing.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use ringbuf::traits::Consumer;
use rt_core::rings::LoggerRings;
use rt_core::telemetry::{ServoEvent, ServoState, TickTelemetry};

/// What the logger collected.
pub(super) struct Collected {
    /// Every tick's telemetry, in order.
    pub(super) telemetry: Vec<TickTelemetry>,
    /// Every event, in order.
    pub(super) events: Vec<ServoEvent>,
    /// Telemetry samples the ring dropped while it was full.
    pub(super) dropped: u64,
}

/// The running logger.
pub(super) struct Collector {
    telemetry: Arc<Mutex<Vec<TickTelemetry>>>,
    events: Arc<Mutex<Vec<ServoEvent>>>,
    stall_until: Arc<Mutex<Option<Instant>>>,
    stop: Arc<AtomicBool>,
    thread: JoinHandle<u64>,
}

impl Collector {
    /// Starts draining `rings`.
    pub(super) fn start(mut rings: LoggerRings) -> Self {
        let telemetry = Arc::new(Mutex::new(Vec::<TickTelemetry>::new()));
        let events = Arc::new(Mutex::new(Vec::<ServoEvent>::new()));
        let stall_until = Arc::new(Mutex::new(None::<Instant>));
        let stop = Arc::new(AtomicBool::new(false));
        let thread = {
            let (telemetry, events, stall, stop) = (
                telemetry.clone(),
                events.clone(),
                stall_until.clone(),
                stop.clone(),
            );
            std::thread::spawn(move || {
                loop {
                    let stalled = stall.lock().unwrap().is_some_and(|u| Instant::now() < u);
                    if !stalled {
                        while let Some(t) = rings.telemetry.try_pop() {
                            telemetry.lock().unwrap().push(t);
                        }
                        while let Some(e) = rings.events.try_pop() {
                            events.lock().unwrap().push(e);
                        }
                    }
                    if stop.load(Ordering::Relaxed) && !stalled {
                        break;
                    }
                    std::thread::sleep(Duration::from_millis(5));
                }
                rings.drops.telemetry.load(Ordering::Relaxed)
            })
        };
        Self {
            telemetry,
            events,
            stall_until,
            stop,
            thread,
        }
    }

    /// The newest tick's state and time, s.
    pub(super) fn latest(&self) -> Option<(ServoState, f64)> {
        self.telemetry
            .lock()
            .unwrap()
            .last()
            .map(|t| (t.state, t.t))
    }

    /// Waits up to `timeout` for the servo to be tracking.
    pub(super) fn wait_for_tracking(&self, timeout: Duration) -> bool {
        let until = Instant::now() + timeout;
        while Instant::now() < until {
            if matches!(self.latest(), Some((ServoState::Tracking, _))) {
                return true;
            }
            std::thread::sleep(Duration::from_millis(2));
        }
        false
    }

    /// Drains nothing for `d` from now.
    pub(super) fn stall_for(&self, d: Duration) {
        *self.stall_until.lock().unwrap() = Some(Instant::now() + d);
    }

    /// Ends any stall, drains the rest and stops.
    pub(super) fn finish(self) -> Collected {
        self.stop.store(true, Ordering::Relaxed);
        *self.stall_until.lock().unwrap() = None;
        let dropped = self.thread.join().unwrap_or(0);
        Collected {
            telemetry: std::mem::take(&mut *self.telemetry.lock().unwrap()),
            events: std::mem::take(&mut *self.events.lock().unwrap()),
            dropped,
        }
    }
}
