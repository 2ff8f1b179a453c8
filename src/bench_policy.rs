//! `dlo-servo bench policy`: the paper-size policy and estimator in candle, timed beside the
//! PyTorch reference (`tools/bench_policy_torch.py`) on the same weights, machine and thread count.

use std::path::PathBuf;
use std::process::{Command, ExitCode};
use std::time::Instant;

use candle_core::{Device, Tensor};
use ml_worker::checkpoint::rmb;
use ml_worker::estimator::MaterialEstimator;
use ml_worker::policy::{CameraInput, ObsStep};

/// Arguments of `bench policy`.
#[derive(Debug, clap::Args)]
pub struct PolicyBenchArgs {
    /// Directory with policy_last.ckpt, model_meta_info.pkl, estimator.safetensors and
    /// estimator_meta.json (written by `tools/bench_policy_torch.py --write DIR`).
    #[arg(long, default_value = "target/bench_model")]
    model: PathBuf,
    /// Timed runs of the full inference (the short operations run twice as often).
    #[arg(long, default_value_t = 20)]
    runs: usize,
    /// Python with torch and diffusers: also run the PyTorch reference in this invocation.
    #[arg(long)]
    torch_python: Option<PathBuf>,
    /// Threads for both (candle reads RAYON_NUM_THREADS; torch.set_num_threads).
    #[arg(long, default_value_t = 2)]
    threads: usize,
}

#[derive(Debug, Clone, Copy)]
struct Stat {
    median_ms: f64,
    p90_ms: f64,
}

fn timed(n: usize, mut f: impl FnMut()) -> Stat {
    f();
    f();
    let mut ts: Vec<f64> = (0..n)
        .map(|_| {
            let t0 = Instant::now();
            f();
            t0.elapsed().as_secs_f64() * 1e3
        })
        .collect();
    ts.sort_by(f64::total_cmp);
    Stat {
        median_ms: ts[n / 2],
        p90_ms: ts[(n * 9 / 10).min(n - 1)],
    }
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
    // SAFETY: set before any thread of candle's pool exists (nothing has run yet).
    unsafe { std::env::set_var("RAYON_NUM_THREADS", args.threads.to_string()) };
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
    let mut rows: Vec<(&str, Stat)> = Vec::new();
    let img = crop(1);
    rows.push((
        "encoder",
        timed(2 * n, || {
            policy.encode(0, &img).expect("encode");
        }),
    ));
    let (gc, _) = policy.global_condition(&steps).expect("condition");
    let gct = Tensor::from_vec(gc.clone(), (1, gc.len()), &Device::Cpu).expect("gc");
    let prepared = policy.unet().prepare(&gct).expect("prepare");
    let x = rand_tensor(&[1, spec.horizon, spec.action_dim], 5);
    rows.push((
        "unet_step",
        timed(2 * n, || {
            policy.unet().forward(&x, 84, &prepared).expect("step");
        }),
    ));
    rows.push((
        "full_inference",
        timed(n, || {
            policy
                .predict(&steps, &noise, None, false)
                .expect("predict");
        }),
    ));
    // The worker's way: the older step's features come from the previous inference.
    let prev = policy
        .predict(&steps, &noise, None, false)
        .expect("predict");
    let mut cached = steps.clone();
    cached[0].cameras = prev.features[1]
        .iter()
        .map(|f| CameraInput::Features(f.clone()))
        .collect();
    rows.push((
        "full_inference_reusing_features",
        timed(n, || {
            policy
                .predict(&cached, &noise, None, false)
                .expect("predict");
        }),
    ));
    let est_imgs = vec![crop(3), crop(4)];
    let joints = [0.1, -1.2, 1.0, -1.3, -1.5, 0.4, 40.0];
    rows.push((
        "estimator_update",
        timed(n, || {
            estimator.update(&est_imgs, &joints).expect("estimate");
        }),
    ));
    // The opt-in bf16 weights: the same operations, and how far the actions move.
    let mut policy16 = policy.clone();
    if let Err(e) = policy16.use_bf16_weights() {
        eprintln!("error: bf16 weights: {e}");
        return ExitCode::from(1);
    }
    rows.push((
        "unet_step_bf16",
        timed(2 * n, || {
            policy16.unet().forward(&x, 84, &prepared).expect("step");
        }),
    ));
    rows.push((
        "full_inference_bf16",
        timed(n, || {
            policy16
                .predict(&steps, &noise, None, false)
                .expect("predict");
        }),
    ));
    rows.push((
        "full_inference_reusing_features_bf16",
        timed(n, || {
            policy16
                .predict(&cached, &noise, None, false)
                .expect("predict");
        }),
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
    let torch = args.torch_python.as_ref().map(|py| {
        let out = Command::new(py)
            .args([
                "tools/bench_policy_torch.py",
                "--threads",
                &args.threads.to_string(),
                "--runs",
                &n.to_string(),
            ])
            .output();
        match out {
            Ok(o) if o.status.success() => {
                serde_json::from_slice::<serde_json::Value>(&o.stdout).ok()
            }
            Ok(o) => {
                eprintln!(
                    "PyTorch reference failed: {}",
                    String::from_utf8_lossy(&o.stderr)
                );
                None
            }
            Err(e) => {
                eprintln!("PyTorch reference did not start: {e}");
                None
            }
        }
    });
    let torch = torch.flatten();
    let tget = |k: &str| -> Option<Stat> {
        let v = torch.as_ref()?.get(k)?;
        Some(Stat {
            median_ms: v.get("median_ms")?.as_f64()?,
            p90_ms: v.get("p90_ms")?.as_f64()?,
        })
    };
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
    fn torch_key(k: &str) -> &str {
        match k {
            "full_inference_reusing_features"
            | "full_inference_bf16"
            | "full_inference_reusing_features_bf16" => "full_inference",
            "unet_step_bf16" => "unet_step",
            "estimator_update" => "estimator_update_cached",
            k => k,
        }
    }
    for (name, s) in &rows {
        let t = tget(torch_key(name));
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
    if let Some(t) = tget("estimator_update_naive") {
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
        torch
            .as_ref()
            .and_then(|t| t.get("peak_rss_mib")?.as_f64())
            .map_or("-".into(), |v| format!("{v:.0} MiB"))
    );
    ExitCode::SUCCESS
}
