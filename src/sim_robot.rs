//! `dlo-servo sim-robot`: the simulated UR5e controller as a process, on loopback by default,
//! with faults scheduled from the command line.

use std::net::IpAddr;
use std::process::ExitCode;
use std::time::{Duration, Instant};

use sim::{SimController, SimFault, SimOptions};

use crate::signals;

/// Arguments of `sim-robot`.
#[derive(Debug, clap::Args)]
pub struct SimRobotArgs {
    /// Address to bind; loopback unless given explicitly.
    #[arg(long, default_value = "127.0.0.1")]
    bind: IpAddr,
    /// Shift every port (RTDE 30004, dashboard 29999, script 30001–30003, gripper 63352) by N.
    #[arg(long, allow_negative_numbers = true, default_value_t = 0, value_parser = clap::value_parser!(u16).range(0..=crate::cli_numbers::MAX_PORT_OFFSET as i64))]
    port_offset: u16,
    /// SCHED_FIFO priority of the controller clock (0: normal scheduling).
    #[arg(long, allow_negative_numbers = true, default_value_t = crate::priorities::SIM_CLOCK_FIFO, value_parser = clap::value_parser!(i32).range(0..=99))]
    fifo_priority: i32,
    /// CPU to pin the controller clock and RTDE threads to.
    #[arg(long, allow_negative_numbers = true, value_parser = crate::cli_numbers::cpu_index)]
    cpu: Option<usize>,
    /// Stop after this many seconds (default: until Ctrl-C).
    #[arg(long, allow_negative_numbers = true, value_parser = crate::cli_numbers::run_seconds)]
    duration: Option<f64>,
    /// Wake this many µs before each controller step and spin to it (0: sleep to it). On a VM
    /// it cuts the clock's wake-up tail at that share of a CPU (BENCHMARKS.md).
    #[arg(long, allow_negative_numbers = true, default_value_t = 0, value_parser = clap::value_parser!(u32).range(0..=2000))]
    spin_us: u32,
    /// Faults to inject, each NAME[=VALUE]@SECONDS: protective-stop, estop, estop-release,
    /// stop-program, drop-connections, freeze, unfreeze, delay-outputs=MS, drop-outputs=N,
    /// slow-network=MS, clear-network, speed-slider=PERCENT. Example: --inject protective-stop@5
    /// --inject freeze@8.
    #[arg(long = "inject", value_parser = parse_fault)]
    faults: Vec<(f64, SimFault)>,
    /// Put the DLO world of this task (C, SV, SH) on the table, the arm at its start holding the
    /// DLO (needs --material).
    #[arg(long, requires = "material")]
    task: Option<dlo_config::Task>,
    /// The DLO on the board (silicone, thick_acrylic, thin_acrylic, cotton; needs --task).
    #[arg(long, requires = "task")]
    material: Option<dlo_config::Material>,
    /// The seed of the world's start.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// The DLO collides with itself (the `[world]` option `self_contact`; needs --task).
    #[arg(long, requires = "task")]
    self_contact: bool,
    /// The DLO keeps bends held beyond its yield (the `[world]` option `plastic_set`; needs
    /// --task).
    #[arg(long, requires = "task")]
    plastic_set: bool,
}

/// Parses `NAME[=VALUE]@SECONDS`.
pub(crate) fn parse_fault(s: &str) -> Result<(f64, SimFault), String> {
    let (what, at) = s
        .rsplit_once('@')
        .ok_or_else(|| format!("{s:?}: expected NAME[=VALUE]@SECONDS"))?;
    let at = crate::cli_numbers::moment_seconds(at).map_err(|e| format!("{s:?}: {e}"))?;
    let (name, value) = match what.split_once('=') {
        Some((n, v)) => (n, Some(v)),
        None => (what, None),
    };
    let num = |v: Option<&str>| -> Result<u64, String> {
        v.ok_or_else(|| format!("{name} needs a value: {name}=N@{at}"))?
            .parse()
            .map_err(|_| format!("{s:?}: value is not a whole number"))
    };
    let ms = |v: Option<&str>| -> Result<Duration, String> {
        let v = v.ok_or_else(|| format!("{name} needs a value in ms: {name}=MS@{at}"))?;
        crate::cli_numbers::delay_ms(v)
            .map(Duration::from_millis)
            .map_err(|e| format!("{s:?}: {e}"))
    };
    let fault = match name {
        "protective-stop" => SimFault::ProtectiveStop,
        "estop" => SimFault::EmergencyStop(true),
        "estop-release" => SimFault::EmergencyStop(false),
        "stop-program" => SimFault::StopProgram,
        "drop-connections" => SimFault::DropConnections,
        "freeze" => SimFault::FreezeClock(true),
        "unfreeze" => SimFault::FreezeClock(false),
        "delay-outputs" => SimFault::DelayOutputs(ms(value)?),
        "drop-outputs" => SimFault::DropOutputs(
            u32::try_from(num(value)?)
                .map_err(|_| format!("{s:?}: drop at most {} outputs", u32::MAX))?,
        ),
        "slow-network" => SimFault::SlowNetwork(ms(value)?),
        "clear-network" => SimFault::ClearNetwork,
        "speed-slider" => match num(value)? {
            p @ 0..=100 => SimFault::SpeedSlider(p as f64 / 100.0),
            p => {
                return Err(format!(
                    "{s:?}: the speed slider goes from 0 to 100 %, not {p}"
                ));
            }
        },
        other => return Err(format!("unknown fault {other:?}")),
    };
    Ok((at, fault))
}

/// Runs the simulator.
pub fn run(args: SimRobotArgs) -> ExitCode {
    signals::install();
    let opts = SimOptions {
        bind: args.bind,
        port_offset: args.port_offset,
        clock_fifo_priority: args.fifo_priority,
        cpu: args.cpu,
        spin_us: args.spin_us,
        // The TCP the world's gripper holds the DLO at: the built-in profile's fingertip centre.
        world: args
            .task
            .zip(args.material)
            .map(|(task, material)| sim::WorldSpec {
                task,
                material,
                seed: args.seed,
                tool_offset: dlo_config::Config::builtin(dlo_config::Profile::Sim)
                    .servo
                    .workspace
                    .tool_offset,
                vary: 0.0,
                physics: dlo_config::WorldConfig {
                    self_contact: args.self_contact,
                    plastic_set: args.plastic_set,
                },
            }),
        ..SimOptions::default()
    };
    let sim = match SimController::start(opts) {
        Ok(s) => s,
        Err(e) => {
            eprintln!(
                "error: cannot start the simulated UR5e: {e} (is another simulator or controller using the ports? try --port-offset)"
            );
            return ExitCode::from(2);
        }
    };
    if let (Some(t), Some(m)) = (args.task, args.material) {
        println!(
            "DLO world: {} on the {} board (seed {}), the arm at its start holding it",
            m.name(),
            t.name(),
            args.seed
        );
    }
    let p = sim.ports();
    println!(
        "simulated UR5e on {}: RTDE {}, dashboard {}, scripts {}/{}/{}, gripper {}",
        args.bind, p.rtde, p.dashboard, p.primary, p.secondary, p.realtime, p.gripper
    );
    let mut faults = args.faults;
    faults.sort_by(|a, b| a.0.total_cmp(&b.0));
    let started = Instant::now();
    let mut next_status = Duration::from_secs(1);
    let mut seen_log = 0;
    loop {
        std::thread::sleep(Duration::from_millis(10));
        let t = started.elapsed();
        while let Some(&(at, fault)) = faults.first() {
            if t.as_secs_f64() < at {
                break;
            }
            println!("t = {:.3} s: injecting {fault:?}", t.as_secs_f64());
            sim.inject(fault);
            faults.remove(0);
        }
        let log: Vec<String> = sim.with_state(|s| {
            s.log
                .iter()
                .skip(seen_log.min(s.log.len()))
                .cloned()
                .collect()
        });
        seen_log += log.len();
        for l in log {
            println!("controller: {l}");
        }
        if t >= next_status {
            next_status += Duration::from_secs(1);
            let (q, program, safety) =
                sim.with_state(|s| (s.q, s.program_running(), s.safety_mode));
            println!(
                "t = {:.0} s: program {}, safety mode {safety}, q = [{}]",
                t.as_secs_f64(),
                if program { "running" } else { "stopped" },
                q.iter()
                    .map(|x| format!("{x:.3}"))
                    .collect::<Vec<_>>()
                    .join(", ")
            );
        }
        if signals::stop_requested() || args.duration.is_some_and(|d| t.as_secs_f64() >= d) {
            break;
        }
    }
    let e = sim.period_error();
    println!(
        "controller clock: {} steps, |period − 2 ms| p50 {:.1} µs, p99 {:.1} µs, p99.9 {:.1} µs, max {:.1} µs",
        e.len(),
        e.value_at_quantile(0.5) as f64 / 1e3,
        e.value_at_quantile(0.99) as f64 / 1e3,
        e.value_at_quantile(0.999) as f64 / 1e3,
        e.max() as f64 / 1e3
    );
    sim.shutdown();
    ExitCode::SUCCESS
}
