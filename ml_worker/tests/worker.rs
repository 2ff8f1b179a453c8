//! The worker loop on a reduced seeded model: when it starts chunks, how it stamps, inpaints and
//! validates them, the estimator and oracle modes, the simulated cameras, and the synthetic
//! model's construction.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use ml_worker::image::RgbImage;
use ml_worker::rendered::RenderedCameras;
use ml_worker::synth::SyntheticModel;
use ml_worker::weights::TensorStore;
use ml_worker::worker::{self, CameraError, CameraSource, Worker, WorkerSettings, WorkerThread};
use ringbuf::traits::Consumer;
use rt_core::chunk::{ChunkRules, validate};
use rt_core::contract::Limits;
use rt_core::rings::{RingSizes, Rings};
use rt_core::telemetry::{PREFIX_LEN, ServoState, ServoStatus};

const POSE: [f64; 6] = [0.0, -1.4, 1.6, -1.8, -1.57, 0.0];

/// The simulated scene's cameras, as `run` hands them to the worker.
type SceneCameras = RenderedCameras<Box<dyn FnMut(usize, &ServoStatus) -> RgbImage + Send>>;

fn scene_cameras(tool_offset: [f64; 3]) -> SceneCameras {
    let scene = sim::scene::SceneRenderer::new(tool_offset);
    let names = scene.cameras().to_vec();
    RenderedCameras::new(
        names,
        Box::new(move |i, s: &ServoStatus| {
            let f = scene.render(i, &s.measured_q, s.gripper, None);
            RgbImage::new(f.width, f.height, f.rgb).expect("the renderer's frame size")
        }),
    )
}

fn config() -> dlo_config::Config {
    dlo_config::Config::builtin(dlo_config::Profile::Sim)
}

fn settings(forced: Option<usize>) -> WorkerSettings {
    let c = config();
    WorkerSettings {
        task: 0,
        forced_material: forced,
        replan_horizon_s: 0.3,
        inpaint: true,
        execute_actions: None,
        seed: 7,
        rules: ChunkRules::from_config(&c.servo),
        limits: Limits::from_config(&c.servo),
        fixed_latency_s: None,
    }
}

fn status(t: f64, state: ServoState) -> ServoStatus {
    ServoStatus {
        t,
        robot_t: t,
        speed_scale: 1.0,
        state,
        measured_q: POSE,
        cmd_q: POSE,
        gripper: 0.5,
        commit_until: t + 0.02,
        ..ServoStatus::default()
    }
}

fn pose7() -> [f64; 7] {
    let mut p = [0.0; 7];
    p[..6].copy_from_slice(&POSE);
    p[6] = 0.5;
    p
}

fn tiny_worker(forced: Option<usize>) -> Worker<SceneCameras> {
    let m = SyntheticModel::tiny(3);
    let policy = m.policy(&pose7()).expect("tiny policy");
    let est = m.estimator().expect("tiny estimator");
    Worker::new(
        policy,
        Some(est),
        scene_cameras([0.0, 0.0, 0.15]),
        settings(forced),
    )
    .expect("worker")
}

#[test]
fn a_holding_servo_gets_a_chunk_stamped_with_the_observation_that_passes_validation() {
    let mut w = tiny_worker(None);
    let s = status(10.0, ServoState::Holding);
    assert!(w.chunk_due(&s), "a holding servo needs a chunk");
    let p = w.plan(&s).expect("plan");
    let c = p.chunk;
    assert_eq!(c.seq, 1);
    assert_eq!(c.t_obs, 10.0);
    assert_eq!(c.dt, w.policy().spec().action_dt);
    // horizon 16 − (n_obs − 1) rows, from the current step on.
    assert_eq!(c.len, 15);
    assert_eq!(p.inpainted, 0, "nothing is committed while holding");
    for a in c.actions() {
        for j in 0..6 {
            assert!(
                (a[j] - POSE[j]).abs() <= 0.02 + 1e-9,
                "synthetic actions stay in their box: {a:?}"
            );
        }
        assert!((0.0..=1.0).contains(&a[6]));
    }
    let sum: f32 = c.condition.material.iter().sum();
    assert!(
        (sum - 1.0).abs() < 1e-5,
        "probabilities: {:?}",
        c.condition.material
    );
    assert_eq!(c.condition.task, [1.0, 0.0, 0.0]);
    assert!(c.latency.total_s > 0.0 && c.latency.denoise_s > 0.0);
    assert!(c.latency.total_s >= c.latency.denoise_s);
    let set = settings(None);
    validate(&c, &set.rules, &set.limits, 10.0, &POSE).expect("a valid chunk");
    assert!(w.latency_s() > 0.0);
}

#[test]
fn a_new_chunk_starts_only_when_the_queued_horizon_is_low_and_the_last_is_acknowledged() {
    let mut w = tiny_worker(Some(2));
    let mut s = status(5.0, ServoState::Tracking);
    s.queue_horizon_s = 0.6;
    assert!(!w.chunk_due(&s), "plenty queued");
    s.queue_horizon_s = 0.1;
    assert!(w.chunk_due(&s), "below the threshold");
    for state in [ServoState::Disarmed, ServoState::Faulted] {
        assert!(!w.chunk_due(&status(5.0, state)), "{state:?}: no chunks");
    }
    // After a push the worker waits for the servo to take it (or 0.1 s of robot time).
    let rings = Rings::new(RingSizes::with_chunks(4));
    let mut wr = rings.worker;
    let hold = status(6.0, ServoState::Holding);
    let planned = w.plan(&hold).unwrap();
    assert!(w.push(planned, &hold, &mut wr));
    assert!(
        !w.chunk_due(&status(6.01, ServoState::Holding)),
        "not yet acknowledged"
    );
    let mut acked = status(6.02, ServoState::Holding);
    acked.last_seq = 1;
    assert!(w.chunk_due(&acked), "acknowledged");
    let planned = w.plan(&acked).unwrap();
    assert!(w.push(planned, &acked, &mut wr));
    assert!(
        w.chunk_due(&status(6.2, ServoState::Holding)),
        "never acknowledged: retried after 0.1 s"
    );
    // The latency estimate raises the threshold above the configured one when inference is slow.
    assert!(w.replan_threshold() >= 0.3);
}

#[test]
fn the_committed_prefix_is_inpainted_at_the_new_chunks_due_times() {
    let mut w = tiny_worker(Some(0));
    let dt = w.policy().spec().action_dt;
    // Warm the latency estimate so that several rows fall inside the held span.
    let _ = w.plan(&status(1.0, ServoState::Holding)).unwrap();
    let mut s = status(2.0, ServoState::Tracking);
    s.queue_horizon_s = 0.2;
    s.commit_until = 2.0 + 4.5 * dt;
    s.prefix_t0 = 2.002;
    s.prefix_dt = dt;
    s.prefix_len = PREFIX_LEN;
    let prefix_at = |t: f64| -> [f64; 7] {
        let mut r = [0.0; 7];
        for j in 0..6 {
            r[j] = POSE[j] + 0.01 * (t - 2.0) * (j as f64 + 1.0) / 3.0;
        }
        r[6] = 0.5;
        r
    };
    for k in 0..PREFIX_LEN {
        s.prefix[k] = prefix_at(s.prefix_t0 + k as f64 * dt);
    }
    let p = w.plan(&s).unwrap();
    assert!(p.inpainted >= 4, "rows held: {}", p.inpainted);
    for i in 0..p.inpainted {
        let want = prefix_at(s.t + (i as f64 + 1.0) * dt);
        let got = p.chunk.actions()[i];
        for j in 0..7 {
            // The held rows pass through the f32 normalisation: exact to f32 rounding.
            assert!(
                (got[j] - want[j]).abs() < 1e-6,
                "row {i} joint {j}: {} vs {}",
                got[j],
                want[j]
            );
        }
    }
    // Rows past the held span are the model's own.
    let free = p.chunk.actions()[p.inpainted];
    let want = prefix_at(s.t + (p.inpainted as f64 + 1.0) * dt);
    assert!((0..6).any(|j| (free[j] - want[j]).abs() > 1e-6));
}

#[test]
fn a_lock_step_worker_plans_with_its_fixed_latency_whatever_inference_took() {
    let mut w = tiny_worker(Some(0));
    w.plan_with_fixed_latency(0.0);
    let dt = w.policy().spec().action_dt;
    let _ = w.plan(&status(1.0, ServoState::Holding)).unwrap();
    // Inference took wall-clock time, none of it counts: the replanning threshold is the
    // configured one and only what the servo has committed is held.
    assert_eq!(w.latency_s(), 0.0);
    let c = config();
    let want_threshold = 0.3f64.max(ChunkRules::from_config(&c.servo).commit_horizon);
    assert_eq!(w.replan_threshold(), want_threshold);
    let mut s = status(2.0, ServoState::Tracking);
    s.queue_horizon_s = 0.2;
    s.commit_until = 2.0 + 4.5 * dt;
    s.prefix_t0 = 2.0;
    s.prefix_dt = dt;
    s.prefix_len = PREFIX_LEN;
    for k in 0..PREFIX_LEN {
        s.prefix[k][..6].copy_from_slice(&POSE);
        s.prefix[k][0] += 0.001 * k as f64;
        s.prefix[k][6] = 0.5;
    }
    let p = w.plan(&s).unwrap();
    // Due at 2 + (i + 1)·dt up to the commit point 2 + 4.5·dt: rows 0–3.
    assert_eq!(p.inpainted, 4);
    assert_eq!(w.latency_s(), 0.0);
    // The measuring worker's estimate is the time its inferences took.
    let mut measured = tiny_worker(Some(0));
    let _ = measured.plan(&status(1.0, ServoState::Holding)).unwrap();
    assert!(measured.latency_s() > 0.0);
}

#[test]
fn paper_execution_runs_the_first_actions_of_each_chunk_and_replans_only_when_they_are_spent() {
    let m = SyntheticModel::tiny(3);
    let mut set = settings(Some(0));
    set.execute_actions = Some(8);
    let mut w = Worker::new(
        m.policy(&pose7()).unwrap(),
        Some(m.estimator().unwrap()),
        scene_cameras([0.0, 0.0, 0.15]),
        set,
    )
    .unwrap();
    let dt = w.policy().spec().action_dt;
    // A chunk of 8 actions, none of them inpainted, even with a committed prefix to hold.
    let mut s = status(2.0, ServoState::Tracking);
    s.queue_horizon_s = 0.0;
    s.commit_until = 2.0 + 4.5 * dt;
    s.prefix_t0 = 2.002;
    s.prefix_dt = dt;
    s.prefix_len = PREFIX_LEN;
    for k in 0..PREFIX_LEN {
        s.prefix[k] = pose7();
    }
    assert!(w.chunk_due(&s), "the queue ran out");
    let p = w.plan(&s).unwrap();
    assert_eq!(p.chunk.len, 8, "the paper's 8 of 16");
    assert_eq!(p.inpainted, 0, "synchronous execution inpaints nothing");
    // Queued motion left, however little of the horizon: no new chunk until it is spent.
    s.queue_horizon_s = 0.05;
    assert!(!w.chunk_due(&s), "0.05 s still queued");
    s.queue_horizon_s = 0.002;
    assert!(w.chunk_due(&s), "the last period of the queue");
}

#[test]
fn oracle_mode_conditions_on_the_forced_one_hot_and_the_estimator_still_runs() {
    let mut w = tiny_worker(Some(3));
    let s = status(1.0, ServoState::Holding);
    w.observe(&s).unwrap();
    assert_eq!(w.material(), [0.0, 0.0, 0.0, 1.0]);
    assert!(
        !w.pooled().is_empty(),
        "the estimator runs for the analyses"
    );
    let c = w.plan(&status(1.05, ServoState::Holding)).unwrap().chunk;
    assert_eq!(c.condition.material, [0.0, 0.0, 0.0, 1.0]);
}

#[test]
fn the_estimate_moves_with_the_observations_and_is_seeded() {
    let run = || {
        let mut w = tiny_worker(None);
        let dt = w.policy().spec().action_dt;
        let mut out = vec![];
        for k in 0..6 {
            let mut s = status(1.0 + dt * k as f64, ServoState::Holding);
            s.measured_q[0] += 0.3 * k as f64;
            s.gripper = 0.1 * k as f64;
            assert!(w.observation_due(&s));
            w.observe(&s).unwrap();
            assert!(!w.observation_due(&s), "one observation per step");
            out.push(w.material());
        }
        out
    };
    let a = run();
    assert_eq!(a, run(), "same seed, same estimates");
    assert!(
        a.windows(2).any(|p| p[0] != p[1]),
        "estimates follow the input: {a:?}"
    );
}

#[test]
fn missing_cameras_and_bad_settings_are_refused_by_name() {
    struct OneCam(Vec<String>);
    impl CameraSource for OneCam {
        fn cameras(&self) -> &[String] {
            &self.0
        }
        fn capture(&mut self, _: &ServoStatus) -> Result<Vec<RgbImage>, CameraError> {
            Err(CameraError {
                camera: "front".into(),
                what: "device unplugged".into(),
            })
        }
    }
    let m = SyntheticModel::tiny(1);
    let err = Worker::new(
        m.policy(&pose7()).unwrap(),
        None,
        OneCam(vec!["front".into()]),
        settings(Some(0)),
    )
    .err()
    .expect("hand camera missing");
    assert!(err.to_string().contains("hand"), "{err}");
    let err = Worker::new(
        m.policy(&pose7()).unwrap(),
        None,
        scene_cameras([0.0; 3]),
        settings(None),
    )
    .err()
    .expect("neither estimator nor material");
    assert!(err.to_string().contains("estimator"), "{err}");
    let mut bad = settings(Some(9));
    bad.task = 0;
    assert!(
        Worker::new(
            m.policy(&pose7()).unwrap(),
            None,
            scene_cameras([0.0; 3]),
            bad
        )
        .is_err()
    );
    let mut w = Worker::new(
        m.policy(&pose7()).unwrap(),
        None,
        OneCam(vec!["front".into(), "hand".into()]),
        settings(Some(0)),
    )
    .unwrap();
    let e = w.observe(&status(1.0, ServoState::Holding)).unwrap_err();
    assert!(e.to_string().contains("device unplugged"), "{e}");
    let mut nan = status(1.0, ServoState::Holding);
    nan.measured_q[2] = f64::NAN;
    let mut w = tiny_worker(Some(0));
    assert!(
        w.observe(&nan).is_err(),
        "a non-finite state is not rendered"
    );
}

#[test]
fn synthetic_weights_depend_only_on_seed_and_key_and_follow_torchs_init() {
    let a = TensorStore::init_like_torch("x.weight", &[32, 16, 3], 5).unwrap();
    let b = TensorStore::init_like_torch("x.weight", &[32, 16, 3], 5).unwrap();
    let c = TensorStore::init_like_torch("y.weight", &[32, 16, 3], 5).unwrap();
    let d = TensorStore::init_like_torch("x.weight", &[32, 16, 3], 6).unwrap();
    let v = |t: &candle_core::Tensor| t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    assert_eq!(v(&a), v(&b));
    assert_ne!(v(&a), v(&c));
    assert_ne!(v(&a), v(&d));
    let bound = 1.0 / (16.0f32 * 3.0).sqrt();
    assert!(v(&a).iter().all(|x| x.abs() <= bound));
    let max = v(&a).iter().fold(0.0f32, |m, x| m.max(x.abs()));
    assert!(max > 0.9 * bound, "uniform over the whole range");
    assert_eq!(
        v(&TensorStore::init_like_torch("n.weight", &[4], 1).unwrap()),
        vec![1.0; 4]
    );
    assert_eq!(
        v(&TensorStore::init_like_torch("n.bias", &[4], 1).unwrap()),
        vec![0.0; 4]
    );
}

#[test]
fn the_paper_size_synthetic_policy_has_the_papers_shapes() {
    let m = SyntheticModel::paper(0);
    let p = m.policy(&pose7()).expect("paper-size policy");
    let spec = p.spec();
    // Per step: 7 joints + 4 materials + 3 tasks + 2 cameras × 64 features; two steps.
    assert_eq!(spec.unet.global_cond_dim, 2 * (7 + 4 + 3 + 2 * 64));
    assert_eq!(spec.unet.down_dims, vec![256, 512, 1024]);
    assert_eq!(
        (spec.horizon, spec.n_obs_steps, spec.n_action_steps),
        (16, 2, 8)
    );
    assert_eq!(p.sampler().timesteps().len(), 8);
    // The reference ConditionalUnet1D of this configuration, counted in PyTorch:
    // `sum(p.numel() for p in HybridImagePolicy(method_shape_meta(["front", "hand"], 120, 160),
    // 64, 16, (96, 128), [256, 512, 1024], 5, 8, 128, 2).model.parameters())` (tools/).
    assert_eq!(p.unet().parameter_count(), 67_061_383);
    let e = m.estimator().expect("paper-size estimator");
    assert_eq!(e.meta().window, 10);
    assert_eq!(e.net().cameras(), 2);
}

/// Runs `w` on its own thread against a played servo (holding, a status every 2 ms of robot
/// time, every chunk acknowledged) until it has sent `wanted` chunks or 60 s passed; returns the
/// chunks, in order, and the thread's outcome.
fn play_holding_servo<C: CameraSource + 'static>(
    w: Worker<C>,
    wanted: usize,
) -> (Vec<rt_core::chunk::Chunk>, worker::WorkerOutcome) {
    let rings = Rings::new(RingSizes::with_chunks(4));
    let mut servo_side = rings.servo;
    let stop = Arc::new(AtomicBool::new(false));
    let handle = worker::spawn(w, rings.worker, WorkerThread::default(), stop.clone()).unwrap();
    let started = Instant::now();
    let (mut t, mut last_seq, mut got) = (0.0, 0, vec![]);
    while got.len() < wanted && started.elapsed() < Duration::from_secs(60) {
        t += 0.002;
        let mut s = status(t, ServoState::Holding);
        s.last_seq = last_seq;
        servo_side.publish_status(s);
        while let Some(c) = servo_side.chunks.try_pop() {
            assert!(c.seq > last_seq, "sequence numbers increase");
            assert!(c.t_obs <= t && c.t_obs > 0.0);
            last_seq = c.seq;
            got.push(c);
        }
        std::thread::sleep(Duration::from_millis(2));
    }
    stop.store(true, Ordering::Relaxed);
    let outcome = handle.join().unwrap();
    assert!(outcome.error.is_none(), "{:?}", outcome.error);
    (got, outcome)
}

#[test]
fn the_worker_thread_feeds_the_chunk_ring_from_the_status_ring() {
    let w = tiny_worker(None);
    let stats = w.stats();
    let (got, outcome) = play_holding_servo(w, 3);
    assert!(got.len() >= 3, "chunks received: {}", got.len());
    assert_eq!(
        stats.chunks_sent.load(Ordering::Relaxed) as usize,
        got.len()
    );
    assert!(stats.observations.load(Ordering::Relaxed) >= 3);
    assert_eq!(outcome.latency_us.len() as usize, got.len());
}

#[test]
fn observation_reports_carry_the_policys_crop_and_the_estimators_own_probabilities() {
    use ml_worker::worker::WorkerReport;
    use ringbuf::traits::Split;
    for forced in [None, Some(2)] {
        let mut w = tiny_worker(forced);
        let (ch, cw) = w.policy().spec().crop_hw;
        let (tx, mut rx) = ringbuf::HeapRb::<WorkerReport>::new(8).split();
        w.report_to(tx);
        w.observe(&status(10.0, ServoState::Holding)).unwrap();
        let Some(WorkerReport::Observation {
            frames, material, ..
        }) = rx.try_pop()
        else {
            panic!("an observation report");
        };
        assert_eq!(frames.len(), 2, "front and hand");
        for (name, f) in &frames {
            assert_eq!(
                (f.width, f.height, f.data.len()),
                (cw, ch, cw * ch * 3),
                "{name} as the policy sees it"
            );
        }
        let p = material.expect("the estimator ran");
        assert!((p.iter().sum::<f32>() - 1.0).abs() < 1e-4, "{p:?}");
        if forced.is_some() {
            assert_ne!(
                p,
                [0.0, 0.0, 1.0, 0.0],
                "the estimate, not the forced label"
            );
        }
    }
}

/// With the speed slider lowered the servo's trajectory clock (`status.t`) runs behind robot
/// time: chunks are timed on the trajectory clock (the servo's reference runs on it), reports
/// on the robot clock (the recording's timeline).
#[test]
fn chunks_are_timed_on_the_trajectory_clock_and_reports_on_the_robot_clock() {
    use ml_worker::worker::WorkerReport;
    use ringbuf::traits::Split;
    let mut w = tiny_worker(None);
    let (tx, mut rx) = ringbuf::HeapRb::<WorkerReport>::new(8).split();
    w.report_to(tx);
    let s = ServoStatus {
        robot_t: 25.0,
        speed_scale: 0.3,
        ..status(10.0, ServoState::Holding)
    };
    let p = w.plan(&s).expect("plan");
    assert_eq!(p.chunk.t_obs, 10.0, "on the trajectory clock");
    let set = settings(None);
    validate(&p.chunk, &set.rules, &set.limits, 10.0, &POSE).expect("valid on that clock");
    let rings = rt_core::rings::Rings::new(rt_core::rings::RingSizes::with_chunks(4));
    let mut chunks = rings.worker;
    assert!(w.push(p, &s, &mut chunks));
    let mut times = vec![];
    while let Some(r) = rx.try_pop() {
        times.push(match r {
            WorkerReport::Observation { t, .. } => ("observation", t),
            WorkerReport::Chunk { t_push, .. } => ("chunk", t_push),
        });
    }
    assert_eq!(
        times,
        [("chunk", 25.0)],
        "the estimate is deferred behind the chunk"
    );
    w.catch_up().unwrap();
    let Some(WorkerReport::Observation { t, .. }) = rx.try_pop() else {
        panic!("the deferred observation report");
    };
    assert_eq!(t, 25.0, "on the robot clock");
}

/// With a gripper link the observation carries the gripper's measured position, not the
/// servo's command; before its first reading (NaN) the command stands in.
#[test]
fn observations_take_the_measured_gripper_when_a_link_reports_it() {
    use std::sync::Arc;
    use std::sync::atomic::{AtomicU32, Ordering};
    let mut w = tiny_worker(None);
    let measured = Arc::new(AtomicU32::new(f32::NAN.to_bits()));
    w.observe_gripper_from(measured.clone());
    w.observe(&status(10.0, ServoState::Holding)).unwrap();
    assert_eq!(
        w.newest_observed_joints().unwrap()[6],
        0.5,
        "the command until a reading"
    );
    measured.store(0.8f32.to_bits(), Ordering::Relaxed);
    w.observe(&status(10.1, ServoState::Holding)).unwrap();
    let g = w.newest_observed_joints().unwrap()[6];
    assert!((g - 0.8).abs() < 1e-6, "measured: {g}");
}

#[test]
fn a_chunk_whose_inference_outlasted_the_age_limit_is_counted_stale_and_never_sent() {
    // A worker too slow for the servo, made deterministic: the chunk is planned at t = 10 s and
    // pushed against a status 2 s later, past servo.max_chunk_age_s (0.8 s in the sim profile),
    // as if the inference had taken 2 s.
    let max_age = config().servo.max_chunk_age_s;
    let rings = Rings::new(RingSizes::with_chunks(4));
    let mut worker_side = rings.worker;
    let mut servo_side = rings.servo;
    let mut w = tiny_worker(None);
    let stats = w.stats();
    let planned = w.plan(&status(10.0, ServoState::Holding)).expect("plan");
    let late = status(10.0 + max_age + 1.2, ServoState::Holding);
    assert!(
        !w.push(planned, &late, &mut worker_side),
        "a stale chunk went out"
    );
    assert_eq!(stats.chunks_stale.load(Ordering::Relaxed), 1);
    assert_eq!(stats.chunks_invalid.load(Ordering::Relaxed), 1);
    assert_eq!(stats.chunks_sent.load(Ordering::Relaxed), 0);
    assert!(
        servo_side.chunks.try_pop().is_none(),
        "nothing reached the ring"
    );
    // One in time goes out and leaves the stale count alone.
    let s = status(20.0, ServoState::Holding);
    let planned = w.plan(&s).expect("plan");
    assert!(
        w.push(planned, &s, &mut worker_side),
        "a fresh chunk is sent"
    );
    assert_eq!(stats.chunks_stale.load(Ordering::Relaxed), 1);
    assert_eq!(stats.chunks_sent.load(Ordering::Relaxed), 1);
}

fn fixture(name: &str) -> std::path::PathBuf {
    std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures")
        .join(name)
}

/// A RoboManipBaselines checkpoint in the Robotiq register units (0–255) of its UR5e datasets,
/// run end to end by the worker thread: the servo's gripper fraction goes in as register units
/// and the chunks come out in fractions the servo's checks accept (in register units every
/// gripper target above 1 would be refused).
#[test]
fn a_checkpoint_in_register_units_runs_end_to_end_with_the_servo_in_fractions() {
    let policy = ml_worker::checkpoint::rmb::load(&fixture("rmb_state14")).expect("loads");
    assert_eq!(
        policy.spec().gripper,
        ml_worker::inputs::GripperScale::Register
    );
    let w = Worker::new(
        policy,
        None,
        scene_cameras([0.0, 0.0, 0.15]),
        settings(Some(2)),
    )
    .expect("oracle mode on a material-conditioned checkpoint");
    let stats = w.stats();
    let (got, _) = play_holding_servo(w, 3);
    assert!(got.len() >= 3, "chunks received: {}", got.len());
    assert_eq!(stats.chunks_invalid.load(Ordering::Relaxed), 0);
    let set = settings(None);
    let grippers: Vec<f64> = got
        .iter()
        .flat_map(|c| c.actions().iter().map(|a| a[6]).collect::<Vec<_>>())
        .collect();
    assert!(
        grippers.iter().all(|g| (0.0..=1.0).contains(g)),
        "{grippers:?}"
    );
    for c in &got {
        validate(c, &set.rules, &set.limits, c.t_obs, &POSE).expect("a valid chunk");
        assert_eq!(c.condition.material, [0.0, 0.0, 1.0, 0.0]);
    }
}

/// A Specialist (no material and no task input) needs neither an estimator nor a forced
/// material: the inputs a checkpoint has decide what the worker must supply.
#[test]
fn a_policy_without_material_input_starts_without_an_estimator_or_a_forced_material() {
    let policy = ml_worker::checkpoint::lerobot::load(&fixture("lerobot")).expect("loads");
    assert!(!policy.spec().uses(dlo_config::StatePart::Material));
    assert!(!policy.spec().uses(dlo_config::StatePart::Task));
    let mut w = Worker::new(
        policy,
        None,
        scene_cameras([0.0, 0.0, 0.15]),
        settings(None),
    )
    .expect("a Specialist needs no material");
    let p = w.plan(&status(3.0, ServoState::Holding)).expect("plans");
    assert_eq!(p.chunk.len, 15);
    // A material-conditioned policy without either is still refused by name.
    let conditioned = ml_worker::checkpoint::rmb::load(&fixture("rmb_state14")).unwrap();
    let e = Worker::new(
        conditioned,
        None,
        scene_cameras([0.0, 0.0, 0.15]),
        settings(None),
    )
    .err()
    .expect("material needed");
    assert!(e.to_string().contains("estimator"), "{e}");
}
