//! The binary end to end: the embedded default runs and stops cleanly; bad configuration and an
//! unsupported robot are refused before any motion, with the key and the fix named.

mod common;

use common::{dlo_servo, dlo_servo_ok, summary_field, tiny_sim_config};

/// The largest difference of the six joints of two rows (state or action), rad.
fn joints_apart(a: &[f32], b: &[f32]) -> f32 {
    (0..6).map(|i| (a[i] - b[i]).abs()).fold(0.0f32, f32::max)
}

/// How far the commanded joints ever got from the episode's first command, rad.
fn farthest_from_first(rows: &[Vec<f32>]) -> f32 {
    rows.iter()
        .map(|a| joints_apart(a, &rows[0]))
        .fold(0.0f32, f32::max)
}

/// `dataset check DIR`, asserting that every invariant holds; its stdout.
fn assert_dataset_checks(dir: &std::path::Path) -> String {
    let out = dlo_servo()
        .args(["dataset", "check"])
        .arg(dir)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout).to_string();
    assert!(out.status.success(), "{}: {stdout}", dir.display());
    assert!(stdout.contains("every invariant holds"), "{stdout}");
    stdout
}

/// One episode of the seeded random policy (`--source policy:random`, 10 fps, 32×24 images,
/// kept whatever its outcome) collected with `config` into `dir`; `cell` adds the task, the
/// material, the time limit and anything else.
fn collect_random_policy(
    config: &std::path::Path,
    dir: &std::path::Path,
    cell: &[&str],
) -> std::process::Output {
    dlo_servo()
        .args(["collect", "--source", "policy:random", "--episodes", "1"])
        .args(["--fps", "10", "--image-size", "32x24", "--keep-failed"])
        .args(cell)
        .arg("--config")
        .arg(config)
        .arg("--out")
        .arg(dir)
        .env("RUST_LOG", "warn")
        .output()
        .unwrap()
}

#[test]
fn run_on_the_embedded_default_tracks_and_stops_cleanly() {
    let cfg = tiny_sim_config("default", 0);
    let out = dlo_servo()
        .args(["run", "--duration", "4", "--no-record", "--config"])
        .arg(&cfg)
        .env("RUST_LOG", "warn")
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        stderr.contains("RANDOM-INITIALISED") && stderr.contains("MEANINGLESS"),
        "the synthetic model is announced loudly: {stderr}"
    );
    assert!(
        out.status.success(),
        "exit {:?}\n{stdout}\n{}",
        out.status,
        String::from_utf8_lossy(&out.stderr)
    );
    assert_eq!(summary_field(&stdout, "faults"), Some("none"), "{stdout}");
    assert_eq!(
        summary_field(&stdout, "servo state"),
        Some("Holding"),
        "braked to a hold at the end: {stdout}"
    );
    let accepted: u64 = stdout
        .lines()
        .find_map(|l| l.split("accepted ").nth(1))
        .and_then(|s| s.split(',').next())
        .and_then(|s| s.trim().parse().ok())
        .expect("summary has an accepted count");
    // Chunks replanned as soon as the previous one lands: at least two a second, no gaps.
    assert!(accepted >= 6, "{stdout}");
    assert!(stdout.contains("rejected 0,"), "{stdout}");
    assert!(
        stdout.contains("starvations 0"),
        "the queue never ran dry, and the final stop is not starvation: {stdout}"
    );
    let worker = stdout
        .lines()
        .find(|l| l.trim_start().starts_with("worker "))
        .expect("worker line");
    assert!(worker.contains(" 0 invalid chunks, 0 errors"), "{worker}");
    // The gripper command went over the Robotiq socket and its position came back.
    let gripper = stdout
        .lines()
        .find(|l| l.trim_start().starts_with("gripper "))
        .expect("gripper line");
    let commands: u64 = gripper
        .split_whitespace()
        .nth(1)
        .and_then(|n| n.parse().ok())
        .expect("gripper command count");
    let at: f64 = gripper
        .split(" at ")
        .nth(1)
        .and_then(|s| s.split_whitespace().next())
        .and_then(|s| s.parse().ok())
        .expect("gripper position");
    assert!(commands >= 1 && (0.0..=1.0).contains(&at), "{gripper}");
    assert!(!stdout.contains("gripper stopped"), "{stdout}");
}

#[test]
fn a_missing_checkpoint_or_bad_worker_option_is_refused_before_motion() {
    let out = dlo_servo()
        .args([
            "run",
            "--duration",
            "1",
            "--checkpoint",
            "/nonexistent/policy_last.ckpt",
        ])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        stderr.contains("/nonexistent") && stderr.contains("Nothing moved"),
        "{stderr}"
    );
    assert!(out.stdout.is_empty(), "nothing ran");
    let out = dlo_servo()
        .args(["run", "--duration", "1", "--material", "rubber"])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        stderr.contains("rubber") && stderr.contains("cotton"),
        "{stderr}"
    );
}

#[test]
fn invalid_config_is_refused_before_motion_with_the_key_named() {
    let dir = std::env::temp_dir().join(format!("dlo-servo-cli-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("fast.toml");
    let text = dlo_config::SIM_PROFILE.replacen(
        "velocity = [3.1415, 3.1415, 3.1415,",
        "velocity = [3.1415, 3.1415, 4.0,",
        1,
    );
    std::fs::write(&path, text).unwrap();
    let out = dlo_servo()
        .args(["run", "--duration", "1", "--config"])
        .arg(&path)
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        stderr.contains(
            "servo.limits.velocity[2] = 4 rad/s exceeds the UR5e maximum of 3.1416 rad/s"
        ),
        "{stderr}"
    );
    assert!(out.stdout.is_empty(), "nothing ran");

    let out = dlo_servo()
        .args(["run", "--config", "/nonexistent.toml"])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("/nonexistent.toml"));
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn unreachable_robot_is_refused_before_any_motion() {
    let root = env!("CARGO_MANIFEST_DIR");
    // Nothing listens on 127.0.0.9 (a loopback address no test binds).
    let out = dlo_servo()
        .args(["run", "--scripted", "--robot-ip", "127.0.0.9", "--config"])
        .arg(format!("{root}/config/ur5e.toml"))
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        stderr.contains("cannot reach the robot") && stderr.contains("Nothing moved"),
        "{stderr}"
    );
}

#[test]
fn robot_in_protective_stop_is_refused_before_any_motion() {
    let mut sim = dlo_servo()
        .args([
            "sim-robot",
            "--port-offset",
            "1700",
            "--fifo-priority",
            "0",
            "--duration",
            "20",
            "--inject",
            "protective-stop@0",
        ])
        .stdout(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    // Wait until the simulator has taken its fault.
    use std::io::BufRead;
    let mut lines = std::io::BufReader::new(sim.stdout.take().unwrap()).lines();
    assert!(
        lines
            .by_ref()
            .take(10)
            .any(|l| l.unwrap().contains("protective stop"))
    );
    let dir = std::env::temp_dir().join(format!("dlo-servo-pstop-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let cfg = dir.join("ur5e.toml");
    std::fs::write(
        &cfg,
        dlo_config::UR5E_PROFILE.replacen("port_offset = 0", "port_offset = 1700", 1),
    )
    .unwrap();
    let out = dlo_servo()
        .args(["run", "--scripted", "--robot-ip", "127.0.0.1", "--config"])
        .arg(&cfg)
        .output()
        .unwrap();
    let _ = sim.kill();
    let _ = sim.wait();
    std::fs::remove_dir_all(&dir).ok();
    assert_eq!(out.status.code(), Some(2));
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        stderr.contains("PROTECTIVE_STOP") && stderr.contains("Nothing moved"),
        "{stderr}"
    );
}

#[test]
fn a_fault_injected_mid_run_stops_the_whole_loop_with_exit_1_and_names_it() {
    let cfg = tiny_sim_config("fault", 1720);
    let rrd = cfg.with_file_name("fault.rrd");
    let out = dlo_servo()
        .args([
            "run",
            "--duration",
            "8",
            "--inject",
            "protective-stop@2",
            "--config",
        ])
        .arg(&cfg)
        .arg("--record")
        .arg(&rrd)
        .env("RUST_LOG", "warn")
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert_eq!(out.status.code(), Some(1), "{stdout}");
    assert_eq!(
        summary_field(&stdout, "faults"),
        Some("robot in protective stop"),
        "{stdout}"
    );
    assert!(
        summary_field(&stdout, "servo state").is_some_and(|s| s.starts_with("Faulted")),
        "{stdout}"
    );
    // It stopped on the fault, not at --duration.
    let ticks: u64 = stdout
        .lines()
        .find_map(|l| l.trim_start().strip_prefix("ticks"))
        .and_then(|s| s.split_whitespace().next())
        .and_then(|s| s.parse().ok())
        .expect("ticks in the summary");
    assert!(ticks < 3500, "{ticks} ticks: stopped well before 8 s");
    // The recording was flushed on the fault, and names it.
    let out = dlo_servo()
        .args(["inspect", "--no-pca-out"])
        .arg(&rrd)
        .output()
        .unwrap();
    let table = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{table}");
    assert!(
        table.contains("FAULT") && table.contains("protective stop"),
        "{table}"
    );
    std::fs::remove_dir_all(cfg.parent().unwrap()).ok();
}

#[test]
fn inspect_refuses_a_missing_or_foreign_file_by_name() {
    let out = dlo_servo()
        .args(["inspect", "/nonexistent/run.rrd"])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("/nonexistent/run.rrd"), "{stderr}");
    let junk = std::env::temp_dir().join(format!("dlo-inspect-junk-{}.rrd", std::process::id()));
    std::fs::write(&junk, "# a TOML file, not a recording\n").unwrap();
    let out = dlo_servo().arg("inspect").arg(&junk).output().unwrap();
    std::fs::remove_file(&junk).ok();
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("dlo-inspect-junk"));
}

#[test]
fn json_status_prints_one_parsable_object_per_second() {
    let cfg = tiny_sim_config("json", 1730);
    let out = dlo_servo()
        .args([
            "run",
            "--duration",
            "3.5",
            "--no-record",
            "--json-status",
            "--config",
        ])
        .arg(&cfg)
        .env("RUST_LOG", "warn")
        .output()
        .unwrap();
    assert!(out.status.success());
    let stdout = String::from_utf8_lossy(&out.stdout);
    let objects: Vec<serde_json::Value> = stdout
        .lines()
        .filter(|l| l.starts_with('{'))
        .map(|l| serde_json::from_str(l).expect("valid JSON"))
        .collect();
    assert!(objects.len() >= 2, "{stdout}");
    let last = objects.last().unwrap();
    assert_eq!(last["state"], "Tracking", "{last}");
    assert!(last["period_p99_us"].as_f64().unwrap() >= 1900.0, "{last}");
    assert!(last["chunk_latency_ms"].as_f64().unwrap() > 0.0, "{last}");
    assert!(last["chunks_sent"].as_u64().unwrap() >= 2, "{last}");
    assert_eq!(last["faults"], 0);
}

/// A real UR5e run observes through `[cameras]`: a camera that is not there is refused, by
/// name and device, before the robot is contacted (nothing listens on 127.0.0.9: the refusal
/// must be the camera's, not the connection's); so is a configuration without cameras.
#[test]
fn a_real_robot_run_refuses_missing_cameras_before_contacting_the_robot() {
    let dir = std::env::temp_dir().join(format!("dlo-servo-cams-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let profile = dlo_config::UR5E_PROFILE.replacen(
        "synthetic_size = \"paper\"",
        "synthetic_size = \"tiny\"",
        1,
    );
    let run = |name: &str, text: &str| {
        let cfg = dir.join(name);
        std::fs::write(&cfg, text).unwrap();
        let out = dlo_servo()
            .args(["run", "--robot-ip", "127.0.0.9", "--no-record", "--config"])
            .arg(&cfg)
            .output()
            .unwrap();
        (
            out.status.code(),
            String::from_utf8_lossy(&out.stderr).into_owned(),
        )
    };

    let missing = profile.replacen("/dev/video4", "/dev/dlo-servo-test-no-camera", 1);
    let (code, stderr) = run("missing.toml", &missing);
    assert_eq!(code, Some(2), "{stderr}");
    if cfg!(feature = "v4l2") {
        assert!(
            stderr.contains("camera front (/dev/dlo-servo-test-no-camera)")
                && stderr.contains("cameras.front.device")
                && stderr.contains("Nothing moved"),
            "{stderr}"
        );
    } else {
        assert!(
            stderr.contains("--features v4l2") && stderr.contains("Nothing moved"),
            "a build without capture says how to get it: {stderr}"
        );
    }
    assert!(!stderr.contains("cannot reach the robot"), "{stderr}");

    // Over the UR5e base an empty [cameras] table removes the profile's cameras.
    let without = profile
        .split("\n[cameras.front]")
        .next()
        .unwrap()
        .to_string()
        + "\n[cameras]\n";
    let (code, stderr) = run("without.toml", &without);
    assert_eq!(code, Some(2), "{stderr}");
    assert!(
        stderr.contains("[cameras] is empty") && stderr.contains("--scripted"),
        "{stderr}"
    );
    std::fs::remove_dir_all(&dir).ok();
}

/// Every number an operator types is checked before anything starts: a bad one is exit 2 with
/// the argument named, never a panic after the servo is armed.
#[test]
fn bad_numbers_on_the_command_line_are_refused_naming_the_argument() {
    let cases: &[(&[&str], &str)] = &[
        (&["run", "--duration", "nan"], "--duration"),
        (&["run", "--duration", "1e30"], "--duration"),
        (&["run", "--duration", "-1"], "--duration"),
        (&["run", "--duration", "0"], "--duration"),
        (&["run", "--inject", "freeze@inf"], "--inject"),
        (&["run", "--inject", "slow-network=1e9@1"], "--inject"),
        (&["sim-robot", "--duration", "inf"], "--duration"),
        (&["sim-robot", "--fifo-priority", "120"], "--fifo-priority"),
        (&["sim-robot", "--port-offset", "9000"], "--port-offset"),
        (&["sim-robot", "--cpu", "99999"], "--cpu"),
        (&["sim-robot", "--spin-us", "5000"], "--spin-us"),
        (
            &["sim-robot", "--inject", "delay-outputs=999999@1"],
            "--inject",
        ),
        (
            &["sim-robot", "--inject", "drop-outputs=99999999999@1"],
            "--inject",
        ),
        (&["bench", "servo", "--seconds", "nan"], "--seconds"),
        (&["bench", "servo", "--cpu", "99999"], "--cpu"),
        (&["bench", "policy", "--runs", "0"], "--runs"),
        (&["bench", "policy", "--threads", "0"], "--threads"),
        (&["bench", "policy", "--pause-ms", "1e9"], "--pause-ms"),
        (&["inspect", "--window-s", "nan", "x.rrd"], "--window-s"),
        (&["inspect", "--still-below", "2", "x.rrd"], "--still-below"),
        (&["faults", "--seed", "-1"], "--seed"),
    ];
    for (args, named) in cases {
        let out = dlo_servo().args(*args).output().unwrap();
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{args:?}: {stderr}");
        assert!(stderr.contains(named), "{args:?} names {named}: {stderr}");
        assert!(!stderr.contains("panicked"), "{args:?}: {stderr}");
        assert!(out.stdout.is_empty(), "{args:?}: nothing ran");
    }
}

/// An override file sets only what it changes over the sim profile; here a Specialist
/// checkpoint (no material and no task input), which starts without an estimator or a forced
/// material.
#[test]
fn an_override_file_with_a_specialist_checkpoint_runs_without_an_estimator() {
    let dir = std::env::temp_dir().join(format!("dlo-servo-cli-override-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("specialist.toml");
    let checkpoint = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/ml_worker/tests/fixtures/lerobot"
    );
    std::fs::write(
        &path,
        format!("[robot]\nport_offset = 1750\n\n[worker]\ncheckpoint = \"{checkpoint}\"\n"),
    )
    .unwrap();
    let out = dlo_servo()
        .args(["run", "--duration", "2", "--no-record", "--config"])
        .arg(&path)
        .env("RUST_LOG", "info")
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert_ne!(out.status.code(), Some(2), "started: {stderr}");
    assert!(
        stderr.contains("specialist.toml over built-in profile config/sim.toml")
            && stderr.contains("policy input `observation.state` (7) = joints 6 + gripper 1")
            && stderr.contains("no task input"),
        "{stderr}"
    );
    assert!(stdout.contains("dlo-servo run summary"), "{stdout}");
    // Refused before anything starts, exit 2: what it says on stderr.
    let refused = |text: &str| -> String {
        std::fs::write(&path, text).unwrap();
        let out = dlo_servo()
            .args(["run", "--duration", "1", "--config"])
            .arg(&path)
            .output()
            .unwrap();
        let stderr = String::from_utf8_lossy(&out.stderr).into_owned();
        assert_eq!(out.status.code(), Some(2), "{stderr}");
        stderr
    };
    // A CPU this machine lacks.
    let stderr = refused("[rt]\ncpu = 99999\n");
    assert!(
        stderr.contains("rt.cpu: CPU 99999 does not exist"),
        "{stderr}"
    );
    // An invalid merged value, with the file and the key named.
    let stderr = refused("[servo]\nmax_chunk_age_s = -1\n");
    assert!(
        stderr.contains("specialist.toml over built-in profile config/sim.toml")
            && stderr.contains("servo.max_chunk_age_s = -1 s"),
        "{stderr}"
    );
    std::fs::remove_dir_all(&dir).ok();
}

/// A run in which no chunk reached the servo in time is not a clean run: the summary says
/// why and the exit code is 3. No worker computes a chunk within 0.1 ms, so every chunk is
/// refused as too old whatever the machine.
#[test]
fn a_run_whose_policy_never_kept_up_says_so_and_exits_3() {
    let cfg = tiny_sim_config("starved", 1760);
    let text = std::fs::read_to_string(&cfg).unwrap().replacen(
        "max_chunk_age_s = 0.8",
        "max_chunk_age_s = 0.0001",
        1,
    );
    std::fs::write(&cfg, text).unwrap();
    let out = dlo_servo()
        .args(["run", "--duration", "2", "--no-record", "--config"])
        .arg(&cfg)
        .env("RUST_LOG", "error")
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert_eq!(out.status.code(), Some(3), "{stdout}");
    let policy = stdout
        .lines()
        .find(|l| l.trim_start().starts_with("policy "))
        .expect("policy line");
    assert!(
        policy.contains("NEVER KEPT UP")
            && policy.contains("refused as older than servo.max_chunk_age_s = 0 ms")
            && policy.contains("too slow"),
        "{policy}"
    );
    assert_eq!(summary_field(&stdout, "faults"), Some("none"), "{stdout}");
}

#[test]
fn a_run_with_a_dlo_on_the_table_reports_the_world_and_its_outcome() {
    let cfg = tiny_sim_config("world", 1770);
    let rrd = cfg.with_file_name("world.rrd");
    let out = dlo_servo()
        .args([
            "run",
            "--scripted",
            "--duration",
            "3",
            "--task",
            "SV",
            "--ground-truth",
            "thin_acrylic",
            "--quiet",
            "--config",
        ])
        .arg(&cfg)
        .arg("--record")
        .arg(&rrd)
        .env("RUST_LOG", "warn")
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{stdout}");
    assert_eq!(summary_field(&stdout, "faults"), Some("none"), "{stdout}");
    let world = summary_field(&stdout, "DLO world").expect("the world's line");
    assert!(
        world.starts_with("thin_acrylic on the SV board: "),
        "{world}"
    );
    // The scripted wave opens the fingers within its first second: the DLO is released, and
    // judged once it has settled (whatever the verdict: the wave lays nothing).
    assert!(
        stdout.contains("controller log   DLO released at t = "),
        "{stdout}"
    );
    // The recording holds the world: `inspect` reads its release and verdict back.
    let out = dlo_servo()
        .arg("inspect")
        .arg(&rrd)
        .arg("--no-pca-out")
        .output()
        .unwrap();
    let report = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{report}");
    assert!(
        report.contains("DLO world        t = ") && report.contains(" released: "),
        "{report}"
    );
    assert!(report.contains(" judged: "), "{report}");
}

#[test]
fn the_expert_runs_a_trial_through_the_servo_and_reports_it_as_json() {
    let out = dlo_servo()
        .args([
            "expert",
            "--task",
            "C",
            "--material",
            "cotton",
            "--trials",
            "1",
            "--seed",
            "3",
            "--json",
        ])
        .env("RUST_LOG", "warn")
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{stdout}");
    let lines: Vec<&str> = stdout.lines().collect();
    assert_eq!(lines.len(), 1, "{stdout}");
    let v: serde_json::Value = serde_json::from_str(lines[0]).expect("one JSON object");
    assert_eq!(v["task"], "C");
    assert_eq!(v["material"], "cotton");
    assert_eq!(v["tuned_for"], "cotton");
    assert_eq!(v["seed"], 3);
    // The machinery, not the outcome: it ran to a verdict through the servo.
    assert_eq!(v["finished"], true, "{v}");
    assert!(v["inside_fraction"].is_number(), "{v}");
    assert_eq!(v["chunks_refused"], 0, "{v}");
    assert!(v["fault"].is_null(), "{v}");
    assert!(v["sim_time_s"].as_f64().unwrap() > 5.0);
}

#[test]
fn the_expert_refuses_a_bad_argument_before_running() {
    let out = dlo_servo()
        .args(["expert", "--material", "steel", "--trials", "1"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("steel"), "{stderr}");
    let out = dlo_servo()
        .args(["expert", "--vary", "0.9", "--trials", "1"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("outside 0 to 0.5"), "{stderr}");
}

#[test]
fn sim_robot_puts_a_dlo_world_on_the_table_when_asked() {
    let out = dlo_servo()
        .args([
            "sim-robot",
            "--task",
            "SH",
            "--material",
            "silicone",
            "--seed",
            "2",
            "--duration",
            "0.3",
            "--port-offset",
            "1790",
        ])
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{stdout}");
    assert!(
        stdout.contains("DLO world: silicone on the SH board (seed 2)"),
        "{stdout}"
    );
    assert!(stdout.contains("controller: DLO world: silicone on the SH board, seed 2"));
    // A task without a material is refused before anything starts.
    let out = dlo_servo()
        .args(["sim-robot", "--task", "C", "--duration", "0.1"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("--material"));
}

#[test]
fn collect_writes_a_dataset_that_info_and_check_read() {
    // PNG images, and LeRobot's video storage (H.264 through ffmpeg): the same checks pass.
    for format in ["lerobot", "lerobot-video"] {
        collect_info_check_view(format);
    }
}

fn collect_info_check_view(format: &str) {
    let dir = std::env::temp_dir().join(format!("dlo_collect_cli_{format}_{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    // A short episode (cut at 2 s, so kept only as failed) at a small size keeps the debug
    // build quick; the machinery is the same as a full collection's.
    let out = dlo_servo()
        .args([
            "collect",
            "--task",
            "SH",
            "--material",
            "thin_acrylic",
            "--episodes",
            "1",
            "--fps",
            "10",
            "--image-size",
            "64x48",
            "--time-limit",
            "2",
            "--keep-failed",
            "--format",
            format,
            "--out",
        ])
        .arg(&dir)
        .env("RUST_LOG", "warn")
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(
        stdout.contains("1 episodes, 20 frames (10 fps)"),
        "{stdout}"
    );

    let stdout = assert_dataset_checks(&dir);
    assert!(
        stdout.contains("40 images checked: every invariant holds"),
        "{format}: {stdout}"
    );
    // The simulated controller's `actual_TCP_force`, frame by frame: the DLO held throughout
    // (cut at 2 s, before any release) weighs on the fingers.
    let ep = dlo_datasets::lerobot::read_episode(&dir, 0).unwrap();
    let wrench = ep.wrench.expect("eef_wrench recorded");
    assert_eq!(wrench.len(), 20);
    assert!(
        wrench
            .iter()
            .all(|w| w.iter().all(|x| x.is_finite()) && w[..3].iter().any(|f| *f != 0.0)),
        "{format}: a held DLO's force on the tool in every frame: {wrench:?}"
    );
    if format == "lerobot-video" {
        let video = dir.join("videos/observation.images.front/chunk-000/file-000.mp4");
        let info = dlo_datasets::video::probe(&video).unwrap();
        assert_eq!(
            (info.width, info.height, info.timestamps.len()),
            (64, 48, 20)
        );
    }

    let out = dlo_servo()
        .args(["dataset", "info"])
        .arg(&dir)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{stdout}");
    assert!(
        stdout.contains("1 episodes, 20 frames at 10 fps"),
        "{stdout}"
    );
    assert!(stdout.contains("SH    thin_acrylic"), "{stdout}");
    assert!(stdout.contains("0/1"), "{stdout}");
    assert!(
        stdout.contains(
            "1 episodes: simulated, parameters varied by up to 0 %, self-contact off, plastic set off"
        ),
        "{format}: {stdout}"
    );

    // The episode into a recording; an episode the dataset does not have is refused by name.
    let rrd = dir.with_extension("rrd");
    let out = dlo_servo()
        .args(["dataset", "view", "--episode", "0", "--out"])
        .arg(&rrd)
        .arg(&dir)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{stdout}");
    assert!(stdout.contains("20 frames to"), "{stdout}");
    assert!(std::fs::metadata(&rrd).unwrap().len() > 0);
    std::fs::remove_file(&rrd).unwrap();
    let out = dlo_servo()
        .args(["dataset", "view", "--episode", "5"])
        .arg(&dir)
        .output()
        .unwrap();
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("no episode 5"), "{stderr}");

    // The directory now holds a dataset: a second collection into it is refused by name.
    let out = dlo_servo()
        .args(["collect", "--task", "C", "--material", "cotton", "--out"])
        .arg(&dir)
        .output()
        .unwrap();
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        stderr.contains("already exists and is not empty"),
        "{stderr}"
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn collect_refuses_what_it_cannot_do_before_running() {
    // A real UR5e's profile with its address given.
    let real_robot =
        std::env::temp_dir().join(format!("dlo_collect_ur5e_{}.toml", std::process::id()));
    let profile = std::fs::read_to_string("config/ur5e.toml").unwrap();
    std::fs::write(
        &real_robot,
        profile.replacen("host = \"\"", "host = \"192.0.2.1\"", 1),
    )
    .unwrap();
    let dir = std::env::temp_dir().join(format!("dlo_collect_refused_{}", std::process::id()));
    for (args, says) in [
        (
            vec!["--fps", "7"],
            "does not divide the controller's 500 Hz",
        ),
        (vec!["--image-size", "320"], "is not WIDTHxHEIGHT"),
        (
            vec!["--source", "spacemouse"],
            "give the device (--spacemouse-device PATH",
        ),
        (
            vec!["--source", "teacher"],
            "the sources are `expert`, `spacemouse`",
        ),
        (vec!["--source", "policy:/no/such.ckpt"], "/no/such.ckpt"),
        (
            vec!["--config", real_robot.to_str().unwrap()],
            "is a real UR5e)",
        ),
        (
            vec![
                "--config",
                real_robot.to_str().unwrap(),
                "--clock",
                "lockstep",
            ],
            "runs on its own clock (--clock real)",
        ),
        (
            vec!["--format", "rmb-compact", "--image-size", "33x24"],
            if cfg!(feature = "rmb") {
                "33×24 image cannot be H.264 4:2:0 video"
            } else {
                "build with `--features rmb`"
            },
        ),
        (
            vec!["--depth"],
            "depth images go into RoboManipBaselines' formats only",
        ),
        (
            vec!["--depth", "--format", "rmb", "--clock", "real"],
            if cfg!(feature = "rmb") {
                "--depth on the real clock"
            } else {
                "build with `--features rmb`"
            },
        ),
        (
            vec![
                "--depth",
                "--format",
                "rmb",
                "--config",
                real_robot.to_str().unwrap(),
            ],
            if cfg!(feature = "rmb") {
                "V4L2 RGB streams, which give no depth"
            } else {
                "build with `--features rmb`"
            },
        ),
    ] {
        let out = dlo_servo()
            .args(["collect", "--task", "C", "--material", "cotton", "--out"])
            .arg(&dir)
            .args(&args)
            .output()
            .unwrap();
        assert!(!out.status.success(), "{args:?}");
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(stderr.contains(says), "{args:?}: {stderr}");
        assert!(!dir.exists(), "{args:?}: nothing is written");
    }
    std::fs::remove_file(&real_robot).unwrap();
}

#[test]
fn collect_writes_rmb_episodes_in_a_build_with_the_rmb_feature_and_refuses_them_in_one_without() {
    for format in ["rmb", "rmb-compact"] {
        let dir = std::env::temp_dir().join(format!("dlo_collect_{format}_{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let out = dlo_servo()
            .args([
                "collect",
                "--task",
                "C",
                "--material",
                "cotton",
                "--episodes",
                "1",
                "--fps",
                "25",
                "--image-size",
                "32x24",
                "--time-limit",
                "1",
                "--keep-failed",
                "--depth",
                "--format",
                format,
                "--out",
            ])
            .arg(&dir)
            .env("RUST_LOG", "warn")
            .output()
            .unwrap();
        let stdout = String::from_utf8_lossy(&out.stdout);
        let stderr = String::from_utf8_lossy(&out.stderr);
        if cfg!(feature = "rmb") {
            assert!(out.status.success(), "{format}: {stdout}\n{stderr}");
            assert!(
                stdout.contains("1 episodes, 25 frames (25 fps)"),
                "{stdout}"
            );
            let names = |d: &std::path::Path| -> Vec<String> {
                let mut v: Vec<String> = std::fs::read_dir(d)
                    .unwrap()
                    .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
                    .collect();
                v.sort();
                v
            };
            if format == "rmb" {
                assert_eq!(names(&dir), ["DloServoSimUR5eCable_000_C_cotton.hdf5"]);
            } else {
                // RMB's directory layout: the main file and one video per camera, each video
                // with one frame per frame of the episode, at the collection's rate.
                let episode = dir.join("DloServoSimUR5eCable_000_C_cotton.rmb");
                assert_eq!(names(&dir), ["DloServoSimUR5eCable_000_C_cotton.rmb"]);
                assert_eq!(
                    names(&episode),
                    [
                        "front_depth_image.rmb.mp4",
                        "front_rgb_image.rmb.mp4",
                        "hand_depth_image.rmb.mp4",
                        "hand_rgb_image.rmb.mp4",
                        "main.rmb.hdf5"
                    ]
                );
                for cam in ["front", "hand"] {
                    let video = episode.join(format!("{cam}_rgb_image.rmb.mp4"));
                    let info = dlo_datasets::video::probe(&video).unwrap();
                    assert_eq!((info.width, info.height), (32, 24), "{cam}");
                    assert_eq!(info.timestamps.len(), 25, "{cam}");
                    assert!((info.fps - 25.0).abs() < 1e-9, "{cam}: {}", info.fps);
                }
            }
            // `dataset info` and `dataset check` read RMB's layouts too.
            let info = dlo_servo_ok(&[
                std::ffi::OsStr::new("dataset"),
                "info".as_ref(),
                dir.as_os_str(),
            ]);
            assert!(
                info.contains("RoboManipBaselines episodes, 1 episodes, 25 frames at 25 fps"),
                "{format}: {info}"
            );
            assert!(
                info.contains("1 episodes with depth images"),
                "{format}: {info}"
            );
            let check = dlo_servo_ok(&[
                std::ffi::OsStr::new("dataset"),
                "check".as_ref(),
                dir.as_os_str(),
            ]);
            assert!(
                check.contains("50 images and 50 depth images checked: every invariant holds"),
                "{format}: {check}"
            );
            // Each camera's depth: the scene's z-depths at the dataset's size, with the
            // camera's field of view; the front camera sees the board 0.9–1.5 m away, the
            // wrist camera the DLO and the board within a metre.
            #[cfg(feature = "rmb")]
            {
                let ep = dlo_datasets::rmb_check::read_episode(&dir, 0).unwrap();
                assert_eq!(ep.depth.len(), 2, "{format}");
                for (cam, d) in &ep.depth {
                    assert_eq!((d.width, d.height, d.frames.len()), (32, 24, 25), "{cam}");
                    let fovy = d.fovy_degrees.unwrap();
                    assert!(fovy > 40.0 && fovy < 60.0, "{cam}: {fovy}");
                    let hit: Vec<f32> = d.frames[0].iter().copied().filter(|&z| z > 0.0).collect();
                    assert!(
                        hit.len() > 32 * 24 / 2,
                        "{cam}: {} of 768 pixels hit",
                        hit.len()
                    );
                    let far = hit.iter().copied().fold(0.0f32, f32::max);
                    assert!(far < 3.0, "{format} {cam}: {far} m");
                }
            }
            let rrd = dir.with_extension("rrd");
            let view = dlo_servo_ok(&[
                std::ffi::OsStr::new("dataset"),
                "view".as_ref(),
                "--out".as_ref(),
                rrd.as_os_str(),
                dir.as_os_str(),
            ]);
            assert!(view.contains("25 frames to"), "{format}: {view}");
            assert!(std::fs::metadata(&rrd).unwrap().len() > 0);
            std::fs::remove_file(&rrd).unwrap();
            std::fs::remove_dir_all(&dir).unwrap();
        } else {
            assert!(!out.status.success());
            assert!(stderr.contains("build with `--features rmb`"), "{stderr}");
            assert!(!dir.exists());
        }
    }
}

#[test]
fn a_collection_killed_mid_episode_leaves_every_completed_episode_readable() {
    use std::io::{BufRead, BufReader};
    let dir = std::env::temp_dir().join(format!("dlo_collect_killed_{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let mut child = dlo_servo()
        .args([
            "collect",
            "--task",
            "C",
            "--material",
            "cotton",
            "--episodes",
            "20",
            "--fps",
            "10",
            "--image-size",
            "64x48",
            "--time-limit",
            "3",
            "--keep-failed",
            "--out",
        ])
        .arg(&dir)
        .env("RUST_LOG", "warn")
        .stdout(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    // Killed (SIGKILL: no clean-up of any kind) once the second episode is committed, while the
    // third is being taken.
    let stdout = child.stdout.take().unwrap();
    let mut lines = BufReader::new(stdout).lines();
    let mut committed = 0;
    while committed < 2 {
        let line = lines.next().expect("collect ended early").unwrap();
        committed += usize::from(line.contains(" episode "));
    }
    child.kill().unwrap();
    child.wait().unwrap();

    assert_dataset_checks(&dir);
    let info = std::fs::read_to_string(dir.join("meta/info.json")).unwrap();
    let info: serde_json::Value = serde_json::from_str(&info).unwrap();
    assert!(info["total_episodes"].as_u64().unwrap() >= 2, "{info}");
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn a_collection_is_the_same_whatever_the_number_of_jobs() {
    let base = std::env::temp_dir().join(format!("dlo_collect_jobs_{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&base);
    for jobs in ["1", "3"] {
        let out = dlo_servo()
            .args([
                "collect",
                "--task",
                "SV",
                "--material",
                "cotton",
                "--episodes",
                "4",
                "--fps",
                "10",
                "--image-size",
                "32x24",
                "--time-limit",
                "1.5",
                "--keep-failed",
                "--jobs",
                jobs,
                "--out",
            ])
            .arg(base.join(jobs))
            .env("RUST_LOG", "warn")
            .output()
            .unwrap();
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
    }
    for file in [
        "meta/info.json",
        "meta/stats.json",
        "data/chunk-000/file-000.parquet",
        "data/chunk-000/file-003.parquet",
        "meta/episodes/chunk-000/file-002.parquet",
    ] {
        let a = std::fs::read(base.join("1").join(file)).unwrap();
        let b = std::fs::read(base.join("3").join(file)).unwrap();
        assert!(a == b, "{file} differs between 1 and 3 jobs");
    }
    std::fs::remove_dir_all(&base).unwrap();
}

#[test]
fn spacemouse_replays_a_recorded_event_stream_through_the_decoder_and_the_mapping() {
    // Full deflection on the cap's first axis, button 0 held: one report.
    let ev = |usec: i64, kind: u16, code: u16, value: i32| {
        input_event(2.0 + usec as f64 * 1e-6, kind, code, value)
    };
    let mut stream = ev(0, 2, 0, 350);
    stream.extend(ev(0, 1, 0x100, 1));
    stream.extend(ev(0, 0, 0, 0));
    let path = std::env::temp_dir().join(format!("dlo_spacemouse_{}.bin", std::process::id()));
    std::fs::write(&path, &stream).unwrap();
    let out = dlo_servo()
        .args(["spacemouse", "--replay"])
        .arg(&path)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{stdout}");
    assert!(stdout.contains("buttons 0b01"), "{stdout}");
    // The default mapping: the device's x is the base's −y, at 0.1 m/s full scale.
    assert!(stdout.contains("v [+0.000 -0.100 +0.000] m/s"), "{stdout}");
    assert!(stdout.contains("end of the stream: 1 reports"), "{stdout}");
    std::fs::remove_file(&path).unwrap();
    let out = dlo_servo()
        .args(["spacemouse", "--device", "/dev/input/no-such-device"])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("input` group"));
}

/// One Linux `struct input_event` (64-bit): seconds, microseconds, type, code, value.
fn input_event(t: f64, kind: u16, code: u16, value: i32) -> Vec<u8> {
    let sec = t.floor();
    let mut b = Vec::with_capacity(24);
    b.extend_from_slice(&(sec as i64).to_le_bytes());
    b.extend_from_slice(&(((t - sec) * 1e6).round() as i64).to_le_bytes());
    b.extend_from_slice(&kind.to_le_bytes());
    b.extend_from_slice(&code.to_le_bytes());
    b.extend_from_slice(&value.to_le_bytes());
    b
}

#[test]
fn collect_replays_a_recorded_spacemouse_session_through_the_servo_into_a_dataset() {
    replay_a_spacemouse_session(None);
}

#[test]
fn collect_replays_a_spacemouse_session_on_the_real_clock_through_rtde_into_a_dataset() {
    // The teleoperation thread as `run`'s chunk source, the stream replayed on the wall clock.
    replay_a_spacemouse_session(Some(1850));
}

/// A recorded session replayed into a dataset: in lock-step (`real_clock` None) or on the real
/// clock against the simulated UR5e at that port offset.
fn replay_a_spacemouse_session(real_clock: Option<u16>) {
    // Reports every 20 ms: the cap lifted (device z) for 0.5 s, the gripper button pressed at
    // 1.0 s (the fingers open, the DLO is released), the end button at 1.5 s.
    let mut stream = Vec::new();
    for k in 0..100 {
        let t = 50.0 + 0.02 * k as f64;
        let rel = 0.02 * k as f64;
        let lift = if (0.2..0.7).contains(&rel) { -350 } else { 0 };
        stream.extend(input_event(t, 2, 2, lift));
        stream.extend(input_event(
            t,
            1,
            0x100,
            i32::from((1.0..1.1).contains(&rel)),
        ));
        stream.extend(input_event(t, 1, 0x101, i32::from(rel >= 1.5)));
        stream.extend(input_event(t, 0, 0, 0));
    }
    let base = std::env::temp_dir().join(format!(
        "dlo_collect_teleop_{}_{}",
        real_clock.unwrap_or(0),
        std::process::id()
    ));
    let _ = std::fs::remove_dir_all(&base);
    std::fs::create_dir_all(&base).unwrap();
    let file = base.join("session.bin");
    std::fs::write(&file, &stream).unwrap();
    let dir = base.join("data");
    let mut clock: Vec<std::ffi::OsString> = vec![];
    if let Some(offset) = real_clock {
        clock.push("--clock".into());
        clock.push("real".into());
        clock.push("--max-image-lag".into());
        clock.push("5000".into());
        clock.push("--config".into());
        clock.push(tiny_sim_config(&format!("teleop-real-{offset}"), offset).into());
    }
    // One episode of the recorded session `file` into the dataset `out`.
    let replay = |file: &std::path::Path, out: &std::path::Path| {
        dlo_servo()
            .arg("collect")
            .args(&clock)
            .args([
                "--task",
                "C",
                "--material",
                "cotton",
                "--source",
                "spacemouse",
                "--episodes",
                "1",
                "--fps",
                "10",
                "--image-size",
                "32x24",
                "--time-limit",
                "8",
                "--keep-failed",
                "--spacemouse-replay",
            ])
            .arg(file)
            .arg("--out")
            .arg(out)
            .env("RUST_LOG", "warn")
            .output()
            .unwrap()
    };
    let out = replay(&file, &dir);
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(stdout.contains("1 episodes"), "{stdout}");
    assert_dataset_checks(&dir);
    // The episode is the operator's: its source, and the gripper opened by the button in its
    // actions (closed on the DLO at the start).
    let ep = dlo_datasets::lerobot::read_episode(&dir, 0).unwrap();
    assert_eq!(ep.row.source.as_deref(), Some("spacemouse"));
    let gripper: Vec<f32> = ep.action.iter().map(|a| a[6]).collect();
    assert_eq!(gripper[0], 1.0, "{gripper:?}");
    assert_eq!(*gripper.last().unwrap(), 0.0, "{gripper:?}");
    // It starts to open with the button at 1.0 s (frame 10 at 10 fps), at the servo's gripper
    // rate limit; on the real clock the stream's time starts with the teleoperation thread, a
    // little before the servo arms and the frames begin.
    let opening = gripper.iter().position(|g| *g < 1.0).unwrap();
    let when = if real_clock.is_some() {
        8..=13
    } else {
        10..=12
    };
    assert!(
        when.contains(&opening),
        "opening from frame {opening}: {gripper:?}"
    );
    // The cap lifted the TCP: the commanded joints moved before the release.
    let moved = joints_apart(&ep.action[opening], &ep.action[0]);
    assert!(moved > 1e-3, "{moved} rad");
    if real_clock.is_some() {
        // The device lost mid-lift (the stream cut at 0.5 s, no end button): the teleoperation
        // thread ends, the supervisor stops the servo under control, and the episode's last
        // frames show the arm at rest.
        let cut = base.join("cut.bin");
        std::fs::write(&cut, &stream[..25 * 4 * 24]).unwrap();
        let lost = base.join("lost");
        let out = replay(&cut, &lost);
        let stdout = String::from_utf8_lossy(&out.stdout);
        assert!(out.status.success(), "{stdout}");
        assert!(stdout.contains("the arm was stopped"), "{stdout}");
        let ep = dlo_datasets::lerobot::read_episode(&lost, 0).unwrap();
        assert_eq!(ep.row.success, Some(false));
        let n = ep.action.len();
        assert!(n >= 5, "{n} frames");
        let still = joints_apart(&ep.state[n - 1], &ep.state[n - 2]);
        assert!(
            still < 1e-4,
            "the arm still moves {still} rad per frame at the end"
        );
    }
    std::fs::remove_dir_all(&base).unwrap();
    if let Some(offset) = real_clock {
        let config = tiny_sim_config(&format!("teleop-real-{offset}"), offset);
        std::fs::remove_dir_all(config.parent().unwrap()).unwrap();
    }
}

#[test]
fn collect_records_a_policys_rollout_through_the_worker_and_the_servo() {
    let config = tiny_sim_config("rollout", 0);
    let dir = config.parent().unwrap().join("data");
    let _ = std::fs::remove_dir_all(&dir);
    let cell = [
        "--task",
        "SV",
        "--material",
        "silicone",
        "--time-limit",
        "3",
    ];
    let out = collect_random_policy(&config, &dir, &cell);
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let ep = dlo_datasets::lerobot::read_episode(&dir, 0).unwrap();
    assert_eq!(ep.row.source.as_deref(), Some("policy:random"));
    assert_eq!(ep.action.len(), 30);
    // The worker's chunks moved the arm: the commanded joints leave the start pose.
    let moved = farthest_from_first(&ep.action);
    assert!(
        moved > 1e-3,
        "the commanded joints never left the start ({moved} rad)"
    );
    assert_dataset_checks(&dir);
    std::fs::remove_dir_all(config.parent().unwrap()).unwrap();
}

#[test]
fn collect_on_the_real_clock_takes_a_rollout_through_rtde_and_the_worker_thread_into_a_dataset() {
    // `run`'s own loop: the simulated UR5e over RTDE on loopback on its own 500 Hz clock, the
    // worker on its thread, the frames taken from the servo's telemetry and the cameras
    // rendered by the collector thread, as on a real UR5e.
    let config = tiny_sim_config("collect-real", 1840);
    let dir = config.parent().unwrap().join("data");
    let _ = std::fs::remove_dir_all(&dir);
    // The tests share two cores: the image lag this machine reaches is measured in
    // BENCHMARKS.md, not held here.
    let cell = ["--clock", "real", "--task", "C", "--material", "cotton"];
    let lax = ["--time-limit", "4", "--max-image-lag", "5000"];
    let out = collect_random_policy(&config, &dir, &[&cell[..], &lax].concat());
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(
        stdout.contains("after their state"),
        "the image lag is reported: {stdout}"
    );
    let ep = dlo_datasets::lerobot::read_episode(&dir, 0).unwrap();
    assert_eq!(ep.row.source.as_deref(), Some("policy:random"));
    assert_eq!(ep.row.success, Some(false), "not laid in 4 s");
    // The tool's force/torque sensor over RTDE (`actual_TCP_force`) into every frame: at
    // arming the rope hangs from the closed fingers and pulls them down.
    let wrench = ep.wrench.as_ref().expect("eef_wrench recorded");
    assert_eq!(wrench.len(), ep.action.len());
    assert!(wrench.iter().flatten().all(|x| x.is_finite()));
    assert!(
        wrench[0][2] < 0.0,
        "cotton held at arming weighs on the gripper: {:?}",
        wrench[0]
    );
    // From arming to the stop at 4 s, the brake to a hold and the arm at rest, a row every
    // 100 ms.
    let n = ep.action.len();
    assert!((38..=55).contains(&n), "{n} frames");
    // The worker's chunks moved the arm, and the measured joints followed the command.
    let moved = farthest_from_first(&ep.action);
    assert!(
        moved > 1e-3,
        "the commanded joints never left the start ({moved} rad)"
    );
    let gap = ep
        .state
        .iter()
        .zip(&ep.action)
        .map(|(s, a)| joints_apart(s, a))
        .fold(0.0f32, f32::max);
    assert!(gap < 0.05, "measured and commanded joints {gap} rad apart");
    // The gripper held the DLO throughout: closed in the state as the fingers measure it.
    assert!(ep.state.iter().all(|s| s[6] > 0.9), "{:?}", ep.state[0]);
    assert_dataset_checks(&dir);
    // A bound on the image lag that no capture meets (1 ms: the render alone takes longer):
    // the episode is discarded, saying why, and the collection falls short (exit 3).
    let strict = config.parent().unwrap().join("strict");
    let strict_lag = [
        "--time-limit",
        "1",
        "--max-attempts",
        "1",
        "--max-image-lag",
        "1",
    ];
    let out = collect_random_policy(&config, &strict, &[&cell[..], &strict_lag].concat());
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert_eq!(
        out.status.code(),
        Some(3),
        "{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(
        stdout.contains("discarded (") && stdout.contains("after their state"),
        "{stdout}"
    );
    assert!(
        dlo_datasets::lerobot::read_episode(&strict, 0).is_err(),
        "nothing committed"
    );
    // The expert, which plans from the simulated world's own state, is refused on that clock
    // before anything runs.
    let out = dlo_servo()
        .args([
            "collect",
            "--clock",
            "real",
            "--task",
            "C",
            "--material",
            "cotton",
            "--source",
            "expert",
        ])
        .arg("--config")
        .arg(&config)
        .arg("--out")
        .arg(config.parent().unwrap().join("refused"))
        .output()
        .unwrap();
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("runs in lock-step only"), "{stderr}");
    assert!(!config.parent().unwrap().join("refused").exists());
    std::fs::remove_dir_all(config.parent().unwrap()).unwrap();
}

#[test]
fn a_live_spacemouse_drives_an_episode_in_real_time_and_unplugging_it_stops_the_arm() {
    use std::io::Write;
    // A named pipe stands in for the event device: the test writes reports into it in real
    // time, then closes it (the device unplugged).
    let base = std::env::temp_dir().join(format!("dlo_collect_live_{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&base);
    std::fs::create_dir_all(&base).unwrap();
    let fifo = base.join("event-mouse");
    let c = std::ffi::CString::new(fifo.to_str().unwrap()).unwrap();
    assert_eq!(unsafe { libc::mkfifo(c.as_ptr(), 0o600) }, 0, "mkfifo");
    let dir = base.join("data");
    let child = dlo_servo()
        .args([
            "collect",
            "--task",
            "C",
            "--material",
            "cotton",
            "--source",
            "spacemouse",
            "--episodes",
            "1",
            "--jobs",
            "1",
            "--fps",
            "10",
            "--image-size",
            "32x24",
            "--time-limit",
            "10",
            "--keep-failed",
            "--spacemouse-device",
        ])
        .arg(&fifo)
        .arg("--out")
        .arg(&dir)
        .env("RUST_LOG", "warn")
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let began = std::time::Instant::now();
    {
        // Opening for writing waits for collect to open the device.
        let mut device = std::fs::OpenOptions::new().write(true).open(&fifo).unwrap();
        for k in 0..50 {
            let t = 10.0 + 0.02 * k as f64;
            // The cap pushed along the device's y (the base's +x) for the first 0.6 s.
            let push = if k < 30 { 350 } else { 0 };
            let mut report = input_event(t, 2, 1, push);
            report.extend(input_event(t, 0, 0, 0));
            device.write_all(&report).unwrap();
            std::thread::sleep(std::time::Duration::from_millis(20));
        }
    } // closed: unplugged
    let out = child.wait_with_output().unwrap();
    let wall = began.elapsed().as_secs_f64();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(stdout.contains("closed; the arm was stopped"), "{stdout}");
    // Kept to the wall clock: the second of reports took at least that long to play.
    assert!(wall >= 1.0, "{wall} s");
    let ep = dlo_datasets::lerobot::read_episode(&dir, 0).unwrap();
    let moved = joints_apart(ep.state.last().unwrap(), &ep.state[0]);
    assert!(moved > 0.01, "the live pushes moved the arm ({moved} rad)");
    std::fs::remove_dir_all(&base).unwrap();
}

#[test]
fn a_policy_and_an_estimator_trained_from_collected_data_run_through_the_worker_and_the_servo() {
    let config = tiny_sim_config("train", 0);
    let root = config.parent().unwrap().to_path_buf();
    let data = root.join("data");
    let _ = std::fs::remove_dir_all(&data);
    let os = |s: &str| std::ffi::OsString::from(s);
    let p = |p: &std::path::Path| p.as_os_str().to_os_string();
    // Two short expert episodes in the simulated world.
    let args = [
        os("collect"),
        os("--task"),
        os("C"),
        os("--material"),
        os("cotton"),
        os("--episodes"),
        os("2"),
        os("--fps"),
        os("10"),
        os("--image-size"),
        os("32x24"),
        os("--time-limit"),
        os("3"),
        os("--keep-failed"),
        os("--out"),
        p(&data),
    ];
    dlo_servo_ok(&args.iter().map(|a| a.as_os_str()).collect::<Vec<_>>());
    // A tiny policy (failed episodes included: these short ones are cut before release).
    let policy_out = root.join("policy");
    let _ = std::fs::remove_dir_all(&policy_out);
    let args = [
        os("train"),
        os("policy"),
        os("--size"),
        os("tiny"),
        os("--epochs"),
        os("2"),
        os("--include-failed"),
        os("--data"),
        p(&data),
        os("--out"),
        p(&policy_out),
    ];
    let stdout = dlo_servo_ok(&args.iter().map(|a| a.as_os_str()).collect::<Vec<_>>());
    assert!(stdout.contains("checkpoint: "), "{stdout}");
    let ckpt = policy_out.join("checkpoints/last/pretrained_model");
    assert!(ckpt.join("config.json").exists());
    assert!(
        policy_out.join("train.rrd").exists(),
        "the curves are recorded"
    );
    // A tiny estimator.
    let est_out = root.join("estimator");
    let _ = std::fs::remove_dir_all(&est_out);
    let args = [
        os("train"),
        os("estimator"),
        os("--size"),
        os("tiny"),
        os("--epochs"),
        os("1"),
        os("--rerun"),
        os("none"),
        os("--data"),
        p(&data),
        os("--out"),
        p(&est_out),
    ];
    let stdout = dlo_servo_ok(&args.iter().map(|a| a.as_os_str()).collect::<Vec<_>>());
    assert!(stdout.contains("validation accuracy"), "{stdout}");
    let est = est_out.join("checkpoints/last");
    let args = [
        os("train"),
        os("eval-estimator"),
        os("--checkpoint"),
        p(&est),
        os("--data"),
        p(&data),
    ];
    let stdout = dlo_servo_ok(&args.iter().map(|a| a.as_os_str()).collect::<Vec<_>>());
    assert!(stdout.contains("per-sample accuracy"), "{stdout}");
    assert!(stdout.contains("true\\pred"), "{stdout}");
    // The policy's open-loop error on the same episodes: one row per cell and the totals.
    let args = [
        os("train"),
        os("eval-policy"),
        os("--checkpoint"),
        p(&policy_out.join("checkpoints/last")),
        os("--data"),
        p(&data),
        os("--json"),
    ];
    let stdout = dlo_servo_ok(&args.iter().map(|a| a.as_os_str()).collect::<Vec<_>>());
    let report: serde_json::Value = serde_json::from_str(&stdout).expect("JSON");
    assert_eq!(
        report["cells"].as_array().map(Vec::len),
        Some(1),
        "{stdout}"
    );
    assert_eq!(report["cells"][0]["material"], "cotton", "{stdout}");
    assert_eq!(report["all"]["hold_rms"].as_array().map(Vec::len), Some(7));
    assert!(report["all"]["windows"].as_u64().unwrap() > 0, "{stdout}");
    // `run` drives the simulated arm with both: chunks accepted, no fault.
    let cfg_text = std::fs::read_to_string(&config).unwrap().replacen(
        "estimator = \"\"",
        &format!("estimator = {:?}", est.display().to_string()),
        1,
    );
    let run_cfg = root.join("trained.toml");
    std::fs::write(&run_cfg, cfg_text).unwrap();
    let args = [
        os("run"),
        os("--duration"),
        os("4"),
        os("--no-record"),
        os("--checkpoint"),
        p(&ckpt),
        os("--config"),
        p(&run_cfg),
    ];
    let out = dlo_servo()
        .args(&args)
        .env("RUST_LOG", "error")
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    // Two epochs of the tiny size leave the policy's chunks jumpy: the worker's checks refuse
    // those over the velocity limit, the servo holds, and the run says so (exit 3: the policy
    // never kept up). What this checks is that both checkpoints load and infer in the loop
    // without a fault.
    assert!(
        out.status.success() || out.status.code() == Some(3),
        "{stdout}\n{stderr}"
    );
    assert_eq!(summary_field(&stdout, "faults"), Some("none"), "{stdout}");
    let worker = summary_field(&stdout, "worker").expect("a worker line");
    let inferences: u64 = worker
        .split(", ")
        .find_map(|p| p.strip_suffix(" inferences"))
        .and_then(|n| n.trim().parse().ok())
        .unwrap_or_else(|| panic!("no inference count in {worker:?}"));
    assert!(inferences > 10, "{stdout}");
    assert!(worker.contains(" 0 errors"), "{stdout}");
    if out.status.code() == Some(3) {
        assert!(stdout.contains("refused by the checks"), "{stdout}");
    }
    // A bad setting is refused by name before anything is trained.
    let bad = dlo_servo()
        .args(["train", "policy", "--size", "huge", "--data"])
        .arg(&data)
        .arg("--out")
        .arg(root.join("bad"))
        .output()
        .unwrap();
    assert_eq!(bad.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&bad.stderr).contains("size \"huge\" is not one of"));
    // A Specialist (one cell, no condition), and its rollouts collected as a dataset from the
    // directory `eval --specialist` reads (`DIR/TASK_MATERIAL`).
    let specialists = root.join("specialists");
    let args = [
        os("train"),
        os("policy"),
        os("--size"),
        os("tiny"),
        os("--epochs"),
        os("1"),
        os("--include-failed"),
        os("--conditioning"),
        os("none"),
        os("--only-task"),
        os("C"),
        os("--only-material"),
        os("cotton"),
        os("--rerun"),
        os("none"),
        os("--data"),
        p(&data),
        os("--out"),
        p(&specialists.join("C_cotton")),
    ];
    dlo_servo_ok(&args.iter().map(|a| a.as_os_str()).collect::<Vec<_>>());
    let rollouts = root.join("specialist_rollouts");
    let source = format!("specialists:{}", specialists.display());
    let collect = |task: &str, out: &std::path::Path| {
        dlo_servo()
            .args([
                "collect",
                "--task",
                task,
                "--material",
                "cotton",
                "--episodes",
                "1",
            ])
            .args(["--fps", "10", "--image-size", "32x24", "--time-limit", "2"])
            .args(["--vary", "0.1"])
            .args(["--keep-failed", "--source", &source, "--config"])
            .arg(&config)
            .arg("--out")
            .arg(out)
            .env("RUST_LOG", "error")
            .output()
            .unwrap()
    };
    let out = collect("C", &rollouts);
    assert!(
        out.status.success(),
        "{}\n{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    let info = dlo_servo_ok(&[os("dataset"), os("info"), p(&rollouts)]);
    assert!(info.contains("1 episode"), "{info}");
    assert!(info.contains("parameters varied by up to 10 %"), "{info}");
    // A cell without its Specialist is refused by name, with the command that trains it.
    let out = collect("SV", &root.join("no_specialist"));
    assert_eq!(out.status.code(), Some(1), "collect's error exit");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("SV_cotton") && err.contains("--only-task SV"),
        "{err}"
    );
    let _ = std::fs::remove_dir_all(&root);
}
