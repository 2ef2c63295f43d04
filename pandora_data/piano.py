"""Keyboard geometry, the one source of truth: pitch <-> key index <-> piano-frame position.

Geometry is read from RoboPianist's own piano MJCF (compiled once, cached), so positions are exactly
the coordinates of robopianist's key geoms in the piano body frame: metres, +x toward the player
along the key length, y along the keyboard (low pitch at -y), z up.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from pandora_data.schema import NUM_KEYS

LOWEST_PITCH = 21  # A0
HIGHEST_PITCH = LOWEST_PITCH + NUM_KEYS - 1  # C8
# Where along a key a fingertip presses it, as a share of the key's half length in front of its
# centre.
_PRESS_FRACTION = 0.5
# The Shadow Hand's thumb is short and hangs below the palm's front: with the wrist flexed to its
# limit it reaches only ~4 mm below a white key top at the fingers' press point, but 12-20 mm at
# 0.8 (measured on nocturne's left-thumb notes). The key pivots at its back, so the front needs
# more travel (8 mm there against 6.5 mm to sound), still well inside that reach.
_THUMB_PRESS_FRACTION = 0.8
_BLACK_PITCH_CLASSES = frozenset({1, 3, 6, 8, 10})  # C#, D#, F#, G#, A#


@dataclass(frozen=True)
class KeyboardGeometry:
    """Per-key boxes of the 88-key piano, in the piano frame.

    Attributes:
        center: (88, 3) key-geom centres (m).
        half_size: (88, 3) key-geom half extents (m).
        is_black: (88,) bool.
    """

    center: np.ndarray
    half_size: np.ndarray
    is_black: np.ndarray

    @property
    def top_z(self) -> np.ndarray:
        """(88,) height of each key's top surface at rest (m)."""
        return self.center[:, 2] + self.half_size[:, 2]

    @property
    def front_x(self) -> np.ndarray:
        """(88,) x of each key's front edge, the end nearest the player (m)."""
        return self.center[:, 0] + self.half_size[:, 0]

    @property
    def back_x(self) -> np.ndarray:
        return self.center[:, 0] - self.half_size[:, 0]

    def key_at(self, x: float, y: float) -> int | None:
        """Index of the key whose top covers piano-frame point (x, y), black keys first."""
        for black in (True, False):
            sel = np.nonzero(self.is_black == black)[0]
            c, h = self.center[sel], self.half_size[sel]
            hit = (np.abs(x - c[:, 0]) <= h[:, 0]) & (np.abs(y - c[:, 1]) <= h[:, 1])
            if hit.any():
                return int(sel[np.argmax(hit)])
        return None

    def press_point(self, key: int, thumb: bool = False) -> np.ndarray:
        """(3,) where a fingertip presses the key: on the top, toward the player's end (m).

        Args:
            key: key index 0..87.
            thumb: the point for a thumb, nearer the front edge (see ``_THUMB_PRESS_FRACTION``).
        """
        c, h = self.center[key], self.half_size[key]
        # Press a little behind the front edge: white keys in front of the black keys, black keys
        # near their tip, as pianists do.
        x = c[0] + (_THUMB_PRESS_FRACTION if thumb else _PRESS_FRACTION) * h[0]
        return np.array([x, c[1], c[2] + h[2]])

    def press_points(self) -> np.ndarray:
        """(2, 88, 3) :meth:`press_point` of every key: row 0 for a finger, row 1 for a thumb."""
        return np.stack([[self.press_point(k, thumb) for k in range(len(self.top_z))]
                         for thumb in (False, True)])


def is_black(pitch: int) -> bool:
    return (pitch % 12) in _BLACK_PITCH_CLASSES


def pitch_to_key(pitch: int) -> int:
    """MIDI pitch -> key index 0..87. Raises ValueError outside A0..C8."""
    if not LOWEST_PITCH <= pitch <= HIGHEST_PITCH:
        raise ValueError(f"pitch {pitch} outside the piano's A0..C8 ({LOWEST_PITCH}..{HIGHEST_PITCH})")
    return pitch - LOWEST_PITCH


def key_to_pitch(key: int) -> int:
    if not 0 <= key < NUM_KEYS:
        raise ValueError(f"key index {key} outside 0..{NUM_KEYS - 1}")
    return key + LOWEST_PITCH


def white_key_indices() -> np.ndarray:
    return np.array([k for k in range(NUM_KEYS) if not is_black(key_to_pitch(k))])


def black_key_indices() -> np.ndarray:
    return np.array([k for k in range(NUM_KEYS) if is_black(key_to_pitch(k))])


@functools.cache
def geometry() -> KeyboardGeometry:
    """Key boxes from RoboPianist's piano MJCF (cached after the first call, ~0.1 s)."""
    import mujoco
    from robopianist.models.piano import piano_mjcf

    root = piano_mjcf.build(add_actuators=False)
    model = mujoco.MjModel.from_xml_string(root.to_xml_string(), root.get_assets())
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    center = np.zeros((NUM_KEYS, 3))
    half = np.zeros((NUM_KEYS, 3))
    black = np.zeros(NUM_KEYS, dtype=bool)
    for k in range(NUM_KEYS):
        kind = "black" if is_black(key_to_pitch(k)) else "white"
        gid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, f"{kind}_key_geom_{k}")
        if gid < 0:
            raise RuntimeError(f"robopianist piano has no geom {kind}_key_geom_{k}")
        center[k] = data.geom_xpos[gid]
        half[k] = model.geom_size[gid]
        black[k] = kind == "black"
    for a in (center, half, black):
        a.setflags(write=False)
    return KeyboardGeometry(center=center, half_size=half, is_black=black)
