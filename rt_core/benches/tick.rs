//! One servo tick, with and without a splice (criterion), plus per-tick percentiles over
//! 100,000 ticks of each kind measured with the monotonic clock.
//!
//! `cargo bench -p rt_core --bench tick`

use std::hint::black_box;

use criterion::{Criterion, criterion_group};
use dlo_config::{Config, Profile};
use hdrhistogram::Histogram;
use rt_core::JOINTS;
use rt_core::chunk::{ACTION_DIM, Chunk};
use rt_core::rings::{LoggerRings, RingSizes, Rings, ServoRequest, WorkerRings};
use rt_core::robot::RobotBackend;
use rt_core::robot::virtual_ur5e::VirtualUr5e;
use rt_core::rt_thread::now_ns;
use rt_core::servo::{Servo, ServoParams};

use ringbuf::traits::Consumer;

struct Bench {
    servo: Servo,
    robot: VirtualUr5e,
    worker: WorkerRings,
    logger: LoggerRings,
    template: Chunk,
    seq: u64,
}

impl Bench {
    fn new() -> Self {
        Self::with_config(Config::builtin(Profile::Sim))
    }

    /// Boxes drawn tight around home (±0.05 rad per joint, ±3 cm for the TCP), so that the
    /// chunk (which sweeps 0.05–0.1 rad) drives the command into them: every tick plans braking.
    fn at_the_boxes() -> Self {
        let mut config = Config::builtin(Profile::Sim);
        let home = VirtualUr5e::home();
        rt_core::limiter::boxes_around(&mut config.servo, &home, &[0.05; JOINTS], &[0.03; 3]);
        let mut b = Self::with_config(config);
        // A chunk that swings between the walls every 50 ms (2 rad/s: valid, but only the
        // braking look-ahead keeps the command inside).
        for k in 0..16 {
            let sign = if k % 2 == 0 { -1.0 } else { 1.0 };
            for i in 0..JOINTS {
                b.template.actions[k][i] = home[i] + sign * 0.045;
            }
        }
        b
    }

    fn with_config(config: Config) -> Self {
        let rings = Rings::new(RingSizes::with_chunks(4));
        let mut servo = Servo::new(ServoParams::from_config(&config.servo), rings.servo);
        let mut robot = VirtualUr5e::new(VirtualUr5e::home(), 0.002, 0.0);
        let mut req = rings.requests;
        req.send(ServoRequest::Arm).unwrap();
        let fb = robot.receive().unwrap();
        let out = servo.tick(&fb);
        robot.send(&out).unwrap();
        // 16 actions (Δ = 50 ms) of a slow sweep towards home + 0.05 rad: a realistic spline.
        let home = VirtualUr5e::home();
        let rows: Vec<[f64; ACTION_DIM]> = (0..16)
            .map(|k| {
                let mut r = [0.5; ACTION_DIM];
                for i in 0..JOINTS {
                    r[i] = home[i]
                        + 0.049 * ((k as f64 + 1.0) / 16.0) * (1.0 + 0.1 * i as f64).min(1.0);
                }
                r
            })
            .collect();
        let template = Chunk::from_actions(0, 0.0, 0.05, &rows).unwrap();
        Self {
            servo,
            robot,
            worker: rings.worker,
            logger: rings.logger,
            template,
            seq: 0,
        }
    }

    /// Queues a fresh chunk (observation = now), so the next tick splices it.
    #[inline]
    fn queue_chunk(&mut self) {
        self.seq += 1;
        let mut c = self.template;
        c.seq = self.seq;
        c.t_obs = self.robot.time();
        let _ = self.worker.chunks.send(c);
    }

    #[inline]
    fn tick(&mut self) {
        let fb = self.robot.receive().unwrap();
        let out = self.servo.tick(black_box(&fb));
        self.robot.send(&out).unwrap();
        while self.logger.telemetry.try_pop().is_some() {}
        while self.logger.events.try_pop().is_some() {}
        let _ = self.worker.latest_status();
    }
}

fn criterion_ticks(c: &mut Criterion) {
    let mut b = Bench::new();
    b.queue_chunk();
    b.tick();
    c.bench_function("tick/tracking", |bench| {
        bench.iter(|| {
            if b.servo.state() != rt_core::telemetry::ServoState::Tracking {
                b.queue_chunk();
            }
            b.tick()
        })
    });
    c.bench_function("tick/with_splice", |bench| {
        bench.iter(|| {
            b.queue_chunk();
            b.tick()
        })
    });
    let mut near = Bench::at_the_boxes();
    c.bench_function("tick/at_the_boxes", |bench| {
        bench.iter(|| {
            near.queue_chunk();
            near.tick()
        })
    });
}

/// Per-tick percentiles, the figure the tick's goal names (p99 < 5 µs).
fn percentiles() {
    for (name, splice, near) in [
        ("tracking", false, false),
        ("with splice", true, false),
        ("at the boxes", true, true),
    ] {
        let mut b = if near {
            Bench::at_the_boxes()
        } else {
            Bench::new()
        };
        b.queue_chunk();
        let mut h = Histogram::<u64>::new_with_bounds(1, 10_000_000, 3).unwrap();
        for k in 0..110_000 {
            if splice || b.servo.state() != rt_core::telemetry::ServoState::Tracking {
                b.queue_chunk();
            }
            let t0 = now_ns();
            b.tick();
            let dt = now_ns() - t0;
            if k >= 10_000 {
                h.record(dt.max(1)).unwrap();
            }
        }
        let limited = b.servo.counters().limited_ticks;
        println!(
            "tick {name:<12} [limited {limited}] (receive + tick + send + ring drains), 100k ticks: p50 {:.2} µs, p99 {:.2} µs, p99.9 {:.2} µs, max {:.1} µs",
            h.value_at_quantile(0.5) as f64 / 1e3,
            h.value_at_quantile(0.99) as f64 / 1e3,
            h.value_at_quantile(0.999) as f64 / 1e3,
            h.max() as f64 / 1e3
        );
    }
}

criterion_group!(benches, criterion_ticks);

fn main() {
    percentiles();
    benches();
    Criterion::default().configure_from_args().final_summary();
}
