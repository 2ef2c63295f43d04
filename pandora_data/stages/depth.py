"""depth stage: lift the tracked fingertips to 3D in the piano frame (fingertips.parquet).

Inputs are hands.parquet (track) and keyboard.json (calibrate). For every frame and finger:

* **x, y** come from the keyboard homography applied to the fingertip's *contact* pixel, where
  the finger meets the key seen from above: a little beyond MediaPipe's tip landmark along the
  DIP->tip line (:data:`CONTACT_FRACTION`). The homography maps the white-key-top plane; a
  fingertip above that plane is displaced by parallax, so when a camera can be recovered from the
  homography the point is slid along the pixel's viewing ray to its height instead.
* **z** is fused from up to three sources:

  1. a depth backend's relative depth map (``depth.backend=depth-anything``), calibrated per
     frame against the keyboard: pixels inside key polygons and away from the hands are fitted
     with a first-order model ``r = P(u, v) + h * S(u, v)`` where ``h`` is the known key-top
     height (white 22.5 mm, black 35 mm), ``P`` an affine plane (the disparity of a plane is
     affine in pixels for a pinhole camera) and ``S`` an affine scale (the disparity per metre of
     height is proportional to the plane's disparity). Inverting it at a fingertip pixel gives its
     height. The net runs every ``depth.stride`` frames; the depth correction is interpolated
     between them;
  2. MediaPipe's hand shape: world landmarks (metric, camera-aligned) and the relative landmark
     depth (scaled to metres by the world landmarks' hand length) give each fingertip's height
     relative to the knuckles along the keyboard's normal; the knuckles are placed at a nominal
     height above the keys (:data:`KNUCKLE_HEIGHT_M`);
  3. the key-top plane: a fingertip cannot go below the white key top minus the key travel.

Sources 1 and 2 are combined by inverse-variance weighting. Their heights carry a per-hand bias
(the knuckles' true height is unknown, MediaPipe's depth is coarse), typically leaving a pressing
finger centimetres above the keys, so a **height calibration** follows: per finger, a robust low
percentile (:data:`_CALIB_PERCENTILE`) of its height above the top of the key under it, over the
frames where it is over the keyboard, is taken as the moment it rests on / presses the key, and
the finger's heights are shifted so that percentile sits on the key top (:func:`height_shifts`).
A finger rarely over the keys takes its hand's shift. Source 3 then clamps the result.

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
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from pandora_data import piano, tables
from pandora_data.errors import StageError
from pandora_data.runner import StageContext, StageSpec
from pandora_data.vision import depth as depth_backends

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
_WRIST, _MIDDLE_MCP = 0, 9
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
_CALIB_PERCENTILE = 5.0
# Where that percentile is put, relative to the top of the key under the finger (m): on the top.
# Frames below the percentile then go down into the key's travel (clamped at its bottom).
_CALIB_TARGET_M = 0.0
# A finger needs this many frames over the keys (~1 s at 30 fps) for its own shift; fewer, and
# its low percentile is not a press but noise: it takes its hand's shift.
_CALIB_MIN_FRAMES = 30
# A hand's shift when none of its fingers has its own: pooled frames, needing this many.
_CALIB_MIN_HAND_FRAMES = 60

# -- keyboard fit ----------------------------------------------------------------------------
_MAX_FIT_PIXELS = 20000  # keyboard pixels used per frame (a deterministic subsample)
_KEY_EDGE_MARGIN_PX = 1  # stay this far inside key polygons (edges blur in depth maps)
_HAND_MASK_SCALE = 1.35  # landmark hull grown about its centroid to cover the fingers' width
_FOREARM_WIDTH_HANDS = 0.9  # forearm mask width, in wrist->middle-MCP lengths
_OUTLIER_MADS = 3.0  # keyboard pixels further than this many MADs from the fit are dropped
_MAD_TO_SIGMA = 1.4826
_MIN_SCALE_T = 5.0  # the fitted height scale must be this many standard errors from zero
_MIN_FIT_PIXELS = 200
# A calibration whose key tops scatter by more than this (RMS) explains nothing: refuse it.
_MAX_FIT_RESIDUAL_M = 0.01
_MIN_FIT_SHARE_WARN = 0.5  # warn when fewer depth frames than this share calibrate
_MIN_BLACK_PIXELS = 50  # black key tops give the height scale; without them it is unknown

# -- camera from the homography --------------------------------------------------------------
_DEFAULT_FOCAL_PER_WIDTH = 1.0  # ~53 deg horizontal field of view, typical of phones/webcams
_FOCAL_RANGE_PER_WIDTH = (0.4, 4.0)  # a focal estimate outside this is not believed
_MIN_TILT_FOR_FOCAL_DEG = 15.0  # nearer fronto-parallel, the focal length is unobservable

STAGE_NAME = "depth"


# ============================================================================================
# Camera
# ============================================================================================
@dataclass(frozen=True)
class Camera:
    """A pinhole camera recovered from the keyboard homography.

    Attributes:
        K: (3, 3) intrinsics (px).
        R: (3, 3) rotation, piano frame -> camera frame (x right, y down, z forward).
        center: (3,) camera centre in the piano frame (m).
        focal_source: "homography" (estimated) or "default" (assumed field of view).
    """

    K: np.ndarray
    R: np.ndarray
    center: np.ndarray
    focal_source: str

    @property
    def up_in_camera(self) -> np.ndarray:
        """(3,) the piano's +z axis expressed in camera coordinates."""
        return self.R[:, 2]

    @property
    def tilt_deg(self) -> float:
        """Angle between the optical axis and the keyboard's downward normal (0 = overhead)."""
        return float(np.degrees(np.arccos(np.clip(-self.R[2, 2], -1.0, 1.0))))

    def as_dict(self) -> dict[str, Any]:
        return {"focal_px": float(self.K[0, 0]), "focal_source": self.focal_source,
                "center_m": self.center.tolist(), "tilt_deg": round(self.tilt_deg, 2)}


def _pose_from(hinv: np.ndarray, K: np.ndarray, plane_z: float) -> tuple[np.ndarray, np.ndarray]:
    """Rotation and camera centre for plane->image homography ``hinv`` of the plane z=plane_z."""
    m = np.linalg.solve(K, hinv)
    lam = 2.0 / (np.linalg.norm(m[:, 0]) + np.linalg.norm(m[:, 1]))
    if m[2, 2] < 0:  # the plane must lie in front of the camera
        lam = -lam
    r1, r2, tp = lam * m[:, 0], lam * m[:, 1], lam * m[:, 2]
    u, _, vt = np.linalg.svd(np.column_stack([r1, r2, np.cross(r1, r2)]))
    R = u @ vt
    if np.linalg.det(R) < 0:
        R = u @ np.diag([1.0, 1.0, -1.0]) @ vt
    t = tp - R[:, 2] * plane_z  # tp is the camera-frame position of the plane point (0, 0, z)
    return R, -R.T @ t


def camera_from_homography(H: np.ndarray, image_size: tuple[int, int],
                           plane_z: float) -> Camera | None:
    """Recovers a pinhole camera from an image->plane homography (principal point at the centre).

    The focal length is estimated from the homography's orthogonality constraints when the view
    is tilted enough to observe it, else a typical field of view is assumed.

    Args:
        H: (3, 3) image [u, v, 1] -> piano [x, y, 1] on the plane z = plane_z.
        image_size: (width, height) px.
        plane_z: height of the homography's plane (m).

    Returns:
        The camera, or None when the homography puts the camera below the keyboard (a mirrored
        or inconsistent calibration), where no 3D camera exists.
    """
    w, h = image_size
    cx, cy = (w - 1) / 2.0, (h - 1) / 2.0
    hinv = np.linalg.inv(np.asarray(H, dtype=float))
    hinv = hinv / np.linalg.norm(hinv)

    def K_of(f: float) -> np.ndarray:
        return np.array([[f, 0.0, cx], [0.0, f, cy], [0.0, 0.0, 1.0]])

    f_default = _DEFAULT_FOCAL_PER_WIDTH * w
    R, C = _pose_from(hinv, K_of(f_default), plane_z)
    source = "default"
    if np.degrees(np.arccos(np.clip(-R[2, 2], -1.0, 1.0))) >= _MIN_TILT_FOR_FOCAL_DEG:
        g = np.linalg.solve(K_of(1.0), hinv)  # principal point removed, focal still in
        g1, g2 = g[:, 0], g[:, 1]
        # r1.r2 = 0 and |r1| = |r2|, in w = 1/f^2:  a*w + b = 0 for two (a, b) pairs.
        a = np.array([g1[0] * g2[0] + g1[1] * g2[1], g1[0] ** 2 + g1[1] ** 2 - g2[0] ** 2
                      - g2[1] ** 2])
        b = np.array([g1[2] * g2[2], g1[2] ** 2 - g2[2] ** 2])
        denom = float(a @ a)
        if denom > 0:
            inv_f2 = -float(a @ b) / denom
            if inv_f2 > 0:
                f = 1.0 / np.sqrt(inv_f2)
                lo, hi = _FOCAL_RANGE_PER_WIDTH
                if lo * w <= f <= hi * w:
                    R, C = _pose_from(hinv, K_of(f), plane_z)
                    f_default, source = f, "homography"
    if C[2] <= plane_z:
        return None
    return Camera(K=K_of(f_default), R=R, center=C, focal_source=source)


def apply_homography(H: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Maps (..., 2) pixels through a 3x3 homography to (..., 2) plane points."""
    uv = np.asarray(uv, dtype=float)
    p = uv @ H[:, :2].T + H[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        return p[..., :2] / p[..., 2:3]


def lift_to_height(xy_plane: np.ndarray, z: np.ndarray, plane_z: float,
                   camera: Camera | None) -> np.ndarray:
    """Slides plane points along their viewing rays to height ``z`` (parallax correction).

    Args:
        xy_plane: (..., 2) where the pixel's ray meets the plane z = plane_z (m).
        z: (...) target heights (m).
        plane_z: the homography's plane height (m).
        camera: the recovered camera; None keeps (x, y) unchanged.

    Returns:
        (..., 3) piano-frame points (m).
    """
    z = np.asarray(z, dtype=float)
    p0 = np.concatenate([xy_plane, np.full(xy_plane.shape[:-1] + (1,), plane_z)], axis=-1)
    if camera is None:
        out = p0.copy()
        out[..., 2] = z
        return out
    c = camera.center
    k = (c[2] - z) / (c[2] - plane_z)
    return c + (p0 - c) * k[..., None]


# ============================================================================================
# Keyboard calibration of a relative depth map
# ============================================================================================
@dataclass(frozen=True)
class PlaneFit:
    """Per-frame calibration ``r = P(u, v) + h * S(u, v)`` of a relative depth map.

    Attributes:
        coef: (6,) [P_u, P_v, P_0, S_u, S_v, S_0] in normalised pixels (u / width, v / width).
        cov: (6, 6) covariance of ``coef``.
        width: image width used to normalise pixels (px).
        residual_m: RMS height residual over the keyboard pixels kept (m).
        pixels: keyboard pixels kept in the fit.
    """

    coef: np.ndarray
    cov: np.ndarray
    width: float
    residual_m: float
    pixels: int

    def _basis(self, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        uv = np.asarray(uv, dtype=float) / self.width
        b = np.stack([uv[..., 0], uv[..., 1], np.ones(uv.shape[:-1])], axis=-1)
        return b, b @ self.coef[3:]

    def scale(self, uv: np.ndarray) -> np.ndarray:
        """Relative-depth units per metre of height at pixels (..., 2)."""
        return self._basis(uv)[1]

    def height(self, r: np.ndarray, uv: np.ndarray) -> np.ndarray:
        """Heights (m, piano z) of points with relative depth ``r`` at pixels ``uv``."""
        b, s = self._basis(uv)
        with np.errstate(divide="ignore", invalid="ignore"):
            return (np.asarray(r, dtype=float) - b @ self.coef[:3]) / s


def keyboard_label_map(keyboard: dict[str, Any], image_size: tuple[int, int]) -> np.ndarray:
    """(H, W) float32 map of key-top heights (m) inside key polygons, NaN elsewhere.

    Black keys are drawn over white ones; pixels within :data:`_KEY_EDGE_MARGIN_PX` of a key
    edge are left out, since depth maps blur across edges.
    """
    import cv2

    w, h = image_size
    geo = piano.geometry()
    labels = np.zeros((h, w), dtype=np.int32)  # key index + 1, 0 = no key
    keys = sorted(keyboard.get("keys", []), key=lambda k: bool(k.get("black")))
    for k in keys:
        poly = np.round(np.asarray(k["polygon_px"], dtype=float)).astype(np.int32)
        if poly.ndim != 2 or len(poly) < 3:
            continue
        cv2.fillPoly(labels, [poly.reshape(-1, 1, 2)], int(piano.pitch_to_key(k["pitch"])) + 1)
    m = _KEY_EDGE_MARGIN_PX
    inner = labels > 0
    if m > 0:
        pad = np.pad(labels, m, mode="edge")
        for du, dv in ((m, 0), (-m, 0), (0, m), (0, -m)):
            inner &= pad[m + dv:m + dv + h, m + du:m + du + w] == labels
    top = np.full((h, w), np.nan, dtype=np.float32)
    top[inner] = geo.top_z[labels[inner] - 1]
    return top


def hand_mask(landmarks_px: np.ndarray, image_size: tuple[int, int]) -> np.ndarray:
    """(H, W) bool mask of one hand and its forearm from its 21 image landmarks.

    The landmark hull is grown by :data:`_HAND_MASK_SCALE` about its centroid (landmarks follow
    the finger centre lines, the fingers are wider); the forearm is a thick line from the wrist
    away from the knuckles to the image border.
    """
    import cv2

    w, h = image_size
    mask = np.zeros((h, w), dtype=np.uint8)
    pts = np.asarray(landmarks_px, dtype=float)
    if not np.isfinite(pts).all():
        return mask.astype(bool)
    c = pts.mean(axis=0)
    grown = c + (pts - c) * _HAND_MASK_SCALE
    hull = cv2.convexHull(np.round(grown).astype(np.int32))
    cv2.fillConvexPoly(mask, hull, 1)
    wrist, mcp = pts[_WRIST], pts[_MIDDLE_MCP]
    length = float(np.linalg.norm(mcp - wrist))
    if length > 0:
        far = wrist + (wrist - mcp) / length * float(w + h)
        cv2.line(mask, tuple(np.round(wrist).astype(int)), tuple(np.round(far).astype(int)), 1,
                 thickness=max(1, int(round(_FOREARM_WIDTH_HANDS * length))))
    return mask.astype(bool)


def fit_keyboard_plane(rel: np.ndarray, key_top: np.ndarray, occluded: np.ndarray | None = None,
                       disparity: bool = True) -> PlaneFit | None:
    """Calibrates one relative depth map against the visible key tops.

    Args:
        rel: (H, W) relative depth map (disparity if ``disparity``, else depth).
        key_top: (H, W) key-top heights (m), NaN outside keys (:func:`keyboard_label_map`).
        occluded: (H, W) bool, True where hands/arms cover the keys.
        disparity: whether larger ``rel`` means nearer (sets the expected sign of the scale).

    Returns:
        The fit, or None when too few keyboard pixels are visible, no black key is visible
        (the height scale comes from the black/white step), the scale is not significant or
        has the wrong sign, or the key tops scatter by more than 1 cm RMS after the fit.
    """
    h, w = rel.shape
    ok = np.isfinite(key_top) & np.isfinite(rel)
    if occluded is not None:
        ok &= ~occluded
    vv, uu = np.nonzero(ok)
    if len(uu) < _MIN_FIT_PIXELS:
        return None
    step = max(1, len(uu) // _MAX_FIT_PIXELS)
    vv, uu = vv[::step], uu[::step]
    z = key_top[vv, uu].astype(float)
    r = rel[vv, uu].astype(float)
    if int(np.sum(z > z.min() + 0.5 * (z.max() - z.min()))) < _MIN_BLACK_PIXELS or np.ptp(z) == 0:
        return None
    un, vn, one = uu / w, vv / w, np.ones(len(uu))
    X = np.column_stack([un, vn, one, z * un, z * vn, z])
    keep = np.ones(len(r), dtype=bool)
    for _ in range(2):  # fit, drop outliers (shadows, missed occluders), refit
        coef, *_ = np.linalg.lstsq(X[keep], r[keep], rcond=None)
        res = r - X @ coef
        mad = float(np.median(np.abs(res[keep] - np.median(res[keep]))))
        if mad <= 0:
            break
        keep = np.abs(res) <= _OUTLIER_MADS * _MAD_TO_SIGMA * mad
        if keep.sum() < _MIN_FIT_PIXELS:
            return None
    coef, *_ = np.linalg.lstsq(X[keep], r[keep], rcond=None)
    res = r[keep] - X[keep] @ coef
    dof = max(1, int(keep.sum()) - X.shape[1])
    sigma2 = float(res @ res) / dof
    cov = sigma2 * np.linalg.pinv(X[keep].T @ X[keep])
    fit = PlaneFit(coef=coef, cov=cov, width=float(w), residual_m=0.0, pixels=int(keep.sum()))
    # The scale at the keyboard's visible centre must have the physical sign and be significant.
    centre = np.array([[uu[keep].mean(), vv[keep].mean()]])
    b = np.array([centre[0, 0] / w, centre[0, 1] / w, 1.0])
    s = float(b @ coef[3:])
    s_err = float(np.sqrt(max(b @ cov[3:, 3:] @ b, 0.0)))
    if (s > 0) != disparity or abs(s) < _MIN_SCALE_T * s_err:
        return None
    uv_keep = np.column_stack([uu[keep], vv[keep]]).astype(float)
    z_fit = fit.height(r[keep], uv_keep)
    resid_m = float(np.sqrt(np.mean((z_fit - z[keep]) ** 2)))
    if not resid_m <= _MAX_FIT_RESIDUAL_M:
        return None
    return PlaneFit(coef=coef, cov=cov, width=float(w), residual_m=resid_m, pixels=fit.pixels)


def sample_map(m: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Bilinear samples of an (H, W) map at (..., 2) pixels; NaN outside the image."""
    h, w = m.shape
    uv = np.asarray(uv, dtype=float)
    u, v = uv[..., 0], uv[..., 1]
    inside = np.isfinite(u) & np.isfinite(v) & (u >= 0) & (v >= 0) & (u <= w - 1) & (v <= h - 1)
    u = np.where(inside, u, 0.0)
    v = np.where(inside, v, 0.0)
    u0 = np.clip(np.floor(u).astype(int), 0, w - 2)
    v0 = np.clip(np.floor(v).astype(int), 0, h - 2)
    fu, fv = u - u0, v - v0
    val = (m[v0, u0] * (1 - fu) * (1 - fv) + m[v0, u0 + 1] * fu * (1 - fv)
           + m[v0 + 1, u0] * (1 - fu) * fv + m[v0 + 1, u0 + 1] * fu * fv)
    return np.where(inside, val, np.nan)


# ============================================================================================
# MediaPipe-shape heights
# ============================================================================================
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
    hand_len_img = np.linalg.norm(img[:, _MIDDLE_MCP] - img[:, _WRIST], axis=-1)
    hand_len_m = np.linalg.norm(world[:, _MIDDLE_MCP] - world[:, _WRIST], axis=-1)
    with np.errstate(divide="ignore", invalid="ignore"):
        m_per_unit = np.where(hand_len_img > 0, hand_len_m / hand_len_img, np.nan)
    rel_img = pad_offsets(img) * m_per_unit[:, None, None]
    both = np.stack([pad_offsets(world), rel_img])  # (2, n, 5, 3) camera-frame metres
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN where a hand is absent
        rel = np.nanmean(both, axis=0)
    return KNUCKLE_HEIGHT_M + rel @ np.asarray(up_cam, dtype=float)


# ============================================================================================
# Height calibration against the key tops
# ============================================================================================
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
    key; the shift is ``_CALIB_TARGET_M - percentile(d, _CALIB_PERCENTILE)``. A finger with fewer
    than :data:`_CALIB_MIN_FRAMES` such frames takes its hand's shift: the median of its hand's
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
    shift = np.zeros(10)
    source = ["none"] * 10
    own = counts >= _CALIB_MIN_FRAMES
    for f in np.nonzero(own)[0]:
        col = d[:, f]
        shift[f] = _CALIB_TARGET_M - float(np.percentile(col[np.isfinite(col)], _CALIB_PERCENTILE))
        source[f] = "finger"
    hand_shift: list[float | None] = []
    for first in (0, 5):
        sl = slice(first, first + 5)
        hs: float | None = None
        if own[sl].any():
            hs = float(np.median(shift[sl][own[sl]]))
        else:
            pooled = d[:, sl][np.isfinite(d[:, sl])]
            if pooled.size >= _CALIB_MIN_HAND_FRAMES:
                hs = _CALIB_TARGET_M - float(np.percentile(pooled, _CALIB_PERCENTILE))
        hand_shift.append(hs)
        if hs is not None:
            for f in range(first, first + 5):
                if not own[f]:
                    shift[f], source[f] = hs, "hand"
    figures = {
        "percentile": _CALIB_PERCENTILE,
        "target_above_key_top_m": _CALIB_TARGET_M,
        "min_frames": _CALIB_MIN_FRAMES,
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


# ============================================================================================
# The stage
# ============================================================================================
def _read_keyboard(path: Path) -> dict[str, Any]:
    try:
        kb = json.loads(Path(path).read_text())
        H = np.asarray(kb["homography"], dtype=float)
        if H.shape != (3, 3) or not np.isfinite(H).all():
            raise ValueError("homography is not a finite 3x3 matrix")
        np.linalg.inv(H)
    except (OSError, ValueError, KeyError, TypeError, np.linalg.LinAlgError) as e:
        raise StageError(f"{path}: not a usable keyboard calibration ({e}); re-run calibrate "
                         "(pandora-data build --force --stage calibrate)") from None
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


def _options(ctx: StageContext) -> dict[str, Any]:
    stride = int(ctx.opt("depth.stride", 5))
    if stride < 1:
        raise StageError(f"depth.stride must be >= 1, got {stride}")
    return {
        "backend": str(ctx.opt("depth.backend", "auto")),
        "weights": ctx.opt("depth.weights") or None,
        "stride": stride,
        "batch": int(ctx.opt("depth.batch", depth_backends.DEFAULT_BATCH)),
        "device": str(ctx.opt("depth.device", "auto")),
        "calibrate_heights": ctx.flag("depth.calibrate_heights", True),
    }


def _resolved(ctx: StageContext) -> tuple[dict[str, Any], depth_backends.DepthAnythingBackend | None]:
    o = _options(ctx)
    be = depth_backends.resolve(o["backend"], o["weights"], o["device"], o["batch"])
    return o, be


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
    pads_px = np.full((n, 10, 2), np.nan)
    z_mp = np.full((n, 10), np.nan)
    present = np.zeros((n, 10), dtype=bool)
    tips, dips = list(tables.FINGERTIP_LANDMARKS), list(_DIP_LANDMARKS)
    for side, first in (("right", 0), ("left", 5)):
        px = np.asarray(hands[f"{side}.landmarks_px"], dtype=float)
        pres = np.asarray(hands[f"{side}.present"], dtype=bool)
        sl = slice(first, first + 5)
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
    shift, source, calib = np.zeros(10), ["none"] * 10, None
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
    corr = np.full((len(rows), 10), np.nan)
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
    for f in range(10):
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
            surface_uv = np.full((10, 2), np.nan)
            for side, first in (("right", 0), ("left", 5)):
                if not bool(hands[f"{side}.present"][row]):
                    continue
                px = np.asarray(hands[f"{side}.landmarks_px"][row], dtype=float)
                occluded |= hand_mask(px, image_size)
                surface_uv[first:first + 5] = px[tips] + PAD_FRACTION * (px[dips] - px[tips])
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
        ctx.log(f"depth: {backend.name} on {backend.device}, every {o['stride']} frames")
        backend.load()
        fits, fit_fig = depth_heights(backend, video, hands, kb, size, o["stride"], ctx.progress)
        pf = fit_fig["plane_fit"]
        if pf["frames_run"] and pf["frames_fit"] < _MIN_FIT_SHARE_WARN * pf["frames_run"]:
            ctx.log(f"depth: the keyboard fit failed on {pf['frames_failed']} of "
                    f"{pf['frames_run']} depth frames; z there comes from MediaPipe + the plane")
        name = backend.name
    pts, valid, figures = lift_song(hands, kb, size, fits, o["stride"],
                                    calibrate=o["calibrate_heights"])
    n = len(hands["frame_index"])
    per_finger = valid.sum(axis=0)
    report = {
        "backend": name,
        "stride": o["stride"] if backend is not None else None,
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
            "stride": o["stride"] if backend is not None else None,
            "pad_fraction": PAD_FRACTION, "contact_fraction": CONTACT_FRACTION,
            "calibrate_heights": o["calibrate_heights"],
            "calibration": [_CALIB_PERCENTILE, _CALIB_TARGET_M, _CALIB_MIN_FRAMES]}


STAGE = StageSpec(
    name=STAGE_NAME,
    run=run,
    inputs=_inputs,
    outputs=lambda ctx: [ctx.wd.fingertips],
    params=_params,
    applies=lambda song: not song.midi_only,
)
