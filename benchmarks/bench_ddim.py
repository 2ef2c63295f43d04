"""DDIM latency for one action chunk (batch 1, Tp = 16) vs the number of denoising steps, on CPU.

Prints ms per chunk for the policy's sampler (FiLM parameters of all steps precomputed in one
batched pass, precomputed schedule, inference mode) and, as the raw-library reference on the same
input, a naive loop calling the U-Net's full forward at each step; ratio = naive / ours.

    .venv/bin/python benchmarks/bench_ddim.py [--dims 64,128,256,512] [--threads 1]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from pandora_data.schema import ACTION_DIM, GOAL_DIM, N_STEPS_LOOKAHEAD, STATE_DIM
from pandora_policy.data import FeatureRange, Normalizer
from pandora_policy.policy import DiffusionPolicy, PolicyConfig

_REPEATS = 20


def _normalizer() -> Normalizer:
    g = (N_STEPS_LOOKAHEAD + 1, GOAL_DIM)
    feats = {
        "observation.state": FeatureRange(np.full(STATE_DIM, -1.0), np.full(STATE_DIM, 1.0)),
        "observation.goal": FeatureRange(np.zeros(g), np.ones(g)),
        "target": FeatureRange(np.full(ACTION_DIM, -0.1), np.full(ACTION_DIM, 0.1)),
    }
    return Normalizer(feats)


def _time(fn, repeats: int = _REPEATS) -> float:
    fn()
    fn()
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return 1e3 * float(np.median(ts))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--dims", default="64,128,256,512")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--steps", default="1,2,5,10,20")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    dims = tuple(int(x) for x in args.dims.split(","))
    policy = DiffusionPolicy(PolicyConfig(down_dims=dims), _normalizer()).eval()
    n_params = sum(p.numel() for p in policy.parameters()) / 1e6
    cond = torch.randn(1, policy.cond_dim)
    print(f"down_dims {list(dims)} ({n_params:.1f} M params), threads {args.threads}, Tp 16")
    print(f"{'steps':>5} {'ours ms':>9} {'naive ms':>9} {'ratio':>6}")
    for k in (int(s) for s in args.steps.split(",")):
        sampler = policy.sampler(k, 0.0)

        def ours(k=k):
            policy.sample_normalized(cond, steps=k, generator=torch.Generator().manual_seed(0))

        @torch.inference_mode()
        def naive(sampler=sampler):
            x = torch.randn(1, 16, ACTION_DIM, generator=torch.Generator().manual_seed(0))
            for i, t in enumerate(sampler.timesteps.tolist()):
                eps = policy.unet(x, torch.tensor([t]), cond)
                x = sampler.step(i, x, eps)

        a, b = _time(ours), _time(naive)
        print(f"{k:>5} {a:>9.2f} {b:>9.2f} {b / a:>6.2f}")


if __name__ == "__main__":
    main()
