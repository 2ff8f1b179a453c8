//! One training step of each network against PyTorch (fixtures from
//! `tools/make_training_fixtures.py`): the loss and the gradient of every parameter within 1e-4.

use std::collections::HashMap;
use std::path::Path;

use candle_core::{DType, Device, Tensor};
use dlo_train::batch::PolicyBatch;
use dlo_train::graph::estimator_net::{EstimatorNet, EstimatorShape};
use dlo_train::graph::policy_net::{PolicyNet, PolicyShape};
use dlo_train::params::Params;
use dlo_train::policy::denoising_loss;
use ml_worker::nn::models::estimator_net::Pooling;
use ml_worker::nn::models::unet1d::UNetSpec;
use ml_worker::schedulers::NoiseSchedule;

fn fixture(name: &str) -> HashMap<String, Tensor> {
    let p = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures")
        .join(name);
    candle_core::safetensors::load(p, &Device::Cpu).unwrap()
}

fn params_of(f: &HashMap<String, Tensor>) -> HashMap<String, Tensor> {
    f.iter()
        .filter_map(|(k, v)| k.strip_prefix("param.").map(|n| (n.to_string(), v.clone())))
        .collect()
}

fn values(t: &Tensor) -> Vec<f32> {
    t.to_dtype(DType::F32)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap()
}

/// Compares every `grad.<name>` of the fixture with the gradient of the same parameter.
fn check_gradients(
    f: &HashMap<String, Tensor>,
    params: &Params,
    grads: &candle_core::backprop::GradStore,
) {
    let vars: HashMap<String, candle_core::Var> = params.vars().into_iter().collect();
    let mut checked = 0;
    let mut worst = (0f32, String::new());
    for (k, want) in f {
        let Some(name) = k.strip_prefix("grad.") else {
            continue;
        };
        let var = vars
            .get(name)
            .unwrap_or_else(|| panic!("the graph has no parameter {name}"));
        let got = grads
            .get(var.as_tensor())
            .unwrap_or_else(|| panic!("no gradient for {name}"));
        assert_eq!(got.dims(), want.dims(), "{name}");
        for (a, b) in values(got).iter().zip(values(want)) {
            let d = (a - b).abs();
            if d > worst.0 {
                worst = (d, name.to_string());
            }
        }
        checked += 1;
    }
    assert!(checked > 20, "only {checked} gradients in the fixture");
    assert!(
        worst.0 < 1e-4,
        "gradient of {} differs by {}",
        worst.1,
        worst.0
    );
    // Every trainable parameter of the graph was checked.
    assert_eq!(
        checked,
        vars.len(),
        "the graph has parameters the fixture lacks"
    );
}

#[test]
fn policy_step_matches_pytorch() {
    let f = fixture("policy_step.safetensors");
    let params = Params::with_initial(params_of(&f), 0);
    let net = PolicyNet::new(
        &params,
        PolicyShape {
            cameras: 1,
            state_dim: 7,
            env_dim: 7,
            n_obs_steps: 2,
            resnet_width: 4,
            group_size: 4,
            crop_hw: (20, 28),
            unet: UNetSpec {
                input_dim: 7,
                global_cond_dim: 0,
                down_dims: vec![8, 16, 32],
                kernel_size: 5,
                n_groups: 8,
                step_embed_dim: 16,
            },
        },
    )
    .unwrap();
    let batch = PolicyBatch {
        state: f["input.state"].clone(),
        images: vec![f["input.images"].clone()],
        env: Some(f["input.env"].clone()),
        action: f["input.actions"].clone(),
    };
    let t: Vec<u32> = f["input.timesteps"]
        .to_vec1::<i64>()
        .unwrap()
        .iter()
        .map(|&v| v as u32)
        .collect();
    let schedule = NoiseSchedule::squaredcos_cap_v2(100);
    let loss = denoising_loss(&net, &schedule, &batch, &t, &f["input.noise"]).unwrap();
    let want = values(&f["loss"])[0];
    let got = loss.to_scalar::<f32>().unwrap();
    assert!((got - want).abs() < 1e-4, "loss {got} vs PyTorch {want}");
    let grads = loss.backward().unwrap();
    check_gradients(&f, &params, &grads);
}

#[test]
fn estimator_step_matches_pytorch() {
    let f = fixture("estimator_step.safetensors");
    let params = Params::with_initial(params_of(&f), 0);
    let net = EstimatorNet::new(
        &params,
        EstimatorShape {
            cameras: 2,
            resnet_width: 4,
            group_size: 16,
            projection: Some(6),
            joint_dim: 7,
            joint_feature: 8,
            hidden: 8,
            attention: 4,
            classifier: 8,
            materials: 4,
            pooling: Pooling::Attention,
            dropout: 0.0,
        },
    )
    .unwrap();
    let images = vec![f["input.images.0"].clone(), f["input.images.1"].clone()];
    let frames = net.frame_features(&images, &f["input.joints"]).unwrap();
    let out = net.classify(&frames, None).unwrap();
    let d = values(&out.logits)
        .iter()
        .zip(values(&f["logits"]))
        .map(|(a, b)| (a - b).abs())
        .fold(0f32, f32::max);
    assert!(d < 1e-4, "logits differ by {d}");
    let labels: Vec<u32> = f["input.labels"]
        .to_vec1::<i64>()
        .unwrap()
        .iter()
        .map(|&v| v as u32)
        .collect();
    let loss = EstimatorNet::loss(&out.logits, &labels).unwrap();
    let want = values(&f["loss"])[0];
    let got = loss.to_scalar::<f32>().unwrap();
    assert!((got - want).abs() < 1e-4, "loss {got} vs PyTorch {want}");
    let grads = loss.backward().unwrap();
    check_gradients(&f, &params, &grads);
}
