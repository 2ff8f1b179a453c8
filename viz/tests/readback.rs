//! A recording written by the logger, read back with Rerun's own decoder: every documented entity
//! path is there, with as many rows as the input had samples.

use std::collections::BTreeMap;

use rt_core::chunk::ChunkError;
use rt_core::telemetry::{ServoEvent, ServoState, TickTelemetry};
use viz::logger::LimitLines;
use viz::record::Frame;
use viz::{ChunkRecord, ObservationRecord, RolloutLogger, SinkTarget, WorkerRecord};

const HOME: [f64; 6] = [0.0, -1.57, 1.57, -1.57, -1.57, 0.0];

/// Temporal rows per entity path in an `.rrd` file, and the paths with static data.
fn rows_per_entity(path: &std::path::Path) -> (BTreeMap<String, usize>, Vec<String>) {
    let file = std::io::BufReader::new(std::fs::File::open(path).unwrap());
    let decoder =
        re_log_encoding::Decoder::<re_log_types::LogMsg>::decode_eager(file).expect("an rrd file");
    let mut rows = BTreeMap::new();
    let mut statics = vec![];
    for msg in decoder {
        if let re_log_types::LogMsg::ArrowMsg(_, arrow) = msg.expect("decodes") {
            let chunk = re_chunk::Chunk::from_arrow_msg(&arrow).expect("a chunk");
            let path = chunk.entity_path().to_string();
            if chunk.is_static() {
                statics.push(path);
            } else {
                *rows.entry(path).or_insert(0) += chunk.num_rows();
            }
        }
    }
    (rows, statics)
}

fn tick(k: u64) -> TickTelemetry {
    let t = 10.0 + k as f64 * 0.002;
    let q: [f64; 6] = std::array::from_fn(|i| HOME[i] + 0.1 * (t + i as f64).sin());
    TickTelemetry {
        tick: k,
        t,
        state: ServoState::Tracking,
        measured_q: q,
        cmd_q: q,
        ref_q: q,
        gripper: 0.5,
        queue_horizon_s: 0.4,
        streaming: true,
        ..TickTelemetry::default()
    }
}

#[test]
fn a_recording_reads_back_with_every_entity_and_its_samples() {
    let dir = std::env::temp_dir().join(format!("dlo-viz-{}", std::process::id()));
    let path = dir.join("run.rrd");
    let rec = viz::sink::open("dlo-servo-test", &SinkTarget::Record(path.clone())).unwrap();
    let limits = LimitLines {
        velocity: [3.0; 6],
        acceleration: [5.0; 6],
        jerk: [100.0; 6],
    };
    let info = viz::RunInfo {
        task: "C".into(),
        materials: ["silicone", "thick_acrylic", "thin_acrylic", "cotton"]
            .map(str::to_string)
            .to_vec(),
        ground_truth: None,
        tool_offset: [0.0, 0.0, 0.15],
        limits,
        period_s: 0.002,
        commit_horizon_s: 0.05,
    };
    let mut log = RolloutLogger::new(rec, &info).unwrap();
    // 2 s of ticks, 10 observations, 4 chunks, 3 events.
    for k in 0..1000 {
        log.tick(&tick(k)).unwrap();
        if k % 100 == 0 {
            let frame = |camera: &str| Frame {
                camera: camera.into(),
                width: 160,
                height: 120,
                rgb: vec![(k % 255) as u8; 160 * 120 * 3],
            };
            log.worker(&WorkerRecord::Observation(ObservationRecord {
                t: 10.0 + k as f64 * 0.002,
                frames: vec![frame("front"), frame("hand")],
                material: vec![0.7, 0.1, 0.1, 0.1],
                pooled: vec![0.5; 256],
            }))
            .unwrap();
        }
        if k % 250 == 0 {
            log.worker(&WorkerRecord::Chunk(ChunkRecord {
                seq: k / 250 + 1,
                t_obs: 10.0 + k as f64 * 0.002,
                t_push: 10.3 + k as f64 * 0.002,
                dt_s: 0.06,
                joints: vec![HOME; 15],
                inpainted: 3,
                condition: vec![0.7, 0.1, 0.1, 0.1, 1.0, 0.0, 0.0],
                latency_s: 0.3,
                queue_horizon_s: 0.45,
            }))
            .unwrap();
        }
    }
    log.event(&ServoEvent::StateChanged {
        t: 12.0,
        from: ServoState::Tracking,
        to: ServoState::Stopping,
    })
    .unwrap();
    log.event(&ServoEvent::ChunkRejected {
        t: 12.0,
        seq: 9,
        error: ChunkError::Empty,
    })
    .unwrap();
    log.event(&ServoEvent::Starved { t: 12.0 }).unwrap();
    let stats = log.finish().unwrap();
    assert_eq!(
        (stats.ticks, stats.observations, stats.chunks, stats.events),
        (1000, 10, 4, 3)
    );

    let (rows, statics) = rows_per_entity(&path);
    let count = |p: &str| {
        *rows
            .get(p)
            .unwrap_or_else(|| panic!("{p} missing: {rows:#?}"))
    };
    for p in [
        "/servo/joints/measured",
        "/servo/joints/commanded",
        "/servo/joints/reference",
        "/servo/joints/velocity",
        "/servo/joints/acceleration",
        "/servo/joints/jerk",
        "/servo/active_limits",
        "/servo/gripper",
        "/servo/queue_horizon_s",
        "/servo/chunk_seq",
        "/servo/trajectory_time_s",
        "/servo/speed_scale",
        "/robot/tcp_force",
    ] {
        assert_eq!(count(p), 1000, "{p}: one row per tick");
    }
    assert_eq!(count("/servo/period_us"), 999);
    // 4 flushes of 250 ticks: limits, histogram and drops once each (plus the static series names).
    assert_eq!(count("/servo/period_histogram"), 4);
    assert!(count("/servo/limits/velocity") >= 4);
    assert_eq!(
        count("/servo/drops/telemetry"),
        5,
        "each flush and the final counts"
    );
    assert_eq!(count("/servo/rings/telemetry_fill"), 4, "each flush");
    assert_eq!(count("/servo/rings/events_fill"), 4);
    assert_eq!(count("/robot/arm"), 50, "25 Hz over 2 s");
    for link in 0..6 {
        assert_eq!(
            count(&format!("/robot/links/{link}")),
            50,
            "link {link} frame"
        );
    }
    assert_eq!(count("/robot/tcp"), 100, "50 Hz over 2 s");
    assert_eq!(count("/worker/camera/front"), 10);
    assert_eq!(count("/worker/camera/hand"), 10);
    assert!(count("/worker/material/probabilities") >= 10);
    assert_eq!(count("/worker/material/bar"), 10);
    assert_eq!(
        count("/worker/material/label"),
        1,
        "the argmax never changed"
    );
    assert_eq!(count("/worker/estimator/pooled"), 10);
    assert_eq!(count("/robot/chunks/predicted"), 4);
    assert_eq!(count("/robot/chunks/committed"), 4);
    assert_eq!(count("/worker/condition"), 4);
    assert_eq!(count("/worker/latency_ms"), 4);
    assert_eq!(count("/worker/queue_horizon_at_plan_s"), 4);
    assert_eq!(count("/servo/events"), 3);
    for p in [
        "/worker/task",
        "/servo/joints/measured",
        "/robot/tcp_force",
        "/servo/limits/velocity",
        "/worker/material/probabilities",
        "/robot",
        "/run/info",
    ] {
        assert!(
            statics.iter().any(|s| s == p),
            "{p} has static data: {statics:?}"
        );
    }
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn an_unwritable_recording_path_is_named() {
    let Err(e) = viz::sink::open("t", &SinkTarget::Record("/proc/no-such-dir/run.rrd".into()))
    else {
        panic!("cannot write under /proc");
    };
    assert!(e.to_string().contains("/proc/no-such-dir/run.rrd"), "{e}");
}
