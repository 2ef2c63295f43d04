"""Calibration of a relative depth map against the keyboard: ``r = P(u, v) + h * S(u, v)``.

A monocular depth net (:mod:`pandora_data.vision.depth`) gives depth only up to an affine map.
Pixels inside key polygons and away from the hands are fitted with a first-order model where
``h`` is the known key-top height (white 22.5 mm, black 35 mm), ``P`` an affine plane (the
disparity of a plane is affine in pixels for a pinhole camera) and ``S`` an affine scale (the
disparity per metre of height is proportional to the plane's disparity). Inverting it at a
fingertip pixel gives its height (:meth:`PlaneFit.height`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from pandora_data import piano
from pandora_data.vision.hands import MIDDLE_MCP, WRIST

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
_MIN_BLACK_PIXELS = 50  # black key tops give the height scale; without them it is unknown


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
    wrist, mcp = pts[WRIST], pts[MIDDLE_MCP]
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
