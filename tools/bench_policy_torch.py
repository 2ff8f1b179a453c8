"""PyTorch side of `dlo-servo bench policy`: the paper-size networks, timed on the CPU.

    /work/torchenv/bin/python tools/bench_policy_torch.py --write target/bench_model --threads 2

With --write it first saves the randomly initialised (seeded) policy as RoboManipBaselines writes
it (policy_last.ckpt + model_meta_info.pkl) and the estimator (estimator.safetensors +
estimator_meta.json), so the Rust side times the very same weights. Prints one JSON object with
median / p90 latencies in ms and the peak RSS; with --serve it instead times batches on request
(`dlo-servo bench policy` interleaves them with its own).
"""

import argparse
import json
import os
import resource
import sys
import time

import numpy as np
import torch
from diffusers import DDIMScheduler

sys.path.insert(0, os.path.dirname(__file__))
import policy_reference as ref  # noqa: E402
import rmb_format as fmt  # noqa: E402

H, W, CH, CW = 120, 160, 96, 128
CAMS = ["front", "hand"]


def timed(fn, n, warmup=2):
    for _ in range(warmup):
        fn()
    ts = []
    for _ in range(n):
        t0 = time.perf_counter()
        fn()
        ts.append((time.perf_counter() - t0) * 1e3)
    ts.sort()
    return {"median_ms": ts[len(ts) // 2], "p90_ms": ts[int(len(ts) * 0.9)], "n": n}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--write", default=None)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--runs", type=int, default=20)
    ap.add_argument("--serve", action="store_true", help="answer timing requests on stdin (see below)")
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    torch.manual_seed(0)
    shape_meta = fmt.method_shape_meta(CAMS, H, W)
    pol = ref.HybridImagePolicy(shape_meta, 64, 16, (CH, CW), [256, 512, 1024], 5, 8, 128, 2).eval()
    est = ref.MaterialEstimator(cams=2, width=64, hidden=256, attn_dim=128, cls_hidden=128, norm="batch").eval()
    if a.write:
        lo = [-2 * np.pi] * 6 + [0.0]
        hi = [2 * np.pi] * 6 + [255.0]
        meta = fmt.rmb_meta_info("bench", shape_meta, CAMS, (W, H), (CW, CH), [256, 512, 1024], 128, 5, 8,
                                 fmt.limits_stats(["measured_joint_pos"], lo, hi),
                                 fmt.limits_stats(["command_joint_pos"], lo, hi))
        fmt.write_rmb(a.write, pol, meta)
        fmt.write_estimator(a.write, est, CAMS, (W, H), (CW, CH))
    sched = DDIMScheduler(num_train_timesteps=100, beta_schedule="squaredcos_cap_v2", clip_sample=True,
                          set_alpha_to_one=True, steps_offset=0, prediction_type="epsilon")
    sched.set_timesteps(8)
    obs = {
        "state": torch.rand(1, 2, 7) * 2 - 1, "material": torch.full((1, 2, 4), 0.25),
        "task": torch.tensor([[[1.0, 0, 0], [1.0, 0, 0]]]),
        "front_rgb_image": torch.rand(1, 2, 3, H, W) * 2 - 1, "hand_rgb_image": torch.rand(1, 2, 3, H, W) * 2 - 1,
    }
    crop = torch.rand(1, 3, CH, CW) * 2 - 1
    vc = pol.obs_encoder.obs_nets["front_rgb_image"]
    with torch.inference_mode():
        gc = pol.global_cond(obs)
    x = torch.randn(1, 16, 7)
    t84 = torch.tensor(84)

    def full():
        g = pol.global_cond(obs)
        s = torch.randn(1, 16, 7)
        for t in sched.timesteps:
            s = sched.step(pol.model(s, t, g), t, s).prev_sample
        return s

    frames_img = [torch.rand(1, 3, CH, CW) for _ in range(2)]
    joints = torch.rand(1, 7)
    window = torch.randn(1, 10, 512 * 2 + 64)

    def est_naive():
        fs = [est.frame(frames_img, joints) for _ in range(10)]
        return est(torch.stack(fs, 1))

    def est_cached():
        f = est.frame(frames_img, joints)
        w = torch.cat([window[:, 1:], f[:, None]], 1)
        return est(w)

    ops = {
        "encoder": lambda: vc(crop),
        "unet_step": lambda: pol.model(x, t84, gc),
        "full_inference": full,
        "estimator_update_cached": est_cached,
        "estimator_update_naive": est_naive,
    }
    rss = lambda: resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # noqa: E731
    if a.serve:
        # One JSON request per line on stdin, {"op": NAME, "n": N}: N timed runs after one
        # untimed, answered with {"ms": [...]}; {"op": "rss"} answers {"peak_rss_mib": ...}. The
        # Rust side interleaves these batches with its own, so both see the same machine.
        print(json.dumps({"ready": True, "threads": a.threads, "torch": torch.__version__}), flush=True)
        with torch.inference_mode():
            for line in sys.stdin:
                req = json.loads(line)
                if req["op"] == "rss":
                    print(json.dumps({"peak_rss_mib": rss()}), flush=True)
                    continue
                fn = ops[req["op"]]
                fn()
                ms = []
                for _ in range(req["n"]):
                    t0 = time.perf_counter()
                    fn()
                    ms.append((time.perf_counter() - t0) * 1e3)
                print(json.dumps({"ms": ms}), flush=True)
        return
    out = {"threads": a.threads, "torch": torch.__version__}
    with torch.inference_mode():
        for name in ["encoder", "unet_step"]:
            out[name] = timed(ops[name], a.runs * 2)
        out["full_inference"] = timed(full, a.runs)
        out["estimator_update_naive"] = timed(est_naive, max(5, a.runs // 2))
        out["estimator_update_cached"] = timed(est_cached, a.runs)
    out["peak_rss_mib"] = rss()
    print(json.dumps(out))

if __name__ == "__main__":
    main()
