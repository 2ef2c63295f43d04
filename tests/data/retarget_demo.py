"""Synthetic align-stage outputs for retarget tests and benchmarks (until the music planner lands).

Builds trajectory.parquet + aligned.mid columns from a MIDI file with a simple rule-based fingering:
pitch >= middle C to the right hand, lower to the left; each hand keeps a five-white-key position
and shifts it when a note falls outside; sounding notes put their finger on the key's press point
at the key top, the other fingers hover 2 cm above their white key of the hand position.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pretty_midi

from pandora_data import tables
from pandora_data.piano import geometry, pitch_to_key
from pandora_data.schema import CONTROL_TIMESTEP_S

_SPLIT_PITCH = 60
_HOVER_M = 0.02
_WHITE_PCS = (0, 2, 4, 5, 7, 9, 11)


def _white_index(pitch: int) -> float:
    """Position along the white keys (black keys halfway between their neighbours)."""
    octave, pc = divmod(pitch, 12)
    if pc in _WHITE_PCS:
        return octave * 7 + _WHITE_PCS.index(pc)
    return octave * 7 + _WHITE_PCS.index(pc - 1) + 0.5


def _white_pitch(index: int) -> int:
    octave, i = divmod(int(index), 7)
    return octave * 12 + _WHITE_PCS[i]


def goal_from_midi(midi_path: Path | str, dt: float = CONTROL_TIMESTEP_S) -> np.ndarray:
    """(T, 89) goals straight from robopianist's NoteTrajectory (the reference)."""
    from robopianist.music import midi_file

    traj = midi_file.NoteTrajectory.from_midi(midi_file.MidiFile.from_file(str(midi_path)), dt)
    goal = np.zeros((len(traj.notes), 89), dtype=np.float32)
    for t, notes in enumerate(traj.notes):
        goal[t, [n.key for n in notes]] = 1.0
        goal[t, 88] = traj.sustains[t]
    return goal


def demo_trajectory(midi_path: Path | str, dt: float = CONTROL_TIMESTEP_S) -> dict[str, np.ndarray]:
    """trajectory.parquet columns (tables.py) for ``midi_path`` with a rule-based fingering."""
    g = geometry()
    goal = goal_from_midi(midi_path, dt)
    n = len(goal)
    pm = pretty_midi.PrettyMIDI(str(midi_path))
    notes = sorted((nt for inst in pm.instruments for nt in inst.notes),
                   key=lambda x: (x.start, x.pitch))
    key_of_finger = np.full((n, 10), -1, dtype=np.int64)
    anchor = [_white_index(64), _white_index(55)]  # thumb's white index, right and left hand
    anchors = np.zeros((n, 2))
    groups: dict[int, list] = {}
    for nt in notes:  # notes starting in the same step are one chord
        groups.setdefault(int(nt.start / dt), []).append(nt)
    last_step = 0
    for s in sorted(groups):
        anchors[last_step:s] = anchor
        last_step = s
        chord = sorted(groups[s], key=lambda x: x.pitch)
        w = np.array([_white_index(nt.pitch) for nt in chord])
        # Right hand takes the notes within a hand span of the top, the left hand the rest.
        right = [i for i in range(len(chord))
                 if w[i] >= w[-1] - 4 and (chord[i].pitch >= _SPLIT_PITCH or i == len(chord) - 1
                                           and w[-1] >= _white_index(_SPLIT_PITCH) - 2)]
        left = [i for i in range(len(chord)) if i not in right and w[i] <= w[0] + 4]
        if right:
            lo_w, hi_w = w[right].min(), w[right].max()
            if not anchor[0] <= lo_w <= hi_w <= anchor[0] + 4:
                anchor[0] = lo_w if lo_w < anchor[0] else hi_w - 4
        if left:
            lo_w, hi_w = w[left].min(), w[left].max()
            if not anchor[1] - 4 <= lo_w <= hi_w <= anchor[1]:
                anchor[1] = hi_w if hi_w > anchor[1] else lo_w + 4
        for hand, idx in ((0, right), (1, left)):
            for i in idx:
                rel = (w[i] - anchor[0]) if hand == 0 else (anchor[1] - w[i])
                finger = int(np.clip(round(rel), 0, 4)) + 5 * hand
                nt = chord[i]
                key = pitch_to_key(nt.pitch)
                e = max(s + 1, int(np.ceil(nt.end / dt)))
                for t in range(s, min(e, n)):
                    if goal[t, key] > 0:
                        key_of_finger[t, finger] = key
    anchors[last_step:] = anchor
    fingertips = np.zeros((n, 10, 3), dtype=np.float32)
    for t in range(n):
        for f in range(10):
            k = key_of_finger[t, f]
            if k >= 0:
                fingertips[t, f] = g.press_point(k)
                continue
            hand, i = divmod(f, 5)
            w = anchors[t, hand] + (i if hand == 0 else -i)
            p = g.press_point(pitch_to_key(int(np.clip(_white_pitch(round(w)), 21, 108))))
            p[2] += _HOVER_M
            fingertips[t, f] = p
    return {
        "frame_index": np.arange(n, dtype=np.int64),
        "timestamp": np.arange(n) * dt,
        "goal": goal,
        "fingertips": fingertips,
        "fingering": (key_of_finger >= 0).astype(np.float32),
        "key_of_finger": key_of_finger,
        "source": np.ones((n, 10), dtype=np.int64),
    }


def write_demo_song(song_root: Path, midi_path: Path | str, clip_s: float | None = None) -> Path:
    """Writes trajectory.parquet and aligned.mid (optionally cut to ``clip_s`` s) under a song dir.

    Returns:
        the aligned.mid path.
    """
    song_root.mkdir(parents=True, exist_ok=True)
    aligned = song_root / "aligned.mid"
    pm = pretty_midi.PrettyMIDI(str(midi_path))
    if clip_s is not None:
        for inst in pm.instruments:
            inst.notes = [nt for nt in inst.notes if nt.start < clip_s]
            for nt in inst.notes:
                nt.end = min(nt.end, clip_s)
            inst.control_changes = [c for c in inst.control_changes if c.time < clip_s]
    pm.write(str(aligned))
    cols = demo_trajectory(aligned)
    tables.write_table(song_root / "trajectory.parquet", cols,
                       meta={"offset_s": 0.0, "episode_start_midi_s": 0.0,
                             "dt": CONTROL_TIMESTEP_S})
    return aligned
