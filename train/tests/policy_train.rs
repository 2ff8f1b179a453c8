//! A policy trained here is what the runtime loads: a CI-sized run whose loss falls, whose
//! checkpoint `ml_worker`'s LeRobot loader reads, and whose weights give the same condition and
//! noise prediction through the training graph and through the inference kernels. Runs repeat
//! for a seed, and a resumed run equals an uninterrupted one.

mod common;

use std::collections::HashMap;

use candle_core::{Device, Tensor};
use dlo_config::{Material, Task};
use dlo_train::batch::{PolicyBatching, policy_windows};
use dlo_train::data::{Dataset, Selection};
use dlo_train::graph::policy_net::{PolicyNet, PolicyObs};
use dlo_train::params::Params;
use dlo_train::policy::{self, Conditioning, PolicyRun, PolicyStats, PolicyTrainConfig};
use dlo_train::progress::Collected;
use ml_worker::image::RgbImage;
use ml_worker::policy::{CameraInput, ObsStep};

fn tiny(epochs: usize, conditioning: Conditioning) -> PolicyTrainConfig {
    PolicyTrainConfig {
        epochs,
        conditioning,
        batch_size: 8,
        warmup_steps: 2,
        lr: 2e-3,
        ..PolicyTrainConfig::tiny()
    }
}

fn cells() -> Vec<(Material, Task)> {
    vec![
        (Material::Cotton, Task::C),
        (Material::Silicone, Task::SV),
        (Material::ThinAcrylic, Task::SH),
    ]
}

fn values(t: &Tensor) -> Vec<f32> {
    t.flatten_all().unwrap().to_vec1::<f32>().unwrap()
}

fn max_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}

#[test]
fn a_short_run_learns_and_the_runtime_loads_and_agrees_with_it() {
    let dir = std::env::temp_dir().join(format!("dlo-train-policy-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let data = dir.join("data");
    common::write_dataset(&data, &cells(), 40, 10);
    let cfg = tiny(8, Conditioning::TaskMaterial);
    let mut progress = Collected::default();
    let summary = policy::train(
        &PolicyRun {
            data: data.clone(),
            val: None,
            out: dir.join("out"),
            resume: false,
            stop_after_epochs: None,
            config: cfg.clone(),
        },
        &mut progress,
    )
    .unwrap();
    assert_eq!(progress.epochs.len(), 8);
    let losses: Vec<f64> = progress.epochs.iter().map(|e| e.train_loss).collect();
    // The denoising loss starts near 1 (the noise's variance) and falls slowly at first; the
    // run is seeded, so this is a fixed sequence, not a chance.
    let last3 = losses[5..].iter().sum::<f64>() / 3.0;
    assert!(last3 < 0.92 * losses[0], "losses {losses:?}");
    assert!(progress.epochs.iter().all(|e| e.val_loss.is_finite()));
    assert!(summary.pretrained_model.join("config.json").exists());
    assert!(
        dir.join("out/checkpoints/last/pretrained_model/model.safetensors")
            .exists()
    );

    // The runtime loads the checkpoint as it loads LeRobot's.
    let runtime = ml_worker::checkpoint::lerobot::load(&summary.pretrained_model).unwrap();
    let spec = runtime.spec().clone();
    assert_eq!(spec.horizon, 16);
    assert_eq!(spec.cameras(), vec!["front", "hand"]);
    assert_eq!(spec.image_size, (cfg.image_size[0], cfg.image_size[1]));
    assert_eq!(spec.crop_hw, (cfg.crop_shape[0], cfg.crop_shape[1]));
    assert!((spec.action_dt - 0.1).abs() < 1e-12);

    // The same weights in the training graph.
    let weights: HashMap<String, Tensor> = candle_core::safetensors::load(
        summary.pretrained_model.join("model.safetensors"),
        &Device::Cpu,
    )
    .unwrap();
    let params = Params::with_initial(weights.clone(), 0);
    let ds = Dataset::load(&data, &Selection::default(), (32, 24)).unwrap();
    assert_eq!(ds.cameras, vec!["front", "hand"]);
    let net = PolicyNet::new(&params, policy::shape_for(&cfg, 2)).unwrap();
    // Every saved tensor was asked for by the graph (nothing extra, nothing missing).
    let asked = params.snapshot().unwrap();
    assert_eq!(
        asked.keys().collect::<Vec<_>>(),
        weights
            .keys()
            .collect::<std::collections::BTreeSet<_>>()
            .into_iter()
            .collect::<Vec<_>>()
    );

    let stats = PolicyStats::of(&ds.episodes);
    let (state_norm, action_norm, image_norm) = stats.normalizers();
    let env_norm = ml_worker::normalize::Normalizer::MinMax {
        min: vec![0.0; 7],
        max: vec![1.0; 7],
    };
    let batching = PolicyBatching {
        horizon: 16,
        n_obs: 2,
        crop_hw: (cfg.crop_shape[0], cfg.crop_shape[1]),
        state_norm: &state_norm,
        action_norm: &action_norm,
        image_norm: &image_norm,
        env: Some(Conditioning::TaskMaterial),
        env_norm: &env_norm,
    };
    let windows = policy_windows(&ds.episodes, 16, 2, 8);
    let w = windows[7];
    let batch = batching.batch(&ds.episodes, &[w], None).unwrap();
    let gc_train = net
        .global_condition(&PolicyObs {
            state: batch.state.clone(),
            images: batch.images.clone(),
            env: batch.env.clone(),
        })
        .unwrap();

    let ep = &ds.episodes[w.episode];
    let steps: Vec<ObsStep> = (0..2)
        .map(|i| {
            let f = w.frame(i, ep.len());
            ObsStep {
                joints: ep.state[f].iter().map(|&v| v as f64).collect(),
                material: Conditioning::TaskMaterial.env_state(ep.material, ep.task)[..4]
                    .iter()
                    .map(|&v| v as f32)
                    .collect(),
                task: Conditioning::Task
                    .env_state(ep.material, ep.task)
                    .iter()
                    .map(|&v| v as f32)
                    .collect(),
                cameras: (0..2)
                    .map(|c| {
                        let img: &RgbImage = &ep.images[c][f];
                        CameraInput::Image(
                            img.to_tensor(spec.image_size, spec.crop_hw, &spec.image_norm[c])
                                .unwrap(),
                        )
                    })
                    .collect(),
            }
        })
        .collect();
    let (gc_runtime, _) = runtime.global_condition(&steps).unwrap();
    let d = max_diff(&values(&gc_train), &gc_runtime);
    assert!(d < 1e-4, "global condition differs by {d}");

    let noise: Vec<f32> = (0..16 * 7)
        .map(|i| ((i * 37 % 17) as f32 - 8.0) / 5.0)
        .collect();
    let x = Tensor::from_vec(noise, (1, 16, 7), &Device::Cpu).unwrap();
    for t in [0u32, 37, 99] {
        let eps_train = net.unet().forward(&x, &[t], &gc_train).unwrap();
        let gc = Tensor::from_vec(gc_runtime.clone(), (1, gc_runtime.len()), &Device::Cpu).unwrap();
        let prepared = runtime.unet().prepare(&gc).unwrap();
        let eps_runtime = runtime.unet().forward(&x, t, &prepared).unwrap();
        let d = max_diff(&values(&eps_train), &values(&eps_runtime));
        assert!(d < 1e-4, "noise prediction at t={t} differs by {d}");
    }

    // The open-loop evaluation runs the checkpoint (found from the run's `last`) at every 4th
    // frame and scores the executed rows; the hold baseline is the dataset's own arithmetic.
    let e =
        dlo_train::policy_eval::evaluate_checkpoint(&dir.join("out/checkpoints/last"), &data, 4, 7)
            .unwrap();
    assert_eq!(
        e.checkpoint.canonicalize().unwrap(),
        summary.pretrained_model.canonicalize().unwrap()
    );
    assert_eq!(e.cells.len(), cells().len());
    let all = Dataset::load(
        &data,
        &Selection {
            include_failed: true,
            ..Selection::default()
        },
        (32, 24),
    )
    .unwrap();
    let (mut windows, mut rows, mut hold_sq) = (0, 0, [0.0f64; 7]);
    for ep in &all.episodes {
        for t in (0..ep.len()).step_by(4) {
            windows += 1;
            for i in 0..8.min(ep.len() - t) {
                rows += 1;
                for j in 0..7 {
                    hold_sq[j] += ((ep.state[t][j] - ep.action[t + i][j]) as f64).powi(2);
                }
            }
        }
    }
    assert_eq!((e.total.windows, e.total.rows), (windows, rows));
    for j in 0..7 {
        let want = (hold_sq[j] / rows as f64).sqrt();
        assert!(
            (e.total.hold_rms()[j] - want).abs() < 1e-9,
            "hold column {j}"
        );
        assert!(e.total.policy_rms()[j].is_finite());
    }
    // Seeded noise: the same figures again.
    let again = dlo_train::policy_eval::evaluate_checkpoint(&summary.pretrained_model, &data, 4, 7)
        .unwrap();
    assert_eq!(again.total, e.total);
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_resumed_run_equals_an_uninterrupted_one() {
    let dir = std::env::temp_dir().join(format!("dlo-train-resume-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let data = dir.join("data");
    common::write_dataset(&data, &cells()[..2], 30, 10);
    let run = |out: &str, stop: Option<usize>, resume: bool| {
        let mut p = Collected::default();
        policy::train(
            &PolicyRun {
                data: data.clone(),
                val: None,
                out: dir.join(out),
                resume,
                stop_after_epochs: stop,
                config: tiny(3, Conditioning::Task),
            },
            &mut p,
        )
        .unwrap();
        p
    };
    let whole = run("whole", None, false);
    let again = run("again", None, false);
    let first = run("split", Some(2), false);
    let rest = run("split", None, true);
    let losses = |p: &[&Collected]| -> Vec<f32> {
        p.iter()
            .flat_map(|c| c.steps.iter().map(|s| s.loss))
            .collect()
    };
    // Seeded: the same run twice, and the run in two slices, take the same steps.
    assert_eq!(losses(&[&whole]), losses(&[&again]));
    assert_eq!(losses(&[&whole]), losses(&[&first, &rest]));
    assert_eq!(rest.epochs.len(), 1);
    let load = |out: &str| -> HashMap<String, Tensor> {
        candle_core::safetensors::load(
            dir.join(out)
                .join("checkpoints/last/pretrained_model/model.safetensors"),
            &Device::Cpu,
        )
        .unwrap()
    };
    let (a, b) = (load("whole"), load("split"));
    for (k, t) in &a {
        assert_eq!(values(t), values(&b[k]), "{k}");
    }
    let _ = std::fs::remove_dir_all(&dir);
}
