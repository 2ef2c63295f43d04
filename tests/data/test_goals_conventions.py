"""Edge cases of the goal roll and of aligned-MIDI writing that the demo songs never exercise
(pandora_data.music.goals): each reproduces a RoboPianist / note_seq convention."""

from __future__ import annotations

import numpy as np

from pandora_data.music.goals import current_goal, sustain_steps, write_midi
from pandora_data.music.midi import from_arrays, load_midi

_DT = 0.05
_C4 = 60 - 21


def test_zero_length_note_still_sounds_for_one_step():
    # note_seq's frames_from_times: end frame = max(start + 1, ceil(end * fps)).
    song = from_arrays([60, 64], [0.5, 0.0], [0.5, 1.0])
    g = current_goal(song, _DT)
    assert g[10, _C4] == 1 and g[:, _C4].sum() == 1


def test_pedal_repressed_at_its_release_instant_stays_down():
    # Intervals [0, 1) and [1, 2): at 1 s the release and the new press fall in one step; the press
    # is the later event there, so the pedal stays down (RoboPianist reads the last event).
    song = from_arrays([60], [0.0], [2.5], sustain=[[0.0, 1.0], [1.0, 2.0]])
    sus = sustain_steps(song, 60, 1.0 / _DT)
    assert sus[:40].all() and not sus[40:].any()


def test_write_midi_cuts_a_restruck_note_at_the_new_onset(tmp_path):
    # C4 held 0-1 s and struck again at 0.5 s: one key cannot sound twice, so the first note ends
    # at 0.5 s and the file reads back as two back-to-back notes (not one 1.5 s note, nor a
    # 0.5-1.0 s one as a MIDI reader pairs the overlapping note-offs).
    song = from_arrays([60, 60, 67], [0.0, 0.5, 0.2], [1.0, 1.5, 0.4])
    dest = tmp_path / "aligned.mid"
    write_midi(song, None, dest)
    back = load_midi(dest)
    c4 = back.pitch == 60
    np.testing.assert_allclose(back.onset_s[c4], [0.0, 0.5], atol=1e-3)
    np.testing.assert_allclose(back.offset_s[c4], [0.5, 1.5], atol=1e-3)
