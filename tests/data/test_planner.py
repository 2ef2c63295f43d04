"""MIDI-only fingering planner and synthetic fingertip trajectories."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from pandora_data.music.goals import current_goal
from pandora_data.music.midi import from_arrays, load_midi
from pandora_data.music.planner import (
    HOVER_ABOVE_BLACK_M,
    MIN_SPACING_M,
    WHITE_KEY_PITCH_M,
    hover_z,
    plan,
    reach,
)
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
        pa, pb = p.press[n]
        assert pa == a and a < pb <= b
        assert (p.key_of_finger[pa:pb, f] == k).all() and (p.fingering[pa:pb, f] == 1).all()
    # Only keys the goal holds are pressed; held keys may be let go early where the robot hand
    # must move on, but never before their onset step and rarely.
    pressed = np.zeros_like(goal[:, :88])
    t, f = np.nonzero(p.key_of_finger >= 0)
    pressed[t, p.key_of_finger[t, f]] = 1
    assert not (pressed > goal[:, :88]).any()
    assert pressed[goal[:, :88] > 0].mean() > 0.9
    assert (p.press[:, 0] == p.run[:, 0]).all() and (p.press[:, 1] <= p.run[:, 1]).all()
    assert np.array_equal(p.fingering == 1, p.key_of_finger >= 0)


def test_chords_within_robot_reach(planned):
    """Keys one hand presses at once are within the Shadow Hand's measured reach (plus the one
    white key of marginal stretch), and the weak robot thumb plays few notes."""
    name, s, p = planned
    y = geometry().center[:, 1]
    for t in range(len(p.key_of_finger)):
        for h in range(2):
            keys = p.key_of_finger[t, 5 * h:5 * h + 5]
            for j1 in range(5):
                for j2 in range(j1 + 1, 5):
                    if keys[j1] >= 0 and keys[j2] >= 0:
                        d = abs(y[keys[j1]] - y[keys[j2]])
                        assert d <= reach(j1, j2) + WHITE_KEY_PITCH_M + 1e-9, (t, h, keys)
    assert not p.out_of_reach.any()
    thumb_share = ((p.finger % 5) == 0).mean()
    assert thumb_share < (0.01 if name.startswith("twinkle") else 0.2)


def test_free_fingers_spaced_and_high(planned):
    """Fingers that neither press nor ramp toward / away from a press hover 3 cm above the black
    keys, and neighbouring ones keep a finger width apart (short of a cramped chord)."""
    _, _, p = planned
    black_top = geometry().top_z[geometry().is_black].max()
    busy = p.fingering > 0
    # within the 2-step descent / lift ramps of its own presses a finger is not "free"
    near = np.stack([np.convolve(busy[:, f].astype(float), np.ones(5), mode="same") > 0
                     for f in range(10)], axis=1)
    free = ~near
    assert free.mean() > 0.3
    assert (p.fingertips[..., 2][free] >= black_top + HOVER_ABOVE_BLACK_M - 1e-6).all()
    gaps = []
    for h in range(2):
        for f in range(5 * h + 1, 5 * h + 4):  # index..ring and their little-ward neighbour
            both = free[:, f] & free[:, f + 1]
            gaps.append(np.abs(p.fingertips[both, f + 1, 1] - p.fingertips[both, f, 1]))
    gaps = np.concatenate(gaps)
    assert (gaps >= MIN_SPACING_M - 1e-6).mean() > 0.95


def test_hands_wait_over_their_first_keys():
    """Before its first note each hand hovers where that note's finger will press."""
    s = from_arrays([48, 72], [0.5, 0.5], [1.0, 1.0])
    p = plan(s, 0.05)
    g = geometry()
    for n in range(2):
        f = p.finger[n]
        np.testing.assert_allclose(p.fingertips[0, f, :2], g.press_point(s.pitch[n] - 21)[:2],
                                   atol=1e-6)
        assert p.fingertips[0, f, 2] == pytest.approx(hover_z(), abs=1e-6)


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


def test_one_handed_melody_leaves_the_other_hand_idle():
    from pandora_data.music.midi import from_arrays
    from pandora_data.music.planner import plan

    song = from_arrays([72, 74, 76, 77], [0.0, 0.4, 0.8, 1.2], [0.35, 0.75, 1.15, 1.6])
    p = plan(song, 0.05)
    assert (p.finger >= 0).all() and len(set(p.hand.tolist())) == 1
