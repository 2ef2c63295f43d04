"""Human fidelity: how far the human fingertips sit from the keys they play, and how closely the
robot's fingertips follow the human's while they play nothing.

Two figures, both from arrays on the control grid (pure functions, no I/O):

* **At the onsets** (:func:`onset_fidelity`): for every press start of the schedule, the human
  fingertip minus the press point of its key (:meth:`KeyboardGeometry.press_point`, the thumb's
  for a thumb), split into piano-frame x (+ toward the player), y (+ toward high pitches) and z
  (+ up), per finger. A signed mean far from zero is a bias (a calibration or depth error); the
  spread says how well the video places a fingertip at all. RoboPianist sounds a key only once it
  is down to within 0.5 degrees of its bottom (about 6.5 mm below the top at a white key's press
  point), so a fingertip at or above the key top (z >= 0) at its onset does not play.
* **While not pressing** (:func:`tracking_distance`): the distance between the robot's and the
  human's fingertips over the steps where the finger presses no key: how much of the human's
  motion the robot keeps where the piano does not dictate it.

:func:`human_fidelity` combines both into the JSON-ready dict the retarget stage reports under
``human_fidelity``. All distances in the output are millimetres.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from pandora_data.piano import KeyboardGeometry, geometry
from pandora_data.robot.schedule import NO_KEY, press_starts
from pandora_data.schema import NUM_FINGERS, is_thumb

_MM = 1e3
_AXES = ("x", "y", "z")
_P90 = 90.0
_DECIMALS = 2  # 0.01 mm: far below anything a video measures


def _round(v: float) -> float:
    return round(float(v), _DECIMALS)


def _axis_stats(d_mm: np.ndarray) -> dict[str, float | int | None]:
    """Median and p90 of |d| and the signed mean of d (mm); None for no sample."""
    if d_mm.size == 0:
        return {"n": 0, "median_abs": None, "p90_abs": None, "mean": None}
    a = np.abs(d_mm)
    return {"n": int(d_mm.size), "median_abs": _round(np.median(a)),
            "p90_abs": _round(np.percentile(a, _P90)), "mean": _round(np.mean(d_mm))}


def _dist_stats(d_mm: np.ndarray) -> dict[str, float | int | None]:
    """Median and p90 of distances (mm); None for no sample."""
    if d_mm.size == 0:
        return {"n": 0, "median": None, "p90": None}
    return {"n": int(d_mm.size), "median": _round(np.median(d_mm)),
            "p90": _round(np.percentile(d_mm, _P90))}


def press_offsets(points: np.ndarray, keys: np.ndarray, fingers: np.ndarray,
                  geo: KeyboardGeometry | None = None) -> np.ndarray:
    """Fingertip minus the press point of its key, per press.

    Args:
        points: (n, 3) fingertip positions at the presses, piano frame (m); NaN where unknown.
        keys: (n,) key index 0..87 each press plays.
        fingers: (n,) finger 0..9 of each press (thumbs 0 and 5 use the thumb's press point).
        geo: keyboard geometry (default :func:`pandora_data.piano.geometry`).

    Returns:
        (n, 3) offsets (m), NaN rows where the fingertip is unknown.
    """
    geo = geo or geometry()
    keys = np.asarray(keys, dtype=np.int64)
    thumb = is_thumb(np.asarray(fingers)).astype(np.int64)
    return np.asarray(points, dtype=np.float64) - geo.press_points()[thumb, keys]


def onset_fidelity(points: np.ndarray, keys: np.ndarray, fingers: np.ndarray,
                   geo: KeyboardGeometry | None = None) -> dict:
    """Per finger and overall, the fingertip's x/y/z offset from its key's press point (mm).

    Args:
        points, keys, fingers: as :func:`press_offsets` (one row per press).
        geo: keyboard geometry.

    Returns:
        ``{"per_finger": [10 x {"finger", "onsets", "x", "y", "z", "on_key", "above_top"}],
        "overall": {...}}``: each axis holds ``n``, ``median_abs``, ``p90_abs`` and the signed
        ``mean`` (mm); ``on_key`` is the share of presses whose fingertip lies over the key's top
        (x and y inside its footprint: the right key), ``above_top`` the share at or above the
        key top (z >= 0: RoboPianist does not sound such a press). Presses whose fingertip is
        unknown count in ``onsets`` only.
    """
    geo = geo or geometry()
    keys = np.asarray(keys, dtype=np.int64)
    fingers = np.asarray(fingers, dtype=np.int64)
    d = press_offsets(points, keys, fingers, geo)
    known = np.isfinite(d).all(axis=1)
    # The key's footprint around its press point: centre + half size, in x and y.
    rel = np.asarray(points, dtype=np.float64)[:, :2] - geo.center[keys, :2]
    inside = (np.abs(rel) <= geo.half_size[keys, :2]).all(axis=1)

    def block(sel: np.ndarray) -> dict:
        s = sel & known
        out: dict = {"onsets": int(sel.sum())}
        for i, ax in enumerate(_AXES):
            out[ax] = _axis_stats(d[s, i] * _MM)
        out["on_key"] = _round(inside[s].mean()) if s.any() else None
        out["above_top"] = _round((d[s, 2] >= 0).mean()) if s.any() else None
        return out

    per = [{"finger": f, **block(fingers == f)} for f in range(NUM_FINGERS)]
    return {"per_finger": per, "overall": block(np.ones(len(keys), dtype=bool))}


def schedule_onsets(key_of_finger: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(steps, fingers, keys) of every press start of a (T, 10) schedule, in step order."""
    kof = np.asarray(key_of_finger)
    t, f = np.nonzero(press_starts(kof))
    return t, f, kof[t, f]


def tracking_distance(human: np.ndarray, robot: np.ndarray, key_of_finger: np.ndarray,
                      measured: np.ndarray | None = None) -> dict:
    """Robot-vs-human fingertip distance over the steps a finger presses nothing (mm).

    Args:
        human: (T, 10, 3) human fingertips, piano frame (m); NaN where unknown.
        robot: (T, 10, 3) robot fingertips (m).
        key_of_finger: (T, 10) the human schedule, key 0..87 or -1 (not pressing).
        measured: optional (T, 10) bool, the human samples to use (e.g. only those from video,
            not the ones a planner filled in).

    Returns:
        ``{"per_finger": [10 x {"finger", "distance", "lateral"}], "overall": {...}}``, each a
        ``{n, median, p90}`` of the 3-D distance and of its (x, y) part (mm): the robot lifts
        its hovering fingers above the keys on purpose, so the lateral part says how well it
        keeps the human's hand shape and travel.
    """
    human = np.asarray(human, dtype=np.float64)
    robot = np.asarray(robot, dtype=np.float64)
    n = min(len(human), len(robot), len(key_of_finger))
    human, robot = human[:n], robot[:n]
    use = (np.asarray(key_of_finger)[:n] == NO_KEY)
    use &= np.isfinite(human).all(axis=2) & np.isfinite(robot).all(axis=2)
    if measured is not None:
        use &= np.asarray(measured, dtype=bool)[:n]
    diff = (robot - human) * _MM
    dist = np.linalg.norm(diff, axis=2)
    lateral = np.linalg.norm(diff[..., :2], axis=2)

    def block(sel: np.ndarray) -> dict:
        return {"distance": _dist_stats(dist[sel]), "lateral": _dist_stats(lateral[sel])}

    only = np.zeros_like(use)
    per = []
    for f in range(NUM_FINGERS):
        only[:] = False
        only[:, f] = use[:, f]
        per.append({"finger": f, **block(only)})
    return {"per_finger": per, "overall": block(use)}


def human_fidelity(human: np.ndarray, robots: Mapping[str, np.ndarray] | np.ndarray,
                   key_of_finger: np.ndarray, geo: KeyboardGeometry | None = None,
                   measured: np.ndarray | None = None) -> dict:
    """The ``human_fidelity`` report: human fingertips at the onsets, robot-vs-human elsewhere.

    Args:
        human: (T, 10, 3) human fingertips on the control grid, piano frame (m); NaN unknown.
        robots: (T, 10, 3) robot fingertips, or a mapping name -> such arrays (e.g. ``{"sim":
            simulated, "ik": IK solution}``); each gets its own ``not_pressing`` entry.
        key_of_finger: (T, 10) the human schedule (key per finger and step, -1 none).
        geo: keyboard geometry (default :func:`pandora_data.piano.geometry`).
        measured: optional (T, 10) bool, human samples measured (from video); the others are
            left out of both figures.

    Returns:
        ``{"onset": onset_fidelity(...), "not_pressing": {name: tracking_distance(...)}}``
        (a bare array is named ``"robot"``).
    """
    human = np.asarray(human, dtype=np.float64)
    if measured is not None:
        human = np.where(np.asarray(measured, dtype=bool)[..., None], human, np.nan)
    t, f, k = schedule_onsets(key_of_finger)
    onset = onset_fidelity(human[t, f], k, f, geo)
    if not isinstance(robots, Mapping):
        robots = {"robot": robots}
    return {"onset": onset,
            "not_pressing": {name: tracking_distance(human, r, key_of_finger)
                             for name, r in robots.items()}}
