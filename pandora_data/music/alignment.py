"""MIDI <-> video alignment: the offset search, octave search, tempo drift, and video fingering.

Offset (t_video = t_midi + offset_s), by two independent methods, each with a confidence:
(a) audio: onset strength of the video's audio against the MIDI's (rendered with FluidSynth),
cross-correlated (:mod:`pandora_data.music.onsets`); (b) visual: fingertips low over the keys that
sound, plus fingertips coming down at onsets (:func:`pandora_data.music.fingering.visual_offset`).
The more confident one wins (:func:`choose_offset`). A linear tempo drift can be fitted from
windowed audio estimates (:func:`fit_drift`). Transcribed MIDI files are often an octave off;
:func:`octave_search` lets the fingertips decide.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from pandora_data.errors import PandoraError
from pandora_data.music import fingering as fing
from pandora_data.music import onsets
from pandora_data.music.midi import MidiSong, load_midi, out_of_range_count
from pandora_data.schema import NUM_FINGERS

SOURCE_VIDEO, SOURCE_PLANNER = 0, 1  # a target's ``source``: the video, or the MIDI-only planner
SOURCE_FILLED = 2  # ... or the video interpolated across missing detections (schema.FINGERTIPS_*)
_FILLED_S = 0.04  # no valid sample this close (over one frame period of a 25-30 fps video)
Tips = tuple[np.ndarray, np.ndarray, np.ndarray]  # (t (n,) s, xyz (n, 10, 3) m, valid (n, 10))

FIX_OCTAVES = ("auto", "true", "false")
_AUTO_FIX_SHARE = 0.05  # "auto" octave fix only for a few stray notes, not a wrongly shifted file
_DRIFT_WINDOW_S = 8.0
_DRIFT_SEARCH_S = 0.3
_DRIFT_MIN_WINDOWS = 3
_DRIFT_MIN_CONF = 0.2
_DRIFT_MIN_NOTES = 4  # a drift window needs this many notes for an onset match
_OCTAVE_SHIFTS = (0, -1, 1)
_OCTAVE_GAIN = 1.5  # an octave shift must explain this many times more fingertip-on-key time
_NO_COVER = 1e-6  # stands in for a zero cover of the unshifted MIDI in the gain test


def load_song(path: Path, transpose: int, fix_octaves: str) -> MidiSong:
    """The MIDI shifted by ``transpose`` octaves, with stray out-of-range notes folded into A0..C8.

    Args:
        path: the MIDI file.
        transpose: octaves to shift every pitch by.
        fix_octaves: "true" (fold every out-of-range note), "false" (an out-of-range note is an
            error), or "auto" (fold only when at most 5 % of the notes are out of range).

    Raises:
        PandoraError: an unreadable file, or notes out of range that are not folded.
    """
    if fix_octaves == "true":
        fix = True
    elif fix_octaves == "false":
        fix = False
    else:
        try:
            return load_midi(path, transpose=transpose)
        except PandoraError:
            pass
        import pretty_midi

        try:
            total = sum(len(i.notes) for i in pretty_midi.PrettyMIDI(str(path)).instruments)
            bad = out_of_range_count(path, transpose)
        except Exception:  # noqa: BLE001 - load_midi below gives the one-line error
            total, bad = 1, 1
        fix = 0 < bad <= _AUTO_FIX_SHARE * max(total, 1)
    return load_midi(path, transpose=transpose, fix_octaves=fix)


def octave_search(song: MidiSong, tips: Tips, load: Callable[[int], MidiSong]
                  ) -> tuple[MidiSong, int, dict[str, float]]:
    """Tries the MIDI one octave down/up against the fingertips; keeps a clearly better shift.

    Octave naming conventions differ between transcriptions; the keys the fingers are on tell
    which octave was played.

    Args:
        song: the MIDI as loaded (shift 0).
        tips: the video's fingertips.
        load: the MIDI shifted by that many octaves (raises PandoraError when out of range).

    Returns:
        ``(song, shift in octaves, {shift: fingertip-on-sounding-key cover})``.
    """
    covers: dict[str, float] = {}
    songs: dict[int, MidiSong] = {0: song}
    for shift in _OCTAVE_SHIFTS:
        cand = song
        if shift:
            try:
                cand = load(shift)
            except PandoraError:
                continue
        try:
            covers[str(shift)] = fing.visual_offset(cand, *tips).cover
        except PandoraError:
            continue
        songs[shift] = cand
    base = covers.get("0", 0.0)
    best = max(covers, key=covers.get) if covers else "0"
    if best != "0" and covers[best] >= _OCTAVE_GAIN * max(base, _NO_COVER):
        return songs[int(best)], int(best), covers
    return song, 0, covers


def estimate_offsets(song: MidiSong, audio: np.ndarray | None, tips: Tips | None,
                     max_offset_s: float | None, reference: str, warnings: list[str]
                     ) -> dict[str, Any]:
    """Both automatic estimates (whatever the inputs allow), each {offset_s, confidence, ...}.

    Args:
        max_offset_s: search radius around 0 (s); None: any overlap.
        reference: how the MIDI's onset envelope is made ("synth" | "notes").
        warnings: a method that fails appends its reason here (the other still runs).
    """
    search = None if max_offset_s is None else (0.0, float(max_offset_s))
    out: dict[str, Any] = {"audio": None, "visual": None}
    if audio is not None:
        try:
            e = onsets.estimate_offset(audio, song, reference=reference, search=search)
            out["audio"] = {"offset_s": e.lag_s, "confidence": e.confidence, "peak": e.peak,
                            "separation": e.separation, "reference": reference}
        except PandoraError as err:  # one method failing must not hide the other
            warnings.append(f"audio method: {err}")
    if tips is not None:
        try:
            v = fing.visual_offset(song, *tips, search=search)
            out["visual"] = {"offset_s": v.offset_s, "confidence": v.confidence,
                             "cover": v.cover, "separation": v.separation}
        except PandoraError as err:
            warnings.append(f"visual method: {err}")
    return out


def choose_offset(est: dict[str, Any], manual_s: float | None, disagree_s: float,
                  warnings: list[str]) -> tuple[float, str, float, float | None]:
    """The offset to use: the manifest's, else the more confident estimate.

    Returns:
        ``(offset_s, method "manual" | "audio" | "visual" | "none", confidence, disagreement_s
        between the two estimates or None)``; a disagreement above ``disagree_s`` is warned.
    """
    cands = [(m, e) for m, e in est.items() if e is not None]
    if manual_s is not None:
        offset, method, conf = float(manual_s), "manual", 1.0
    elif cands:
        method, e = max(cands, key=lambda me: me[1]["confidence"])
        offset, conf = float(e["offset_s"]), float(e["confidence"])
    else:
        offset, method, conf = 0.0, "none", 0.0
        warnings.append("no way to estimate the offset: assuming MIDI t=0 is video t=0")
    dis = None
    if len(cands) == 2:
        dis = abs(est["audio"]["offset_s"] - est["visual"]["offset_s"])
        if dis > disagree_s:
            warnings.append(f"audio and visual offsets disagree by {dis:.3f} s "
                            f"(audio {est['audio']['offset_s']:.3f} s, "
                            f"visual {est['visual']['offset_s']:.3f} s); using {method}")
    return offset, method, conf, dis


@dataclass(frozen=True)
class Offset:
    """The alignment of a song with a video.

    Attributes:
        song: the MIDI, warped by ``1 + drift_per_s`` when a drift was fitted.
        offset_s: video time of the (warped) MIDI's time 0 (s).
        method: "manual", "audio", "visual" or "none".
        confidence: of the chosen method (0..1; 1 for manual).
        estimates: ``{"audio": ..., "visual": ...}`` as :func:`estimate_offsets` gives them.
        disagreement_s: between the two estimates, when both exist (s).
        drift_per_s: tempo drift (s of video per s of MIDI, minus 1); windows: its evidence.
    """

    song: MidiSong
    offset_s: float
    method: str
    confidence: float
    estimates: dict[str, Any]
    disagreement_s: float | None = None
    drift_per_s: float = 0.0
    drift_windows: int = 0


def find_offset(song: MidiSong, audio: np.ndarray | None, tips: Tips | None,
                manual_s: float | None, max_offset_s: float | None, reference: str,
                disagree_s: float, drift: bool, warnings: list[str]) -> Offset:
    """Both estimates, the chosen offset, and (``drift``, with audio, not manual) a tempo drift.

    Args:
        manual_s: the manifest's offset, which overrides the estimates.
        max_offset_s, reference: as for :func:`estimate_offsets`.
        disagree_s: warn when the estimates differ by more (s).
        warnings: what went wrong or looks doubtful is appended here.
    """
    est = estimate_offsets(song, audio, tips, max_offset_s, reference, warnings)
    offset, method, conf, dis = choose_offset(est, manual_s, disagree_s, warnings)
    slope, n = 0.0, 0
    if drift and audio is not None and method != "manual":
        slope, offset0, n = fit_drift(song, audio, offset, reference)
        if slope != 0.0:
            song, offset = song.warped(1.0 + slope), offset0
    return Offset(song, offset, method, conf, est, dis, slope, n)


def fit_drift(song: MidiSong, audio: np.ndarray, offset: float, ref: str
              ) -> tuple[float, float, int]:
    """Linear drift from windowed audio estimates: t_video = (1 + drift) * t_midi + offset0.

    Returns:
        ``(drift per s, offset0 s, windows used)``; no drift (and ``offset``) with too few
        confident windows.
    """
    a = onsets.audio_envelope(audio)
    centres, offs, w = [], [], []
    t = song.first_onset
    while t + _DRIFT_WINDOW_S <= song.duration:
        seg = song.cut(t, t + _DRIFT_WINDOW_S)
        if seg.n_notes >= _DRIFT_MIN_NOTES:
            b = onsets.midi_envelope(seg, ref)
            try:
                e = onsets.match_envelopes(a, b, search=(t + offset, _DRIFT_SEARCH_S))
            except PandoraError:
                e = None
            if e is not None and e.confidence >= _DRIFT_MIN_CONF:
                centres.append(t + 0.5 * _DRIFT_WINDOW_S)
                offs.append(e.lag_s - t)  # local offset at this MIDI time
                w.append(e.confidence)
        t += _DRIFT_WINDOW_S
    if len(centres) < _DRIFT_MIN_WINDOWS:
        return 0.0, offset, len(centres)
    slope, icpt = np.polyfit(np.array(centres), np.array(offs), 1, w=np.sqrt(w))
    return float(slope), float(icpt), len(centres)


@dataclass(frozen=True)
class VideoFingering:
    """Per-note fingers read from the video (-1 where the finger was not tracked).

    Attributes:
        finger: (n,) int64 RoboPianist finger 0-9, or -1.
        confidence: (n,) float32 per-note confidence.
        explained: (n,) bool, the note is explained by a fingertip on its key.
        from_video: (n,) bool, the finger came from the video.
    """

    finger: np.ndarray
    confidence: np.ndarray
    explained: np.ndarray
    from_video: np.ndarray


def video_fingering(ep: MidiSong, tips: Tips | None, to_video_s: float) -> VideoFingering:
    """Fingers of the episode's notes from the fingertips at their onsets (episode time +
    ``to_video_s`` = video time); all -1 without fingertips."""
    n = ep.n_notes
    out = VideoFingering(np.full(n, -1, dtype=np.int64), np.zeros(n, dtype=np.float32),
                         np.zeros(n, dtype=bool), np.zeros(n, dtype=bool))
    if tips is None:
        return out
    at, ok = fing.sample(ep.onset_s + to_video_s, *tips)
    fr = fing.assign(ep, at, ok)
    tracked = ok[np.arange(n), fr.finger]
    out.finger[tracked] = fr.finger[tracked]
    out.confidence[:] = fr.confidence
    out.explained[:] = fr.explained
    out.from_video[tracked] = True
    return out


def episode_window(song: MidiSong, lead_in_s: float, offset_s: float,
                   span: tuple[float, float] | None) -> tuple[float, float]:
    """The episode's [start, end) in MIDI time (warped MIDI time when a drift was fitted).

    The episode starts ``lead_in_s`` before the first onset (the start may be negative MIDI
    time: the episode's MIDI then begins with silence) and ends with the song; with a video
    ``span`` (video time, s) it is cut to what the video covers.
    """
    start, end = song.first_onset - lead_in_s, song.duration
    if span is not None:
        start = max(start, span[0] - offset_s)
        end = min(end, span[1] - offset_s)
    return start, end


def fingertip_targets(planned: np.ndarray, tips: Tips | None, to_video_s: float, n_steps: int,
                      dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Per-step fingertip targets: the video's where tracked, the planner's elsewhere.

    Args:
        planned: (n_steps, 10, 3) the planner's fingertips (m).
        tips: the video's fingertips, or None.
        to_video_s: episode time + this = video time (s).
        n_steps: control steps. dt: control step (s).

    Returns:
        ``(targets (n_steps, 10, 3), source (n_steps, 10) int64 SOURCE_VIDEO | SOURCE_PLANNER |
        SOURCE_FILLED)``.
    """
    targets = planned.copy()
    source = np.full((n_steps, NUM_FINGERS), SOURCE_PLANNER, dtype=np.int64)
    if tips is not None:
        vt, vok = fing.sample(np.arange(n_steps) * dt + to_video_s, *tips)
        targets[vok] = vt[vok].astype(np.float32)
        source[vok] = SOURCE_VIDEO
        source[vok & filled(np.arange(n_steps) * dt + to_video_s, *tips)] = SOURCE_FILLED
    return targets, source


def filled(times: np.ndarray, fp_t: np.ndarray, fp_xyz: np.ndarray, fp_valid: np.ndarray
           ) -> np.ndarray:
    """(m, 10) bool: no valid fingertip sample within ``_FILLED_S`` of each query time."""
    out = np.ones((len(times), NUM_FINGERS), dtype=bool)
    for f in range(NUM_FINGERS):
        t = fp_t[fp_valid[:, f] & np.isfinite(fp_xyz[:, f]).all(axis=1)]
        if len(t):
            i = np.clip(np.searchsorted(t, times), 1, max(len(t) - 1, 1))
            near = np.minimum(np.abs(t[i - 1] - times), np.abs(t[np.minimum(i, len(t) - 1)] - times))
            out[:, f] = near > _FILLED_S
    return out
