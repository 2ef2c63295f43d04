"""Closed-loop rollout speed: RoboPianist steps/s with the policy in the loop vs the bare env.

Bare = the IK nominal replayed through the same env wrapper (physics only); policy = the residual
DDIM policy (seed dims, untrained weights: speed only) sampling a chunk every Ta steps
(PolicyConfig.n_act, 8 by default).
ratio = policy / bare. The song is robopianist's bundled twinkle-twinkle (or --midi).

    .venv/bin/python benchmarks/bench_rollout.py [--ddim-steps 10] [--dims 64,128,256,512]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_ddim import _normalizer  # noqa: E402

from pandora_policy.env import SongEnv  # noqa: E402
from pandora_policy.evaluate import rollout  # noqa: E402
from pandora_policy.policy import DiffusionPolicy, PolicyConfig  # noqa: E402


def _default_midi() -> Path:
    import robopianist

    return Path(robopianist.__file__).parent / "music/data/rousseau/twinkle-twinkle-trimmed.mid"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--midi", type=Path, default=None)
    ap.add_argument("--ddim-steps", type=int, default=10)
    ap.add_argument("--dims", default="64,128,256,512")
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    env = SongEnv(args.midi or _default_midi())
    spec_mid = ((env.action_min + env.action_max) / 2).astype(np.float32)
    nominal = np.repeat(spec_mid[None], env.num_steps, axis=0)
    dims = tuple(int(x) for x in args.dims.split(","))
    policy = DiffusionPolicy(PolicyConfig(down_dims=dims), _normalizer()).eval()
    rollout(env, nominal)  # warm-up
    bare = rollout(env, nominal)
    pol = rollout(env, nominal, policy, ddim_steps=args.ddim_steps)
    bare_rate = bare.steps / bare.wall_s
    pol_rate = pol.steps / pol.wall_s
    print(f"song steps {bare.steps}, down_dims {list(dims)}, DDIM {args.ddim_steps}, "
          f"threads {args.threads}")
    print(f"bare env      {bare_rate:8.1f} steps/s")
    print(f"policy loop   {pol_rate:8.1f} steps/s  ({1e3 * pol.policy_s / pol.chunks:.1f} ms/chunk,"
          f" {pol.chunks} chunks)")
    print(f"ratio policy/bare {pol_rate / bare_rate:.2f}")


if __name__ == "__main__":
    main()
