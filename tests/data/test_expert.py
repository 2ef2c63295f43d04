"""The closed-loop expert's pieces (pandora_data.robot.expert) on RoboPianist's real model."""

from __future__ import annotations

import numpy as np

from pandora_data.robot.env import make_env
from pandora_data.robot.expert import ContactMap
from pandora_data.robot.sim import MjView
from tests.conftest import write_one_note_midi


def test_contact_map_knows_every_finger_and_key(tmp_path):
    env = make_env(write_one_note_midi(tmp_path / "one.mid"))
    env.reset()
    cmap = ContactMap(env)
    assert set(cmap.finger[cmap.finger >= 0].tolist()) == set(range(10))
    assert set(cmap.key[cmap.key >= 0].tolist()) == set(range(88))
    assert not ((cmap.finger >= 0) & (cmap.key >= 0)).any()
    # At rest above the keys no finger touches one.
    assert cmap.touches(MjView(env)) == []


def test_contact_map_reports_a_pressed_key(tmp_path):
    """Pushing the right hand down onto the keys (forearm at rest, wrist flexed) makes contacts."""
    from pandora_data.robot.action import qpos_to_action
    from pandora_data.robot.scene import hands_scene

    env = make_env(write_one_note_midi(tmp_path / "one.mid"))
    env.reset()
    cmap = ContactMap(env)
    scene = hands_scene()
    q = np.zeros(scene.model.nq)
    for name in scene.joint_names[0]:
        if name.endswith(("FFJ3", "MFJ3", "RFJ3", "LFJ3")):
            q[scene.joint_qpos(name)] = 1.5  # curl the knuckles hard: the fingers dig down
    action = qpos_to_action(q)
    touches = []
    for _ in range(20):
        env.step(action)
        touches += cmap.touches(MjView(env))
    assert touches, "curled fingers at the keys should touch some"
    assert all(0 <= k < 88 and 0 <= f < 5 for k, f in touches)  # right hand only
