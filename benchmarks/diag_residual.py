"""How exact a learnt residual must be to beat the nominal it corrects (no policy involved).

A residual policy executes ``action.nominal + residual_hat``. This script replays, in RoboPianist,
the episode's nominal plus *perturbed copies of the expert's own residual*
(``action - action.nominal``), so the question "how good must ``residual_hat`` be" is answered
without training anything:

* ``nominal`` (zero residual) and ``expert`` (the exact residual);
* ``scale=K``: K times the residual (what shrinking a policy's output does);
* ``lag=N`` / ``lead=N``: the residual N control steps late / early (a timing error of N x 50 ms);
* ``smooth=N``: an N-step moving average (a policy that blurs the correction in time);
* ``only=fingers|arm|right|left``: the residual on some actuators only (wrist and forearm are
  ``arm``);
* ``jitter=E``: uniform noise of +-E rad|m on every residual entry (E = 1e-6 is below float32's
  resolution of most commands: how much of the expert's figure survives any deviation at all);
* ``noise=E`` / ``noise=E/S``: the nominal alone plus uniform noise of +-E rad|m (seed S, default
  0): what any deviation from the nominal costs *it*. The stored nominal is the best of several
  open-loop replays (``retarget.nominal_passes``), so its figure is a selected sample of a chaotic
  system; a policy's residual is compared fairly against the nominal's own spread;
* ``probe=L``: the residual plus L times the error of a ridge probe fitted on the train split
  (``benchmarks/diag_policy_fit.py``'s features: the state, its one-step difference and the
  nominal at t-1, t, t+1). L = 1 is the probe itself, teacher-forced (a structured, realistic
  error); smaller L is a predictor that much closer to the truth. Printed with its R^2 against
  a zero residual, the figure :mod:`diag_policy_fit` prints for trained policies.

It also prints the residual's size: its RMS over the 44 hand actuators against the RMS of the
nominal's own step-to-step change, and the share of steps where it is below ``_QUIET`` rad|m.

    .venv/bin/python benchmarks/diag_residual.py --dataset shards/bach [--split test] [-j 2] \\
        [--variant nominal --variant lag=1 ...]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from diag_policy_fit import _HAND_ACTIONS, _probe_features, fit_probe  # noqa: E402

_DEFAULT_VARIANTS = ("nominal", "expert", "jitter=1e-6", "jitter=1e-3", "scale=0.5", "lag=1",
                     "lead=1", "smooth=3", "only=fingers", "only=arm", "probe=1", "probe=0.5", "probe=0.25")
_ARM = (0, 1, 20, 21)  # wrist J2, J1 and forearm tx, ty of one hand's 22 actions
_QUIET = 1e-3  # rad|m: a residual step below this on every actuator counts as "no correction"
_JITTER_SEED = 0
_METRICS = ("precision", "recall", "f1", "onset_f1")


def _residual(frames: dict) -> np.ndarray:
    """``action - action.nominal`` over the hand actuators, exact: float32 minus float32 taken in
    float64, so that the nominal plus it replays the stored action bit for bit (a float32
    difference is off by an ulp, which alone moves the expert's figures, see ``jitter``)."""
    return (frames["action"].astype(np.float64)
            - frames["action.nominal"].astype(np.float64))[:, :_HAND_ACTIONS]


def _mask(which: str) -> np.ndarray:
    arm = np.zeros(_HAND_ACTIONS // 2, dtype=bool)
    arm[list(_ARM)] = True
    per_hand = {"fingers": ~arm, "arm": arm}
    if which in per_hand:
        return np.concatenate([per_hand[which], per_hand[which]])
    half = _HAND_ACTIONS // 2
    sides = {"right": np.arange(_HAND_ACTIONS) < half, "left": np.arange(_HAND_ACTIONS) >= half}
    if which in sides:
        return sides[which]
    raise SystemExit(f"--variant only={which}: use fingers, arm, right or left")


def _shift(res: np.ndarray, n: int) -> np.ndarray:
    """``res`` delayed by ``n`` steps (n < 0: early), the ends repeating."""
    idx = np.clip(np.arange(len(res)) - n, 0, len(res) - 1)
    return res[idx]


def perturbed(res: np.ndarray, variant: str, probe: np.ndarray | None) -> np.ndarray:
    """The residual (N, 44) a variant executes instead of the expert's ``res``."""
    name, _, arg = variant.partition("=")
    if name == "nominal":
        return np.zeros_like(res)
    if name == "expert":
        return res
    if name == "scale":
        return float(arg) * res
    if name in ("lag", "lead"):
        return _shift(res, int(arg) if name == "lag" else -int(arg))
    if name == "smooth":
        n = int(arg)
        padded = np.pad(res, ((n // 2, n - 1 - n // 2), (0, 0)), mode="edge")
        return np.stack([padded[i : i + len(res)] for i in range(n)]).mean(0)
    if name == "only":
        return res * _mask(arg)
    if name == "jitter":
        rng = np.random.default_rng(_JITTER_SEED)
        return res + rng.uniform(-float(arg), float(arg), res.shape)
    if name == "noise":
        scale, _, seed = arg.partition("/")
        rng = np.random.default_rng(int(seed) if seed else _JITTER_SEED)
        return rng.uniform(-float(scale), float(scale), res.shape)
    if name == "probe":
        assert probe is not None
        return res + float(arg) * (probe - res)
    raise SystemExit(f"--variant {variant!r}: unknown (see the module docstring)")


def _r2_vs_zero(pred: np.ndarray, true: np.ndarray) -> float:
    return float(1.0 - ((pred - true) ** 2).sum() / max((true ** 2).sum(), 1e-12))


def _replay(job: tuple[str, int, list[str], np.ndarray | None]) -> tuple[str, list[dict]]:
    from pandora_policy.data import open_shards
    from pandora_policy.env import SongEnv, episode_midi
    from pandora_policy.evaluate import rollout

    dataset, i, variants, weights = job
    reader = open_shards(dataset)
    meta, frames = reader.episode_meta(i), reader.episode(i)
    nominal = frames["action.nominal"].astype(np.float64)
    res = _residual(frames)
    probe = None if weights is None else _probe_features(frames) @ weights
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        env = SongEnv(episode_midi(meta, tmp))
        for v in variants:
            r = perturbed(res, v, probe)
            actions = nominal.copy()
            actions[:, :_HAND_ACTIONS] += r
            m = rollout(env, actions.astype(np.float32)).metrics
            rows.append({**{k: m[k] for k in _METRICS}, "r2": _r2_vs_zero(r, res)})
    return meta["song_id"], rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--dataset", type=Path, required=True)
    ap.add_argument("--split", default="test", help="episodes to replay")
    ap.add_argument("--variant", action="append", help="repeatable; default: a standard set")
    ap.add_argument("-j", "--jobs", type=int, default=2)
    ap.add_argument("--per-song", action="store_true", help="print every song's rows too")
    args = ap.parse_args()

    from pandora_policy.data import open_shards

    variants = args.variant or list(_DEFAULT_VARIANTS)
    reader = open_shards(args.dataset)
    eps = reader.split_episodes(args.split)
    weights = None
    if any(v.startswith("probe") for v in variants):
        weights = fit_probe(reader, reader.split_episodes("train"), _residual)
    res = [_residual(reader.episode(i)) for i in eps]
    step = [np.diff(reader.episode(i)["action.nominal"][:, :_HAND_ACTIONS], axis=0) for i in eps]
    rms = np.sqrt(np.mean(np.concatenate(res) ** 2))
    rms_step = np.sqrt(np.mean(np.concatenate(step) ** 2))
    quiet = np.mean(np.concatenate([np.abs(r).max(1) < _QUIET for r in res]))
    print(f"{len(eps)} episode(s) of split {args.split!r}: residual RMS {rms:.4f} against the "
          f"nominal's step-to-step RMS {rms_step:.4f}; {quiet:.1%} of steps without a correction")

    jobs = [(str(args.dataset), i, variants, weights) for i in eps]
    with ProcessPoolExecutor(max(1, args.jobs)) as pool:
        results = list(pool.map(_replay, jobs))
    if args.per_song:
        for song, rows in results:
            for v, row in zip(variants, rows, strict=True):
                print(f"{song} | {v} | " + " / ".join(f"{row[k]:.3f}" for k in _METRICS))
    print("\n| variant | R² vs zero | precision | recall | per-step F1 | onset F1 |")
    print("|---|---:|---:|---:|---:|---:|")
    for j, v in enumerate(variants):
        mean = {k: np.mean([rows[j][k] for _, rows in results]) for k in (*_METRICS, "r2")}
        print(f"| {v} | {mean['r2']:.2f} | " + " | ".join(f"{mean[k]:.3f}" for k in _METRICS)
              + " |")


if __name__ == "__main__":
    main()
