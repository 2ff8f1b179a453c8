"""Writes the training parity fixtures (train/tests/fixtures/) from the PyTorch reference modules.

    /work/torchenv/bin/python tools/make_training_fixtures.py   (torch, diffusers, safetensors; see
                                                               tools/make_policy_fixtures.py)

One training step of each network on a tiny configuration, on the CPU in float32:
  policy_step.safetensors     the diffusion policy (LeRobot names, one camera, environment state of
                              material + task): its parameters, a batch (normalised state, images,
                              environment state, actions), timesteps and noise, the loss, and the
                              gradient of every parameter (`grad.<name>`)
  estimator_step.safetensors  the material estimator (GroupNorm ResNet, projection, LSTM, attention),
                              a batch of windows and labels, the cross-entropy, every gradient
Dropout is off (p = 0) so the step is deterministic; the Rust side draws its own masks.
"""

import os
import sys

import torch
import torch.nn.functional as F
import math
from safetensors.torch import save_file

sys.path.insert(0, os.path.dirname(__file__))
import policy_reference as ref  # noqa: E402

torch.set_num_threads(1)
torch.manual_seed(20261218)
OUT = os.path.join(os.path.dirname(__file__), "..", "train", "tests", "fixtures")


def perturb_norms(module):
    for m in module.modules():
        if isinstance(m, torch.nn.GroupNorm):
            with torch.no_grad():
                m.weight.copy_(1.0 + 0.2 * torch.randn_like(m.weight))
                m.bias.copy_(0.2 * torch.randn_like(m.bias))


def alphas_cumprod(steps=100):
    """diffusers' squaredcos_cap_v2 schedule (betas in float32, then the cumulative product)."""
    abar = lambda t: math.cos((t + 0.008) / 1.008 * math.pi / 2) ** 2  # noqa: E731
    betas = [min(1 - abar((i + 1) / steps) / abar(i / steps), 0.999) for i in range(steps)]
    return torch.cumprod(1.0 - torch.tensor(betas, dtype=torch.float32), dim=0)


def add_noise(x0, noise, t):
    ab = alphas_cumprod()[t]
    return ab.sqrt().reshape(-1, 1, 1) * x0 + (1 - ab).sqrt().reshape(-1, 1, 1) * noise


def lerobot_names(sd):
    """The reference's RoboManipBaselines names → LeRobot's, with one encoder per camera."""
    out = {}
    for k, v in sd.items():
        if k.startswith("model."):
            r = k[len("model."):]
            r = r.replace(".blocks.0.", ".conv1.").replace(".blocks.1.", ".conv2.")
            for part in ("down_modules", "up_modules"):
                for i in range(3):
                    r = r.replace(f"{part}.{i}.2.conv.", f"{part}.{i}.2.")
            out["diffusion.unet." + r] = k
        elif k.startswith("obs_encoder.obs_nets.front."):
            r = k[len("obs_encoder.obs_nets.front."):]
            if r.startswith("backbone.nets."):
                out["diffusion.rgb_encoder.0.backbone." + r[len("backbone.nets."):]] = k
            elif r.startswith("pool.nets."):
                out["diffusion.rgb_encoder.0." + r] = k
            elif r.startswith("nets.3."):
                out["diffusion.rgb_encoder.0.out." + r[len("nets.3."):]] = k
    return out


def policy_step():
    B, CH, CW = 3, 20, 28
    shape_meta = {"state": {"shape": [7], "type": "low_dim"},
                  "front": {"shape": [3, CH, CW], "type": "rgb"},
                  "env": {"shape": [7], "type": "low_dim"}}
    pol = ref.HybridImagePolicy(shape_meta, 4, 4, (CH, CW), [8, 16, 32], 5, 8, 16, 2)
    perturb_norms(pol)
    names = lerobot_names(pol.state_dict())
    params = dict(pol.named_parameters())
    state = torch.rand(B, 2, 7) * 2 - 1
    imgs = torch.randn(B, 2, 3, CH, CW)
    env = (torch.rand(B, 2, 7) > 0.5).float() * 2 - 1
    actions = torch.rand(B, 16, 7) * 2 - 1
    t = torch.tensor([3, 50, 99])
    noise = torch.randn(B, 16, 7)
    noisy = add_noise(actions, noise, t)
    gc = pol.global_cond({"state": state, "front": imgs, "env": env})
    pred = pol.model(noisy, t, gc)
    loss = F.mse_loss(pred, noise)
    loss.backward()
    out = {"input.state": state, "input.images": imgs, "input.env": env, "input.actions": actions,
           "input.timesteps": t.to(torch.int64), "input.noise": noise, "loss": loss.detach().reshape(1)}
    for new, old in names.items():
        out["param." + new] = pol.state_dict()[old]
        if old in params:
            out["grad." + new] = params[old].grad
    pool = pol.obs_encoder.obs_nets["front"].pool
    out["param.diffusion.rgb_encoder.0.pool.pos_grid"] = torch.cat([pool.pos_x.t(), pool.pos_y.t()], 1)
    save_file({k: v.detach().clone().contiguous() for k, v in out.items()},
              os.path.join(OUT, "policy_step.safetensors"))
    print("policy loss", loss.item(), "tensors", len(out))


def estimator_step():
    B, T, CH, CW = 4, 3, 20, 28
    est = ref.MaterialEstimator(cams=2, width=4, hidden=8, attn_dim=4, cls_hidden=8, joint_feat=8,
                                norm="group", proj_dim=6)
    est.classifier[2].p = 0.0
    perturb_norms(est)
    est.train()
    images = [torch.randn(B, T, 3, CH, CW) for _ in range(2)]
    joints = torch.randn(B, T, 7)
    labels = torch.tensor([0, 3, 2, 1])
    frames = est.frame([im.reshape(B * T, 3, CH, CW) for im in images], joints.reshape(B * T, 7))
    hs, _ = est.lstm(frames.reshape(B, T, -1))
    e = est.attn(hs)
    a = torch.softmax(e, dim=1)
    ctx = (a * hs).sum(1)
    logits = est.classifier(ctx)
    loss = F.cross_entropy(logits, labels)
    loss.backward()
    out = {"input.images.0": images[0], "input.images.1": images[1], "input.joints": joints,
           "input.labels": labels.to(torch.int64), "loss": loss.detach().reshape(1), "logits": logits.detach()}
    for k, p in est.named_parameters():
        out["param." + k] = p
        out["grad." + k] = p.grad
    save_file({k: v.detach().clone().contiguous() for k, v in out.items()},
              os.path.join(OUT, "estimator_step.safetensors"))
    print("estimator loss", loss.item(), "tensors", len(out))


if __name__ == "__main__":
    os.makedirs(OUT, exist_ok=True)
    policy_step()
    estimator_step()
