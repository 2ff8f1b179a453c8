//! SDU's ur_rtde (the Python client from PyPI, unmodified) against the simulated controller:
//! the receive interface with its default recipe at 500 Hz, the dashboard client, the
//! control interface (script upload, 1000 × servoJ at 500 Hz, servoStop, moveJ, stopScript),
//! and `getActualTCPForce` with a DLO held.
//!
//! The test installs `ur-rtde==1.6.5` into `target/pyenv` on first use. It is skipped, saying
//! so, only where `python3` is absent. ur_rtde has no port options, so this simulator uses the
//! standard ports (offset 0).

use std::path::{Path, PathBuf};
use std::process::Command;

use sim::{SimController, SimOptions};

fn venv() -> Option<PathBuf> {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .unwrap()
        .to_path_buf();
    let env = root.join("target/pyenv");
    let python = env.join("bin/python");
    if Command::new("python3").arg("--version").output().is_err() {
        eprintln!("SKIPPED: python3 is not installed, so the ur_rtde client cannot be run");
        return None;
    }
    let has_client = python.exists()
        && Command::new(&python)
            .args(["-c", "import rtde_control"])
            .status()
            .map(|s| s.success())
            .unwrap_or(false);
    if !has_client {
        let ok = Command::new("python3")
            .args(["-m", "venv"])
            .arg(&env)
            .status()
            .unwrap()
            .success();
        assert!(
            ok,
            "python3 -m venv failed (Debian: apt-get install python3-venv)"
        );
        let ok = Command::new(&python)
            .args(["-m", "pip", "install", "-q", "ur-rtde==1.6.5"])
            .status()
            .unwrap()
            .success();
        assert!(ok, "pip install ur-rtde==1.6.5 failed");
    }
    Some(python)
}

#[test]
fn python_ur_rtde_client_runs_unchanged_against_the_simulator() {
    let Some(python) = venv() else { return };
    let sim =
        SimController::start(SimOptions::default()).expect("standard UR ports free on loopback");
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("../tools/ur_rtde_client_check.py");
    let out = Command::new(python)
        .arg(script)
        .arg("127.0.0.1")
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "ur_rtde client failed: {stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let line = stdout.lines().last().unwrap_or("");
    let field = |k: &str| -> String {
        let at = line
            .find(&format!("\"{k}\": "))
            .unwrap_or_else(|| panic!("{k} missing in {line}"))
            + k.len()
            + 4;
        line[at..]
            .split([',', '}'])
            .next()
            .unwrap()
            .trim()
            .to_string()
    };
    // The receive interface streamed its 58-variable default recipe at 500 Hz: the controller's
    // clock kept up with the wall clock, every stamp is a 2 ms period, and two stamps one period
    // apart arrived. (How many distinct stamps the client's polling loop saw, 500 on an idle
    // machine, depends on how often a loaded machine runs it: printed, not asserted.)
    let pace: f64 = field("timestamp_span_per_wall_s").parse().unwrap();
    assert!(
        pace > 0.9 && pace < 1.1,
        "controller time {pace} s per wall s: {line}"
    );
    assert_eq!(field("timestamps_off_grid"), "0", "{line}");
    let step: f64 = field("smallest_timestamp_step_s").parse().unwrap();
    assert!(
        (step - 0.002).abs() < 1e-6,
        "smallest step {step} s: {line}"
    );
    eprintln!(
        "distinct timestamps seen in 1 s: {}",
        field("distinct_timestamps_per_s")
    );
    assert_eq!(field("robot_mode"), "7");
    assert_eq!(field("safety_mode"), "1");
    assert_eq!(field("robotmode"), "\"Robotmode: RUNNING\"");
    // The control interface uploaded its script and every servoJ was applied; the arm followed.
    assert_eq!(field("program_running"), "true");
    assert_eq!(field("servoj_applied"), "1000");
    let q0: f64 = field("q0_after_servoj").parse().unwrap();
    assert!(
        q0 > 0.15 && q0 < 0.21,
        "joint 0 at {q0} after a ramp to 0.2"
    );
    assert_eq!(field("movej"), "true");
    let back: f64 = field("q0_after_movej").parse().unwrap();
    assert!(back.abs() < 1e-3, "moveJ home left joint 0 at {back}");
    assert_eq!(field("program_running_after_stop"), "false");
    sim.shutdown();

    // `getActualTCPForce` with a DLO between the fingers: the simulator answers
    // `actual_TCP_force` with what the held rope puts on the tool (in the same test: ur_rtde
    // knows only the standard ports).
    let tool_offset = [0.0, 0.0, 0.15];
    let world = sim::WorldSpec {
        task: dlo_config::Task::C,
        material: dlo_config::Material::Cotton,
        seed: 0,
        tool_offset,
        vary: 0.0,
        physics: dlo_config::WorldConfig::default(),
    };
    let sim = SimController::start(SimOptions {
        world: Some(world),
        ..SimOptions::default()
    })
    .expect("standard UR ports free again");
    let read = "import sys, json, time, rtde_receive\n\
                r = rtde_receive.RTDEReceiveInterface(sys.argv[1])\n\
                time.sleep(0.3)\n\
                print(json.dumps(r.getActualTCPForce()))\n\
                r.disconnect()";
    let out = Command::new(venv().expect("installed above"))
        .args(["-c", read, "127.0.0.1"])
        .output()
        .unwrap();
    sim.shutdown();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let wrench: Vec<f64> = stdout
        .trim()
        .trim_start_matches('[')
        .trim_end_matches(']')
        .split(',')
        .map(|x| x.trim().parse().expect("a number"))
        .collect();
    let p = sim::dlo::DloParams::of(dlo_config::Material::Cotton);
    let weight = p.linear_density * p.length * sim::dlo::material::GRAVITY;
    eprintln!("getActualTCPForce with cotton held: {wrench:?} (its weight {weight:.4} N)");
    assert_eq!(wrench.len(), 6);
    assert!(
        wrench[2] < 0.0 && -wrench[2] < weight,
        "the rope pulls the fingers down by part of its {weight:.3} N: {wrench:?}"
    );
}
