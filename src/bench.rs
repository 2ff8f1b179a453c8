//! `dlo-servo bench servo`: period jitter of the RT servo thread, with and without SCHED_FIFO,
//! the other core loaded by a busy thread, next to `cyclictest` (Debian `rt-tests`) run back to
//! back under the same load as the floor. Figures are reported, never asserted.

use std::process::{Command, ExitCode};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use hdrhistogram::Histogram;
use rt_core::robot::virtual_ur5e::VirtualUr5e;
use rt_core::rt_thread;

use crate::stack::{ChunkSource, ServoSetup, ServoStack};

/// Arguments of `bench servo`.
#[derive(Debug, clap::Args)]
pub struct ServoBenchArgs {
    /// Seconds per configuration.
    #[arg(long, allow_negative_numbers = true, default_value_t = 30.0, value_parser = crate::cli_numbers::bench_seconds)]
    seconds: f64,
    /// Leave the other core idle.
    #[arg(long)]
    no_load: bool,
    /// CPU the servo (and cyclictest) run on; the load runs on every other CPU.
    #[arg(long, allow_negative_numbers = true, default_value_t = 1, value_parser = crate::cli_numbers::cpu_index)]
    cpu: usize,
}

/// Percentiles of one configuration, µs.
#[derive(Debug, Clone)]
struct Row {
    name: String,
    p50: f64,
    p99: f64,
    p999: f64,
    max: f64,
    samples: u64,
    note: String,
}

fn row(name: &str, h: &Histogram<u64>, scale: f64, note: String) -> Row {
    Row {
        name: name.into(),
        p50: h.value_at_quantile(0.5) as f64 * scale,
        p99: h.value_at_quantile(0.99) as f64 * scale,
        p999: h.value_at_quantile(0.999) as f64 * scale,
        max: h.max() as f64 * scale,
        samples: h.len(),
        note,
    }
}

/// Busy threads on every CPU but `cpu`, until dropped.
struct Load {
    stop: Arc<AtomicBool>,
    threads: Vec<std::thread::JoinHandle<()>>,
}

impl Load {
    fn start(cpu: usize) -> Self {
        let stop = Arc::new(AtomicBool::new(false));
        let n = std::thread::available_parallelism()
            .map(|n| n.get())
            .unwrap_or(2);
        let threads = (0..n)
            .filter(|&c| c != cpu)
            .map(|c| {
                let stop = stop.clone();
                std::thread::spawn(move || {
                    let _ = rt_thread::pin_current_thread(&[c]);
                    let mut x = 1u64;
                    while !stop.load(Ordering::Relaxed) {
                        for _ in 0..10_000 {
                            x = std::hint::black_box(
                                x.wrapping_mul(6364136223846793005).wrapping_add(1),
                            );
                        }
                    }
                })
            })
            .collect();
        Self { stop, threads }
    }
}

impl Drop for Load {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        for t in self.threads.drain(..) {
            let _ = t.join();
        }
    }
}

fn run_servo(config: &dlo_config::Config, seconds: f64, fifo: bool) -> (Row, Row, Row) {
    let robot =
        VirtualUr5e::new(VirtualUr5e::home(), config.servo.period_s, 0.0).follow_wall_clock();
    let mut setup = ServoSetup::from_config(config);
    // The virtual arm has no clock of its own: the servo keeps its deadlines.
    setup.rt.clocking = rt_thread::Clocking::Deadline;
    if !fifo {
        setup.rt.fifo_priority = 0;
    }
    let period_ns = setup.rt.period_ns;
    let mut stack = ServoStack::start(robot, setup).expect("spawn servo thread");
    stack.arm();
    stack
        .start_source(|rings, stop| Ok(ChunkSource::scripted(rings, config, stop)))
        .expect("spawn the scripted wave");
    // The logger side is left undrained on purpose: full rings must cost the servo nothing.
    std::thread::sleep(Duration::from_secs_f64(seconds));
    let out = stack.finish();
    let t = &out.timing;
    let mut jitter = Histogram::<u64>::new_with_bounds(1, 1_000_000_000, 3).expect("bounds");
    for v in t.period.iter_recorded() {
        let dev = (v.value_iterated_to() as i64 - period_ns as i64)
            .unsigned_abs()
            .max(1);
        let _ = jitter.record_n(dev, v.count_at_value());
    }
    let granted = if out.setup.all_granted() {
        "granted".to_string()
    } else {
        [
            &out.setup.fifo,
            &out.setup.pinning,
            &out.setup.memory_lock,
            &out.setup.dma_latency,
        ]
        .into_iter()
        .flatten()
        .cloned()
        .collect::<Vec<_>>()
        .join("; ")
    };
    let label = if fifo {
        "dlo-servo FIFO 80"
    } else {
        "dlo-servo SCHED_OTHER"
    };
    let overruns = format!("overruns {}, {}", t.overruns, granted);
    (
        row(
            &format!("{label}: wake latency"),
            &t.wake_latency,
            1e-3,
            overruns,
        ),
        row(
            &format!("{label}: |period − 2 ms|"),
            &jitter,
            1e-3,
            String::new(),
        ),
        row(
            &format!("{label}: tick work"),
            &t.work,
            1e-3,
            format!("ticks {}", t.ticks),
        ),
    )
}

/// Runs cyclictest and turns its µs histogram into a row; `None` when it is not installed.
fn cyclictest(seconds: f64, cpu: usize) -> Result<Row, String> {
    let out = Command::new("cyclictest")
        .args([
            "-m",
            "-p80",
            "-i2000",
            &format!("-a{cpu}"),
            &format!("-D{}", seconds.ceil() as u64),
            "-q",
            "-h",
            "20000",
        ])
        .output()
        .map_err(|e| format!("cyclictest not run ({e}): apt-get install rt-tests"))?;
    let text = String::from_utf8_lossy(&out.stdout);
    let mut h = Histogram::<u64>::new_with_bounds(1, 1_000_000_000, 3).expect("bounds");
    let mut max = 0u64;
    let mut overflows = 0u64;
    for line in text.lines() {
        let mut it = line.split_whitespace();
        match (it.next(), it.next()) {
            (Some(us), Some(n)) if !us.starts_with('#') => {
                if let (Ok(us), Ok(n)) = (us.parse::<u64>(), n.parse::<u64>())
                    && n > 0
                {
                    let _ = h.record_n(us.max(1), n);
                }
            }
            _ => {}
        }
        if let Some(v) = line.strip_prefix("# Max Latencies:") {
            max = v.trim().parse().unwrap_or(0);
        }
        if let Some(v) = line.strip_prefix("# Histogram Overflows:") {
            overflows = v.trim().parse().unwrap_or(0);
        }
    }
    if h.is_empty() {
        return Err(format!(
            "cyclictest printed no histogram (exit {:?}): {}",
            out.status.code(),
            String::from_utf8_lossy(&out.stderr).trim()
        ));
    }
    if overflows > 0 {
        let _ = h.record_n(max.max(20_000), overflows);
    }
    let mut r = row(
        "cyclictest -m -p80 -i2000: latency",
        &h,
        1.0,
        format!("overflows > 20 ms: {overflows}"),
    );
    r.max = max as f64;
    Ok(r)
}

/// Runs the benchmark and prints the table.
pub fn servo(args: ServoBenchArgs) -> ExitCode {
    let mut config = dlo_config::Config::builtin(dlo_config::Profile::Sim);
    config.rt.cpu = Some(args.cpu);
    let load = if args.no_load {
        None
    } else {
        Some(Load::start(args.cpu))
    };
    let load_text = if load.is_some() {
        "other cores loaded by busy threads"
    } else {
        "no load"
    };
    eprintln!(
        "bench servo: {} s per configuration, {load_text}",
        args.seconds
    );
    let mut rows = Vec::new();
    let (a, b, c) = run_servo(&config, args.seconds, true);
    rows.extend([a, b, c]);
    let (a, b, c) = run_servo(&config, args.seconds, false);
    rows.extend([a, b, c]);
    let floor = cyclictest(args.seconds, args.cpu);
    drop(load);
    println!(
        "| {:<44} | {:>8} | {:>8} | {:>8} | {:>9} | {:>8} | notes",
        "configuration (µs)", "p50", "p99", "p99.9", "max", "samples"
    );
    println!(
        "|{:-<46}|{:-<10}|{:-<10}|{:-<10}|{:-<11}|{:-<10}|------",
        "", "", "", "", "", ""
    );
    let print = |r: &Row| {
        println!(
            "| {:<44} | {:>8.1} | {:>8.1} | {:>8.1} | {:>9.1} | {:>8} | {}",
            r.name, r.p50, r.p99, r.p999, r.max, r.samples, r.note
        )
    };
    rows.iter().for_each(print);
    match &floor {
        Ok(r) => {
            print(r);
            let ours = &rows[0];
            println!(
                "dlo-servo FIFO wake latency vs cyclictest: p99 {:.2}×, p99.9 {:.2}× (goal ≤ 1.5× and ≤ 2×)",
                ours.p99 / r.p99.max(1.0),
                ours.p999 / r.p999.max(1.0)
            );
        }
        Err(e) => println!("cyclictest: {e}"),
    }
    ExitCode::SUCCESS
}
