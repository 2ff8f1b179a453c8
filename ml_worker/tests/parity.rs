//! Parity with the PyTorch reference: the fixtures in `tests/fixtures` were written by
//! `tools/make_policy_fixtures.py` (torch 2.15 and diffusers 0.11.1 on the CPU, f32) from reference
//! modules that follow `docs/policy.md`; every stage must match to 1e-4.

use std::path::PathBuf;

use candle_core::Tensor;
use ml_worker::checkpoint::{lerobot, load_safetensors, rmb};
use ml_worker::image::RgbImage;
use ml_worker::nn::models::estimator_net::EstimatorNet;
use ml_worker::nn::models::unet1d::sinusoidal_embedding;
use ml_worker::normalize::ImageNorm;
use ml_worker::policy::{CameraInput, Inpaint, ObsStep};
use ml_worker::schedulers::{Ddpm, NoiseSchedule, Sampler};
use ml_worker::weights::TensorStore;

const TOL: f32 = 1e-4;

fn fixtures() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures")
}

fn expected(name: &str) -> TensorStore {
    load_safetensors(&fixtures().join(name)).expect("fixture")
}

fn f32s(t: &Tensor) -> Vec<f32> {
    t.flatten_all().unwrap().to_vec1::<f32>().unwrap()
}

fn f64s(t: &Tensor) -> Vec<f64> {
    t.to_dtype(candle_core::DType::F64)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1::<f64>()
        .unwrap()
}

#[track_caller]
fn assert_close(what: &str, got: &[f32], want: &[f32], tol: f32) {
    assert_eq!(got.len(), want.len(), "{what}: length");
    let (i, d) = got
        .iter()
        .zip(want)
        .map(|(a, b)| (a - b).abs())
        .enumerate()
        .fold((0, 0f32), |m, (i, d)| if d > m.1 { (i, d) } else { m });
    assert!(
        d <= tol,
        "{what}: max |Δ| {d:e} at {i} (got {}, want {})",
        got[i],
        want[i]
    );
}

fn image(store: &TensorStore, key: &str) -> RgbImage {
    let t = store.get_raw(key).expect("image");
    let (h, w, _) = t.dims3().unwrap();
    let data = t.flatten_all().unwrap().to_vec1::<u8>().unwrap();
    RgbImage::new(w, h, data).unwrap()
}

/// A fixture's state row (the checkpoint's units: gripper in Robotiq register units 0–255) in
/// the runtime's units (gripper as a fraction of the stroke), as the worker observes it.
fn runtime_joints(spec: &ml_worker::policy::PolicySpec, row: &[f64]) -> Vec<f64> {
    let mut j = row.to_vec();
    j[6] = spec.gripper.to_fraction(j[6]);
    j
}

/// An action row of the runtime (gripper fraction) in the checkpoint's units, to compare with
/// the reference.
fn checkpoint_action(spec: &ml_worker::policy::PolicySpec, row: &[f64]) -> Vec<f64> {
    let mut a = row.to_vec();
    a[6] = spec.gripper.from_fraction(a[6]);
    a
}

fn rmb_steps(
    policy: &ml_worker::policy::DiffusionPolicy,
    exp: &TensorStore,
) -> (Vec<ObsStep>, Vec<Vec<Tensor>>) {
    let spec = policy.spec();
    let state = f64s(&exp.get_raw("state_raw").unwrap());
    let material = f32s(&exp.get_any("material").unwrap());
    let task = f32s(&exp.get_any("task").unwrap());
    let mut crops = vec![];
    let steps = (0..2)
        .map(|s| {
            let cams: Vec<Tensor> = (0..2)
                .map(|c| {
                    image(exp, &format!("image.{}", 2 * s + c))
                        .to_tensor(spec.image_size, spec.crop_hw, &spec.image_norm[c])
                        .unwrap()
                })
                .collect();
            crops.push(cams.clone());
            ObsStep {
                joints: runtime_joints(spec, &state[s * 7..(s + 1) * 7]),
                material: material[s * 4..(s + 1) * 4].to_vec(),
                task: task[s * 3..(s + 1) * 3].to_vec(),
                cameras: cams.into_iter().map(CameraInput::Image).collect(),
            }
        })
        .collect();
    (steps, crops)
}

#[test]
fn rmb_checkpoint_matches_pytorch_at_every_stage_of_ddim() {
    let dir = fixtures().join("rmb");
    let policy = rmb::load(&dir).expect("RMB checkpoint loads");
    let exp = expected("rmb_expected.safetensors");
    let spec = policy.spec();
    assert_eq!(spec.cameras(), vec!["front", "hand"]);
    assert_eq!(spec.crop_hw, (96, 128));
    assert_eq!(spec.unet.global_cond_dim, 2 * (7 + 4 + 3 + 64 * 2));
    assert!((spec.action_dt - 0.06).abs() < 1e-12, "skip 3 × 0.02 s");
    assert_eq!(
        spec.gripper,
        ml_worker::inputs::GripperScale::Register,
        "the fixture's gripper statistics reach 255: RMB's register units"
    );
    assert_eq!(
        policy.sampler().timesteps(),
        &[84, 72, 60, 48, 36, 24, 12, 0]
    );
    let (steps, crops) = rmb_steps(&policy, &exp);
    // Image preparation: [-1, 1] and the center crop (top 12, left 16).
    for (c, cam) in ["front", "hand"].iter().enumerate() {
        let want = exp.get_any(&format!("crop.{cam}")).unwrap();
        for s in 0..2 {
            assert_close(
                &format!("crop {cam} step {s}"),
                &f32s(&crops[s][c]),
                &f32s(&want.get(s).unwrap()),
                1e-6,
            );
            let f = policy.encode(c, &crops[s][c]).unwrap();
            let wf = exp.get_any(&format!("features.{cam}")).unwrap();
            assert_close(
                &format!("features {cam} step {s}"),
                &f32s(&f),
                &f32s(&wf.get(s).unwrap()),
                TOL,
            );
        }
    }
    let noise = f32s(&exp.get_any("noise").unwrap());
    let pred = policy.predict(&steps, &noise, None, true).unwrap();
    assert_close(
        "global condition",
        &pred.global_cond,
        &f32s(&exp.get_any("global_cond").unwrap()),
        TOL,
    );
    for (i, &t) in policy.sampler().timesteps().iter().enumerate() {
        let temb = policy.unet().step_embedding(t, 1).unwrap();
        assert_close(
            &format!("step embedding t={t}"),
            &f32s(&temb),
            &f32s(&exp.get_any(&format!("ddim.temb.{i}")).unwrap()),
            TOL,
        );
        assert_close(
            &format!("ε at t={t}"),
            &pred.eps_trace[i],
            &f32s(&exp.get_any(&format!("ddim.eps.{i}")).unwrap()),
            TOL,
        );
        assert_close(
            &format!("x after t={t}"),
            &pred.x_trace[i],
            &f32s(&exp.get_any(&format!("ddim.x.{i}")).unwrap()),
            TOL,
        );
    }
    assert_close(
        "normalised actions",
        &pred.sample[7..7 * 9],
        &f32s(&exp.get_any("ddim.actions_norm").unwrap()),
        TOL,
    );
    // Physical actions: the normalised tolerance scaled by each dimension's half range.
    let want = f64s(&exp.get_raw("ddim.actions").unwrap());
    let ranges = match &spec.action_norm {
        ml_worker::normalize::Normalizer::Limits { range, .. } => range.clone(),
        other => panic!("{other:?}"),
    };
    for (k, row) in pred.actions.iter().enumerate() {
        let row = checkpoint_action(spec, row);
        for d in 0..7 {
            let tol = TOL as f64 * ranges[d] / 2.0 + 1e-9;
            let delta = (row[d] - want[k * 7 + d]).abs();
            assert!(
                delta <= tol,
                "action {k}[{d}]: {} vs {}",
                row[d],
                want[k * 7 + d]
            );
        }
    }
}

#[test]
fn schedule_and_sinusoidal_embedding_match_the_reference_values() {
    let exp = expected("rmb_expected.safetensors");
    let s = NoiseSchedule::squaredcos_cap_v2(100);
    assert_close(
        "alphas_cumprod",
        &s.alphas_cumprod,
        &f32s(&exp.get_any("alphas_cumprod").unwrap()),
        1e-7,
    );
    // The reference values of the schedule and the embedding (diffusers 0.11.1).
    assert!((s.betas[0] - 6.312_816e-4).abs() < 1e-10);
    assert!((s.betas[99] - 0.999).abs() < 1e-7);
    assert!((s.alphas_cumprod[99] - 2.4285407e-7).abs() < 1e-12);
    let e = sinusoidal_embedding(84, 128);
    assert_close(
        "sinusoidal(84)",
        &e,
        &f32s(&exp.get_any("sinusoidal.84.128").unwrap()),
        1e-5,
    );
    assert!((e[0] - 0.7331903).abs() < 1e-5 && (e[64] + 0.6800235).abs() < 1e-5);
}

#[test]
fn inpainting_holds_the_prefix_and_matches_pytorch() {
    let policy = rmb::load(&fixtures().join("rmb")).unwrap();
    let exp = expected("rmb_expected.safetensors");
    let (steps, _) = rmb_steps(&policy, &exp);
    let noise = f32s(&exp.get_any("noise").unwrap());
    let prefix_n = f32s(&exp.get_any("inpaint.prefix").unwrap());
    // The API takes physical actions; the fixture's prefix is normalised.
    let rows: Vec<Vec<f64>> = prefix_n
        .chunks(7)
        .map(|r| policy.spec().action_from_normalized(r))
        .collect();
    let pred = policy
        .predict(
            &steps,
            &noise,
            Some(&Inpaint {
                start: 1,
                actions: rows.clone(),
            }),
            false,
        )
        .unwrap();
    assert_close(
        "inpainted sample",
        &pred.sample,
        &f32s(&exp.get_any("inpaint.x").unwrap()),
        TOL,
    );
    for (k, r) in rows.iter().enumerate() {
        for d in 0..7 {
            assert!((pred.actions[k][d] - r[d]).abs() < 1e-4 * (1.0 + r[d].abs()));
        }
    }
}

#[test]
fn ddpm_with_injected_noise_matches_pytorch_over_100_steps() {
    let mut policy = rmb::load(&fixtures().join("rmb")).unwrap();
    let exp = expected("rmb_expected.safetensors");
    policy.set_sampler(Sampler::Ddpm(Ddpm::new(
        NoiseSchedule::squaredcos_cap_v2(100),
        100,
        true,
    )));
    assert_eq!(policy.sampler().timesteps()[0], 99);
    let (steps, _) = rmb_steps(&policy, &exp);
    let mut noise = f32s(&exp.get_any("noise").unwrap());
    let zs = f32s(&exp.get_any("ddpm.noise").unwrap());
    noise.extend_from_slice(&zs[..99 * 112]); // steps t = 99 … 1 draw noise; t = 0 does not
    let pred = policy.predict(&steps, &noise, None, true).unwrap();
    assert_close(
        "x after t=99",
        &pred.x_trace[0],
        &f32s(&exp.get_any("ddpm.x.0").unwrap()),
        TOL,
    );
    assert_close(
        "final sample",
        &pred.sample,
        &f32s(&exp.get_any("ddpm.x.final").unwrap()),
        TOL,
    );
}

#[test]
fn lerobot_checkpoint_matches_pytorch() {
    let policy = lerobot::load(&fixtures().join("lerobot")).expect("LeRobot checkpoint loads");
    let exp = expected("lerobot_expected.safetensors");
    let spec = policy.spec();
    assert_eq!(spec.cameras(), vec!["front"]);
    let state = f64s(&exp.get_raw("state_raw").unwrap());
    let steps: Vec<ObsStep> = (0..2)
        .map(|s| ObsStep {
            joints: runtime_joints(spec, &state[s * 7..(s + 1) * 7]),
            material: vec![],
            task: vec![],
            cameras: vec![CameraInput::Image(
                image(&exp, &format!("image.{s}"))
                    .to_tensor(spec.image_size, spec.crop_hw, &spec.image_norm[0])
                    .unwrap(),
            )],
        })
        .collect();
    let noise = f32s(&exp.get_any("noise").unwrap());
    let pred = policy.predict(&steps, &noise, None, false).unwrap();
    assert_close(
        "global condition",
        &pred.global_cond,
        &f32s(&exp.get_any("global_cond").unwrap()),
        TOL,
    );
    let want = f64s(&exp.get_raw("actions").unwrap());
    for (k, row) in pred.actions.iter().enumerate() {
        let row = checkpoint_action(spec, row);
        for d in 0..7 {
            let w = want[k * 7 + d];
            assert!(
                (row[d] - w).abs() <= 2e-4 * (1.0 + w.abs()),
                "action {k}[{d}]: {} vs {w}",
                row[d]
            );
        }
    }
}

/// Observation `i`'s two camera images of the estimator fixture, prepared as the estimator
/// takes them.
fn estimator_images(exp: &TensorStore, i: usize) -> Vec<Tensor> {
    (0..2)
        .map(|c| {
            image(exp, &format!("image.{i}.{c}"))
                .to_tensor((160, 120), (96, 128), &ImageNorm::IMAGENET)
                .unwrap()
        })
        .collect()
}

#[test]
fn estimator_matches_pytorch_per_frame_and_per_window() {
    let store = load_safetensors(&fixtures().join("estimator/estimator.safetensors")).unwrap();
    let est = EstimatorNet::load(&store.pp("")).expect("estimator loads");
    assert_eq!(est.cameras(), 2);
    assert_eq!(est.materials(), 4);
    let exp = expected("estimator_expected.safetensors");
    let mut frames = vec![];
    for i in 0..12 {
        let imgs = estimator_images(&exp, i);
        let joints = exp.get_any(&format!("joints.{i}")).unwrap();
        let f = est.frame_features(&imgs, &joints).unwrap();
        assert_close(
            &format!("frame {i}"),
            &f32s(&f),
            &f32s(&exp.get_any(&format!("frame.{i}")).unwrap()),
            TOL,
        );
        frames.push(f);
    }
    for start in [0usize, 2] {
        let e = est.classify(&frames[start..start + 10]).unwrap();
        assert_close(
            &format!("probabilities from frame {start}"),
            &e.probabilities,
            &f32s(&exp.get_any(&format!("probs.{start}")).unwrap()),
            TOL,
        );
        assert_close(
            &format!("pooled from frame {start}"),
            &e.pooled,
            &f32s(&exp.get_any(&format!("pooled.{start}")).unwrap()),
            TOL,
        );
        assert!((e.probabilities.iter().sum::<f32>() - 1.0).abs() < 1e-5);
    }
    let e = est.classify(&frames[..3]).unwrap();
    assert_close(
        "short window",
        &e.probabilities,
        &f32s(&exp.get_any("probs.short").unwrap()),
        TOL,
    );
}

/// The estimator as the worker runs it, one observation at a time (each frame encoded once,
/// the LSTM over the kept frames run beside the encoders): after 10 observations its window is
/// frames 0–9, after 12 frames 2–11, and it gives the whole-window classification of those
/// exactly, and PyTorch's to 1e-4.
#[test]
fn the_running_estimator_gives_the_whole_window_classification() {
    let dir = fixtures().join("estimator");
    let mut running = ml_worker::estimator::MaterialEstimator::load(&dir).expect("loads");
    let store = load_safetensors(&dir.join("estimator.safetensors")).unwrap();
    let est = EstimatorNet::load(&store.pp("")).unwrap();
    let exp = expected("estimator_expected.safetensors");
    let mut frames = vec![];
    for i in 0..12 {
        let imgs = estimator_images(&exp, i);
        let joints: Vec<f64> = f32s(&exp.get_any(&format!("joints.{i}")).unwrap())
            .iter()
            .map(|v| *v as f64)
            .collect();
        let jt = exp.get_any(&format!("joints.{i}")).unwrap();
        frames.push(est.frame_features(&imgs, &jt).unwrap());
        let got = running.update(&imgs, &joints).unwrap();
        // The window so far, the first frame standing in for the missing older ones.
        let window: Vec<Tensor> = (0..10)
            .map(|k: usize| frames[(i + k + 1).saturating_sub(10)].clone())
            .collect();
        let whole = est.classify(&window).unwrap();
        assert_eq!(got.probabilities, whole.probabilities, "observation {i}");
        assert_eq!(got.pooled, whole.pooled, "observation {i}");
        if i == 9 || i == 11 {
            assert_close(
                &format!("running window after observation {i}"),
                &got.probabilities,
                &f32s(&exp.get_any(&format!("probs.{}", i - 9)).unwrap()),
                TOL,
            );
        }
    }
}

/// A RoboManipBaselines checkpoint from before 2025-04-01, as the trainer wrote it then:
/// statistics without `norm_config` (gaussian), no `crop_shape` (so images in [0, 1], whole),
/// scheduler `ddpm` without `num_inference_steps` (all 100 training steps). The real loader
/// reads each of these from the metadata and the actions match PyTorch's.
#[test]
fn an_older_rmb_checkpoint_with_gaussian_statistics_and_ddpm_matches_pytorch() {
    let policy = rmb::load(&fixtures().join("rmb_legacy")).expect("older checkpoint loads");
    let exp = expected("rmb_legacy_expected.safetensors");
    let spec = policy.spec();
    assert_eq!(
        spec.image_norm,
        vec![ImageNorm::ZERO_ONE],
        "images in [0, 1]"
    );
    assert_eq!(spec.crop_hw, (120, 160), "no crop");
    assert_eq!(
        policy.sampler().timesteps().len(),
        100,
        "DDPM over 100 steps"
    );
    assert_eq!(policy.sampler().timesteps()[0], 99);
    let state = f64s(&exp.get_raw("state_raw").unwrap());
    let material = f32s(&exp.get_any("material").unwrap());
    let task = f32s(&exp.get_any("task").unwrap());
    let steps: Vec<ObsStep> = (0..2)
        .map(|s| ObsStep {
            joints: runtime_joints(spec, &state[s * 7..(s + 1) * 7]),
            material: material[s * 4..(s + 1) * 4].to_vec(),
            task: task[s * 3..(s + 1) * 3].to_vec(),
            cameras: vec![CameraInput::Image(
                image(&exp, &format!("image.{s}"))
                    .to_tensor(spec.image_size, spec.crop_hw, &spec.image_norm[0])
                    .unwrap(),
            )],
        })
        .collect();
    let (gc, _) = policy.global_condition(&steps).unwrap();
    assert_close(
        "global condition (gaussian state, [0, 1] images)",
        &gc,
        &f32s(&exp.get_any("global_cond").unwrap()),
        TOL,
    );
    let mut noise = f32s(&exp.get_any("noise").unwrap());
    let zs = f32s(&exp.get_any("ddpm.noise").unwrap());
    noise.extend_from_slice(&zs[..99 * 112]);
    let pred = policy.predict(&steps, &noise, None, false).unwrap();
    assert_close(
        "final sample",
        &pred.sample,
        &f32s(&exp.get_any("ddpm.x.final").unwrap()),
        TOL,
    );
    let want = f64s(&exp.get_raw("ddpm.actions").unwrap());
    let got: Vec<f64> = pred
        .actions
        .iter()
        .flat_map(|r| checkpoint_action(spec, r))
        .collect();
    assert_eq!(got.len(), want.len());
    for (i, (g, w)) in got.iter().zip(&want).enumerate() {
        // std · y + mean: a 1e-4 sample tolerance times the largest std (70, the gripper).
        assert!((g - w).abs() < 1e-2, "action {i}: {g} vs {w}");
    }
}

/// One observation step of a one-camera fixture, the state given in the checkpoint's units.
fn one_camera_step(
    spec: &ml_worker::policy::PolicySpec,
    exp: &TensorStore,
    s: usize,
    joints: Vec<f64>,
    material: Vec<f32>,
    task: Vec<f32>,
) -> ObsStep {
    ObsStep {
        joints: runtime_joints(spec, &joints),
        material,
        task,
        cameras: vec![CameraInput::Image(
            image(exp, &format!("image.{s}"))
                .to_tensor(spec.image_size, spec.crop_hw, &spec.image_norm[0])
                .unwrap(),
        )],
    }
}

#[track_caller]
fn assert_actions(spec: &ml_worker::policy::PolicySpec, got: &[Vec<f64>], want: &[f64]) {
    for (k, row) in got.iter().enumerate() {
        let row = checkpoint_action(spec, row);
        for d in 0..7 {
            let w = want[k * 7 + d];
            // A 2e-4 normalised tolerance scaled by the dimension's range (255 for the gripper).
            let scale = if d == 6 { 255.0 } else { 1.0 };
            assert!(
                (row[d] - w).abs() <= 2e-4 * scale * (1.0 + w.abs() / scale),
                "action {k}[{d}]: {} vs {w}",
                row[d]
            );
        }
    }
}

/// One inference on `steps` from the fixture's noise: its global condition and its actions
/// (compared in the checkpoint's units) match the reference's.
#[track_caller]
fn assert_inference_matches(
    policy: &ml_worker::policy::DiffusionPolicy,
    exp: &TensorStore,
    steps: &[ObsStep],
) -> ml_worker::policy::Prediction {
    let noise = f32s(&exp.get_any("noise").unwrap());
    let pred = policy.predict(steps, &noise, None, false).unwrap();
    assert_close(
        "global condition",
        &pred.global_cond,
        &f32s(&exp.get_any("global_cond").unwrap()),
        TOL,
    );
    assert_actions(
        policy.spec(),
        &pred.actions,
        &f64s(&exp.get_raw("actions").unwrap()),
    );
    pred
}

/// RMB trained unchanged on the method: one 14-value `state` whose recorded keys say it holds
/// the joints, the gripper (register units), the material and the task.
#[test]
fn an_rmb_state_of_joints_gripper_material_and_task_is_mapped_from_its_keys_and_matches_pytorch() {
    let policy = rmb::load(&fixtures().join("rmb_state14")).expect("loads");
    let spec = policy.spec();
    let lines = spec.describe_inputs();
    assert!(
        lines[0].contains("`state` (14) = joints 6 + gripper 1 + material 4 + task 3")
            && lines[0].contains("recorded state keys"),
        "{lines:?}"
    );
    assert!(
        lines.last().unwrap().contains("Robotiq register units"),
        "{lines:?}"
    );
    assert!(spec.uses(dlo_config::StatePart::Material) && spec.uses(dlo_config::StatePart::Task));
    let exp = expected("rmb_state14_expected.safetensors");
    let state = f64s(&exp.get_raw("state_raw").unwrap());
    // The state row is [joints 6, gripper, material 4, task 3]: the step carries each part.
    let steps: Vec<ObsStep> = (0..2)
        .map(|s| {
            let row = &state[s * 14..(s + 1) * 14];
            let material = row[7..11].iter().map(|&v| v as f32).collect();
            let task = row[11..14].iter().map(|&v| v as f32).collect();
            one_camera_step(spec, &exp, s, row[..7].to_vec(), material, task)
        })
        .collect();
    let pred = assert_inference_matches(&policy, &exp, &steps);
    for row in &pred.actions {
        assert!(
            (0.0..=1.0).contains(&row[6]),
            "the runtime sees the gripper as a fraction: {row:?}"
        );
    }
}

/// LeRobot conditions on `observation.environment_state` after the cameras: here the material
/// probabilities and the task one-hot, normalised by their statistics.
#[test]
fn a_lerobot_environment_state_of_material_and_task_is_conditioned_after_the_cameras() {
    let policy = lerobot::load(&fixtures().join("lerobot_env")).expect("loads");
    let spec = policy.spec();
    let lines = spec.describe_inputs();
    assert_eq!(lines.len(), 4, "{lines:?}");
    assert!(
        lines[0].contains("`observation.state` (7) = joints 6 + gripper 1"),
        "{lines:?}"
    );
    assert!(lines[1].contains("camera front"), "{lines:?}");
    assert!(
        lines[2].contains("`observation.environment_state` (7) = material 4 + task 3"),
        "{lines:?}"
    );
    let exp = expected("lerobot_env_expected.safetensors");
    let state = f64s(&exp.get_raw("state_raw").unwrap());
    let env = f32s(&exp.get_any("env_state").unwrap());
    let steps: Vec<ObsStep> = (0..2)
        .map(|s| {
            let e = &env[s * 7..(s + 1) * 7];
            one_camera_step(
                spec,
                &exp,
                s,
                state[s * 7..(s + 1) * 7].to_vec(),
                e[..4].to_vec(),
                e[4..].to_vec(),
            )
        })
        .collect();
    assert_inference_matches(&policy, &exp, &steps);
}

/// `[worker] state_layout` and `gripper_units` override what the checkpoint says, and a layout
/// of the wrong width is refused naming both widths.
#[test]
fn a_configured_layout_and_gripper_units_override_detection_and_a_wrong_width_is_refused() {
    use dlo_config::{GripperUnits, StatePart::*};
    use ml_worker::inputs::{GripperScale, InputOptions};
    let dir = fixtures().join("rmb_state14");
    let options = InputOptions {
        state_layout: vec![Joints, Gripper, Task, Material],
        gripper_units: GripperUnits::Fraction,
    };
    let policy = rmb::load_with(&dir, &options).expect("loads");
    let lines = policy.spec().describe_inputs();
    assert!(
        lines[0].contains("joints 6 + gripper 1 + task 3 + material 4")
            && lines[0].contains("worker.state_layout"),
        "{lines:?}"
    );
    assert_eq!(policy.spec().gripper, GripperScale::Fraction);
    let bad = InputOptions {
        state_layout: vec![Joints, Gripper],
        ..InputOptions::default()
    };
    let e = rmb::load_with(&dir, &bad).unwrap_err().to_string();
    assert!(
        e.contains("joints 6 + gripper 1 = 7 values") && e.contains("state has 14"),
        "{e}"
    );
}

/// The paper's estimator ablations, run as the worker runs them (one observation at a time):
/// `last` and `mean` pooling instead of attention, and a Linear after the ResNet that narrows
/// the LSTM's input. Each frame's LSTM input and each step's probabilities and pooled feature
/// match PyTorch's.
#[test]
fn the_estimator_ablations_load_and_match_pytorch_step_by_step() {
    use ml_worker::nn::models::estimator_net::Pooling;
    for (name, pooling, camera_width) in [
        ("estimator_last_proj", Pooling::Last, 8),
        ("estimator_mean", Pooling::Mean, 32),
    ] {
        let dir = fixtures().join(name);
        let mut running = ml_worker::estimator::MaterialEstimator::load(&dir).expect(name);
        let net = running.net().clone();
        assert_eq!(net.pooling(), pooling, "{name}");
        assert_eq!(net.camera_width(), camera_width, "{name}");
        let exp = expected(&format!("{name}_expected.safetensors"));
        for i in 0..6 {
            let img = image(&exp, &format!("image.{i}"))
                .to_tensor((160, 120), (96, 128), &ImageNorm::IMAGENET)
                .unwrap();
            let jt = exp.get_any(&format!("joints.{i}")).unwrap();
            let f = net.frame_features(std::slice::from_ref(&img), &jt).unwrap();
            assert_close(
                &format!("{name} frame {i}"),
                &f32s(&f),
                &f32s(&exp.get_any(&format!("frame.{i}")).unwrap()),
                TOL,
            );
            let joints: Vec<f64> = f32s(&jt).iter().map(|v| *v as f64).collect();
            let got = running.update(&[img], &joints).unwrap();
            assert_close(
                &format!("{name} probabilities at {i}"),
                &got.probabilities,
                &f32s(&exp.get_any(&format!("probs.{i}")).unwrap()),
                TOL,
            );
            assert_close(
                &format!("{name} pooled at {i}"),
                &got.pooled,
                &f32s(&exp.get_any(&format!("pooled.{i}")).unwrap()),
                TOL,
            );
        }
    }
}

/// Pooling the metadata names must agree with the weights: attention needs `attn.*` keys, and
/// an attention-pooled estimator is not read as `last`.
#[test]
fn an_estimator_whose_pooling_disagrees_with_its_weights_is_refused_by_name() {
    use ml_worker::nn::models::estimator_net::Pooling;
    let store = load_safetensors(&fixtures().join("estimator_mean/estimator.safetensors")).unwrap();
    let e = EstimatorNet::load_pooled(&store.pp(""), Pooling::Attention)
        .expect_err("no attn keys")
        .to_string();
    assert!(
        e.contains("no attn.* keys") && e.contains("\"pooling\""),
        "{e}"
    );
    let store = load_safetensors(&fixtures().join("estimator/estimator.safetensors")).unwrap();
    let e = EstimatorNet::load_pooled(&store.pp(""), Pooling::Last)
        .expect_err("attn keys present")
        .to_string();
    assert!(e.contains("attn.* keys"), "{e}");
    assert!(
        Pooling::parse("max")
            .unwrap_err()
            .contains("attention, last, mean")
    );
}
