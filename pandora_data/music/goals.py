"""Goal piano roll at the control rate, with RoboPianist's conventions, and aligned-MIDI writing.

The roll reproduces ``robopianist.music.midi_file.NoteTrajectory`` step for step (and the lookahead
stacking of ``PianoWithShadowHands._update_goal_state``):

- T = int(total_time / dt + 1) steps, total_time = end of the last note;
- a note covers steps [int(onset / dt), max(start + 1, ceil(offset / dt)));
- a key that is active at step t-1 and has an onset at step t is left out at step t (a one-step
  release gap, so a re-struck held note is visible as a new press);
- sustain: the last CC64 event within a step sets the pedal (value >= 64 down), else it holds.

Row layout: 88 keys (MIDI 21..108) then sustain; lookahead rows past the end are zero.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pretty_midi

from pandora_data.music.midi import SUSTAIN_CC, MidiSong, load_midi
from pandora_data.piano import LOWEST_PITCH, NUM_KEYS
from pandora_data.schema import CONTROL_TIMESTEP_S, N_STEPS_LOOKAHEAD
from pandora_data.workdir import atomic_path

GOAL_DIM = NUM_KEYS + 1
_WRITE_RESOLUTION = 960  # ticks per quarter; at 120 bpm one tick is ~0.5 ms
_WRITE_BPM = 120.0
_PIANO_PROGRAM = 0  # General MIDI acoustic grand
_PEDAL_DOWN, _PEDAL_UP = 127, 0


def _frames(fps: float, start: np.ndarray, end: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """note_seq's frames_from_times: the same float operations, so rounding matches exactly."""
    sf = np.array([int(s * fps) for s in start], dtype=np.int64)
    ef = np.array([int(math.ceil(e * fps)) for e in end], dtype=np.int64)
    return sf, np.maximum(sf + 1, ef)


def note_steps(song: MidiSong, dt: float = CONTROL_TIMESTEP_S) -> tuple[np.ndarray, np.ndarray]:
    """Per note, its first and one-past-last active step in the roll (before release gaps)."""
    return _frames(1.0 / dt, song.onset_s, song.offset_s)


def num_steps(song: MidiSong, dt: float = CONTROL_TIMESTEP_S) -> int:
    return int(song.duration * (1.0 / dt) + 1)


def current_goal(song: MidiSong, dt: float = CONTROL_TIMESTEP_S) -> np.ndarray:
    """(T, 89) float32: each step's goal (keys + sustain), as RoboPianist's NoteTrajectory."""
    fps = 1.0 / dt
    n_steps = num_steps(song, dt)
    active = np.zeros((n_steps, NUM_KEYS), dtype=bool)
    onset = np.zeros((n_steps, NUM_KEYS), dtype=bool)
    sf, ef = note_steps(song, dt)
    keys = song.pitch - LOWEST_PITCH
    for k, a, b in zip(keys, sf, ef, strict=True):
        active[a:b, k] = True
        if a < n_steps:
            onset[a, k] = True
    goal = np.zeros((n_steps, GOAL_DIM), dtype=np.float32)
    gap = np.zeros_like(active)
    gap[1:] = active[:-1] & onset[1:]
    goal[:, :NUM_KEYS] = active & ~gap
    goal[:, NUM_KEYS] = sustain_steps(song, n_steps, fps)
    return goal


def sustain_steps(song: MidiSong, n_steps: int, fps: float) -> np.ndarray:
    """(T,) pedal state per step from the sustain intervals (last change within a step wins)."""
    event = np.full(n_steps, -1, dtype=np.int64)  # -1: no event in this step
    if song.sustain_events is not None:
        # The file's own event order (RoboPianist lets the last listed event in a step win).
        changes = [(float(t), int(d)) for t, d in song.sustain_events]
    else:
        changes = sorted([(s, 1) for s, _ in song.sustain] + [(e, 0) for _, e in song.sustain])
        # (sorted: at equal times a release precedes a press)
    for t, down in changes:
        f = int(t * fps)
        if f < n_steps:
            event[f] = down
    out = np.zeros(n_steps, dtype=np.float32)
    prev = 0
    for i, e in enumerate(event):
        prev = prev if e < 0 else int(e)
        out[i] = prev
    return out


def with_lookahead(goal: np.ndarray, lookahead: int = N_STEPS_LOOKAHEAD) -> np.ndarray:
    """(T, 89) -> (T, lookahead + 1, 89): row i of step t is the goal of step t + i (0 past end)."""
    n_steps = len(goal)
    padded = np.concatenate([goal, np.zeros((lookahead, goal.shape[1]), goal.dtype)])
    idx = np.arange(n_steps)[:, None] + np.arange(lookahead + 1)[None, :]
    return padded[idx]


def goal_roll(song_or_path: MidiSong | Path | str, dt: float = CONTROL_TIMESTEP_S,
              lookahead: int = N_STEPS_LOOKAHEAD) -> np.ndarray:
    """Goal piano roll with lookahead, (T, lookahead + 1, 89) float32.

    Args:
        song_or_path: a parsed song or a .mid path (loaded with :func:`load_midi`).
        dt: control timestep (s).
        lookahead: steps of lookahead (RoboPianist's ``n_steps_lookahead``).
    """
    song = song_or_path if isinstance(song_or_path, MidiSong) else load_midi(song_or_path)
    return with_lookahead(current_goal(song, dt), lookahead)


def write_midi(notes: np.ndarray | MidiSong, sustain: np.ndarray | None, path: Path | str) -> None:
    """Writes a one-track piano MIDI file atomically.

    A note re-struck before its previous instance ended is cut at the new onset (one key cannot
    sound twice), so the file reads back with the same intervals.

    Args:
        notes: ``NOTE_DTYPE`` structured array (pitch, onset_s, offset_s, velocity) or a MidiSong.
        sustain: (m, 2) pedal-down intervals (s), or None.
        path: destination .mid.
    """
    if isinstance(notes, MidiSong):
        notes, sustain = notes.notes, notes.sustain if sustain is None else sustain
    pm = pretty_midi.PrettyMIDI(resolution=_WRITE_RESOLUTION, initial_tempo=_WRITE_BPM)
    inst = pretty_midi.Instrument(program=_PIANO_PROGRAM, name="piano")
    order = np.lexsort((notes["onset_s"], notes["pitch"]))
    srt = notes[order]
    for i, n in enumerate(srt):
        end = float(n["offset_s"])
        if i + 1 < len(srt) and srt[i + 1]["pitch"] == n["pitch"]:
            end = min(end, float(srt[i + 1]["onset_s"]))
        start = float(n["onset_s"])
        if end <= start:
            continue
        inst.notes.append(pretty_midi.Note(velocity=int(n["velocity"]), pitch=int(n["pitch"]),
                                           start=start, end=end))
    inst.notes.sort(key=lambda x: (x.start, x.pitch))
    for s, e in (np.zeros((0, 2)) if sustain is None else np.asarray(sustain).reshape(-1, 2)):
        inst.control_changes.append(pretty_midi.ControlChange(SUSTAIN_CC, _PEDAL_DOWN, float(s)))
        inst.control_changes.append(pretty_midi.ControlChange(SUSTAIN_CC, _PEDAL_UP, float(e)))
    pm.instruments.append(inst)
    with atomic_path(path) as tmp:
        pm.write(str(tmp))
