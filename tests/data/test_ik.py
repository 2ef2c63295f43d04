"""Hands scene placement, human->robot target mapping, and mink IK accuracy."""

from __future__ import annotations

import mujoco
import numpy as np
import pretty_midi

from pandora_data.piano import geometry, pitch_to_key
from pandora_data.robot.ik import HandsIK, IKOptions, robot_targets
from pandora_data.robot.scene import hands_scene


def test_scene_places_hands_as_robopianist(tmp_path):
    """Fingertips of the hands-only model equal the env's for the same joint positions."""
    from pandora_data.robot.env import make_env

    pm = pretty_midi.PrettyMIDI()
    inst = pretty_midi.Instrument(0)
    inst.notes.append(pretty_midi.Note(80, 60, 0.1, 0.3))
    pm.instruments.append(inst)
    pm.write(str(tmp_path / "a.mid"))
    env = make_env(tmp_path / "a.mid")
    scene = hands_scene()
    model = scene.model
    data = mujoco.MjData(model)
    rng = np.random.default_rng(3)
    lo, hi = model.jnt_range.T
    q = np.zeros(model.nq)
    q[model.jnt_qposadr] = rng.uniform(lo, hi)
    data.qpos[:] = q
    mujoco.mj_kinematics(model, data)
    ours = data.site_xpos[[scene.site_id(s) for s in scene.fingertip_sites]]
    task, physics = env.task, env.physics
    state = q[scene.qpos_of_state]
    physics.bind(task.right_hand.joints).qpos = state[:26]
    physics.bind(task.left_hand.joints).qpos = state[26:]
    physics.forward()
    theirs = np.concatenate([physics.bind(task.right_hand.fingertip_sites).xpos,
                             physics.bind(task.left_hand.fingertip_sites).xpos])
    np.testing.assert_allclose(ours, theirs, atol=1e-9)


def test_robot_targets_press_and_clearance():
    g = geometry()
    k = pitch_to_key(64)
    tips = np.zeros((2, 10, 3))
    tips[..., 0] = 0.03
    tips[..., 2] = 0.0  # human fingertips below the key tops
    tips[1, 3] = np.nan
    kof = np.full((2, 10), -1)
    kof[0, 1] = k
    out = robot_targets(tips, kof, press_depth_m=0.008, clearance_m=0.015)
    np.testing.assert_allclose(out[0, 1, :2], g.press_point(k)[:2])
    assert out[0, 1, 2] == g.top_z[k] - 0.008
    white_top = g.top_z[~g.is_black].max()
    assert np.all(out[0, [0, 2, 3, 4], 2] >= white_top + 0.015 - 1e-12)
    assert np.isnan(out[1, 3]).all()
    scaled = robot_targets(tips, np.full((2, 10), -1), clearance_m=-np.inf, hand_scale=1.0)
    np.testing.assert_allclose(scaled[0], tips[0])


def test_ik_reaches_forward_kinematics_targets():
    """Targets produced by the model itself (reachable by construction) are met within 2 mm."""
    scene = hands_scene()
    model = scene.model
    ik = HandsIK()
    data = mujoco.MjData(model)
    rng = np.random.default_rng(5)
    sites = [scene.site_id(s) for s in scene.fingertip_sites]
    targets = []
    q = ik.rest_q.copy()
    for _ in range(20):  # a smooth random walk of poses
        q = np.clip(q + rng.normal(0, 0.03, model.nq), *model.jnt_range[
            np.argsort(model.jnt_qposadr)].T)
        data.qpos[:] = q
        mujoco.mj_kinematics(model, data)
        targets.append(data.site_xpos[sites].copy())
    res = ik.solve_trajectory(np.array(targets))
    assert np.nanmedian(res.error) < 2e-3
    assert res.iterations.max() <= ik.options.max_iters


def test_ik_keeps_hands_apart():
    ik = HandsIK(IKOptions(min_hand_gap_m=0.15))
    g = geometry()
    k = pitch_to_key(60)
    tips = np.tile(g.press_point(k), (3, 10, 1))  # both hands asked onto the same key
    tips[..., 2] += 0.02
    res = ik.solve_trajectory(tips)
    for q in res.qpos:
        assert ik.separation.gap(q) >= 0.15 - 1e-6
