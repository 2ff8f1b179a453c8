//! Times the estimator's per-observation update and its parts (the cameras' trunks side by
//! side, the LSTM projection, the window's classification) on the model that
//! `tools/bench_policy_torch.py --write DIR` saves, and the update with and without the last
//! stage's prefetch (`MaterialEstimator::set_prefetch`).
//!
//! `cargo run --release -p ml_worker --example estimator_parts -- target/bench_model`;
//! `KERNELS=portable` (or avx512, avx2, library) forces a kernel set.

use std::time::Instant;

use candle_core::{Device, Tensor};
use ml_worker::estimator::MaterialEstimator;

fn median_ms(reps: usize, mut f: impl FnMut()) -> f64 {
    for _ in 0..3 {
        f();
    }
    let mut ts: Vec<f64> = (0..reps)
        .map(|_| {
            let t = Instant::now();
            f();
            t.elapsed().as_secs_f64() * 1e3
        })
        .collect();
    ts.sort_by(f64::total_cmp);
    ts[reps / 2]
}

fn main() {
    let kernels = ml_worker::nn::kernel_set::KernelSet::force_from_env("KERNELS").expect("KERNELS");
    println!("{}", kernels.describe());
    let dir = std::env::args()
        .nth(1)
        .unwrap_or("target/bench_model".into());
    let mut est = MaterialEstimator::load(std::path::Path::new(&dir)).expect("load estimator");
    let dev = Device::Cpu;
    let imgs: Vec<Tensor> = (0..2)
        .map(|_| Tensor::randn(0f32, 1.0, (1, 3, 96, 128), &dev).expect("image"))
        .collect();
    let joints = [0.1, -1.2, 1.0, -1.3, -1.5, 0.4, 40.0];
    let jt = Tensor::from_vec(joints.map(|v| v as f32).to_vec(), (1, 7), &dev).expect("joints");
    // The last stage's prefetch on and off, interleaved in rounds (this VM's speed drifts by
    // more than the difference within a minute).
    let mut means = [0.0; 2];
    for round in 0..16 {
        est.set_prefetch(round % 2 == 0);
        let u = median_ms(25, || {
            est.update(&imgs, &joints).expect("update");
        });
        means[round % 2] += u / 8.0;
    }
    est.set_prefetch(true);
    println!(
        "update with the last stage prefetched {:.2} ms, without {:.2} ms (means of 8 medians of 25)",
        means[0], means[1]
    );
    let reps: usize = std::env::var("REPS")
        .ok()
        .and_then(|r| r.parse().ok())
        .unwrap_or(40);
    let update = median_ms(reps, || {
        est.update(&imgs, &joints).expect("update");
    });
    let net = est.net().clone();
    let frames = median_ms(reps, || {
        net.frame_features(&imgs, &jt).expect("frame");
    });
    let f = net.frame_features(&imgs, &jt).expect("frame");
    let project = median_ms(reps, || {
        net.project(&f).expect("project");
    });
    let z = net.project(&f).expect("project");
    let window: Vec<&[f32]> = (0..10).map(|_| z.as_slice()).collect();
    let classify = median_ms(reps, || {
        net.classify_projected(&window).expect("classify");
    });
    println!(
        "update {update:.2} ms: frame features {frames:.2}, projection {project:.2}, window {classify:.2}"
    );
}
