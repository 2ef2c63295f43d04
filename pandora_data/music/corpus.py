"""Public-domain keyboard material from music21's bundled corpus, as two-hand piano MIDI.

A corpus song is named ``music21:<corpus path>`` (e.g. ``music21:bach/bwv66.6``, the path that
``music21.corpus.parse`` takes). :func:`piece_midi` turns the score into a piano MIDI file with one
instrument per hand, so the hand each note was written for travels with the notes:

- Bach's four-part chorales (the ``bach-chorales`` collection: the 371 of music21's Riemenschneider
  iterator): soprano + alto to the right hand, tenor + bass to the left — the way they are played
  at the keyboard (SATB ranges are C2..A5, well inside A0..C8);
- two-staff piano scores (the ``piano`` collection): upper staff right hand, lower staff left.

Timing: a score is played at :data:`DEFAULT_TEMPO_QPM` crotchets per minute (music21's chorale
encodings carry no performance tempo; 72 is a moderate chorale tempo, inside the 60..90 of
recordings and slow enough for the robot's hands), whatever tempo marks it carries. Each fermata
holds its chord :data:`FERMATA_HOLD_QL` crotchet longer (a breath between phrases, as a player
makes it; everything after shifts by as much). Repeats are played once, as written: an expanded
repeat would only duplicate the same notes in the episode. Ties are merged into one note and grace
notes (no duration) are dropped.

Unisons between voices (the alto on the soprano's pitch, the tenor on the alto's) are one key on a
piano: notes of one pitch never overlap in the MIDI — a note starting while the same key still
sounds ends the earlier one :data:`REPEAT_GAP_S` before it (the key must come up to be struck
again), and notes of one pitch starting together are merged into the longest.

Provenance: the works are public domain; the encodings ship with music21 (BSD-3-Clause toolkit;
its ``corpus/license.txt`` gives the encoders' permission to distribute them).
"""

from __future__ import annotations

import io
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from pandora_data.errors import PandoraError
from pandora_data.manifest import MUSIC21_SCHEME
from pandora_data.piano import HIGHEST_PITCH, LOWEST_PITCH

DEFAULT_TEMPO_QPM = 72.0  # crotchets per minute (see the module docstring)
FERMATA_HOLD_QL = 1.0  # extra crotchets a fermata holds its chord
REPEAT_GAP_S = 0.05  # one control step: a key released this long before it is struck again
MIN_NOTE_S = 0.05  # no note shorter than one control step after the unison rule
VELOCITY = 80  # mezzo-forte; RoboPianist's task ignores velocity
PIANO_PROGRAM = 0  # General MIDI acoustic grand piano
_SECONDS_PER_MINUTE = 60.0
_RIGHT, _LEFT = "right", "left"
LICENSE = ("public domain (work); encoding from the music21 corpus, distributed with the "
           "encoders' permission (music21 corpus/license.txt; music21 is BSD-3-Clause)")

# Voices of a four-part chorale, by hand (part names as music21's encodings spell them).
_CHORALE_VOICES = {_RIGHT: ("soprano", "alto"), _LEFT: ("tenor", "bass")}
_SATB_PARTS = 4
_PIANO_STAVES = 2
# Two-staff keyboard scores in the corpus that fit two hands (upper staff right, lower left).
PIANO_PIECES = (
    "joplin/maple_leaf_rag",
    "mozart/k545/movement1_exposition",
    "schoenberg/opus19/movement2",
    "schoenberg/opus19/movement6",
)
COLLECTIONS = ("bach-chorales", "piano")


@dataclass(frozen=True)
class CorpusPiece:
    """One song of a collection.

    Attributes:
        path: the music21 corpus path (``music21.corpus.parse`` argument), e.g. ``bach/bwv66.6``.
        id: a manifest song id derived from the path (``bach-bwv66-6``).
        collection: the collection it was listed by.
    """

    path: str
    id: str
    collection: str

    @property
    def midi(self) -> str:
        return MUSIC21_SCHEME + self.path


def song_id(path: str) -> str:
    """A manifest id (``[a-z0-9-]+``) for a corpus path: ``bach/bwv66.6`` -> ``bach-bwv66-6``."""
    stem = re.sub(r"\.(mxl|xml|musicxml|krn|mid|midi)$", "", path.lower())
    return re.sub(r"[^a-z0-9]+", "-", stem).strip("-")


def corpus_path(name: str) -> str:
    """The corpus path of ``music21:<path>`` (or of a bare path)."""
    return name[len(MUSIC21_SCHEME):] if name.startswith(MUSIC21_SCHEME) else name


def collection(name: str, limit: int | None = None) -> list[CorpusPiece]:
    """The pieces of a named collection, in music21's order (chorales: Riemenschneider's).

    Args:
        name: one of :data:`COLLECTIONS`.
        limit: keep only the first ``limit`` pieces.

    Raises:
        PandoraError: unknown collection or a non-positive limit.
    """
    if limit is not None and limit < 1:
        raise PandoraError(f"--limit {limit}: give a positive number of songs")
    if name == "bach-chorales":
        from music21 import corpus

        paths = list(corpus.chorales.Iterator(returnType="filename"))
    elif name == "piano":
        paths = list(PIANO_PIECES)
    else:
        raise PandoraError(f"unknown corpus collection {name!r}; collections: "
                           f"{', '.join(COLLECTIONS)}")
    pieces, seen = [], set()
    for p in paths:
        sid = song_id(p)
        if sid in seen:  # two encodings of one chorale: keep the first
            continue
        seen.add(sid)
        pieces.append(CorpusPiece(path=p, id=sid, collection=name))
    return pieces[:limit] if limit is not None else pieces


def score_file(name: str) -> Path:
    """The encoding file of ``music21:<path>`` inside the installed corpus (for input hashing).

    Raises:
        PandoraError: no such piece in the corpus.
    """
    from music21 import corpus

    path = corpus_path(name)
    try:
        found = corpus.getWork(path)
    except Exception:  # noqa: BLE001 - music21 raises several kinds for an unknown work
        found = None
    if isinstance(found, list):
        found = found[0] if found else None
    if not found:
        raise PandoraError(f"midi {MUSIC21_SCHEME}{path}: no such work in music21's corpus; "
                           "list one with `pandora-data corpus bach-chorales --out x.toml`")
    return Path(found)


def _parse(name: str) -> Any:
    from music21 import corpus

    score_file(name)  # the one-line error for an unknown work
    return corpus.parse(corpus_path(name))


def _voice_part(parts: list[Any], voice: str) -> Any | None:
    """The first part whose name starts with ``voice`` ("Bass Continuo" is the bass)."""
    for p in parts:
        if str(p.partName or "").strip().lower().startswith(voice):
            return p
    return None


def hand_parts(score: Any) -> dict[str, list[Any]]:
    """The score's parts by hand: chorale voices by name (four unnamed parts in score order),
    else the two staves of a piano score; instrumental parts of a chorale are left out.

    Raises:
        PandoraError: the score is neither a four-voice chorale nor a two-staff keyboard piece.
    """
    parts = list(score.parts)
    voices = {h: [_voice_part(parts, v) for v in vs] for h, vs in _CHORALE_VOICES.items()}
    if all(p is not None for vs in voices.values() for p in vs):
        return {h: list(vs) for h, vs in voices.items()}
    if len(parts) == _SATB_PARTS and not any(p.partName for p in parts):
        return {_RIGHT: parts[:2], _LEFT: parts[2:]}
    if len(parts) == _PIANO_STAVES:
        return {_RIGHT: [parts[0]], _LEFT: [parts[1]]}
    names = ", ".join(str(p.partName) for p in parts)
    raise PandoraError(f"parts ({names}) are neither soprano/alto/tenor/bass nor two piano "
                       "staves; pick another work")


def _has_fermata(n: Any) -> bool:
    return any(type(e).__name__ == "Fermata" for e in getattr(n, "expressions", ()))


def _part_notes(part: Any) -> tuple[list[tuple[int, float, float]], list[float]]:
    """(pitch, start ql, end ql) of a part's sounding notes (ties merged) and its fermata ends."""
    notes, fermata_ends = [], []
    for n in part.flatten().stripTies().notes:
        ql = float(n.duration.quarterLength)
        if ql <= 0:
            continue  # grace note
        start = float(n.offset)
        if _has_fermata(n):
            fermata_ends.append(start + ql)
        for p in n.pitches:
            notes.append((int(p.midi), start, start + ql))
    return notes, fermata_ends


def _warp(ql: np.ndarray, fermata_ends: np.ndarray, qpm: float) -> np.ndarray:
    """Score time (crotchets) -> seconds; each fermata end at or before ``ql`` adds the hold.

    A note starting at a fermata's end starts after the hold; one ending there is held through it.
    """
    held = np.searchsorted(fermata_ends, np.round(ql, 6), side="right") * FERMATA_HOLD_QL
    return (ql + held) * _SECONDS_PER_MINUTE / qpm


def _one_key_per_pitch(notes: np.ndarray) -> np.ndarray:
    """Applies the unison rule to (n, 4) rows [pitch, start_s, end_s, hand] (see module doc)."""
    keep = []
    for pitch in np.unique(notes[:, 0]):
        rows = notes[notes[:, 0] == pitch]
        rows = rows[np.lexsort((-rows[:, 2], rows[:, 1]))]  # by start, the longest first
        out: list[np.ndarray] = []
        for r in rows:
            if out and r[1] - out[-1][1] < MIN_NOTE_S:  # struck together: one note
                out[-1][2] = max(out[-1][2], r[2])
                continue
            if out and out[-1][2] > r[1] - REPEAT_GAP_S:
                out[-1][2] = max(out[-1][1] + MIN_NOTE_S, r[1] - REPEAT_GAP_S)
            out.append(r.copy())
        keep += out
    res = np.array(keep, dtype=np.float64).reshape(-1, 4)
    return res[np.lexsort((res[:, 0], res[:, 1]))]


def piece_notes(name: str, tempo_qpm: float = DEFAULT_TEMPO_QPM) -> tuple[np.ndarray, dict]:
    """The piece's piano notes and what was done to the score.

    Args:
        name: ``music21:<path>`` or a corpus path.
        tempo_qpm: crotchets per minute.

    Returns:
        (notes, info): notes (n, 4) float64 rows [pitch, onset_s, offset_s, hand 0 right / 1 left]
        sorted by onset; info with ``hands`` (part names per hand), ``tempo_qpm``, ``fermatas``,
        ``duration_s`` and ``unisons_merged``.

    Raises:
        PandoraError: unknown work, unsupported layout, or a note outside A0..C8.
    """
    if tempo_qpm <= 0:
        raise PandoraError(f"tempo {tempo_qpm}: give crotchets per minute > 0")
    score = _parse(name)
    hands = hand_parts(score)
    raw, fermata_ends = [], []
    for hand_index, hand in enumerate((_RIGHT, _LEFT)):
        for part in hands[hand]:
            notes, ends = _part_notes(part)
            raw += [(p, s, e, hand_index) for p, s, e in notes]
            fermata_ends += ends
    if not raw:
        raise PandoraError(f"{name}: the score has no notes")
    arr = np.array(raw, dtype=np.float64)
    bad = (arr[:, 0] < LOWEST_PITCH) | (arr[:, 0] > HIGHEST_PITCH)
    if bad.any():
        raise PandoraError(f"{name}: {int(bad.sum())} notes outside the piano's A0..C8")
    ends = np.unique(np.round(np.asarray(fermata_ends, dtype=np.float64), 6))
    arr[:, 1] = _warp(arr[:, 1], ends, tempo_qpm)
    arr[:, 2] = _warp(arr[:, 2], ends, tempo_qpm)  # a note ending at a fermata end is held
    out = _one_key_per_pitch(arr)
    info = {
        "work": corpus_path(name),
        "hands": {h: [str(p.partName) for p in ps] for h, ps in hands.items()},
        "tempo_qpm": float(tempo_qpm), "fermatas": int(len(ends)),
        "fermata_hold_ql": FERMATA_HOLD_QL, "notes": int(len(out)),
        "unisons_merged": int(len(arr) - len(out)),
        "duration_s": float(out[:, 2].max()) if len(out) else 0.0,
    }
    return out, info


def piece_midi(name: str, tempo_qpm: float = DEFAULT_TEMPO_QPM) -> tuple[bytes, dict]:
    """The piece as a piano MIDI file (one instrument per hand); returns (bytes, info)."""
    import pretty_midi

    notes, info = piece_notes(name, tempo_qpm)
    pm = pretty_midi.PrettyMIDI(initial_tempo=float(tempo_qpm))
    for hand_index, hand in enumerate((_RIGHT, _LEFT)):
        inst = pretty_midi.Instrument(
            PIANO_PROGRAM, name=f"{hand} hand ({', '.join(info['hands'][hand])})")
        for p, s, e, h in notes:
            if int(h) == hand_index:
                inst.notes.append(pretty_midi.Note(VELOCITY, int(p), float(s), float(e)))
        pm.instruments.append(inst)
    buf = io.BytesIO()
    pm.write(buf)
    return buf.getvalue(), info


def provenance(piece: CorpusPiece) -> dict[str, str]:
    """Manifest ``source`` and ``license`` strings of a corpus piece."""
    hands = ("soprano + alto right hand, tenor + bass left hand"
             if piece.collection == "bach-chorales" else "upper staff right hand, lower left")
    return {
        "source": (f"music21 corpus {piece.path} ({hands}; crotchet = "
                   f"{DEFAULT_TEMPO_QPM:g}, fermatas held {FERMATA_HOLD_QL:g} crotchet, "
                   "repeats as written)"),
        "license": LICENSE,
    }


def _toml_str(s: str) -> str:
    # TOML basic strings accept JSON's escapes for everything a corpus path or title holds.
    import json

    return json.dumps(s, ensure_ascii=False)


# The retarget options a corpus manifest gives every song ([defaults.options.retarget]): the
# closed-loop pass with the physics lookahead, without the learning passes or the second ("held")
# plan. On bach/bwv269 and bach/bwv347 (2-core CPU, 2026-12-15) the expert scored per-step F1 /
# onset F1 0.658 / 0.862 and 0.613 / 0.855 at 0.70 CPU s per s of music, against 0.704 / 0.879 and
# 0.663 / 0.858 at 3.1 with the stage's defaults: a corpus of hundreds of songs builds faster than
# real time per core.
# Four-part chorales are legato: each hand holds one voice while its other voice moves, and the
# stage's leap rule (``jump_m``) let go of a hold whenever the hand's next onset lay 6 cm away.
# Here holds are let go only where the plan's IK cannot keep them on their keys
# (``hold_tol_mm``). On the first 8 chorales of bach.toml (2026-12-19) that raised mean per-step
# F1 from 0.613 to 0.680 (every song gained) and coverage from 0.496 to 0.577, and lowered onset F1
# from 0.870 to 0.844 (7 of 8 lost), for a fifth more CPU.
# The lookahead's hold release pays off where a plan holds every note (the stage's held plan);
# on the one configured plan it only cut holds: bwv269 per-step F1 0.661 -> 0.649, bwv347
# 0.613 -> 0.595 (with the holds kept as here: 0.743 / 0.842 -> 0.717 / 0.854 on bwv269).
# The closed loop then holds the kept notes down better with the tracking-error integral
# (``joint_ki``) and the lookahead's deeper press of a bouncing hold (``lookahead_hold_down``):
# on the same 8 chorales (2026-12-19) per-step F1 0.680 -> 0.720 (all 8 higher), onset F1 0.844
# -> 0.857 (6 of 8 higher), coverage 0.577 -> 0.636, wrong onsets 33.4 -> 31.6 per song, for a
# sixth more CPU (0.57 -> 0.67 CPU s per s of music that day).
# The lookahead's timing corrections (``lookahead_timing``, on in the stage's defaults) would
# raise per-step F1 here too, but less than the CPU they cost: on 6 test chorales (2026-12-21)
# 0.712 -> 0.729 (5 of 6 higher), onset F1 0.850 -> 0.844, for 41 % more CPU; so they are off.
# The one pass starts from the feed-forward of the nominal learnt over open-loop replays of the
# plan (``start_from_nominal``; four replays on a copy of the physics, about the same CPU): on 9
# chorales (2026-12-22) per-step F1 0.691 -> 0.731 (all 9 higher), onset F1 0.848 -> 0.861 (6 of 9
# higher), and the residual ``action - action.nominal`` is then the closed loop's feedback alone.
CORPUS_RETARGET_OPTIONS = {"correction_passes": 0, "held_plan": False, "lookahead_release": False,
                           "jump_m": 1.0, "hold_tol_mm": 6.0, "joint_ki": 0.3,
                           "lookahead_hold_down": True, "lookahead_timing": False,
                           "start_from_nominal": True}


def manifest_text(pieces: list[CorpusPiece], title: str) -> str:
    """A manifest (TOML) listing ``pieces`` as MIDI-only songs, with the corpus retarget options
    (:data:`CORPUS_RETARGET_OPTIONS`) as every song's defaults."""
    lines = [f"# {title}", "# Written by `pandora-data corpus`; every song is MIDI-only "
             f"({MUSIC21_SCHEME}<corpus path>).", "",
             "# Every song's retarget: one closed-loop pass with the physics lookahead, holds let go",
             "# only where the IK cannot keep them, held keys kept down by the tracking-error",
             "# integral and deeper presses (about 3x cheaper than the stage's defaults). Delete",
             "# this table, or override a field with --set retarget.<field>=..., for the full passes.",
             "[defaults.options.retarget]"]
    lines += [f"{k} = {str(v).lower() if isinstance(v, bool) else v}"
              for k, v in CORPUS_RETARGET_OPTIONS.items()] + [""]
    for p in pieces:
        prov = provenance(p)
        lines += ["[[songs]]", f"id = {_toml_str(p.id)}", f"midi = {_toml_str(p.midi)}",
                  f"source = {_toml_str(prov['source'])}",
                  f"license = {_toml_str(prov['license'])}", ""]
    return "\n".join(lines)
