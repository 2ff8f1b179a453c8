//! The fault-injection suite, as users run it: `dlo-servo faults --all` must pass, and a
//! deliberately broken limiter (a test-only hook) must be reported as failing.

use std::process::Command;

fn dlo_servo() -> Command {
    Command::new(env!("CARGO_BIN_EXE_dlo-servo"))
}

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
    let scenarios = stdout.matches("\"scenario\":").count();
    assert!(scenarios >= 25, "{scenarios} scenarios ran");
    assert_eq!(
        stdout.matches("\"pass\":true").count(),
        scenarios,
        "{stdout}"
    );
    for name in [
        "worker-stall-3s",
        "chunk-nan",
        "link-dropped",
        "host-frozen",
        "robot-protective-stop",
        "config-limits",
    ] {
        assert!(
            stdout.contains(&format!("\"scenario\":\"{name}\"")),
            "{name} missing"
        );
    }

    // The suite detects what it claims to: with the limiter allowed 10× the jerk, it fails.
    let out = dlo_servo()
        .args([
            "faults",
            "--scenario",
            "worker-stall-0.5s",
            "--sabotage-limits",
            "--json",
        ])
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert_eq!(out.status.code(), Some(1), "{stdout}");
    assert!(
        stdout.contains("\"pass\":false") && stdout.contains("over the limit"),
        "{stdout}"
    );
}
