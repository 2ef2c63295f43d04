"""Loads a PANDORA shards folder with LeRobot itself and checks what LeRobot sees.

Runs in the LeRobot venv (``scripts/setup_lerobot.sh``; ``make interop`` runs it on the demo
shards), never imports PANDORA: LeRobot's reading of the files is the thing under test.

Checks:
    * ``LeRobotDatasetMetadata``: totals, fps, tasks (the task string as the pandas index), names
      for every non-index feature, sized like the feature, stats for the observation/action
      features with every LeRobot statistic shaped like the feature, info.json ``splits`` as
      contiguous episode ranges covering the dataset;
    * ``LeRobotDataset(repo_id, root=...)``: every frame through a DataLoader, each feature's
      shape, the global index 0..N-1, and per-feature means over the frames equal to stats.json;
    * with ``delta_timestamps`` (8 future actions, 2 past states): every frame, window shapes,
      padding flags exactly where the window leaves the episode, window values equal to the
      frames they index;
    * each split loaded alone (``episodes=``): exactly its episodes' frames.

Usage: ~/.cache/pandora/lerobot-0.4.4/bin/python scripts/lerobot_check.py SHARDS [--repo-id local/NAME]
Exit status 0 when every check passes, 1 otherwise (each failure printed on one line).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch
from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata

INDEX_FEATURES = ("timestamp", "frame_index", "episode_index", "index", "task_index")
STAT_KEYS = ("mean", "std", "min", "max", "q01", "q10", "q50", "q90", "q99", "count")
N_FUTURE_ACTIONS = 8
N_PAST_STATES = 2
ACTION, STATE = "action", "observation.state"
BATCH = 64
MEAN_RTOL, MEAN_ATOL = 1e-4, 1e-5  # float32 frames summed in float64 vs stats.json


class Checks:
    """Collects failures; prints each on one line."""

    def __init__(self) -> None:
        self.failures: list[str] = []

    def expect(self, ok: bool, what: str) -> bool:
        if not ok:
            self.failures.append(what)
            print(f"FAIL {what}", flush=True)
        return ok


def _shape(ft: dict) -> tuple[int, ...]:
    shape = tuple(ft["shape"])
    return () if shape == (1,) else shape


def check_meta(meta: LeRobotDatasetMetadata, c: Checks) -> dict[str, range]:
    """Metadata checks; returns the splits as episode ranges."""
    c.expect(meta.total_episodes == len(meta.episodes), "total_episodes == episodes rows")
    c.expect(meta.total_frames == sum(meta.episodes["length"]), "total_frames == sum of lengths")
    c.expect(isinstance(meta.fps, int) and meta.fps > 0, f"fps is a positive int ({meta.fps!r})")
    tasks = list(meta.tasks.index)
    c.expect(all(isinstance(t, str) and t for t in tasks), f"task strings as the index: {tasks}")
    c.expect(list(meta.tasks["task_index"]) == list(range(len(tasks))), "task_index 0..n-1")
    for name, ft in meta.features.items():
        if name in INDEX_FEATURES:
            continue
        names, shape = ft.get("names"), _shape(ft)
        if isinstance(names, dict):
            got = tuple(len(v) for v in names.values())
        else:
            got = (len(names),) if names else None
        c.expect(got == shape, f"{name}: names sized {got}, feature {shape}")
        if name.startswith(("observation.", "action")):
            s = (meta.stats or {}).get(name)
            if not c.expect(s is not None, f"{name}: stats.json has it"):
                continue
            for key in STAT_KEYS:
                want = (1,) if key == "count" else shape
                got_shape = None if key not in s else tuple(np.asarray(s[key]).shape)
                c.expect(got_shape == want, f"{name}: stats {key} shape {got_shape}, want {want}")
            c.expect(int(np.asarray(s.get("count", [-1]))[0]) == meta.total_frames,
                     f"{name}: stats count == total_frames")
    splits: dict[str, range] = {}
    end = 0
    for split, text in (meta.info.get("splits") or {}).items():
        lo, hi = (int(x) for x in text.split(":"))
        c.expect(lo == end and hi > lo, f"split {split} {text} starts where the last ended ({end})")
        splits[split], end = range(lo, hi), hi
    c.expect(end == meta.total_episodes, f"splits cover the {meta.total_episodes} episodes")
    return splits


def check_frames(ds: LeRobotDataset, c: Checks) -> dict[str, np.ndarray]:
    """Iterates every frame; returns the global index and action of each (for later checks)."""
    feats = {n: _shape(ft) for n, ft in ds.features.items()}
    sums = {n: 0.0 for n, ft in ds.features.items() if n in (ds.meta.stats or {})}
    index, actions, n = [], [], 0
    for batch in torch.utils.data.DataLoader(ds, batch_size=BATCH, shuffle=False):
        b = len(batch["index"])
        for name, shape in feats.items():
            got = tuple(batch[name].shape)
            if got != (b, *shape):
                c.expect(False, f"{name}: batch shape {got}, want {(b, *shape)}")
                return {}
        for name in sums:
            sums[name] = sums[name] + batch[name].double().sum(0).numpy()
        index.append(batch["index"].numpy())
        actions.append(batch[ACTION].numpy())
        n += b
    c.expect(n == ds.meta.total_frames, f"iterated {n} frames of {ds.meta.total_frames}")
    idx = np.concatenate(index)
    c.expect(np.array_equal(idx, np.arange(n)), "global index 0..N-1 in order")
    for name, total in sums.items():
        want = np.asarray(ds.meta.stats[name]["mean"], dtype=np.float64)
        c.expect(np.allclose(total / n, want, rtol=MEAN_RTOL, atol=MEAN_ATOL),
                 f"{name}: mean over the frames LeRobot read == stats.json mean")
    return {"index": idx, ACTION: np.concatenate(actions)}


def check_windows(ds: LeRobotDataset, frames: dict[str, np.ndarray], c: Checks) -> None:
    """Every frame with 8 future actions and 2 past states: shapes, padding, values."""
    a_dim = _shape(ds.features[ACTION])
    s_dim = _shape(ds.features[STATE])
    ep = ds.meta.episodes
    bounds = {int(e): (int(f), int(t)) for e, f, t in zip(
        ep["episode_index"], ep["dataset_from_index"], ep["dataset_to_index"], strict=True)}
    future = np.arange(N_FUTURE_ACTIONS)
    past = np.arange(-N_PAST_STATES + 1, 1)
    n = 0
    for batch in torch.utils.data.DataLoader(ds, batch_size=BATCH, shuffle=False):
        b = len(batch["index"])
        ok = c.expect(tuple(batch[ACTION].shape) == (b, N_FUTURE_ACTIONS, *a_dim),
                      f"action window shape {tuple(batch[ACTION].shape)}")
        ok &= c.expect(tuple(batch[STATE].shape) == (b, N_PAST_STATES, *s_dim),
                       f"state window shape {tuple(batch[STATE].shape)}")
        if not ok:
            return
        for k in range(b):
            i, e = int(batch["index"][k]), int(batch["episode_index"][k])
            lo, hi = bounds[e]
            want_a = (i + future) >= hi
            want_s = (i + past) < lo
            if not (np.array_equal(batch[f"{ACTION}_is_pad"][k].numpy(), want_a)
                    and np.array_equal(batch[f"{STATE}_is_pad"][k].numpy(), want_s)):
                c.expect(False, f"frame {i}: padding flags do not mark the episode edges")
                return
            rows = np.clip(i + future, lo, hi - 1)
            if not np.array_equal(batch[ACTION][k].numpy(), frames[ACTION][rows]):
                c.expect(False, f"frame {i}: action window != the frames it indexes")
                return
        n += b
    c.expect(n == ds.meta.total_frames, f"windows: iterated {n} frames")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("shards", type=Path)
    ap.add_argument("--repo-id", default="local/pandora")
    args = ap.parse_args()
    root = args.shards.resolve()
    if not (root / "meta" / "info.json").is_file():
        print(f"lerobot_check: {root} is not a shards folder (no meta/info.json)")
        return 1
    c = Checks()
    t0 = time.perf_counter()
    try:
        run_checks(args.repo_id, root, c)
    except Exception as e:  # noqa: BLE001  (any LeRobot failure to load is the finding)
        cause = f" (cause: {type(e.__cause__).__name__}: {e.__cause__})" if e.__cause__ else ""
        c.expect(False, f"LeRobot raised {type(e).__name__}: {e}{cause}")
    dt = time.perf_counter() - t0
    if c.failures:
        print(f"lerobot_check: {len(c.failures)} check(s) failed ({dt:.1f} s)")
        return 1
    print(f"lerobot_check: LeRobot loads {root.name}: all checks passed ({dt:.1f} s)")
    return 0


def run_checks(repo_id: str, root: Path, c: Checks) -> None:
    """Every check, in order; a LeRobot exception propagates to :func:`main`."""
    meta = LeRobotDatasetMetadata(repo_id, root=root)
    splits = check_meta(meta, c)
    print(f"meta: {meta.total_episodes} episodes, {meta.total_frames} frames, fps {meta.fps}, "
          f"{len(meta.tasks)} tasks, splits {meta.info.get('splits')}", flush=True)

    ds = LeRobotDataset(repo_id, root=root)
    item = ds[0]
    print("frame 0: " + ", ".join(f"{k} {tuple(v.shape)}" for k, v in item.items()
                                  if hasattr(v, "shape") and k not in INDEX_FEATURES)
          + f", task {item['task']!r}", flush=True)
    c.expect(item["task"] in set(meta.tasks.index), "frame 0's task string is a task")
    frames = check_frames(ds, c)
    print(f"plain: {len(ds)} frames iterated", flush=True)

    fps = meta.fps
    delta = {ACTION: [k / fps for k in range(N_FUTURE_ACTIONS)],
             STATE: [k / fps for k in range(-N_PAST_STATES + 1, 1)]}
    wds = LeRobotDataset(repo_id, root=root, delta_timestamps=delta)
    if frames:
        check_windows(wds, frames, c)
    print(f"delta_timestamps: {len(wds)} frames iterated ({N_FUTURE_ACTIONS} future actions, "
          f"{N_PAST_STATES} states)", flush=True)

    for split, eps in splits.items():
        sub = LeRobotDataset(repo_id, root=root, episodes=list(eps))
        want = int(sum(meta.episodes[e]["length"] for e in eps))
        got_eps = sorted({int(x) for x in sub.hf_dataset["episode_index"]})
        c.expect(len(sub) == want and got_eps == list(eps),
                 f"split {split}: {len(sub)} frames of episodes {got_eps}, want {want} of "
                 f"{list(eps)}")
        print(f"split {split}: episodes {eps.start}..{eps.stop - 1}, {len(sub)} frames", flush=True)



if __name__ == "__main__":
    sys.exit(main())
