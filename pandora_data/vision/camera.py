"""A pinhole camera recovered from the keyboard homography, and points lifted along its rays.

The calibrate stage maps image pixels to the white-key-top plane with a homography
(:mod:`pandora_data.vision.keyboard`). A fingertip above that plane is displaced by parallax; with
the camera recovered from the homography (focal length from its orthogonality constraints when
the view is tilted enough, else a typical field of view; principal point at the image centre), a
plane point is slid along its pixel's viewing ray to the fingertip's height.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

_DEFAULT_FOCAL_PER_WIDTH = 1.0  # ~53 deg horizontal field of view, typical of phones/webcams
_FOCAL_RANGE_PER_WIDTH = (0.4, 4.0)  # a focal estimate outside this is not believed
_MIN_TILT_FOR_FOCAL_DEG = 15.0  # nearer fronto-parallel, the focal length is unobservable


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
