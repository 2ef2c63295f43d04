"""track: 2D/3D hand landmarks per decoded frame with MediaPipe Tasks HandLandmarker (VIDEO mode).

Detection (:mod:`pandora_data.vision.landmarker`) runs on the decoded frames, in ``track.jobs``
processes; the player's left/right hand is decided by geometry and motion, short gaps are filled,
and the tracks are optionally One-Euro smoothed (:mod:`pandora_data.vision.hands`). Output:
``hands.parquet`` with the columns documented in :mod:`pandora_data.tables` (absent hands hold NaN
landmarks). Options: :class:`TrackConfig`.

Report (public keys): ``frames`` (decoded frames), ``frames_with_hands`` ("0"/"1"/"2" -> frames
with that many hands detected), ``fps`` (frames processed per second over the whole stage); also
``frames_with_hands_present`` (after gap filling), ``model``, ``gaps`` per side, ``assignment``
(tracklets, duplicates dropped, ...), ``smoothing`` (One-Euro parameters or None), ``detect_fps``.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from pandora_data.config import config_params, stage_config
from pandora_data.errors import StageError
from pandora_data.runner import StageContext, StageSpec
from pandora_data.tables import HAND_SIDES, write_table
from pandora_data.vision import frames as vframes
from pandora_data.vision import hands as vhands
from pandora_data.vision import models as vmodels
from pandora_data.vision.landmarker import (
    DEFAULT_MIN_CONFIDENCE,
    NUM_HANDS,
    RawDetections,
    detect_parallel,
    detect_segment,
)
from pandora_data.vision.tracks import TrackResult, label_tracks

VERSION = 1  # bump when the stage's output changes for the same inputs and options


@stage_config("track")
class TrackConfig:
    """Options of the track stage (``track.<field>``)."""

    model: Path | None = None
    """HandLandmarker ``.task`` file; None: the provisioned model (``pandora-data models``)."""
    jobs: int = 1
    """Processes detecting contiguous segments of one video (each segment start resets
    MediaPipe's tracking, so the output depends on it)."""
    max_gap_frames: int = 5
    """Longest run of missing frames (frames) filled by linear interpolation."""
    smooth: bool = True
    """One-Euro smoothing of the landmark tracks."""
    min_cutoff: float = vhands.DEFAULT_MIN_CUTOFF_HZ
    """One-Euro minimum cutoff frequency (Hz)."""
    beta: float = vhands.DEFAULT_BETA
    """One-Euro speed coefficient (Hz per px/s of landmark image speed)."""
    palm_facing_camera: bool = False
    """False: the camera sees the backs of the hands (a piano); True flips the chirality rule."""
    min_confidence: float = DEFAULT_MIN_CONFIDENCE
    """MediaPipe detection, presence and tracking confidence thresholds (0..1)."""

    def validate(self) -> None:
        if self.jobs < 1:
            raise ValueError(f"track.jobs must be >= 1, got {self.jobs}")
        if self.max_gap_frames < 0:
            raise ValueError(f"track.max_gap_frames must be >= 0, got {self.max_gap_frames}")
        if not 0.0 <= self.min_confidence <= 1.0:
            raise ValueError(f"track.min_confidence must be in 0..1, got {self.min_confidence}")
        if self.min_cutoff <= 0 or self.beta < 0:
            raise ValueError("track.min_cutoff must be > 0 (Hz) and track.beta >= 0")



def hands_columns(raw: RawDetections, res: TrackResult) -> dict[str, np.ndarray]:
    """The hands.parquet columns (see :mod:`pandora_data.tables`)."""
    cols: dict[str, np.ndarray] = {"frame_index": raw.frame_index, "timestamp": raw.timestamp}
    for s in HAND_SIDES:
        a = res.sides[s]
        cols[f"{s}.present"] = a.present
        cols[f"{s}.filled"] = a.filled
        cols[f"{s}.score"] = a.score.astype(np.float32)
        cols[f"{s}.landmarks_px"] = a.px.astype(np.float32)
        cols[f"{s}.landmarks_z"] = a.z.astype(np.float32)
        cols[f"{s}.world"] = a.world.astype(np.float32)
    return cols


def _smoothing(cfg: TrackConfig) -> vhands.OneEuroParams | None:
    if not cfg.smooth:
        return None
    return vhands.OneEuroParams(min_cutoff=cfg.min_cutoff, beta=cfg.beta)


def _model(ctx: StageContext, log: Callable[[str], None]) -> vmodels.ModelInfo:
    return vmodels.provision(task=ctx.config(TrackConfig).model, log=log)


def _video(ctx: StageContext) -> Path:
    v = ctx.wd.video()
    # A path that does not exist makes the runner say "run the earlier stages first".
    return v if v is not None else ctx.wd.video_path("mp4")


def _inputs(ctx: StageContext) -> dict[str, Path | None]:
    return {"video": _video(ctx), "model": _model(ctx, lambda _m: None).path}


def _params(ctx: StageContext) -> dict[str, Any]:
    p = config_params(ctx.config(TrackConfig))
    del p["model"]  # an input, hashed by content
    return {**p, "num_hands": NUM_HANDS}


def run(ctx: StageContext) -> dict[str, Any]:
    t_start = time.perf_counter()
    video = _video(ctx)
    info = vframes.probe(video)
    model = _model(ctx, ctx.log)
    cfg = ctx.config(TrackConfig)
    jobs = cfg.jobs
    estimate = int(round(info.duration * info.fps)) or None

    def progress(k: int) -> None:
        ctx.progress("frames", None, k)

    ctx.progress("frames", estimate, 0)
    if jobs == 1:
        raw = detect_segment(video, model.path, min_confidence=cfg.min_confidence,
                             progress=progress)
    else:
        n = vframes.count_frames(video)
        ctx.progress("frames", n, 0)
        raw = detect_parallel(video, model.path, jobs, cfg.min_confidence, progress, n)
    t_detect = time.perf_counter() - t_start
    n = len(raw.frame_index)
    if n == 0 or int(raw.count.sum()) == 0:
        raise StageError(f"{video}: no hands found in any of {n} decoded frames; track needs a "
                         "video where the pianist's hands are visible")
    smoothing = _smoothing(cfg)
    res = label_tracks(raw, cfg.max_gap_frames, smoothing, cfg.palm_facing_camera)
    span = float(raw.timestamp[-1] - raw.timestamp[0]) if n > 1 else 0.0
    fps_video = (n - 1) / span if span > 0 else info.fps
    meta = {"width": raw.width, "height": raw.height, "fps": fps_video, "model": model.report(),
            "smoothing": smoothing.as_dict() if smoothing else None,
            "absent": "NaN landmarks, score 0"}
    write_table(ctx.wd.hands, hands_columns(raw, res), meta=meta)
    total_s = time.perf_counter() - t_start
    share2 = res.frames_with_hands["2"] / n
    ctx.log(f"track: {n} frames, two hands detected in {share2:.1%}, {n / total_s:.1f} frames/s")
    return {
        "frames": n,
        "frames_with_hands": res.frames_with_hands,
        "frames_with_hands_present": res.frames_with_hands_present,
        "fps": round(n / total_s, 2),
        "detect_fps": round(n / raw.detect_s, 2) if raw.detect_s > 0 else None,
        "detect_wall_s": round(t_detect, 3),
        "jobs": jobs,
        "video": {**info.as_dict(), "path": str(video), "fps_decoded": fps_video},
        "model": model.report(),
        "gaps": res.gaps,
        "max_gap_frames": cfg.max_gap_frames,
        "assignment": res.assignment,
        "handedness": ("chirality, back of hand towards camera" if not cfg.palm_facing_camera
                       else "chirality, palm towards camera") + ", per nearest-centroid tracklet",
        "smoothing": smoothing.as_dict() if smoothing else None,
    }


STAGE = StageSpec(
    name="track",
    run=run,
    inputs=_inputs,
    outputs=lambda ctx: [ctx.wd.hands],
    params=_params,
    applies=lambda song: not song.midi_only,
    version=VERSION,
    code=("pandora_data.vision.landmarker", "pandora_data.vision.hands",
          "pandora_data.vision.tracks"),
)
