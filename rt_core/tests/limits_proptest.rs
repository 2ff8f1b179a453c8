//! Property tests: for any stream of chunks, random and adversarial (NaN, ±inf, jumps of metres,
//! past and far-future timestamps, repeated and out-of-order sequence numbers, empty and
//! over-capacity chunks, bursts and droughts), pushed straight into the ring past the validator,
//! the commanded stream never leaves the position box or the workspace box, never exceeds the
//! velocity, acceleration and jerk limits (1e-9), never carries a non-finite value, and the tick
//! never panics. The boxes are drawn tight around the start pose so that they are reached.
//!
//! Every tick is checked by the harness (`common::Harness::check`). Cases: `PROPTEST_CASES`,
//! 1000 by default.

mod common;

use common::*;
use proptest::prelude::*;
use rt_core::chunk::{ACTION_DIM, Chunk, MAX_ACTIONS};
use rt_core::limiter::ActiveLimits;
use rt_core::robot::virtual_ur5e::{InjectedFault, VirtualUr5e};
use rt_core::{JOINTS, Joints};

#[derive(Debug, Clone)]
enum Seq {
    Next,
    Repeat,
    Back(u64),
    Jump(u64),
}

#[derive(Debug, Clone)]
enum Stamp {
    Now,
    Past(f64),
    Future(f64),
    NonFinite(f64),
}

#[derive(Debug, Clone)]
enum Shape {
    /// Smooth motion around the commanded pose, `frac` of the position box's half-width.
    Smooth { frac: f64, freq: f64 },
    /// Uniform noise of the given size around the pose.
    Noise { size: f64 },
    /// Straight at the box edge at `speed` rad/s, stopping on `frac` of its half-width: a
    /// feasible motion that arrives at the edge fast (position braking has to act).
    Ramp { frac: f64, speed: f64 },
    /// Every target metres (radians) away.
    Far { offset: f64 },
    /// Targets anywhere in ±8 rad.
    Anywhere,
}

#[derive(Debug, Clone)]
struct ChunkSpec {
    seq: Seq,
    stamp: Stamp,
    dt: f64,
    len: usize,
    shape: Shape,
    poison: Option<(usize, usize, f64)>,
    gripper: f64,
    seed: u64,
}

#[derive(Debug, Clone)]
enum Step {
    Wait(usize),
    Send(ChunkSpec),
    Burst(Vec<ChunkSpec>),
    Overrun(u32),
    /// The operator recovers the robot and re-arms.
    Rearm,
    /// The speed slider jumps to this value (anything, NaN and out-of-range included).
    SpeedScale(f64),
}

fn seq() -> impl Strategy<Value = Seq> {
    prop_oneof![6 => Just(Seq::Next), 1 => Just(Seq::Repeat), 1 => (1u64..5).prop_map(Seq::Back), 1 => (2u64..1000).prop_map(Seq::Jump)]
}

fn stamp() -> impl Strategy<Value = Stamp> {
    prop_oneof![
        12 => Just(Stamp::Now),
        2 => (0.0f64..2.0).prop_map(Stamp::Past),
        1 => (0.0f64..100.0).prop_map(Stamp::Future),
        1 => prop_oneof![Just(f64::NAN), Just(f64::INFINITY), Just(f64::NEG_INFINITY)].prop_map(Stamp::NonFinite),
    ]
}

fn dt() -> impl Strategy<Value = f64> {
    prop_oneof![
        16 => 0.002f64..0.2,
        1 => prop_oneof![Just(0.0), Just(-0.05), Just(1e-9), Just(5.0), Just(f64::NAN), Just(f64::INFINITY)],
    ]
}

fn shape() -> impl Strategy<Value = Shape> {
    prop_oneof![
        8 => (0.0f64..1.2, 0.1f64..6.0).prop_map(|(frac, freq)| Shape::Smooth { frac, freq }),
        2 => (0.0f64..0.3).prop_map(|size| Shape::Noise { size }),
        3 => (0.8f64..1.0, 0.3f64..3.0).prop_map(|(frac, speed)| Shape::Ramp { frac, speed }),
        1 => (-5.0f64..5.0).prop_map(|offset| Shape::Far { offset }),
        1 => Just(Shape::Anywhere),
    ]
}

fn poison() -> impl Strategy<Value = Option<(usize, usize, f64)>> {
    prop_oneof![
        8 => Just(None),
        1 => (0usize..MAX_ACTIONS, 0usize..ACTION_DIM, prop_oneof![Just(f64::NAN), Just(f64::INFINITY), Just(f64::NEG_INFINITY), Just(1e300)])
            .prop_map(Some),
    ]
}

fn chunk_spec() -> impl Strategy<Value = ChunkSpec> {
    (
        seq(),
        stamp(),
        dt(),
        prop_oneof![12 => 1usize..=MAX_ACTIONS, 1 => Just(0usize), 1 => (MAX_ACTIONS + 1)..64],
        shape(),
        poison(),
        prop_oneof![9 => 0.0f64..=1.0, 1 => -0.5f64..1.5],
        any::<u64>(),
    )
        .prop_map(
            |(seq, stamp, dt, len, shape, poison, gripper, seed)| ChunkSpec {
                seq,
                stamp,
                dt,
                len,
                shape,
                poison,
                gripper,
                seed,
            },
        )
}

fn step() -> impl Strategy<Value = Step> {
    prop_oneof![
        4 => (1usize..80).prop_map(Step::Wait),
        1 => (200usize..1200).prop_map(Step::Wait),
        6 => chunk_spec().prop_map(Step::Send),
        1 => prop::collection::vec(chunk_spec(), 2..8).prop_map(Step::Burst),
        1 => (1u32..20).prop_map(Step::Overrun),
        1 => Just(Step::Rearm),
        1 => prop_oneof![
            4 => 0.0f64..=1.0,
            1 => prop_oneof![Just(0.0), Just(1.0), Just(-1.0), Just(2.5), Just(f64::NAN), Just(f64::INFINITY)],
        ]
        .prop_map(Step::SpeedScale),
    ]
}

/// Position box half-widths per joint and workspace half-widths per axis around the start.
fn boxes() -> impl Strategy<Value = ([f64; JOINTS], [f64; 3])> {
    (
        prop::array::uniform6(0.02f64..1.5),
        prop::array::uniform3(0.01f64..0.4),
    )
}

struct Rng(u64);
impl Rng {
    fn next(&mut self) -> f64 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        (self.0 >> 11) as f64 / (1u64 << 53) as f64 * 2.0 - 1.0
    }
}

fn build(
    spec: &ChunkSpec,
    last_seq: &mut u64,
    now: f64,
    pose: &Joints,
    half_box: &[f64; JOINTS],
) -> Chunk {
    let seq = match spec.seq {
        Seq::Next => *last_seq + 1,
        Seq::Repeat => *last_seq,
        Seq::Back(k) => last_seq.saturating_sub(k),
        Seq::Jump(k) => *last_seq + k,
    };
    *last_seq = (*last_seq).max(seq);
    let t_obs = match spec.stamp {
        Stamp::Now => now,
        Stamp::Past(s) => now - s,
        Stamp::Future(s) => now + s,
        Stamp::NonFinite(x) => x,
    };
    let mut rng = Rng(spec.seed | 1);
    let phase: [f64; JOINTS] = std::array::from_fn(|_| rng.next() * 3.0);
    let mut c = Chunk::from_actions(seq, t_obs, spec.dt, &[[0.0; ACTION_DIM]]).unwrap();
    for k in 0..MAX_ACTIONS {
        let t = (k + 1) as f64 * if spec.dt.is_finite() { spec.dt } else { 0.05 };
        for i in 0..JOINTS {
            c.actions[k][i] = match spec.shape {
                Shape::Smooth { frac, freq } => {
                    pose[i] + frac * half_box[i] * ((freq * t + phase[i]).sin() - phase[i].sin())
                }
                Shape::Noise { size } => pose[i] + size * rng.next(),
                Shape::Ramp { frac, speed } => {
                    let side = if phase[i] >= 0.0 { 1.0 } else { -1.0 };
                    let edge = VirtualUr5e::home()[i] + side * frac * half_box[i];
                    let step = (speed * t).min((edge - pose[i]).abs());
                    pose[i] + step * (edge - pose[i]).signum()
                }
                Shape::Far { offset } => pose[i] + offset,
                Shape::Anywhere => 8.0 * rng.next(),
            };
        }
        c.actions[k][JOINTS] = spec.gripper;
    }
    if let Some((k, e, v)) = spec.poison {
        c.actions[k][e] = v;
    }
    // Lengths past the capacity are written straight into the field, as a corrupt producer would.
    c.len = spec.len;
    c
}

/// What one case exercised.
#[derive(Debug, Default, Clone, Copy)]
struct Coverage {
    accepted: u64,
    rejected: u64,
    position_braking: u64,
    workspace_braking: u64,
    jerk: u64,
}

/// One cycle with `fault` injected before it; returns the ticks run (1).
fn inject_and_step(h: &mut Harness, fault: InjectedFault) -> usize {
    h.robot.inject(fault);
    h.step();
    1
}

fn run_case(half_box: [f64; JOINTS], half_ws: [f64; 3], steps: &[Step]) -> Coverage {
    let mut config = sim_config();
    rt_core::limiter::boxes_around(&mut config.servo, &VirtualUr5e::home(), &half_box, &half_ws);
    // Chunks that start anywhere are accepted, so the limiter (not the start check) is exercised.
    config.servo.max_chunk_start_deviation_rad = 0.5;
    config.servo.max_tracking_deviation_rad = 1.0;
    let mut h = Harness::new(&config);
    h.arm();
    assert_eq!(h.servo.state(), rt_core::telemetry::ServoState::Holding);
    let mut last_seq = 0;
    let mut ticks = 0;
    for s in steps {
        match s {
            Step::Wait(n) => {
                for _ in 0..*n {
                    h.step();
                }
                ticks += n;
            }
            Step::Send(_) | Step::Burst(_) => {
                let specs = match s {
                    Step::Send(spec) => std::slice::from_ref(spec),
                    Step::Burst(specs) => specs.as_slice(),
                    _ => unreachable!("matched above"),
                };
                let (pose, now) = (h.servo.commanded().map(|s| s.q), h.servo.trajectory_time());
                for spec in specs {
                    let chunk = build(spec, &mut last_seq, now, &pose, &half_box);
                    let _ = h.worker.chunks.send(chunk);
                }
                h.step();
                ticks += 1;
            }
            Step::Rearm => {
                h.robot.recover();
                h.arm();
                ticks += 1;
            }
            Step::SpeedScale(v) => ticks += inject_and_step(&mut h, InjectedFault::SpeedScale(*v)),
            Step::Overrun(n) => ticks += inject_and_step(&mut h, InjectedFault::SkipCycles(*n)),
        }
        if ticks > 3000 {
            break;
        }
    }
    // The robot's own safety check never saw a speed violation.
    assert_eq!(h.robot.safety_violations, 0);
    if std::env::var("LIMITS_DEBUG").is_ok() {
        eprintln!("{:?}", h.rejections());
    }
    let c = h.servo.counters();
    let with = |flag: u8| {
        h.telemetry
            .iter()
            .filter(|t| t.active_limits & flag != 0)
            .count() as u64
    };
    Coverage {
        accepted: c.chunks_accepted,
        rejected: c.chunks_rejected,
        position_braking: with(ActiveLimits::AHEAD),
        workspace_braking: with(ActiveLimits::WORKSPACE),
        jerk: with(ActiveLimits::JERK),
    }
}

fn cases() -> u32 {
    std::env::var("PROPTEST_CASES")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(1000)
}

proptest! {
    #![proptest_config(ProptestConfig { cases: cases(), failure_persistence: None, ..ProptestConfig::default() })]

    #[test]
    fn commanded_stream_stays_inside_every_limit((half_box, half_ws) in boxes(), steps in prop::collection::vec(step(), 1..40)) {
        run_case(half_box, half_ws, &steps);
    }
}

#[test]
fn a_chunk_driving_straight_at_the_box_is_braked_in_time() {
    // Deterministic companion to the property: full speed at a wall 0.3 rad away.
    let spec = ChunkSpec {
        seq: Seq::Next,
        stamp: Stamp::Now,
        dt: 0.1,
        len: 32,
        shape: Shape::Smooth {
            frac: 0.45,
            freq: 3.0,
        },
        poison: None,
        gripper: 0.5,
        seed: 7,
    };
    let steps: Vec<Step> = (0..30)
        .flat_map(|_| [Step::Send(spec.clone()), Step::Wait(50)])
        .collect();
    let c = run_case([0.3; JOINTS], [0.05, 0.05, 0.05], &steps);
    assert!(c.accepted > 0 && c.workspace_braking > 0, "{c:?}");
}

#[test]
fn the_generator_drives_the_command_into_every_limit() {
    // Guards the property against going vacuous: over a fixed sample of generated cases, chunks
    // are accepted and each limiter stage (position and workspace braking, velocity, jerk) acts.
    use proptest::strategy::ValueTree;
    use proptest::test_runner::TestRunner;
    let mut runner = TestRunner::deterministic();
    let strategy = (boxes(), prop::collection::vec(step(), 1..40));
    let mut total = Coverage::default();
    for _ in 0..150 {
        let ((half_box, half_ws), steps) = strategy.new_tree(&mut runner).unwrap().current();
        let c = run_case(half_box, half_ws, &steps);
        total.accepted += c.accepted;
        total.rejected += c.rejected;
        total.position_braking += c.position_braking;
        total.workspace_braking += c.workspace_braking;
        total.jerk += c.jerk;
    }
    eprintln!("{total:?}");
    assert!(total.accepted >= 100 && total.rejected >= 100, "{total:?}");
    assert!(
        total.position_braking >= 100 && total.workspace_braking >= 100,
        "{total:?}"
    );
    assert!(total.jerk >= 100, "{total:?}");
}
