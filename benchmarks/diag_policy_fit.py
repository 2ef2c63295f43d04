"""How much of the expert's residual a trained policy predicts, on the expert's own observations.

For each episode of ``--split`` (and of the train split, for comparison), the policy samples a
chunk at every ``--stride``-th step from the demonstration's observation window (teacher forcing:
no closed loop, no drift) and its executed first step is compared with the episode's residual
``action - action.nominal`` over the 44 hand actions. Printed per episode:

* the policy's R^2 against the episode mean (1: perfect; 0: no better than a constant; < 0:
  worse) and against a zero residual (< 0: the nominal alone is closer than nominal + policy);
* the same for a ridge-regression probe fitted on the train split's episodes with features
  (``observation.state``, its one-step difference, ``action.nominal`` at t-1, t, t+1): how much a
  linear feedback law of what the policy could be given explains. (The probe is a diagnostic,
  not a policy.)

A policy whose teacher-forced R^2 is near 0 on its own training songs underfits; one that fits
train but not test does not generalise; one that fits both but plays worse than the nominal in
``pandora eval`` suffers from closed-loop drift.

    .venv/bin/python benchmarks/diag_policy_fit.py --checkpoint runs/s5 --dataset shards/bach \\
        [--split test] [--stride 4]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

_HAND_ACTIONS = 44  # both hands' actuators; the sustain is the same in action and nominal
_RIDGE = 1e-3  # ridge strength, relative to the number of samples


def feature_rows(state: np.ndarray, prev: np.ndarray, before: np.ndarray, nominal: np.ndarray,
                 after: np.ndarray) -> np.ndarray:
    """(n, F) probe features from n steps' state, the state a step before, and the nominal at
    t-1, t and t+1 (the probe's one layout; a constant column last)."""
    return np.hstack([state, state - prev, before, nominal, after, np.ones((len(state), 1))])


def _probe_features(frames: dict) -> np.ndarray:
    s = frames["observation.state"].astype(np.float64)
    nom = frames["action.nominal"].astype(np.float64)
    return feature_rows(s, np.vstack([s[:1], s[:-1]]), np.vstack([nom[:1], nom[:-1]]), nom,
                        np.vstack([nom[1:], nom[-1:]]))


def _residual(frames: dict) -> np.ndarray:
    return (frames["action"] - frames["action.nominal"])[:, :_HAND_ACTIONS].astype(np.float64)


def ridge_weights(x: np.ndarray, y: np.ndarray, ridge: float) -> np.ndarray:
    """Ridge regression weights (F, K) of ``y`` on ``x``, the strength relative to len(x)."""
    return np.linalg.solve(x.T @ x + ridge * len(x) * np.eye(x.shape[1]), x.T @ y)


def fit_probe(reader, episodes, residual=_residual) -> np.ndarray:
    """The ridge probe's weights (F, 44), fitted on ``episodes``: ``_probe_features @ w``
    predicts ``residual`` (the 44 hand actuators' residual of an episode's frames)."""
    frames = [reader.episode(i) for i in episodes]
    return ridge_weights(np.vstack([_probe_features(f) for f in frames]),
                         np.vstack([residual(f) for f in frames]), _RIDGE)


def _r2(pred: np.ndarray, true: np.ndarray) -> tuple[float, float]:
    res = ((pred - true) ** 2).sum()
    return (1.0 - res / ((true - true.mean(0)) ** 2).sum(), 1.0 - res / (true ** 2).sum())


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--checkpoint", type=Path, required=True)
    ap.add_argument("--dataset", type=Path, required=True)
    ap.add_argument("--split", default="test", help="episodes to score besides the train split")
    ap.add_argument("--stride", type=int, default=4, help="score every N-th step")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--temperature", type=float, default=1.0,
                    help="scale of DDIM's initial noise (0: deterministic from the origin)")
    args = ap.parse_args()

    import torch

    from pandora_policy.data import _load_episode, _window, open_shards
    from pandora_policy.policy import load_policy

    torch.set_num_threads(2)
    policy = load_policy(args.checkpoint, use_ema=True)
    h = policy.config.horizons
    target = policy.normalizer.features["target"]
    reader = open_shards(args.dataset)
    w = fit_probe(reader, reader.split_episodes("train"))
    gen = torch.Generator().manual_seed(args.seed)
    ids = reader.song_ids()
    print("episode | split | policy R2 (vs mean / vs zero) | linear probe R2 (vs mean / vs zero)")
    for split in dict.fromkeys(("train", args.split)):
        for i in reader.split_episodes(split):
            frames = reader.episode(i)
            ep = _load_episode(reader, i, policy.normalizer)
            steps = list(range(0, len(ep.cond), args.stride))
            cond = torch.from_numpy(np.stack([_window(ep, t, h)[0] for t in steps]))
            shape = (len(steps), policy.config.n_pred, policy.config.action_dim)
            x_init = args.temperature * torch.randn(shape, generator=gen)
            with torch.no_grad():
                out = policy.sample_normalized(cond, None, None, gen, x_init).float().numpy()
            pred = target.unnormalize(out[:, h.n_obs - 1])[:, :_HAND_ACTIONS]
            true = _residual(frames)[steps]
            probe = (_probe_features(frames) @ w)[steps]
            p, q = _r2(pred, true), _r2(probe, true)
            print(f"{ids[i]} | {split} | {p[0]:.3f} / {p[1]:.3f} | {q[0]:.3f} / {q[1]:.3f}",
                  flush=True)


if __name__ == "__main__":
    main()
