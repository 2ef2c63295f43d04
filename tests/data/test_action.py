"""qpos -> RoboPianist action: order, transmission (tendons), and tracking in the real env."""

from __future__ import annotations

import numpy as np
import pretty_midi
import pytest

from pandora_data.robot.action import ACTION_DIM, action_names, lead_compensate, qpos_to_action
from pandora_data.robot.scene import hands_scene
from tests.conftest import put_hands_qpos


@pytest.fixture(scope="module")
def env(tmp_path_factory):
    from pandora_data.robot.env import make_env

    pm = pretty_midi.PrettyMIDI()
    inst = pretty_midi.Instrument(0)
    inst.notes.append(pretty_midi.Note(80, 60, 0.5, 1.0))
    pm.instruments.append(inst)
    path = tmp_path_factory.mktemp("act") / "one.mid"
    pm.write(str(path))
    return make_env(path)


def _random_qpos(rng) -> np.ndarray:
    model = hands_scene().model
    lo, hi = model.jnt_range.T
    return rng.uniform(lo, hi)[np.argsort(model.jnt_qposadr)]


def test_order_is_robopianist_action_spec(env):
    spec = env.action_spec()
    assert spec.shape == (ACTION_DIM,)
    assert action_names() == spec.name.split("\t")


def test_action_equals_env_transmission_lengths(env):
    """For a random pose, the action is the env's own actuator lengths (tendons J1 + J2)."""
    scene = hands_scene()
    rng = np.random.default_rng(0)
    physics = env.physics
    task = env.task
    for _ in range(3):
        q = _random_qpos(rng)
        put_hands_qpos(env, scene, q)
        lengths = np.concatenate([physics.bind(task.right_hand.actuators).length,
                                  physics.bind(task.left_hand.actuators).length])
        spec = env.action_spec()
        want = np.clip(lengths, spec.minimum[:-1], spec.maximum[:-1])
        got = qpos_to_action(q, sustain=1.0)
        np.testing.assert_allclose(got[:-1], want, atol=1e-5)
        assert got[-1] == 1.0


def test_servos_track_a_held_action(env):
    """Holding the action of a hover pose, the env's joints settle on that pose."""
    from pandora_data.robot.ik import HandsIK

    ik = HandsIK()
    q = ik.rest_q
    a = qpos_to_action(q)
    env.reset()
    for _ in range(15):
        env.step(a)
    task, physics = env.task, env.physics
    got = np.concatenate([physics.bind(task.right_hand.joints).qpos,
                          physics.bind(task.left_hand.joints).qpos])
    want = q[hands_scene().qpos_of_state]
    assert np.abs(got - want).max() < 0.05


def test_lead_compensation_leads_a_ramp():
    a = np.zeros((20, ACTION_DIM), dtype=np.float32)
    a[:, 20] = np.linspace(0.0, 0.1, 20)  # right forearm_tx moving at 0.1 m / 19 steps
    out = lead_compensate(a, 0.05)
    assert (out[2:-2, 20] > a[2:-2, 20]).all()  # command ahead of the target while moving
    np.testing.assert_allclose(out[:, :20], 0.0, atol=1e-6)
