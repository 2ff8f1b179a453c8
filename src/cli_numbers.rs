//! Checked numeric command-line arguments.
//!
//! Every number an operator types is checked by clap before anything starts, so a bad one ends
//! the process with clap's usual error (exit 2, the argument and the value named) instead of a
//! panic deep in the run after the servo is armed (`--duration nan` once panicked converting it
//! to a `Duration`). The bounds are what the program can honour, not what is sensible: a week
//! of servoing is allowed, 10³⁰ seconds is not.

/// The longest `run`/`sim-robot --duration`, s: 30 days, far below where `Duration` overflows.
pub const MAX_RUN_S: f64 = 30.0 * 24.0 * 3600.0;
/// The longest benchmark, s.
pub const MAX_BENCH_S: f64 = 24.0 * 3600.0;
/// The latest moment a fault can be injected at, s after arming.
pub const MAX_INJECT_AT_S: f64 = MAX_RUN_S;
/// The longest injected network or output delay, ms.
pub const MAX_INJECT_DELAY_MS: u64 = 60_000;
/// The largest `--port-offset`, as `robot.port_offset` allows (the gripper port 63352 + offset
/// stays a valid port).
pub const MAX_PORT_OFFSET: u16 = 2000;

/// A finite number from `s`, named in the error by what it is.
fn finite(s: &str) -> Result<f64, String> {
    let v: f64 = s
        .trim()
        .parse()
        .map_err(|_| format!("{s:?} is not a number"))?;
    if v.is_finite() {
        Ok(v)
    } else {
        Err(format!("{s:?} is not a finite number"))
    }
}

/// Seconds in `(0, max]`.
fn seconds_up_to(s: &str, max: f64) -> Result<f64, String> {
    let v = finite(s)?;
    if v <= 0.0 {
        Err(format!("{v} s: give a positive number of seconds"))
    } else if v > max {
        Err(format!("{v} s is longer than the {max} s this allows"))
    } else {
        Ok(v)
    }
}

/// `--duration` of `run` and `sim-robot`: seconds in (0, 30 days].
pub fn run_seconds(s: &str) -> Result<f64, String> {
    seconds_up_to(s, MAX_RUN_S)
}

/// A benchmark's length: seconds in (0, 24 h].
pub fn bench_seconds(s: &str) -> Result<f64, String> {
    seconds_up_to(s, MAX_BENCH_S)
}

/// A window of seconds for an analysis: (0, 24 h].
pub fn window_seconds(s: &str) -> Result<f64, String> {
    seconds_up_to(s, MAX_BENCH_S)
}

/// A moment after arming, s: [0, 30 days].
pub fn moment_seconds(s: &str) -> Result<f64, String> {
    let v = finite(s)?;
    if (0.0..=MAX_INJECT_AT_S).contains(&v) {
        Ok(v)
    } else {
        Err(format!(
            "{v} s: give a moment from 0 to {MAX_INJECT_AT_S} s after arming"
        ))
    }
}

/// A probability change, in [0, 1].
pub fn probability(s: &str) -> Result<f64, String> {
    let v = finite(s)?;
    if (0.0..=1.0).contains(&v) {
        Ok(v)
    } else {
        Err(format!("{v}: a change of probability is from 0 to 1"))
    }
}

/// A CPU index this machine has (configured CPUs, online or not: pinning to an offline one is
/// refused by the kernel with its own error).
pub fn cpu_index(s: &str) -> Result<usize, String> {
    let cpu: usize = s
        .trim()
        .parse()
        .map_err(|_| format!("{s:?} is not a CPU index (0, 1, …)"))?;
    check_cpu(cpu)
}

/// `cpu` if this machine has it.
pub fn check_cpu(cpu: usize) -> Result<usize, String> {
    // SAFETY: sysconf reads a constant of the running system.
    let configured = unsafe { libc::sysconf(libc::_SC_NPROCESSORS_CONF) };
    if configured > 0 && cpu >= configured as usize {
        Err(format!(
            "CPU {cpu} does not exist: this machine has CPUs 0 to {}",
            configured - 1
        ))
    } else {
        Ok(cpu)
    }
}

/// A delay in ms, [0, 60 000].
pub fn delay_ms(s: &str) -> Result<u64, String> {
    let v: u64 = s
        .trim()
        .parse()
        .map_err(|_| format!("{s:?} is not a whole number of ms"))?;
    if v <= MAX_INJECT_DELAY_MS {
        Ok(v)
    } else {
        Err(format!(
            "{v} ms is longer than the {MAX_INJECT_DELAY_MS} ms an injected delay may be"
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bad_seconds_are_refused_by_what_is_wrong() {
        for bad in ["nan", "NaN", "inf", "-inf", "1e30", "0", "-1", "", "ten"] {
            assert!(run_seconds(bad).is_err(), "{bad:?}");
        }
        assert_eq!(run_seconds("20"), Ok(20.0));
        assert_eq!(run_seconds(" 0.5 "), Ok(0.5));
        assert!(run_seconds("1e30").unwrap_err().contains("longer than"));
        assert!(run_seconds("nan").unwrap_err().contains("finite"));
        assert!(run_seconds("0").unwrap_err().contains("positive"));
        assert_eq!(moment_seconds("0"), Ok(0.0));
        assert!(moment_seconds("-0.1").is_err());
        assert!(probability("1.5").is_err());
        assert_eq!(probability("0.01"), Ok(0.01));
        assert!(bench_seconds("86401").is_err());
    }

    #[test]
    fn a_cpu_the_machine_lacks_is_refused_and_cpu_0_is_kept() {
        assert_eq!(cpu_index("0"), Ok(0));
        assert!(cpu_index("100000").unwrap_err().contains("does not exist"));
        assert!(cpu_index("-1").is_err());
        assert_eq!(delay_ms("60000"), Ok(60_000));
        assert!(delay_ms("60001").is_err());
    }
}
