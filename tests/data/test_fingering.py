"""Fingering from fingertips (pandora_data.music.fingering)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from pandora_data.music import fingering
from pandora_data.music.midi import from_arrays, load_midi
from pandora_data.piano import geometry

_RAISE_M = 0.015  # fingers not playing hover this far above the key tops


def _song(name: str):
    import robopianist

    s = load_midi(Path(robopianist.__file__).parent / "music/data/rousseau" / name)
    return s.cut(s.first_onset)


def _tracks(song, fingers, rng):
    """Fingertips at each onset: the assigned finger on its key's press point, the other fingers
    of its hand 2.2 cm apart and raised, the other hand elsewhere (raised); 2 mm noise."""
    g = geometry()
    n = song.n_notes
    tips = np.zeros((n, 10, 3))
    for i in range(n):
        k = song.pitch[i] - 21
        f = fingers[i]
        side = 1.0 if f < 5 else -1.0
        p = g.press_point(k)
        for j in range(5):
            ff = (f // 5) * 5 + j
            tips[i, ff] = p + [0, side * (j - f % 5) * 0.022, _RAISE_M]
        other = 5 if f < 5 else 0
        for j in range(5):
            tips[i, other + j] = p + [0.0, -side * (0.25 + 0.022 * j), 0.03]
        # chord mates sit on their own keys
        same = np.nonzero(np.abs(song.onset_s - song.onset_s[i]) <= fingering.CHORD_WINDOW_S)[0]
        for m in same:
            tips[i, fingers[m]] = g.press_point(song.pitch[m] - 21)
    tips += rng.normal(0, 0.002, tips.shape)
    return tips


@pytest.mark.parametrize("name", ["twinkle-twinkle-trimmed.mid", "nocturne-trimmed.mid"])
def test_exact_on_synthetic_tracks(name):
    from pandora_data.music.planner import plan

    dt = 0.05
    song = _song(name)
    p = plan(song, dt)
    truth = p.finger  # a plausible fingering to recover
    # The planner lifts a held key early where its hand must move on; a performance consistent with
    # that fingering releases those keys then too (else the same finger would hold two keys).
    song = from_arrays(song.pitch, song.onset_s,
                       np.minimum(song.offset_s, np.maximum(p.press[:, 1] * dt, song.onset_s + dt)),
                       song.velocity)
    tips = _tracks(song, truth, np.random.default_rng(0))
    res = fingering.assign(song, tips, np.ones((song.n_notes, 10), dtype=bool))
    assert np.array_equal(res.finger, truth)
    assert res.explained.all()
    assert res.confidence.min() > 0.5


def test_unexplained_notes_are_flagged_not_dropped():
    g = geometry()
    song = from_arrays([60, 64, 67], [0.0, 0.5, 1.0], [0.4, 0.9, 1.4])
    tips = np.zeros((3, 10, 3))
    for i, f in enumerate([1, 2, 3]):
        tips[i] = g.press_point(60 - 21) + np.array([0.0, 0.3, 0.05])  # everything far away
        tips[i, f] = g.press_point(song.pitch[i] - 21)
    valid = np.ones((3, 10), dtype=bool)
    valid[2] = False  # nothing tracked at the third onset
    tips[1, 2] += [0.0, 0.05, 0.0]  # the nearest finger is 5 cm off its key
    res = fingering.assign(song, tips, valid)
    assert res.finger[0] == 1 and res.explained[0]
    assert res.finger[1] == 2 and not res.explained[1]
    assert 0 <= res.finger[2] <= 9 and not res.explained[2] and res.confidence[2] == 0.0


def test_sample_interpolates_and_respects_gaps():
    t = np.array([0.0, 0.1, 0.2, 1.0])
    xyz = np.zeros((4, 10, 3))
    xyz[:, :, 0] = t[:, None]
    valid = np.ones((4, 10), dtype=bool)
    valid[1, 3] = False
    pos, ok = fingering.sample(np.array([0.05, 0.15, 0.6, 1.0]), t, xyz, valid)
    assert ok[0, :3].all() and pos[0, 0, 0] == pytest.approx(0.05)
    assert not ok[2].any()  # 0.8 s gap: not interpolated
    assert ok[3].all()  # exact sample
    assert ok[1, 0] and pos[1, 0, 0] == pytest.approx(0.15)
    assert not ok[0, 3] and not ok[1, 3]  # finger 3 lost at 0.1 s: its 0.2 s gap is too long


@pytest.mark.parametrize(("hand", "low", "high"), [(0, 60, 64), (1, 48, 52)])
def test_ambiguous_chord_keeps_finger_order_along_the_keyboard(hand, low, high):
    """Two fingers of one hand sit together between the two keys of a chord: distance cannot
    tell which plays which, only the hand's finger order can. Right hand: the thumb (0) takes
    the lower key; left hand: the thumb (5) takes the higher key."""
    g = geometry()
    song = from_arrays([low, high], [0.0, 0.0], [0.5, 0.5])
    thumb, index = 5 * hand, 5 * hand + 1
    between = 0.5 * (g.press_point(low - 21) + g.press_point(high - 21))  # over the middle key
    tips = np.tile(between + [0.0, 0.0, 0.05], (2, 10, 1))  # the other fingers: invalid below
    tips[:, [thumb, index]] = between
    valid = np.zeros((2, 10), dtype=bool)
    valid[:, [thumb, index]] = True
    res = fingering.assign(song, tips, valid)
    by_pitch = dict(zip(song.pitch.tolist(), res.finger.tolist(), strict=True))
    if hand == 0:
        assert by_pitch == {low: thumb, high: index}
    else:
        assert by_pitch == {low: index, high: thumb}


def test_a_finger_holding_a_key_does_not_strike_another():
    """C4 is held by the right index while E4 starts; at E4's onset the tracker puts the index
    (wrongly) 1 mm nearer E4 than the middle finger. The index still holds C4, so E4 goes to the
    middle finger."""
    g = geometry()
    song = from_arrays([60, 64], [0.0, 0.5], [1.0, 1.0])
    index, middle = 1, 2
    tips = np.zeros((2, 10, 3))
    valid = np.zeros((2, 10), dtype=bool)
    valid[:, [index, middle]] = True
    tips[0, index] = g.press_point(60 - 21)
    tips[0, middle] = g.press_point(64 - 21) + [0.0, 0.0, 0.03]  # raised over E4
    tips[1, index] = g.press_point(64 - 21) + [0.0, 0.0, 0.001]
    tips[1, middle] = g.press_point(64 - 21) + [0.0, 0.0, 0.002]
    res = fingering.assign(song, tips, valid)
    assert res.finger.tolist() == [index, middle]


_GRID_S = 0.01  # fingertip samples for the visual-offset tests, on the method's own grid
_LIFT_S = 0.12  # the finger lifts off its key this long before each onset
_LIFT_M = 0.02  # ... this high


def _one_key_song_and_tips(offset_s: float, t0: float, z_bias: float = 0.0):
    """One key struck at irregular times and held until just before its next strike, and a right
    index that rests on it except for a short lift before each strike (video clock from ``t0``)."""
    g = geometry()
    rng = np.random.default_rng(3)
    onsets = np.cumsum(rng.uniform(0.5, 1.1, 20))
    offsets = np.append(onsets[1:] - _LIFT_S, onsets[-1] + 0.5)
    song = from_arrays(np.full(len(onsets), 60), onsets, offsets)
    t = t0 + np.arange(int((onsets[-1] + offset_s + 1.0 - t0) / _GRID_S)) * _GRID_S
    tips = np.zeros((len(t), 10, 3))
    tips[:, 1] = g.press_point(60 - 21) + [0.0, 0.0, z_bias]
    for on in onsets + offset_s:
        tips[(t >= on - _LIFT_S) & (t < on), 1, 2] += _LIFT_M
    valid = np.zeros((len(t), 10), dtype=bool)
    valid[:, 1] = True
    return song, t, tips, valid


@pytest.mark.parametrize("t0", [0.0, 2.0])
def test_visual_offset_on_a_clock_that_starts_late(t0):
    # The first fingertip sample need not be at video time 0 (a container's start time).
    song, t, tips, valid = _one_key_song_and_tips(3.3, t0)
    est = fingering.visual_offset(song, t, tips, valid)
    assert est.offset_s == pytest.approx(3.3, abs=0.02)


def test_visual_offset_follows_the_finger_coming_down():
    """Cover alone puts the strike anywhere within the lift before it (the key sounds until the
    lift begins); the fingertip coming down fixes it at the onset, not at the lift."""
    song, t, tips, valid = _one_key_song_and_tips(1.5, 0.0)
    est = fingering.visual_offset(song, t, tips, valid)
    assert est.offset_s == pytest.approx(1.5, abs=0.02)


def test_visual_offset_with_depth_sitting_above_the_keys():
    # Monocular depth 3 cm high everywhere: "low" is measured from the finger's own floor.
    song, t, tips, valid = _one_key_song_and_tips(1.5, 0.0, z_bias=0.03)
    est = fingering.visual_offset(song, t, tips, valid)
    assert est.offset_s == pytest.approx(1.5, abs=0.02)
    assert est.cover > 0.8
