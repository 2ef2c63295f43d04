"""MIDI-only fingering planner and synthetic fingertip trajectories."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from pandora_data.music.goals import current_goal
from pandora_data.music.midi import from_arrays, load_midi
from pandora_data.music.planner import hover_z, plan
from pandora_data.piano import geometry

_MAX_SPEED_M_S = 8.0  # a hand leaping across the keyboard between two 50 ms steps, at most
_P99_SPEED_M_S = 2.5


def _song(name: str):
    import robopianist

    s = load_midi(Path(robopianist.__file__).parent / "music/data/rousseau" / name)
    return s.cut(s.first_onset)


@pytest.fixture(scope="module", params=["twinkle-twinkle-trimmed.mid", "nocturne-trimmed.mid"])
def planned(request):
    s = _song(request.param)
    return request.param, s, plan(s, 0.05)


def test_every_note_has_a_finger(planned):
    _, s, p = planned
    assert p.finger.shape == (s.n_notes,)
    assert ((p.finger >= 0) & (p.finger <= 9)).all()
    assert np.array_equal(p.hand, p.finger // 5)
    assert set(p.hand.tolist()) == {0, 1}  # both hands play these pieces


def test_pressing_fingers_are_on_their_keys(planned):
    _, s, p = planned
    g = geometry()
    goal = current_goal(s, 0.05)
    assert p.fingertips.shape == (len(goal), 10, 3)
    for n in range(s.n_notes):
        a, b = p.run[n]
        k = s.pitch[n] - 21
        assert b > a, "every note of these songs shows in the goal"
        f = p.finger[n]
        np.testing.assert_allclose(p.fingertips[a, f], g.press_point(k), atol=1e-5)
        assert p.fingertips[a, f, 2] == pytest.approx(g.top_z[k], abs=1e-5)
        assert (p.key_of_finger[a:b, f] == k).all() and (p.fingering[a:b, f] == 1).all()
    # Every key the goal holds is pressed by some finger at that step, and only those.
    pressed = np.zeros_like(goal[:, :88])
    t, f = np.nonzero(p.key_of_finger >= 0)
    pressed[t, p.key_of_finger[t, f]] = 1
    assert np.array_equal(pressed, goal[:, :88])
    assert np.array_equal(p.fingering == 1, p.key_of_finger >= 0)


def test_lift_between_notes(planned):
    _, _, p = planned
    free = p.fingering == 0
    assert np.median(p.fingertips[..., 2][free]) == pytest.approx(hover_z(), abs=1e-3)
    assert hover_z() > geometry().top_z.max()


def test_smooth_bounded_velocity(planned):
    _, _, p = planned
    speed = np.linalg.norm(np.diff(p.fingertips, axis=0), axis=-1) / p.dt
    assert speed.max() < _MAX_SPEED_M_S
    assert np.percentile(speed, 99) < _P99_SPEED_M_S
    assert np.isfinite(p.fingertips).all()


def test_hand_finger_ordering(planned):
    name, _, p = planned
    y = p.fingertips[..., 1]
    assert (y[:, 0] < y[:, 4]).all()  # right thumb at lower y than right little
    assert (y[:, 5] > y[:, 9]).all()  # left thumb at higher y than left little
    right_ok = (np.diff(y[:, :5], axis=1) > 0).all(axis=1).mean()
    left_ok = (np.diff(y[:, 5:], axis=1) < 0).all(axis=1).mean()
    assert min(right_ok, left_ok) == 1.0
    # spacing of a real hand: neighbouring free fingertips ~2 cm apart
    gaps = np.abs(np.diff(y[:, :5], axis=1))
    assert 0.012 <= np.median(gaps) <= 0.04


def test_given_fingers_are_kept_and_big_chords_do_not_fail():
    s = from_arrays([60, 64, 67], [0.0, 0.5, 1.0], [0.4, 0.9, 1.4])
    p = plan(s, 0.05, fingers=np.array([0, 2, 4]))
    assert p.finger.tolist() == [0, 2, 4]
    chord = from_arrays(list(range(48, 72, 2)), [0.0] * 12, [1.0] * 12)  # 12 notes at once
    p = plan(chord, 0.05)
    assert (p.finger >= 0).all()
