//! Recording never holds the servo up: a deliberately slow logger makes the telemetry ring drop
//! (and count) samples, while the servo thread keeps ticking every period; and a run records to
//! the file `--record` names.

mod common;

use common::{dlo_servo, inspect_json, tiny_sim_config};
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
    let info = viz::RunInfo {
        task: "C".into(),
        materials: ["a", "b", "c", "d"].map(str::to_string).to_vec(),
        ground_truth: None,
        tool_offset: config.servo.workspace.tool_offset,
        limits: LimitLines::from_config(&config.servo.limits),
        period_s: config.servo.period_s,
        commit_horizon_s: config.servo.commit_horizon_s,
    };
    let mut log = RolloutLogger::new(rec, &info).unwrap();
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

/// The end-to-end check: simulator + servo + worker (tiny model) + recording for 20 s of
/// robot time, then `inspect` reads the recording back: no limit exceeded, no starvation, every
/// chunk spliced (so every boundary is C² by construction and the acceleration stays inside its
/// limit), the estimator scored against the run's ground truth, and the PCA written.
#[test]
fn a_20_s_recorded_run_is_clean_when_inspected() {
    let cfg = tiny_sim_config("record", 1740);
    let dir = cfg.parent().unwrap().to_path_buf();
    let rrd = dir.join("out/run.rrd");
    let out = dlo_servo()
        .args([
            "run",
            "--duration",
            "20",
            "--ground-truth",
            "cotton",
            "--config",
        ])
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

    // The servo's own tick count, from the summary ("ticks N (M streamed), …").
    let servo_ticks: u64 = stdout
        .lines()
        .find_map(|l| l.trim_start().strip_prefix("ticks"))
        .and_then(|rest| rest.split_whitespace().next())
        .and_then(|n| n.parse().ok())
        .expect("summary counts the ticks");

    let pca = dir.join("pca.rrd");
    let report = inspect_json(&["--pca-out", pca.to_str().unwrap()], &rrd);
    let run = &report["runs"][0];
    // Every tick the servo ran is in the recording. Robot time is bounded by the 20 s of wall
    // time from above, and from below by the ticks themselves (one 2 ms controller cycle each):
    // when a stall of this machine makes the simulator drop cycles, robot time falls behind wall
    // time, so a wall-time floor would fail a complete recording.
    let ticks = run["ticks"].as_u64().unwrap();
    assert_eq!(ticks, servo_ticks, "every tick recorded: {run:#}");
    let duration = run["duration_s"].as_f64().unwrap();
    assert!(
        duration <= 21.5 && duration >= 0.99 * (ticks as f64 - 1.0) * 0.002,
        "{run:#}"
    );
    assert!(ticks > 5000, "the run lasted: {run:#}");
    assert_eq!(run["starvations"], 0, "{run:#}");
    assert_eq!(run["chunks_rejected"], 0, "{run:#}");
    assert_eq!(run["faults"].as_array().unwrap().len(), 0, "{run:#}");
    assert_eq!(run["ring_drops"], serde_json::json!([0, 0]), "{run:#}");
    let accepted = run["chunks_accepted"].as_u64().unwrap();
    assert!(accepted >= 30, "about two chunks a second: {run:#}");
    for limit in ["velocity", "acceleration", "jerk"] {
        let peak = run["peak_ratios"][limit].as_f64().unwrap();
        assert!(
            peak > 0.0 && peak <= 1.0 + 1e-9,
            "{limit} within its limit: {run:#}"
        );
    }
    assert_eq!(run["ground_truth"], "cotton");
    let b = &report["boundaries"];
    let n: u64 = ["still", "within", "switched"]
        .iter()
        .map(|g| b[g]["n"].as_u64().unwrap())
        .sum();
    assert!(n + 2 >= accepted, "a boundary for each splice: {b:#}");
    let e = &report["estimator"];
    assert!(e["observations"].as_u64().unwrap() > 100, "{e:#}");
    let confusion_total: u64 = e["confusion"]
        .as_array()
        .unwrap()
        .iter()
        .flat_map(|r| r.as_array().unwrap())
        .map(|c| c.as_u64().unwrap())
        .sum();
    assert_eq!(confusion_total, e["observations"].as_u64().unwrap());
    assert!(report["pca"]["samples"].as_u64().unwrap() > 100);
    assert!(std::fs::metadata(&pca).unwrap().len() > 1000, "PCA written");
    for picture in ["run.pca.png", "run.boundaries.png"] {
        let p = rrd.with_file_name(picture);
        assert!(std::fs::metadata(&p).is_ok(), "{} written", p.display());
    }
    std::fs::remove_dir_all(&dir).ok();
}
