"""Writes the ml_worker parity fixtures (ml_worker/tests/fixtures/) from the PyTorch reference modules.

    python3 -m venv /work/torchenv && /work/torchenv/bin/pip install torch==2.15.0 diffusers==0.11.1 \
        huggingface_hub==0.21.4 numpy safetensors
    /work/torchenv/bin/python tools/make_policy_fixtures.py

Everything runs on the CPU in float32 (no TF32). Written:
  rmb/policy_last.ckpt, rmb/model_meta_info.pkl   as RoboManipBaselines writes them (torch.save of the
                                                   state_dict, pickle.dump of a dict of numpy arrays)
  rmb_expected.safetensors                         inputs, injected noise and every stage's output
  lerobot/{config.json, model.safetensors, policy_preprocessor.json, policy_postprocessor.json, *.safetensors}
  lerobot_expected.safetensors
  estimator/estimator.safetensors, estimator/estimator_meta.json, estimator_expected.safetensors
  rmb_legacy/, rmb_legacy_expected.safetensors     an older RMB checkpoint: gaussian statistics, images
                                                   in [0, 1], no crop, DDPM without num_inference_steps
Widths are reduced (ResNet base width 4, U-Net [16, 32, 64]) so the files stay small.
  rmb_state14/, rmb_state14_expected.safetensors  the method trained with RMB unchanged: one 14-value state
                                                   (joints, gripper, material, task), gripper 0-255
  lerobot_env/, lerobot_env_expected.safetensors  LeRobot with observation.environment_state = material + task
  estimator_last_proj/, estimator_mean/ (+ _expected)  the estimator ablations: last-state or mean pooling
                                                   instead of attention, a projection after the ResNet
`tools/make_policy_fixtures.py legacy` (or `state14`, `lerobot_env`, `estimator_variants`) writes only that checkpoint (each has its own seed).
"""

import json
import os
import sys

import numpy as np
import torch
from diffusers import DDIMScheduler, DDPMScheduler
from safetensors.torch import save_file

sys.path.insert(0, os.path.dirname(__file__))
import policy_reference as ref  # noqa: E402
import rmb_format as fmt  # noqa: E402

torch.set_num_threads(1)
torch.manual_seed(20261214)
np.random.seed(20261214)
OUT = os.path.join(os.path.dirname(__file__), "..", "ml_worker", "tests", "fixtures")
WIDTH, GROUP_SIZE = 4, 4
DOWN, K, NG, DSED = [16, 32, 64], 5, 8, 16
H, W, CH, CW = 120, 160, 96, 128
HORIZON, TO, TA = 16, 2, 8
CAMS = ["front", "hand"]


def perturb_norms(module):
    """Non-trivial affine parameters and running statistics, so the tests see them."""
    for m in module.modules():
        if isinstance(m, (torch.nn.GroupNorm, torch.nn.BatchNorm2d)):
            with torch.no_grad():
                m.weight.copy_(1.0 + 0.2 * torch.randn_like(m.weight))
                m.bias.copy_(0.2 * torch.randn_like(m.bias))
                if isinstance(m, torch.nn.BatchNorm2d):
                    m.running_mean.copy_(0.1 * torch.randn_like(m.running_mean))
                    m.running_var.copy_(1.0 + 0.5 * torch.rand_like(m.running_var))
                    m.num_batches_tracked.fill_(1000)


def images(n):
    """Smooth colour gradients plus noise, uint8 HWC, as a camera would give after resize."""
    yy, xx = np.mgrid[0:H, 0:W]
    out = []
    for i in range(n):
        base = np.stack([(xx * (1 + i) + 3 * yy) % 256, (yy * 2 + 40 * i) % 256, (xx + yy + 17 * i) % 256], -1)
        noise = np.random.randint(-20, 21, size=base.shape)
        out.append(np.clip(base + noise, 0, 255).astype(np.uint8))
    return out


def to_tensor(img_u8):
    """uint8 HWC → float CHW in [-1, 1] (RMB's image normalisation)."""
    return torch.from_numpy(img_u8).permute(2, 0, 1).float() / 255.0 * 2.0 - 1.0


def ddim8():
    """The DDIM scheduler of RMB's default checkpoints (squaredcos_cap_v2, 100 training steps),
    set to 8 inference steps."""
    sched = DDIMScheduler(num_train_timesteps=100, beta_start=1e-4, beta_end=0.02,
                          beta_schedule="squaredcos_cap_v2", clip_sample=True, set_alpha_to_one=True,
                          steps_offset=0, prediction_type="epsilon")
    sched.set_timesteps(8)
    return sched


def ddpm_sample(pol, noise, gc, seed):
    """DDPM over 100 steps, fixed_small variance, from `noise`; the per-step noise is captured
    from the generator. Returns (x after the first step, the per-step noise, the final x)."""
    dd = DDPMScheduler(num_train_timesteps=100, beta_start=1e-4, beta_end=0.02,
                       beta_schedule="squaredcos_cap_v2", clip_sample=True, variance_type="fixed_small",
                       prediction_type="epsilon")
    dd.set_timesteps(100)
    g = torch.Generator().manual_seed(seed)
    x = noise.clone()
    zs, first = [], None
    for t in dd.timesteps:
        eps = pol.model(x, t, gc)
        state = g.get_state()
        zs.append(torch.randn(x.shape, generator=g, dtype=x.dtype) if t > 0 else torch.zeros_like(x))
        g.set_state(state)
        x = dd.step(eps, t, x, generator=g).prev_sample
        first = x if first is None else first
    return first, torch.cat(zs, 0), x


def rmb_fixture():
    shape_meta = fmt.method_shape_meta(CAMS, H, W)
    pol = ref.HybridImagePolicy(shape_meta, WIDTH, GROUP_SIZE, (CH, CW), DOWN, K, NG, DSED, TO)
    perturb_norms(pol)
    pol.eval()
    # Joint 5's range is tiny, so the 1e-3 range clip matters; the gripper is 0-255.
    state_raw = np.array([[0.3, -1.2, 1.1, -1.3, -1.55, 0.4002, 40.0],
                          [0.32, -1.18, 1.12, -1.29, -1.56, 0.4003, 42.0]], np.float64)
    # Shared objects, as trainers produce them: pickle memoizes them once and refers back.
    norm_config = {"type": "limits", "out_min": -1.0, "out_max": 1.0}
    example = state_raw[0].copy()
    st = fmt.limits_stats(["measured_joint_pos"], [-1.0, -2.5, 0.2, -2.0, -1.7, 0.4, 0.0],
                          [1.5, -0.5, 2.2, -0.5, -1.4, 0.4004, 255.0], norm_config, example, np.float64(0.0))
    act = fmt.limits_stats(["command_joint_pos"], [-1.1, -2.6, 0.1, -2.1, -1.8, 0.3, 0.0],
                           [1.6, -0.4, 2.3, -0.4, -1.3, 0.5, 255.0], norm_config, example)
    smin, srng = st["min"], st["range"]
    amin, arng = act["min"], act["range"]
    material = np.array([[0.7, 0.1, 0.1, 0.1], [0.55, 0.25, 0.1, 0.1]], np.float32)
    task = np.array([[1, 0, 0], [1, 0, 0]], np.float32)
    imgs = images(4)  # front t-1, hand t-1, front t, hand t
    state_n = (2.0 * (state_raw - smin) / srng - 1.0).astype(np.float32)
    obs = {
        "state": torch.from_numpy(state_n)[None],
        "material": torch.from_numpy(material)[None],
        "task": torch.from_numpy(task)[None],
        "front_rgb_image": torch.stack([to_tensor(imgs[0]), to_tensor(imgs[2])])[None],
        "hand_rgb_image": torch.stack([to_tensor(imgs[1]), to_tensor(imgs[3])])[None],
    }
    exp = {}
    with torch.no_grad():
        gc = pol.global_cond(obs)
        top, left = (H - CH) // 2, (W - CW) // 2
        for ci, cam in enumerate(CAMS):
            x = obs[f"{cam}_rgb_image"][0][:, :, top:top + CH, left:left + CW]
            exp[f"crop.{cam}"] = x.contiguous()
            exp[f"features.{cam}"] = torch.relu(pol.obs_encoder.obs_nets[f"{cam}_rgb_image"](x))
        exp["global_cond"] = gc
        noise = torch.randn(1, HORIZON, 7)
        exp["noise"] = noise
        sched = ddim8()
        exp["ddim.timesteps"] = sched.timesteps.to(torch.int64)
        exp["alphas_cumprod"] = sched.alphas_cumprod.clone()
        x = noise.clone()
        for i, t in enumerate(sched.timesteps):
            exp[f"ddim.temb.{i}"] = pol.model.diffusion_step_encoder(t[None])
            eps = pol.model(x, t, gc)
            exp[f"ddim.eps.{i}"] = eps
            x = sched.step(eps, t, x).prev_sample
            exp[f"ddim.x.{i}"] = x
        exp["ddim.actions_norm"] = x[0, TO - 1:TO - 1 + TA]
        a = x[0, TO - 1:TO - 1 + TA].double().numpy()
        exp["ddim.actions"] = torch.from_numpy(arng / 2.0 * (a + 1.0) + amin)
        # Inpainting: rows 1..3 fixed to a given normalised prefix before every model call and at the end.
        prefix = torch.tensor(np.linspace(-0.5, 0.5, 21).reshape(3, 7), dtype=torch.float32)
        exp["inpaint.prefix"] = prefix
        x = noise.clone()
        for t in sched.timesteps:
            x[0, 1:4] = prefix
            eps = pol.model(x, t, gc)
            x = sched.step(eps, t, x).prev_sample
        x[0, 1:4] = prefix
        exp["inpaint.x"] = x
        exp["ddpm.x.0"], exp["ddpm.noise"], exp["ddpm.x.final"] = ddpm_sample(pol, noise, gc, seed=7)
        exp["sinusoidal.84.128"] = ref.SinusoidalPosEmb(128)(torch.tensor([84]))
    for i, im in enumerate(imgs):
        exp[f"image.{i}"] = torch.from_numpy(im.copy())
    exp["state_raw"] = torch.from_numpy(state_raw)
    exp["material"] = torch.from_numpy(material)
    exp["task"] = torch.from_numpy(task)
    save_file({k: v.clone().contiguous() for k, v in exp.items()}, os.path.join(OUT, "rmb_expected.safetensors"))
    meta = fmt.rmb_meta_info("fixture", shape_meta, CAMS, (W, H), (CW, CH), DOWN, DSED, K, NG, st, act,
                             horizon=HORIZON, n_obs_steps=TO, n_action_steps=TA,
                             # dlo-servo extension for reduced-width test networks (absent = robomimic's 16).
                             extra_args={"obs_encoder_group_size": GROUP_SIZE})
    meta["data"]["mean_episode_len"] = 400.0
    meta["train"] = {"batch_size": 64, "num_epochs": 500, "lr": 1e-4}
    meta["image"].update({"rgb_example": {c: imgs[0][:4, :4] for c in CAMS}, "depth_example": {}})
    meta["env"] = {"dt": 0.02}
    fmt.write_rmb(os.path.join(OUT, "rmb"), pol, meta)


def lerobot_fixture(name="lerobot", env_state=False, down=DOWN):
    """One camera, LeRobot (>= v0.4) layout: model.safetensors + config.json + processor stats.
    With `env_state`, also an `observation.environment_state` of the material probabilities and
    the task one-hot (7 values, MIN_MAX over [0, 1]), which LeRobot conditions on after the cameras."""
    shape_meta = {"state": {"shape": [7], "type": "low_dim"}, "front_rgb_image": {"shape": [3, H, W], "type": "rgb"}}
    if env_state:
        shape_meta["env"] = {"shape": [7], "type": "low_dim"}
    pol = ref.HybridImagePolicy(shape_meta, WIDTH, GROUP_SIZE, (CH, CW), down, K, NG, DSED, TO)
    perturb_norms(pol)
    pol.eval()
    sd = pol.state_dict()
    out = {}
    for k, v in sd.items():
        if k.startswith("model."):
            r = k[len("model."):]
            r = r.replace(".blocks.0.", ".conv1.").replace(".blocks.1.", ".conv2.")
            for part in ("down_modules", "up_modules"):
                for i in range(3):
                    r = r.replace(f"{part}.{i}.2.conv.", f"{part}.{i}.2.")
            out["diffusion.unet." + r] = v
        elif k.startswith("obs_encoder.obs_nets.front_rgb_image."):
            r = k[len("obs_encoder.obs_nets.front_rgb_image."):]
            if r.startswith("backbone.nets."):
                out["diffusion.rgb_encoder.backbone." + r[len("backbone.nets."):]] = v
            elif r.startswith("pool.nets."):
                out["diffusion.rgb_encoder." + r] = v
            elif r.startswith("nets.3."):
                out["diffusion.rgb_encoder.out." + r[len("nets.3."):]] = v
    vc = pol.obs_encoder.obs_nets["front_rgb_image"]
    out["diffusion.rgb_encoder.pool.pos_grid"] = torch.cat([vc.pool.pos_x.t(), vc.pool.pos_y.t()], 1).contiguous()
    d = os.path.join(OUT, name)
    os.makedirs(d, exist_ok=True)
    save_file({k: v.clone().contiguous() for k, v in out.items()}, os.path.join(d, "model.safetensors"))
    smin = torch.tensor([-1.0, -2.5, 0.2, -2.0, -1.7, 0.3, 0.0])
    smax = torch.tensor([1.5, -0.5, 2.2, -0.5, -1.4, 0.5, 255.0])
    amin, amax = smin - 0.1, smax + 0.1
    mean = torch.tensor([0.45, 0.4, 0.35]).reshape(3, 1, 1)
    std = torch.tensor([0.25, 0.2, 0.22]).reshape(3, 1, 1)
    pre = {"observation.state.min": smin, "observation.state.max": smax,
           "observation.images.front_rgb.mean": mean, "observation.images.front_rgb.std": std,
           "action.min": amin, "action.max": amax}
    if env_state:
        pre["observation.environment_state.min"] = torch.zeros(7)
        pre["observation.environment_state.max"] = torch.ones(7)
    save_file(pre, os.path.join(d, "policy_preprocessor_step_3_normalizer_processor.safetensors"))
    save_file({"action.min": amin, "action.max": amax},
              os.path.join(d, "policy_postprocessor_step_0_unnormalizer_processor.safetensors"))
    norm_map = {"VISUAL": "MEAN_STD", "STATE": "MIN_MAX", "ACTION": "MIN_MAX"}
    feats = {"observation.state": {"type": "STATE", "shape": [7]},
             "observation.images.front_rgb": {"type": "VISUAL", "shape": [3, H, W]}}
    if env_state:
        norm_map["ENV"] = "MIN_MAX"
        feats["observation.environment_state"] = {"type": "ENV", "shape": [7]}
    with open(os.path.join(d, "policy_preprocessor.json"), "w") as f:
        json.dump({"name": "policy_preprocessor", "steps": [
            {"registry_name": "rename_observations_processor", "config": {"rename_map": {}}},
            {"registry_name": "to_batch_processor", "config": {}},
            {"registry_name": "device_processor", "config": {"device": "cpu", "float_dtype": None}},
            {"registry_name": "normalizer_processor",
             "config": {"eps": 1e-8, "features": feats, "norm_map": norm_map},
             "state_file": "policy_preprocessor_step_3_normalizer_processor.safetensors"}]}, f, indent=2)
    with open(os.path.join(d, "policy_postprocessor.json"), "w") as f:
        json.dump({"name": "policy_postprocessor", "steps": [
            {"registry_name": "unnormalizer_processor",
             "config": {"eps": 1e-8, "features": {"action": {"type": "ACTION", "shape": [7]}}, "norm_map": norm_map},
             "state_file": "policy_postprocessor_step_0_unnormalizer_processor.safetensors"},
            {"registry_name": "device_processor", "config": {"device": "cpu"}}]}, f, indent=2)
    config = {
        "type": "diffusion", "n_obs_steps": TO, "input_features": feats,
        "output_features": {"action": {"type": "ACTION", "shape": [7]}}, "normalization_mapping": norm_map,
        "device": "cpu", "use_amp": False, "horizon": HORIZON, "n_action_steps": TA, "drop_n_last_frames": 7,
        "vision_backbone": "resnet18", "resize_shape": None, "crop_ratio": 1.0, "crop_shape": [CH, CW],
        "crop_is_random": True, "pretrained_backbone_weights": None, "use_group_norm": True,
        "spatial_softmax_num_keypoints": 32, "use_separate_rgb_encoder_per_camera": False,
        "down_dims": down, "kernel_size": K, "n_groups": NG, "diffusion_step_embed_dim": DSED,
        "use_film_scale_modulation": True, "noise_scheduler_type": "DDIM", "num_train_timesteps": 100,
        "beta_schedule": "squaredcos_cap_v2", "beta_start": 1e-4, "beta_end": 0.02, "prediction_type": "epsilon",
        "clip_sample": True, "clip_sample_range": 1.0, "num_inference_steps": 8,
        "dlo_group_size": GROUP_SIZE,
    }
    with open(os.path.join(d, "config.json"), "w") as f:
        json.dump(config, f, indent=2)
    imgs = images(2)
    state_raw = torch.tensor([[0.3, -1.2, 1.1, -1.3, -1.55, 0.4, 40.0], [0.31, -1.19, 1.12, -1.3, -1.56, 0.41, 41.0]])
    exp = {"image.0": torch.from_numpy(imgs[0].copy()), "image.1": torch.from_numpy(imgs[1].copy()),
           "state_raw": state_raw.double()}
    with torch.no_grad():
        ims = torch.stack([torch.from_numpy(im).permute(2, 0, 1).float() / 255.0 for im in imgs])
        ims = (ims - mean) / (std + 1e-8)
        st = 2 * (state_raw - smin) / (smax - smin) - 1
        obs = {"state": st[None], "front_rgb_image": ims[None]}
        if env_state:
            # Material thin acrylic, task SV, normalised to [-1, 1] by MIN_MAX over [0, 1].
            env = torch.tensor([[0.0, 0.0, 1.0, 0.0, 0.0, 1.0, 0.0]] * 2)
            exp["env_state"] = env
            obs["env"] = (2 * env - 1)[None]
        gc = pol.global_cond(obs)
        exp["global_cond"] = gc
        noise = torch.randn(1, HORIZON, 7)
        exp["noise"] = noise
        sched = DDIMScheduler(num_train_timesteps=100, beta_start=1e-4, beta_end=0.02,
                              beta_schedule="squaredcos_cap_v2", clip_sample=True, prediction_type="epsilon")
        sched.set_timesteps(8)
        x = noise.clone()
        for t in sched.timesteps:
            x = sched.step(pol.model(x, t, gc), t, x).prev_sample
        an = x[0, TO - 1:TO - 1 + TA]
        exp["actions"] = ((an + 1) / 2 * (amax - amin) + amin).double()
    save_file({k: v.clone().contiguous() for k, v in exp.items()}, os.path.join(OUT, f"{name}_expected.safetensors"))


def estimator_fixture():
    est = ref.MaterialEstimator(cams=2, width=WIDTH, hidden=32, attn_dim=16, cls_hidden=16, norm="batch")
    perturb_norms(est)
    est.eval()
    fmt.write_estimator(os.path.join(OUT, "estimator"), est, CAMS, (W, H), (CW, CH))
    mean = torch.tensor([0.485, 0.456, 0.406]).reshape(3, 1, 1)
    std = torch.tensor([0.229, 0.224, 0.225]).reshape(3, 1, 1)
    exp = {}
    frames = []
    with torch.no_grad():
        for i in range(12):
            ims = images(2)
            joints = torch.tensor([[0.1 * i, -1.2 + 0.05 * i, 1.0, -1.3, -1.5, 0.4, 10.0 * i]])
            exp[f"joints.{i}"] = joints
            xs = []
            for c in range(2):
                exp[f"image.{i}.{c}"] = torch.from_numpy(ims[c].copy())
                x = torch.from_numpy(ims[c]).permute(2, 0, 1).float() / 255.0
                x = ((x - mean) / std)[:, 12:12 + CH, 16:16 + CW][None]
                xs.append(x)
            f = est.frame(xs, joints)
            exp[f"frame.{i}"] = f
            frames.append(f)
        for start in (0, 2):
            p, pooled = est(torch.stack(frames[start:start + 10], 1))
            exp[f"probs.{start}"] = p
            exp[f"pooled.{start}"] = pooled
        p, pooled = est(torch.stack(frames[0:3], 1))
        exp["probs.short"] = p
    save_file({k: v.clone().contiguous() for k, v in exp.items()}, os.path.join(OUT, "estimator_expected.safetensors"))


def rmb_legacy_fixture():
    """A checkpoint from before 2025-04-01 (docs/policy.md section 2.1, version drift): state and action
    statistics without norm_config (gaussian: (x − mean)/std), images x/255 in [0, 1], no
    crop_shape, DDPM with 100 steps and no num_inference_steps (diffusion_policy then uses
    num_train_timesteps). One camera and a narrower U-Net keep it small."""
    torch.manual_seed(20261215)
    np.random.seed(20261215)
    cams = ["front"]
    down = [8, 16, 32]
    shape_meta = fmt.method_shape_meta(cams, H, W)
    pol = ref.HybridImagePolicy(shape_meta, WIDTH, GROUP_SIZE, (H, W), down, K, NG, DSED, TO)
    perturb_norms(pol)
    pol.eval()
    state_raw = np.array([[0.3, -1.2, 1.1, -1.3, -1.55, 0.40, 40.0],
                          [0.32, -1.18, 1.12, -1.29, -1.56, 0.41, 42.0]], np.float64)

    def gaussian(keys, mean, std):
        return {"keys": keys, "mean": np.asarray(mean, np.float64), "std": np.asarray(std, np.float64),
                "example": state_raw[0].copy()}

    st = gaussian(["measured_joint_pos"], [0.2, -1.3, 1.0, -1.2, -1.5, 0.35, 100.0],
                  [0.5, 0.4, 0.3, 0.4, 0.2, 0.1, 60.0])
    act = gaussian(["command_joint_pos"], [0.25, -1.25, 1.05, -1.25, -1.52, 0.38, 110.0],
                   [0.6, 0.45, 0.35, 0.45, 0.25, 0.12, 70.0])
    material = np.array([[0.7, 0.1, 0.1, 0.1], [0.55, 0.25, 0.1, 0.1]], np.float32)
    task = np.array([[0, 1, 0], [0, 1, 0]], np.float32)
    imgs = images(2)  # front t-1, front t
    state_n = ((state_raw - st["mean"]) / st["std"]).astype(np.float32)
    zero_one = lambda im: torch.from_numpy(im).permute(2, 0, 1).float() / 255.0  # noqa: E731
    obs = {
        "state": torch.from_numpy(state_n)[None],
        "material": torch.from_numpy(material)[None],
        "task": torch.from_numpy(task)[None],
        "front_rgb_image": torch.stack([zero_one(imgs[0]), zero_one(imgs[1])])[None],
    }
    exp = {}
    with torch.no_grad():
        gc = pol.global_cond(obs)
        exp["global_cond"] = gc
        noise = torch.randn(1, HORIZON, 7)
        exp["noise"] = noise
        _, exp["ddpm.noise"], x = ddpm_sample(pol, noise, gc, seed=11)
        exp["ddpm.x.final"] = x
        a = x[0, TO - 1:TO - 1 + TA].double().numpy()
        exp["ddpm.actions"] = torch.from_numpy(act["std"] * a + act["mean"])
    for i, im in enumerate(imgs):
        exp[f"image.{i}"] = torch.from_numpy(im.copy())
    exp["state_raw"] = torch.from_numpy(state_raw)
    exp["material"] = torch.from_numpy(material)
    exp["task"] = torch.from_numpy(task)
    save_file({k: v.clone().contiguous() for k, v in exp.items()},
              os.path.join(OUT, "rmb_legacy_expected.safetensors"))
    meta = fmt.rmb_meta_info("legacy", shape_meta, cams, (W, H), (W, H), down, DSED, K, NG, st, act,
                             horizon=HORIZON, n_obs_steps=TO, n_action_steps=TA,
                             extra_args={"obs_encoder_group_size": GROUP_SIZE})
    args = meta["policy"]["args"]
    del args["crop_shape"], args["num_inference_steps"]
    meta["policy"]["scheduler"] = "ddpm"
    del meta["data"]["image_crop_size"]
    meta["env"] = {"dt": 0.02}
    fmt.write_rmb(os.path.join(OUT, "rmb_legacy"), pol, meta)


def rmb_state14_fixture():
    """A checkpoint trained with RMB unchanged on the method's conditioning: one 14-value `state`
    (state/keys measured_joint_pos, material, task: 6 joints + gripper, 4 material probabilities,
    3 task values), the gripper in Robotiq register units (0-255) in both the state and the
    action, as RMB's UR5e environments record it. The action statistics are a +-0.02 rad box
    around the worker tests' pose, so whatever the untrained network outputs passes the servo's
    chunk checks, and the worker test can run the checkpoint end to end. One camera, a narrow
    U-Net, its own seed."""
    torch.manual_seed(20261217)
    np.random.seed(20261217)
    cams = ["front"]
    down = [8, 16, 32]
    shape_meta = {"state": {"shape": [14], "type": "low_dim"},
                  "front_rgb_image": {"shape": [3, H, W], "type": "rgb"}}
    pol = ref.HybridImagePolicy(shape_meta, WIDTH, GROUP_SIZE, (CH, CW), down, K, NG, DSED, TO)
    perturb_norms(pol)
    pol.eval()
    pose = np.array([0.0, -1.4, 1.6, -1.8, -1.57, 0.0])
    # Joints, gripper (register units), material one-hot, task one-hot.
    s_lo = np.concatenate([pose - np.pi, [0.0], np.zeros(4), np.zeros(3)])
    s_hi = np.concatenate([pose + np.pi, [255.0], np.ones(4), np.ones(3)])
    st = fmt.limits_stats(["measured_joint_pos", "material", "task"], s_lo, s_hi)
    act = fmt.limits_stats(["command_joint_pos"], np.concatenate([pose - 0.02, [0.0]]),
                           np.concatenate([pose + 0.02, [255.0]]))
    state_raw = np.array([np.concatenate([pose + 0.01, [127.5], [0, 0, 1, 0], [0, 1, 0]]),
                          np.concatenate([pose + 0.012, [130.0], [0, 0, 1, 0], [0, 1, 0]])], np.float64)
    imgs = images(2)
    state_n = (2.0 * (state_raw - st["min"]) / st["range"] - 1.0).astype(np.float32)
    obs = {"state": torch.from_numpy(state_n)[None],
           "front_rgb_image": torch.stack([to_tensor(imgs[0]), to_tensor(imgs[1])])[None]}
    exp = {}
    with torch.no_grad():
        gc = pol.global_cond(obs)
        exp["global_cond"] = gc
        noise = torch.randn(1, HORIZON, 7)
        exp["noise"] = noise
        sched = ddim8()
        x = noise.clone()
        for t in sched.timesteps:
            x = sched.step(pol.model(x, t, gc), t, x).prev_sample
        a = x[0, TO - 1:TO - 1 + TA].double().numpy()
        exp["actions"] = torch.from_numpy(act["range"] / 2.0 * (a + 1.0) + act["min"])
    for i, im in enumerate(imgs):
        exp[f"image.{i}"] = torch.from_numpy(im.copy())
    exp["state_raw"] = torch.from_numpy(state_raw)
    save_file({k: v.clone().contiguous() for k, v in exp.items()},
              os.path.join(OUT, "rmb_state14_expected.safetensors"))
    meta = fmt.rmb_meta_info("state14", shape_meta, cams, (W, H), (CW, CH), down, DSED, K, NG, st, act,
                             horizon=HORIZON, n_obs_steps=TO, n_action_steps=TA,
                             extra_args={"obs_encoder_group_size": GROUP_SIZE})
    meta["env"] = {"dt": 0.02}
    fmt.write_rmb(os.path.join(OUT, "rmb_state14"), pol, meta)


def estimator_variant_fixture(name, pooling, proj_dim, seed):
    """The paper's estimator ablations: `pooling` "last" or "mean" instead of attention, and a
    projection after the ResNet (`proj_dim`). One camera and a window of 4 keep it small. Written:
    the estimator directory and, per frame of a 6-frame run, its image, joints, LSTM input and the
    running estimator's probabilities over the last 4 frames (`probs.<i>`)."""
    torch.manual_seed(seed)
    np.random.seed(seed)
    est = ref.MaterialEstimator(cams=1, width=WIDTH, hidden=24, attn_dim=8, cls_hidden=16, norm="batch",
                                pooling=pooling, proj_dim=proj_dim)
    perturb_norms(est)
    est.eval()
    window_len = 4
    fmt.write_estimator(os.path.join(OUT, name), est, ["front"], (W, H), (CW, CH), window=window_len,
                        pooling=pooling)
    mean = torch.tensor([0.485, 0.456, 0.406]).reshape(3, 1, 1)
    std = torch.tensor([0.229, 0.224, 0.225]).reshape(3, 1, 1)
    exp, frames = {}, []
    with torch.no_grad():
        for i in range(window_len + 2):
            im = images(1)[0]
            joints = torch.tensor([[0.1 * i, -1.2 + 0.05 * i, 1.0, -1.3, -1.5, 0.4, 0.05 * i]])
            exp[f"joints.{i}"] = joints
            exp[f"image.{i}"] = torch.from_numpy(im.copy())
            x = torch.from_numpy(im).permute(2, 0, 1).float() / 255.0
            x = ((x - mean) / std)[:, 12:12 + CH, 16:16 + CW][None]
            f = est.frame([x], joints)
            exp[f"frame.{i}"] = f
            frames.append(f)
            # The running estimator: until the window is full the first frame stands in for the
            # older ones.
            window = [frames[0]] * max(0, window_len - len(frames)) + frames[-window_len:]
            p, pooled = est(torch.stack(window, 1))
            exp[f"probs.{i}"] = p
            exp[f"pooled.{i}"] = pooled
    save_file({k: v.clone().contiguous() for k, v in exp.items()}, os.path.join(OUT, f"{name}_expected.safetensors"))


if __name__ == "__main__":
    if sys.argv[1:] == ["legacy"]:
        rmb_legacy_fixture()
        sys.exit(0)
    if sys.argv[1:] == ["state14"]:
        rmb_state14_fixture()
        sys.exit(0)
    if sys.argv[1:] == ["estimator_variants"]:
        estimator_variant_fixture("estimator_last_proj", "last", 8, 20261219)
        estimator_variant_fixture("estimator_mean", "mean", None, 20261220)
        sys.exit(0)
    if sys.argv[1:] == ["lerobot_env"]:
        torch.manual_seed(20261218)
        np.random.seed(20261218)
        lerobot_fixture("lerobot_env", env_state=True, down=[8, 16, 32])
        sys.exit(0)
    rmb_fixture()
    lerobot_fixture()
    estimator_fixture()
    rmb_legacy_fixture()
    rmb_state14_fixture()
    torch.manual_seed(20261218)
    np.random.seed(20261218)
    lerobot_fixture("lerobot_env", env_state=True, down=[8, 16, 32])
    estimator_variant_fixture("estimator_last_proj", "last", 8, 20261219)
    estimator_variant_fixture("estimator_mean", "mean", None, 20261220)
    for root, _, files in os.walk(OUT):
        for fn in sorted(files):
            p = os.path.join(root, fn)
            print(f"{os.path.getsize(p):>9} {os.path.relpath(p, OUT)}")
