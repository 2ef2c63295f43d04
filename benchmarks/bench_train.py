"""Training samples/s on CPU for each down-dims setting (batch 64, To 2, Tp 16).

Ours = the policy's full optimiser step as `pandora train` runs it (DDPM loss, backward, grad
clipping, AdamW, LR schedule, EMA update); raw = the bare U-Net forward + backward + AdamW on the
same batch (the library floor). ratio = ours / raw (1.0 = no overhead).

    .venv/bin/python benchmarks/bench_train.py [--dims "64,128,256,512;256,512,1024"] [--threads N]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_ddim import _normalizer  # noqa: E402

from pandora_policy.policy import EMA, DiffusionPolicy, PolicyConfig
from pandora_policy.train import lr_lambda


def _rate(step, batch: int, n: int) -> float:
    step()
    t = time.perf_counter()
    for _ in range(n):
        step()
    return batch * n / (time.perf_counter() - t)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--dims", default="64,128,256,512;256,512,1024")
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--iters", type=int, default=5)
    ap.add_argument("--threads", type=int, default=0, help="0: torch default")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    print(f"batch {args.batch}, threads {torch.get_num_threads()}")
    print(f"{'down_dims':>20} {'params M':>9} {'ours/s':>8} {'raw/s':>8} {'ratio':>6}")
    for spec in args.dims.split(";"):
        _bench(spec, args.batch, args.iters)


def _bench(spec: str, batch: int, iters: int) -> None:
    dims = tuple(int(x) for x in spec.split(","))
    torch.manual_seed(0)
    policy = DiffusionPolicy(PolicyConfig(down_dims=dims), _normalizer())
    ema = EMA(policy)
    opt = torch.optim.AdamW(policy.parameters(), lr=1e-4)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: lr_lambda(s, 1000, 10, 1e-4, 1e-6))
    cond = torch.randn(batch, policy.cond_dim)
    target = torch.rand(batch, 16, 45) * 2 - 1
    gen = torch.Generator().manual_seed(0)

    def ours():
        loss = policy(cond, target, gen)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(policy.parameters(), 1.0)
        opt.step()
        sched.step()
        ema.update(policy)

    unet = policy.unet
    ts = torch.randint(0, 100, (batch,))
    noise = torch.randn_like(target)
    raw_opt = torch.optim.AdamW(unet.parameters(), lr=1e-4)

    def raw():
        loss = torch.nn.functional.mse_loss(unet(target, ts, cond), noise)
        raw_opt.zero_grad(set_to_none=True)
        loss.backward()
        raw_opt.step()

    a, b = _rate(ours, batch, iters), _rate(raw, batch, iters)
    n_params = sum(p.numel() for p in policy.parameters()) / 1e6
    print(f"{spec:>20} {n_params:>9.1f} {a:>8.1f} {b:>8.1f} {a / b:>6.2f}")


if __name__ == "__main__":
    main()
