"""MIDI parsing and validation: notes, sustain pedal intervals and tempo, with pretty_midi.

A :class:`MidiSong` is the one in-memory form of a song's MIDI that the music modules share. Times
are seconds (of the MIDI file unless a method says otherwise); pitches are MIDI numbers, always
inside the piano's A0..C8 once loaded.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import pretty_midi

from pandora_data.errors import PandoraError
from pandora_data.piano import HIGHEST_PITCH, LOWEST_PITCH

SUSTAIN_CC = 64
SUSTAIN_ON_VALUE = 64  # CC64 >= 64 holds the pedal down (RoboPianist and the MIDI spec agree).
MAX_DURATION_S = 30 * 60.0  # Longer than any piece we can learn from; almost surely a broken file.
_OCTAVE = 12
MIN_NOTE_S = 1e-3  # notes shorter than this after a cut are lengthened to it (a zero-length note
# cannot be written to MIDI).

NOTE_DTYPE = np.dtype(
    [("pitch", np.int64), ("onset_s", np.float64), ("offset_s", np.float64), ("velocity", np.int64)]
)


@dataclass(frozen=True)
class MidiSong:
    """A piano song parsed from MIDI.

    Attributes:
        notes: structured array (``NOTE_DTYPE``: pitch, onset_s, offset_s, velocity), sorted by
            onset then pitch.
        sustain: (m, 2) float64 intervals [start_s, end_s) during which the sustain pedal is down.
        tempo_bpm: (times_s, bpm) arrays of tempo changes (informational).
        transpose_semitones: semitones added to every pitch of the file (12 x the manifest's
            ``transpose``, which counts octaves).
        octave_fixed: number of notes moved by whole octaves into A0..C8 by the automatic fix.
        source: the file the song came from ("" if built in memory).
        sustain_events: (k, 2) raw CC64 events [time_s, down 0/1] in the file's order (instrument
            by instrument), kept so the goal roll reproduces RoboPianist's frame rule exactly on
            multi-track files; None once the song is cut or warped (the intervals then rule).
    """

    notes: np.ndarray
    sustain: np.ndarray
    tempo_bpm: tuple[np.ndarray, np.ndarray] = field(
        default_factory=lambda: (np.zeros(1), np.full(1, 120.0)))
    transpose_semitones: int = 0
    octave_fixed: int = 0
    source: str = ""
    sustain_events: np.ndarray | None = None

    # -- accessors -------------------------------------------------------------------------
    @property
    def pitch(self) -> np.ndarray:
        return self.notes["pitch"]

    @property
    def onset_s(self) -> np.ndarray:
        return self.notes["onset_s"]

    @property
    def offset_s(self) -> np.ndarray:
        return self.notes["offset_s"]

    @property
    def velocity(self) -> np.ndarray:
        return self.notes["velocity"]

    @property
    def n_notes(self) -> int:
        return len(self.notes)

    @property
    def duration(self) -> float:
        """End of the last note (s), as note_seq's ``total_time`` (what RoboPianist uses)."""
        return float(self.offset_s.max()) if len(self.notes) else 0.0

    @property
    def first_onset(self) -> float:
        return float(self.onset_s.min()) if len(self.notes) else 0.0

    # -- transformations -------------------------------------------------------------------
    def cut(self, start_s: float, end_s: float | None = None) -> MidiSong:
        """The notes with onsets in [start_s, end_s), shifted so that ``start_s`` becomes 0.

        Offsets are clipped to ``end_s``; sustain intervals are clipped to the window.
        """
        end = np.inf if end_s is None else end_s
        n = self.notes
        keep = (n["onset_s"] >= start_s) & (n["onset_s"] < end)
        out = n[keep].copy()
        out["offset_s"] = np.minimum(out["offset_s"], end)
        out["onset_s"] -= start_s
        out["offset_s"] -= start_s
        out["offset_s"] = np.maximum(out["offset_s"], out["onset_s"] + MIN_NOTE_S)
        sus = self.sustain.copy()
        if len(sus):
            sus = np.clip(sus, start_s, end) - start_s
            sus = sus[sus[:, 1] > sus[:, 0]]
        return replace(self, notes=_sorted(out), sustain=sus.reshape(-1, 2), sustain_events=None)

    def warped(self, scale: float, shift_s: float = 0.0) -> MidiSong:
        """Times mapped t -> scale * t + shift_s (tempo drift correction and offsets)."""
        out = self.notes.copy()
        out["onset_s"] = out["onset_s"] * scale + shift_s
        out["offset_s"] = out["offset_s"] * scale + shift_s
        sus = self.sustain * scale + shift_s
        return replace(self, notes=out, sustain=sus.reshape(-1, 2), sustain_events=None)


def _sorted(notes: np.ndarray) -> np.ndarray:
    return notes[np.lexsort((notes["pitch"], notes["onset_s"]))]


def from_arrays(pitch, onset_s, offset_s, velocity=None, sustain=None) -> MidiSong:
    """Builds a :class:`MidiSong` from note arrays (tests, planners); no range checks."""
    n = len(pitch)
    notes = np.zeros(n, dtype=NOTE_DTYPE)
    notes["pitch"] = pitch
    notes["onset_s"] = onset_s
    notes["offset_s"] = offset_s
    notes["velocity"] = 80 if velocity is None else velocity
    sus = np.zeros((0, 2)) if sustain is None else np.asarray(sustain, dtype=np.float64)
    return MidiSong(notes=_sorted(notes), sustain=sus.reshape(-1, 2))


def sustain_intervals(pm: pretty_midi.PrettyMIDI, end_s: float) -> np.ndarray:
    """(m, 2) pedal-down intervals from every instrument's CC64 events (a pedal left down ends at
    ``end_s``)."""
    events = sorted(
        (cc.time, cc.value >= SUSTAIN_ON_VALUE)
        for inst in pm.instruments for cc in inst.control_changes if cc.number == SUSTAIN_CC
    )
    out: list[tuple[float, float]] = []
    down_at: float | None = None
    for t, down in events:
        if down and down_at is None:
            down_at = t
        elif not down and down_at is not None:
            if t > down_at:
                out.append((down_at, t))
            down_at = None
    if down_at is not None and end_s > down_at:
        out.append((down_at, end_s))
    return np.array(out, dtype=np.float64).reshape(-1, 2)


def load_midi(path: Path | str, transpose: int = 0, fix_octaves: bool = False) -> MidiSong:
    """Parses and validates a piano MIDI file.

    Drum-track notes are ignored (a piano cannot play them).

    Args:
        path: the .mid file.
        transpose: octaves to shift every pitch by (the manifest's ``transpose``).
        fix_octaves: move each note still outside A0..C8 by whole octaves into range (counted in
            ``MidiSong.octave_fixed``) instead of failing.

    Raises:
        PandoraError: one line, for an unreadable file, no notes, an absurd length, or pitches
            outside A0..C8 (when not fixed).
    """
    path = Path(path)
    try:
        pm = pretty_midi.PrettyMIDI(str(path))
    except Exception as e:  # noqa: BLE001 - pretty_midi/mido raise many types for broken files
        raise PandoraError(
            f"{path}: not a readable MIDI file ({type(e).__name__}: {str(e)[:80]}); "
            "check the file or re-export it as a standard .mid"
        ) from None
    raw = [(n.pitch, n.start, n.end, n.velocity)
           for inst in pm.instruments if not inst.is_drum for n in inst.notes]
    if not raw:
        raise PandoraError(f"{path}: the MIDI file has no (non-drum) notes; give a piano MIDI")
    notes = np.array(raw, dtype=[("pitch", np.int64), ("onset_s", np.float64),
                                 ("offset_s", np.float64), ("velocity", np.int64)])
    end = float(notes["offset_s"].max())
    if end > MAX_DURATION_S:
        raise PandoraError(
            f"{path}: the MIDI lasts {end / 60:.0f} min (> {MAX_DURATION_S / 60:.0f} min); "
            "this looks broken, cut it to the part you need"
        )
    shift = _OCTAVE * int(transpose)
    notes["pitch"] += shift
    fixed = 0
    out = (notes["pitch"] < LOWEST_PITCH) | (notes["pitch"] > HIGHEST_PITCH)
    if out.any():
        if not fix_octaves:
            lo, hi = int(notes["pitch"].min()), int(notes["pitch"].max())
            raise PandoraError(
                f"{path}: {int(out.sum())} note(s) outside the piano's A0..C8 "
                f"(MIDI {LOWEST_PITCH}..{HIGHEST_PITCH}; this file spans {lo}..{hi} after a "
                f"transpose of {transpose} octave(s)); set `transpose = N` (octaves, -3..3) in "
                "the song's [[songs]] entry of the manifest"
            )
        p = notes["pitch"][out]
        up = np.ceil((LOWEST_PITCH - p) / _OCTAVE).clip(min=0)
        down = np.ceil((p - HIGHEST_PITCH) / _OCTAVE).clip(min=0)
        notes["pitch"][out] = p + _OCTAVE * (up - down).astype(np.int64)
        fixed = int(out.sum())
    notes["velocity"] = notes["velocity"].clip(1, 127)
    times, bpm = pm.get_tempo_changes()
    events = np.array(
        [(cc.time, float(cc.value >= SUSTAIN_ON_VALUE)) for inst in pm.instruments
         for cc in inst.control_changes if cc.number == SUSTAIN_CC], dtype=np.float64,
    ).reshape(-1, 2)
    return MidiSong(
        notes=_sorted(notes), sustain=sustain_intervals(pm, end), tempo_bpm=(times, bpm),
        transpose_semitones=shift, octave_fixed=fixed, source=str(path), sustain_events=events,
    )


def out_of_range_count(path: Path | str, transpose: int = 0) -> int:
    """How many notes of a readable MIDI file sit outside A0..C8 after ``transpose`` octaves."""
    pm = pretty_midi.PrettyMIDI(str(path))
    p = np.array([n.pitch for inst in pm.instruments if not inst.is_drum for n in inst.notes])
    p = p + _OCTAVE * int(transpose)
    return int(((p < LOWEST_PITCH) | (p > HIGHEST_PITCH)).sum())
