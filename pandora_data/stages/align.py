"""Stage "align": MIDI<->video offset, episode window, fingering, and the goal/fingertip trajectory.

Inputs: ``source/song.mid``; for a song with a video also ``source/audio.wav`` (when the video had
an audio track) and ``fingertips.parquet`` (depth stage, video time), each used when present.

Offset (t_video = t_midi + offset_s), by two independent methods, each reported with a confidence:
(a) audio: onset strength of the video's audio against the MIDI's (rendered with FluidSynth),
cross-correlated; (b) visual: fingertips low over the keys that sound, plus fingertips coming down
at onsets. The more confident one wins, a disagreement above one control step is logged and
reported, and a manifest ``offset_s`` overrides both (method "manual"). Option ``align.drift``
fits a linear tempo drift from windowed audio estimates.

Outputs, all in episode time (t = 0 is MIDI time ``episode_start_midi_s``, video time
``episode_start_midi_s + offset_s``): ``aligned.mid``, ``notes.parquet`` and
``trajectory.parquet`` (columns in :mod:`pandora_data.tables`). Fingertip targets come from the
video where tracked and from the MIDI-only planner elsewhere (``source`` 0/1); a MIDI-only song is
planned entirely.

Options: ``align.dt`` (control step, s), ``align.audio_reference`` ("synth" | "notes"),
``align.drift`` (bool), ``align.max_offset_s`` (search radius around 0, s; default: any overlap),
``align.fix_octaves`` ("auto": fold up to 5 % stray notes into A0..C8 | true | false),
``align.disagree_s`` (warning threshold, s), ``align.lead_in_s`` (MIDI-only songs: the episode
starts this long before the first onset, default 0.5 s, so the hands reach their first keys from
RoboPianist's zero pose in time), ``align.octave_search`` (bool, default true: with
fingertips and no manifest transpose/offset, try the MIDI an octave down/up and keep a shift that
puts clearly more fingertips on sounding keys).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from pandora_data.errors import PandoraError, StageError
from pandora_data.music import fingering as fing
from pandora_data.music import onsets
from pandora_data.music.goals import current_goal, write_midi
from pandora_data.music.midi import MidiSong, load_midi, out_of_range_count
from pandora_data.music.planner import FINGERS_PER_HAND, plan
from pandora_data.runner import StageContext, StageSpec
from pandora_data.schema import CONTROL_TIMESTEP_S, NUM_FINGERS
from pandora_data.tables import read_table, write_table

_AUTO_FIX_SHARE = 0.05  # "auto" octave fix only for a few stray notes, not a wrongly shifted file
_DRIFT_WINDOW_S = 8.0
_DRIFT_SEARCH_S = 0.3
_DRIFT_MIN_WINDOWS = 3
_DRIFT_MIN_CONF = 0.2
SOURCE_VIDEO, SOURCE_PLANNER, SOURCE_FILLED = 0, 1, 2  # schema.FINGERTIPS_*
# A video fingertip interpolated across missing detections: no valid sample this close.
_FILLED_S = 0.04  # over one frame period of a 25-30 fps video
_OCTAVE_SHIFTS = (0, -1, 1)
_OCTAVE_GAIN = 1.5  # an octave shift must explain this many times more fingertip-on-key time
# A MIDI-only episode starts this long before its first onset, so that the hands have time to
# travel from RoboPianist's zero pose to their first keys (10 control steps at 20 Hz).
_DEFAULT_LEAD_IN_S = 0.5


def _inputs(ctx: StageContext) -> dict[str, Path | None]:
    wd = ctx.wd
    has_video = not ctx.song.midi_only
    return {
        "midi": wd.midi,
        "audio": wd.audio if has_video and wd.audio.exists() else None,
        "fingertips": wd.fingertips if has_video and wd.fingertips.exists() else None,
    }


def _params(ctx: StageContext) -> dict[str, Any]:
    return {
        "offset_s": ctx.song.offset_s, "transpose": ctx.song.transpose,
        "dt": ctx.opt("align.dt", CONTROL_TIMESTEP_S),
        "audio_reference": ctx.opt("align.audio_reference", "synth"),
        "drift": ctx.flag("align.drift", False),
        "max_offset_s": ctx.opt("align.max_offset_s"),
        "fix_octaves": str(ctx.opt("align.fix_octaves", "auto")),
        "octave_search": ctx.flag("align.octave_search", True),
        "lead_in_s": _lead_in(ctx),
    }


def _lead_in(ctx: StageContext) -> float:
    """Silence before the first onset of a MIDI-only episode (s); 0 for a song with a video (its
    episode window is the video's)."""
    if not ctx.song.midi_only:
        return 0.0
    v = float(ctx.opt("align.lead_in_s", _DEFAULT_LEAD_IN_S))
    if not np.isfinite(v) or v < 0:
        raise PandoraError(f"option align.lead_in_s={v!r}: give a duration >= 0 (s)")
    return v


def _outputs(ctx: StageContext) -> list[Path]:
    return [ctx.wd.aligned_midi, ctx.wd.notes, ctx.wd.trajectory]


def _load(ctx: StageContext, transpose: int | None = None) -> MidiSong:
    path = ctx.wd.midi
    tr = ctx.song.transpose if transpose is None else transpose
    mode = str(ctx.opt("align.fix_octaves", "auto")).lower()
    if mode in ("true", "1", "yes"):
        fix = True
    elif mode in ("false", "0", "no"):
        fix = False
    elif mode == "auto":
        song = None
        try:
            song = load_midi(path, transpose=tr)
        except PandoraError:
            pass
        if song is not None:
            return song
        import pretty_midi

        try:
            total = sum(len(i.notes) for i in pretty_midi.PrettyMIDI(str(path)).instruments)
            bad = out_of_range_count(path, tr)
        except Exception:  # noqa: BLE001 - load_midi below gives the one-line error
            total, bad = 1, 1
        fix = 0 < bad <= _AUTO_FIX_SHARE * max(total, 1)
    else:
        raise PandoraError(f"option align.fix_octaves={mode!r}: use auto, true or false")
    song = load_midi(path, transpose=tr, fix_octaves=fix)
    if song.octave_fixed and transpose is None:
        ctx.log(f"align: {ctx.song.id}: moved {song.octave_fixed} out-of-range note(s) by whole "
                "octaves into A0..C8 (set `transpose` in the manifest to shift the whole song)")
    return song


def _fingertips(ctx: StageContext) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    p = ctx.wd.fingertips
    if ctx.song.midi_only or not p.exists():
        return None
    cols, _ = read_table(p, ["timestamp", "fingertips", "valid"])
    t = cols["timestamp"].astype(np.float64)
    xyz = cols["fingertips"].astype(np.float64)
    valid = cols["valid"].astype(bool) & np.isfinite(xyz).all(axis=2)
    if len(t) < 2 or not valid.any():
        return None
    order = np.argsort(t, kind="stable")
    return t[order], xyz[order], valid[order]


def _video_span(ctx: StageContext, tips, audio: np.ndarray | None) -> tuple[float, float] | None:
    """Video time range (s) covered by the video's data."""
    if tips is not None:
        return float(tips[0][0]), float(tips[0][-1])
    if audio is not None:
        return 0.0, len(audio) / onsets.SAMPLE_RATE
    v = ctx.wd.video()
    if v is None:
        return None
    try:
        import av

        with av.open(str(v)) as c:
            if c.duration:
                return 0.0, c.duration / 1e6
    except Exception:  # noqa: BLE001 - an unreadable video was fetch's/track's problem to report
        return None
    return None


def _filled(times: np.ndarray, fp_t: np.ndarray, fp_xyz: np.ndarray, fp_valid: np.ndarray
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


def octave_search(ctx: StageContext, song: MidiSong, tips) -> tuple[MidiSong, int, dict]:
    """Tries the MIDI one octave down/up against the fingertips; keeps a clearly better shift.

    Transcribed MIDI files are often an octave off (octave naming conventions differ); the keys
    the fingers are on tell which octave was played.
    """
    covers: dict[str, float] = {}
    songs: dict[int, MidiSong] = {0: song}
    for shift in _OCTAVE_SHIFTS:
        cand = song
        if shift:
            try:
                cand = _load(ctx, transpose=shift)
            except PandoraError:
                continue
        try:
            covers[str(shift)] = fing.visual_offset(cand, *tips).cover
        except PandoraError:
            continue
        songs[shift] = cand
    base = covers.get("0", 0.0)
    best = max(covers, key=covers.get) if covers else "0"
    if best != "0" and covers[best] >= _OCTAVE_GAIN * max(base, 1e-6):
        return songs[int(best)], int(best), covers
    return song, 0, covers


def _estimate(ctx: StageContext, song: MidiSong, audio, tips, warnings: list[str]
              ) -> dict[str, Any]:
    """Both automatic estimates (whatever the inputs allow), each {offset_s, confidence}."""
    max_off = ctx.opt("align.max_offset_s")
    search = None if max_off is None else (0.0, float(max_off))
    out: dict[str, Any] = {"audio": None, "visual": None}
    if audio is not None:
        ref = str(ctx.opt("align.audio_reference", "synth"))
        try:
            e = onsets.estimate_offset(audio, song, reference=ref, search=search)
            out["audio"] = {"offset_s": e.lag_s, "confidence": e.confidence, "peak": e.peak,
                            "separation": e.separation, "reference": ref}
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


def fit_drift(song: MidiSong, audio: np.ndarray, offset: float, ref: str
           ) -> tuple[float, float, int]:
    """Linear drift from windowed audio estimates: t_video = (1 + drift) * t_midi + offset0."""
    a = onsets.audio_envelope(audio)
    centres, offs, w = [], [], []
    t = song.first_onset
    while t + _DRIFT_WINDOW_S <= song.duration:
        seg = song.cut(t, t + _DRIFT_WINDOW_S)
        if seg.n_notes >= 4:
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


def run(ctx: StageContext) -> dict[str, Any]:
    song_rec, wd = ctx.song, ctx.wd
    dt = float(ctx.opt("align.dt", CONTROL_TIMESTEP_S))
    song = _load(ctx)
    audio = None
    if not song_rec.midi_only and wd.audio.exists():
        audio = onsets.read_audio(wd.audio)
        if len(audio) == 0 or float(np.abs(audio).max()) == 0.0:
            audio = None  # silent track: nothing to align on
    tips = _fingertips(ctx)
    warnings: list[str] = []
    auto_shift, covers = 0, {}
    if (tips is not None and song_rec.transpose == 0 and song_rec.offset_s is None
            and ctx.flag("align.octave_search", True)):
        song, auto_shift, covers = octave_search(ctx, song, tips)
        if auto_shift:
            warnings.append(f"the MIDI matches the fingertips {auto_shift:+d} octave(s) away; "
                            f"transposed it (set `transpose = {auto_shift}` to make it explicit)")
    report: dict[str, Any] = {"transposition_semitones": song.transpose,
                              "octave_fixed_notes": song.octave_fixed,
                              "octave_shift_auto": auto_shift, "octave_search_cover": covers}
    drift, n_drift = 0.0, 0
    if song_rec.midi_only:
        offset, method, conf = 0.0, "none", 1.0
        est = {"audio": None, "visual": None}
    else:
        if tips is None:
            warnings.append("no fingertips.parquet (depth stage): visual method and video "
                            "fingering skipped, fingertips planned from the MIDI")
        if audio is None:
            warnings.append("no usable audio track: audio method skipped")
        est = _estimate(ctx, song, audio, tips, warnings)
        cands = [(m, e) for m, e in est.items() if e is not None]
        if song_rec.offset_s is not None:
            offset, method, conf = float(song_rec.offset_s), "manual", 1.0
        elif cands:
            method, e = max(cands, key=lambda me: me[1]["confidence"])
            offset, conf = float(e["offset_s"]), float(e["confidence"])
        else:
            offset, method, conf = 0.0, "none", 0.0
            warnings.append("no way to estimate the offset: assuming MIDI t=0 is video t=0")
        if len(cands) == 2:
            dis = abs(est["audio"]["offset_s"] - est["visual"]["offset_s"])
            report["disagreement_s"] = dis
            if dis > float(ctx.opt("align.disagree_s", dt)):
                warnings.append(f"audio and visual offsets disagree by {dis:.3f} s "
                                f"(audio {est['audio']['offset_s']:.3f} s, "
                                f"visual {est['visual']['offset_s']:.3f} s); using {method}")
        if ctx.flag("align.drift", False) and audio is not None and method != "manual":
            drift, offset0, n_drift = fit_drift(song, audio, offset,
                                             str(ctx.opt("align.audio_reference", "synth")))
            if drift != 0.0:
                song = song.warped(1.0 + drift)
                offset = offset0
    for w in warnings:
        ctx.log(f"align: {song_rec.id}: {w}")

    # Episode window (MIDI time; warped MIDI time when a drift was fitted).
    # MIDI-only: a lead-in before the first onset (the start may be negative MIDI time: the
    # episode's MIDI then begins with silence).
    start, end = song.first_onset - _lead_in(ctx), song.duration
    span = None if song_rec.midi_only else _video_span(ctx, tips, audio)
    if span is not None:
        start = max(start, span[0] - offset)
        end = min(end, span[1] - offset)
    episode = song.cut(start, end)
    if episode.n_notes == 0:
        raise StageError(
            f"song {song_rec.id!r}: no MIDI note falls inside the video with offset {offset:.2f} s "
            "(method " + method + "); check the files or set offset_s in the manifest")
    write_midi(episode, None, wd.aligned_midi)
    ep = load_midi(wd.aligned_midi)  # exactly what RoboPianist will read back
    goal = current_goal(ep, dt)
    n_steps = len(goal)

    # Fingering: from the video where tracked, planned elsewhere.
    fingers = np.full(ep.n_notes, -1, dtype=np.int64)
    conf_n = np.zeros(ep.n_notes, dtype=np.float32)
    explained = np.zeros(ep.n_notes, dtype=bool)
    src_n = np.full(ep.n_notes, SOURCE_PLANNER, dtype=np.int64)
    to_video = start + offset
    if tips is not None:
        at, ok = fing.sample(ep.onset_s + to_video, *tips)
        fr = fing.assign(ep, at, ok)
        tracked = ok[np.arange(ep.n_notes), fr.finger]
        fingers[tracked] = fr.finger[tracked]
        conf_n[:] = fr.confidence
        explained[:] = fr.explained
        src_n[tracked] = SOURCE_VIDEO
    pl = plan(ep, dt, fingers=fingers)
    fingers = pl.finger
    tip_targets = pl.fingertips.copy()
    source = np.full((n_steps, NUM_FINGERS), SOURCE_PLANNER, dtype=np.int64)
    if tips is not None:
        vt, vok = fing.sample(np.arange(n_steps) * dt + to_video, *tips)
        tip_targets[vok] = vt[vok].astype(np.float32)
        source[vok] = SOURCE_VIDEO
        source[vok & _filled(np.arange(n_steps) * dt + to_video, *tips)] = SOURCE_FILLED

    write_table(wd.notes, {
        "pitch": ep.pitch, "onset_s": ep.onset_s, "offset_s": ep.offset_s,
        "velocity": ep.velocity, "hand": fingers // FINGERS_PER_HAND, "finger": fingers,
        "confidence": conf_n, "explained": explained, "source": src_n,
    }, meta={"offset_s": offset, "episode_start_midi_s": start, "method": method})
    write_table(wd.trajectory, {
        "frame_index": np.arange(n_steps, dtype=np.int64),
        "timestamp": np.arange(n_steps, dtype=np.float64) * dt,
        "goal": goal,
        "fingertips": tip_targets.astype(np.float32),
        "fingering": pl.fingering.astype(np.float32),
        "key_of_finger": pl.key_of_finger,
        "source": source,
    }, meta={"offset_s": offset, "episode_start_midi_s": start, "dt": dt,
             "drift_per_s": drift, "method": method})
    report.update({
        "offset_s": offset, "method": method, "confidence": conf,
        "notes_explained": float(explained.mean()) if ep.n_notes else 0.0,
        "audio": est["audio"], "visual": est["visual"],
        "episode_start_midi_s": start, "duration_s": n_steps * dt, "steps": n_steps,
        "notes": int(ep.n_notes), "notes_in_midi": int(song.n_notes),
        "drift_per_s": drift, "drift_windows": n_drift,
        "fingertips_from_video": float((source != SOURCE_PLANNER).mean()),
        "fingertips_filled": float((source == SOURCE_FILLED).mean()),
        "notes_fingered_from_video": float((src_n == SOURCE_VIDEO).mean()) if ep.n_notes else 0.0,
        "mean_note_confidence": float(conf_n.mean()) if ep.n_notes else 0.0,
        "planner_cost": pl.cost, "warnings": warnings,
        "lead_in_s": _lead_in(ctx),
        "notes_out_of_reach": int(pl.out_of_reach.sum()) if pl.out_of_reach is not None else 0,
        "thumb_notes": int(((fingers % FINGERS_PER_HAND) == 0).sum()),
    })
    return report


STAGE = StageSpec(name="align", run=run, inputs=_inputs, outputs=_outputs, params=_params)
