"""The music: a piano roll of the goal notes (by hand, labelled with pitch and finger) over the
simulated key presses, a note event per onset, per-step F1 and the sustain pedal.

The roll is a 2D panel whose x axis is video time (``_ROLL_X_PER_S`` units per second) and y axis
pitch (``_ROLL_Y_PER_KEY`` per key, high notes on top); a cursor line marks each step's time.
Scores come from :mod:`pandora_data.metrics`, the one definition: the per-step F1 is
``robopianist_prf`` of that single step, and its running mean is the episode F1 so far.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from pandora_data import metrics, piano
from pandora_data.vision.keyboard import pitch_name
from pandora_data.viz import series, style
from pandora_data.viz.timeline import Clock
from pandora_data.viz.tracks import Notes

ROLL = "roll"
NOTE_EVENTS = "music/notes"
# A 12 s window over the 88 keys fills a wide, short panel (about 8:1) at these scales.
_ROLL_X_PER_S = 60.0
_ROLL_Y_PER_KEY = 1.0
_NOTE_FILL = 0.9  # a goal note's box height, in keys
_PLAYED_FILL = 0.4  # a simulated key press's box height: inside the note it plays
_PLAYED_RGB = (230, 230, 230)
_CURSOR_RGB = (255, 255, 255)
_CURSOR_RADIUS = 0.12
_GUIDE_RGB = (90, 90, 100)  # a faint line along each C
_GUIDE_RADIUS = 0.04
_OCTAVE = 12
_C = 0  # pitch class of C: the roll's pitch labels
_HAND_WORDS = ("right", "left")


def roll_x(video_time_s: np.ndarray) -> np.ndarray:
    return np.asarray(video_time_s, dtype=np.float64) * _ROLL_X_PER_S


def roll_y(pitch: np.ndarray) -> np.ndarray:
    return (piano.HIGHEST_PITCH - np.asarray(pitch, dtype=np.float64)) * _ROLL_Y_PER_KEY


def note_label(pitch: int, hand: int, finger: int) -> str:
    """e.g. "C4 right index", "E2 left", or "G5" (no hand/finger assigned)."""
    words = [pitch_name(int(pitch))]
    if finger >= 0:
        words.append(style.FINGER_NAMES[int(finger)])
    elif hand in (0, 1):
        words.append(_HAND_WORDS[int(hand)])
    return " ".join(words)


def log_notes(rec: Any, clock: Clock, notes: Notes) -> int:
    """Goal notes as roll boxes (static) and as one text event per onset."""
    import rerun as rr

    if not len(notes.pitch):
        return 0
    t0 = clock.shift_s + notes.onset_s
    t1 = clock.shift_s + notes.offset_s
    labels = [note_label(p, h, f) for p, h, f in zip(notes.pitch, notes.hand, notes.finger,
                                                      strict=True)]
    colors = np.array([style.FINGER_COLORS[f] if f >= 0 else style.SIDE_COLORS[
        _HAND_WORDS[h] if h in (0, 1) else "right"] for h, f in zip(notes.hand, notes.finger,
                                                                   strict=True)], np.uint8)
    rec.log(f"{ROLL}/notes", rr.Boxes2D(
        mins=np.stack([roll_x(t0), roll_y(notes.pitch) - _NOTE_FILL * _ROLL_Y_PER_KEY / 2], 1),
        sizes=np.stack([roll_x(t1 - t0), np.full(len(t0), _NOTE_FILL * _ROLL_Y_PER_KEY)], 1),
        colors=colors, labels=labels, show_labels=False), static=True)
    order = np.argsort(t0, kind="stable")
    rec.send_columns(NOTE_EVENTS, indexes=clock.at_times(t0[order]),
                     columns=rr.TextLog.columns(text=[labels[i] for i in order]))
    # A faint line along each C, labelled with its name at the song's start.
    cs = np.arange(piano.LOWEST_PITCH, piano.HIGHEST_PITCH + 1)
    cs = cs[cs % _OCTAVE == _C]
    x0 = roll_x([min(float(t0.min()), clock.shift_s) - 1.0])[0]
    x1 = roll_x([float(t1.max()) + 1.0])[0]
    y = roll_y(cs) + _ROLL_Y_PER_KEY / 2  # along the C's lower edge
    rec.log(f"{ROLL}/pitches", rr.LineStrips2D(
        [[[x0, yi], [x1, yi]] for yi in y], labels=[pitch_name(int(p)) for p in cs],
        colors=_GUIDE_RGB, radii=_GUIDE_RADIUS, show_labels=False, draw_order=5.0), static=True)
    rec.log(f"{ROLL}/pitches/names", rr.Points2D(
        np.stack([np.full(len(cs), x0), y], 1), labels=[pitch_name(int(p)) for p in cs],
        colors=_GUIDE_RGB, radii=0.01, show_labels=True), static=True)
    return int(len(notes.pitch))


def log_played(rec: Any, clock: Clock, key_states: np.ndarray) -> int:
    """The simulated key presses as thin roll boxes (static), one per key-down run."""
    import rerun as rr

    down = np.asarray(key_states, bool)
    padded = np.zeros((len(down) + 2, down.shape[1]), bool)
    padded[1:-1] = down
    edges = np.diff(padded.astype(np.int8), axis=0)
    starts = np.argwhere(edges == 1)  # (run, [step, key])
    ends = np.argwhere(edges == -1)
    order_s = np.lexsort((starts[:, 0], starts[:, 1]))
    order_e = np.lexsort((ends[:, 0], ends[:, 1]))
    starts, ends = starts[order_s], ends[order_e]
    if not len(starts):
        return 0
    pitch = starts[:, 1] + piano.LOWEST_PITCH
    t0 = clock.step_time(starts[:, 0])
    t1 = clock.step_time(ends[:, 0])
    names = style.key_names()
    rec.log(f"{ROLL}/played", rr.Boxes2D(
        mins=np.stack([roll_x(t0), roll_y(pitch) - _PLAYED_FILL * _ROLL_Y_PER_KEY / 2], 1),
        sizes=np.stack([roll_x(t1 - t0), np.full(len(t0), _PLAYED_FILL * _ROLL_Y_PER_KEY)], 1),
        colors=_PLAYED_RGB, labels=[f"{names[k]} played" for k in starts[:, 1]],
        show_labels=False, draw_order=20.0), static=True)
    return int(len(starts))


def log_cursor(rec: Any, clock: Clock, steps: int) -> int:
    """A vertical line across the roll at each step's time."""
    import rerun as rr

    x = roll_x(clock.step_time(np.arange(steps)))
    top, bottom = roll_y(piano.HIGHEST_PITCH + 1), roll_y(piano.LOWEST_PITCH - 1)
    strips = np.stack([np.stack([x, np.full(steps, top)], 1),
                       np.stack([x, np.full(steps, bottom)], 1)], 1)
    rec.log(f"{ROLL}/cursor", rr.LineStrips2D.from_fields(colors=_CURSOR_RGB,
                                                          radii=_CURSOR_RADIUS,
                                                          draw_order=30.0), static=True)
    rec.send_columns(f"{ROLL}/cursor", indexes=clock.at_steps(np.arange(steps)),
                     columns=rr.LineStrips2D.columns(strips=list(strips)))
    return steps


def step_f1(key_states: np.ndarray, goal: np.ndarray) -> np.ndarray:
    """(T,) RoboPianist F1 of each step alone (metrics.robopianist_prf of a one-step episode)."""
    return np.array([metrics.robopianist_prf(key_states[t:t + 1], goal[t:t + 1])["f1"]
                     for t in range(len(key_states))])


def log_scores(rec: Any, clock: Clock, key_states: np.ndarray, nominal: np.ndarray | None,
               goal: np.ndarray) -> dict[str, float]:
    """Per-step F1, its running mean (the episode F1 so far), the nominal IK's, and sustain."""
    at = clock.at_steps
    f1 = step_f1(key_states, goal)
    steps = np.arange(1, len(f1) + 1)
    cols = [f1, np.cumsum(f1) / steps]
    names = ["F1 this step", "F1 so far"]
    colors = [(120, 200, 255), (40, 200, 80)]
    if nominal is not None:
        cols.append(np.cumsum(step_f1(nominal, goal)) / steps)
        names.append("F1 so far, nominal IK")
        colors.append((230, 40, 40))
    series.log_series(rec, f"{series.PLOTS}/f1", at, np.stack(cols, 1), names, colors)
    series.log_series(rec, f"{series.PLOTS}/sustain", at, goal[:, piano.NUM_KEYS:piano.NUM_KEYS + 1],
                      ["sustain (goal)"], [(200, 160, 255)])
    return {"f1": float(cols[1][-1]) if len(f1) else 0.0}
