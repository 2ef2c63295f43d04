"""The key-down bound of benchmarks/bound_keydown.py: what a fingering allows two Shadow Hands."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np

from pandora_data.piano import geometry, white_key_indices
from pandora_data.schema import NUM_KEYS

_PATH = Path(__file__).resolve().parents[2] / "benchmarks" / "bound_keydown.py"
_spec = importlib.util.spec_from_file_location("bound_keydown", _PATH)
bk = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(bk)

_T = 40
_HOLD_FINGER = 4  # the right hand's little finger holds a key ...
_ONSET_STEP = 20  # ... while the same hand's thumb starts a note here


def _case(white_keys_apart: int) -> tuple[np.ndarray, np.ndarray]:
    whites = white_key_indices()
    held, new = int(whites[20]), int(whites[20 - white_keys_apart])
    kof = np.full((_T, 10), -1)
    kof[5:30, _HOLD_FINGER] = held  # held through the onset
    kof[_ONSET_STEP:30, 0] = new
    goal = np.zeros((_T, NUM_KEYS), dtype=bool)
    goal[5:30, held] = True
    goal[_ONSET_STEP:30, new] = True
    return kof, goal


def test_leap_steps_grow_with_the_distance_and_start_at_two():
    steps = [bk.leap_steps(0, mm) for mm in (3, 10, 100, 400, 800)]
    assert steps[0] == 0  # within the arrival tolerance: no travel
    assert steps[1] >= 2  # the slide's second-order lag: nothing arrives in one step
    assert steps == sorted(steps) and steps[-1] > steps[1]


def test_a_hold_within_the_hands_span_is_kept():
    kof, goal = _case(white_keys_apart=5)  # ~12 cm: thumb and little finger reach both
    keep, cuts = bk.bound(kof, goal)
    assert cuts == 0 and (keep == goal).all()


def test_a_hold_beyond_the_span_is_let_go_for_the_leap_and_never_taken_back():
    kof, goal = _case(white_keys_apart=14)  # ~33 cm apart, ~16 cm beyond the span
    y = geometry().center[:, 1]
    held = int(kof[5, _HOLD_FINGER])
    new = int(kof[_ONSET_STEP, 0])
    excess = abs(y[held] - y[new]) - bk.HAND_REACH_THUMB_M
    need = bk.leap_steps(0, int(np.floor(excess * 1000)))
    assert need >= 2
    keep, cuts = bk.bound(kof, goal)
    assert cuts == 1
    kept_held = np.nonzero(keep[:, held])[0]
    assert kept_held[0] == 5 and kept_held[-1] == _ONSET_STEP - need - 1  # let go `need` early
    assert keep[_ONSET_STEP:30, new].all()  # the onset it leapt for is kept whole
    assert not (keep & ~goal).any()
