//! The trainer's 2-D convolution at the `sim` policy encoder's shapes (64 frames: batch 32 × 2
//! observations, 88×64 crops, ResNet width 16), forward alone and forward with backward: where
//! most of a policy training step goes. Reported, never asserted (BENCHMARKS.md).

use candle_core::{Device, Tensor, Var};
use criterion::{Criterion, criterion_group, criterion_main};
use dlo_train::graph::layers::conv2d_unfolded;

/// `(name, frames, channels in, height, width, channels out, kernel, stride, padding, input
/// needs a gradient)`.
type Layer = (
    &'static str,
    usize,
    usize,
    usize,
    usize,
    usize,
    usize,
    usize,
    usize,
    bool,
);

const LAYERS: [Layer; 6] = [
    ("stem 7x7/2", 64, 3, 64, 88, 16, 7, 2, 3, false),
    ("stage1 3x3", 64, 16, 16, 22, 16, 3, 1, 1, true),
    ("stage2 3x3/2", 64, 16, 16, 22, 32, 3, 2, 1, true),
    ("stage2 3x3", 64, 32, 8, 11, 32, 3, 1, 1, true),
    ("stage3 3x3", 64, 64, 4, 6, 64, 3, 1, 1, true),
    ("stage4 3x3", 64, 128, 2, 3, 128, 3, 1, 1, true),
];

fn bench(c: &mut Criterion) {
    let d = Device::Cpu;
    let mut group = c.benchmark_group("conv2d");
    group.sample_size(20);
    for (name, b, ci, h, w, o, k, s, p, track) in LAYERS {
        let image = Tensor::randn(0f32, 1., (b, ci, h, w), &d).unwrap();
        let tracked = Var::from_tensor(&image).unwrap();
        let x = if track {
            tracked.as_tensor().clone()
        } else {
            image
        };
        let kernel =
            Var::from_tensor(&Tensor::randn(0f32, 1., (o, ci, k, k), &d).unwrap()).unwrap();
        group.bench_function(format!("{name} forward"), |bn| {
            bn.iter(|| conv2d_unfolded(&x, kernel.as_tensor(), p, s).unwrap())
        });
        group.bench_function(format!("{name} forward+backward"), |bn| {
            bn.iter(|| {
                let y = conv2d_unfolded(&x, kernel.as_tensor(), p, s).unwrap();
                y.sum_all().unwrap().backward().unwrap()
            })
        });
    }
    group.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
