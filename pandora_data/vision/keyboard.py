"""Keyboard detection: image pixels -> RoboPianist piano frame, and which pitch each visible key is.

The detector works on one grey image in which the keys are unoccluded (a temporal median of many
frames, see :func:`background`) and needs no clicks:

1. **Black keys.** A morphological black-hat (closing minus image) at a few scales picks out dark,
   narrow structures; rectangle-like blobs are black-key candidates.
2. **The row.** RANSAC over candidate pairs finds the largest set of blobs of similar size and
   orientation whose centres lie on one line, their long axes across it: the black keys.
3. **Front and back.** Black keys sit on the back part of the keys; white continues past their
   front ends (toward the player) and stops just past their back ends. That fixes the player's
   side and, for a camera above the keys looking down (image not mirrored), left and right.
4. **Pitch classes.** The black-key centres, rectified with the quadrilateral their ends span, are
   matched to where a real keyboard's black keys sit (the octave's 12 semitones about evenly
   spaced at the back) by a 1-D map grown from every neighbouring pair (linear, then quadratic
   for perspective and lens bending), scored by matches minus missing and spurious keys: the
   2-3 grouping pins the position within the octave. The matched keys give a first homography.
5. **Homography.** A point-to-line least-squares fit (robust loss) of the piano->image homography
   to white-key features measured along 1-D search lines in the image: the dark gaps between white
   keys, the keys' front edge and back edge, all on the white-key-top plane.
6. **Visible keys, octave.** Walk outward from the matched keys while the image shows white keys
   bright and black keys dark; the absolute octave is the placement inside A0..C8 that covers the
   MIDI's pitches best (with all 52 white keys visible there is exactly one).

Implausible results raise :class:`KeyboardNotFound` (a :class:`StageError`) with the reason, and
:func:`from_corners` builds the same calibration from a manual override (four corners and the
lowest visible pitch) for videos where detection fails.

Conventions: piano frame as :mod:`pandora_data.piano` (m; +x toward the player, y along the keys,
low pitch at -y). Images: u right, v down, full-resolution pixels. ``H`` maps image -> piano on the
white-key-top plane; ``G = H^-1`` maps piano -> image.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np
from scipy.ndimage import map_coordinates
from scipy.optimize import least_squares

from pandora_data import piano
from pandora_data.errors import StageError

# -- detection tunables (fractions are of the image's longer side unless said otherwise) ---------
_BLACKHAT_SCALES = (0.012, 0.024, 0.045, 0.09)  # closing kernel sizes tried, wider than a black key
_BLACKHAT_ANGLES_DEG = (0.0, 90.0, 45.0, 135.0)  # closing kernel directions tried (across the keys)
_ROWS_TRIED = 3  # the longest black-key rows found over all kernels go on to the full fit
_MIN_BLOB_AREA_PX = 10
_BLOB_ASPECT_RANGE = (2.0, 16.0)  # black-key length / width in the image
_MIN_BLOB_FILL = 0.5  # blob area / its min-area rectangle's area
_ROW_NEIGHBOURS = 4  # pairs per blob tried as row hypotheses
_ROW_LINE_TOL = 0.3  # centre distance from the row line, in black-key lengths
_ROW_LENGTH_RATIO = 1.45  # max ratio of black-key lengths within one row
_ROW_MAX_AXIS_DOT = 0.35  # |cos| between a key's long axis and the row direction
_ROW_MAX_AXIS_SIN = 0.26  # |sin| of the angle between two keys' long axes (15 deg)
MIN_BLACK_KEYS = 5  # one octave's worth: fewer cannot pin the 2-3 grouping
_MIN_GROUPING = 0.6  # matched / (matched + missing + spurious) black keys of a plausible row
_MATCH_TOL = 0.22  # 1-D fit: blob-to-key distance accepted, in white-key pitches
_GROW_ITERS = 8  # match/refit rounds of the 1-D fit
_QUAD_MIN_MATCHES = 8  # matches needed before the 1-D map may bend (degree 2)
_GOOD_LENGTH_TOL = 0.15  # bars within this fraction of the median length define the row's lines
_INIT_RANSAC_PITCH = 0.3  # RANSAC threshold of the initial homography, in white-key pitches
_FRONT_EXTENT_CAP = 1.2  # white-extent search past a black key's end, in black-key lengths
_SIDE_MARGIN = 0.3  # front-minus-back white extent that counts as certain, in black-key lengths
# Feature searches on the white-key-top plane.
_GAP_SEARCH = 0.4  # +- half-window for a white-key gap, in white-key pitches
_EDGE_SEARCH_M = 0.018  # +- half-window for the keys' front/back edge along x (m)
_SAMPLE_STEP_PX = 0.25
_MIN_GAP_DEPTH = 4.0  # grey levels; and at least _GAP_DEPTH_FRAC of the white-black contrast
_GAP_DEPTH_FRAC = 0.04
_MIN_EDGE_FRAC = 0.15  # edge gradient (grey/px) as a fraction of the white-black contrast
_ROBUST_SCALE = 0.12  # soft-L1 scale of the homography fit, in white-key pitches (image px)
_INLIER_SCALES = 3.0  # residuals beyond this many robust scales are outliers
_REFINE_ITERS = 3
_FRONT_STRIP_FRACS = (0.17, 0.5, 0.83)  # gap search levels between black-key front and key front
_BACK_LEVEL_FRACS = (0.15, 0.45, 0.75)  # E|F and B|C gap levels from the back edge to black front
_WALK_MAX_GAP = 2  # consecutive failing keys allowed inside the visible range (hand residue)
_WALK_LOOKAHEAD = 3  # ... if this many keys after them pass
# A longer stretch of failing keys (something in front of the keys: a music stand, a hand that
# stays) is bridged when a whole octave (12 keys) after it passes.
_WALK_MAX_HIDDEN = 24
_WALK_HIDDEN_LOOKAHEAD = 12
_WHITE_LEVEL_FRAC = 0.6  # a key is white if brighter than black + this * (white - black)
_BLACK_LEVEL_FRAC = 0.5
_MIN_VISIBLE_WHITE = 7
_MAX_RESIDUAL_PITCH = 0.3  # residual beyond this fraction of a white key's width is implausible
_RES_CONF_PITCH = 0.25  # residual at which the residual confidence reaches 0
_REG_CONF_CV = 0.15  # white-key width coefficient of variation at which regularity reaches 0
DEFAULT_MIN_CONFIDENCE = 0.3
# The MIDI settles a partial keyboard's octave when the best placement holds nearly all its notes
# and leads the next one clearly (a MIDI an octave off its video fails the first test).
_OCTAVE_MIN_COVERAGE = 0.9
_OCTAVE_MARGIN = 0.1
_VIRTUAL_PITCHES = (-60, 190)  # pitch labels used before the octave is known
_OVERRIDE_N_RANGE = (0.5, 2.0)  # white-key counts tried around the corners' aspect estimate
_MIN_OVERRIDE_FEATURES = 5
_NORM_PIANO_M = 0.5  # coordinate normalisation of the homography fit (m)


_MAX_TRIMMED_KEYS = 3  # a walk past a keyboard's end by this many keys is trimmed to A0..C8


class KeyboardNotFound(StageError):
    """No plausible keyboard in the image; the message says why.

    Attributes:
        suggestion: the best (rejected) detection as a manifest override line (see
            :meth:`KeyboardCalibration.override_toml`), or "" when detection got no map at all.
    """

    suggestion: str = ""


@dataclass(frozen=True)
class KeyPolygon:
    """One visible key.

    Attributes:
        pitch: MIDI pitch.
        black: whether it is a black key.
        polygon_px: (4, 2) image corners of the key's top (front-left, front-right, back-right,
            back-left from the player's view), px.
    """

    pitch: int
    black: bool
    polygon_px: np.ndarray


@dataclass
class KeyboardCalibration:
    """A calibrated keyboard view.

    Attributes:
        homography: (3, 3) maps image [u, v, 1] on the white-key-top plane to piano [x, y, 1] (m).
        image_size: (width, height) px.
        pitch_range: (lowest, highest) visible MIDI pitch.
        keys: the visible keys, in pitch order.
        residual_px: RMS point-to-line reprojection residual of the fitted features (px).
        confidence: 0..1.
        player_side: "bottom" | "top" | "left" | "right": the image side the player sits at.
        method: "auto" or "override".
        details: counts and figures for the report (black/white key counts, confidence parts,
            octave candidates, ...).
    """

    homography: np.ndarray
    image_size: tuple[int, int]
    pitch_range: tuple[int, int]
    keys: list[KeyPolygon]
    residual_px: float
    confidence: float
    player_side: str
    method: str
    details: dict[str, Any] = field(default_factory=dict)

    @property
    def n_white(self) -> int:
        return sum(not k.black for k in self.keys)

    @property
    def n_black(self) -> int:
        return sum(k.black for k in self.keys)

    def to_image(self, xy: np.ndarray) -> np.ndarray:
        """Piano-frame (..., 2) points (m, white-key-top plane) -> image (..., 2) px."""
        return _apply(np.linalg.inv(self.homography), xy)

    def to_piano(self, uv: np.ndarray) -> np.ndarray:
        """Image (..., 2) px -> piano-frame (..., 2) points (m) on the white-key-top plane."""
        return _apply(self.homography, uv)

    def override_toml(self) -> str:
        """This calibration as the manifest's keyboard override, one TOML line for a song's
        ``[[songs]]`` entry: ``keyboard = { corners = [[u, v] x4], lowest_pitch = N }`` (the
        visible white keys' outer corners: front-left, front-right, back-right, back-left)."""
        whites = [k for k in self.keys if not k.black]
        if not whites:
            return ""
        first, last = whites[0].polygon_px, whites[-1].polygon_px
        corners = [first[0], last[1], last[2], first[3]]
        text = ", ".join(f"[{u:.0f}, {v:.0f}]" for u, v in corners)
        return f"keyboard = {{ corners = [{text}], lowest_pitch = {whites[0].pitch} }}"

    def to_json(self, frame_index: int) -> dict[str, Any]:
        """The keyboard.json document (columns documented in :mod:`pandora_data.tables`)."""
        h = self.homography / self.homography[2, 2]
        return {
            "homography": h.tolist(),
            "image_size": [int(self.image_size[0]), int(self.image_size[1])],
            "frame_index": int(frame_index),
            "method": self.method,
            "pitch_range": [int(self.pitch_range[0]), int(self.pitch_range[1])],
            "keys": [{"pitch": k.pitch, "black": k.black,
                      "polygon_px": np.round(k.polygon_px, 2).tolist()} for k in self.keys],
            "residual_px": round(float(self.residual_px), 4),
            "confidence": round(float(self.confidence), 4),
            "player_side": self.player_side,
        }


# -- model geometry in any octave -----------------------------------------------------------------
@dataclass(frozen=True)
class _Model:
    pitch_m: float  # white-key pitch along y (m)
    octave_m: float  # one octave along y (m)
    white_front: float  # x of the white keys' front edge (m)
    back: float  # x of the keys' back edge (m)
    black_front: float  # x of the black keys' front end (m)
    black_half_y: float
    white_half_y: float


@functools.cache
def _model() -> _Model:
    g = piano.geometry()
    w = ~g.is_black
    yw = g.center[w, 1]
    c4 = piano.pitch_to_key(60)
    return _Model(
        pitch_m=float(np.median(np.diff(yw))),
        octave_m=float(g.center[c4 + 12, 1] - g.center[c4, 1]),
        white_front=float(np.median(g.front_x[w])),
        back=float(np.median(g.back_x[w])),
        black_front=float(np.median(g.front_x[g.is_black])),
        black_half_y=float(np.median(g.half_size[g.is_black, 1])),
        white_half_y=float(np.median(g.half_size[w, 1])),
    )


def _key_y(pitch: int) -> float:
    """y of a key centre (m) for any pitch: the model's own keys, else its octave pattern repeated."""
    g = piano.geometry()
    if piano.LOWEST_PITCH <= pitch <= piano.HIGHEST_PITCH:
        return float(g.center[piano.pitch_to_key(pitch), 1])
    ref = 60 + (pitch - 60) % 12
    return float(g.center[piano.pitch_to_key(ref), 1] + (pitch - ref) / 12 * _model().octave_m)


def _real_black_y(pitch: int) -> float:
    """Where a real keyboard's black key sits (m): at the back, the 12 semitones of an octave are
    about equally spaced (C#-D# ~1.17 white keys apart, D#-F# ~1.75), unlike the model's black keys,
    which sit on the white-key boundaries. Used to recognise black keys in images."""
    m = _model()
    c = pitch - pitch % 12
    left_edge_c = _key_y(c) - 0.5 * m.pitch_m
    return left_edge_c + (pitch % 12 + 0.5) * m.octave_m / 12


def _key_box(pitch: int) -> tuple[float, float, float, float]:
    """(x_front, x_back, y_low, y_high) of a key top's box (m), for any pitch."""
    m = _model()
    y = _key_y(pitch)
    if piano.LOWEST_PITCH <= pitch <= piano.HIGHEST_PITCH:
        g = piano.geometry()
        k = piano.pitch_to_key(pitch)
        c, h = g.center[k], g.half_size[k]
        return c[0] + h[0], c[0] - h[0], y - h[1], y + h[1]
    if piano.is_black(pitch):
        return m.black_front, m.back, y - m.black_half_y, y + m.black_half_y
    return m.white_front, m.back, y - m.white_half_y, y + m.white_half_y


# -- small geometry helpers ------------------------------------------------------------------------
def _apply(h: np.ndarray, pts: np.ndarray) -> np.ndarray:
    pts = np.asarray(pts, dtype=float)
    flat = pts.reshape(-1, 2)
    q = flat @ h[:, :2].T + h[:, 2]
    return (q[:, :2] / q[:, 2:3]).reshape(pts.shape)


def _unit(v: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return v / np.maximum(n, 1e-12)


def _direction(g: np.ndarray, m: np.ndarray, axis: int, eps: float = 1e-3) -> np.ndarray:
    """Image unit directions (n, 2) of +x (axis 0) or +y (axis 1) of the piano frame at m (n, 2)."""
    d = np.zeros(2)
    d[axis] = eps
    return _unit(_apply(g, m + d) - _apply(g, m - d))


def _sample(gray: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Bilinear grey values at (..., 2) image points (u, v); NaN outside the image."""
    uv = np.asarray(uv, dtype=float)
    h, w = gray.shape
    vals = map_coordinates(gray, [uv[..., 1].ravel(), uv[..., 0].ravel()], order=1,
                           mode="nearest").reshape(uv.shape[:-1])
    inside = (uv[..., 0] >= 0) & (uv[..., 0] <= w - 1) & (uv[..., 1] >= 0) & (uv[..., 1] <= h - 1)
    return np.where(inside, vals, np.nan)


def _inside(uv: np.ndarray, size: tuple[int, int], margin: float = 0.0) -> np.ndarray:
    w, h = size
    return ((uv[..., 0] >= margin) & (uv[..., 0] <= w - 1 - margin)
            & (uv[..., 1] >= margin) & (uv[..., 1] <= h - 1 - margin))


def _player_side(front_dir: np.ndarray) -> str:
    fu, fv = front_dir
    if abs(fv) >= abs(fu):
        return "bottom" if fv > 0 else "top"
    return "right" if fu > 0 else "left"


def to_gray(image: np.ndarray) -> np.ndarray:
    """A float32 grey image from a grey, RGB or BGR uint8 image (channel order barely matters)."""
    img = np.asarray(image)
    if img.ndim == 3:
        img = img.astype(np.float32).mean(axis=2)
    return img.astype(np.float32)


# -- background ------------------------------------------------------------------------------------
def background(frames: Sequence[np.ndarray], masks: Sequence[np.ndarray | None] | None = None
               ) -> np.ndarray:
    """Temporal median of grey frames: hands move, keys do not.

    Args:
        frames: grey (h, w) images (any dtype).
        masks: optional per-frame bool (h, w) masks of pixels to ignore (e.g. tracked hands); a
            pixel hidden in every frame falls back to the plain median.

    Returns:
        (h, w) float32 image.
    """
    stack = np.stack([np.asarray(f, dtype=np.float32) for f in frames])
    plain = np.median(stack, axis=0)
    if masks is None or all(m is None for m in masks):
        return plain.astype(np.float32)
    hidden = np.stack([np.zeros(stack.shape[1:], bool) if m is None else m for m in masks])
    stack[hidden] = np.nan
    seen = (~hidden).sum(axis=0)
    out = plain.copy()
    enough = seen >= 1  # an unhidden look beats a median the hand dominates
    if enough.any():
        out[enough] = np.nanmedian(stack[:, enough], axis=0)
    return out.astype(np.float32)


# -- step 1-2: black-key blobs and their row ------------------------------------------------------
@dataclass
class _Blobs:
    centre: np.ndarray  # (n, 2) px
    axis: np.ndarray  # (n, 2) unit long axis
    length: np.ndarray  # (n,) px
    width: np.ndarray  # (n,) px


def _line_kernel(length: int, angle_deg: float) -> np.ndarray:
    k = np.zeros((length, length), np.uint8)
    c = (length - 1) / 2
    t = np.deg2rad(angle_deg)
    d = c * np.array([np.cos(t), np.sin(t)])
    p0 = np.round((c - d[0], c - d[1])).astype(int)
    p1 = np.round((c + d[0], c + d[1])).astype(int)
    cv2.line(k, tuple(int(v) for v in p0), tuple(int(v) for v in p1), 1, 1)
    return k


def _black_blobs(gray: np.ndarray, kernel: int, angle_deg: float) -> _Blobs:
    """Dark bars narrower than ``kernel`` px measured along ``angle_deg`` (image degrees).

    A line-shaped closing kernel across the keys fills the black keys but not a dark line running
    along the keyboard (e.g. the shadow at the keys' back end), which would otherwise join all
    black keys into one comb-shaped blob.
    """
    g8 = np.clip(gray, 0, 255).astype(np.uint8)
    hat = cv2.morphologyEx(g8, cv2.MORPH_BLACKHAT, _line_kernel(kernel, angle_deg))
    _, mask = cv2.threshold(hat, 0, 255, cv2.THRESH_BINARY + cv2.THRESH_OTSU)
    contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    cs, ax, ls, ws = [], [], [], []
    for c in contours:
        area = cv2.contourArea(c)
        if area < _MIN_BLOB_AREA_PX:
            continue
        (cu, cv), (rw, rh), ang = cv2.minAreaRect(c)
        length, width = max(rw, rh), min(rw, rh)
        if width < 1 or not _BLOB_ASPECT_RANGE[0] <= length / width <= _BLOB_ASPECT_RANGE[1]:
            continue
        if area / (rw * rh) < _MIN_BLOB_FILL:
            continue
        t = np.deg2rad(ang)
        a = np.array([np.cos(t), np.sin(t)])
        if rh > rw:
            a = np.array([-a[1], a[0]])
        cs.append((cu, cv))
        ax.append(a)
        ls.append(length)
        ws.append(width)
    return _Blobs(np.array(cs, float).reshape(-1, 2), np.array(ax, float).reshape(-1, 2),
                  np.array(ls, float), np.array(ws, float))


def _find_row(b: _Blobs) -> np.ndarray:
    """Indices of the largest set of collinear, alike blobs across the row line (may be empty)."""
    n = len(b.length)
    if n < 2:
        return np.zeros(0, int)
    dist = np.linalg.norm(b.centre[:, None] - b.centre[None], axis=2)
    np.fill_diagonal(dist, np.inf)
    best = np.zeros(0, int)
    for i in range(n):
        for j in np.argsort(dist[i])[:_ROW_NEIGHBOURS]:
            if not np.isfinite(dist[i, j]):
                continue
            inl = _row_inliers(b, b.centre[i], _unit(b.centre[j] - b.centre[i]), i)
            if len(inl) > len(best):
                best = inl
    if len(best) >= 2:
        # Refit the line through all inliers (total least squares), then re-collect once.
        c = b.centre[best]
        mean = c.mean(axis=0)
        _, _, vt = np.linalg.svd(c - mean)
        ref = best[np.argsort(np.abs(b.length[best] - np.median(b.length[best])))[0]]
        again = _row_inliers(b, mean, vt[0], ref)
        if len(again) >= len(best):
            best = again
    return best


def _row_inliers(b: _Blobs, p: np.ndarray, d: np.ndarray, ref: int) -> np.ndarray:
    if abs(b.axis[ref] @ d) > _ROW_MAX_AXIS_DOT:
        return np.zeros(0, int)
    rel = b.centre - p
    off = np.abs(rel[:, 0] * d[1] - rel[:, 1] * d[0])
    ratio = b.length / b.length[ref]
    ok = (
        (off < _ROW_LINE_TOL * b.length[ref])
        & (ratio < _ROW_LENGTH_RATIO) & (ratio > 1 / _ROW_LENGTH_RATIO)
        & (np.abs(b.axis @ d) < _ROW_MAX_AXIS_DOT)
        & (np.abs(b.axis[:, 0] * b.axis[ref, 1] - b.axis[:, 1] * b.axis[ref, 0]) < _ROW_MAX_AXIS_SIN)
    )
    return np.nonzero(ok)[0]


# -- step 3: front side ----------------------------------------------------------------------------
def _white_extent(gray: np.ndarray, starts: np.ndarray, dirs: np.ndarray, cap: float,
                  thr: float) -> np.ndarray:
    """Distance (px) along each ray until the image turns darker than thr (capped)."""
    s = np.arange(1.0, cap, 1.0)
    pts = starts[:, None, :] + s[None, :, None] * dirs[:, None, :]
    vals = _sample(gray, pts)
    dark = ~(vals >= thr)  # NaN (outside) counts as dark
    first = np.where(dark.any(axis=1), dark.argmax(axis=1), len(s))
    return np.concatenate([[0.0], s])[first]


def _front_side(gray: np.ndarray, b: _Blobs, row: np.ndarray, d_row: np.ndarray
                ) -> tuple[np.ndarray, float, float, float]:
    """Image direction toward the player, its margin (0..1), and white/black grey levels."""
    order = row[np.argsort(b.centre[row] @ d_row)]
    c, ln = b.centre[order], b.length[order]
    normal = np.array([-d_row[1], d_row[0]])
    mids = 0.5 * (c[1:] + c[:-1])
    gaps = np.linalg.norm(c[1:] - c[:-1], axis=1)
    white = float(np.nanmedian(_sample(gray, mids))) if len(mids) else 255.0
    black = float(np.nanmedian(_sample(gray, c)))
    thr = 0.5 * (white + black)
    # Rays along the midpoint lines between black keys of one group: a white key's back part,
    # which continues past the black keys' front ends and stops just past their back ends.
    near = gaps < 1.5 * np.median(gaps)
    lm = np.median(ln)
    ext = {}
    for sgn in (1.0, -1.0):
        starts = mids[near] + sgn * 0.5 * lm * normal
        dirs = np.repeat((sgn * normal)[None], len(starts), axis=0)
        ext[sgn] = float(np.median(_white_extent(gray, starts, dirs, _FRONT_EXTENT_CAP * lm, thr)))
    sgn = 1.0 if ext[1.0] >= ext[-1.0] else -1.0
    margin = float(np.clip(abs(ext[1.0] - ext[-1.0]) / (_SIDE_MARGIN * lm), 0.0, 1.0))
    return sgn * normal, margin, white, black


# -- step 4: 1-D fit of the black keys' positions -------------------------------------------------
@dataclass
class _Fit1D:
    poly: np.ndarray  # t (rectified px) as a polynomial of y (m), highest power first
    pitches: np.ndarray  # (n,) virtual pitch of each row blob (-1 unmatched)
    matched: int
    missing: int
    spurious: int

    @property
    def grouping(self) -> float:
        return self.matched / max(1, self.matched + self.missing + self.spurious)


def _black_virtual() -> tuple[np.ndarray, np.ndarray]:
    p = np.array([q for q in range(*_VIRTUAL_PITCHES) if piano.is_black(q)])
    return p, np.array([_real_black_y(int(q)) for q in p])


def _match_1d(t: np.ndarray, yb: np.ndarray, poly: np.ndarray
              ) -> tuple[float, np.ndarray, int, int, int]:
    """Nearest-key matching of blob positions t to the keys' predicted positions poly(yb)."""
    pred = np.polyval(poly, yb)
    if np.any(np.diff(pred) <= 0):
        return -np.inf, np.full(len(t), -1), 0, len(t), len(t)
    slope = np.gradient(pred, yb)
    idx = np.clip(np.searchsorted(pred, t), 1, len(pred) - 1)
    idx = np.where(np.abs(t - pred[idx - 1]) < np.abs(t - pred[idx]), idx - 1, idx)
    tol = _MATCH_TOL * slope[idx] * _model().pitch_m
    keys = np.where(np.abs(t - pred[idx]) < tol, idx, -1)
    for k in np.unique(keys[keys >= 0]):  # one blob per key: keep the nearest
        dup = np.nonzero(keys == k)[0]
        if len(dup) > 1:
            keep = dup[np.argmin(np.abs(t[dup] - pred[k]))]
            keys[dup[dup != keep]] = -1
    matched = int((keys >= 0).sum())
    tol_ends = _MATCH_TOL * slope * _model().pitch_m
    span = (pred > t.min() - tol_ends) & (pred < t.max() + tol_ends)
    missing = int(span.sum()) - matched
    spurious = len(t) - matched
    return matched - 0.5 * missing - 0.5 * spurious, keys, matched, missing, spurious


def _grow_1d(t: np.ndarray, yb: np.ndarray, poly: np.ndarray
             ) -> tuple[tuple[float, np.ndarray, int, int, int], np.ndarray]:
    """From a seed map, alternately match and refit (degree grows with the matches: perspective
    and mild lens distortion bend the map)."""
    res = _match_1d(t, yb, poly)
    for _ in range(_GROW_ITERS):
        keys = res[1]
        m = keys >= 0
        n = int(m.sum())
        if n < 2:
            break
        deg = 1 if n < _QUAD_MIN_MATCHES else 2
        new_poly = np.polyfit(yb[keys[m]], t[m], deg)
        new = _match_1d(t, yb, new_poly)
        if new[0] < res[0] or np.array_equal(new[1], keys):
            if new[0] >= res[0]:
                res, poly = new, new_poly
            break
        res, poly = new, new_poly
    return res, poly


def _fit_1d(t: np.ndarray) -> _Fit1D:
    """Matches sorted rectified black-key positions t (px) to the model's black keys.

    Seeds: every pair of neighbouring blobs taken as every pair of neighbouring black keys of one
    octave (other octaves give the same fit shifted; the octave is chosen later).
    """
    pb, yb = _black_virtual()
    ref = np.nonzero((pb >= 54) & (pb < 67))[0]  # seeds near the middle of the keyboard
    best: tuple | None = None
    for i in range(len(t) - 1):
        for k in ref:
            a = (t[i + 1] - t[i]) / (yb[k + 1] - yb[k])
            if a <= 0:
                continue
            res, poly = _grow_1d(t, yb, np.array([a, t[i] - a * yb[k]]))
            if best is None or res[0] > best[0][0]:
                best = (res, poly)
    if best is None:
        return _Fit1D(np.array([1.0, 0.0]), np.full(len(t), -1), 0, len(t), 0)
    (_, keys, matched, missing, spurious), poly = best
    pitches = np.where(keys >= 0, pb[np.maximum(keys, 0)], -1)
    return _Fit1D(poly, pitches, matched, missing, spurious)


def _initial_map(ends_f: np.ndarray, centres: np.ndarray, ends_b: np.ndarray,
                 pitches: np.ndarray, pitch_px: float) -> np.ndarray:
    """piano -> image homography from the matched black keys' ends and centres (RANSAC)."""
    m = _model()
    sel = pitches >= 0
    ys = np.array([_real_black_y(int(p)) for p in pitches[sel]])
    xs = (m.black_front, 0.5 * (m.black_front + m.back), m.back)
    src = np.concatenate([np.stack([np.full_like(ys, x), ys], axis=1) for x in xs])
    dst = np.concatenate([ends_f[sel], centres[sel], ends_b[sel]])
    g, _ = cv2.findHomography(src.astype(np.float64), dst.astype(np.float64), cv2.RANSAC,
                              _INIT_RANSAC_PITCH * pitch_px)
    if g is None:
        raise _fail("black keys do not fit a plane", 30)
    return g / g[2, 2]


# -- step 5: features and the homography fit ------------------------------------------------------
@dataclass
class _Features:
    model: np.ndarray  # (n, 2) piano-frame points (m)
    measured: np.ndarray  # (n, 2) image points found (px)
    normal: np.ndarray  # (n, 2) image unit direction the measurement constrains
    kind: np.ndarray  # (n,) 0 gap, 1 front edge, 2 back edge
    level: np.ndarray  # (n,) gap search level index (for key-width regularity), -1 for edges
    searched_gaps: int


def _white_pitches(lo: int, hi: int) -> list[int]:
    return [p for p in range(lo, hi + 1) if not piano.is_black(p)]


def _feature_points(lo: int, hi: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Model points to search: (points (n, 2), kind (n,), level (n,))."""
    m = _model()
    whites = _white_pitches(lo, hi)
    pts, kind, level = [], [], []
    strip = [m.black_front + f * (m.white_front - m.black_front) for f in _FRONT_STRIP_FRACS]
    back = [m.back + f * (m.black_front - m.back) for f in _BACK_LEVEL_FRACS]
    for w1, w2 in zip(whites[:-1], whites[1:], strict=True):
        ye = 0.5 * (_key_y(w1) + _key_y(w2))
        for li, x in enumerate(strip):
            pts.append((x, ye))
            kind.append(0)
            level.append(li)
        if w2 - w1 == 1:  # E|F or B|C: no black key between, the gap runs the full length
            for li, x in enumerate(back):
                pts.append((x, ye))
                kind.append(0)
                level.append(len(strip) + li)
    for w in whites:
        pts.append((m.white_front, _key_y(w)))
        kind.append(1)
        level.append(-1)
        yb = _back_white_y(w)
        if yb is not None:
            pts.append((m.back, yb))
            kind.append(2)
            level.append(-1)
    return np.array(pts, float).reshape(-1, 2), np.array(kind, int), np.array(level, int)


def _back_white_y(w: int) -> float | None:
    """Middle of the widest part of white key w's back end that no black key covers."""
    _, _, lo, hi = _key_box(w)
    cuts = [(lo, hi)]
    for nb in (w - 1, w + 1):
        if piano.is_black(nb):
            _, _, blo, bhi = _key_box(nb)
            cuts = [seg for a, z in cuts for seg in ((a, min(z, blo)), (max(a, bhi), z)) if
                    seg[1] - seg[0] > 0]
    if not cuts:
        return None
    a, z = max(cuts, key=lambda s: s[1] - s[0])
    return 0.5 * (a + z) if z - a > 0.3 * (hi - lo) else None


def _measure(gray: np.ndarray, g: np.ndarray, pts: np.ndarray, kind: np.ndarray,
             level: np.ndarray, white: float, black: float) -> _Features:
    """Searches each model point's feature along a 1-D image line; keeps the ones found."""
    m = _model()
    contrast = max(white - black, 1.0)
    size = (gray.shape[1], gray.shape[0])
    uv = _apply(g, pts)
    pitch_px = np.linalg.norm(_apply(g, pts + [0, m.pitch_m]) - uv, axis=1)
    keep = _inside(uv, size, 2.0)
    out_m, out_q, out_n, out_k, out_l = [], [], [], [], []
    for is_gap in (True, False):
        sel = np.nonzero(keep & ((kind == 0) == is_gap))[0]
        if not len(sel):
            continue
        axis = 1 if is_gap else 0
        nrm = _direction(g, pts[sel], axis)
        if is_gap:
            half = _GAP_SEARCH * pitch_px[sel]
        else:
            half = np.linalg.norm(_apply(g, pts[sel] + [_EDGE_SEARCH_M, 0]) - uv[sel], axis=1)
        nsteps = int(np.ceil(half.max() / _SAMPLE_STEP_PX))
        s = np.linspace(-1.0, 1.0, 2 * nsteps + 1)[None, :] * half[:, None]
        line = uv[sel, None, :] + s[..., None] * nrm[:, None, :]
        prof = _sample(gray, line)
        for r, i in enumerate(sel):
            p, ss = prof[r], s[r]
            if np.isnan(p).any():
                continue
            q = (_find_gap(p, ss, contrast) if is_gap
                 else _find_edge(p, ss, contrast, white, black, kind[i]))
            if q is None:
                continue
            out_m.append(pts[i])
            out_q.append(uv[i] + q * nrm[r])
            out_n.append(nrm[r])
            out_k.append(kind[i])
            out_l.append(level[i])
    searched = int((keep & (kind == 0)).sum())
    return _Features(np.array(out_m, float).reshape(-1, 2), np.array(out_q, float).reshape(-1, 2),
                     np.array(out_n, float).reshape(-1, 2), np.array(out_k, int),
                     np.array(out_l, int), searched)


def _find_gap(p: np.ndarray, s: np.ndarray, contrast: float) -> float | None:
    """Offset of the dark line between two white keys in a profile, or None."""
    i = int(np.argmin(p))
    n = len(p)
    if i < 0.1 * n or i > 0.9 * n:
        return None
    depth = np.percentile(p, 75) - p[i]
    if depth < max(_MIN_GAP_DEPTH, _GAP_DEPTH_FRAC * contrast):
        return None
    return _subsample(p, s, i)


def _find_edge(p: np.ndarray, s: np.ndarray, contrast: float, white: float, black: float,
               kind: int) -> float | None:
    """Offset of the keys' end (front edge: kind 1, +s outward; back edge: kind 2, -s outward)."""
    step = s[1] - s[0]
    lag = max(1, int(round(1.0 / step)))  # gradient over +-1 px
    grad = np.zeros_like(p)
    grad[lag:-lag] = (p[2 * lag:] - p[:-2 * lag]) / (2 * lag * step)
    inward = -1 if kind == 1 else 1  # which way along s the keys lie
    thr = black + _WHITE_LEVEL_FRAC * (white - black)
    lag_in = max(1, int(round(2.0 / step)))
    idx = np.arange(len(p))
    inner = np.clip(idx + inward * lag_in, 0, len(p) - 1)
    ok = (np.abs(grad) >= _MIN_EDGE_FRAC * contrast) & (p[inner] >= thr)
    ok[:lag] = ok[-lag:] = False
    if not ok.any():
        return None
    i = int(np.argmax(np.where(ok, np.abs(grad), -np.inf)))
    return _subsample(-np.abs(grad), s, i)


def _subsample(p: np.ndarray, s: np.ndarray, i: int) -> float:
    if 0 < i < len(p) - 1:
        den = p[i - 1] - 2 * p[i] + p[i + 1]
        if den > 1e-9:
            return float(s[i] + 0.5 * (p[i - 1] - p[i + 1]) / den * (s[1] - s[0]))
    return float(s[i])


def _norms(size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    si = float(max(size))
    ti = np.diag([1 / si, 1 / si, 1.0])
    tp = np.diag([_NORM_PIANO_M, _NORM_PIANO_M, 1.0])
    return ti, tp


def _fit_homography(g0: np.ndarray, f: _Features, size: tuple[int, int], scale_px: float
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Robust point-to-line fit of G (piano -> image). Returns (G, per-feature residuals px)."""
    ti, tp = _norms(size)
    gn = ti @ g0 @ tp
    gn = gn / gn[2, 2]
    mn = f.model / _NORM_PIANO_M
    si = float(max(size))

    def resid(p: np.ndarray) -> np.ndarray:
        h = np.append(p, 1.0).reshape(3, 3)
        uv = _apply(h, mn) * si
        return np.einsum("ij,ij->i", uv - f.measured, f.normal)

    sol = least_squares(resid, gn.ravel()[:8], loss="soft_l1", f_scale=scale_px, x_scale="jac")
    gfit = np.linalg.inv(ti) @ np.append(sol.x, 1.0).reshape(3, 3) @ np.linalg.inv(tp)
    return gfit / gfit[2, 2], resid(sol.x)


@dataclass
class _Refined:
    g: np.ndarray
    residual_px: float
    features: _Features
    inliers: np.ndarray
    pitch_px: float


def _refine(gray: np.ndarray, g: np.ndarray, lo: int, hi: int, white: float, black: float,
            iters: int = _REFINE_ITERS) -> _Refined:
    size = (gray.shape[1], gray.shape[0])
    pts, kind, level = _feature_points(lo, hi)
    res = None
    for _ in range(iters):
        f = _measure(gray, g, pts, kind, level, white, black)
        pitch_px = _pitch_px(g, lo, hi)
        if len(f.model) < 8 or not (f.kind == 0).any() or not (f.kind > 0).any():
            raise KeyboardNotFound("too few white-key gaps and edges found to fit a homography")
        scale = _ROBUST_SCALE * pitch_px
        g, r = _fit_homography(g, f, size, scale)
        inl = np.abs(r) < _INLIER_SCALES * scale
        res = _Refined(g, float(np.sqrt(np.mean(r[inl] ** 2))) if inl.any() else np.inf, f, inl,
                       _pitch_px(g, lo, hi))
    assert res is not None
    return res


def _pitch_px(g: np.ndarray, lo: int, hi: int) -> float:
    """Median image width of a white key (px) over the pitch range."""
    m = _model()
    ys = np.array([_key_y(p) for p in _white_pitches(lo, hi)])
    x = 0.5 * (m.black_front + m.white_front)
    a = _apply(g, np.stack([np.full_like(ys, x), ys], axis=1))
    b = _apply(g, np.stack([np.full_like(ys, x), ys + m.pitch_m], axis=1))
    return float(np.median(np.linalg.norm(b - a, axis=1)))


def _width_regularity(h: np.ndarray, f: _Features, inl: np.ndarray) -> float:
    """Coefficient of variation of white-key widths from consecutive detected gaps (piano m)."""
    m = _model()
    widths = []
    for lev in np.unique(f.level[(f.kind == 0) & inl]):
        sel = np.nonzero((f.kind == 0) & inl & (f.level == lev))[0]
        if len(sel) < 2:
            continue
        order = sel[np.argsort(f.model[sel, 1])]
        y_det = _apply(h, f.measured[order])[:, 1]
        y_mod = f.model[order, 1]
        dm = np.diff(y_mod)
        one = np.abs(dm - m.pitch_m) < 0.1 * m.pitch_m  # neighbouring gaps only
        widths.extend(np.diff(y_det)[one])
    if len(widths) < 3:
        return 1.0
    w = np.asarray(widths)
    mad = 1.4826 * np.median(np.abs(w - np.median(w)))
    return float(mad / max(np.median(w), 1e-9))


def _excess_cv(cv_w: float, residual_px: float, pitch_px: float) -> float:
    """Width variation beyond what the gaps' measurement noise explains (a width is the difference
    of two gap positions, each as noisy as the residual)."""
    noise = np.sqrt(2.0) * residual_px / max(pitch_px, 1e-9)
    return float(np.sqrt(max(0.0, cv_w**2 - noise**2)))


# -- step 6: visible keys and octave ---------------------------------------------------------------
def _key_passes(gray: np.ndarray, g: np.ndarray, pitch: int, white: float, black: float) -> bool:
    """Whether the image shows key `pitch` where G puts it (white bright, black dark)."""
    m = _model()
    size = (gray.shape[1], gray.shape[0])
    y = _key_y(pitch)
    if piano.is_black(pitch):
        pts = np.array([[0.5 * (m.back + m.black_front), _real_black_y(pitch)]])
        uv = _apply(g, pts)
        if not _inside(uv, size).all():
            return False
        return float(_sample(gray, uv)[0]) < black + _BLACK_LEVEL_FRAC * (white - black)
    x = 0.5 * (m.black_front + m.white_front)
    dy = 0.25 * m.pitch_m
    uv = _apply(g, np.array([[x, y - dy], [x, y], [x, y + dy]]))
    if not _inside(uv, size).all():
        return False
    return float(np.median(_sample(gray, uv))) > black + _WHITE_LEVEL_FRAC * (white - black)


def _walk(gray: np.ndarray, g: np.ndarray, core: int, white: float, black: float,
          limits: tuple[int, int] = (_VIRTUAL_PITCHES[0] + 1, _VIRTUAL_PITCHES[1] - 2)
          ) -> tuple[int, int]:
    """The run of keys around ``core`` that the image shows where G puts them (white keys bright,
    black keys dark), bridging short failures (hand residue in the median)."""
    def extend(start: int, step: int, limit: int) -> int:
        last = start
        p = start + step
        while (p - limit) * step <= 0:
            if _key_passes(gray, g, p, white, black):
                last = p
                p += step
                continue
            # a failing key: allow a short gap if the keys after it pass (hand residue)
            fails = 1
            while fails <= _WALK_MAX_GAP and not _key_passes(gray, g, p + fails * step, white,
                                                             black):
                fails += 1
            if fails <= _WALK_MAX_GAP:
                nxt = p + fails * step
                ahead = [nxt + j * step for j in range(_WALK_LOOKAHEAD)]
                if all(_key_passes(gray, g, q, white, black) for q in ahead):
                    last = ahead[-1]
                    p = ahead[-1] + step
                    continue
            # or a longer stretch (an occluder: a music stand, a hand that stays) if a whole
            # octave after it passes
            resume = _after_occluder(gray, g, p, step, limit, white, black)
            if resume is None:
                break
            last = resume
            p = resume + step
        return last

    start = core
    while not _key_passes(gray, g, core, white, black):
        core += 1
        if core > min(limits[1], start + 12):
            return start, start
    new_lo = extend(core, -1, limits[0])
    new_hi = extend(core, 1, limits[1])
    # A keyboard ends on white keys; a black key at an end is only kept where the image cuts it.
    size = (gray.shape[1], gray.shape[0])
    while piano.is_black(new_lo) and new_lo < new_hi and _key_in_image(g, new_lo - 1, size):
        new_lo += 1
    while piano.is_black(new_hi) and new_hi > new_lo and _key_in_image(g, new_hi + 1, size):
        new_hi -= 1
    return new_lo, new_hi


def _trim_to_piano(lo: int, hi: int) -> tuple[int, int] | None:
    """The part of virtual range [lo, hi] (too long for a piano) that an octave placement puts
    inside A0..C8, the placement covering the most keys; None when more than
    :data:`_MAX_TRIMMED_KEYS` keys would go."""
    best: tuple[int, int, int] | None = None
    for shift in range(-12 * 20, 12 * 21, 12):
        a = max(lo + shift, piano.LOWEST_PITCH) - shift
        z = min(hi + shift, piano.HIGHEST_PITCH) - shift
        if z - a > (best[1] - best[0] if best else -1):
            best = (a, z, shift)
    if best is None or (hi - lo) - (best[1] - best[0]) > _MAX_TRIMMED_KEYS:
        return None
    return best[0], best[1]


def _after_occluder(gray: np.ndarray, g: np.ndarray, p: int, step: int, limit: int, white: float,
                    black: float) -> int | None:
    """Where the keys reappear after a stretch from ``p`` that fails: the last key of the first
    run of :data:`_WALK_HIDDEN_LOOKAHEAD` passing keys starting within :data:`_WALK_MAX_HIDDEN`
    keys, or None."""
    for j in range(1, _WALK_MAX_HIDDEN + 1):
        run = [p + (j + k) * step for k in range(_WALK_HIDDEN_LOOKAHEAD)]
        if (run[-1] - limit) * step > 0:
            return None
        if all(_key_passes(gray, g, q, white, black) for q in run):
            return run[-1]
    return None


def _key_in_image(g: np.ndarray, pitch: int, size: tuple[int, int]) -> bool:
    """Whether the middle of a key's top lies inside the image."""
    m = _model()
    y = _real_black_y(pitch) if piano.is_black(pitch) else _key_y(pitch)
    x = 0.5 * (m.back + m.black_front) if piano.is_black(pitch) else 0.5 * (
        m.black_front + m.white_front)
    return bool(_inside(_apply(g, np.array([[x, y]])), size).all())


def _octave_candidates(lo: int, hi: int, midi_pitches: Sequence[int] | None
                       ) -> list[dict[str, Any]]:
    """Octave shifts that put virtual range [lo, hi] inside A0..C8, best first."""
    notes = np.asarray(list(midi_pitches or []), int)
    out = []
    for shift in range(-12 * 20, 12 * 21, 12):
        a, z = lo + shift, hi + shift
        if a < piano.LOWEST_PITCH or z > piano.HIGHEST_PITCH:
            continue
        cover = float(((notes >= a) & (notes <= z)).mean()) if len(notes) else 0.0
        centre = abs(0.5 * (a + z) - (np.median(notes) if len(notes) else 64.5))
        out.append({"shift": shift, "pitch_range": [a, z], "midi_coverage": round(cover, 4),
                    "_centre": centre})
    out.sort(key=lambda c: (-c["midi_coverage"], c["_centre"]))
    for c in out:
        c.pop("_centre")
    return out


def _octave_verdict(cands: list[dict[str, Any]], midi_pitches: Sequence[int] | None
                    ) -> dict[str, Any]:
    """How the octave was decided: "image" (one placement fits), "midi" (the MIDI's pitches
    favour one clearly), else "guess" -- then ``octave_ambiguous`` is True, for align to settle
    from fingertip/onset agreement. Without MIDI the placement nearest the keyboard's middle is
    the guess."""
    if len(cands) == 1:
        source = "image"
    elif (midi_pitches and cands[0]["midi_coverage"] >= _OCTAVE_MIN_COVERAGE
          and cands[0]["midi_coverage"] - cands[1]["midi_coverage"] >= _OCTAVE_MARGIN):
        source = "midi"
    else:
        source = "guess"
    return {"octave_source": source, "octave_ambiguous": source == "guess"}


def _public(cands: list[dict[str, Any]]) -> list[dict[str, Any]]:
    return [{k: v for k, v in c.items() if k != "shift"} for c in cands]


def _shift_g(g: np.ndarray, dy: float) -> np.ndarray:
    """G' such that G'(x, y + dy) = G(x, y)."""
    t = np.array([[1.0, 0, 0], [0, 1.0, -dy], [0, 0, 1.0]])
    return g @ t


def _polygons(g: np.ndarray, lo: int, hi: int) -> list[KeyPolygon]:
    keys = []
    for p in range(lo, hi + 1):
        xf, xb, ylo, yhi = _key_box(p)
        corners = np.array([[xf, ylo], [xf, yhi], [xb, yhi], [xb, ylo]])
        keys.append(KeyPolygon(p, piano.is_black(p), _apply(g, corners)))
    return keys


# -- the detector ----------------------------------------------------------------------------------
def detect(image: np.ndarray, midi_pitches: Sequence[int] | None = None,
           min_confidence: float = DEFAULT_MIN_CONFIDENCE) -> KeyboardCalibration:
    """Finds the keyboard in an unoccluded image (e.g. :func:`background`) and calibrates it.

    Args:
        image: grey or colour image (h, w[, 3]).
        midi_pitches: the song's MIDI note pitches, to choose the octave when the visible keys
            alone do not fix it.
        min_confidence: below this, the detection counts as failed.

    Raises:
        KeyboardNotFound: no plausible keyboard (the message says what was missing).
    """
    gray = to_gray(image)
    longer = max(gray.shape)
    rows = []
    for kernel in sorted({max(5, int(round(f * longer)) | 1) for f in _BLACKHAT_SCALES}):
        for angle in _BLACKHAT_ANGLES_DEG:
            blobs = _black_blobs(gray, kernel, angle)
            row = _find_row(blobs)
            rows.append((len(row), kernel, angle, blobs, row))
    rows.sort(key=lambda r: -r[0])
    results: list[KeyboardCalibration] = []
    reasons: list[tuple[int, str]] = []
    for _, kernel, angle, blobs, row in rows[:_ROWS_TRIED]:
        try:
            results.append(_detect_at(gray, blobs, row, f"{kernel}px@{angle:.0f}deg",
                                      midi_pitches))
        except KeyboardNotFound as e:
            reasons.append((getattr(e, "progress", 0), str(e)))
    if results:
        best = max(results, key=lambda r: r.confidence)
        if best.confidence >= min_confidence:
            return best
        err = KeyboardNotFound(
            f"keyboard found but implausible (confidence {best.confidence:.2f} < "
            f"{min_confidence:.2f}, residual {best.residual_px:.2f} px)")
        err.suggestion = best.override_toml()
        raise err
    reasons.sort(key=lambda r: -r[0])
    raise KeyboardNotFound(reasons[0][1] if reasons else "no keyboard found")


def _fail(msg: str, progress: int) -> KeyboardNotFound:
    e = KeyboardNotFound(msg)
    e.progress = progress  # how far detection got, to report the most telling reason
    return e


def _detect_at(gray: np.ndarray, blobs: _Blobs, row: np.ndarray, kernel: str,
               midi_pitches: Sequence[int] | None) -> KeyboardCalibration:
    size = (gray.shape[1], gray.shape[0])
    if len(row) < MIN_BLACK_KEYS:
        raise _fail(f"no row of >= {MIN_BLACK_KEYS} black keys found "
                    f"(best row: {len(row)} dark bars)", len(row))
    c = blobs.centre[row]
    d_row = _unit(c[-1] - c[0]) if len(c) > 1 else np.array([1.0, 0.0])
    _, _, vt = np.linalg.svd(c - c.mean(axis=0))
    d_row = vt[0] if vt[0] @ d_row >= 0 else -vt[0]
    front, side_margin, white, black = _front_side(gray, blobs, row, d_row)
    if side_margin <= 0.0:
        raise _fail("cannot tell the front of the keys from the back", 10 + len(row))
    # Orient: t grows toward high pitch (the player's right): front rotated by -90 degrees.
    d_high = np.array([front[1], -front[0]])
    order = row[np.argsort(blobs.centre[row] @ d_high)]
    ax = blobs.axis[order] * np.sign(blobs.axis[order] @ front)[:, None]
    half = 0.5 * blobs.length[order][:, None]
    ends_f = blobs.centre[order] + half * ax
    ends_b = blobs.centre[order] - half * ax
    q = _rectifier(ends_f, ends_b, blobs.length[order])
    t = _apply(q, blobs.centre[order])[:, 0]
    fit = _fit_1d(t)
    if fit.matched < MIN_BLACK_KEYS or fit.grouping < _MIN_GROUPING:
        raise _fail(f"dark bars do not follow the black keys' 2-3 grouping ({fit.matched} "
                    f"matched, {fit.missing} missing, {fit.spurious} spurious)", 20 + fit.matched)
    # white-key width in rectified px (about image px: the rectifier keeps the row's length)
    y_mid = _real_black_y(int(np.median(fit.pitches[fit.pitches >= 0])))
    pitch_px = float(np.polyval(np.polyder(fit.poly), y_mid)) * _model().pitch_m
    g = _initial_map(ends_f, blobs.centre[order], ends_b, fit.pitches, pitch_px)
    matched = fit.pitches[fit.pitches >= 0]
    core = int(np.median(matched))
    lo, hi = _walk(gray, g, core, white, black)
    if len(_white_pitches(lo, hi)) < _MIN_VISIBLE_WHITE:
        raise _fail("white keys are not where the black keys put them", 35)
    ref = _refine(gray, g, lo, hi, white, black, iters=2)
    vlo, vhi = _walk(gray, ref.g, core, white, black)
    if len(_white_pitches(vlo, vhi)) < _MIN_VISIBLE_WHITE:
        raise _fail("white keys are not where the fitted homography puts them", 36)
    cands = _octave_candidates(vlo, vhi, midi_pitches)
    trimmed = 0
    if not cands:
        # A walk can run a key or two past a keyboard's end onto a bright case or a key cut by
        # the frame edge: keep the placement inside A0..C8 that covers the most of the run.
        inside = _trim_to_piano(vlo, vhi)
        if inside is None:
            raise _fail(f"{vhi - vlo + 1} keys seen: more than a piano has", 40)
        trimmed = (vhi - vlo) - (inside[1] - inside[0])
        vlo, vhi = inside
        cands = _octave_candidates(vlo, vhi, midi_pitches)
    shift = cands[0]["shift"]
    g = _shift_g(ref.g, _key_y(vlo + shift) - _key_y(vlo))
    plo, phi = vlo + shift, vhi + shift
    ref = _refine(gray, g, plo, phi, white, black, iters=2)
    # The refit can move the ends a little: walk once more on the final map, within A0..C8.
    plo, phi = _walk(gray, ref.g, core + shift, white, black,
                     (piano.LOWEST_PITCH, piano.HIGHEST_PITCH))
    keys = _polygons(ref.g, plo, phi)
    n_white = sum(not k.black for k in keys)
    if n_white < _MIN_VISIBLE_WHITE:
        raise _fail(f"only {n_white} white keys visible", 50)
    if ref.residual_px > _MAX_RESIDUAL_PITCH * ref.pitch_px:
        raise _fail(f"key edges do not fit one plane (residual {ref.residual_px:.2f} px, "
                    f"white key {ref.pitch_px:.1f} px)", 45)
    h, conf, parts, cv_w = _confidence(ref, fit, side_margin)
    front_img = _direction(ref.g, np.array([[0.0, _key_y((plo + phi) // 2)]]), 0)[0]
    details = {
        "blackhat_kernel": kernel,
        "black_keys_detected": int(len(row)),
        "black_keys_matched": int(((matched + shift >= plo) & (matched + shift <= phi)).sum()),
        "black_keys_missing": fit.missing,
        "dark_bars_spurious": fit.spurious,
        "features": int(len(ref.features.model)),
        "feature_inliers": int(ref.inliers.sum()),
        "white_key_px": round(ref.pitch_px, 3),
        "white_width_excess_cv": round(cv_w, 4),
        "confidence_parts": {k: round(v, 4) for k, v in parts.items()},
        "octave_candidates": _public(cands),
        **_octave_verdict(cands, midi_pitches),
        "white_level": round(white, 1),
        "black_level": round(black, 1),
        "keys_trimmed": trimmed,
    }
    return KeyboardCalibration(h, size, (plo, phi), keys, ref.residual_px, float(conf),
                               _player_side(front_img), "auto", details)


def _confidence(ref: Any, fit: Any, side_margin: float
                ) -> tuple[np.ndarray, float, dict[str, float], float]:
    """The image -> key-plane homography and the detection's confidence (0..1) with its parts:
    edge residual against the white-key width, black-key grouping, white-width regularity,
    front/back margin and the share of key gaps found.

    Returns:
        (h (3, 3), confidence, its parts, the white widths' excess coefficient of variation).
    """
    h = np.linalg.inv(ref.g)
    h /= h[2, 2]
    cv_w = _excess_cv(_width_regularity(h, ref.features, ref.inliers), ref.residual_px,
                      ref.pitch_px)
    gaps_found = int((ref.features.kind == 0).sum())
    parts = {
        "residual": float(np.clip(1 - ref.residual_px / (_RES_CONF_PITCH * ref.pitch_px), 0, 1)),
        "grouping": fit.grouping,
        "regularity": float(np.clip(1 - cv_w / _REG_CONF_CV, 0, 1)),
        "front_side": side_margin,
        "gaps_found": gaps_found / max(1, ref.features.searched_gaps),
    }
    conf = (parts["residual"] * parts["grouping"] * parts["regularity"] * parts["front_side"]
            * (0.5 + 0.5 * parts["gaps_found"]))
    return h, float(conf), parts, cv_w


def _rectifier(ends_f: np.ndarray, ends_b: np.ndarray, lengths: np.ndarray) -> np.ndarray:
    """Image -> rectified (t along the keys' row, r from the black keys' front to back) homography.

    The quadrilateral of the first and last black keys' ends, put on the lines fitted through all
    front ends and all back ends, is a rectangle on the keyboard plane.
    """
    def fit_line(p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        mean = p.mean(axis=0)
        _, _, vt = np.linalg.svd(p - mean)
        return mean, vt[0]

    def project(p: np.ndarray, line: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
        o, d = line
        return o + ((p - o) @ d) * d

    # Bars much longer or shorter than the typical black key (merged with a shadow, cut by a
    # hand) would tilt the lines; leave them out.
    good = np.nonzero(np.abs(lengths / np.median(lengths) - 1) < _GOOD_LENGTH_TOL)[0]
    if len(good) < 2:
        good = np.arange(len(lengths))
    lf, lb = fit_line(ends_f[good]), fit_line(ends_b[good])
    i0, i1 = good[0], good[-1]
    src = np.array([project(ends_f[i0], lf), project(ends_f[i1], lf),
                    project(ends_b[i1], lb), project(ends_b[i0], lb)], np.float32)
    length = float(np.linalg.norm(src[1] - src[0]))
    depth = float(np.median(lengths))
    dst = np.array([[0, 0], [length, 0], [length, depth], [0, depth]], np.float32)
    return cv2.getPerspectiveTransform(src, dst).astype(float)


# -- manual override -------------------------------------------------------------------------------
def from_corners(image: np.ndarray, corners: Sequence[Sequence[float]], lowest_pitch: int
                 ) -> KeyboardCalibration:
    """Calibration from the manifest's ``[songs.keyboard]`` override.

    Args:
        image: the (unoccluded) frame, grey or colour; used to count the white keys inside the
            corners and to measure how well the override fits the keys.
        corners: four [u, v] px: front-left, front-right, back-right, back-left corners of the
            visible keyboard, from the player's view (front = the player's side).
        lowest_pitch: MIDI pitch of the leftmost visible white key.

    Raises:
        StageError: a black ``lowest_pitch`` or degenerate corners.
    """
    gray = to_gray(image)
    size = (gray.shape[1], gray.shape[0])
    c = np.asarray(corners, float).reshape(4, 2)
    if piano.is_black(lowest_pitch):
        raise StageError(f"keyboard override: lowest_pitch {lowest_pitch} is a black key; give the "
                         "MIDI pitch of the leftmost visible white key")
    if not cv2.isContourConvex(c.astype(np.float32).reshape(-1, 1, 2)) or \
            abs(cv2.contourArea(c.astype(np.float32))) < 100:
        raise StageError("keyboard override: corners do not form a convex quadrilateral; give "
                         "front-left, front-right, back-right, back-left in that order")
    m = _model()
    width_px = 0.5 * (np.linalg.norm(c[1] - c[0]) + np.linalg.norm(c[2] - c[3]))
    depth_px = 0.5 * (np.linalg.norm(c[3] - c[0]) + np.linalg.norm(c[2] - c[1]))
    n0 = width_px / depth_px * (m.white_front - m.back) / m.pitch_m
    whites_above = len(_white_pitches(lowest_pitch, piano.HIGHEST_PITCH))
    lo_n = max(1, int(np.floor(_OVERRIDE_N_RANGE[0] * n0)))
    hi_n = min(whites_above, int(np.ceil(_OVERRIDE_N_RANGE[1] * n0)))
    if lo_n > hi_n:
        raise StageError(f"keyboard override: the corners span ~{n0:.0f} white keys but only "
                         f"{whites_above} lie above lowest_pitch {lowest_pitch}")
    best: tuple[float, int, np.ndarray] | None = None
    contrasts = {}
    for n in range(lo_n, hi_n + 1):
        g = _corner_map(c, lowest_pitch, n)
        score = _pattern_contrast(gray, g, lowest_pitch, n)
        contrasts[n] = score
        if best is None or score > best[0]:
            best = (score, n, g)
    assert best is not None
    score, n, g = best
    n_aspect = int(np.clip(round(n0), lo_n, hi_n))
    if not score > 0:  # no key pattern visible inside the corners: trust their aspect
        n, g = n_aspect, _corner_map(c, lowest_pitch, n_aspect)
    whites = _white_pitches(lowest_pitch, piano.HIGHEST_PITCH)[:n]
    plo, phi = whites[0], whites[-1]
    keys = _polygons(g, plo, phi)
    white_lvl = float(np.percentile(gray, 90))
    black_lvl = float(np.percentile(gray, 10))
    f = _measure(gray, g, *_feature_points(plo, phi), white_lvl, black_lvl)
    pitch_px = _pitch_px(g, plo, phi)
    h = np.linalg.inv(g)
    h /= h[2, 2]
    details: dict[str, Any] = {"white_keys_from_aspect": round(float(n0), 2),
                               "pattern_contrast": round(float(score), 2),
                               "features": int(len(f.model)), "white_key_px": round(pitch_px, 3)}
    if len(f.model) >= _MIN_OVERRIDE_FEATURES:
        r = np.einsum("ij,ij->i", _apply(g, f.model) - f.measured, f.normal)
        scale = _ROBUST_SCALE * pitch_px
        inl = np.abs(r) < _INLIER_SCALES * scale
        residual = float(np.sqrt(np.mean(r[inl] ** 2))) if inl.any() else float(np.abs(r).mean())
        cv_w = _excess_cv(_width_regularity(h, f, inl), residual, pitch_px)
        conf = float(np.clip(1 - residual / (_RES_CONF_PITCH * pitch_px), 0, 1)
                     * np.clip(1 - cv_w / _REG_CONF_CV, 0, 1))
        details["feature_inliers"] = int(inl.sum())
    else:
        # Nothing in the image to check the corners against: they are the user's word.
        residual, conf = 0.0, 1.0
        details["unchecked"] = True
    front_img = _unit(0.5 * (c[0] + c[1]) - 0.5 * (c[2] + c[3]))
    return KeyboardCalibration(h, size, (plo, phi), keys, residual, conf, _player_side(front_img),
                               "override", details)


def _corner_map(c: np.ndarray, lowest: int, n_white: int) -> np.ndarray:
    """piano -> image homography putting n_white white keys from `lowest` between the corners."""
    m = _model()
    whites = _white_pitches(lowest, piano.HIGHEST_PITCH)[:n_white]
    y0 = _key_y(whites[0]) - 0.5 * m.pitch_m
    y1 = _key_y(whites[-1]) + 0.5 * m.pitch_m
    dst = np.array([[m.white_front, y0], [m.white_front, y1], [m.back, y1], [m.back, y0]])
    return cv2.getPerspectiveTransform(dst.astype(np.float32), c.astype(np.float32)).astype(float)


def _pattern_contrast(gray: np.ndarray, g: np.ndarray, lowest: int, n_white: int) -> float:
    """Mean grey of white keys' back parts minus black keys' centres where G puts them."""
    m = _model()
    whites = _white_pitches(lowest, piano.HIGHEST_PITCH)[:n_white]
    blacks = [p for p in range(whites[0], whites[-1] + 1) if piano.is_black(p)]
    if not blacks:
        return 0.0
    xb = 0.5 * (m.back + m.black_front)
    pb = np.array([[xb, _real_black_y(p)] for p in blacks])
    pw = np.array([[xb, y] for w in whites if (y := _back_white_y(w)) is not None])
    vb = _sample(gray, _apply(g, pb))
    vw = _sample(gray, _apply(g, pw))
    return float(np.nanmean(vw) - np.nanmean(vb)) if np.isfinite(vb).any() else 0.0


# -- drawing ---------------------------------------------------------------------------------------
_WHITE_BGR = (0, 200, 0)
_BLACK_BGR = (0, 140, 255)
_LABEL_BGR = (255, 0, 255)
_OVERLAY_MIN_PX = 1280
_RENDER_SUPERSAMPLE = 4
_REAL_BLACK_WIDTH = 0.58  # a real black key's width, in white-key pitches
_NOTE_NAMES = ("C", "C#", "D", "D#", "E", "F", "F#", "G", "G#", "A", "A#", "B")


def pitch_name(pitch: int) -> str:
    """'C4' for 60."""
    return f"{_NOTE_NAMES[pitch % 12]}{pitch // 12 - 1}"


def draw_overlay(image_bgr: np.ndarray, cal: KeyboardCalibration) -> np.ndarray:
    """Draws key outlines (white keys green, black keys orange) and C-key labels on a copy.

    Small frames are enlarged by an integer factor (to >= ``_OVERLAY_MIN_PX`` on the longer side)
    so that one-pixel key gaps and labels stay legible.
    """
    out = np.ascontiguousarray(image_bgr.copy())
    if out.ndim == 2:
        out = cv2.cvtColor(out.astype(np.uint8), cv2.COLOR_GRAY2BGR)
    up = max(1, int(np.ceil(_OVERLAY_MIN_PX / max(out.shape[:2]))))
    if up > 1:
        out = cv2.resize(out, None, fx=up, fy=up, interpolation=cv2.INTER_CUBIC)
    # pixel centres: p_up = (p + 0.5) * up - 0.5
    zoom = np.array([[up, 0, 0.5 * (up - 1)], [0, up, 0.5 * (up - 1)], [0, 0, 1.0]])
    scale = max(out.shape[:2]) / 640.0
    thick = max(1, int(round(scale / 2)))
    for black in (False, True):
        for k in cal.keys:
            if k.black != black:
                continue
            poly = _apply(zoom, k.polygon_px)
            poly = np.round(poly * 16).astype(np.int32).reshape(-1, 1, 2)
            cv2.polylines(out, [poly], True, _BLACK_BGR if black else _WHITE_BGR, thick,
                          cv2.LINE_AA, shift=4)
    g = zoom @ np.linalg.inv(cal.homography)
    m = _model()
    for k in cal.keys:
        if k.pitch % 12 or k.black:
            continue
        # label just outside the front edge, toward the player
        p = _apply(g, np.array([[m.white_front + 0.02, _key_y(k.pitch)]]))[0]
        txt = pitch_name(k.pitch)
        (tw, th), _ = cv2.getTextSize(txt, cv2.FONT_HERSHEY_SIMPLEX, 0.35 * scale, thick)
        org = (int(p[0] - tw / 2), int(p[1] + th / 2))
        cv2.putText(out, txt, org, cv2.FONT_HERSHEY_SIMPLEX, 0.35 * scale, _LABEL_BGR, thick,
                    cv2.LINE_AA)
    cv2.putText(out, f"{cal.method} {pitch_name(cal.pitch_range[0])}-"
                     f"{pitch_name(cal.pitch_range[1])} res {cal.residual_px:.2f}px "
                     f"conf {cal.confidence:.2f} player {cal.player_side}",
                (int(8 * scale), int(out.shape[0] - 8 * scale)), cv2.FONT_HERSHEY_SIMPLEX,
                0.45 * scale, (0, 255, 255), thick, cv2.LINE_AA)
    return out


# -- synthetic views (tests, benchmarks, debugging) ------------------------------------------------
def render_model_keyboard(g: np.ndarray, image_size: tuple[int, int], pitch_range: tuple[int, int]
                          = (piano.LOWEST_PITCH, piano.HIGHEST_PITCH)) -> np.ndarray:
    """Draws the model keyboard seen through piano -> image homography ``g`` (BGR uint8).

    White keys are light with thin grey gaps, black keys dark, on a dark body (behind the keys)
    and a mid-grey floor; useful to test detection against known geometry. Black keys are drawn
    where and as wide as on a real keyboard (:func:`_real_black_y`), not as the model's boxes.
    """
    w, h = image_size
    m = _model()
    ss = _RENDER_SUPERSAMPLE  # drawn large and area-averaged down: edges land where g puts them
    img = np.full((h * ss, w * ss, 3), 120, np.uint8)
    up = np.array([[ss, 0, 0.5 * (ss - 1)], [0, ss, 0.5 * (ss - 1)], [0, 0, 1.0]]) @ g
    lo, hi = pitch_range
    y0 = _key_y(lo) - 0.5 * m.pitch_m
    y1 = _key_y(hi) + 0.5 * m.pitch_m

    def poly(pts: list[tuple[float, float]], colour: tuple[int, int, int]) -> None:
        uv = _apply(up, np.array(pts, float))
        cv2.fillPoly(img, [np.round(uv * 16).astype(np.int32)], colour, cv2.LINE_8, shift=4)

    body_back = m.back - 0.12
    poly([(m.back, y0 - 0.03), (m.back, y1 + 0.03), (body_back, y1 + 0.03),
          (body_back, y0 - 0.03)], (35, 35, 40))
    poly([(m.white_front + 0.012, y0 - 0.03), (m.white_front + 0.012, y1 + 0.03),
          (m.back, y1 + 0.03), (m.back, y0 - 0.03)], (30, 30, 30))
    poly([(m.white_front, y0), (m.white_front, y1), (m.back, y1), (m.back, y0)], (236, 238, 240))
    for p in _white_pitches(lo, hi)[:-1]:
        ye = _key_y(p) + 0.5 * m.pitch_m
        a, b = _apply(up, np.array([[m.white_front, ye], [m.back, ye]]))
        cv2.line(img, tuple(np.round(a * 16).astype(int)), tuple(np.round(b * 16).astype(int)),
                 (150, 150, 150), ss, cv2.LINE_8, shift=4)
    half = 0.5 * _REAL_BLACK_WIDTH * m.pitch_m
    for p in range(lo, hi + 1):
        if piano.is_black(p):
            y = _real_black_y(p)
            poly([(m.black_front, y - half), (m.black_front, y + half), (m.back, y + half),
                  (m.back, y - half)], (25, 22, 20))
    return cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA)
