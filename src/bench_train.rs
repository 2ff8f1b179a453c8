//! `dlo-servo bench train`: the time of one training step (forward, backward, AdamW and EMA) of
//! the policy and the estimator at a preset size, here in candle and, with `--torch-python`,
//! in PyTorch (`tools/bench_train_torch.py`) on the same shapes, batch and thread count, one
//! after the other. Batches are random tensors of the training shapes: the step's cost does not
//! depend on the pixels.

use std::path::PathBuf;
use std::process::{Command, ExitCode};
use std::time::Instant;

use candle_core::{Device, Tensor};
use dlo_train::batch::PolicyBatch;
use dlo_train::estimator::{self, EstimatorTrainConfig};
use dlo_train::graph::estimator_net::EstimatorNet;
use dlo_train::graph::policy_net::PolicyNet;
use dlo_train::optim::{AdamW, AdamWConfig, Ema};
use dlo_train::params::Params;
use dlo_train::policy::{self, PolicyTrainConfig, denoising_loss, draw_noise};
use ml_worker::schedulers::NoiseSchedule;
use rand::SeedableRng;

/// Arguments of `bench train`.
#[derive(Debug, clap::Args)]
pub struct TrainBenchArgs {
    /// Preset size (`sim`, `paper`, `tiny`; the estimator's `small` for the estimator only).
    #[arg(long, default_value = "sim")]
    size: String,
    /// Batch size (default: the preset's).
    #[arg(long)]
    batch_size: Option<usize>,
    /// Timed steps per network (after two warm-up steps).
    #[arg(long, default_value_t = 5)]
    steps: usize,
    /// Cameras.
    #[arg(long, default_value_t = 2)]
    cameras: usize,
    /// Python with torch: also time the PyTorch reference.
    #[arg(long)]
    torch_python: Option<PathBuf>,
    /// Threads for PyTorch (torch.set_num_threads); candle uses what RAYON_NUM_THREADS says, by
    /// default one per physical core.
    #[arg(long, default_value_t = 2)]
    threads: usize,
    /// Which network: `policy`, `estimator` or `both`.
    #[arg(long, default_value = "both")]
    network: String,
}

fn randn(shape: &[usize], rng: &mut rand::rngs::StdRng) -> candle_core::Result<Tensor> {
    use rand_distr::Distribution;
    let n: usize = shape.iter().product();
    let v: Vec<f32> = (0..n)
        .map(|_| rand_distr::StandardNormal.sample(rng))
        .collect();
    Tensor::from_vec(v, shape, &Device::Cpu)
}

/// Median of `v`.
fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// Phase times of one network's steps, ms (medians).
#[derive(Debug, Default)]
struct Phases {
    forward: f64,
    backward: f64,
    update: f64,
    step: f64,
    parameters: usize,
}

fn time_steps(
    steps: usize,
    mut one: impl FnMut() -> Result<(f64, f64, f64), String>,
) -> Result<Phases, String> {
    let (mut f, mut b, mut u, mut s) = (vec![], vec![], vec![], vec![]);
    for i in 0..steps + 2 {
        let t = Instant::now();
        let (tf, tb, tu) = one()?;
        if i >= 2 {
            f.push(tf);
            b.push(tb);
            u.push(tu);
            s.push(t.elapsed().as_secs_f64() * 1e3);
        }
    }
    Ok(Phases {
        forward: median(f),
        backward: median(b),
        update: median(u),
        step: median(s),
        parameters: 0,
    })
}

fn bench_policy(cfg: &PolicyTrainConfig, cameras: usize, steps: usize) -> Result<Phases, String> {
    let e = |e: dlo_train::TrainError| e.to_string();
    let params = Params::seeded(cfg.seed);
    let net = PolicyNet::new(&params, policy::shape_for(cfg, cameras)).map_err(e)?;
    let vars = params.vars();
    let mut opt = AdamW::new(vars.clone(), AdamWConfig::diffusion_policy(cfg.lr)).map_err(e)?;
    let mut ema = Ema::new(&vars).map_err(e)?;
    let schedule = NoiseSchedule::squaredcos_cap_v2(cfg.num_train_timesteps);
    let mut rng = rand::rngs::StdRng::seed_from_u64(1);
    let b = cfg.batch_size;
    let (ch, cw) = (cfg.crop_shape[0], cfg.crop_shape[1]);
    let env = cfg.conditioning.env_dim();
    let c = |r: candle_core::Result<Tensor>| r.map_err(|e| e.to_string());
    let batch = PolicyBatch {
        state: c(randn(&[b, cfg.n_obs_steps, 7], &mut rng))?,
        images: (0..cameras)
            .map(|_| c(randn(&[b, cfg.n_obs_steps, 3, ch, cw], &mut rng)))
            .collect::<Result<Vec<_>, _>>()?,
        env: if env > 0 {
            Some(c(randn(&[b, cfg.n_obs_steps, env], &mut rng))?)
        } else {
            None
        },
        action: c(randn(&[b, cfg.horizon, 7], &mut rng))?,
    };
    let mut p = time_steps(steps, || {
        let t0 = Instant::now();
        let (t, noise) =
            draw_noise(&mut rng, b, cfg.horizon, cfg.num_train_timesteps).map_err(e)?;
        let loss = denoising_loss(&net, &schedule, &batch, &t, &noise).map_err(e)?;
        let _ = loss.to_scalar::<f32>().map_err(|e| e.to_string())?;
        let t1 = Instant::now();
        let grads = loss.backward().map_err(|e| e.to_string())?;
        let t2 = Instant::now();
        opt.step(&grads, cfg.lr).map_err(e)?;
        ema.update(&vars).map_err(e)?;
        // Make the lazy parts of the update happen inside the timing.
        let _ = vars[0].1.as_tensor().sum_all().map_err(|e| e.to_string())?;
        let t3 = Instant::now();
        Ok((ms(t1 - t0), ms(t2 - t1), ms(t3 - t2)))
    })?;
    p.parameters = params.count();
    Ok(p)
}

fn ms(d: std::time::Duration) -> f64 {
    d.as_secs_f64() * 1e3
}

fn bench_estimator(
    cfg: &EstimatorTrainConfig,
    cameras: usize,
    steps: usize,
) -> Result<Phases, String> {
    let e = |e: dlo_train::TrainError| e.to_string();
    let params = Params::seeded(cfg.seed);
    let net =
        EstimatorNet::new(&params, estimator::shape_for(cfg, cameras).map_err(e)?).map_err(e)?;
    let vars = params.vars();
    let mut opt = AdamW::new(vars.clone(), AdamWConfig::diffusion_policy(cfg.lr)).map_err(e)?;
    let mut rng = rand::rngs::StdRng::seed_from_u64(2);
    let b = cfg.batch_size;
    let (cw, ch) = (cfg.image_crop_size[0], cfg.image_crop_size[1]);
    let c = |r: candle_core::Result<Tensor>| r.map_err(|e| e.to_string());
    let images = (0..cameras)
        .map(|_| c(randn(&[b, cfg.window, 3, ch, cw], &mut rng)))
        .collect::<Result<Vec<_>, _>>()?;
    let joints = c(randn(&[b, cfg.window, 7], &mut rng))?;
    let labels: Vec<u32> = (0..b).map(|i| (i % 4) as u32).collect();
    let mut p = time_steps(steps, || {
        let t0 = Instant::now();
        let frames = net.frame_features(&images, &joints).map_err(e)?;
        let out = net.classify(&frames, Some(&mut rng)).map_err(e)?;
        let loss = EstimatorNet::loss(&out.logits, &labels).map_err(e)?;
        let _ = loss.to_scalar::<f32>().map_err(|e| e.to_string())?;
        let t1 = Instant::now();
        let grads = loss.backward().map_err(|e| e.to_string())?;
        let t2 = Instant::now();
        opt.step(&grads, cfg.lr).map_err(e)?;
        let t3 = Instant::now();
        Ok((ms(t1 - t0), ms(t2 - t1), ms(t3 - t2)))
    })?;
    p.parameters = params.count();
    Ok(p)
}

/// This process's peak resident memory (VmHWM), MiB.
fn peak_rss_mib() -> f64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines()
                .find_map(|l| l.strip_prefix("VmHWM:"))
                .and_then(|v| v.split_whitespace().next()?.parse::<f64>().ok())
        })
        .map_or(f64::NAN, |kib| kib / 1024.0)
}

fn row(name: &str, p: &Phases) {
    println!(
        "  {name:<28} step {:>9.1} ms  (forward {:>8.1}, backward {:>8.1}, update {:>6.1})  {} parameters",
        p.step, p.forward, p.backward, p.update, p.parameters
    );
}

/// Runs `bench train`.
pub fn run(args: TrainBenchArgs) -> ExitCode {
    crate::train::pin_thread_count();
    crate::train::keep_freed_memory();
    match dlo_train::on_compute_threads(|| bench(&args)) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::from(2)
        }
    }
}

fn bench(args: &TrainBenchArgs) -> Result<(), String> {
    let cpu = format!(
        "CPU {} ({})",
        ml_worker::nn::kernel_set::cpu_model(),
        ml_worker::nn::kernel_set::cpu_flags()
    );
    println!(
        "bench train: size {}, {} cameras, {} threads, {} timed steps; {cpu}",
        args.size, args.cameras, args.threads, args.steps
    );
    let want = |n: &str| args.network == "both" || args.network == n;
    let mut pcfg = None;
    let mut ecfg = None;
    if want("policy") && args.size != "small" {
        let mut c = PolicyTrainConfig::preset(&args.size).map_err(|e| e.to_string())?;
        if let Some(b) = args.batch_size {
            c.batch_size = b;
        }
        let p = bench_policy(&c, args.cameras, args.steps)?;
        row(&format!("policy, batch {}", c.batch_size), &p);
        pcfg = Some(c);
    }
    if want("estimator") {
        let mut c = EstimatorTrainConfig::preset(&args.size).map_err(|e| e.to_string())?;
        if let Some(b) = args.batch_size {
            c.batch_size = b;
        }
        let p = bench_estimator(&c, args.cameras, args.steps)?;
        row(&format!("estimator, batch {}", c.batch_size), &p);
        ecfg = Some(c);
    }
    println!("  dlo-servo peak RSS {:.0} MiB", peak_rss_mib());
    if let Some(py) = &args.torch_python {
        let script =
            std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tools/bench_train_torch.py");
        let mut cmd = Command::new(py);
        cmd.arg(&script)
            .arg("--threads")
            .arg(args.threads.to_string())
            .arg("--steps")
            .arg(args.steps.to_string())
            .arg("--cameras")
            .arg(args.cameras.to_string());
        if let Some(c) = &pcfg {
            cmd.arg("--policy")
                .arg(serde_json::to_string(c).map_err(|e| e.to_string())?);
        }
        if let Some(c) = &ecfg {
            cmd.arg("--estimator")
                .arg(serde_json::to_string(c).map_err(|e| e.to_string())?);
        }
        let out = cmd.output().map_err(|e| format!("{}: {e}", py.display()))?;
        if !out.status.success() {
            return Err(format!(
                "the PyTorch reference failed: {}",
                String::from_utf8_lossy(&out.stderr)
            ));
        }
        print!("{}", String::from_utf8_lossy(&out.stdout));
    }
    Ok(())
}
