"""Keyboard calibration of a whole video: frames sampled across it, tracked hands masked out, their
temporal median (hands move, keys do not), detection or a manual override on it
(:mod:`pandora_data.vision.keyboard`), and the least-occluded frame for the overlay.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from pandora_data import tables
from pandora_data.errors import StageError
from pandora_data.manifest import KeyboardOverride
from pandora_data.vision import frames as vframes
from pandora_data.vision import keyboard as kb

DEFAULT_SAMPLES = 24  # frames sampled across the video for the median
_HAND_MARGIN = 0.35  # hand mask grows by this fraction of the landmarks' bounding-box diagonal
# progress(description, total or None, advance), as the runner's StageContext.progress
ProgressFn = Callable[[str, int | None, int], None]


def sample_frames(video: Path, n: int, progress: ProgressFn | None = None
                  ) -> list[tuple[int, np.ndarray]]:
    """About ``n`` RGB frames spread evenly over the whole video: ``[(frame_index, rgb), ...]``.

    The stride comes from the header's duration and rate; if the header undercounts, the kept set
    is thinned (every other one) whenever it grows past ``2 n``, so memory stays bounded.
    """
    info = vframes.probe(video)
    est = info.duration * info.fps
    if est <= 0:
        est = vframes.count_frames(video)
    stride = max(1, int(est // n))
    factor = 1  # keep every factor-th strided frame
    kept: list[tuple[int, np.ndarray]] = []
    for idx, _, rgb in vframes.iter_frames(video, stride=stride):
        if (idx // stride) % factor:
            continue
        kept.append((idx, rgb))
        if len(kept) > 2 * n:
            kept = kept[::2]
            factor *= 2
        if progress is not None:
            progress("calibrate: sampling frames", n, 1)
    if not kept:
        raise StageError(f"{video}: decodes no frame")
    return kept


def hand_masks(hands_path: Path, indices: list[int], size: tuple[int, int]
               ) -> list[np.ndarray | None]:
    """Per sampled frame, a bool mask of pixels the tracked hands may cover (None: no hands row)."""
    cols, _ = tables.read_table(hands_path)
    fidx = np.asarray(cols["frame_index"], int)
    row_of = {int(f): i for i, f in enumerate(fidx)}
    w, h = size
    out: list[np.ndarray | None] = []
    for idx in indices:
        r = row_of.get(int(idx))
        if r is None:
            out.append(None)
            continue
        mask = np.zeros((h, w), np.uint8)
        for side in tables.HAND_SIDES:
            present = cols.get(f"{side}.present")
            lm = cols.get(f"{side}.landmarks_px")
            if present is None or lm is None or not bool(present[r]):
                continue
            pts = np.asarray(lm[r], float)
            if not np.isfinite(pts).all():
                continue
            hull = cv2.convexHull(np.round(pts).astype(np.int32))
            one = np.zeros((h, w), np.uint8)
            cv2.fillConvexPoly(one, hull, 1)
            # Landmarks are joint centres: grow the hull by the fingers' width and the forearm.
            diag = float(np.linalg.norm(pts.max(axis=0) - pts.min(axis=0)))
            k = max(3, int(_HAND_MARGIN * diag) | 1)
            mask |= cv2.dilate(one, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k)))
        out.append(mask.astype(bool))
    return out


def _keyboard_mask(cal: kb.KeyboardCalibration, shape: tuple[int, int]) -> np.ndarray:
    m = np.zeros(shape, np.uint8)
    for k in cal.keys:
        cv2.fillConvexPoly(m, np.round(k.polygon_px).astype(np.int32), 1)
    return m.astype(bool)


def _choose_frame(grays: list[np.ndarray], bg: np.ndarray, region: np.ndarray,
                  masks: list[np.ndarray | None] | None) -> int:
    """Position (in the sample list) of the frame whose keyboard looks most like the median."""
    scores = []
    for i, g in enumerate(grays):
        diff = float(np.mean(np.abs(g[region] - bg[region]))) if region.any() else 0.0
        covered = 0.0
        if masks is not None and masks[i] is not None:
            covered = float(masks[i][region].mean()) if region.any() else 0.0
        scores.append((covered, diff))
    return int(min(range(len(scores)), key=lambda i: scores[i]))


def calibrate_video(video: Path, midi_pitches: list[int] | None, hands: Path | None,
                    samples: int = DEFAULT_SAMPLES, override: KeyboardOverride | None = None,
                    min_confidence: float = kb.DEFAULT_MIN_CONFIDENCE,
                    progress: ProgressFn | None = None
                    ) -> tuple[kb.KeyboardCalibration, int, np.ndarray, dict[str, Any]]:
    """Calibrates one video.

    Args:
        video: the video file.
        midi_pitches: the song's note pitches (octave choice), or None.
        hands: hands.parquet to mask tracked hands out of the median, or None.
        samples: frames to sample across the video.
        override: the manifest's keyboard override, or None for detection.
        min_confidence: detections below this fail.

    Returns:
        ``(calibration, frame_index, overlay_bgr, extra_report)``.

    Raises:
        StageError: unreadable video, bad override, or no plausible keyboard.
    """
    frames = sample_frames(video, samples, progress)
    indices = [i for i, _ in frames]
    grays = [kb.to_gray(rgb) for _, rgb in frames]
    h, w = grays[0].shape
    masks = hand_masks(hands, indices, (w, h)) if hands is not None else None
    bg = kb.background(grays, masks)
    if override is not None:
        cal = kb.from_corners(bg, override.corners, override.lowest_pitch)
    else:
        try:
            cal = kb.detect(bg, midi_pitches, min_confidence=min_confidence)
        except kb.KeyboardNotFound as e:
            e.background = bg  # for the user to read override corners off
            raise
    pos = _choose_frame(grays, bg, _keyboard_mask(cal, (h, w)), masks)
    frame_bgr = cv2.cvtColor(frames[pos][1], cv2.COLOR_RGB2BGR)
    extra = {"frames_used": len(frames), "hands_masked": masks is not None
             and any(m is not None for m in masks)}
    return cal, indices[pos], kb.draw_overlay(frame_bgr, cal), extra
