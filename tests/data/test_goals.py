"""Goal piano roll vs RoboPianist's own conversion, and aligned-MIDI writing."""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from pandora_data.music.goals import current_goal, goal_roll, write_midi
from pandora_data.music.midi import from_arrays, load_midi


def _rousseau(name: str) -> Path:
    import robopianist

    return Path(robopianist.__file__).parent / "music/data/rousseau" / name


def _robopianist_goals(path: Path, dt: float, lookahead: int) -> np.ndarray:
    """(T, lookahead+1, 89) from robopianist's NoteTrajectory and the task's own goal update."""
    from robopianist.music import midi_file
    from robopianist.suite.tasks.piano_with_shadow_hands import PianoWithShadowHands

    traj = midi_file.NoteTrajectory.from_midi(midi_file.MidiFile.from_file(path), dt)
    task = SimpleNamespace(_notes=traj.notes, _sustains=traj.sustains, _t_idx=0,
                           _n_steps_lookahead=lookahead, piano=SimpleNamespace(n_keys=88))
    out = []
    for t in range(len(traj.notes)):
        task._t_idx = t
        PianoWithShadowHands._update_goal_state(task)
        out.append(task._goal_state.copy())
    return np.stack(out)


@pytest.mark.parametrize("name", ["twinkle-twinkle-trimmed.mid", "nocturne-trimmed.mid"])
def test_goal_roll_equals_robopianist(name):
    path = _rousseau(name)
    ref = _robopianist_goals(path, 0.05, 10)
    ours = goal_roll(path, dt=0.05, lookahead=10)
    assert ours.shape == ref.shape == (len(ref), 11, 89)
    assert np.array_equal(ours, ref.astype(np.float32))
    assert ours[:, 0, :88].sum() > 0 and ours[:, 0, 88].sum() > 0  # keys and sustain both used


def test_restruck_note_gets_release_gap():
    # C4 held 0-1 s, struck again at 0.5 s while still held; E4 re-struck after release.
    song = from_arrays([60, 60, 64, 64], [0.0, 0.5, 0.0, 0.3], [1.0, 1.0, 0.3, 0.6])
    g = current_goal(song, 0.05)
    c4, e4 = 60 - 21, 64 - 21
    assert g[9, c4] == 1 and g[10, c4] == 0 and g[11, c4] == 1
    assert g[5, e4] == 1 and g[6, e4] == 0 and g[7, e4] == 1  # back-to-back notes also gap


def test_write_midi_roundtrip_and_robopianist_reads_it(tmp_path):
    song = load_midi(_rousseau("nocturne-trimmed.mid"))
    ep = song.cut(song.first_onset + 1.0, song.first_onset + 11.0)
    dest = tmp_path / "aligned.mid"
    write_midi(ep, None, dest)
    assert [p.name for p in tmp_path.iterdir()] == ["aligned.mid"]  # no temporaries left
    back = load_midi(dest)
    assert back.n_notes == ep.n_notes
    np.testing.assert_allclose(back.onset_s, ep.onset_s, atol=1e-3)
    np.testing.assert_allclose(back.sustain, ep.sustain, atol=1e-3)
    assert np.array_equal(goal_roll(dest), _robopianist_goals(dest, 0.05, 10).astype(np.float32))
