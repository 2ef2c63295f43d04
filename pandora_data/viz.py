"""Rerun logging of a song: whatever its work dir holds, on one timeline.

Entities (timelines ``video_time`` in seconds of the video, and ``frame``, the decoded frame index):

    video/frame                      subsampled video frames, JPEG-compressed (EncodedImage)
    video/keys                       key polygons of keyboard.json (LineStrips2D, static)
    video/hands/{left,right}/points  the 21 image landmarks (Points2D)
    video/hands/{left,right}/bones   the hand skeleton (LineStrips2D)
    piano/keys                       the 88 key boxes of RoboPianist's piano (Boxes3D, static)
    piano/fingertips                 the 10 lifted fingertips of fingertips.parquet (Points3D)
    piano/trajectories/finger_<i>    each finger's whole path (LineStrips3D, static)
    piano/targets                    trajectory.parquet fingertip targets (Points3D), at video time
                                     (episode time + episode start + offset) when the song has a
                                     video, else at episode time

A MIDI-only song logs the keyboard and, once align has run, its synthesized targets.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from pandora_data import piano, tables
from pandora_data.errors import PandoraError
from pandora_data.manifest import Song
from pandora_data.workdir import SongDir, atomic_path

APP_ID = "pandora"
TIMELINE = "video_time"
FRAME_TIMELINE = "frame"
_JPEG_QUALITY = 80  # frames are context for the tracks; 80 keeps .rrd files small
# MediaPipe hand skeleton as polylines: the five fingers from the wrist, and the palm's knuckles.
HAND_CHAINS = ((0, 1, 2, 3, 4), (0, 5, 6, 7, 8), (9, 10, 11, 12), (13, 14, 15, 16),
               (0, 17, 18, 19, 20), (5, 9, 13, 17))
# One colour per finger, thumb..little, the same hue for both hands (right brighter).
_FINGER_COLORS = np.array([[230, 25, 75], [245, 130, 48], [255, 225, 25], [60, 180, 75],
                           [0, 130, 200]], dtype=np.uint8)
FINGER_COLORS = np.concatenate([_FINGER_COLORS, (_FINGER_COLORS * 0.6).astype(np.uint8)])
_SIDE_COLORS = {"right": (255, 80, 80), "left": (80, 160, 255)}
_WHITE_KEY_RGB, _BLACK_KEY_RGB = (235, 235, 235), (30, 30, 30)
_KEY_OUTLINE_RGB = {False: (0, 255, 255), True: (255, 0, 255)}
_FINGERTIP_RADIUS_M = 0.006
_TRAJECTORY_RADIUS_M = 0.0015
_LANDMARK_RADIUS_PX = 2.0


def _rr() -> Any:
    import rerun as rr

    return rr


def _set_time(rec: Any, t: float, frame: int | None) -> None:
    rec.set_time(TIMELINE, duration=float(t))
    if frame is not None:
        rec.set_time(FRAME_TIMELINE, sequence=int(frame))


def _segments(points: np.ndarray, ok: np.ndarray) -> list[np.ndarray]:
    """Splits a (n, 3) path into runs where ``ok`` holds (a gap breaks the line)."""
    out, start = [], None
    for i, good in enumerate(list(ok) + [False]):
        if good and start is None:
            start = i
        elif not good and start is not None:
            if i - start >= 2:
                out.append(points[start:i])
            start = None
    return out


def _log_keyboard_3d(rec: Any) -> int:
    rr = _rr()
    geo = piano.geometry()
    colors = np.where(geo.is_black[:, None], _BLACK_KEY_RGB, _WHITE_KEY_RGB).astype(np.uint8)
    labels = [str(piano.key_to_pitch(k)) for k in range(piano.NUM_KEYS)]
    rec.log("piano/keys", rr.Boxes3D(centers=geo.center, half_sizes=geo.half_size, colors=colors,
                                     labels=labels, show_labels=False, fill_mode="solid"),
            static=True)
    return piano.NUM_KEYS


def _log_key_polygons(rec: Any, wd: SongDir) -> int:
    import json

    rr = _rr()
    if not wd.keyboard.exists():
        return 0
    kb = json.loads(wd.keyboard.read_text())
    strips, colors, labels = [], [], []
    for k in kb.get("keys", []):
        poly = np.asarray(k["polygon_px"], dtype=np.float32)
        if poly.ndim != 2 or len(poly) < 3:
            continue
        strips.append(np.vstack([poly, poly[:1]]))  # closed outline
        colors.append(_KEY_OUTLINE_RGB[bool(k.get("black"))])
        labels.append(str(k["pitch"]))
    if strips:
        rec.log("video/keys", rr.LineStrips2D(strips, colors=colors, labels=labels,
                                              show_labels=False, radii=0.5), static=True)
    return len(strips)


def log_song(song: Song, wd: SongDir, save: Path | None = None, spawn: bool = False,
             serve: bool = False, max_frames: int | None = None, frame_stride: int = 5
             ) -> dict[str, Any]:
    """Logs a song's work dir to Rerun.

    Args:
        song: the manifest record (names the recording).
        wd: its work dir.
        save: write an ``.rrd`` here (atomically: a temporary sibling renamed when complete).
        spawn: start a native viewer and stream to it.
        serve: host a gRPC server (and the web viewer) on this machine; the caller keeps the
            process alive while people look. The returned ``uri`` says where to connect.
        max_frames: only frames with index below this (None = all).
        frame_stride: log every N-th video frame and its 2D landmarks (3D data every frame).

    Returns:
        Counts of what was logged: ``images``, ``landmark_frames``, ``key_polygons``,
        ``keys_3d``, ``fingertip_frames``, ``trajectories``, ``target_steps``; when serving also
        ``uri`` (where viewers connect) and ``recording`` (the stream: the server lives as long
        as the caller holds it).

    Raises:
        PandoraError: no sink chosen, a bad stride, or nothing of the song in the work dir.
    """
    rr = _rr()
    if not (save or spawn or serve):
        raise PandoraError("view: choose where to show the song: --save OUT.rrd, --spawn or --serve")
    if frame_stride < 1:
        raise PandoraError(f"view: --frame-stride must be >= 1, got {frame_stride}")
    if not wd.root.is_dir():
        raise PandoraError(f"view: {wd.root} does not exist; run `pandora-data build` for song "
                           f"{song.id!r} first")
    rec = rr.RecordingStream(APP_ID, recording_id=f"{song.id}")
    counts: dict[str, Any] = {}
    if save is not None:
        with atomic_path(save) as tmp:
            sinks: list[Any] = [rr.FileSink(str(tmp))]
            sinks += _live_sinks(rec, spawn, serve, counts)
            rec.set_sinks(*sinks)
            counts.update(_log_all(rec, song, wd, max_frames, frame_stride))
            rec.flush()
            if not serve and not spawn:
                rec.disconnect()  # finalises the file (footer) before the rename
            else:
                rec.set_sinks(*sinks[1:])  # closes the file, keeps the live sinks
    else:
        rec.set_sinks(*_live_sinks(rec, spawn, serve, counts))
        counts.update(_log_all(rec, song, wd, max_frames, frame_stride))
        rec.flush()
    if serve:
        counts["recording"] = rec  # keeps the server alive as long as the caller holds it
    return counts


def _live_sinks(rec: Any, spawn: bool, serve: bool, counts: dict[str, Any]) -> list[Any]:
    rr = _rr()
    sinks: list[Any] = []
    if spawn:
        rr.spawn(connect=False, recording=rec)
        sinks.append(rr.GrpcSink())
    if serve:
        server = rr.GrpcServerSink(bind_ip="127.0.0.1")
        sinks.append(server)
        counts["uri"] = server.uri
        rr.serve_web_viewer(open_browser=False, connect_to=server.uri)
    return sinks


def _log_all(rec: Any, song: Song, wd: SongDir, max_frames: int | None, stride: int
             ) -> dict[str, int]:
    counts = {"keys_3d": _log_keyboard_3d(rec), "key_polygons": _log_key_polygons(rec, wd)}
    counts.update(_log_video_and_hands(rec, wd, max_frames, stride))
    counts.update(_log_fingertips(rec, wd, max_frames))
    targets = _log_targets(rec, song, wd, max_frames)
    counts["target_steps"] = targets["target_steps"]
    counts["trajectories"] += targets["trajectories"]
    return counts


def _log_video_and_hands(rec: Any, wd: SongDir, max_frames: int | None, stride: int
                         ) -> dict[str, int]:
    rr = _rr()
    n_img = n_lm = 0
    hands = tables.read_table(wd.hands)[0] if wd.hands.exists() else None
    row_of = ({int(f): i for i, f in enumerate(hands["frame_index"])} if hands is not None
              else {})
    video = wd.video()
    logged_lm: set[int] = set()

    def log_landmarks(row: int, t: float, frame: int) -> None:
        nonlocal n_lm
        _set_time(rec, t, frame)
        for side in tables.HAND_SIDES:
            path = f"video/hands/{side}"
            if not bool(hands[f"{side}.present"][row]):
                rec.log(path, rr.Clear(recursive=True))
                continue
            px = np.asarray(hands[f"{side}.landmarks_px"][row], dtype=np.float32)
            rec.log(f"{path}/points", rr.Points2D(px, colors=_SIDE_COLORS[side],
                                                  radii=_LANDMARK_RADIUS_PX))
            rec.log(f"{path}/bones", rr.LineStrips2D([px[list(c)] for c in HAND_CHAINS],
                                                     colors=_SIDE_COLORS[side], radii=0.75))
        logged_lm.add(row)
        n_lm += 1

    if video is not None:
        from pandora_data.vision.frames import iter_frames

        for frame, t, rgb in iter_frames(video, stride=stride, stop=max_frames):
            row = row_of.get(int(frame))
            # the hands table's timestamps are the ones every stage uses; the decoder's agree
            t_log = float(hands["timestamp"][row]) if row is not None else t
            _set_time(rec, t_log, frame)
            rec.log("video/frame", rr.Image(rgb, color_model="RGB").compress(
                jpeg_quality=_JPEG_QUALITY))
            n_img += 1
            if row is not None:
                log_landmarks(row, t_log, frame)
    elif hands is not None:  # the landmarks alone, when the video is gone
        for row in range(0, len(hands["frame_index"]), stride):
            frame = int(hands["frame_index"][row])
            if max_frames is None or frame < max_frames:
                log_landmarks(row, float(hands["timestamp"][row]), frame)
    return {"images": n_img, "landmark_frames": n_lm}


def _log_fingertips(rec: Any, wd: SongDir, max_frames: int | None) -> dict[str, int]:
    rr = _rr()
    if not wd.fingertips.exists():
        return {"fingertip_frames": 0, "trajectories": 0}
    cols, _ = tables.read_table(wd.fingertips)
    fi = np.asarray(cols["frame_index"])
    keep = np.ones(len(fi), dtype=bool) if max_frames is None else fi < max_frames
    pts, valid = cols["fingertips"][keep], cols["valid"][keep]
    frames, times = cols["frame_index"][keep], cols["timestamp"][keep]
    fingers = np.arange(10)
    for i in range(len(frames)):
        _set_time(rec, float(times[i]), int(frames[i]))
        ok = valid[i] & np.isfinite(pts[i]).all(axis=-1)
        rec.log("piano/fingertips", rr.Points3D(pts[i][ok], colors=FINGER_COLORS[ok],
                                                radii=_FINGERTIP_RADIUS_M,
                                                labels=[str(f) for f in fingers[ok]],
                                                show_labels=False))
    n_traj = 0
    for f in range(10):
        ok = valid[:, f] & np.isfinite(pts[:, f]).all(axis=-1)
        strips = _segments(pts[:, f], ok)
        if strips:
            rec.log(f"piano/trajectories/finger_{f}",
                    rr.LineStrips3D(strips, colors=FINGER_COLORS[f], radii=_TRAJECTORY_RADIUS_M),
                    static=True)
            n_traj += 1
    return {"fingertip_frames": int(len(frames)), "trajectories": n_traj}


def _log_targets(rec: Any, song: Song, wd: SongDir, max_frames: int | None) -> dict[str, int]:
    rr = _rr()
    if not wd.trajectory.exists():
        return {"target_steps": 0, "trajectories": 0}
    cols, meta = tables.read_table(wd.trajectory)
    if "fingertips" not in cols:
        return {"target_steps": 0, "trajectories": 0}
    shift = 0.0
    if not song.midi_only:  # episode time -> video time
        shift = float(meta.get("episode_start_midi_s", 0.0)) + float(meta.get("offset_s", 0.0))
    pts = cols["fingertips"]
    n = len(pts)
    if max_frames is not None and song.midi_only:
        n = min(n, max_frames)
    for i in range(n):
        _set_time(rec, float(cols["timestamp"][i]) + shift, None)
        ok = np.isfinite(pts[i]).all(axis=-1)
        rec.log("piano/targets", rr.Points3D(pts[i][ok], colors=FINGER_COLORS[ok],
                                             radii=_FINGERTIP_RADIUS_M * 0.6))
    n_traj = 0
    if song.midi_only:  # no video fingertips: the targets are the paths to show
        for f in range(10):
            ok = np.isfinite(pts[:n, f]).all(axis=-1)
            strips = _segments(pts[:n, f], ok)
            if strips:
                rec.log(f"piano/trajectories/finger_{f}",
                        rr.LineStrips3D(strips, colors=FINGER_COLORS[f],
                                        radii=_TRAJECTORY_RADIUS_M), static=True)
                n_traj += 1
    return {"target_steps": int(n), "trajectories": n_traj}
