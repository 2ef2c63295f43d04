"""Where retargeted episodes lose key-down time against their goal (song folders of a work dir).

Reads each song's ``trajectory.parquet`` (the goal, the fingering) and ``retarget_extra.parquet``
(the kept pass's and the nominal's key states, the kept plan's press schedule) and prints, for the
expert and the nominal, the goal-on steps by cause (:func:`pandora_data.metrics.coverage_losses`,
the breakdown the retarget stage reports as ``coverage_causes``; computed here from the files, so
it also reads work dirs built before the stage reported it), per song and their mean; with
``--timing``, also each song's histograms of key-down start/end minus goal start/end (steps).

    .venv/bin/python benchmarks/diag_keydown.py WORKDIR/SONG [WORKDIR/SONG ...] [--timing]
    .venv/bin/python benchmarks/diag_keydown.py WORKDIR [--timing]   # every finished song
"""

from __future__ import annotations

import argparse
import sys
from collections import Counter
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from pandora_data import metrics, tables  # noqa: E402
from pandora_data.schema import NUM_KEYS  # noqa: E402
from pandora_data.stages.retarget import fingered_key_of_finger  # noqa: E402

_EXTRA = "retarget_extra.parquet"
# Short column heads for the causes, in metrics.COVERAGE_CAUSES order.
_HEADS = ("down", "unfing", "unplan", "p_letgo", "p_gap", "k_miss", "k_late", "k_letgo", "k_bounce")


def _load(song_dir: Path) -> tuple[dict, dict]:
    """A finished song folder's ``retarget_extra.parquet`` and ``trajectory.parquet`` columns."""
    extra, _ = tables.read_table(song_dir / _EXTRA)
    traj, _ = tables.read_table(song_dir / "trajectory.parquet")
    return extra, traj


def song_dirs(paths: list[Path], marker: str, script: str, fix: str) -> list[Path]:
    """The song folders among ``paths`` (song folders, or work dirs: every song in them) that
    hold ``marker``; exits with one line naming ``script`` and ``fix`` if there is none."""
    songs = []
    for p in paths:
        songs += [p] if (p / marker).exists() else sorted(d.parent for d in p.glob(f"*/{marker}"))
    if not songs:
        sys.exit(f"{script}: no song folder with {marker} among {', '.join(map(str, paths))}; {fix}")
    return songs


def causes(extra: dict, traj: dict) -> dict[str, dict[str, float]]:
    """{"expert" | "nominal": coverage_losses(...)} of one song's files."""
    n = len(extra["key_states"])
    goal = np.asarray(traj["goal"])[:n]
    kof = fingered_key_of_finger(np.asarray(traj["fingering"])[:n],
                                 np.asarray(traj["key_of_finger"])[:n])
    fingered = metrics.schedule_keys(kof)
    planned = metrics.schedule_keys(np.asarray(extra["led_key_of_finger"])[:n])
    return {name: metrics.coverage_losses(np.asarray(extra[col]), goal, fingered, planned)
            for name, col in (("expert", "key_states"), ("nominal", "nominal_key_states"))}


def timing(name: str, extra: dict, traj: dict) -> str:
    """Key-down start/end minus goal start/end histograms, and notes never pressed (a line)."""
    keys = np.asarray(extra["key_states"]).astype(bool)
    n = len(keys)
    goal = np.asarray(traj["goal"])[:n, :NUM_KEYS] > 0.5
    never, starts, ends = 0, Counter(), Counter()
    for key in range(NUM_KEYS):
        for s, e in metrics.note_runs(goal[:, key]):
            down = keys[s:e, key]
            if not down.any():
                never += 1
                continue
            a = s + int(np.argmax(down))
            while a > 0 and keys[a - 1, key]:
                a -= 1
            b = s + len(down) - 1 - int(np.argmax(down[::-1]))
            while b + 1 < n and keys[b + 1, key]:
                b += 1
            starts[int(a - s)] += 1
            ends[int(b + 1 - e)] += 1
    return (f"  {name}: notes never pressed {never}; key-down start - goal start "
            f"{dict(sorted(starts.items()))}; key-down end - goal end {dict(sorted(ends.items()))}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("paths", type=Path, nargs="+", help="song folders, or a work dir")
    ap.add_argument("--timing", action="store_true", help="also the start/end histograms")
    args = ap.parse_args()
    songs = song_dirs(args.paths, _EXTRA, "diag_keydown.py", "run the retarget stage first")
    rows = {"expert": [], "nominal": []}
    print(f"{'song':<28} {'who':<8} " + " ".join(f"{h:>8}" for h in _HEADS))
    timings = []  # printed after the table, each song's files read once
    for d in songs:
        files = _load(d)
        if args.timing:
            timings.append(timing(d.name, *files))
        for who, c in causes(*files).items():
            rows[who].append([c[k] for k in metrics.COVERAGE_CAUSES])
            print(f"{d.name:<28} {who:<8} " + " ".join(f"{v:8.3f}" for v in rows[who][-1]))
    if len(songs) > 1:
        for who, r in rows.items():
            mean = np.mean(r, axis=0)
            print(f"{'mean of ' + str(len(songs)):<28} {who:<8} "
                  + " ".join(f"{v:8.3f}" for v in mean))
    for line in timings:
        print(line)


if __name__ == "__main__":
    main()
