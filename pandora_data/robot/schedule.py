"""Press schedules: (T, 10) arrays of the key (0-87) each finger presses per control step, -1 none.

The retarget stage and the closed-loop expert both ask the same questions of a schedule: what
each finger did the step before or does the step after, and where a press starts.
"""

from __future__ import annotations

import numpy as np

NO_KEY = -1


def step_before(schedule: np.ndarray, fill=NO_KEY) -> np.ndarray:
    """``schedule`` one step later: row t holds row t - 1 (row 0 holds ``fill``)."""
    out = np.full_like(schedule, fill)
    out[1:] = schedule[:-1]
    return out


def step_after(schedule: np.ndarray, fill=NO_KEY) -> np.ndarray:
    """``schedule`` one step earlier: row t holds row t + 1 (the last row holds ``fill``)."""
    out = np.full_like(schedule, fill)
    out[:-1] = schedule[1:]
    return out


def press_starts(schedule: np.ndarray) -> np.ndarray:
    """(T, 10) bool: the steps where a finger starts pressing a key (a new key or after a gap)."""
    return (schedule >= 0) & (schedule != step_before(schedule))
