"""The files trainers write, as dlo-servo reads them: RoboManipBaselines checkpoints
(policy_last.ckpt + model_meta_info.pkl, docs/policy.md section 2.1) and the estimator's
(estimator.safetensors + estimator_meta.json). Used by make_policy_fixtures.py and bench_policy_torch.py.
"""

import json
import os
import pickle

import numpy as np
import torch
from safetensors.torch import save_file

MATERIALS = ["silicone", "thick_acrylic", "thin_acrylic", "cotton"]


def method_shape_meta(cams, h, w):
    """The method's observation keys in condition order: state, material, task, then the cameras."""
    meta = {
        "state": {"shape": [7], "type": "low_dim"},
        "material": {"shape": [4], "type": "low_dim"},
        "task": {"shape": [3], "type": "low_dim"},
    }
    for c in cams:
        meta[f"{c}_rgb_image"] = {"shape": [3, h, w], "type": "rgb"}
    return meta


def limits_stats(keys, lo, hi, norm_config=None, example=None, aug_std=0.0):
    """RMB's per-key statistics with "limits" normalisation (range clipped to [1e-3, 1e10])."""
    mn = np.asarray(lo, np.float64)
    mx = np.asarray(hi, np.float64)
    rng = np.clip(mx - mn, 1e-3, 1e10)
    return {"keys": keys, "aug_std": aug_std,
            "norm_config": norm_config or {"type": "limits", "out_min": -1.0, "out_max": 1.0},
            "min": mn, "max": mx, "range": rng, "mean": (mn + mx) / 2, "std": rng / 4,
            "example": mn if example is None else example}


def rmb_meta_info(name, shape_meta, cams, image_wh, crop_wh, down_dims, dsed, kernel, n_groups, state, action,
                  horizon=16, n_obs_steps=2, n_action_steps=8, skip=3, extra_args=None):
    """model_meta_info as TrainDiffusionPolicy writes it for a DDIM checkpoint."""
    args = {
        "shape_meta": {"obs": shape_meta, "action": {"shape": [7]}},
        "horizon": horizon, "n_action_steps": n_action_steps, "n_obs_steps": n_obs_steps,
        "crop_shape": [crop_wh[1], crop_wh[0]], "obs_encoder_group_norm": True, "eval_fixed_crop": True,
        "num_inference_steps": 8, "down_dims": list(down_dims), "obs_as_global_cond": True,
        "diffusion_step_embed_dim": dsed, "kernel_size": kernel, "n_groups": n_groups, "cond_predict_scale": True,
    }
    args.update(extra_args or {})
    return {
        "data": {"name": name, "skip": skip, "image_size": list(image_wh), "image_crop_size": list(crop_wh),
                 "horizon": horizon, "n_obs_steps": n_obs_steps, "n_action_steps": n_action_steps},
        "policy": {"name": "DiffusionPolicy", "use_ema": True, "backbone": "cnn", "scheduler": "ddim", "args": args,
                   "noise_scheduler_args": {"beta_start": 1e-4, "beta_end": 0.02,
                                            "beta_schedule": "squaredcos_cap_v2", "clip_sample": True,
                                            "num_train_timesteps": 100, "prediction_type": "epsilon",
                                            "set_alpha_to_one": True, "steps_offset": 0}},
        "state": state, "action": action,
        "image": {"camera_names": list(cams)},
    }


def write_rmb(directory, policy, meta):
    """torch.save of the state dict and pickle.dump of the metadata, as RMB's TrainBase does."""
    os.makedirs(directory, exist_ok=True)
    torch.save(policy.state_dict(), os.path.join(directory, "policy_last.ckpt"))
    with open(os.path.join(directory, "model_meta_info.pkl"), "wb") as f:
        pickle.dump(meta, f)


def write_estimator(directory, est, cams, image_wh, crop_wh, window=10, pooling=None):
    """estimator.safetensors + estimator_meta.json (format dlo-servo-estimator-1); `pooling` is
    written when given (absent means attention)."""
    os.makedirs(directory, exist_ok=True)
    save_file({k: v.clone().contiguous() for k, v in est.state_dict().items()},
              os.path.join(directory, "estimator.safetensors"))
    meta = {"format": "dlo-servo-estimator-1", "window": window, "cameras": list(cams),
            "materials": MATERIALS, "image_size": list(image_wh), "image_crop_size": list(crop_wh),
            "image_norm": "imagenet", "joint_norm": "none"}
    if pooling is not None:
        meta["pooling"] = pooling
    with open(os.path.join(directory, "estimator_meta.json"), "w") as f:
        json.dump(meta, f, indent=2)
