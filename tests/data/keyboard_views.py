"""Known keyboard views for the keyboard-detection and calibrate-stage tests."""

from __future__ import annotations

import cv2
import numpy as np

from pandora_data.vision import keyboard as kb

# The keys of keyboard.json (pandora_data/tables.py documents them).
DOCUMENTED_KEYS = {"homography", "image_size", "frame_index", "method", "pitch_range", "keys",
                   "residual_px", "confidence", "player_side"}


def view(lo: int, hi: int, corners: list[tuple[float, float]]) -> np.ndarray:
    """piano -> image homography putting keys lo..hi's outline (front-left, front-right,
    back-right, back-left from the player's view) on the given image corners."""
    m = kb._model()
    y0 = kb._key_y(lo) - 0.5 * m.pitch_m
    y1 = kb._key_y(hi) + 0.5 * m.pitch_m
    src = np.array([[m.white_front, y0], [m.white_front, y1], [m.back, y1], [m.back, y0]])
    return cv2.getPerspectiveTransform(src.astype(np.float32),
                                       np.array(corners, np.float32)).astype(float)
