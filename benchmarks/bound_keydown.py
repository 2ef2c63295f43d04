"""How much of the goal's key-down time two Shadow Hands could hold at best, given the fingering.

An upper bound on the key-down coverage (and on RoboPianist's per-step F1) that no plan or
controller of the retarget stage can pass, so that a song's figures can be read against what the
robot allows rather than against 1. It keeps every goal-on (step, key) pair of the song's
fingering (``trajectory.parquet``: which finger holds which key, the planner's or the video's)
except one kind of loss no schedule avoids: a hand holding a key while its next onset lies beyond
its widest span (thumb to little, :data:`pandora_data.music.planner.HAND_REACH_THUMB_M`) must let
go before its forearm travels the excess distance, and the forearm slide (a position servo,
:func:`pandora_data.robot.servo.forearm_servos`) needs a least number of control steps for that
travel even with commands planned against its dynamics (:func:`~pandora_data.robot.servo.
plan_commands`, the stage's forearm planner). Everything else is taken at its best: fingers move
and press instantly, a hand holds a key while stretching toward the onset as far as its span
allows, the slide's command has the whole ctrlrange's length as a lever in either direction,
it only has to arrive within ``_ARRIVE_M`` at under ``_ARRIVE_V_M_S``, and the two hands never
get in each other's way. So the bound is optimistic; a song whose achieved figures are far below
it loses time elsewhere (the plan's releases, the servos' lag while holding, missed presses).

The per-step F1 bound is that of a replay pressing exactly the kept pairs: precision 1, recall
the coverage bound.

    .venv/bin/python benchmarks/bound_keydown.py WORKDIR [WORKDIR ...]   # every finished song
    .venv/bin/python benchmarks/bound_keydown.py WORKDIR/SONG [...]
"""

from __future__ import annotations

import argparse
import json
import sys
from functools import lru_cache
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np  # noqa: E402
from diag_keydown import song_dirs  # noqa: E402

from pandora_data import metrics, schema, tables  # noqa: E402
from pandora_data.music.planner import HAND_REACH_THUMB_M  # noqa: E402
from pandora_data.piano import geometry  # noqa: E402
from pandora_data.robot.plan import hold_before  # noqa: E402
from pandora_data.robot.schedule import press_starts  # noqa: E402
from pandora_data.stages.retarget import fingered_key_of_finger  # noqa: E402

_ARRIVE_M = 0.005  # the hand is in place this close to where it must be ...
_ARRIVE_V_M_S = 0.1  # ... moving no faster than this (a hand sliding in strikes neighbours)
_MAX_LEAP_STEPS = 40  # a leap needing longer than this (2 s) counts as this long
_SETTLE_STEPS = 20  # steps after the arrival the servo plan is asked to stay there


@lru_cache(maxsize=1)
def _slides():
    """Per hand, the forearm_tx servo model and its ctrlrange's length (m)."""
    from pandora_data.robot.action import FOREARM_ACTIONS, _action_map
    from pandora_data.robot.scene import hands_scene
    from pandora_data.robot.servo import forearm_servos

    scene = hands_scene()
    servos = forearm_servos(scene, schema.CONTROL_TIMESTEP_S)
    _, lo, hi = _action_map(scene)
    lo, hi = lo[FOREARM_ACTIONS].reshape(2, 2), hi[FOREARM_ACTIONS].reshape(2, 2)
    return [(servos[h][0], float(hi[h, 0] - lo[h, 0])) for h in range(2)]


@lru_cache(maxsize=4096)
def leap_steps(hand: int, distance_mm: int) -> int:
    """Fewest control steps in which hand's forearm slide, at rest, can travel ``distance_mm``
    and be there (within ``_ARRIVE_M``, slower than ``_ARRIVE_V_M_S``) at the end of the last."""
    from pandora_data.robot.servo import plan_commands

    if distance_mm <= _ARRIVE_M * 1000:
        return 0
    model, lever = _slides()[hand]
    d = distance_mm / 1000.0
    for k in range(1, _MAX_LEAP_STEPS + 1):
        n = k + _SETTLE_STEPS
        target = np.full(n, d)
        weight = np.zeros(n)
        weight[k - 1:] = 1.0
        u, x = plan_commands(model, target, weight, weight.copy(), -lever, lever)
        xs, vs = model.simulate(u)
        if abs(xs[k - 1] - d) <= _ARRIVE_M and abs(vs[k - 1]) <= _ARRIVE_V_M_S:
            return k
    return _MAX_LEAP_STEPS


def bound(kof: np.ndarray, goal: np.ndarray) -> tuple[np.ndarray, int]:
    """The goal-on pairs the fingering ``kof`` (T, 10) keeps at best, and the holds cut.

    Returns:
        ((T, 88) bool kept goal-on pairs, number of holds cut for a leap).
    """
    y = geometry().center[:, 1]
    keep = metrics.schedule_keys(kof) & goal
    starts = press_starts(kof)
    cuts = 0
    for h in range(2):
        fingers = range(schema.FINGERS_PER_HAND * h, schema.FINGERS_PER_HAND * (h + 1))
        for t0 in np.nonzero(starts[:, list(fingers)].any(axis=1))[0]:
            new = [int(kof[t0, f]) for f in fingers if starts[t0, f]]
            for f in fingers:
                # A hand that lets go a step before its onset still has to get there.
                hold = hold_before(kof, int(t0), f, _MAX_LEAP_STEPS)
                if hold is None or (starts[t0, f] and kof[t0 - 1, f] >= 0):
                    continue  # none, or f goes legato onto its own next key at t0
                start, end, key = hold
                excess = float(np.ptp(y[new + [key]])) - HAND_REACH_THUMB_M
                if excess <= 0.0:
                    continue
                need = leap_steps(h, int(np.floor(excess * 1000)))
                first = max(int(t0) - need, start + 1)  # the onset step itself is always played
                if first < end:
                    keep[first:end, key] = False
                    cuts += 1
    return keep, cuts


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("paths", nargs="+", type=Path, help="work dirs or song folders")
    args = ap.parse_args(argv)
    rows = []
    print(f"{'song':28s} {'goal-on':>8s} {'fingered':>9s} {'bound':>7s} {'F1 bound':>9s} "
          f"{'cuts':>5s} {'expert cov':>11s} {'expert F1':>10s}")
    for d in song_dirs(args.paths, "trajectory.parquet", "bound_keydown.py",
                       "run the align stage first"):
        traj, _ = tables.read_table(d / "trajectory.parquet")
        goal = np.asarray(traj["goal"])[:, :schema.NUM_KEYS] > 0.5
        kof = fingered_key_of_finger(np.asarray(traj["fingering"]), np.asarray(traj["key_of_finger"]))
        keep, cuts = bound(kof, goal)
        on = int(goal.sum())
        fingered = float((metrics.schedule_keys(kof) & goal).sum() / max(on, 1))
        cov = float(keep.sum() / max(on, 1))
        f1 = 2 * cov / (1 + cov) if cov > 0 else 0.0
        report = d / "reports" / "retarget.json"
        replay = json.loads(report.read_text()).get("replay", {}) if report.exists() else {}
        rows.append((cov, f1, replay.get("coverage"), replay.get("f1")))
        exp_cov = f"{replay['coverage']:.3f}" if "coverage" in replay else "-"
        exp_f1 = f"{replay['f1']:.3f}" if "f1" in replay else "-"
        print(f"{d.name:28s} {on:8d} {fingered:9.3f} {cov:7.3f} {f1:9.3f} {cuts:5d} "
              f"{exp_cov:>11s} {exp_f1:>10s}")
    if len(rows) > 1:
        got = [r for r in rows if r[2] is not None]
        print(f"{'mean of ' + str(len(rows)):28s} {'':8s} {'':9s} {np.mean([r[0] for r in rows]):7.3f} "
              f"{np.mean([r[1] for r in rows]):9.3f} {'':5s} "
              + (f"{np.mean([r[2] for r in got]):11.3f} {np.mean([r[3] for r in got]):10.3f}"
                 if got else ""))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
