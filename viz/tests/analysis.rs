//! The recorded-run reader and the analyses of `inspect`: a recording read back gives what was
//! logged; each analysis, on constructed telemetry with a known answer, gives that answer.

use rt_core::chunk::ChunkError;
use rt_core::kinematics::Ur5eKinematics;
use rt_core::telemetry::{ServoEvent, ServoState, TickTelemetry};
use viz::analysis::boundaries::{self, ConditionChange};
use viz::analysis::{Settings, clusters, estimator, pca, summary};
use viz::logger::LimitLines;
use viz::recorded::{RecordedChunk, RecordedEvent, RecordedObservation, RecordedTicks};
use viz::{ChunkRecord, ObservationRecord, RecordedRun, RolloutLogger, RunInfo, SinkTarget};

const HOME: [f64; 6] = [0.0, -1.57, 1.57, -1.57, -1.57, 0.0];
const MATERIALS: [&str; 4] = ["silicone", "thick_acrylic", "thin_acrylic", "cotton"];
const TOOL: [f64; 3] = [0.0, 0.0, 0.15];

fn info(ground_truth: Option<usize>) -> RunInfo {
    RunInfo {
        task: "SV".into(),
        materials: MATERIALS.map(str::to_string).to_vec(),
        ground_truth,
        tool_offset: TOOL,
        limits: LimitLines {
            velocity: [3.0; 6],
            acceleration: [5.0; 6],
            jerk: [100.0; 6],
        },
        period_s: 0.002,
        commit_horizon_s: 0.05,
    }
}

fn temp(name: &str) -> std::path::PathBuf {
    std::env::temp_dir()
        .join(format!("dlo-viz-analysis-{}", std::process::id()))
        .join(name)
}

#[test]
fn a_recording_reads_back_as_logged() {
    let path = temp("roundtrip.rrd");
    let rec = viz::sink::open("t", &SinkTarget::Record(path.clone())).unwrap();
    let mut log = RolloutLogger::new(rec, &info(Some(2))).unwrap();
    let t = |k: u64| 10.0 + k as f64 * 0.002;
    for k in 0..1500u64 {
        let q: [f64; 6] = std::array::from_fn(|i| HOME[i] + 0.01 * i as f64 * (k as f64 * 1e-3));
        log.tick(&TickTelemetry {
            tick: k,
            t: t(k),
            state: ServoState::Tracking,
            measured_q: q,
            cmd_q: q,
            ref_q: q,
            cmd_v: [0.5; 6],
            cmd_a: [if k == 700 { -4.0 } else { 1.0 }; 6],
            cmd_j: [10.0; 6],
            active_limits: if k % 10 == 0 { 1 } else { 0 },
            chunk_seq: 1 + k / 500,
            // The slider at 50 % from tick 750: the trajectory clock runs at half speed.
            t_traj: t(k.min(750)) + 0.5 * (t(k) - t(k.min(750))),
            speed_scale: if k >= 750 { 0.5 } else { 1.0 },
            ..TickTelemetry::default()
        })
        .unwrap();
        if k % 50 == 0 {
            log.worker(&viz::WorkerRecord::Observation(ObservationRecord {
                t: t(k),
                frames: vec![],
                material: vec![0.1, 0.2, 0.6, 0.1],
                pooled: vec![k as f32; 8],
            }))
            .unwrap();
        }
        if k % 500 == 0 {
            let seq = 1 + k / 500;
            log.worker(&viz::WorkerRecord::Chunk(ChunkRecord {
                seq,
                t_obs: t(k) - 0.3,
                t_push: t(k),
                dt_s: 0.06,
                joints: vec![HOME; 15],
                inpainted: 2,
                condition: vec![0.25 * seq as f32, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0],
                latency_s: 0.3,
                queue_horizon_s: 0.2,
            }))
            .unwrap();
            log.event(&ServoEvent::ChunkAccepted {
                t: t(k) + 0.002,
                seq,
                splice_t: t(k) + 0.052,
                dropped_actions: 0,
                age_s: 0.3,
                latency: Default::default(),
            })
            .unwrap();
        }
    }
    log.event(&ServoEvent::Starved { t: 12.5 }).unwrap();
    log.event(&ServoEvent::MissedCycles { t: 12.6, count: 3 })
        .unwrap();
    log.event(&ServoEvent::ChunkRejected {
        t: 12.7,
        seq: 9,
        error: ChunkError::Empty,
    })
    .unwrap();
    log.set_drops(4, 1);
    log.finish().unwrap();

    let run = RecordedRun::read(&path).unwrap();
    assert_eq!(run.info, info(Some(2)));
    assert_eq!(run.ticks.tick, (0..1500).collect::<Vec<i64>>());
    assert!((run.ticks.t[0] - 10.0).abs() < 1e-9 && (run.ticks.t[1499] - t(1499)).abs() < 1e-9);
    assert!((run.ticks.commanded[1000][5] - (HOME[5] + 0.05)).abs() < 1e-12);
    assert_eq!(run.ticks.velocity[3], [0.5; 6]);
    assert_eq!(run.ticks.acceleration[700], [-4.0; 6]);
    assert_eq!(run.ticks.jerk[1499], [10.0; 6]);
    assert_eq!(
        run.ticks.active_limits.iter().filter(|a| **a == 1).count(),
        150
    );
    assert_eq!((run.ticks.chunk_seq[499], run.ticks.chunk_seq[500]), (1, 2));
    assert_eq!(run.ticks.t_traj[750], t(750));
    assert!((run.ticks.t_traj[1499] - (t(750) + 0.5 * (t(1499) - t(750)))).abs() < 1e-9);
    assert_eq!(
        (run.ticks.speed_scale[749], run.ticks.speed_scale[750]),
        (1.0, 0.5)
    );
    assert_eq!(run.periods_us.len(), 1499);
    assert!(run.periods_us.iter().all(|p| (p - 2000.0).abs() < 1e-3));
    assert_eq!(run.drops, [4, 1]);

    let kinds: Vec<&str> = run.events.iter().map(|e| e.kind.as_str()).collect();
    assert_eq!(
        kinds,
        [
            "accepted",
            "accepted",
            "accepted",
            "starved",
            "missed_cycles",
            "rejected"
        ]
    );
    assert_eq!(run.events[1].seq, Some(2));
    assert!((run.events[1].splice_t.unwrap() - (t(500) + 0.052)).abs() < 1e-9);
    assert_eq!(run.events[4].count, Some(3));
    assert_eq!(run.events[5].level, "WARN");
    assert!(run.events[5].text.contains("chunk 9 rejected"));

    assert_eq!(run.chunks.len(), 3);
    assert_eq!(run.chunks[2].seq, 3);
    assert!((run.chunks[2].condition[0] - 0.75).abs() < 1e-6);
    assert_eq!(run.chunks[2].condition.len(), 7);
    assert!((run.chunks[1].t_push - t(500)).abs() < 1e-9);
    assert!((run.chunks[1].t_obs - (t(500) - 0.3)).abs() < 1e-9);
    assert_eq!((run.chunks[0].dt_s, run.chunks[0].latency_s), (0.06, 0.3));

    assert_eq!(run.observations.len(), 30);
    assert_eq!(run.observations[3].pooled, vec![150.0; 8]);
    assert!((run.observations[3].material[2] - 0.6).abs() < 1e-6);

    let s = summary::summarize(&run);
    assert_eq!((s.ticks, s.chunks_pushed, s.chunks_accepted), (1500, 3, 3));
    assert_eq!(
        (s.starvations, s.chunks_rejected, s.missed_cycles),
        (1, 1, 3)
    );
    assert!((s.duration_s - 2.998).abs() < 1e-9);
    assert_eq!(s.overruns, 0);
    assert!(s.jitter_us.max < 1e-3);
    assert!((s.limit_activity.jerk - 0.1).abs() < 1e-12);
    assert!((s.peak_ratios.acceleration - 0.8).abs() < 1e-12, "|−4| / 5");
    assert_eq!(s.ground_truth.as_deref(), Some("thin_acrylic"));
    assert_eq!(s.speed_scale_min, 0.5);
    assert!((s.slowed_s - 750.0 * 0.002).abs() < 1e-9, "{}", s.slowed_s);
    // Only this test's file: the directory is shared with the tests running beside it.
    std::fs::remove_file(&path).ok();
}

#[test]
fn a_file_that_is_not_a_recording_is_refused_by_name() {
    let path = temp("junk.rrd");
    std::fs::create_dir_all(path.parent().unwrap()).unwrap();
    std::fs::write(&path, b"not rerun at all").unwrap();
    let e = RecordedRun::read(&path).unwrap_err().to_string();
    assert!(e.contains("junk.rrd"), "{e}");
    let e = RecordedRun::read(&temp("missing.rrd"))
        .unwrap_err()
        .to_string();
    assert!(e.contains("missing.rrd"), "{e}");
    // A Rerun recording without run/info (not written by dlo-servo).
    let other = temp("other.rrd");
    let rec = viz::sink::open("t", &SinkTarget::Record(other.clone())).unwrap();
    rec.log("x", &rerun::Scalars::single(1.0)).unwrap();
    rec.flush_blocking().unwrap();
    drop(rec);
    let e = RecordedRun::read(&other).unwrap_err().to_string();
    assert!(e.contains("run/info"), "{e}");
}

/// A run whose base joint turns at constant speed, its speed changed by `kick` rad/s (up, then
/// down, alternately) at every boundary where the most probable material changes, and nowhere
/// else.
fn planted_run(kick: f64) -> (RecordedRun, usize) {
    let dt = 0.06;
    let period = 0.002;
    // Chunk conditions: still, within, switched, still, switched, within, switched …
    let conditions: Vec<[f64; 4]> = vec![
        [0.7, 0.1, 0.1, 0.1],
        [0.7, 0.1, 0.1, 0.1],
        [0.6, 0.2, 0.1, 0.1],
        [0.2, 0.6, 0.1, 0.1],
        [0.2, 0.6, 0.1, 0.1],
        [0.1, 0.1, 0.7, 0.1],
        [0.1, 0.1, 0.6, 0.2],
        [0.1, 0.1, 0.1, 0.7],
    ];
    let splice = |i: usize| 1.0 + 0.5 * i as f64;
    let mut switches = 0;
    // Base-joint speed after each splice.
    let mut speed = vec![0.05];
    for i in 1..conditions.len() {
        let arg = |c: &[f64; 4]| (0..4).max_by(|a, b| c[*a].total_cmp(&c[*b])).unwrap();
        let s = speed[i - 1]
            + if arg(&conditions[i]) != arg(&conditions[i - 1]) {
                switches += 1;
                if switches % 2 == 1 { kick } else { -kick }
            } else {
                0.0
            };
        speed.push(s);
    }
    let mut ticks = RecordedTicks::default();
    let n = (splice(conditions.len()) / period) as i64;
    let mut q0 = 0.0;
    for k in 0..n {
        let t = k as f64 * period;
        let active = (0..conditions.len())
            .rev()
            .find(|i| t >= splice(*i))
            .unwrap_or(0);
        if k > 0 {
            q0 += speed[active] * period;
        }
        let mut q = HOME;
        q[0] = q0;
        ticks.tick.push(k);
        ticks.t.push(t);
        ticks.t_traj.push(t);
        ticks.speed_scale.push(1.0);
        ticks.commanded.push(q);
        ticks.velocity.push([0.0; 6]);
        ticks.acceleration.push([0.0; 6]);
        ticks.jerk.push([0.0; 6]);
        ticks.active_limits.push(0);
        ticks.chunk_seq.push(1 + active as u64);
    }
    let chunks = conditions
        .iter()
        .enumerate()
        .map(|(i, c)| RecordedChunk {
            seq: 1 + i as u64,
            t_obs: splice(i) - 0.4,
            t_push: splice(i) - 0.1,
            dt_s: dt,
            condition: c.iter().copied().chain([1.0, 0.0, 0.0]).collect(),
            latency_s: 0.3,
            queue_horizon_s: 0.2,
        })
        .collect();
    let events = (0..conditions.len())
        .map(|i| RecordedEvent {
            t: splice(i) - 0.05,
            kind: "accepted".into(),
            level: "DEBUG".into(),
            text: String::new(),
            seq: Some(1 + i as u64),
            splice_t: Some(splice(i)),
            count: None,
        })
        .collect();
    let run = RecordedRun {
        path: "planted.rrd".into(),
        info: info(None),
        ticks,
        periods_us: vec![2000.0; n as usize - 1],
        events,
        chunks,
        observations: vec![],
        drops: [0, 0],
        world_events: vec![],
    };
    (run, switches)
}

#[test]
fn boundary_jumps_planted_where_the_material_switches_are_found_there_only() {
    let kick = 0.3;
    let (run, switches) = planted_run(kick);
    let report = boundaries::report(boundaries::boundaries(&run, 0.01), 0.01);
    assert_eq!(
        report.boundaries.len(),
        7,
        "the first chunk replaces nothing"
    );
    assert_eq!(report.switched.n, switches);
    assert_eq!(
        (report.still.n, report.within.n),
        (2, 2),
        "{:#?}",
        report.boundaries
    );
    // The kick's size: the TCP circles the base axis at its horizontal radius r, so one step's
    // velocity changes by r · kick · Δ.
    let tcp = Ur5eKinematics::new(TOOL).tcp(&HOME);
    let r = (tcp.x * tcp.x + tcp.y * tcp.y).sqrt();
    let expected = r * kick * 0.06 * 1e3;
    for b in &report.boundaries {
        let planted = matches!(b.change, ConditionChange::Switched);
        assert_eq!(planted, b.jump_mm_per_step > 0.3 * expected, "{b:?}");
    }
    assert!(
        (report.switched.mean - expected).abs() < 0.05 * expected,
        "{} vs {expected}",
        report.switched.mean
    );
    assert!(report.switched.standard_error < 0.05 * expected);
    // Without the kick, nothing but the circle's own curvature remains.
    assert!(report.still.mean < 0.05 * expected && report.within.mean < 0.05 * expected);
    // The switch classes follow the threshold: with a loose one, "within" becomes "still".
    let loose = boundaries::report(boundaries::boundaries(&run, 0.5), 0.5);
    assert_eq!((loose.still.n, loose.within.n), (4, 0));
}

fn observation(t: f64, best: usize, pooled: Vec<f64>) -> RecordedObservation {
    let mut material = vec![0.1; 4];
    material[best] = 0.7;
    RecordedObservation {
        t,
        material,
        pooled,
    }
}

#[test]
fn estimator_accuracy_and_confusion_follow_the_planted_estimates() {
    let (mut run, _) = planted_run(0.0);
    run.info.ground_truth = Some(1);
    // 4 s of observations at 10 Hz: right (1) in the first two seconds only on odd steps, always
    // right afterwards; wrong ones say cotton (3).
    run.observations = (0..40)
        .map(|i| {
            let right = i >= 20 || i % 2 == 1;
            observation(i as f64 * 0.1, if right { 1 } else { 3 }, vec![])
        })
        .collect();
    let mut unlabelled = run.clone();
    unlabelled.info.ground_truth = None;
    let r = estimator::score(&[run, unlabelled.clone()], 2.0).unwrap();
    assert_eq!(r.observations, 40, "only the labelled run is scored");
    assert_eq!(r.windows.len(), 2);
    assert!((r.windows[0].accuracy - 0.5).abs() < 1e-12);
    assert!((r.windows[1].accuracy - 1.0).abs() < 1e-12);
    assert!((r.accuracy - 0.75).abs() < 1e-12);
    assert_eq!(r.confusion[1], vec![0, 30, 0, 10]);
    assert!(
        r.confusion[0]
            .iter()
            .chain(&r.confusion[2])
            .all(|c| *c == 0)
    );
    assert!(estimator::score(&[unlabelled], 2.0).is_none());
}

#[test]
fn the_estimator_is_split_by_each_episodes_verdict_per_fifth_of_the_episode() {
    use viz::analysis::outcome::{self, EpisodeOutcome};
    use viz::recorded::RecordedWorldEvent;
    let verdict = |success: bool| RecordedWorldEvent {
        t: 30.0,
        kind: "judged".into(),
        text: String::new(),
        success: Some(success),
        inside_fraction: Some(if success { 1.0 } else { 0.5 }),
    };
    // Three episodes of thick acrylic (1), ten observations each: laid and always right; failed
    // and right only in its last two fifths; never judged and never right. A fourth without a
    // ground truth is not scored.
    let episode = |right_from: usize, judged: Option<bool>, truth: Option<usize>| {
        let (mut run, _) = planted_run(0.0);
        run.info.ground_truth = truth;
        run.observations = (0..10)
            .map(|i| observation(i as f64 * 0.1, if i >= right_from { 1 } else { 3 }, vec![]))
            .collect();
        run.world_events = judged.map(verdict).into_iter().collect();
        run
    };
    let runs = vec![
        episode(10, None, Some(1)),
        episode(6, Some(false), Some(1)),
        episode(0, Some(true), Some(1)),
        episode(0, Some(true), None),
    ];
    assert_eq!(EpisodeOutcome::of(&runs[2]), EpisodeOutcome::Success);
    let groups = outcome::by_outcome(&runs);
    let outcomes: Vec<EpisodeOutcome> = groups.iter().map(|g| g.outcome).collect();
    assert_eq!(
        outcomes,
        vec![
            EpisodeOutcome::Success,
            EpisodeOutcome::Failure,
            EpisodeOutcome::NotJudged
        ]
    );
    assert_eq!((groups[0].episodes, groups[0].observations), (1, 10));
    assert_eq!(groups[0].accuracy, 1.0);
    assert_eq!(
        groups[1].accuracy_by_fifth,
        vec![Some(0.0), Some(0.0), Some(0.0), Some(1.0), Some(1.0)]
    );
    assert!((groups[1].accuracy - 0.4).abs() < 1e-12);
    // p(true) is 0.7 when right, 0.1 when wrong.
    assert!((groups[1].p_true_by_fifth[0].unwrap() - 0.1).abs() < 1e-12);
    assert!((groups[1].p_true_by_fifth[4].unwrap() - 0.7).abs() < 1e-12);
    assert_eq!(groups[2].accuracy, 0.0);
    let text = viz::analysis::render(&viz::analysis::analyse(&runs, &Settings::default()));
    assert!(text.contains("estimator by episode outcome"), "{text}");
    assert!(
        text.contains("failure    1 episodes, 10 observations, 40.0%"),
        "{text}"
    );
}

/// A deterministic pseudo-random value in [−1, 1) (so the test needs no RNG of its own).
fn noise(i: usize, j: usize) -> f64 {
    let x = ((i * 7919 + j * 104_729) % 1000) as f64 / 500.0;
    x - 1.0
}

#[test]
fn kmeans_finds_planted_material_clusters_and_matches_them_to_their_materials() {
    // Four runs, one per material; features: a material centre plus small noise in 6-D.
    let runs: Vec<RecordedRun> = (0..4)
        .map(|m| {
            let (mut run, _) = planted_run(0.0);
            run.info.ground_truth = Some(m);
            run.observations = (0..25)
                .map(|i| {
                    let pooled = (0..6)
                        .map(|j| if j == m { 5.0 } else { 0.0 } + 0.3 * noise(i + 31 * m, j))
                        .collect();
                    observation(i as f64 * 0.1, m, pooled)
                })
                .collect();
            run
        })
        .collect();
    let report = clusters::analyse(&runs, 7).unwrap();
    assert_eq!((report.k, report.materials_present), (4, 4));
    assert_eq!(report.fifths.len(), 5);
    for f in &report.fifths {
        assert_eq!(f.samples, 20, "5 per run and fifth");
        assert_eq!(f.own_material_fraction, 1.0, "{f:?}");
        let mut sorted = f.assignment.clone();
        sorted.sort();
        assert_eq!(sorted, vec![0, 1, 2, 3], "one to one");
    }
    // Overlapping clusters are not all placed with their own material.
    let mixed: Vec<RecordedRun> = runs
        .iter()
        .map(|r| {
            let mut r = r.clone();
            for (i, o) in r.observations.iter_mut().enumerate() {
                o.pooled = (0..6).map(|j| noise(i + 17 * j, j + 3)).collect();
            }
            r
        })
        .collect();
    let report = clusters::analyse(&mixed, 7).unwrap();
    assert!(report.fifths.iter().any(|f| f.own_material_fraction < 1.0));
}

#[test]
fn best_assignment_undoes_a_permutation_of_cluster_labels() {
    let truth = [0, 0, 1, 1, 2, 2, 3, 3, 3];
    let labels = [2, 2, 0, 0, 3, 1, 1, 1, 1];
    let (assignment, own) = clusters::best_assignment(&labels, &truth, 4, 4);
    assert_eq!(assignment, vec![1, 3, 0, 2]);
    assert_eq!(own, 8);
}

#[test]
fn pca_recovers_a_planted_direction_and_its_variance_share() {
    // Samples along (1, 2, 0, −1, 0) with a small orthogonal wobble.
    let dir = [1.0, 2.0, 0.0, -1.0, 0.0];
    let norm = (dir.iter().map(|x: &f64| x * x).sum::<f64>()).sqrt();
    let samples: Vec<Vec<f64>> = (0..50)
        .map(|i| {
            let s = i as f64 - 25.0;
            let w = 0.1 * noise(i, 1);
            vec![s * dir[0], s * dir[1], w, s * dir[3], -w]
        })
        .collect();
    let p = pca::project(&samples).unwrap();
    assert!(p.explained[0] > 0.999, "{:?}", p.explained);
    assert!(p.explained[0] + p.explained[1] <= 1.0 + 1e-12);
    // The first coordinate is the position along the line (up to sign).
    let sign = p.points[49][0].signum();
    for (i, pt) in p.points.iter().enumerate() {
        let along = (i as f64 - 25.0 + 0.5) * norm;
        assert!(
            (sign * pt[0] - along).abs() < 1e-6 * norm * 50.0 + 0.2,
            "{i}: {pt:?}"
        );
    }
    assert!(pca::project(&samples[..1]).is_none());
    assert!(pca::project(&[vec![1.0, f64::NAN], vec![0.0, 0.0]]).is_none());
}

#[test]
fn the_report_renders_and_serialises_every_part() {
    let (mut run, _) = planted_run(0.3);
    run.info.ground_truth = Some(0);
    run.observations = (0..20)
        .map(|i| observation(i as f64 * 0.2, 0, (0..4).map(|j| noise(i, j)).collect()))
        .collect();
    let report = viz::analysis::analyse(std::slice::from_ref(&run), &Settings::default());
    let text = viz::analysis::render(&report);
    for needle in [
        "planted.rrd",
        "most probable material changed",
        "estimator accuracy 100.0%",
        "PCA of pooled features: 20 samples",
        "k-means (k = 4)",
    ] {
        assert!(text.contains(needle), "{needle} in\n{text}");
    }
    let json = serde_json::to_value(&report).unwrap();
    assert_eq!(json["boundaries"]["switched"]["n"], 3);
    assert_eq!(json["runs"][0]["ticks"], run.ticks.tick.len());
    assert_eq!(json["estimator"]["confusion"][0][0], 20);
}

/// Pixels of `rgb` in a PNG file, and its size.
fn png_pixels(path: &std::path::Path, rgb: (u8, u8, u8)) -> (usize, (u32, u32)) {
    let decoder = png::Decoder::new(std::io::BufReader::new(std::fs::File::open(path).unwrap()));
    let mut reader = decoder.read_info().unwrap();
    let mut buf = vec![0; reader.output_buffer_size().unwrap()];
    let info = reader.next_frame(&mut buf).unwrap();
    let n = buf[..info.buffer_size()]
        .chunks_exact(3)
        .filter(|p| (p[0], p[1], p[2]) == rgb)
        .count();
    (n, (info.width, info.height))
}

#[test]
fn the_pictures_show_each_material_and_the_tallest_bar_where_the_jumps_are() {
    let dir = temp("png");
    // Two materials' runs with separable features.
    let runs: Vec<RecordedRun> = (0..2)
        .map(|m| {
            let (mut run, _) = planted_run(0.3);
            run.info.ground_truth = Some(m);
            run.observations = (0..20)
                .map(|i| {
                    let pooled = (0..4)
                        .map(|j| if j == m { 3.0 } else { 0.0 } + 0.2 * noise(i + 11 * m, j))
                        .collect();
                    observation(i as f64 * 0.1, m, pooled)
                })
                .collect();
            run
        })
        .collect();
    let pca = dir.join("x.pca.png");
    let view = viz::analysis::pca_view(&runs).unwrap();
    assert_eq!(view.projection.points.len(), 40);
    viz::analysis::write_pca_png(&pca, &view).unwrap();
    let (silicone, size) = png_pixels(&pca, (230, 90, 60));
    let (thick, _) = png_pixels(&pca, (60, 140, 230));
    assert_eq!(size, (640, 480));
    assert!(silicone > 100 && thick > 100, "{silicone} {thick}");

    let report = boundaries::report(boundaries::boundaries(&runs[0], 0.01), 0.01);
    let bars = dir.join("x.boundaries.png");
    viz::analysis::plots::boundaries_png(&bars, &report).unwrap();
    let (still, _) = png_pixels(&bars, (120, 160, 210));
    let (within, _) = png_pixels(&bars, (230, 170, 70));
    let (switched, _) = png_pixels(&bars, (210, 80, 70));
    assert!(
        switched > 20 * still.max(within).max(1),
        "the switched bar is the tall one: {still} {within} {switched}"
    );
    std::fs::remove_dir_all(&dir).ok();
}
