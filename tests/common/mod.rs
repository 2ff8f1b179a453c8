//! Helpers shared by the binary's end-to-end tests (each test binary uses a subset).
#![allow(dead_code)]

use std::process::Command;

/// The built `dlo-servo` binary.
pub fn dlo_servo() -> Command {
    Command::new(env!("CARGO_BIN_EXE_dlo-servo"))
}

/// `dlo-servo ARGS…` (warnings and errors logged), asserting success; its stdout.
pub fn dlo_servo_ok<S: AsRef<std::ffi::OsStr> + std::fmt::Debug>(args: &[S]) -> String {
    let out = dlo_servo()
        .args(args)
        .env("RUST_LOG", "warn")
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout).to_string();
    assert!(
        out.status.success(),
        "{args:?}\n{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    stdout
}

/// The sim profile with the reduced synthetic model (the paper-size one needs a release build to
/// keep up on 2 cores; `cargo test` builds with opt-level 2 and runs tests beside it), in a
/// directory of its own (returned with the file). `port_offset` keeps tests that run side by
/// side off each other's ports.
pub fn tiny_sim_config(tag: &str, port_offset: u16) -> std::path::PathBuf {
    let dir = std::env::temp_dir().join(format!("dlo-servo-cli-{tag}-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("sim-tiny.toml");
    std::fs::write(
        &path,
        dlo_config::SIM_PROFILE
            .replacen("synthetic_size = \"paper\"", "synthetic_size = \"tiny\"", 1)
            .replacen(
                "port_offset = 0",
                &format!("port_offset = {port_offset}"),
                1,
            ),
    )
    .unwrap();
    path
}

/// `dlo-servo inspect --json ARGS… RRD`: the report, after asserting the command succeeded.
pub fn inspect_json(args: &[&str], rrd: &std::path::Path) -> serde_json::Value {
    let out = dlo_servo()
        .args(["inspect", "--json"])
        .args(args)
        .arg(rrd)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).expect("JSON on stdout")
}

/// The value of one line of `run`'s summary (`  NAME   VALUE`), whatever the column width.
pub fn summary_field<'a>(stdout: &'a str, name: &str) -> Option<&'a str> {
    stdout.lines().find_map(|l| {
        let rest = l.trim_start().strip_prefix(name)?;
        rest.starts_with(char::is_whitespace).then(|| rest.trim())
    })
}
