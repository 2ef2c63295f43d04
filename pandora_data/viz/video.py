"""The video panel: the source video as a Rerun video asset, every frame's hand landmarks, and the
calibrated key outlines coloured by key state.

Rerun plays MP4 with AV1 or H.264 (its native viewer decodes AV1 itself but needs an ``ffmpeg``
executable for H.264; the web viewer uses the browser's decoders). A fetched MP4 in one of those
codecs is referenced as it is; any other video (WMV, WebM, MPEG-4 part 2, ...) is transcoded once
with PyAV into the work dir's ``scratch/view/video.mp4`` (AV1 with SVT-AV1 when PyAV's FFmpeg has
it, else H.264), one output frame per decoded frame, keyed to the source's content hash so a
re-fetched video is transcoded again. Frames are matched by index, not by time: frame i of
hands.parquet is the i-th frame of the asset.
"""

from __future__ import annotations

import json
from fractions import Fraction
from pathlib import Path
from typing import Any

import numpy as np

from pandora_data import piano
from pandora_data.errors import PandoraError
from pandora_data.viz import style
from pandora_data.viz.timeline import Clock
from pandora_data.viz.tracks import Hands
from pandora_data.workdir import SongDir, atomic_path, file_hash, write_json

VIDEO = "video"  # the 2D panel's root: the asset, landmarks and key outlines live under it
ASSET = "video/source"
_PLAYABLE = {"av1", "h264"}  # codecs Rerun decodes, native and web
_PLAYABLE_CONTAINERS = {".mp4", ".m4v", ".mov"}
# Encoders to try, best first: AV1 plays in the native viewer without ffmpeg.
_ENCODERS = (
    ("libsvtav1", {"preset": "10", "crf": "35"}),
    ("libx264", {"preset": "veryfast", "crf": "26", "bf": "0"}),
    ("libopenh264", {}),
)
_GOP_S = 2.0  # a keyframe every 2 s: scrubbing decodes at most this much video
_TIME_BASE = Fraction(1, 1000)  # ms, as WMV/ASF time stamps
_SCRATCH = "view"
HAND_CHAINS = ((0, 1, 2, 3, 4), (0, 5, 6, 7, 8), (9, 10, 11, 12), (13, 14, 15, 16),
               (0, 17, 18, 19, 20), (5, 9, 13, 17))  # MediaPipe skeleton as polylines
_LANDMARK_RADIUS_PX = 2.0
_BONE_RADIUS_PX = 0.75
_OUTLINE_RADIUS_PX = 0.6
_HAND_LABEL_LANDMARK = 0  # the wrist carries the hand's name


def playable_video(wd: SongDir, log=print) -> Path | None:
    """An MP4 of the song's video that Rerun can play: the source itself or a cached transcode.

    Raises:
        PandoraError: the video cannot be decoded, or PyAV has no AV1/H.264 encoder.
    """
    import av

    src = wd.video()
    if src is None:
        return None
    if src.suffix.lower() in _PLAYABLE_CONTAINERS and _codec(src) in _PLAYABLE:
        return src
    out_dir = wd.scratch(_SCRATCH)
    out, stamp = out_dir / "video.mp4", out_dir / "video.json"
    key = {"source": src.name, "hash": file_hash(src)}
    if out.exists() and stamp.exists() and json.loads(stamp.read_text()).get("source") == key:
        return out
    name, opts = _encoder(av)
    log(f"view: transcoding {src.name} to {name} for the viewer (once; cached in {out})")
    try:
        _transcode(src, out, name, opts)
    except av.error.FFmpegError as e:
        raise PandoraError(f"view: cannot transcode {src} ({e}); re-fetch the video") from None
    write_json(stamp, {"source": key, "encoder": name})
    return out


def _codec(path: Path) -> str:
    import av

    try:
        with av.open(str(path)) as c:
            return c.streams.video[0].codec_context.name if c.streams.video else ""
    except av.error.FFmpegError:
        return ""


def _encoder(av: Any) -> tuple[str, dict[str, str]]:
    for name, opts in _ENCODERS:
        try:
            av.codec.Codec(name, "w")
            return name, opts
        except (av.error.FFmpegError, ValueError):
            continue
    raise PandoraError("view: PyAV's FFmpeg has no AV1 or H.264 encoder (libsvtav1, libx264, "
                       "libopenh264); install the `av` wheel from PyPI, which bundles them")


def _transcode(src: Path, dest: Path, encoder: str, opts: dict[str, str]) -> None:
    import av

    from pandora_data.vision.frames import iter_frames, probe

    info = probe(src)
    # 4:2:0 needs even sizes; a one-pixel scale keeps pixel coordinates within a pixel.
    w, h = info.width - info.width % 2, info.height - info.height % 2
    rate = Fraction(info.fps).limit_denominator(1001)
    with atomic_path(dest) as tmp, av.open(str(tmp), "w") as out:
        s = out.add_stream(encoder, rate=rate)
        s.width, s.height, s.pix_fmt = w, h, "yuv420p"
        s.time_base = _TIME_BASE
        s.codec_context.options = {**opts, "g": str(max(1, round(_GOP_S * float(rate))))}
        for _, t, rgb in iter_frames(src):
            frame = av.VideoFrame.from_ndarray(rgb, format="rgb24")
            frame = frame.reformat(width=w, height=h, format="yuv420p")
            frame.pts, frame.time_base = round(t / _TIME_BASE), _TIME_BASE
            for p in s.encode(frame):
                out.mux(p)
        for p in s.encode():
            out.mux(p)


def log_video(rec: Any, clock: Clock, video: Path, hands: Hands | None,
              max_frames: int | None) -> dict[str, int]:
    """The asset (static) and one frame reference per decoded frame."""
    import rerun as rr

    asset = rr.AssetVideo(path=video)
    rec.log(ASSET, asset, static=True)
    ts_ns = asset.read_frame_timestamps_nanos()
    n = len(ts_ns)
    if hands is not None:  # the frames the rest of the pipeline saw
        frames, times = hands.frame_index, hands.timestamp
        keep = frames < n
        frames, times = frames[keep], times[keep]
    else:
        frames, times = np.arange(n), ts_ns / 1e9
    if max_frames is not None:
        keep = frames < max_frames
        frames, times = frames[keep], times[keep]
    if len(frames):
        rec.send_columns(ASSET, indexes=clock.at_frames(frames, times),
                         columns=rr.VideoFrameReference.columns_nanos(ts_ns[frames]))
    return {"video_frames": int(len(frames)), "video_bytes": int(video.stat().st_size)}


def log_landmarks(rec: Any, clock: Clock, hands: Hands, max_frames: int | None
                  ) -> dict[str, int]:
    """Every frame's 21 landmarks and skeleton per hand; an absent hand has an empty row."""
    import rerun as rr

    keep = np.ones(len(hands.frame_index), bool) if max_frames is None else (
        hands.frame_index < max_frames)
    frames, times = hands.frame_index[keep], hands.timestamp[keep]
    index = clock.at_frames(frames, times)
    counts = {}
    for side in style.SIDES:
        px = hands.landmarks_px[side][keep]
        ok = hands.present[side][keep] & np.isfinite(px).all(axis=(1, 2))
        base = f"{VIDEO}/hands/{side}"
        labels = [""] * 21
        labels[_HAND_LABEL_LANDMARK] = side
        rec.log(f"{base}/points", rr.Points2D.from_fields(
            colors=style.SIDE_COLORS[side], radii=_LANDMARK_RADIUS_PX, labels=labels,
            show_labels=False), static=True)
        rec.log(f"{base}/bones", rr.LineStrips2D.from_fields(
            colors=style.SIDE_COLORS[side], radii=_BONE_RADIUS_PX, labels=[side],
            show_labels=True), static=True)
        n_pts = np.where(ok, 21, 0)
        rec.send_columns(f"{base}/points", indexes=index,
                         columns=rr.Points2D.columns(positions=px[ok].reshape(-1, 2))
                         .partition(n_pts))
        strips = [px[i][list(c)] for i in np.nonzero(ok)[0] for c in HAND_CHAINS]
        rec.send_columns(f"{base}/bones", indexes=index,
                         columns=rr.LineStrips2D.columns(strips=strips)
                         .partition(np.where(ok, len(HAND_CHAINS), 0)))
        counts[f"{side}_hand_frames"] = int(ok.sum())
    counts["landmark_frames"] = int(len(frames))
    return counts


def log_key_outlines(rec: Any, clock: Clock, wd: SongDir, key_colors: np.ndarray | None
                     ) -> int:
    """keyboard.json's key polygons over the video, coloured per step by key state.

    Args:
        key_colors: (T, 88, 3) per-step key colours (style.key_colors), None for static outlines.
    """
    import rerun as rr

    if not wd.keyboard.exists():
        return 0
    kb = json.loads(wd.keyboard.read_text())
    strips, keys = [], []
    for k in kb.get("keys", []):
        poly = np.asarray(k["polygon_px"], dtype=np.float32)
        if poly.ndim != 2 or len(poly) < 3 or not piano.LOWEST_PITCH <= k["pitch"] <= \
                piano.HIGHEST_PITCH:
            continue
        strips.append(np.vstack([poly, poly[:1]]))  # closed outline
        keys.append(piano.pitch_to_key(int(k["pitch"])))
    if not strips:
        return 0
    path = f"{VIDEO}/keys"
    names = style.key_names()
    rec.log(path, rr.LineStrips2D(strips, labels=[names[k] for k in keys], show_labels=False,
                                  radii=_OUTLINE_RADIUS_PX), static=True)
    idle = style.idle_key_colors()[keys]
    if key_colors is None:
        rec.log(path, rr.LineStrips2D.from_fields(colors=idle), static=True)
        return len(strips)
    # Outline colours are temporal (a static one would shadow them): the rest colours from the
    # recording's start, then the key states of each step.
    rows = key_colors[:, keys]
    index = clock.at_steps(np.arange(len(rows)))
    if clock.start_precedes_steps():
        rec.send_columns(path, indexes=clock.start(),
                         columns=rr.LineStrips2D.columns(colors=idle).partition([len(keys)]))
    rec.send_columns(path, indexes=index, columns=rr.LineStrips2D.columns(
        colors=rows.reshape(-1, 3)).partition(np.full(len(rows), len(keys))))
    return len(strips)
