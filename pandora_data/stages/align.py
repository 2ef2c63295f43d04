"""Stage "align": MIDI<->video offset, episode window, fingering, and the goal/fingertip trajectory.

Inputs: ``source/song.mid``; for a song with a video also ``source/audio.wav`` (when the video had
an audio track) and ``fingertips.parquet`` (depth stage, video time), each used when present.

The offset (t_video = t_midi + offset_s) comes from the audio and visual methods of
:mod:`pandora_data.music.alignment`, the more confident one winning; a manifest ``offset_s``
overrides both (method "manual"). Options: :class:`AlignConfig`.

Outputs, all in episode time (t = 0 is MIDI time ``episode_start_midi_s``, video time
``episode_start_midi_s + offset_s``), one row per control step of
:data:`pandora_data.schema.CONTROL_TIMESTEP_S` (RoboPianist's; retarget and the shards assume
it): ``aligned.mid``, ``notes.parquet`` and ``trajectory.parquet`` (columns in
:mod:`pandora_data.tables`). Fingertip targets come from the video where tracked and from the
MIDI-only planner elsewhere (``source`` 0/1); a MIDI-only song is planned entirely.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from pandora_data import checks
from pandora_data.config import config_params, stage_config
from pandora_data.errors import StageError
from pandora_data.music import alignment, onsets
from pandora_data.music.alignment import SOURCE_PLANNER, SOURCE_VIDEO, Tips
from pandora_data.music.goals import current_goal, write_midi
from pandora_data.music.midi import MidiSong, load_midi
from pandora_data.music.planner import plan
from pandora_data.runner import StageContext, StageSpec
from pandora_data.schema import CONTROL_TIMESTEP_S, FINGERS_PER_HAND, is_thumb
from pandora_data.tables import read_table, write_table

VERSION = 1  # bump when the stage's output changes for the same inputs and options
_DT_S = CONTROL_TIMESTEP_S
_TRUE, _FALSE = ("true", "1", "yes", "on"), ("false", "0", "no", "off")


@stage_config("align")
class AlignConfig:
    """Options of the align stage (``align.<field>``)."""

    audio_reference: str = "synth"
    """How the MIDI's onset envelope is made for the audio method: "synth" (FluidSynth) or
    "notes" (impulses at the onsets)."""
    drift: bool = False
    """Fit a linear tempo drift from windowed audio estimates."""
    max_offset_s: float | None = None
    """Search radius of the offset around 0 (s); None: any offset with overlap."""
    fix_octaves: str = "auto"
    """"auto" (fold up to 5 % stray notes into A0..C8 by whole octaves), "true" or "false"."""
    disagree_s: float = CONTROL_TIMESTEP_S
    """Warn when the audio and visual offsets differ by more than this (s)."""
    lead_in_s: float = 0.5
    """MIDI-only songs: the episode starts this long (s) before the first onset, so the hands
    reach their first keys from RoboPianist's zero pose in time (10 steps at 20 Hz)."""
    octave_search: bool = True
    """With fingertips and no manifest transpose/offset, try the MIDI an octave down/up and keep
    a shift that puts clearly more fingertips on sounding keys."""

    def validate(self) -> None:
        if self.audio_reference not in ("synth", "notes"):
            raise ValueError(f"align.audio_reference={self.audio_reference!r}: use synth or notes")
        if self.fix_octaves.strip().lower() not in ("auto", *_TRUE, *_FALSE):
            raise ValueError(f"align.fix_octaves={self.fix_octaves!r}: use auto, true or false")
        if self.lead_in_s < 0:
            raise ValueError(f"align.lead_in_s={self.lead_in_s!r}: give a duration >= 0 (s)")
        if self.max_offset_s is not None and self.max_offset_s <= 0:
            raise ValueError(f"align.max_offset_s={self.max_offset_s!r}: give a radius > 0 (s)")
        if self.disagree_s < 0:
            raise ValueError(f"align.disagree_s={self.disagree_s!r}: give a duration >= 0 (s)")

    @property
    def fix_mode(self) -> str:
        """``fix_octaves`` as one of :data:`pandora_data.music.alignment.FIX_OCTAVES`."""
        v = self.fix_octaves.strip().lower()
        return "true" if v in _TRUE else "false" if v in _FALSE else "auto"


def _inputs(ctx: StageContext) -> dict[str, Path | None]:
    wd = ctx.wd
    has_video = not ctx.song.midi_only
    return {
        "midi": wd.midi,
        "audio": wd.audio if has_video and wd.audio.exists() else None,
        "fingertips": wd.fingertips if has_video and wd.fingertips.exists() else None,
    }


def _params(ctx: StageContext) -> dict[str, Any]:
    cfg = ctx.config(AlignConfig)
    return {"offset_s": ctx.song.offset_s, "transpose": ctx.song.transpose,
            **config_params(cfg), "lead_in_s": _lead_in(ctx, cfg)}


def _lead_in(ctx: StageContext, cfg: AlignConfig) -> float:
    """Silence before the first onset of a MIDI-only episode (s); 0 for a song with a video (its
    episode window is the video's)."""
    return cfg.lead_in_s if ctx.song.midi_only else 0.0


def _outputs(ctx: StageContext) -> list[Path]:
    return [ctx.wd.aligned_midi, ctx.wd.notes, ctx.wd.trajectory]


def _load(ctx: StageContext, cfg: AlignConfig, octaves: int | None = None) -> MidiSong:
    """The song's MIDI, transposed by the manifest's octaves (or ``octaves``)."""
    tr = ctx.song.transpose if octaves is None else octaves
    song = alignment.load_song(ctx.wd.midi, tr, cfg.fix_mode)
    if song.octave_fixed and octaves is None:
        ctx.log(f"align: {ctx.song.id}: moved {song.octave_fixed} out-of-range note(s) by whole "
                "octaves into A0..C8 (set `transpose` in the manifest to shift the whole song)")
    return song


def _fingertips(ctx: StageContext) -> Tips | None:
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


def _video_span(ctx: StageContext, tips: Tips | None, audio: np.ndarray | None
                ) -> tuple[float, float] | None:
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


def _audio(ctx: StageContext) -> np.ndarray | None:
    if ctx.song.midi_only or not ctx.wd.audio.exists():
        return None
    audio = onsets.read_audio(ctx.wd.audio)
    if len(audio) == 0 or float(np.abs(audio).max()) == 0.0:
        return None  # silent track: nothing to align on
    return audio


def _offset(ctx: StageContext, cfg: AlignConfig, song: MidiSong, audio: np.ndarray | None,
            tips: Tips | None, warnings: list[str]) -> alignment.Offset:
    if ctx.song.midi_only:
        return alignment.Offset(song, 0.0, "none", 1.0, {"audio": None, "visual": None})
    if tips is None:
        warnings.append("no fingertips.parquet (depth stage): visual method and video "
                        "fingering skipped, fingertips planned from the MIDI")
    if audio is None:
        warnings.append("no usable audio track: audio method skipped")
    return alignment.find_offset(song, audio, tips, ctx.song.offset_s, cfg.max_offset_s,
                                 cfg.audio_reference, cfg.disagree_s, cfg.drift, warnings)


def _window(ctx: StageContext, cfg: AlignConfig, song: MidiSong, offset: float, method: str,
            span: tuple[float, float] | None) -> tuple[float, MidiSong]:
    """The episode's start (MIDI time) and its MIDI (:func:`alignment.episode_window`)."""
    start, end = alignment.episode_window(song, _lead_in(ctx, cfg), offset, span)
    episode = song.cut(start, end)
    if episode.n_notes == 0:
        raise StageError(
            f"song {ctx.song.id!r}: no MIDI note falls inside the video with offset {offset:.2f} s "
            "(method " + method + "); check the files or set offset_s in the manifest")
    return start, episode


def run(ctx: StageContext) -> dict[str, Any]:
    song_rec, wd = ctx.song, ctx.wd
    cfg = ctx.config(AlignConfig)
    song = _load(ctx, cfg)
    audio = _audio(ctx)
    tips = _fingertips(ctx)
    warnings: list[str] = []
    auto_shift, covers = 0, {}
    if (tips is not None and song_rec.transpose == 0 and song_rec.offset_s is None
            and cfg.octave_search):
        song, auto_shift, covers = alignment.octave_search(
            song, tips, lambda octaves: _load(ctx, cfg, octaves))
        if auto_shift:
            warnings.append(f"the MIDI matches the fingertips {auto_shift:+d} octave(s) away; "
                            f"transposed it (set `transpose = {auto_shift}` to make it explicit)")
    report: dict[str, Any] = {"transposition_semitones": song.transpose_semitones,
                              "octave_fixed_notes": song.octave_fixed,
                              "octave_shift_auto": auto_shift, "octave_search_cover": covers}
    off = _offset(ctx, cfg, song, audio, tips, warnings)
    song, offset, method = off.song, off.offset_s, off.method
    if off.disagreement_s is not None:
        report["disagreement_s"] = off.disagreement_s
    for w in warnings:
        ctx.log(f"align: {song_rec.id}: {w}")
    span = None if song_rec.midi_only else _video_span(ctx, tips, audio)
    start, episode = _window(ctx, cfg, song, offset, method, span)
    if span is not None:  # a far longer MIDI (another piece) would align "ok", mostly unexplained
        report["midi_in_video"] = checks.midi_in_video(
            song_rec.id, song.n_notes, episode.n_notes, song.duration - song.first_onset,
            span[1] - span[0])
    write_midi(episode, None, wd.aligned_midi)
    ep = load_midi(wd.aligned_midi)  # exactly what RoboPianist will read back
    goal = current_goal(ep, _DT_S)
    n_steps = len(goal)
    vf = alignment.video_fingering(ep, tips, start + offset)
    pl = plan(ep, _DT_S, fingers=vf.finger)
    fingers = pl.finger
    tip_targets, source = alignment.fingertip_targets(pl.fingertips, tips, start + offset,
                                                      n_steps, _DT_S)
    src_n = np.where(vf.from_video, SOURCE_VIDEO, SOURCE_PLANNER).astype(np.int64)
    write_table(wd.notes, {
        "pitch": ep.pitch, "onset_s": ep.onset_s, "offset_s": ep.offset_s,
        "velocity": ep.velocity, "hand": fingers // FINGERS_PER_HAND, "finger": fingers,
        "confidence": vf.confidence, "explained": vf.explained, "source": src_n,
    }, meta={"offset_s": offset, "episode_start_midi_s": start, "method": method})
    write_table(wd.trajectory, {
        "frame_index": np.arange(n_steps, dtype=np.int64),
        "timestamp": np.arange(n_steps, dtype=np.float64) * _DT_S,
        "goal": goal,
        "fingertips": tip_targets.astype(np.float32),
        "fingering": pl.fingering.astype(np.float32),
        "key_of_finger": pl.key_of_finger,
        "source": source,
    }, meta={"offset_s": offset, "episode_start_midi_s": start, "dt": _DT_S,
             "drift_per_s": off.drift_per_s, "method": method})
    report.update({
        "offset_s": offset, "method": method, "confidence": off.confidence,
        "notes_explained": float(vf.explained.mean()) if ep.n_notes else 0.0,
        "audio": off.estimates["audio"], "visual": off.estimates["visual"],
        "drift_per_s": off.drift_per_s, "drift_windows": off.drift_windows,
        "episode_start_midi_s": start, "duration_s": n_steps * _DT_S, "steps": n_steps,
        "notes": int(ep.n_notes), "notes_in_midi": int(song.n_notes),
        "fingertips_from_video": float((source != SOURCE_PLANNER).mean()),
        "notes_fingered_from_video": float(vf.from_video.mean()) if ep.n_notes else 0.0,
        "mean_note_confidence": float(vf.confidence.mean()) if ep.n_notes else 0.0,
        "planner_cost": pl.cost, "warnings": warnings,
        "lead_in_s": _lead_in(ctx, cfg),
        "notes_out_of_reach": int(pl.out_of_reach.sum()) if pl.out_of_reach is not None else 0,
        "thumb_notes": int(is_thumb(fingers).sum()),
    })
    return report


STAGE = StageSpec(name="align", run=run, inputs=_inputs, outputs=_outputs, params=_params,
                  version=VERSION, code=("pandora_data.music.alignment",
                                         "pandora_data.music.fingering",
                                         "pandora_data.music.onsets",
                                         "pandora_data.music.planner",
                                         "pandora_data.music.goals",
                                         "pandora_data.music.midi"))
