"""Names and colours shared by every panel: fingers, hands, keys and key states."""

from __future__ import annotations

import numpy as np

from pandora_data import piano, schema
from pandora_data.vision.keyboard import pitch_name

SIDES = ("right", "left")  # RoboPianist's hand order: fingers 0-4 right, 5-9 left
_FINGER_WORDS = ("thumb", "index", "middle", "ring", "little")
FINGER_NAMES = tuple(f"{side} {w}" for side in SIDES for w in _FINGER_WORDS)
# One hue per finger, thumb..little; the left hand's are darker, so hue says the finger and
# brightness the hand.
_FINGER_RGB = np.array([[230, 25, 75], [245, 130, 48], [255, 225, 25], [60, 180, 75],
                        [0, 130, 200]], dtype=np.uint8)
_LEFT_SHADE = 0.6
FINGER_COLORS = np.concatenate([_FINGER_RGB, (_FINGER_RGB * _LEFT_SHADE).astype(np.uint8)])
SIDE_COLORS = {"right": (255, 80, 80), "left": (80, 160, 255)}
HAND_OF_FINGER = np.repeat(np.arange(2), schema.FINGERS_PER_HAND)  # 0 right, 1 left

# Key states (goal vs simulated key down).
KEY_IDLE_WHITE, KEY_IDLE_BLACK = (235, 235, 235), (40, 40, 40)
KEY_GOAL_ONLY = (255, 190, 0)  # should be down, is not: a miss
KEY_PLAYED_ONLY = (230, 40, 40)  # down, should not be: a wrong key
KEY_BOTH = (40, 200, 80)  # down as it should be
ROBOT_RGB = (190, 190, 200)  # simulated fingertips and trails
TARGET_RGB = (255, 255, 255)


def key_names() -> list[str]:
    """Pitch names of the 88 keys ("A0" .. "C8")."""
    return [pitch_name(piano.key_to_pitch(k)) for k in range(piano.NUM_KEYS)]


def key_colors(goal: np.ndarray, played: np.ndarray) -> np.ndarray:
    """(T, 88, 3) uint8 colours of the keys per step: idle, goal only, played only, both.

    Args:
        goal: (T, 88) keys that should be down (bool or 0/1).
        played: (T, 88) keys that are down (bool), or None for goal only.
    """
    goal = np.asarray(goal)[:, :piano.NUM_KEYS] > 0.5
    played = np.zeros_like(goal) if played is None else np.asarray(played, bool)
    idle = np.where(piano.geometry().is_black[:, None], KEY_IDLE_BLACK, KEY_IDLE_WHITE)
    out = np.broadcast_to(idle, (*goal.shape, 3)).astype(np.uint8).copy()
    out[goal & ~played] = KEY_GOAL_ONLY
    out[~goal & played] = KEY_PLAYED_ONLY
    out[goal & played] = KEY_BOTH
    return out


def idle_key_colors() -> np.ndarray:
    """(88, 3) uint8 colours of keys at rest."""
    return key_colors(np.zeros((1, piano.NUM_KEYS)), None)[0]
