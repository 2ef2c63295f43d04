"""fetch: the song's video (yt-dlp for URLs, copy for paths), its MIDI, and the audio track as WAV.

The downloads, copies and the audio extraction are :mod:`pandora_data.sources`; options:
:class:`FetchConfig`.

Writes, through :class:`~pandora_data.workdir.SongDir`: ``source/video.<ext>`` (as downloaded),
``source/video.info.json`` (yt-dlp's info JSON, or a small stand-in for local files, both with a
``pandora`` entry saying what was chosen), ``source/song.mid`` and ``source/audio.wav`` (mono
float32, :data:`AUDIO_RATE_HZ`, sample 0 at video time 0; not written when the video has no audio).

Video URLs go through yt-dlp's Python API (YouTube, DASH manifests, plain HTTP(S) files alike) with
a format choice capped at ``fetch.max_height`` that needs no ffmpeg merge: the best single file
holding audio and video, else the best video-only file, else the smallest one. A socket timeout
(``fetch.timeout_s``) and bounded retries (``fetch.retries``) make a dead host fail in seconds with
one line. MIDI URLs are plain HTTP(S) GETs (httpx); ``robopianist:<path>`` names a MIDI file shipped
in the robopianist package (``robopianist/music/data/<path>``).

Skip-by-hash: a local source is an input file (hashed by content); a URL is a parameter, so
fetching the same URL again is a no-op while the outputs exist (``--force`` re-downloads).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from pandora_data.config import stage_config
from pandora_data.manifest import MUSIC21_SCHEME, is_url
from pandora_data.runner import StageContext, StageSpec
from pandora_data.sources import (
    AUDIO_RATE_HZ,
    _midi_input,
    fetch_midi,
    fetch_video,
)
from pandora_data.workdir import SongDir

VERSION = 1  # bump when the stage's output changes for the same inputs and options
DEFAULT_MAX_HEIGHT = 720
DEFAULT_TIMEOUT_S = 10.0
DEFAULT_RETRIES = 2


# -- the stage ----------------------------------------------------------------------------------

@stage_config("fetch")
class FetchConfig:
    """Options of the fetch stage (``fetch.<field>``)."""

    max_height: int = DEFAULT_MAX_HEIGHT
    """Video height cap of a download (px); a local copy keeps its size."""
    timeout_s: float = DEFAULT_TIMEOUT_S
    """Network timeout of one HTTP / yt-dlp attempt (s)."""
    retries: int = DEFAULT_RETRIES
    """Attempts after the first for a failed download."""

    def validate(self) -> None:
        if self.max_height <= 0:
            raise ValueError(f"--max-height {self.max_height} (fetch.max_height): give a "
                             "positive number of pixels, e.g. --max-height 720")
        if self.timeout_s <= 0 or self.retries < 0:
            raise ValueError("fetch.timeout_s must be > 0 (s) and fetch.retries >= 0")


def _opts(ctx: StageContext) -> tuple[int, float, int]:
    cfg = ctx.config(FetchConfig)
    return cfg.max_height, cfg.timeout_s, cfg.retries


def _inputs(ctx: StageContext) -> dict[str, Path | None]:
    s = ctx.song
    out: dict[str, Path | None] = {"midi": _midi_input(s.midi)}
    if s.video is not None:
        out["video"] = None if is_url(s.video) else Path(s.video)
    return out


def _params(ctx: StageContext) -> dict[str, Any]:
    s = ctx.song
    p: dict[str, Any] = {"midi_url": s.midi if s.midi and is_url(s.midi) else None}
    if s.midi is None:
        p["midi"] = None  # video-only: a song that gains a MIDI later fetches again
    elif s.midi.startswith(MUSIC21_SCHEME):
        from pandora_data.music import corpus

        p["music21"] = {"work": s.midi, "tempo_qpm": corpus.DEFAULT_TEMPO_QPM,
                        "fermata_hold_ql": corpus.FERMATA_HOLD_QL}
    if s.video is not None:
        p["video_url"] = s.video if is_url(s.video) else None
        p["max_height"] = _opts(ctx)[0] if is_url(s.video) else None  # a copy has no format choice
        p["audio_rate_hz"] = AUDIO_RATE_HZ
    return p


def _has_audio(wd: SongDir) -> bool:
    try:
        return bool(json.loads(wd.video_info.read_text())["pandora"]["has_audio"])
    except (OSError, ValueError, KeyError, TypeError):
        return True  # unknown: require it (the outputs are then incomplete anyway)


def _outputs(ctx: StageContext) -> list[Path]:
    wd = ctx.wd
    out = [wd.midi] if ctx.song.midi is not None else []
    if ctx.song.video is None:
        return out
    out += [wd.video() or wd.video_path("mp4"), wd.video_info]
    if _has_audio(wd):
        out.append(wd.audio)
    return out


def run(ctx: StageContext) -> dict[str, Any]:
    max_height, timeout_s, retries = _opts(ctx)
    song, wd = ctx.song, ctx.wd
    report: dict[str, Any] = {}
    # MIDI first: it is small, and a bad MIDI should fail before a long download.
    if song.midi is not None:
        report["midi"] = fetch_midi(song.midi, wd.midi, timeout_s, retries)
    else:
        report["midi"] = None
        if wd.midi.exists():
            wd.midi.unlink()  # a stale MIDI of an earlier manifest must not pass for this song's
        ctx.log("fetch: video-only song (no midi): track, calibrate, depth and view work; align "
                "and later stages need a MIDI")
    if song.video is None:
        report.update(video=None, has_audio=False, duration_s=None, audio=None)
        ctx.log("fetch: MIDI-only song, no video")
        return report
    v = fetch_video(song.video, wd, max_height, timeout_s, retries, ctx.log)
    report["audio"] = v.pop("audio")
    report["video"] = v
    report["has_audio"] = v["has_audio"]
    report["duration_s"] = v["duration_s"]
    if not v["has_audio"]:
        ctx.log("fetch: the video has no audio track; align will use the visual method only")
    ctx.log(f"fetch: {v['width']}x{v['height']} {v['ext']}, {v['duration_s']:.1f} s, "
            f"audio {'yes' if v['has_audio'] else 'no'}")
    return report


STAGE = StageSpec(name="fetch", run=run, inputs=_inputs, outputs=_outputs, params=_params,
                  version=VERSION, code=("pandora_data.sources",))
