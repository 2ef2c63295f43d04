"""depth stage: lift the tracked fingertips to 3D in the piano frame (fingertips.parquet).

Inputs are hands.parquet (track) and keyboard.json (calibrate); with ``depth.backend`` a depth
net's maps of the video too (:mod:`pandora_data.vision.depth`). The algorithm is
:mod:`pandora_data.vision.lifting`: x, y from the keyboard homography with parallax correction
(:mod:`pandora_data.vision.camera`), z fused from the depth maps calibrated on the keyboard
(:mod:`pandora_data.vision.depth_fit`), MediaPipe's hand shape and the key-top plane, then a
per-finger height calibration against the key tops. Options: :class:`DepthConfig`.

Report keys: ``backend``, ``stride``, ``frames``, ``valid_fraction`` (share of the 10 x frames
fingertip slots that are valid), ``valid_per_finger`` (10 counts), ``plane_fit_residual_m`` (median
per-frame RMS height residual of the keyboard fit, None for the plane backend), ``plane_fit``
(details), ``camera`` (what was recovered from the homography), ``height_above_keys_m``
(p5/p50/p95 of the final heights above the white key tops), ``height_above_keys_raw_m`` (the
same before the height calibration), ``height_shift_m`` (10 shifts added to each finger's z, m),
``height_shift_source`` (10 of "finger" | "hand" | "none"), ``height_calibration`` (details).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from pandora_data import tables
from pandora_data.config import stage_config
from pandora_data.errors import StageError
from pandora_data.runner import StageContext, StageSpec
from pandora_data.vision import depth as depth_backends
from pandora_data.vision.lifting import (
    CALIB_MIN_FRAMES,
    CALIB_PERCENTILE,
    CALIB_TARGET_M,
    CONTACT_FRACTION,
    PAD_FRACTION,
    depth_heights,
    lift_song,
)

VERSION = 1  # bump when the stage's output changes for the same inputs and options
_MIN_FIT_SHARE_WARN = 0.5  # warn when fewer depth frames than this share calibrate


@stage_config("depth")
class DepthConfig:
    """Options of the depth stage (``depth.<field>``)."""

    backend: str = "auto"
    """"plane" (no net), "depth-anything", or "auto" (depth-anything when weights are given)."""
    weights: Path | None = None
    """Depth Anything ``from_pretrained`` directory; None: ``$PANDORA_DEPTH_WEIGHTS``."""
    stride: int = 5
    """The depth net runs every this many frames (frames); corrections are interpolated."""
    batch: int = depth_backends.DEFAULT_BATCH
    """Frames per forward pass of the net."""
    device: str = "auto"
    """Torch device ("auto", "cpu", "cuda", "cuda:1")."""
    calibrate_heights: bool = True
    """Shift each finger's heights so its low percentile over the keys sits on the key tops."""

    def validate(self) -> None:
        if self.backend not in depth_backends.BACKENDS:
            raise ValueError(f"depth.backend={self.backend!r} is unknown; use one of "
                             f"{', '.join(depth_backends.BACKENDS)}")
        if self.stride < 1:
            raise ValueError(f"depth.stride must be >= 1, got {self.stride}")
        if self.batch < 1:
            raise ValueError(f"depth.batch must be >= 1, got {self.batch}")


def _read_keyboard(path: Path) -> dict[str, Any]:
    try:
        kb = json.loads(Path(path).read_text())
        H = np.asarray(kb["homography"], dtype=float)
        if H.shape != (3, 3) or not np.isfinite(H).all():
            raise ValueError("homography is not a finite 3x3 matrix")
        np.linalg.inv(H)
    except (OSError, ValueError, KeyError, TypeError, np.linalg.LinAlgError) as e:
        raise StageError(f"{path}: not a usable keyboard calibration ({e}); re-run calibrate "
                         "(pandora-data calibrate --only --force)") from None
    return kb


def _read_hands(path: Path) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    try:
        cols, meta = tables.read_table(path)
    except (OSError, ValueError) as e:
        raise StageError(f"{path}: unreadable hands table ({e}); re-run track") from None
    need = ["frame_index", "timestamp"] + [f"{s}.{c}" for s in tables.HAND_SIDES
                                           for c in ("present", "landmarks_px", "landmarks_z",
                                                     "world")]
    missing = [c for c in need if c not in cols]
    if missing:
        raise StageError(f"{path}: hands table lacks column {missing[0]!r}; re-run track")
    if len(cols["frame_index"]) == 0:
        raise StageError(f"{path}: hands table has no frames; the video decoded no frame")
    return cols, meta


def _image_size(kb: dict[str, Any], meta: dict[str, Any]) -> tuple[int, int]:
    size = kb.get("image_size") or [meta.get("width"), meta.get("height")]
    if not size or None in size:
        raise StageError("keyboard.json has no image_size and hands.parquet no width/height")
    return int(size[0]), int(size[1])

def _resolved(ctx: StageContext) -> tuple[DepthConfig, depth_backends.DepthAnythingBackend | None]:
    cfg = ctx.config(DepthConfig)
    return cfg, depth_backends.resolve(cfg.backend, cfg.weights, cfg.device, cfg.batch)


def run(ctx: StageContext) -> dict[str, Any]:
    """Writes fingertips.parquet; returns the report body (see the module docstring)."""
    o, backend = _resolved(ctx)
    hands, hmeta = _read_hands(ctx.wd.hands)
    kb = _read_keyboard(ctx.wd.keyboard)
    size = _image_size(kb, hmeta)
    fits = None
    fit_fig: dict[str, Any] = {"plane_fit_residual_m": None, "plane_fit": None}
    name = "plane"
    if backend is not None:
        video = ctx.wd.video()
        if video is None:
            raise StageError(f"song {ctx.song.id!r}: the depth-anything backend needs the video; "
                             "run fetch first")
        ctx.log(f"depth: {backend.name} on {backend.device}, every {o.stride} frames")
        backend.load()
        fits, fit_fig = depth_heights(backend, video, hands, kb, size, o.stride, ctx.progress)
        pf = fit_fig["plane_fit"]
        if pf["frames_run"] and pf["frames_fit"] < _MIN_FIT_SHARE_WARN * pf["frames_run"]:
            ctx.log(f"depth: the keyboard fit failed on {pf['frames_failed']} of "
                    f"{pf['frames_run']} depth frames; z there comes from MediaPipe + the plane")
        name = backend.name
    pts, valid, figures = lift_song(hands, kb, size, fits, o.stride,
                                    calibrate=o.calibrate_heights)
    n = len(hands["frame_index"])
    per_finger = valid.sum(axis=0)
    report = {
        "backend": name,
        "stride": o.stride if backend is not None else None,
        "frames": int(n),
        "valid_fraction": round(float(valid.mean()), 4),
        "valid_per_finger": [int(c) for c in per_finger],
        **fit_fig,
        **figures,
        "pad_fraction": PAD_FRACTION,
        "contact_fraction": CONTACT_FRACTION,
    }
    meta = {"backend": name, "stride": report["stride"], "width": size[0], "height": size[1],
            "fps": hmeta.get("fps"), "plane_fit_residual_m": fit_fig["plane_fit_residual_m"],
            "plane_fit": fit_fig["plane_fit"], "camera": figures["camera"],
            "pad_fraction": PAD_FRACTION, "height_shift_m": figures["height_shift_m"],
            "height_shift_source": figures["height_shift_source"],
            "height_calibration": figures["height_calibration"]}
    tables.write_table(ctx.wd.fingertips, {
        "frame_index": np.asarray(hands["frame_index"], dtype=np.int64),
        "timestamp": np.asarray(hands["timestamp"], dtype=np.float64),
        "fingertips": pts,
        "valid": valid,
    }, meta=meta)
    return report


def _inputs(ctx: StageContext) -> dict[str, Path | None]:
    _, backend = _resolved(ctx)
    ins: dict[str, Path | None] = {"hands": ctx.wd.hands, "keyboard": ctx.wd.keyboard}
    if backend is not None:
        ins["video"] = ctx.wd.video()
        cfg = backend.weights / "config.json"
        ins["weights_config"] = cfg
    return ins


def _params(ctx: StageContext) -> dict[str, Any]:
    o, backend = _resolved(ctx)
    return {"backend": backend.name if backend is not None else "plane",
            "weights": str(backend.weights) if backend is not None else None,
            "stride": o.stride if backend is not None else None,
            "pad_fraction": PAD_FRACTION, "contact_fraction": CONTACT_FRACTION,
            "calibrate_heights": o.calibrate_heights,
            "calibration": [CALIB_PERCENTILE, CALIB_TARGET_M, CALIB_MIN_FRAMES]}


STAGE = StageSpec(
    name="depth",
    run=run,
    inputs=_inputs,
    outputs=lambda ctx: [ctx.wd.fingertips],
    params=_params,
    applies=lambda song: not song.midi_only,
    version=VERSION,
    code=("pandora_data.vision.lifting", "pandora_data.vision.camera",
          "pandora_data.vision.depth_fit", "pandora_data.vision.depth"),
)
