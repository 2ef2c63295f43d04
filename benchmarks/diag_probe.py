"""How much of the expert's residual any observation explains on unseen songs, and how that grows
with the number of training songs (no diffusion policy involved).

Fits probes of the residual ``action - action.nominal`` (the 44 hand actuators) on the train
split's first N songs (by the id hash, as ``pandora train --max-songs N`` takes them) and prints
their mean R^2 on the test split's episodes, per feature set and N:

* ``base``: ``benchmarks/diag_policy_fit.py``'s features (the state, its one-step difference, the
  nominal at t-1, t, t+1);
* ``+piano``: with ``observation.piano_state`` (the simulated key activations before the step:
  whether each key is down, what a closed loop reacts to);
* ``+goal``: with ``observation.goal`` (the goal piano roll, current step and lookahead);
* ``+piano+goal``: both.

Probes are ridge regressions on standardised features and, with ``--mlp``, a two-layer MLP (a
check that the residual is not a nonlinear function of the same features that a linear probe
misses). ``benchmarks/diag_residual.py`` says how exact a residual must be to beat the nominal
(R^2 against zero near 0.9 on the chorales); this script says how close observations get.

With ``--play``, the ``base`` ridge probe fitted on the most training songs is also played as a
closed-loop feedback policy in RoboPianist on the unseen episodes (each step's action: the
nominal plus the probe of the observed state; no diffusion, no chunks), beside the nominal alone:
a teacher-forced R^2 says little about what a feedback law does once its own errors move the
state.

    .venv/bin/python benchmarks/diag_probe.py --dataset shards/bach [--songs 2,5,15,50] [--mlp] \\
        [--play [-j 2]]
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

from diag_policy_fit import (  # noqa: E402
    _HAND_ACTIONS,
    _probe_features,
    _r2,
    feature_rows,
    ridge_weights,
)
from diag_residual import _residual  # noqa: E402

_FEATURE_SETS = ("base", "+piano", "+goal", "+piano+goal")
_RIDGES = (1e-2, 1e-1)  # ridge strengths tried, relative to the number of samples
# Standard-deviation floor of a standardised feature: a key never pressed in the training songs
# has std 0, and one press of it in a test song must not become a huge input.
_STD_FLOOR = 0.05
_MLP_HIDDEN = 256
_MLP_EPOCHS = 8  # about the sample visits of the learning curve's 3000 steps x 32 on 15 songs
_MLP_BATCH = 256
_MLP_LR = 1e-3
_MLP_WEIGHT_DECAY = 1e-2
_SEED = 0
_PLAY_RIDGE = 1e-1  # the played probe's ridge strength (the better one on 15 chorales)


def features(frames: dict, which: str) -> np.ndarray:
    """(T, F) probe features of one episode for feature set ``which`` (see the module docstring)."""
    parts = [_probe_features(frames)[:, :-1]]  # the constant column is the standardised mean here
    if "piano" in which:
        parts.append(frames["observation.piano_state"].astype(np.float64))
    if "goal" in which:
        goal = frames["observation.goal"].astype(np.float64)
        parts.append(goal.reshape(len(goal), -1))
    return np.hstack(parts)


class _Standard:
    def __init__(self, x: np.ndarray) -> None:
        self.mean, self.std = x.mean(0), np.maximum(x.std(0), _STD_FLOOR)

    def __call__(self, x: np.ndarray) -> np.ndarray:
        return (x - self.mean) / self.std


class RidgeProbe:
    """A ridge regression ``x -> y`` fitted on standardised ``x``, called on new ``x``.

    A plain object (not a closure) so that ``--play`` hands the fitted probe to its rollout
    workers instead of the training data.
    """

    def __init__(self, x: np.ndarray, y: np.ndarray, ridge: float) -> None:
        self.standard, self.mean = _Standard(x), y.mean(0)
        self.weights = ridge_weights(self.standard(x), y - self.mean, ridge)

    def __call__(self, x: np.ndarray) -> np.ndarray:
        return self.standard(x) @ self.weights + self.mean


def mlp_probe(x: np.ndarray, y: np.ndarray):
    """A two-layer MLP ``x -> y`` (standardised inputs and outputs); returns its predictor."""
    import torch

    torch.manual_seed(_SEED)
    st, ym, ys = _Standard(x), y.mean(0), np.maximum(y.std(0), 1e-9)
    net = torch.nn.Sequential(torch.nn.Linear(x.shape[1], _MLP_HIDDEN), torch.nn.GELU(),
                              torch.nn.Linear(_MLP_HIDDEN, _MLP_HIDDEN), torch.nn.GELU(),
                              torch.nn.Linear(_MLP_HIDDEN, y.shape[1]))
    opt = torch.optim.AdamW(net.parameters(), _MLP_LR, weight_decay=_MLP_WEIGHT_DECAY)
    xt = torch.tensor(st(x), dtype=torch.float32)
    yt = torch.tensor((y - ym) / ys, dtype=torch.float32)
    for _ in range(_MLP_EPOCHS):
        perm = torch.randperm(len(xt))
        for b in range(0, len(xt), _MLP_BATCH):
            k = perm[b:b + _MLP_BATCH]
            loss = ((net(xt[k]) - yt[k]) ** 2).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()

    def predict(q: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            return net(torch.tensor(st(q), dtype=torch.float32)).numpy() * ys + ym

    return predict


def _play(job: tuple[str, int, RidgeProbe | None]) -> tuple[str, dict]:
    """Plays episode ``i`` with the nominal plus ``predict`` of each step (None: the nominal)."""
    from pandora_policy.data import STATE, open_shards
    from pandora_policy.env import SongEnv, episode_midi
    from pandora_policy.evaluate import metrics_of

    dataset, i, predict = job
    reader = open_shards(dataset)
    nominal = reader.episode(i)["action.nominal"].astype(np.float64)
    with tempfile.TemporaryDirectory() as tmp:
        env = SongEnv(episode_midi(reader.episode_meta(i), tmp))
        obs = env.reset()
        prev = obs[STATE].astype(np.float64)
        n = min(len(nominal), env.num_steps)
        for t in range(n):
            state = obs[STATE].astype(np.float64)
            action = nominal[t].copy()
            if predict is not None:
                # diag_policy_fit's features of step t, from what the rollout has observed
                # (without the constant column, as features() has them).
                x = feature_rows(state[None], prev[None], nominal[None, max(t - 1, 0)],
                                 nominal[None, t], nominal[None, min(t + 1, n - 1)])[:, :-1]
                action[:_HAND_ACTIONS] += predict(x)[0]
            prev = state
            obs, over = env.step(action)
            if over:
                break
        return reader.song_ids()[i], metrics_of(env.record())


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--dataset", type=Path, required=True)
    ap.add_argument("--songs", default="2,5,15,50", help="training-set sizes (comma-separated)")
    ap.add_argument("--split", default="test", help="the unseen episodes to score")
    ap.add_argument("--mlp", action="store_true", help="also fit an MLP probe per feature set")
    ap.add_argument("--play", action="store_true",
                    help="play the base ridge probe of the most songs as a closed-loop policy")
    ap.add_argument("-j", "--jobs", type=int, default=2, help="rollouts in parallel (--play)")
    args = ap.parse_args()

    from pandora_policy.data import first_songs, open_shards

    reader = open_shards(args.dataset)
    train_all, unseen = reader.split_episodes("train"), reader.split_episodes(args.split)
    frames = {i: reader.episode(i) for i in train_all + unseen}
    res = {i: _residual(f) for i, f in frames.items()}
    sizes = sorted({min(int(n), len(train_all)) for n in args.songs.split(",") if n.strip()})
    print(f"{len(train_all)} train and {len(unseen)} {args.split!r} episodes; mean R^2 on the "
          f"{args.split} episodes (vs their mean / vs zero, i.e. the nominal)")
    print("\n| train songs | features | probe | R² train | R² unseen (vs mean / vs zero) |")
    print("|---:|---|---|---:|---:|")
    for n in sizes:
        train = first_songs(reader, train_all, n)
        for which in _FEATURE_SETS:
            feats = {i: features(frames[i], which) for i in train + unseen}
            x = np.vstack([feats[i] for i in train])
            y = np.vstack([res[i] for i in train])
            probes = {f"ridge {lam:g}": RidgeProbe(x, y, lam) for lam in _RIDGES}
            if args.mlp:
                probes["mlp"] = mlp_probe(x, y)
            for name, predict in probes.items():
                fit = np.mean([_r2(predict(feats[i]), res[i])[0] for i in train])
                scores = np.array([_r2(predict(feats[i]), res[i]) for i in unseen])
                print(f"| {n} | {which} | {name} | {fit:.3f} | {scores[:, 0].mean():.3f} / "
                      f"{scores[:, 1].mean():.3f} |", flush=True)
    if not args.play:
        return
    train = first_songs(reader, train_all, sizes[-1])
    probe = RidgeProbe(np.vstack([features(frames[i], "base") for i in train]),
                       np.vstack([res[i] for i in train]), _PLAY_RIDGE)
    jobs = [(str(args.dataset), i, p) for i in unseen for p in (None, probe)]
    with ProcessPoolExecutor(max(1, args.jobs)) as pool:
        played = list(pool.map(_play, jobs))
    print(f"\nclosed loop on the {args.split} episodes, the base ridge probe ({_PLAY_RIDGE:g}) of "
          f"{len(train)} training songs as a feedback policy (per-step F1 / onset F1):")
    print("\n| song | nominal | nominal + probe |\n|---|---:|---:|")
    for (song, nom), (_, probe) in zip(played[::2], played[1::2], strict=True):
        print(f"| {song} | {nom['f1']:.3f} / {nom['onset_f1']:.3f} | {probe['f1']:.3f} / "
              f"{probe['onset_f1']:.3f} |")
    nom_f1 = np.mean([[m["f1"], m["onset_f1"]] for _, m in played[::2]], axis=0)
    probe_f1 = np.mean([[m["f1"], m["onset_f1"]] for _, m in played[1::2]], axis=0)
    above = sum(p["f1"] > q["f1"] for (_, q), (_, p) in zip(played[::2], played[1::2],
                                                             strict=True))
    print(f"| mean | {nom_f1[0]:.3f} / {nom_f1[1]:.3f} | {probe_f1[0]:.3f} / {probe_f1[1]:.3f} "
          f"({above} of {len(unseen)} above the nominal) |")


if __name__ == "__main__":
    main()
