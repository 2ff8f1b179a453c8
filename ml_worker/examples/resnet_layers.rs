//! Times each convolution of ResNet18 at the paper's 96×128 crop, as the estimator's passes run
//! them (eval BatchNorm, residual and ReLU in the epilogue), and prints GFLOP/s per layer.
//!
//! `RAYON_NUM_THREADS=1 cargo run --release -p ml_worker --example resnet_layers` gives the
//! figures of one thread (as each camera's pass gets in the estimator); the default uses every
//! core. `KERNELS=avx2` (or avx512, portable, library) forces a kernel set.

use std::time::Instant;

use candle_core::{Device, Tensor};
use ml_worker::nn::layers::conv2d::GemmConv2d;

/// One convolution shape: (C_in, C_out, k, stride, padding, H, W, how many in the trunk).
type Layer = (usize, usize, usize, usize, usize, usize, usize, usize);

fn main() {
    let kernels = ml_worker::nn::kernel_set::KernelSet::force_from_env("KERNELS").expect("KERNELS");
    println!("{}", kernels.describe());
    // On a pool thread, as the passes run: a product called from outside the pool pays a
    // cross-thread wake-up (tens of µs in this VM) that the trunk's own calls never see.
    rayon::ThreadPoolBuilder::new()
        .build()
        .expect("thread pool")
        .install(time_layers);
}

fn time_layers() {
    let layers: &[Layer] = &[
        (3, 64, 7, 2, 3, 96, 128, 1),
        (64, 64, 3, 1, 1, 24, 32, 4),
        (64, 128, 3, 2, 1, 24, 32, 1),
        (64, 128, 1, 2, 0, 24, 32, 1),
        (128, 128, 3, 1, 1, 12, 16, 3),
        (128, 256, 3, 2, 1, 12, 16, 1),
        (128, 256, 1, 2, 0, 12, 16, 1),
        (256, 256, 3, 1, 1, 6, 8, 3),
        (256, 512, 3, 2, 1, 6, 8, 1),
        (256, 512, 1, 2, 0, 6, 8, 1),
        (512, 512, 3, 1, 1, 3, 4, 3),
    ];
    let dev = Device::Cpu;
    let mut total = 0.0;
    println!("layer                       ms/conv   GFLOP/s  count");
    // An argument such as `1×1/2` keeps only the layers whose label contains it (for perf).
    let only = std::env::args().nth(1);
    for &(ci, co, k, s, p, h, w, count) in layers {
        let label = format!("{ci:>4}→{co:<4} {k}×{k}/{s} at {h:>3}×{w:<3}");
        if only.as_ref().is_some_and(|o| !label.contains(o.as_str())) {
            continue;
        }
        let weight = Tensor::randn(0f32, 0.05, (co, ci, k, k), &dev).expect("weight");
        let conv = GemmConv2d::new(weight, s, p).expect("conv");
        let x = Tensor::randn(0f32, 1.0, (1, ci, h, w), &dev).expect("input");
        let scale = vec![1.0f32; co];
        let shift = vec![0.0f32; co];
        let run = || {
            conv.forward_fused(&x, Some((&scale, &shift)), None, true)
                .expect("forward")
        };
        for _ in 0..5 {
            run();
        }
        let reps: usize = std::env::var("REPS")
            .ok()
            .and_then(|r| r.parse().ok())
            .unwrap_or(50);
        let t = Instant::now();
        for _ in 0..reps {
            std::hint::black_box(run());
        }
        let ms = t.elapsed().as_secs_f64() * 1e3 / reps as f64;
        let (ho, wo) = ((h + 2 * p - k) / s + 1, (w + 2 * p - k) / s + 1);
        let flops = 2.0 * (co * ci * k * k * ho * wo) as f64;
        println!("{label}  {ms:>7.3}  {:>8.1}  ×{count}", flops / ms / 1e6);
        total += ms * count as f64;
    }
    println!("all convolutions of one pass: {total:.2} ms");
}
