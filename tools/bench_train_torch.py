"""PyTorch side of `dlo-servo bench train`: one training step of the policy and the estimator.

    /work/torchenv/bin/python tools/bench_train_torch.py --threads 2 --steps 5 --cameras 2 \
        --policy '<PolicyTrainConfig as JSON>' --estimator '<EstimatorTrainConfig as JSON>'

The networks are tools/policy_reference.py's (the modules the parity fixtures come from), at the
shapes the JSON settings give; a step is diffusion_policy's (forward, MSE on the noise, backward,
AdamW, EMA) or the estimator's (forward with dropout, cross-entropy, backward, AdamW). Batches are
random tensors. Prints the same rows as the Rust side, then the peak RSS.
"""

import argparse
import json
import math
import os
import resource
import sys
import time

import torch
import torch.nn.functional as F

sys.path.insert(0, os.path.dirname(__file__))
import policy_reference as ref  # noqa: E402


def alphas_cumprod(steps):
    abar = lambda t: math.cos((t + 0.008) / 1.008 * math.pi / 2) ** 2  # noqa: E731
    betas = [min(1 - abar((i + 1) / steps) / abar(i / steps), 0.999) for i in range(steps)]
    return torch.cumprod(1.0 - torch.tensor(betas, dtype=torch.float32), dim=0)


def timed(step, n):
    rows = []
    for i in range(n + 2):
        t0 = time.perf_counter()
        f, b, u = step()
        if i >= 2:
            rows.append((f, b, u, (time.perf_counter() - t0) * 1e3))
    med = lambda k: sorted(r[k] for r in rows)[len(rows) // 2]  # noqa: E731
    return med(0), med(1), med(2), med(3)


def policy(cfg, cams, steps):
    ch, cw = cfg["crop_shape"]
    env = {"none": 0, "task": 3, "task+material": 7}[cfg["conditioning"]]
    meta = {"state": {"shape": [7], "type": "low_dim"}}
    for c in range(cams):
        meta[f"cam{c}"] = {"shape": [3, ch, cw], "type": "rgb"}
    if env:
        meta["env"] = {"shape": [env], "type": "low_dim"}
    pol = ref.HybridImagePolicy(meta, cfg["resnet_width"], cfg["group_size"], (ch, cw), cfg["down_dims"],
                                cfg["kernel_size"], cfg["n_groups"], cfg["diffusion_step_embed_dim"],
                                cfg["n_obs_steps"])
    params = [p for p in pol.parameters() if p.numel() > 0]
    opt = torch.optim.AdamW(params, lr=cfg["lr"], betas=(0.95, 0.999), eps=1e-8, weight_decay=1e-6)
    ema = [p.detach().clone() for p in params]
    b, to, hor = cfg["batch_size"], cfg["n_obs_steps"], cfg["horizon"]
    obs = {"state": torch.randn(b, to, 7)}
    for c in range(cams):
        obs[f"cam{c}"] = torch.randn(b, to, 3, ch, cw)
    if env:
        obs["env"] = torch.randn(b, to, env)
    actions = torch.randn(b, hor, 7)
    ab = alphas_cumprod(cfg["num_train_timesteps"])
    n = [0]

    def step():
        t0 = time.perf_counter()
        t = torch.randint(0, cfg["num_train_timesteps"], (b,))
        noise = torch.randn(b, hor, 7)
        a = ab[t]
        noisy = a.sqrt().reshape(-1, 1, 1) * actions + (1 - a).sqrt().reshape(-1, 1, 1) * noise
        loss = F.mse_loss(pol.model(noisy, t, pol.global_cond(obs)), noise)
        loss.item()
        t1 = time.perf_counter()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        t2 = time.perf_counter()
        opt.step()
        k = max(0, n[0] - 1)
        d = 0.0 if k <= 0 else min(max(1 - (1 + k) ** -0.75, 0.0), 0.9999)
        with torch.no_grad():
            torch._foreach_mul_(ema, d)
            torch._foreach_add_(ema, [p.detach() for p in params], alpha=1 - d)
        n[0] += 1
        t3 = time.perf_counter()
        return (t1 - t0) * 1e3, (t2 - t1) * 1e3, (t3 - t2) * 1e3

    return timed(step, steps), sum(p.numel() for p in params)


def estimator(cfg, cams, steps):
    cw, ch = cfg["image_crop_size"]
    est = ref.MaterialEstimator(cams=cams, width=cfg["resnet_width"], hidden=cfg["hidden"],
                                attn_dim=cfg["attention"], cls_hidden=cfg["classifier"],
                                joint_feat=cfg["joint_feature"], norm="group", proj_dim=cfg["projection"])
    est.classifier[2].p = cfg["dropout"]
    est.train()
    opt = torch.optim.AdamW(est.parameters(), lr=cfg["lr"], betas=(0.95, 0.999), eps=1e-8, weight_decay=1e-6)
    b, w = cfg["batch_size"], cfg["window"]
    images = [torch.randn(b * w, 3, ch, cw) for _ in range(cams)]
    joints = torch.randn(b * w, 7)
    labels = torch.arange(b) % 4

    def step():
        t0 = time.perf_counter()
        frames = est.frame(images, joints).reshape(b, w, -1)
        hs, _ = est.lstm(frames)
        a = torch.softmax(est.attn(hs), dim=1)
        loss = F.cross_entropy(est.classifier((a * hs).sum(1)), labels)
        loss.item()
        t1 = time.perf_counter()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        t2 = time.perf_counter()
        opt.step()
        t3 = time.perf_counter()
        return (t1 - t0) * 1e3, (t2 - t1) * 1e3, (t3 - t2) * 1e3

    return timed(step, steps), sum(p.numel() for p in est.parameters())


def peak_rss_mib():
    """VmHWM of this process (getrusage's maximum would include the parent's, kept across exec)."""
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def row(name, r, n):
    f, b, u, s = r
    print(f"  {name:<28} step {s:>9.1f} ms  (forward {f:>8.1f}, backward {b:>8.1f}, update {u:>6.1f})  {n} parameters")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--steps", type=int, default=5)
    ap.add_argument("--cameras", type=int, default=2)
    ap.add_argument("--policy")
    ap.add_argument("--estimator")
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    torch.manual_seed(0)
    print(f"PyTorch {torch.__version__}, {a.threads} threads")
    if a.policy:
        cfg = json.loads(a.policy)
        r, n = policy(cfg, a.cameras, a.steps)
        row(f"policy, batch {cfg['batch_size']}", r, n)
    if a.estimator:
        cfg = json.loads(a.estimator)
        r, n = estimator(cfg, a.cameras, a.steps)
        row(f"estimator, batch {cfg['batch_size']}", r, n)
    print(f"  PyTorch peak RSS {peak_rss_mib():.0f} MiB")


if __name__ == "__main__":
    main()
