"""R_style: how closely the robot's fingertips follow the human's, per hand.

Two forms, both per control step over a hand's five fingertips (piano frame, m):

* squared:   R_t = -sum_f ||tau_robot[t, f] - tau_human[t, f]||^2     (m^2, <= 0; the seed's form)
* tolerance: R_t = mean_f exp(-||tau_robot[t, f] - tau_human[t, f]||^2 / sigma^2)   (in [0, 1])

Human targets that are not finite (untracked fingers) are skipped; a step with none is left out of
the means. Identical trajectories give 0 (squared) and 1 (tolerance).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pandora_policy.rewards.task import LEFT_FINGERS, RIGHT_FINGERS

STYLE_SIGMA_M = 0.02  # 2 cm: a fingertip this far off its human target keeps exp(-1) ~ 0.37.
FINGERS = {"both": slice(0, 10), "right": RIGHT_FINGERS, "left": LEFT_FINGERS}


@dataclass
class StyleScore:
    """Style reward of one hand (or both).

    Attributes:
        squared_steps: (T,) -sum of squared fingertip errors (m^2); NaN where nothing is tracked.
        tolerance_steps: (T,) mean exp(-d^2 / sigma^2); NaN where nothing is tracked.
    """

    squared_steps: np.ndarray
    tolerance_steps: np.ndarray

    @property
    def squared(self) -> float:
        return _nanmean(self.squared_steps)

    @property
    def tolerance(self) -> float:
        return _nanmean(self.tolerance_steps)

    def to_dict(self) -> dict:
        return {"squared": self.squared, "tolerance": self.tolerance}


def _nanmean(x: np.ndarray) -> float:
    ok = np.isfinite(x)
    return float(x[ok].mean()) if ok.any() else 0.0


def style_reward(
    robot: np.ndarray, human: np.ndarray, fingers: slice = FINGERS["both"],
    sigma: float = STYLE_SIGMA_M,
) -> StyleScore:
    """R_style per step for the given fingers.

    Args:
        robot: (T, 10, 3) robot fingertip positions (m).
        human: (T, 10, 3) human fingertip targets (m).
        fingers: which fingers (RoboPianist numbering) count.
        sigma: tolerance length scale (m).

    Returns:
        The :class:`StyleScore`.
    """
    r = np.asarray(robot, dtype=np.float64)[:, fingers]
    h = np.asarray(human, dtype=np.float64)[:, fingers]
    if r.shape != h.shape:
        raise ValueError(f"robot {r.shape} and human {h.shape} fingertips differ in shape")
    d2 = ((r - h) ** 2).sum(axis=-1)  # (T, F) squared distance per finger (m^2)
    ok = np.isfinite(d2)
    any_ok = ok.any(axis=1)
    sq = -np.where(ok, d2, 0.0).sum(axis=1)
    tol_sum = np.where(ok, np.exp(-np.where(ok, d2, 0.0) / sigma**2), 0.0).sum(axis=1)
    tol = tol_sum / np.maximum(ok.sum(axis=1), 1)
    return StyleScore(
        squared_steps=np.where(any_ok, sq, np.nan), tolerance_steps=np.where(any_ok, tol, np.nan)
    )


def style_reward_by_hand(
    robot: np.ndarray, human: np.ndarray, sigma: float = STYLE_SIGMA_M
) -> dict[str, StyleScore]:
    """R_style for "both", "right" and "left"."""
    return {k: style_reward(robot, human, f, sigma) for k, f in FINGERS.items()}
