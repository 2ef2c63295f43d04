"""Fingertips lifted to 3D in the piano frame: homography x, y, fused heights, height calibration.

For every frame and finger:

* **x, y** come from the keyboard homography applied to the fingertip's *contact* pixel, where
  the finger meets the key seen from above: a little beyond MediaPipe's tip landmark along the
  DIP->tip line (:data:`CONTACT_FRACTION`). When a camera can be recovered from the homography the
  point is slid along the pixel's viewing ray to its height (:mod:`pandora_data.vision.camera`).
* **z** is fused from up to three sources:

  1. a depth backend's relative depth map, calibrated per frame against the keyboard
     (:mod:`pandora_data.vision.depth_fit`); the net runs every ``stride`` frames and the depth
     correction is interpolated between them (:func:`depth_heights`);
  2. MediaPipe's hand shape: world landmarks (metric, camera-aligned) and the relative landmark
     depth (scaled to metres by the world landmarks' hand length) give each fingertip's height
     relative to the knuckles along the keyboard's normal; the knuckles are placed at a nominal
     height above the keys (:data:`KNUCKLE_HEIGHT_M`);
  3. the key-top plane: a fingertip cannot go below the white key top minus the key travel.

Sources 1 and 2 are combined by inverse-variance weighting. Their heights carry a per-hand bias
(the knuckles' true height is unknown, MediaPipe's depth is coarse), typically leaving a pressing
finger centimetres above the keys, so a **height calibration** follows: per finger, a robust low
percentile (:data:`CALIB_PERCENTILE`) of its height above the top of the key under it, over the
frames where it is over the keyboard, is taken as the moment it rests on / presses the key, and
the finger's heights are shifted so that percentile sits on the key top (:func:`height_shifts`).
A finger rarely over the keys takes its hand's shift. Source 3 then clamps the result.
"""

from __future__ import annotations

import warnings
from pathlib import Path
from typing import Any

import numpy as np

from pandora_data import piano, tables
from pandora_data.errors import StageError
from pandora_data.schema import HAND_OF_SIDE, NUM_FINGERS, hand_fingers
from pandora_data.vision import depth as depth_backends
from pandora_data.vision.camera import apply_homography, camera_from_homography, lift_to_height
from pandora_data.vision.depth_fit import (
    fit_keyboard_plane,
    hand_mask,
    keyboard_label_map,
    sample_map,
)
from pandora_data.vision.hands import MIDDLE_MCP, WRIST

# -- fingertip geometry ----------------------------------------------------------------------
# MediaPipe's tip landmark (4, 8, 12, 16, 20) sits at the very end of the finger, by the nail. A
# pianist touches the key with the pad, whose centre is about a third of the distal phalanx back
# from the tip (~7 mm on a ~22 mm phalanx). Expressed as a fraction of the tip->DIP image segment
# it scales with the hand's apparent size, so no metric conversion is needed.
PAD_FRACTION = 0.3
# Where the finger touches the key, seen from above (x, y only), as a fraction of the same tip->DIP
# segment: negative is beyond the tip landmark, which sits inside the fingertip, short of its end.
# Measured on the real overhead clips t13 / v10 (onset fingertip over the key that sounds, x and y):
# 45 % / 42 % at +0.3 (the pad, then 96 % of v10's black-key presses lay in front of the black
# key's end), 58 % / 80 % at 0, 62 % / 92 % at -0.3, 62 % / 90 % at -0.5.
CONTACT_FRACTION = -0.3
_DIP_LANDMARKS = (3, 7, 11, 15, 19)  # the joint behind each tip (thumb: IP joint)
_MCP_LANDMARKS = (5, 9, 13, 17)  # index..little knuckles: the hand's height reference
# MediaPipe landmarks follow the finger's centre line; the pad is half a finger thickness below
# it, and the surface a depth map sees from above (the nail side) is a whole thickness above it.
FINGER_HALF_THICKNESS_M = 0.007
# The knuckles (MCP joints) of a pianist's hand in playing position hover about this far above
# the white key tops (the fingers curve down from them onto the keys).
KNUCKLE_HEIGHT_M = 0.04
# RoboPianist's white keys travel 10 mm (piano_constants.WHITE_KEY_TRAVEL_DISTANCE).
KEY_TRAVEL_M = 0.01

# -- fusion ----------------------------------------------------------------------------------
_SIGMA_MEDIAPIPE_M = 0.015  # typical error of MediaPipe-shape heights (its depth is coarse)
_SIGMA_DEPTH_FLOOR_M = 0.004  # a calibrated depth map is never better than this
_MAX_OFF_KEYBOARD_M = 0.3  # a pad further than this outside the keyboard's box is not a fingertip

# -- height calibration ----------------------------------------------------------------------
# The lowest heights a finger reaches over the keys are when it rests on or presses a key. A low
# percentile rather than the minimum, so that tracking outliers below the keys do not set it.
CALIB_PERCENTILE = 5.0
# Where that percentile is put, relative to the top of the key under the finger (m): on the top.
# Frames below the percentile then go down into the key's travel (clamped at its bottom).
CALIB_TARGET_M = 0.0
# A finger needs this many frames over the keys (~1 s at 30 fps) for its own shift; fewer, and
# its low percentile is not a press but noise: it takes its hand's shift.
CALIB_MIN_FRAMES = 30
# A hand's shift when none of its fingers has its own: pooled frames, needing this many.
_CALIB_MIN_HAND_FRAMES = 60


def mediapipe_heights(landmarks_px: np.ndarray, landmarks_z: np.ndarray, world: np.ndarray,
                      width: int, up_cam: np.ndarray) -> np.ndarray:
    """Fingertip heights above the white key tops from MediaPipe's hand shape.

    Each fingertip's offset from the mean of the index..little knuckles is taken in camera
    coordinates from the world landmarks (metric) and from the image landmarks with their relative
    depth (scaled to metres by the world hand length), averaged where both exist, and projected on
    the keyboard's up direction; the knuckles are put at :data:`KNUCKLE_HEIGHT_M`.

    Args:
        landmarks_px: (n, 21, 2) image landmarks (px).
        landmarks_z: (n, 21) relative landmark depth (image-width units, smaller = nearer).
        world: (n, 21, 3) world landmarks (m, camera-aligned: x right, y down, z away).
        width: image width (px), the unit of ``landmarks_z``.
        up_cam: (3,) the piano's +z in camera coordinates.

    Returns:
        (n, 5) heights of the fingertip pads' *centre lines* above the white key tops (m), NaN where
        the hand is not known.
    """
    tips, dips, mcp = list(tables.FINGERTIP_LANDMARKS), list(_DIP_LANDMARKS), list(_MCP_LANDMARKS)

    def pad_offsets(a: np.ndarray) -> np.ndarray:  # (n, 5, d) pad minus mean knuckle
        pad = a[:, tips] + PAD_FRACTION * (a[:, dips] - a[:, tips])
        return pad - a[:, mcp].mean(axis=1, keepdims=True)

    img = np.concatenate([landmarks_px / float(width), landmarks_z[..., None]], axis=-1)
    hand_len_img = np.linalg.norm(img[:, MIDDLE_MCP] - img[:, WRIST], axis=-1)
    hand_len_m = np.linalg.norm(world[:, MIDDLE_MCP] - world[:, WRIST], axis=-1)
    with np.errstate(divide="ignore", invalid="ignore"):
        m_per_unit = np.where(hand_len_img > 0, hand_len_m / hand_len_img, np.nan)
    rel_img = pad_offsets(img) * m_per_unit[:, None, None]
    both = np.stack([pad_offsets(world), rel_img])  # (2, n, 5, 3) camera-frame metres
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN where a hand is absent
        rel = np.nanmean(both, axis=0)
    return KNUCKLE_HEIGHT_M + rel @ np.asarray(up_cam, dtype=float)


def key_top_under(xy: np.ndarray) -> np.ndarray:
    """(...) key-top height (m) of the key under piano points (..., 2), NaN off the keyboard.

    Black keys are tested first (they lie over the white keys' back ends).
    """
    geo = piano.geometry()
    xy = np.asarray(xy, dtype=float)
    out = np.full(xy.shape[:-1], np.nan)
    for black in (False, True):  # black last: it overrides the white key under it
        sel = geo.is_black == black
        c, h = geo.center[sel, :2], geo.half_size[sel, :2]
        hit = (np.abs(xy[..., None, :] - c) <= h).all(axis=-1).any(axis=-1)
        out[hit] = float(geo.top_z[sel][0])
    return out


def height_shifts(z: np.ndarray, xy: np.ndarray, ok: np.ndarray
                  ) -> tuple[np.ndarray, list[str], dict[str, Any]]:
    """Per-finger z shifts that put each finger's low heights over the keys on the key tops.

    For each finger, ``d = z - top(key under xy)`` over the frames where it is ``ok`` and over a
    key; the shift is ``CALIB_TARGET_M - percentile(d, CALIB_PERCENTILE)``. A finger with fewer
    than :data:`CALIB_MIN_FRAMES` such frames takes its hand's shift: the median of its hand's
    calibrated fingers, else the low percentile of the hand's pooled frames (at least
    :data:`_CALIB_MIN_HAND_FRAMES`), else no shift.

    Args:
        z: (n, 10) fingertip pad heights (m, piano z), before the key-travel clamp.
        xy: (n, 10, 2) their piano-frame (x, y) (m).
        ok: (n, 10) bool, usable samples.

    Returns:
        ``(shift (10,) m, source (10,) "finger" | "hand" | "none", figures)``.
    """
    top = key_top_under(xy)
    d = np.where(ok & np.isfinite(top) & np.isfinite(z), z - top, np.nan)
    counts = np.isfinite(d).sum(axis=0)
    shift = np.zeros(NUM_FINGERS)
    source = ["none"] * NUM_FINGERS
    own = counts >= CALIB_MIN_FRAMES
    for f in np.nonzero(own)[0]:
        col = d[:, f]
        shift[f] = CALIB_TARGET_M - float(np.percentile(col[np.isfinite(col)], CALIB_PERCENTILE))
        source[f] = "finger"
    hand_shift: list[float | None] = []
    for hand in HAND_OF_SIDE.values():
        sl = hand_fingers(hand)
        hs: float | None = None
        if own[sl].any():
            hs = float(np.median(shift[sl][own[sl]]))
        else:
            pooled = d[:, sl][np.isfinite(d[:, sl])]
            if pooled.size >= _CALIB_MIN_HAND_FRAMES:
                hs = CALIB_TARGET_M - float(np.percentile(pooled, CALIB_PERCENTILE))
        hand_shift.append(hs)
        if hs is not None:
            for f in range(sl.start, sl.stop):
                if not own[f]:
                    shift[f], source[f] = hs, "hand"
    figures = {
        "percentile": CALIB_PERCENTILE,
        "target_above_key_top_m": CALIB_TARGET_M,
        "min_frames": CALIB_MIN_FRAMES,
        "frames_over_keys": [int(c) for c in counts],
        "hand_shift_m": [None if h is None else round(h, 4) for h in hand_shift],
    }
    return shift, source, figures


def _height_percentiles(z: np.ndarray, valid: np.ndarray, ref: float) -> dict[str, float] | None:
    h = z[valid] - ref
    h = h[np.isfinite(h)]
    if not h.size:
        return None
    return {q: round(float(np.percentile(h, p)), 4) for q, p in (("p5", 5), ("p50", 50),
                                                                  ("p95", 95))}


def lift_song(hands: dict[str, np.ndarray], keyboard: dict[str, Any],
              image_size: tuple[int, int], depth_fits: dict[int, dict[str, Any]] | None = None,
              stride: int = 1, calibrate: bool = True
              ) -> tuple[np.ndarray, np.ndarray, dict[str, Any]]:
    """Lifts every frame's fingertips to 3D (the stage's computation, without file I/O).

    Args:
        hands: columns of hands.parquet.
        keyboard: keyboard.json contents.
        image_size: (width, height) px.
        depth_fits: per net-frame row index, ``{"heights": (10,) depth-map heights of the fingertip
            pads (m, NaN unknown), "residual_m": float}``; None for the plane backend.
        stride: the net's frame stride (for the report only).
        calibrate: apply the per-finger height calibration (:func:`height_shifts`).

    Returns:
        ``(fingertips (n, 10, 3) float32, valid (n, 10) bool, figures)``.
    """
    H = np.asarray(keyboard["homography"], dtype=float)
    geo = piano.geometry()
    white_top = float(geo.top_z[~geo.is_black][0])
    camera = camera_from_homography(H, image_size, white_top)
    up_cam = camera.up_in_camera if camera is not None else np.array([0.0, 0.0, -1.0])
    n = len(hands["frame_index"])
    pads_px = np.full((n, NUM_FINGERS, 2), np.nan)
    z_mp = np.full((n, NUM_FINGERS), np.nan)
    present = np.zeros((n, NUM_FINGERS), dtype=bool)
    tips, dips = list(tables.FINGERTIP_LANDMARKS), list(_DIP_LANDMARKS)
    for side, hand in HAND_OF_SIDE.items():
        px = np.asarray(hands[f"{side}.landmarks_px"], dtype=float)
        pres = np.asarray(hands[f"{side}.present"], dtype=bool)
        sl = hand_fingers(hand)
        pads_px[:, sl] = px[:, tips] + CONTACT_FRACTION * (px[:, dips] - px[:, tips])
        z_mp[:, sl] = white_top + mediapipe_heights(
            px, np.asarray(hands[f"{side}.landmarks_z"], dtype=float),
            np.asarray(hands[f"{side}.world"], dtype=float), image_size[0], up_cam
        ) - FINGER_HALF_THICKNESS_M
        present[:, sl] = pres[:, None]
    present &= np.isfinite(pads_px).all(axis=-1)
    z = z_mp.copy()
    fused_frames = 0
    if depth_fits:
        z, fused_frames = _fuse_depth(z_mp, present, depth_fits)
    z_min = white_top - KEY_TRAVEL_M
    xy_plane = apply_homography(H, pads_px)
    lo = np.array([geo.back_x.min(), geo.center[:, 1].min() - geo.half_size[:, 1].max()])
    hi = np.array([geo.front_x.max(), geo.center[:, 1].max() + geo.half_size[:, 1].max()])

    def place(zz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        zz = np.where(np.isfinite(zz), np.maximum(zz, z_min), np.nan)
        p = lift_to_height(xy_plane, zz, white_top, camera)
        near = ((p[..., :2] >= lo - _MAX_OFF_KEYBOARD_M)
                & (p[..., :2] <= hi + _MAX_OFF_KEYBOARD_M)).all(axis=-1)
        return p, present & np.isfinite(p).all(axis=-1) & near

    # First pass with the raw heights: where each finger is over the keys (parallax moves x, y
    # with z, by far less than a key), and the raw heights for the report.
    pts, valid = place(z)
    raw_heights = _height_percentiles(pts[..., 2], valid, white_top)
    shift, source, calib = np.zeros(NUM_FINGERS), ["none"] * NUM_FINGERS, None
    if calibrate:
        # the unclamped heights: a clamp would hide a bias below the keys
        shift, source, calib = height_shifts(z, pts[..., :2], valid)
        pts, valid = place(z + shift[None, :])
    pts[~valid] = np.nan
    figures = {
        "camera": camera.as_dict() if camera is not None else None,
        "depth_fused_frames": int(fused_frames),
        "height_above_keys_m": _height_percentiles(pts[..., 2], valid, white_top),
        "height_above_keys_raw_m": raw_heights,
        "height_shift_m": [round(float(v), 4) for v in shift],
        "height_shift_source": source,
        "height_calibration": calib,
    }
    return pts.astype(np.float32), valid, figures


def _fuse_depth(z_mp: np.ndarray, present: np.ndarray,
                fits: dict[int, dict[str, Any]]) -> tuple[np.ndarray, int]:
    """Fuses depth-map heights at net frames with MediaPipe heights; interpolates the correction.

    At a net frame the fused height is the inverse-variance mean of the two estimates; the
    correction (fused - MediaPipe) is interpolated linearly in frame index between net frames
    and added to each frame's MediaPipe height. It never bridges a frame where the finger is
    absent: next to such a gap the nearest net frame's correction is held.
    """
    n = z_mp.shape[0]
    rows = np.array(sorted(fits))
    corr = np.full((len(rows), NUM_FINGERS), np.nan)
    for j, r in enumerate(rows):
        zd = np.asarray(fits[r]["heights"], dtype=float)
        sd2 = _SIGMA_DEPTH_FLOOR_M ** 2 + float(fits[r]["residual_m"]) ** 2
        wd, wm = 1.0 / sd2, 1.0 / _SIGMA_MEDIAPIPE_M ** 2
        ok = np.isfinite(zd) & np.isfinite(z_mp[r]) & present[r]
        corr[j, ok] = (wd * zd[ok] + wm * z_mp[r, ok]) / (wd + wm) - z_mp[r, ok]
    out = z_mp.copy()
    idx = np.arange(n)
    # a run id per finger: interpolation never bridges frames where the finger was absent
    run = np.cumsum(~present, axis=0)
    for f in range(NUM_FINGERS):
        have = np.isfinite(corr[:, f])
        if not have.any():
            continue
        rr, cc = rows[have], corr[have, f]
        c = np.interp(idx, rr, cc)
        # nearest net frames on either side must lie in the same presence run as the frame
        pos = np.searchsorted(rr, idx)
        left = rr[np.clip(pos - 1, 0, len(rr) - 1)]
        right = rr[np.clip(pos, 0, len(rr) - 1)]
        cl = corr[have, f][np.clip(pos - 1, 0, len(rr) - 1)]
        cr = corr[have, f][np.clip(pos, 0, len(rr) - 1)]
        ok_l = (left <= idx) & (run[left, f] == run[idx, f])
        ok_r = (right >= idx) & (run[right, f] == run[idx, f])
        # between two usable net frames: interpolate; next to one only: hold its correction
        c = np.where(ok_l & ok_r, c, np.where(ok_l, cl, cr))
        use = present[:, f] & (ok_l | ok_r)
        out[use, f] = z_mp[use, f] + c[use]
    return out, int(np.isfinite(corr).any(axis=1).sum())


def depth_heights(backend: depth_backends.DepthAnythingBackend, video: Path,
                  hands: dict[str, np.ndarray], keyboard: dict[str, Any],
                  image_size: tuple[int, int], stride: int,
                  progress: Any = None) -> tuple[dict[int, dict[str, Any]], dict[str, Any]]:
    """Runs the depth net every ``stride`` frames and calibrates each map on the keyboard.

    Returns:
        ``(fits, figures)``: per hands-row index of a calibrated net frame, the depth-map heights
        of the 10 fingertip pads (m) and the fit residual; and plane-fit summary figures.
    """
    from pandora_data.vision.frames import iter_frames

    key_top = keyboard_label_map(keyboard, image_size)
    row_of = {int(f): i for i, f in enumerate(hands["frame_index"])}
    tips, dips = list(tables.FINGERTIP_LANDMARKS), list(_DIP_LANDMARKS)
    fits: dict[int, dict[str, Any]] = {}
    residuals: list[float] = []
    tried = 0
    batch: list[tuple[int, np.ndarray]] = []
    total = (len(row_of) + stride - 1) // stride

    def flush() -> None:
        nonlocal tried
        if not batch:
            return
        maps = backend.predict([f for _, f in batch])
        for (row, _), rel in zip(batch, maps, strict=True):
            tried += 1
            occluded = np.zeros(key_top.shape, dtype=bool)
            surface_uv = np.full((NUM_FINGERS, 2), np.nan)
            for side, hand in HAND_OF_SIDE.items():
                if not bool(hands[f"{side}.present"][row]):
                    continue
                px = np.asarray(hands[f"{side}.landmarks_px"][row], dtype=float)
                occluded |= hand_mask(px, image_size)
                surface_uv[hand_fingers(hand)] = px[tips] + PAD_FRACTION * (px[dips] - px[tips])
            fit = fit_keyboard_plane(rel, key_top, occluded, disparity=backend.is_disparity)
            if fit is None:
                continue
            r = sample_map(rel, surface_uv)
            # The map sees the finger's upper surface; the pad is a finger thickness below it.
            heights = fit.height(r, surface_uv) - 2.0 * FINGER_HALF_THICKNESS_M
            fits[row] = {"heights": heights, "residual_m": fit.residual_m}
            residuals.append(fit.residual_m)
        if progress is not None:
            progress("depth", total, len(batch))
        batch.clear()

    size_checked = False
    for frame_index, _t, rgb in iter_frames(video, stride=stride):
        if not size_checked:
            if (rgb.shape[1], rgb.shape[0]) != tuple(image_size):
                raise StageError(f"{video}: frames are {rgb.shape[1]}x{rgb.shape[0]} but the "
                                 f"calibration is for {image_size[0]}x{image_size[1]}; re-run "
                                 "track and calibrate")
            size_checked = True
        row = row_of.get(int(frame_index))
        if row is None:
            continue
        batch.append((row, rgb))
        if len(batch) >= backend.batch:
            flush()
    flush()
    figures = {
        "frames_run": tried,
        "frames_fit": len(fits),
        "frames_failed": tried - len(fits),
        "residual_p90_m": round(float(np.percentile(residuals, 90)), 5) if residuals else None,
    }
    med = round(float(np.median(residuals)), 5) if residuals else None
    return fits, {"plane_fit_residual_m": med, "plane_fit": figures}
