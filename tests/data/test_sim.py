"""MjView (pandora_data.robot.sim): raw-MuJoCo reads and rollouts of RoboPianist's physics."""

from __future__ import annotations

import numpy as np

from pandora_data.robot.action import qpos_to_action
from pandora_data.robot.env import make_env
from pandora_data.robot.scene import hands_scene
from pandora_data.robot.sim import MjView
from tests.conftest import write_one_note_midi


def _env(tmp_path):
    return make_env(write_one_note_midi(tmp_path / "one.mid"))


def _actions(n: int) -> np.ndarray:
    rest = qpos_to_action(np.zeros(hands_scene().model.nq)).astype(np.float64)
    a = np.repeat(rest[None], n, axis=0)
    a[:, 20] += np.linspace(0.0, 0.05, n)  # right forearm_tx drifts: the state changes
    return a


def test_view_reads_what_dm_control_binds(tmp_path):
    env = _env(tmp_path)
    env.reset()
    for a in _actions(3):
        env.step(a)
    view = MjView(env)
    ph, task = env.physics, env.task
    assert np.allclose(view.lengths()[:22], ph.bind(task.right_hand.actuators).length)
    assert np.allclose(view.velocities()[22:], ph.bind(task.left_hand.actuators).velocity)
    assert np.allclose(view.tips()[5:], ph.bind(task.left_hand.fingertip_sites).xpos)
    assert (view.activation() == task.piano.activation).all()


def test_rollout_on_a_copy_matches_the_environment(tmp_path):
    env = _env(tmp_path)
    env.reset()
    acts = _actions(8)
    for a in acts[:3]:
        env.step(a)
    sim = MjView(env, copy=True)
    sim.load()
    for a in acts[3:]:
        sim.step(a)
    before = MjView(env).tips()
    for a in acts[3:]:
        env.step(a)
    real = MjView(env)
    assert np.abs(sim.tips() - real.tips()).max() < 1e-6
    assert (sim.activation() == real.activation()).all()
    assert np.abs(real.tips() - before).max() > 1e-3  # the copy moved, the env did not until now


def test_a_restored_state_steps_bit_for_bit_as_the_data_it_was_taken_from(tmp_path):
    """:meth:`MjView.restore` of a :meth:`MjView.state` resumes the physics exactly (the
    solver's warm start included): the rollouts resume a candidate from the best one's steps
    on this, and a rounding-level difference would change which correction wins."""
    from pandora_data.robot.scene import hands_scene

    env = _env(tmp_path)
    env.reset()
    scene = hands_scene()
    q = np.zeros(scene.model.nq)
    for name in scene.joint_names[0]:
        if name.endswith(("FFJ3", "MFJ3", "RFJ3", "LFJ3")):
            q[scene.joint_qpos(name)] = 1.5  # curled fingers dig into the keys: contacts
    press = qpos_to_action(q).astype(np.float64)
    sim = MjView(env, copy=True)
    sim.load()
    for _ in range(8):
        sim.step(press)
    assert sim.data.ncon > 0
    state = sim.state()
    other = MjView(env, copy=True)
    other.restore(state)
    acts = _actions(6)
    for a in acts:
        sim.step(a)
        other.step(a)
        assert np.array_equal(sim.data.qpos, other.data.qpos)
        assert np.array_equal(sim.data.qvel, other.data.qvel)
        assert np.array_equal(sim.tips(), other.tips())
