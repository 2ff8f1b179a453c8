//! `dlo-servo bench policy`: the paper-size policy and estimator in candle, timed beside the
//! PyTorch reference (`tools/bench_policy_torch.py`) on the same weights, machine and thread count,
//! the two sides' batches alternating (the reference runs as a child process serving timing
//! requests).

use std::io::{BufRead, BufReader, Lines, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, ChildStdin, ChildStdout, Command, ExitCode, Stdio};
use std::time::{Duration, Instant};

use candle_core::{Device, Tensor};
use ml_worker::checkpoint::rmb;
use ml_worker::estimator::MaterialEstimator;
use ml_worker::nn::kernel_set::KernelSet;
use ml_worker::policy::{CameraInput, ObsStep};

/// Arguments of `bench policy`.
#[derive(Debug, clap::Args)]
pub struct PolicyBenchArgs {
    /// Directory with policy_last.ckpt, model_meta_info.pkl, estimator.safetensors and
    /// estimator_meta.json (written by `tools/bench_policy_torch.py --write DIR`).
    #[arg(long, default_value = "target/bench_model")]
    model: PathBuf,
    /// Timed runs of the full inference (the short operations run twice as often).
    #[arg(long, allow_negative_numbers = true, default_value_t = 20, value_parser = clap::builder::RangedU64ValueParser::<usize>::new().range(1..=100_000))]
    runs: usize,
    /// Python with torch and diffusers: also run the PyTorch reference in this invocation.
    #[arg(long)]
    torch_python: Option<PathBuf>,
    /// Threads for both (candle reads RAYON_NUM_THREADS; torch.set_num_threads).
    #[arg(long, allow_negative_numbers = true, default_value_t = 2, value_parser = clap::builder::RangedU64ValueParser::<usize>::new().range(1..=1024))]
    threads: usize,
    /// Kernel set for our side (avx512, avx2, portable, library); default: the widest this CPU
    /// runs. Run the bench once per set to compare them on one machine.
    #[arg(long, value_parser = parse_kernel_set)]
    kernels: Option<KernelSet>,
    /// Pause between the two sides' batches, ms: long enough that the side that just ran has
    /// parked its threads (PyTorch's OpenMP workers spin-wait for a while after each parallel
    /// region, and spinning threads on a 2-core machine slow the other side's batch).
    #[arg(long, allow_negative_numbers = true, default_value_t = 250, value_parser = clap::value_parser!(u64).range(0..=60_000))]
    pause_ms: u64,
}

/// A `--kernels` value.
pub fn parse_kernel_set(s: &str) -> Result<KernelSet, String> {
    KernelSet::from_name(s).map_err(|e| e.to_string())
}

#[derive(Debug, Clone, Copy)]
struct Stat {
    median_ms: f64,
    p90_ms: f64,
}

impl Stat {
    /// Median and p90 of samples in ms (none: no statistic).
    fn of(mut ts: Vec<f64>) -> Option<Stat> {
        if ts.is_empty() {
            return None;
        }
        ts.sort_by(f64::total_cmp);
        let n = ts.len();
        Some(Stat {
            median_ms: ts[n / 2],
            p90_ms: ts[(n * 9 / 10).min(n - 1)],
        })
    }
}

/// The PyTorch reference as a child process answering timing requests
/// (`tools/bench_policy_torch.py --serve`), so that its batches interleave with ours.
struct Reference {
    child: Child,
    stdin: ChildStdin,
    lines: Lines<BufReader<ChildStdout>>,
}

impl Reference {
    /// Starts the reference and waits until its models are built.
    fn start(python: &Path, threads: usize) -> Result<Self, String> {
        let mut child = Command::new(python)
            .args([
                "tools/bench_policy_torch.py",
                "--serve",
                "--threads",
                &threads.to_string(),
            ])
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .spawn()
            .map_err(|e| format!("{} did not start: {e}", python.display()))?;
        let stdin = child.stdin.take().expect("piped stdin");
        let stdout = child.stdout.take().expect("piped stdout");
        let mut reference = Reference {
            child,
            stdin,
            lines: BufReader::new(stdout).lines(),
        };
        reference.answer("ready")?;
        Ok(reference)
    }

    /// The next answer's `key`.
    fn answer(&mut self, key: &str) -> Result<serde_json::Value, String> {
        let line = match self.lines.next() {
            Some(Ok(l)) => l,
            Some(Err(e)) => return Err(format!("reading its answer: {e}")),
            None => return Err("it exited (its error is above)".into()),
        };
        let v: serde_json::Value =
            serde_json::from_str(&line).map_err(|e| format!("answer {line:?}: {e}"))?;
        v.get(key)
            .cloned()
            .ok_or_else(|| format!("answer {line:?} has no {key:?}"))
    }

    fn request(&mut self, req: serde_json::Value, key: &str) -> Result<serde_json::Value, String> {
        writeln!(self.stdin, "{req}")
            .and_then(|()| self.stdin.flush())
            .map_err(|e| format!("sending {req}: {e}"))?;
        self.answer(key)
    }

    /// `n` timed runs of `op` (after one untimed), in ms.
    fn time(&mut self, op: &str, n: usize) -> Result<Vec<f64>, String> {
        let ms = self.request(serde_json::json!({"op": op, "n": n}), "ms")?;
        ms.as_array()
            .map(|a| a.iter().filter_map(serde_json::Value::as_f64).collect())
            .ok_or_else(|| format!("{op}: no list of times"))
    }

    /// Its peak resident memory, MiB.
    fn peak_rss_mib(&mut self) -> Option<f64> {
        self.request(serde_json::json!({"op": "rss"}), "peak_rss_mib")
            .ok()?
            .as_f64()
    }
}

impl Drop for Reference {
    fn drop(&mut self) {
        // It would wait on its input for good: end it.
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// The reference, while there is one, and the pause between the two sides' batches.
struct Sides {
    reference: Option<Reference>,
    pause: Duration,
}

/// Batches per operation and side: each side's runs are split into this many batches, ours
/// and the reference's alternating, so that this VM's drift (±25 % within minutes) reaches
/// both alike.
const ROUNDS: usize = 4;

/// Times `f` `n` times beside the reference's `torch_op` (when there is a reference), in
/// [`ROUNDS`] alternating batches, each after one untimed run. A reference that fails is
/// reported and dropped.
fn side_by_side(
    sides: &mut Sides,
    torch_op: &str,
    n: usize,
    mut f: impl FnMut(),
) -> (Stat, Option<Stat>) {
    let (reference, pause) = (&mut sides.reference, sides.pause);
    let k = n.div_ceil(ROUNDS);
    let (mut ours, mut theirs) = (Vec::new(), Vec::new());
    for _ in 0..ROUNDS {
        f();
        for _ in 0..k {
            let t0 = Instant::now();
            f();
            ours.push(t0.elapsed().as_secs_f64() * 1e3);
        }
        if let Some(r) = reference.as_mut() {
            // Each side's idle threads stop spinning before the other's batch starts.
            std::thread::sleep(pause);
            match r.time(torch_op, k) {
                Ok(ms) => theirs.extend(ms),
                Err(e) => {
                    eprintln!("PyTorch reference failed: {e}");
                    *reference = None;
                }
            }
            std::thread::sleep(pause);
        }
    }
    (Stat::of(ours).expect("runs"), Stat::of(theirs))
}

/// One operation: its name, our statistic, the reference's.
type Row = (&'static str, Stat, Option<Stat>);

/// The reference's operation that `name` is compared with.
fn torch_key(name: &str) -> &str {
    match name {
        "full_inference_reusing_features"
        | "full_inference_bf16"
        | "full_inference_reusing_features_bf16" => "full_inference",
        "unet_step_bf16" => "unet_step",
        "estimator_update" => "estimator_update_cached",
        k => k,
    }
}

/// [`side_by_side`] for a named row.
fn timed_row(sides: &mut Sides, name: &'static str, n: usize, f: impl FnMut()) -> Row {
    let (ours, theirs) = side_by_side(sides, torch_key(name), n, f);
    (name, ours, theirs)
}

fn rand_tensor(shape: &[usize], seed: u64) -> Tensor {
    // A fixed pseudo-random fill (xorshift), so runs are comparable.
    let n: usize = shape.iter().product();
    let mut s = seed | 1;
    let v: Vec<f32> = (0..n)
        .map(|_| {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            (s >> 40) as f32 / (1u64 << 24) as f32 * 2.0 - 1.0
        })
        .collect();
    Tensor::from_vec(v, shape, &Device::Cpu).expect("shape")
}

fn peak_rss_mib() -> f64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("VmHWM:"))
                .and_then(|l| l.split_whitespace().nth(1))
                .and_then(|v| v.parse::<f64>().ok())
        })
        .map_or(f64::NAN, |kib| kib / 1024.0)
}

/// Runs the benchmark.
pub fn run(args: PolicyBenchArgs) -> ExitCode {
    crate::worker_setup::prepare_compute(&ml_worker::worker::WorkerThread {
        cpus: Vec::new(),
        threads: args.threads,
    });
    if let Some(set) = args.kernels
        && let Err(e) = set.force()
    {
        eprintln!("error: --kernels: {e}");
        return ExitCode::from(2);
    }
    eprintln!("{}", KernelSet::active().describe());
    let policy = match rmb::load(&args.model) {
        Ok(p) => p,
        Err(e) => {
            eprintln!(
                "error: {e}\nwrite the benchmark model first: python tools/bench_policy_torch.py --write {}",
                args.model.display()
            );
            return ExitCode::from(2);
        }
    };
    let mut estimator = match MaterialEstimator::load(&args.model) {
        Ok(e) => e,
        Err(e) => {
            eprintln!("error: {e}");
            return ExitCode::from(2);
        }
    };
    let spec = policy.spec().clone();
    let (ch, cw) = spec.crop_hw;
    let crop = |seed| rand_tensor(&[1, 3, ch, cw], seed);
    let steps: Vec<ObsStep> = (0..2)
        .map(|s| ObsStep {
            joints: vec![0.1, -1.2, 1.0, -1.3, -1.5, 0.4, 40.0],
            material: vec![0.25; 4],
            task: vec![1.0, 0.0, 0.0],
            cameras: (0..2)
                .map(|c| CameraInput::Image(crop(10 + 2 * s + c)))
                .collect(),
        })
        .collect();
    let noise: Vec<f32> = rand_tensor(&[policy.sample_len()], 99)
        .to_vec1::<f32>()
        .expect("noise");
    let n = args.runs.max(3);
    let reference =
        args.torch_python
            .as_ref()
            .and_then(|py| match Reference::start(py, args.threads) {
                Ok(r) => Some(r),
                Err(e) => {
                    eprintln!("PyTorch reference: {e}");
                    None
                }
            });
    let mut sides = Sides {
        reference,
        pause: Duration::from_millis(args.pause_ms),
    };
    let mut rows: Vec<Row> = Vec::new();
    let img = crop(1);
    rows.push(timed_row(&mut sides, "encoder", 2 * n, || {
        policy.encode(0, &img).expect("encode");
    }));
    let (gc, _) = policy.global_condition(&steps).expect("condition");
    let gct = Tensor::from_vec(gc.clone(), (1, gc.len()), &Device::Cpu).expect("gc");
    let prepared = policy.unet().prepare(&gct).expect("prepare");
    let x = rand_tensor(&[1, spec.horizon, spec.action_dim], 5);
    rows.push(timed_row(&mut sides, "unet_step", 2 * n, || {
        policy.unet().forward(&x, 84, &prepared).expect("step");
    }));
    rows.push(timed_row(&mut sides, "full_inference", n, || {
        policy
            .predict(&steps, &noise, None, false)
            .expect("predict");
    }));
    // The worker's way: the older step's features come from the previous inference.
    let prev = policy
        .predict(&steps, &noise, None, false)
        .expect("predict");
    let mut cached = steps.clone();
    cached[0].cameras = prev.features[1]
        .iter()
        .map(|f| CameraInput::Features(f.clone()))
        .collect();
    rows.push(timed_row(
        &mut sides,
        "full_inference_reusing_features",
        n,
        || {
            policy
                .predict(&cached, &noise, None, false)
                .expect("predict");
        },
    ));
    let est_imgs = vec![crop(3), crop(4)];
    let joints = [0.1, -1.2, 1.0, -1.3, -1.5, 0.4, 40.0];
    rows.push(timed_row(&mut sides, "estimator_update", n, || {
        estimator.update(&est_imgs, &joints).expect("estimate");
    }));
    // The opt-in bf16 weights: the same operations, and how far the actions move.
    let mut policy16 = policy.clone();
    if let Err(e) = policy16.use_bf16_weights() {
        eprintln!("error: bf16 weights: {e}");
        return ExitCode::from(1);
    }
    rows.push(timed_row(&mut sides, "unet_step_bf16", 2 * n, || {
        policy16.unet().forward(&x, 84, &prepared).expect("step");
    }));
    rows.push(timed_row(&mut sides, "full_inference_bf16", n, || {
        policy16
            .predict(&steps, &noise, None, false)
            .expect("predict");
    }));
    rows.push(timed_row(
        &mut sides,
        "full_inference_reusing_features_bf16",
        n,
        || {
            policy16
                .predict(&cached, &noise, None, false)
                .expect("predict");
        },
    ));
    let exact = policy
        .predict(&steps, &noise, None, false)
        .expect("predict");
    let approx = policy16
        .predict(&steps, &noise, None, false)
        .expect("predict");
    let joint_dev = exact
        .actions
        .iter()
        .zip(&approx.actions)
        .flat_map(|(a, b)| a.iter().zip(b).take(6).map(|(x, y)| (x - y).abs()))
        .fold(0.0, f64::max);
    let sample_dev = exact
        .sample
        .iter()
        .zip(&approx.sample)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0f32, f32::max);
    let ours_rss = peak_rss_mib();
    let naive = sides.reference.as_mut().and_then(|r| {
        r.time("estimator_update_naive", (n / 2).max(5))
            .map_err(|e| eprintln!("PyTorch reference failed: {e}"))
            .ok()
            .and_then(Stat::of)
    });
    let torch_rss = sides.reference.as_mut().and_then(Reference::peak_rss_mib);
    println!("{}", KernelSet::active().describe());
    println!(
        "policy bench: {} threads, UNet {} params, down_dims {:?}, {} cameras at {}×{} crop, {} DDIM steps",
        args.threads,
        policy.unet().parameter_count(),
        spec.unet.down_dims,
        spec.cameras().len(),
        cw,
        ch,
        policy.sampler().timesteps().len()
    );
    println!(
        "{:<34} {:>16} {:>16} {:>8}",
        "operation", "dlo-servo ms", "PyTorch ms", "ratio"
    );
    println!(
        "{:<34} {:>16} {:>16} {:>8}",
        "", "p50 / p90", "p50 / p90", "p50"
    );
    for (name, s, t) in &rows {
        println!(
            "{:<34} {:>7.1} / {:>6.1} {:>16} {:>8}",
            name,
            s.median_ms,
            s.p90_ms,
            t.map_or("-".into(), |t| format!(
                "{:.1} / {:.1}",
                t.median_ms, t.p90_ms
            )),
            t.map_or("-".into(), |t| format!("{:.2}", s.median_ms / t.median_ms)),
        );
    }
    if let Some(t) = naive {
        let ours = rows
            .iter()
            .find(|r| r.0 == "estimator_update")
            .expect("row")
            .1;
        println!(
            "{:<34} {:>16} {:>7.1} / {:>6.1} {:>8.2}",
            "estimator_update vs naive PyTorch",
            "(as above)",
            t.median_ms,
            t.p90_ms,
            ours.median_ms / t.median_ms
        );
    }
    println!(
        "bf16 weights vs f32, same noise: executed joint actions differ by at most {joint_dev:.2e} rad, the normalised sample by at most {sample_dev:.2e}"
    );
    println!(
        "peak RSS: dlo-servo {ours_rss:.0} MiB (both precisions loaded), PyTorch {}",
        torch_rss.map_or("-".into(), |v| format!("{v:.0} MiB"))
    );
    ExitCode::SUCCESS
}
