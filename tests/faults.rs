//! The fault-injection suite, as users run it: `dlo-servo faults --all` must pass, and a
//! deliberately broken limiter (a test-only hook) must be reported as failing.

mod common;

use common::{dlo_servo, inspect_json};

#[test]
fn every_scenario_passes_and_a_broken_limiter_is_caught() {
    let out = dlo_servo()
        .args(["faults", "--all", "--json"])
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "suite failed:\n{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let rows: Vec<serde_json::Value> = serde_json::from_str(&stdout).expect("a JSON array");
    assert!(rows.len() >= 27, "{} scenarios ran", rows.len());
    for row in &rows {
        assert_eq!(row["pass"], serde_json::Value::Bool(true), "{row:#}");
        assert!(row["failures"].as_array().unwrap().is_empty(), "{row:#}");
    }
    let names: Vec<&str> = rows
        .iter()
        .map(|r| r["scenario"].as_str().unwrap())
        .collect();
    for name in [
        "worker-stall-3s",
        "chunk-nan",
        "link-dropped",
        "host-frozen",
        "robot-protective-stop",
        "robot-speed-slider",
        "config-limits",
        "config-missing-checkpoint",
    ] {
        assert!(names.contains(&name), "{name} missing from {names:?}");
    }

    // The suite detects what it claims to: with the limiter allowed 10× the jerk, it fails; and
    // with the speed scale hidden from the servo (as ur_rtde's servo runs), the lowered slider
    // is caught: the reference runs at full speed and the robot falls behind.
    for (scenario, hook, finding) in [
        ("worker-stall-0.5s", "--sabotage-limits", "over the limit"),
        (
            "robot-speed-slider",
            "--sabotage-speed-scale",
            "fell behind the command",
        ),
    ] {
        let out = dlo_servo()
            .args(["faults", "--scenario", scenario, hook, "--json"])
            .output()
            .unwrap();
        let stdout = String::from_utf8_lossy(&out.stdout);
        assert_eq!(out.status.code(), Some(1), "{hook}: {stdout}");
        let rows: Vec<serde_json::Value> = serde_json::from_str(&stdout).expect("a JSON array");
        assert_eq!(
            rows[0]["pass"],
            serde_json::Value::Bool(false),
            "{hook}: {stdout}"
        );
        let said = rows[0]["failures"].to_string() + &rows[0]["violations"].to_string();
        assert!(said.contains(finding), "{hook}: {stdout}");
    }
}

#[test]
fn a_recorded_scenario_keeps_its_telemetry_up_to_the_fault_for_inspect() {
    let dir = std::env::temp_dir().join(format!("dlo-faults-rec-{}", std::process::id()));
    let out = dlo_servo()
        .args(["faults", "--scenario", "link-dropped", "--json", "--record"])
        .arg(&dir)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{stdout}");
    let rrd = dir.join("link-dropped.rrd");
    let report = inspect_json(&["--no-pca-out"], &rrd);
    let run = &report["runs"][0];
    assert!(run["ticks"].as_u64().unwrap() > 500, "{run:#}");
    let faults = run["faults"].as_array().unwrap();
    assert!(
        faults
            .iter()
            .any(|f| f.as_str().unwrap().contains("connection")),
        "the fault is in the recording with its cause: {run:#}"
    );
    for limit in ["velocity", "acceleration", "jerk"] {
        assert!(
            run["peak_ratios"][limit].as_f64().unwrap() <= 1.0 + 1e-9,
            "{run:#}"
        );
    }
    std::fs::remove_dir_all(&dir).ok();
}
