"""R_style: zero (squared) / one (tolerance) for identical trajectories, per hand."""

from __future__ import annotations

import numpy as np
import pytest

from pandora_policy.rewards.style import style_reward, style_reward_by_hand


def test_identical_trajectories():
    rng = np.random.default_rng(0)
    tau = rng.normal(size=(30, 10, 3)) * 0.1
    for s in style_reward_by_hand(tau, tau.copy()).values():
        assert s.squared == 0.0
        assert s.tolerance == 1.0


def test_values_and_hands():
    human = np.zeros((4, 10, 3))
    robot = human.copy()
    robot[:, 0, 2] = 0.01  # right thumb 1 cm high
    by = style_reward_by_hand(robot, human, sigma=0.02)
    assert by["right"].squared == pytest.approx(-1e-4)
    assert by["left"].squared == 0.0 and by["left"].tolerance == 1.0
    assert by["right"].tolerance == pytest.approx((4 + np.exp(-0.25)) / 5)
    assert by["both"].squared == pytest.approx(-1e-4)
    far = style_reward(robot + 0.5, human, sigma=0.02)
    assert far.tolerance < 1e-6 and far.squared < by["right"].squared


def test_untracked_fingers_skipped():
    human = np.zeros((3, 10, 3))
    human[0] = np.nan  # nothing tracked at step 0
    human[1, 5:] = np.nan  # left hand untracked at step 1
    robot = np.zeros((3, 10, 3))
    robot[:, 9] = 1.0
    s = style_reward(robot, human)
    assert np.isnan(s.squared_steps[0])
    assert s.squared_steps[1] == 0.0 and s.squared_steps[2] == pytest.approx(-3.0)
    assert np.isfinite(s.squared) and np.isfinite(s.tolerance)
