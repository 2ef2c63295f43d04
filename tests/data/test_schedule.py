"""Press-schedule helpers (pandora_data.robot.schedule)."""

from __future__ import annotations

import numpy as np

from pandora_data.robot.schedule import press_starts, step_after, step_before


def test_shifts_and_press_starts():
    sched = np.full((6, 10), -1)
    sched[1:3, 2] = 40  # a press of two steps
    sched[3:5, 2] = 41  # legato onto the next key: a new start without a gap
    sched[0:2, 7] = 20
    sched[3, 7] = 20  # the same key struck again after a one-step gap
    assert (step_before(sched)[0] == -1).all() and (step_before(sched)[1:] == sched[:-1]).all()
    assert (step_after(sched)[-1] == -1).all() and (step_after(sched)[:-1] == sched[1:]).all()
    starts = press_starts(sched)
    assert sorted(map(tuple, np.argwhere(starts))) == [(0, 7), (1, 2), (3, 2), (3, 7)]
    goal = np.array([[True], [True], [False], [True]])
    assert (goal & ~step_before(goal, fill=False)).ravel().tolist() == [True, False, False, True]
