//! An estimator trained here is what the runtime loads: a CI-sized run whose loss falls, whose
//! checkpoint `MaterialEstimator::load` reads, and whose weights give the same probabilities
//! and pooled features through the training graph and through the runtime's window. The
//! accuracy and confusion machinery is checked on a case with a known answer.

mod common;

use std::collections::HashMap;

use candle_core::{Device, Tensor};
use dlo_config::{Material, Task};
use dlo_train::batch::{estimator_batch, estimator_windows};
use dlo_train::data::{Dataset, Selection};
use dlo_train::estimator::{self, EstimatorRun, EstimatorTrainConfig, confusion};
use dlo_train::graph::estimator_net::EstimatorNet;
use dlo_train::params::Params;
use dlo_train::progress::Collected;
use ml_worker::estimator::MaterialEstimator;
use ml_worker::normalize::ImageNorm;

#[test]
fn confusion_counts_and_accuracy_on_a_known_case() {
    let (acc, m) = confusion(&[0, 0, 1, 2, 3, 3], &[0, 1, 1, 2, 3, 0], 4);
    assert!((acc - 4.0 / 6.0).abs() < 1e-12);
    assert_eq!(m[0], vec![1, 1, 0, 0]);
    assert_eq!(m[3], vec![1, 0, 0, 1]);
    assert_eq!(m.iter().flatten().sum::<usize>(), 6);
}

#[test]
fn a_short_run_learns_and_the_runtime_loads_and_agrees_with_it() {
    let dir = std::env::temp_dir().join(format!("dlo-train-est-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let data = dir.join("data");
    let cells: Vec<(Material, Task)> = Material::ALL
        .iter()
        .flat_map(|&m| [(m, Task::C), (m, Task::SV)])
        .collect();
    common::write_dataset(&data, &cells, 24, 10);
    let cfg = EstimatorTrainConfig::tiny();
    let mut progress = Collected::default();
    let summary = estimator::train(
        &EstimatorRun {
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
    let losses: Vec<f64> = progress.epochs.iter().map(|e| e.train_loss).collect();
    assert_eq!(losses.len(), 8);
    // Seeded: a fixed sequence. The joints show the material (the test data's cue), so the
    // loss leaves ln 4 within the run.
    assert!(losses[7] < 0.6 * losses[0], "losses {losses:?}");
    for e in &progress.epochs {
        let m = e.confusion.as_ref().unwrap();
        let acc = e.val_accuracy.unwrap();
        let diag: usize = (0..4).map(|i| m[i][i]).sum();
        let all: usize = m.iter().flatten().sum();
        assert!((acc - diag as f64 / all as f64).abs() < 1e-12);
    }

    // The checkpoint evaluates on its own: every window of the dataset is counted once.
    let e = estimator::evaluate_checkpoint(&summary.checkpoint, &data, Some(1)).unwrap();
    assert_eq!(e.confusion.iter().flatten().sum::<usize>(), 8 * 24);
    assert!((0.0..=1.0).contains(&e.accuracy));

    // The runtime loads it.
    let mut runtime = MaterialEstimator::load(&summary.checkpoint).unwrap();
    assert_eq!(runtime.meta().window, cfg.window);
    assert_eq!(runtime.meta().cameras, vec!["front", "hand"]);

    // The same weights through the training graph.
    let weights: HashMap<String, Tensor> = candle_core::safetensors::load(
        summary.checkpoint.join("estimator.safetensors"),
        &Device::Cpu,
    )
    .unwrap();
    let params = Params::with_initial(weights, 0);
    let net = EstimatorNet::new(&params, estimator::shape_for(&cfg, 2).unwrap()).unwrap();
    let ds = Dataset::load(&data, &Selection::default(), (32, 24)).unwrap();
    let windows = estimator_windows(&ds.episodes, cfg.window, 1);
    // A window of real frames (0..W) of episode 3, and one reaching before its start.
    let ep = 3;
    let w = *windows
        .iter()
        .find(|w| w.episode == ep && w.start == 0)
        .unwrap();
    let crop_hw = (cfg.image_crop_size[1], cfg.image_crop_size[0]);
    let b = estimator_batch(
        &ds.episodes,
        &[w],
        cfg.window,
        crop_hw,
        &ImageNorm::MinusOneToOne,
        None,
    )
    .unwrap();
    let out = net
        .classify(&net.frame_features(&b.images, &b.joints).unwrap(), None)
        .unwrap();
    let probs: Vec<f32> = candle_nn::ops::softmax(&out.logits, 1)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap();
    let pooled: Vec<f32> = out.pooled.flatten_all().unwrap().to_vec1().unwrap();
    runtime.reset();
    let e = &ds.episodes[ep];
    let mut last = None;
    for f in 0..cfg.window {
        let images: Vec<Tensor> = (0..2)
            .map(|c| runtime.prepare(&e.images[c][f]).unwrap())
            .collect();
        let joints: Vec<f64> = e.state[f].iter().map(|&v| v as f64).collect();
        last = Some(runtime.update(&images, &joints).unwrap());
    }
    let last = last.unwrap();
    let diff = |a: &[f32], b: &[f32]| {
        a.iter()
            .zip(b)
            .map(|(x, y)| (x - y).abs())
            .fold(0.0, f32::max)
    };
    assert!(
        diff(&probs, &last.probabilities) < 1e-4,
        "{probs:?} vs {:?}",
        last.probabilities
    );
    assert!(diff(&pooled, &last.pooled) < 1e-4);
    let _ = std::fs::remove_dir_all(&dir);
}
