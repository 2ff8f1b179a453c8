//! Each invalid value gives its own named error; unknown keys and bad types are refused.

use dlo_config::{Config, ConfigError, Profile, SIM_PROFILE, UR5E_PROFILE};

fn with(edit: &str, replacement: &str) -> String {
    assert!(SIM_PROFILE.contains(edit), "profile has no line {edit:?}");
    SIM_PROFILE.replacen(edit, replacement, 1)
}

fn violations_of(text: &str) -> Vec<String> {
    match Config::from_toml_str(text, "test.toml") {
        Err(ConfigError::Invalid { violations, .. }) => {
            violations.iter().map(|v| v.to_string()).collect()
        }
        other => panic!("expected a validation error, got {other:?}"),
    }
}

fn parse_error_of(text: &str) -> String {
    match Config::from_toml_str(text, "test.toml") {
        Err(e @ ConfigError::Parse { .. }) => e.to_string(),
        other => panic!("expected a parse error, got {other:?}"),
    }
}

#[test]
fn builtin_sim_profile_is_valid() {
    let c = Config::builtin(Profile::Sim);
    assert_eq!(c.violations(), vec![]);
    assert_eq!(c.servo.period_s, 0.002);
}

#[test]
fn builtin_ur5e_profile_needs_a_host_and_is_valid_with_one() {
    let mut c = Config::builtin(Profile::Ur5e);
    let v = c.violations();
    assert_eq!(v.len(), 1, "{v:?}");
    assert_eq!(v[0].key, "robot.host");
    assert!(v[0].to_string().contains("--robot-ip"));
    c.robot.host = "10.0.0.2".into();
    assert_eq!(c.violations(), vec![]);
    assert!(UR5E_PROFILE.contains("kind = \"ur5e\""));
}

#[test]
fn velocity_above_ur5e_maximum_is_named_with_source() {
    let text = with(
        "velocity = [3.1415, 3.1415, 3.1415,",
        "velocity = [3.1415, 3.1415, 4.0,",
    );
    let v = violations_of(&text);
    assert_eq!(v.len(), 1, "{v:?}");
    assert!(
        v[0].starts_with(
            "servo.limits.velocity[2] = 4 rad/s exceeds the UR5e maximum of 3.1416 rad/s"
        ),
        "{}",
        v[0]
    );
    assert!(v[0].contains("180°/s"), "{}", v[0]);
}

#[test]
fn non_positive_and_non_finite_limits_are_refused() {
    let v = violations_of(&with("acceleration = [5.0,", "acceleration = [0.0,"));
    assert_eq!(
        v,
        vec!["servo.limits.acceleration[0] = 0 rad/s² must be at least 0.5 rad/s²".to_string()]
    );
    let v = violations_of(&with("velocity = [3.1415,", "velocity = [-1.0,"));
    assert_eq!(
        v,
        vec!["servo.limits.velocity[0] = -1 rad/s must be greater than 0 rad/s".to_string()]
    );
    let v = violations_of(&with("jerk = [100.0, 100.0,", "jerk = [100.0, nan,"));
    assert_eq!(v.len(), 1);
    assert!(
        v[0].starts_with("servo.limits.jerk[1] = NaN rad/s³ is not a finite number"),
        "{}",
        v[0]
    );
    let v = violations_of(&with("jerk = [100.0, 100.0,", "jerk = [100.0, inf,"));
    assert!(
        v[0].starts_with("servo.limits.jerk[1] = inf rad/s³ is not a finite number"),
        "{}",
        v[0]
    );
}

#[test]
fn position_box_looser_than_ur5e_or_empty_is_refused() {
    let v = violations_of(&with("position_max = [6.2831,", "position_max = [7.0,"));
    assert!(
        v[0].starts_with(
            "servo.limits.position_max[0] = 7 rad exceeds the UR5e range of 6.2832 rad"
        ),
        "{}",
        v[0]
    );
    let v = violations_of(&with("position_min = [-6.2831,", "position_min = [6.5,"));
    assert!(
        v.iter()
            .any(|s| s.starts_with("servo.limits.position_min[0] = 6.5 rad exceeds")),
        "{v:?}"
    );
    assert!(
        v.iter()
            .any(|s| s.contains("must be greater than servo.limits.position_min[0]")),
        "{v:?}"
    );
}

#[test]
fn period_must_be_a_controller_period() {
    let v = violations_of(&with("period_s = 0.002", "period_s = 0.004"));
    assert_eq!(v.len(), 1, "{v:?}");
    assert!(
        v[0].contains("is not a UR controller period: use 0.002 (e-Series, 500 Hz) or 0.008"),
        "{}",
        v[0]
    );
}

#[test]
fn every_servo_scalar_has_its_own_error() {
    for (line, bad, key) in [
        (
            "commit_horizon_s = 0.02",
            "commit_horizon_s = 0.0001",
            "servo.commit_horizon_s",
        ),
        (
            "starvation_timeout_s = 1.0",
            "starvation_timeout_s = -1.0",
            "servo.starvation_timeout_s",
        ),
        (
            "max_tracking_deviation_rad = 0.25",
            "max_tracking_deviation_rad = 3.0",
            "servo.max_tracking_deviation_rad",
        ),
        (
            "max_chunk_start_deviation_rad = 0.15",
            "max_chunk_start_deviation_rad = 0.0",
            "servo.max_chunk_start_deviation_rad",
        ),
        (
            "max_chunk_age_s = 0.8",
            "max_chunk_age_s = 60.0",
            "servo.max_chunk_age_s",
        ),
        (
            "max_clock_skew_s = 0.01",
            "max_clock_skew_s = -0.01",
            "servo.max_clock_skew_s",
        ),
        (
            "chunk_ring_capacity = 4",
            "chunk_ring_capacity = 0",
            "servo.chunk_ring_capacity",
        ),
        (
            "gripper_rate = 2.0",
            "gripper_rate = 0.0",
            "servo.limits.gripper_rate",
        ),
        (
            "fifo_priority = 80",
            "fifo_priority = 120",
            "rt.fifo_priority",
        ),
        (
            "min = [-0.95, -0.95, 0.0]",
            "min = [-0.95, 1.0, 0.0]",
            "servo.workspace.max[1]",
        ),
        (
            "tool_offset = [0.0, 0.0, 0.15]",
            "tool_offset = [0.0, 0.0, 2.0]",
            "servo.workspace.tool_offset[2]",
        ),
    ] {
        let v = violations_of(&with(line, bad));
        assert_eq!(v.len(), 1, "{bad}: {v:?}");
        assert!(v[0].starts_with(&format!("{key} = ")), "{bad}: {}", v[0]);
    }
}

#[test]
fn all_violations_are_reported_together() {
    let text = with(
        "velocity = [3.1415, 3.1415, 3.1415,",
        "velocity = [9.0, 9.0, 3.1415,",
    );
    let text = text.replacen("period_s = 0.002", "period_s = 0.001", 1);
    let e = Config::from_toml_str(&text, "run.toml")
        .unwrap_err()
        .to_string();
    assert!(
        e.starts_with("run.toml over built-in profile config/sim.toml: 3 invalid value(s):"),
        "{e}"
    );
}

#[test]
fn unknown_keys_are_refused_in_every_table() {
    for (anchor, extra, key) in [
        ("[robot]\n", "[robot]\nspeed = 1\n", "speed"),
        ("[servo]\n", "[servo]\nperiod = 0.002\n", "period"),
        (
            "[servo.limits]\n",
            "[servo.limits]\nvelocty = [1.0]\n",
            "velocty",
        ),
        (
            "[servo.workspace]",
            "[servo.workspace]\nmargin = 0.1\n",
            "margin",
        ),
        ("[rt]\n", "[rt]\npriority = 3\n", "priority"),
        ("[worker]\n", "[worker]\nckpt = \"x\"\n", "ckpt"),
    ] {
        let e = parse_error_of(&SIM_PROFILE.replacen(anchor, extra, 1));
        assert!(e.contains("unknown field") && e.contains(key), "{key}: {e}");
    }
    let e = parse_error_of(&format!("{SIM_PROFILE}\n[extra]\nx = 1\n"));
    assert!(e.contains("unknown field") && e.contains("extra"), "{e}");
}

#[test]
fn wrong_types_and_lengths_are_refused_with_the_key() {
    let e = parse_error_of(&with(
        "velocity = [3.1415, 3.1415, 3.1415, 3.1415, 3.1415, 3.1415]",
        "velocity = [3.0, 3.0]",
    ));
    assert!(e.contains("velocity"), "{e}");
    let e = parse_error_of(&with("kind = \"sim\"", "kind = \"ur10\""));
    assert!(e.contains("ur10") && e.contains("sim"), "{e}");
}

#[test]
fn missing_file_names_the_path_and_the_fix() {
    let e = Config::from_file(std::path::Path::new("/nonexistent/run.toml"))
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("/nonexistent/run.toml") && e.contains("--config"),
        "{e}"
    );
}

#[test]
fn worker_settings_are_checked_and_default_when_the_table_is_absent() {
    let v = violations_of(&with("cpus = []", "cpus = [0, 1]"));
    assert!(
        v.iter()
            .any(|m| m.starts_with("worker.cpus") && m.contains("rt.cpu = 1")),
        "{v:?}"
    );
    let v = violations_of(&with("replan_horizon_s = 0.3", "replan_horizon_s = 0.0"));
    assert!(
        v.iter().any(|m| m.starts_with("worker.replan_horizon_s")),
        "{v:?}"
    );
    let e = parse_error_of(&with("task = \"C\"", "task = \"Z\""));
    assert!(e.contains("task") || e.contains("Z"), "{e}");
    let e = parse_error_of(&with("# material = \"cotton\"", "material = \"rubber\""));
    assert!(e.contains("rubber"), "{e}");
    let c = Config::from_toml_str(
        &with("# material = \"cotton\"", "material = \"thin_acrylic\""),
        "t.toml",
    )
    .unwrap();
    assert_eq!(c.worker.material, Some(dlo_config::Material::ThinAcrylic));
    assert_eq!(dlo_config::Material::ThinAcrylic.index(), 2);
    assert_eq!(dlo_config::Task::SH.index(), 2);
    // Configurations written before the worker existed still load, with the defaults.
    let i = SIM_PROFILE.find("[worker]").unwrap();
    let c = Config::from_toml_str(&SIM_PROFILE[..i], "old.toml").unwrap();
    assert_eq!(c.worker, dlo_config::WorkerConfig::default());
}

#[test]
fn material_and_task_names_are_serdes_spelling_and_parse_back() {
    for m in dlo_config::Material::ALL {
        let toml_value = toml::Value::try_from(m).unwrap();
        assert_eq!(toml_value.as_str(), Some(m.name()), "{m:?}");
        assert_eq!(m.name().parse::<dlo_config::Material>(), Ok(m));
        assert_eq!(dlo_config::Material::NAMES[m.index()], m.name());
    }
    for t in dlo_config::Task::ALL {
        assert_eq!(toml::Value::try_from(t).unwrap().as_str(), Some(t.name()));
        assert_eq!(t.name().parse::<dlo_config::Task>(), Ok(t));
        assert_eq!(dlo_config::Task::ALL[t.index()], t);
    }
    let e = "wool".parse::<dlo_config::Material>().unwrap_err();
    assert!(
        e.contains("wool") && e.contains("thick_acrylic, thin_acrylic"),
        "{e}"
    );
    assert!(
        "CG".parse::<dlo_config::Task>()
            .unwrap_err()
            .contains("C, SV, SH")
    );
}

#[test]
fn precision_defaults_to_f32_and_bf16_is_opt_in() {
    let c = Config::builtin(Profile::Sim);
    assert_eq!(c.worker.precision, dlo_config::Precision::F32);
    let text = dlo_config::SIM_PROFILE.replacen("precision = \"f32\"", "precision = \"bf16\"", 1);
    let c = Config::from_toml_str(&text, "bf16.toml").unwrap();
    assert_eq!(c.worker.precision, dlo_config::Precision::Bf16);
    let text = dlo_config::SIM_PROFILE.replacen("precision = \"f32\"", "precision = \"fp8\"", 1);
    let e = parse_error_of(&text);
    assert!(e.contains("fp8") && e.contains("precision"), "{e}");
}

#[test]
fn cameras_are_read_with_defaults_and_bad_values_are_named() {
    let ur5e = Config::builtin(Profile::Ur5e);
    assert_eq!(
        ur5e.cameras.keys().collect::<Vec<_>>(),
        ["front", "hand"],
        "the UR5e profile names the policy's cameras"
    );
    assert_eq!(ur5e.cameras["front"].fps, 30);
    assert!(Config::builtin(Profile::Sim).cameras.is_empty());

    let text = format!("{SIM_PROFILE}\n[cameras.front]\ndevice = \"/dev/video2\"\n");
    let c = Config::from_toml_str(&text, "test.toml").unwrap();
    assert_eq!(
        c.cameras["front"],
        dlo_config::CameraConfig::at("/dev/video2")
    );
    assert_eq!(
        (c.cameras["front"].width, c.cameras["front"].height),
        (640, 480)
    );

    let text =
        format!("{SIM_PROFILE}\n[cameras.front]\ndevice = \"\"\nfps = 0\nmax_frame_age_s = -1.0\n");
    let v = violations_of(&text);
    assert_eq!(v.len(), 3, "{v:?}");
    assert!(
        v[0].contains("cameras.front.device") && v[0].contains("v4l2-ctl"),
        "{v:?}"
    );
    assert!(v[1].contains("cameras.front.fps"), "{v:?}");
    assert!(v[2].contains("cameras.front.max_frame_age_s"), "{v:?}");

    let text =
        format!("{SIM_PROFILE}\n[cameras.front]\ndevice = \"/dev/video2\"\nformat = \"MJPG\"\n");
    assert!(parse_error_of(&text).contains("format"));
}

#[test]
fn an_override_file_sets_only_what_it_changes_over_the_sim_profile() {
    let c = Config::from_toml_str(
        "[servo.limits]\nvelocity = [1.0, 1.0, 1.0, 2, 2, 2]\n",
        "slow.toml",
    )
    .expect("a partial file over the sim profile");
    let sim = Config::builtin(Profile::Sim);
    assert_eq!(c.servo.limits.velocity, [1.0, 1.0, 1.0, 2.0, 2.0, 2.0]);
    assert_eq!(c.servo.limits.acceleration, sim.servo.limits.acceleration);
    assert_eq!(c.servo.period_s, sim.servo.period_s);
    assert_eq!(c.robot, sim.robot);
    assert_eq!(c.worker, sim.worker);
    // A complete profile is an override file that changes everything.
    assert_eq!(
        Config::parse_toml(UR5E_PROFILE, "copy.toml").unwrap(),
        Config::builtin(Profile::Ur5e)
    );
}

#[test]
fn an_override_file_names_its_base_or_gets_the_profile_of_its_robot_kind() {
    let ur5e = Config::builtin(Profile::Ur5e);
    let text = "base = \"ur5e\"\n[robot]\nhost = \"192.168.1.10\"\n";
    let c = Config::from_toml_str(text, "cell.toml").unwrap();
    assert_eq!(c.robot.host, "192.168.1.10");
    assert_eq!(
        c.servo.limits, ur5e.servo.limits,
        "the UR5e's tighter limits"
    );
    assert_eq!(c.cameras, ur5e.cameras);
    let by_kind = "[robot]\nkind = \"ur5e\"\nhost = \"192.168.1.10\"\n";
    assert_eq!(Config::from_toml_str(by_kind, "cell.toml").unwrap(), c);
    // Over the sim profile, robot.kind = "sim" keeps sim's values.
    let c = Config::from_toml_str("base = \"sim\"\n[servo]\nmax_chunk_age_s = 0.6\n", "t.toml")
        .unwrap();
    assert_eq!(c.servo.max_chunk_age_s, 0.6);
    assert_eq!(c.robot.kind, dlo_config::RobotKind::Sim);
    let e = parse_error_of("base = \"ur10\"\n");
    assert!(
        e.contains("test.toml") && e.contains("ur10") && e.contains("\"sim\" or \"ur5e\""),
        "{e}"
    );
}

#[test]
fn cameras_in_an_override_file_replace_the_base_set() {
    let text =
        "base = \"ur5e\"\n[robot]\nhost = \"10.0.0.2\"\n[cameras.side]\ndevice = \"/dev/video0\"\n";
    let c = Config::from_toml_str(text, "cams.toml").unwrap();
    assert_eq!(c.cameras.keys().collect::<Vec<_>>(), ["side"]);
    // Every other table merges key by key.
    let text = "base = \"ur5e\"\n[robot]\nhost = \"10.0.0.2\"\n[cameras.front]\ndevice = \"/dev/video2\"\nfps = 15\n";
    let c = Config::from_toml_str(text, "cams.toml").unwrap();
    assert_eq!(c.cameras.keys().collect::<Vec<_>>(), ["front"]);
    assert_eq!(
        (c.cameras["front"].fps, c.cameras["front"].width),
        (15, 640)
    );
}

#[test]
fn an_invalid_merged_value_is_refused_naming_the_file_the_base_and_the_key() {
    let e = Config::from_toml_str(
        "[servo.limits]\nvelocity = [4.0, 1, 1, 1, 1, 1]\n",
        "fast.toml",
    )
    .unwrap_err();
    let text = e.to_string();
    assert!(
        matches!(e, ConfigError::Invalid { .. })
            && text.contains("fast.toml over built-in profile config/sim.toml")
            && text.contains("servo.limits.velocity[0] = 4 rad/s"),
        "{text}"
    );
    // The real-robot base needs its address, wherever the rest came from.
    let e = Config::from_toml_str("base = \"ur5e\"\n", "empty.toml").unwrap_err();
    assert!(e.to_string().contains("robot.host"), "{e}");
    // A misspelt key is refused with its dotted path, and a value of the wrong type too.
    let e = parse_error_of("[servo.limits]\nvelocty = [1.0, 1, 1, 1, 1, 1]\n");
    assert!(
        e.contains("test.toml over built-in profile config/sim.toml")
            && e.contains("unknown field `velocty`")
            && e.contains("in `servo.limits`"),
        "{e}"
    );
    let e = parse_error_of("[servo]\nperiod_s = \"2 ms\"\n");
    assert!(
        e.contains("2 ms") && e.contains("in `servo.period_s`"),
        "{e}"
    );
    let e = parse_error_of("[servo.limits]\nvelocity = [1.0, 1.0]\n");
    assert!(e.contains("velocity") && e.contains("length"), "{e}");
}

#[test]
fn the_world_options_are_off_by_default_settable_and_checked_by_name() {
    let c = Config::builtin(Profile::Sim);
    assert!(!c.world.self_contact && !c.world.plastic_set);
    // A file without `[world]` (a real robot's, an older one) gets them off.
    let without = SIM_PROFILE.split("[world]").next().unwrap();
    let c = Config::from_toml_str(without, "test.toml").unwrap();
    assert_eq!(c.world, dlo_config::WorldConfig::default());
    let on = with("plastic_set = false", "plastic_set = true");
    let c = Config::from_toml_str(&on, "test.toml").unwrap();
    assert!(c.world.plastic_set && !c.world.self_contact);
    let typo = with("plastic_set = false", "plastic = true");
    let e = parse_error_of(&typo);
    assert!(
        e.contains("unknown field `plastic`") && e.contains("world"),
        "{e}"
    );
}
