"""R_task: did the simulated keys do what the goal asked, per control step and per hand.

Per step t, over the 88 keys (the sustain pedal is not part of the task term):

    error_t = share of goal keys not pressed          = 1 - recall_t   (0 when the goal is empty)
    FP_t    = share of pressed keys that should not be = 1 - precision_t (0 when nothing is pressed)
    R_task_t = w_press * (1 - error_t) - w_fp * FP_t

so R_task_t lies in [-w_fp, w_press]; a perfect step (or a rest correctly left silent) scores
w_press.

Hands. A key belongs to a hand per step: a goal key to the hand that should play it, a pressed key
that is not in the goal to the hand whose (robot) fingertip is nearest to it along the keyboard.
The goal hand comes from ``hand_of_key`` when the caller has it (from notes.parquet's ``hand``),
else from the nearest human fingertip, else (no finite fingertips) from the pitch: keys below
middle C are the left hand's.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pandora_data.piano import NUM_KEYS, pitch_to_key

RIGHT, LEFT = 0, 1  # notes.parquet's hand codes.
HANDS = {"right": RIGHT, "left": LEFT}
RIGHT_FINGERS = slice(0, 5)
LEFT_FINGERS = slice(5, 10)
_SPLIT_KEY = pitch_to_key(60)  # middle C and above -> right hand, when nothing better is known.
_PRESSED = 0.5  # key state / goal value above which a key counts as on.


@dataclass(frozen=True)
class TaskWeights:
    """Weights of the task reward: R = w_press * (1 - error) - w_fp * FP."""

    w_press: float = 1.0
    w_fp: float = 0.5


@dataclass
class TaskScore:
    """Task reward of a rollout (or one hand of it).

    Attributes:
        per_step: (T,) R_task_t.
        error: (T,) share of goal keys not pressed.
        fp: (T,) share of pressed keys that should not be pressed.
    """

    per_step: np.ndarray
    error: np.ndarray
    fp: np.ndarray

    @property
    def mean(self) -> float:
        return float(self.per_step.mean()) if len(self.per_step) else 0.0

    def to_dict(self) -> dict:
        return {
            "reward": self.mean,
            "error": float(self.error.mean()) if len(self.error) else 0.0,
            "fp": float(self.fp.mean()) if len(self.fp) else 0.0,
        }


def _key_y() -> np.ndarray:
    from pandora_data.piano import geometry

    return geometry().center[:, 1]


def _nearest_hand(fingertips: np.ndarray) -> np.ndarray | None:
    """(T, 88) hand of the fingertip nearest each key along the keyboard (y), or None.

    Fingertips that are not finite are ignored; steps with none finite fall back to the pitch
    split. Returns None when no step has a finite fingertip.
    """
    tips = np.asarray(fingertips, dtype=np.float64)
    if tips.ndim != 3 or not np.isfinite(tips).any():
        return None
    y = tips[:, :, 1]  # (T, 10)
    dist = np.abs(y[:, :, None] - _key_y()[None, None, :])  # (T, 10, 88)
    dist = np.where(np.isfinite(dist), dist, np.inf)
    finger = dist.argmin(axis=1)  # (T, 88)
    hand = np.where(finger < 5, RIGHT, LEFT)
    none_finite = ~np.isfinite(y).any(axis=1)
    hand[none_finite] = pitch_split()[None, :]
    return hand


def pitch_split() -> np.ndarray:
    """(88,) fallback hand per key: left below middle C, right from middle C up."""
    return np.where(np.arange(NUM_KEYS) < _SPLIT_KEY, LEFT, RIGHT)


def key_hands(
    goal_keys: np.ndarray,
    fingertips_robot: np.ndarray | None = None,
    fingertips_human: np.ndarray | None = None,
    hand_of_key: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Hand per step and key, for goal keys and for pressed keys.

    Args:
        goal_keys: (T, 88) goal roll.
        fingertips_robot: optional (T, 10, 3) robot fingertips (m, piano frame).
        fingertips_human: optional (T, 10, 3) human fingertip targets (m, piano frame).
        hand_of_key: optional (T, 88) int, 0 right / 1 left / -1 unknown, for goal keys.

    Returns:
        (goal_hand (T, 88), press_hand (T, 88)): the hand a goal key belongs to, and the hand a
        pressed key is attributed to (its goal hand when it is a goal key, else the nearest robot
        fingertip's hand).
    """
    t_steps = goal_keys.shape[0]
    fallback = np.broadcast_to(pitch_split(), (t_steps, NUM_KEYS))
    human = _nearest_hand(fingertips_human) if fingertips_human is not None else None
    goal_hand = np.array(human if human is not None else fallback)
    if hand_of_key is not None:
        hk = np.asarray(hand_of_key)
        goal_hand = np.where(hk >= 0, hk, goal_hand)
    robot = _nearest_hand(fingertips_robot) if fingertips_robot is not None else None
    other = robot if robot is not None else goal_hand
    in_goal = np.asarray(goal_keys) > _PRESSED
    press_hand = np.where(in_goal, goal_hand, other)
    return goal_hand.astype(np.int64), press_hand.astype(np.int64)


def task_reward(
    key_states: np.ndarray,
    goal: np.ndarray,
    weights: TaskWeights | None = None,
    goal_select: np.ndarray | None = None,
    press_select: np.ndarray | None = None,
) -> TaskScore:
    """R_task per step.

    Args:
        key_states: (T, 88) simulated key states (bool or activation in [0, 1]).
        goal: (T, 88) or (T, 89) goal roll for the current step (the sustain column is ignored).
        weights: w_press, w_fp.
        goal_select: optional (T, 88) bool, the goal keys that count (one hand's).
        press_select: optional (T, 88) bool, the pressed keys that count (one hand's).

    Returns:
        The :class:`TaskScore`.
    """
    w = weights or TaskWeights()
    pressed = np.asarray(key_states)[:, :NUM_KEYS] > _PRESSED
    target = np.asarray(goal)[:, :NUM_KEYS] > _PRESSED
    if pressed.shape != target.shape:
        raise ValueError(f"key states {pressed.shape} and goal {target.shape} differ in shape")
    tgt = target if goal_select is None else target & goal_select
    prs = pressed if press_select is None else pressed & press_select
    n_goal = tgt.sum(axis=1)
    n_hit = (tgt & pressed).sum(axis=1)
    n_pressed = prs.sum(axis=1)
    n_fp = (prs & ~target).sum(axis=1)
    error = np.where(n_goal > 0, 1.0 - n_hit / np.maximum(n_goal, 1), 0.0)
    fp = np.where(n_pressed > 0, n_fp / np.maximum(n_pressed, 1), 0.0)
    per_step = w.w_press * (1.0 - error) - w.w_fp * fp
    return TaskScore(per_step=per_step, error=error, fp=fp)


def task_reward_by_hand(
    key_states: np.ndarray,
    goal: np.ndarray,
    goal_hand: np.ndarray,
    press_hand: np.ndarray,
    weights: TaskWeights | None = None,
) -> dict[str, TaskScore]:
    """R_task for both hands together ("both") and each hand ("left", "right")."""
    out = {"both": task_reward(key_states, goal, weights)}
    for name, code in HANDS.items():
        out[name] = task_reward(key_states, goal, weights, goal_hand == code, press_hand == code)
    return out
