//! Recording never holds the servo up: a deliberately slow logger makes the telemetry ring drop
//! (and count) samples, while the servo thread keeps ticking every period; and a run records to
//! the file `--record` names.

use std::process::Command;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use dlo_config::{Config, Profile};
use ringbuf::traits::{Consumer, Observer};
use rt_core::rings::{RingSizes, Rings, ServoRequest};
use rt_core::robot::virtual_ur5e::VirtualUr5e;
use rt_core::rt_thread::{self, Clocking, RtSettings};
use rt_core::servo::{Servo, ServoParams};
use viz::logger::LimitLines;
use viz::{RolloutLogger, SinkTarget};

#[test]
fn a_slow_logger_drops_and_counts_while_the_servo_keeps_its_period() {
    let config = Config::builtin(Profile::Sim);
    let mut sizes = RingSizes::with_chunks(4);
    sizes.telemetry = 256; // 0.5 s of ticks: a slow logger overflows it within the test
    let rings = Rings::new(sizes);
    let servo = Servo::new(ServoParams::from_config(&config.servo), rings.servo);
    let mut requests = rings.requests;
    requests.send(ServoRequest::Arm).unwrap();
    let robot = VirtualUr5e::new(VirtualUr5e::home(), config.servo.period_s, 100.0);
    let settings = RtSettings {
        period_ns: 2_000_000,
        fifo_priority: 0,
        cpu: None,
        lock_memory: false,
        hold_dma_latency: false,
        clocking: Clocking::Deadline,
    };
    let stop = Arc::new(AtomicBool::new(false));
    let started = Instant::now();
    let handle = rt_thread::spawn(servo, robot, settings, stop.clone()).unwrap();

    let dir = std::env::temp_dir().join(format!("dlo-slow-sink-{}", std::process::id()));
    let rec = viz::sink::open("slow", &SinkTarget::Record(dir.join("slow.rrd"))).unwrap();
    let mut log = RolloutLogger::new(
        rec,
        [0.0, 0.0, 0.15],
        LimitLines::from_config(&config.servo.limits),
        &["a", "b", "c", "d"],
        "C",
    )
    .unwrap();
    let mut logger = rings.logger;
    // The slow sink: 5 ms per sample, ten times slower than the servo produces them.
    while started.elapsed() < Duration::from_secs(2) {
        if let Some(t) = logger.telemetry.try_pop() {
            log.tick(&t).unwrap();
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    stop.store(true, Ordering::Relaxed);
    let outcome = handle.join().unwrap();
    let elapsed = started.elapsed().as_secs_f64();
    let stats = log.finish().unwrap();
    let dropped = logger.drops.telemetry.load(Ordering::Relaxed);
    let ticks = outcome.timing.ticks;
    assert!(dropped > 0, "the ring overflowed and counted it");
    assert!(stats.ticks < 500, "the logger took {} samples", stats.ticks);
    // Every sample the servo published was either logged, still queued, or counted as dropped.
    let queued = logger.telemetry.occupied_len() as u64;
    assert_eq!(
        stats.ticks + queued + dropped,
        outcome.servo.counters().ticks
    );
    // The servo never waited on the logger: it ticked (or counted as missed) every period.
    let periods = elapsed / 0.002;
    assert!(
        (ticks + outcome.timing.missed_periods) as f64 >= 0.9 * periods,
        "{ticks} ticks + {} missed in {periods:.0} periods",
        outcome.timing.missed_periods
    );
    assert!(
        ticks as f64 >= 0.75 * periods,
        "{ticks} ticks in {periods:.0} periods"
    );
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_run_records_to_the_named_file_and_reports_it() {
    let dir = std::env::temp_dir().join(format!("dlo-run-rec-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let cfg = dir.join("sim-tiny.toml");
    std::fs::write(
        &cfg,
        dlo_config::SIM_PROFILE.replacen(
            "synthetic_size = \"paper\"",
            "synthetic_size = \"tiny\"",
            1,
        ),
    )
    .unwrap();
    let rrd = dir.join("out/run.rrd");
    let out = Command::new(env!("CARGO_BIN_EXE_dlo-servo"))
        .args(["run", "--duration", "3", "--config"])
        .arg(&cfg)
        .arg("--record")
        .arg(&rrd)
        .env("RUST_LOG", "warn")
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let line = stdout
        .lines()
        .find(|l| l.trim_start().starts_with("recording "))
        .expect("summary names the recording");
    assert!(
        line.contains("run.rrd") && !line.contains("error"),
        "{line}"
    );
    let size = std::fs::metadata(&rrd).expect("the file exists").len();
    assert!(size > 100_000, "{size} bytes for 3 s with camera frames");
    std::fs::remove_dir_all(&dir).ok();
}
