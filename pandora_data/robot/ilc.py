"""Iterative learning control: a feed-forward learnt from one replay's tracking errors for the next.

The hand servos are weak for their loads (the thumb base's kp is 0.4, the wrist's 8): a thumb
held back by its key or a wrist pushed up by the keys under the other fingers misses its plan the
same way every pass. :func:`learn_feedforward` adds what they missed last pass to the next
pass's commands: between the corrected expert's closed-loop passes
(:class:`~pandora_data.robot.expert.ClosedLoopExpert` ``feedforward``) and between the open-loop
replays of the plan that make the episode's nominal (:class:`TrackingRecorder`,
:func:`pandora_data.robot.retargeter.learn_nominal`).
"""

from __future__ import annotations

import numpy as np

from pandora_data import schema
from pandora_data.robot.action import FOREARM_ACTIONS


def learn_feedforward(feedforward: np.ndarray, error: np.ndarray, led: np.ndarray,
                      guided: np.ndarray, gain: float) -> np.ndarray:
    """One iteration of learning control on the hand actuators' commands.

    The next pass commands what this pass's did plus ``gain`` times what the servos then missed
    (planned minus measured actuator length after each step): a servo too weak for its load (a
    thumb base with kp 0.4 held back by a key, a wrist pushed up by the keys under the other
    fingers) is asked for more where it fell short last time. Only the steps where the hand
    presses, approaches or leaves a key learn: elsewhere its tracking does not matter, and
    changing it only perturbs the passes. The forearms are left to their MPC, which re-plans from
    the measured slides anyway.

    Args:
        feedforward: (T, 44) the feed-forward this pass was played with.
        error: (T, 44) its tracking errors (:attr:`ClosedLoopExpert.tracking_error`).
        led: (T, 10) the led press schedule (-1 none).
        guided: (T, 10) bool, approach and lift steps.
        gain: learning gain (0 keeps the feed-forward as it is).

    Returns:
        (T, 44) the next pass's feed-forward.
    """
    step = gain * np.asarray(error, dtype=np.float64)
    step[:, FOREARM_ACTIONS] = 0.0
    busy = (led >= 0) | guided
    hand_actions = schema.HAND_ACTIONS
    for h in range(2):
        fingers = slice(h * schema.FINGERS_PER_HAND, (h + 1) * schema.FINGERS_PER_HAND)
        step[~busy[:, fingers].any(axis=1), h * hand_actions:(h + 1) * hand_actions] = 0.0
    return feedforward + step


class TrackingRecorder:
    """Records an open-loop replay's tracking errors (a :func:`~pandora_data.robot.env.replay`
    ``controller`` that applies the planned action unchanged): the planned minus the measured
    hand actuator lengths after each step, for :func:`learn_feedforward`.

    Args:
        want: (T, 44) the plan's actuator lengths (rad or m).
    """

    def __init__(self, want: np.ndarray):
        self.want = want
        self.tracking_error = np.zeros_like(want)
        self.view = None

    def act(self, k: int, a: np.ndarray, env) -> np.ndarray:
        if k == 0 or self.view is None:  # env.reset() may have recompiled the physics
            from pandora_data.robot.sim import MjView

            self.view = MjView(env)
        return a

    def observe(self, k: int, env) -> None:
        del env
        self.tracking_error[k] = self.want[k] - self.view.lengths()
