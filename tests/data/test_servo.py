"""The forearm servo model and command planner (pandora_data.robot.servo) against MuJoCo."""

from __future__ import annotations

import numpy as np
import pytest

from pandora_data.robot.scene import hands_scene
from pandora_data.robot.servo import ServoModel, forearm_servos, mpc_command, plan_commands
from tests.conftest import write_one_note_midi

_DT = 0.05


def test_model_matches_robopianist_physics(tmp_path):
    """A step command to the left forearm_tx in RoboPianist's task, against the model."""
    from pandora_data.robot.action import qpos_to_action
    from pandora_data.robot.env import make_env, replay

    midi = write_one_note_midi(tmp_path / "one.mid", seconds=3.0)
    env = make_env(midi)
    n = 40
    u = np.zeros(n)
    u[5:] = 0.15
    u[25:] = -0.05
    rest = qpos_to_action(np.zeros(hands_scene().model.nq))
    actions = np.repeat(rest[None], n, axis=0).astype(np.float64)
    actions[:, [20, 42]] += u[:, None]  # both forearm_tx: the hands move together, never collide

    class Probe:
        x: list[float] = []

        def act(self, k, a, env):
            return a

        def observe(self, k, env):
            self.x.append(float(env.physics.bind(env.task.left_hand.actuators).length[20]))

    probe = Probe()
    replay(actions, midi, env=env, controller=probe)
    x0 = float(rest[42])
    model = forearm_servos(hands_scene(), _DT)[1][0]
    pred, _ = model.simulate(u + x0, x0, 0.0)
    err = np.asarray(probe.x[:n]) - pred
    assert np.sqrt(np.mean(err ** 2)) < 1e-3
    assert np.ptp(probe.x[:n]) > 0.1  # it did move


def test_plan_reaches_weighted_targets_inside_bounds():
    model = ServoModel(0.225, 0.0126, _DT)
    t = 30
    target = np.where(np.arange(t) < 15, 0.0, 0.12)
    w = np.where((np.arange(t) < 10) | (np.arange(t) >= 15), 1.0, 0.0)
    u, x = plan_commands(model, target, w, w, -0.3, 0.4)
    assert np.abs(x[:10]).max() < 2e-3 and np.abs(x[15:] - 0.12).max() < 3e-3
    assert u.max() <= 0.4 and u.min() >= -0.3
    xs, _ = model.simulate(u)
    assert np.allclose(xs, x, atol=1e-9)  # the returned path is the model's
    naive, _ = model.simulate(target)  # commanding the path itself arrives ~0.3 s late
    assert np.abs(naive[15:18] - 0.12).max() > 0.05


def test_tight_bounds_are_respected():
    model = ServoModel(0.225, 0.0126, _DT)
    target = np.full(20, 0.2)
    u, x = plan_commands(model, target, np.ones(20), np.zeros(20), 0.0, 0.1)
    assert u.max() <= 0.1 + 1e-12 and x.max() <= 0.1 + 1e-6


def test_mpc_first_command_matches_the_full_plan():
    model = ServoModel(0.225, 0.0126, _DT)
    h = 12
    target = np.linspace(0.0, 0.1, h)
    w = np.ones(h)
    wv = np.zeros(h)
    u, _ = plan_commands(model, target, w, wv, -1.0, 1.0, x0=0.01, v0=0.2)
    assert mpc_command(model, target, w, wv, -1.0, 1.0, 0.01, 0.2) == pytest.approx(u[0], abs=1e-4)


def test_active_set_matches_the_general_bounded_solver():
    """Many binding bounds (a narrow ctrlrange): the fast path agrees with scipy's lsq_linear."""
    import pandora_data.robot.servo as servo

    model = ServoModel(0.225, 0.0126, _DT)
    rng = np.random.default_rng(0)
    t = 200
    target = np.cumsum(rng.normal(0.0, 0.03, t))
    w = (rng.random(t) > 0.5) + 0.01
    u, _ = plan_commands(model, target, w, w, -0.1, 0.1)
    saved = servo._box_lsq
    servo._box_lsq = lambda *args: None  # force the general solver
    try:
        ref, _ = plan_commands(model, target, w, w, -0.1, 0.1)
    finally:
        servo._box_lsq = saved
    assert ((u <= -0.1 + 1e-9) | (u >= 0.1 - 1e-9)).sum() > 20  # bounds do bind
    assert np.abs(u - ref).max() < 1e-3


def test_active_set_settles_where_binding_everything_at_once_cycles(monkeypatch):
    """A minute of music whose slide leans on its bounds more than half the time: binding and
    freeing every step at once cycles on it; the active set still settles (no fallback to the
    general solver, 10x slower) on the same optimum."""
    import pandora_data.robot.servo as servo

    model = ServoModel(0.225, 0.0126, _DT)
    rng = np.random.default_rng(4)
    t = 1200
    target = np.cumsum(rng.normal(0.0, 0.03, t))
    w = (rng.random(t) > 0.5) + 0.01
    settled = []
    box = servo._box_lsq
    monkeypatch.setattr(servo, "_box_lsq", lambda *args: settled.append(box(*args)) or settled[-1])
    u, _ = plan_commands(model, target, w, w, -0.1, 0.1)
    assert settled[0] is not None
    assert ((u <= -0.1 + 1e-9) | (u >= 0.1 - 1e-9)).sum() > t // 2
    monkeypatch.setattr(servo, "_box_lsq", lambda *args: None)  # the general solver
    ref, _ = plan_commands(model, target, w, w, -0.1, 0.1)
    assert np.abs(u - ref).max() < 1e-3
