"""R_task on hand-made key-state sequences."""

from __future__ import annotations

import numpy as np
import pytest

from pandora_data.piano import geometry
from pandora_policy.rewards.task import (
    LEFT,
    RIGHT,
    TaskWeights,
    key_hands,
    pitch_split,
    task_reward,
    task_reward_by_hand,
)


def _roll(steps: int, on: dict[int, list[int]]) -> np.ndarray:
    r = np.zeros((steps, 88), dtype=bool)
    for t, keys in on.items():
        r[t, keys] = True
    return r


def test_hand_made_sequence_values():
    goal = _roll(4, {0: [40, 44], 1: [40, 44], 2: [], 3: [50]})
    pressed = _roll(4, {0: [40, 44], 1: [40], 2: [60], 3: [50, 51, 52]})
    s = task_reward(pressed, goal, TaskWeights(w_press=1.0, w_fp=0.5))
    np.testing.assert_allclose(s.error, [0.0, 0.5, 0.0, 0.0])
    np.testing.assert_allclose(s.fp, [0.0, 0.0, 1.0, 2 / 3])
    np.testing.assert_allclose(s.per_step, [1.0, 0.5, 0.5, 1.0 - 0.5 * 2 / 3])
    assert s.to_dict()["reward"] == pytest.approx(s.per_step.mean())


def test_weights_and_sustain_column_ignored():
    goal = np.zeros((2, 89))
    goal[:, 88] = 1.0  # sustain is not part of the task term
    goal[0, 10] = 1.0
    pressed = np.zeros((2, 88))
    pressed[1, 20] = 1.0
    s = task_reward(pressed, goal, TaskWeights(w_press=2.0, w_fp=3.0))
    np.testing.assert_allclose(s.per_step, [0.0, 2.0 - 3.0])


def test_perfect_and_silent_rests():
    goal = _roll(3, {0: [1], 1: [], 2: [5, 6]})
    assert task_reward(goal, goal).per_step.tolist() == [1.0, 1.0, 1.0]
    silent = task_reward(np.zeros_like(goal), goal)
    assert silent.per_step.tolist() == [0.0, 1.0, 0.0]


def test_shape_mismatch_raises():
    with pytest.raises(ValueError, match="shape"):
        task_reward(np.zeros((3, 88)), np.zeros((4, 88)))


def test_hands_from_fingertips_and_fallback():
    y = geometry().center[:, 1]
    tips = np.full((1, 10, 3), np.nan)
    tips[0, 0] = [0.0, y[70], 0.05]  # right thumb over key 70
    tips[0, 5] = [0.0, y[20], 0.05]  # left thumb over key 20
    goal = _roll(1, {0: [20, 70]})
    goal_hand, press_hand = key_hands(goal, fingertips_robot=tips, fingertips_human=tips)
    assert goal_hand[0, 70] == RIGHT and goal_hand[0, 20] == LEFT
    assert press_hand[0, 65] == RIGHT and press_hand[0, 25] == LEFT
    # No fingertips: middle-C split.
    gh, _ = key_hands(goal)
    np.testing.assert_array_equal(gh[0], pitch_split())
    assert gh[0, 38] == LEFT and gh[0, 39] == RIGHT
    # hand_of_key wins where given.
    hk = np.full((1, 88), -1)
    hk[0, 70] = LEFT
    gh, _ = key_hands(goal, fingertips_human=tips, hand_of_key=hk)
    assert gh[0, 70] == LEFT and gh[0, 20] == LEFT


def test_per_hand_split():
    goal = _roll(2, {0: [20, 70], 1: [20, 70]})
    pressed = _roll(2, {0: [20], 1: [20, 70, 75]})
    gh, ph = key_hands(goal)
    by = task_reward_by_hand(pressed, goal, gh, ph)
    np.testing.assert_allclose(by["left"].per_step, [1.0, 1.0])
    np.testing.assert_allclose(by["right"].error, [1.0, 0.0])
    np.testing.assert_allclose(by["right"].fp, [0.0, 0.5])
    np.testing.assert_allclose(by["both"].error, [0.5, 0.0])
