//! The opt-in bf16 weights: the same policy gives nearly the same actions (an approximation,
//! never silently the default), and the bf16 path is really taken.

use candle_core::{Device, Tensor};
use ml_worker::policy::{CameraInput, ObsStep};
use ml_worker::synth::SyntheticModel;

fn pose7() -> [f64; 7] {
    [0.0, -1.4, 1.6, -1.8, -1.57, 0.0, 0.5]
}

#[test]
fn bf16_weights_move_the_denoised_sample_a_little_and_only_when_asked() {
    let m = SyntheticModel::tiny(5);
    let exact = m.policy(&pose7()).unwrap();
    let mut approx = exact.clone();
    approx.use_bf16_weights().unwrap();
    let (h, w) = exact.spec().crop_hw;
    let image = |seed: usize| {
        let v: Vec<f32> = (0..3 * h * w)
            .map(|i| (((i + seed) * 7919) % 255) as f32 / 127.5 - 1.0)
            .collect();
        Tensor::from_vec(v, (1, 3, h, w), &Device::Cpu).unwrap()
    };
    let n_cams = exact.spec().cameras().len();
    let steps: Vec<ObsStep> = (0..2)
        .map(|s| ObsStep {
            joints: pose7().to_vec(),
            material: vec![0.25; 4],
            task: vec![1.0, 0.0, 0.0],
            cameras: (0..n_cams)
                .map(|c| CameraInput::Image(image(10 * s + c)))
                .collect(),
        })
        .collect();
    let noise: Vec<f32> = (0..exact.sample_len())
        .map(|i| ((i * 104_729) % 1000) as f32 / 500.0 - 1.0)
        .collect();
    let a = exact.predict(&steps, &noise, None, false).unwrap();
    let again = exact.predict(&steps, &noise, None, false).unwrap();
    let b = approx.predict(&steps, &noise, None, false).unwrap();
    assert_eq!(a.sample, again.sample, "f32 is deterministic");
    let dev = a
        .sample
        .iter()
        .zip(&b.sample)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0f32, f32::max);
    assert!(dev > 0.0, "the bf16 path was taken");
    assert!(dev < 0.05, "bf16 moved the normalised sample by {dev}");
    assert!(b.sample.iter().all(|v| v.is_finite()));
}
