"""Human-fidelity figures on synthetic arrays with known answers (pandora_data.robot.fidelity)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from pandora_data.piano import geometry
from pandora_data.robot import fidelity

_C4, _E4, _FS4 = 39, 43, 45  # key indices (MIDI 60, 64, 66)


def _schedule(n: int, presses) -> np.ndarray:
    """(n, 10) schedule from (finger, key, first step, end step) presses."""
    kof = np.full((n, 10), -1)
    for f, k, a, b in presses:
        kof[a:b, f] = k
    return kof


def _on_keys(kof: np.ndarray) -> np.ndarray:
    """Human fingertips exactly on each pressed key's press point, elsewhere 5 cm above C4."""
    g = geometry()
    tips = np.tile(g.press_point(_C4) + [0.0, 0.0, 0.05], (len(kof), 10, 1))
    for t, f in np.argwhere(kof >= 0):
        tips[t, f] = g.press_point(int(kof[t, f]), thumb=f % 5 == 0)
    return tips


def test_schedule_onsets_counts_press_starts_not_held_steps():
    kof = _schedule(12, [(1, _C4, 2, 5), (1, _C4, 6, 8), (1, _E4, 8, 10), (7, _FS4, 0, 12)])
    t, f, k = fidelity.schedule_onsets(kof)
    assert sorted(zip(t.tolist(), f.tolist(), k.tolist(), strict=True)) == [
        (0, 7, _FS4), (2, 1, _C4), (6, 1, _C4), (8, 1, _E4)]  # a re-strike after a gap counts


def test_known_offsets_per_axis_and_finger():
    kof = _schedule(40, [(2, _C4 + i, 8 * i, 8 * i + 4) for i in range(5)]
                    + [(5, _FS4, 2, 6)])
    tips = _on_keys(kof)
    dz_mm = np.array([-4.0, 2.0, 6.0, 8.0, 10.0])
    for i, dz in enumerate(dz_mm):  # finger 2: 3 mm toward the player, 2 mm low in pitch
        tips[8 * i:8 * i + 4, 2] += np.array([3.0, -2.0, dz]) * 1e-3
    tips[2:6, 5, 1] += 0.02  # the left thumb 2 cm off its black key: on its neighbour
    rep = fidelity.human_fidelity(tips, tips, kof)["onset"]
    f2 = rep["per_finger"][2]
    assert f2["onsets"] == 5
    assert f2["x"] == {"n": 5, "median_abs": 3.0, "p90_abs": 3.0, "mean": 3.0}
    assert f2["y"]["mean"] == -2.0 and f2["y"]["median_abs"] == 2.0
    assert f2["z"]["mean"] == pytest.approx(dz_mm.mean())
    assert f2["z"]["median_abs"] == 6.0
    assert f2["z"]["p90_abs"] == pytest.approx(np.percentile(np.abs(dz_mm), 90))
    assert f2["on_key"] == 1.0 and f2["above_top"] == 0.8  # one press 4 mm into its key
    thumb = rep["per_finger"][5]
    assert thumb["y"]["mean"] == 20.0 and thumb["on_key"] == 0.0  # wrong key
    assert thumb["x"]["mean"] == 0.0  # measured from the thumb's own press point
    assert rep["per_finger"][0]["onsets"] == 0 and rep["per_finger"][0]["x"]["mean"] is None
    assert rep["overall"]["onsets"] == 6
    json.dumps(rep)  # JSON-ready


def test_unknown_fingertips_are_counted_but_not_measured():
    kof = _schedule(10, [(3, _C4, 1, 3), (3, _E4, 5, 7)])
    tips = _on_keys(kof)
    tips[5, 3] = np.nan
    f3 = fidelity.human_fidelity(tips, tips, kof)["onset"]["per_finger"][3]
    assert f3["onsets"] == 2 and f3["z"]["n"] == 1


def test_measured_mask_drops_synthesized_samples():
    kof = _schedule(10, [(3, _C4, 1, 3), (3, _E4, 5, 7)])
    tips = _on_keys(kof)
    tips[5, 3, 2] += 0.01
    measured = np.ones((10, 10), dtype=bool)
    measured[5, 3] = False  # the planner made that one up
    rep = fidelity.human_fidelity(tips, tips, kof, measured=measured)
    assert rep["onset"]["per_finger"][3]["z"] == {"n": 1, "median_abs": 0.0, "p90_abs": 0.0,
                                                  "mean": 0.0}


def test_tracking_distance_only_while_not_pressing():
    kof = _schedule(20, [(0, _C4, 5, 10)])
    human = _on_keys(kof)
    robot = human + np.array([3.0, 4.0, 12.0]) * 1e-3  # 13 mm away, 5 mm of it lateral
    robot[5:10, 0] += 1.0  # while pressing the robot may be anywhere: not counted
    robot[:, 9] = human[:, 9]  # the left little finger follows exactly
    rep = fidelity.human_fidelity(human, {"sim": robot, "ik": human}, kof)["not_pressing"]
    f0 = rep["sim"]["per_finger"][0]
    assert f0["distance"] == {"n": 15, "median": 13.0, "p90": 13.0}
    assert f0["lateral"]["median"] == 5.0
    assert rep["sim"]["per_finger"][9]["distance"]["p90"] == 0.0
    overall = rep["sim"]["overall"]["distance"]
    assert overall["n"] == 20 * 10 - 5 and overall["median"] == 13.0
    assert rep["ik"]["overall"]["distance"]["p90"] == 0.0


def test_robot_shorter_than_human_and_nan_rows():
    kof = _schedule(10, [])
    human = _on_keys(kof)
    robot = human[:8].copy()
    robot[0] = np.nan
    d = fidelity.tracking_distance(human, robot, kof)
    assert d["overall"]["distance"]["n"] == 7 * 10
