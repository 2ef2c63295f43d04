"""Time series panels: fingertip heights, IK and tracking error per finger, F1 and sustain."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from pandora_data.viz import style

PLOTS = "plots"
_MM_PER_M = 1000.0
_LINE_WIDTH = 1.5


def log_series(rec: Any, path: str, at: Callable[[np.ndarray], list[Any]], values: np.ndarray,
               names: Sequence[str], colors: np.ndarray | Sequence[Sequence[int]]) -> int:
    """One line per column of ``values`` ((R, k); NaN leaves a gap), named and coloured.

    Returns:
        The number of rows.
    """
    import rerun as rr

    values = np.asarray(values, dtype=np.float64).reshape(len(values), -1)
    rec.log(path, rr.SeriesLines(names=list(names), colors=np.asarray(colors, np.uint8),
                                 widths=[_LINE_WIDTH] * len(names)), static=True)
    rec.send_columns(path, indexes=at(np.arange(len(values))),
                     columns=rr.Scalars.columns(scalars=values))
    return int(len(values))


def log_finger_series(rec: Any, path: str, at: Callable[[np.ndarray], list[Any]],
                      values: np.ndarray) -> int:
    """Ten per-finger lines (``values`` (R, 10)), named "right thumb" ... "left little"."""
    return log_series(rec, path, at, values, style.FINGER_NAMES, style.FINGER_COLORS)


def heights(points: np.ndarray, valid: np.ndarray | None = None) -> np.ndarray:
    """(R, 10) fingertip heights above the piano frame's origin (m), NaN where unknown."""
    z = np.array(points[..., 2], dtype=np.float64)
    if valid is not None:
        z[~valid] = np.nan
    return z


def to_mm(metres: np.ndarray) -> np.ndarray:
    return np.asarray(metres, dtype=np.float64) * _MM_PER_M
