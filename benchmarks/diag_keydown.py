"""Where a retargeted episode loses key-down time against its goal (one song's work dir).

Reads ``trajectory.parquet`` (the goal) and ``retarget_extra.parquet`` (the kept pass's key states
and the commanded press schedule) and prints the key-down coverage of the goal, the goal-on steps
lost by cause (not commanded: the schedule cut the hold, e.g. for a leap; commanded but the key
up: the physics), notes never pressed, and the histograms of key-down start/end minus goal
start/end (control steps).

    .venv/bin/python benchmarks/diag_keydown.py WORKDIR/SONG
"""

from __future__ import annotations

import sys
from collections import Counter
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from pandora_data import metrics, tables  # noqa: E402
from pandora_data.schema import NUM_KEYS  # noqa: E402


def _runs(on: np.ndarray) -> list[tuple[int, int]]:
    d = np.diff(np.concatenate([[0], on.astype(int), [0]]))
    return list(zip(np.nonzero(d == 1)[0], np.nonzero(d == -1)[0], strict=True))


def main(song_dir: Path) -> None:
    extra, _ = tables.read_table(song_dir / "retarget_extra.parquet")
    traj, _ = tables.read_table(song_dir / "trajectory.parquet")
    keys = np.asarray(extra["key_states"]).astype(bool)
    n = len(keys)
    goal = np.asarray(traj["goal"])[:n, :NUM_KEYS] > 0.5
    print(f"{song_dir.name}: {n} steps, coverage {metrics.coverage(keys, goal):.3f}, "
          f"key-down steps off the goal {(keys & ~goal).sum()}")
    lost = goal & ~keys
    if "led_key_of_finger" in extra:
        led = np.asarray(extra["led_key_of_finger"])
        cmd = np.zeros_like(goal)
        for f in range(led.shape[1]):
            m = led[:, f] >= 0
            cmd[np.nonzero(m)[0], led[m, f]] = True
        print(f"  goal-on steps lost {lost.sum()}: not commanded {(lost & ~cmd).sum()}, "
              f"commanded but the key up {(lost & cmd).sum()}")
    never, starts, ends = 0, Counter(), Counter()
    for key in range(NUM_KEYS):
        for s, e in _runs(goal[:, key]):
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
    print(f"  notes never pressed {never}")
    print(f"  key-down start - goal start: {dict(sorted(starts.items()))}")
    print(f"  key-down end - goal end: {dict(sorted(ends.items()))}")


if __name__ == "__main__":
    if len(sys.argv) != 2 or not (Path(sys.argv[1]) / "retarget_extra.parquet").exists():
        sys.exit("usage: diag_keydown.py WORKDIR/SONG (a song folder the retarget stage finished)")
    main(Path(sys.argv[1]))
