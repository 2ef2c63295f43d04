"""Hands scene placement, human->robot target mapping, and mink IK accuracy."""

from __future__ import annotations

import mujoco
import numpy as np
import pretty_midi

from pandora_data.piano import geometry, pitch_to_key
from pandora_data.robot.ik import HandsIK, IKOptions, robot_targets
from pandora_data.robot.scene import hands_scene
from tests.conftest import put_hands_qpos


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
    put_hands_qpos(env, scene, q)
    task, physics = env.task, env.physics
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
    ik = HandsIK(IKOptions(min_hand_gap_m=0.16))
    g = geometry()
    k = pitch_to_key(60)
    tips = np.tile(g.press_point(k), (3, 10, 1))  # both hands asked onto the same key
    tips[..., 2] += 0.02
    res = ik.solve_trajectory(tips)
    for q in res.qpos:
        assert ik.separation.gap(q) >= 0.16 - 1e-6


def _single_thumb_errors(ik, pitches):
    g = geometry()
    out = []
    for p in pitches:
        k = pitch_to_key(p)
        tips = np.full((6, 10, 3), np.nan)
        tips[:, 0] = g.press_point(k)
        tips[:, 0, 2] = g.top_z[k] - 0.01
        out.append(ik.solve_trajectory(tips).error[-1, 0])
    return np.array(out)


def test_thumb_reaches_white_key_press_points():
    """The right thumb alone reaches a white key's press point 1 cm deep (it is reachable)."""
    err = _single_thumb_errors(HandsIK(), (60, 64, 67, 72))
    assert err.max() < 1e-3, err


def test_fast_ik_agrees_with_mink_reference():
    """The per-hand daqp IK meets reachable targets at least as well as the mink QP."""
    from pandora_data.robot.ik import MinkHandsIK

    scene = hands_scene()
    model = scene.model
    data = mujoco.MjData(model)
    rng = np.random.default_rng(7)
    sites = [scene.site_id(s) for s in scene.fingertip_sites]
    lo, hi = model.jnt_range[np.argsort(model.jnt_qposadr)].T
    q = HandsIK().rest_q.copy()
    targets = []
    for _ in range(12):
        q = np.clip(q + rng.normal(0, 0.03, model.nq), lo, hi)
        data.qpos[:] = q
        mujoco.mj_kinematics(model, data)
        targets.append(data.site_xpos[sites].copy())
    fast = HandsIK().solve_trajectory(np.array(targets))
    ref = MinkHandsIK().solve_trajectory(np.array(targets))
    assert np.nanmedian(fast.error) < 1e-3
    assert np.nanmedian(fast.error) <= np.nanmedian(ref.error) + 2e-4


def test_clear_fingers_keep_phalanges_above_the_keys():
    """Non-playing fingers asked below the key tops stay above them only when marked clear."""
    g = geometry()
    k = pitch_to_key(64)
    tips = np.full((8, 10, 3), np.nan)
    tips[:, 0:5] = g.press_point(k)
    tips[:, 0:5, 1] += np.linspace(-0.04, 0.05, 5)
    tips[:, 0:5, 2] = g.top_z[k] - 0.015  # everything below the key tops
    tips[:, 2, 2] = g.top_z[k] - 0.01  # the middle finger presses
    clear = np.zeros((8, 10), dtype=bool)
    clear[:, [0, 1, 3, 4]] = True
    white_top = g.top_z[~g.is_black].max()

    def lowest(res, ik):
        data = mujoco.MjData(ik.model)
        data.qpos[:] = res.qpos[-1]
        mujoco.mj_kinematics(ik.model, data)
        zs = [data.site_xpos[ik.site_ids[f]][2] for f in (0, 1, 3, 4)]
        for f in (0, 1, 3, 4):
            zs += [data.xpos[b][2] for b in ik._hands[0]["clear_bodies"][f]]
        return min(zs)

    ik = HandsIK()
    free = ik.solve_trajectory(tips)
    assert lowest(free, ik) < white_top  # without the constraint they dip into the keys
    res = ik.solve_trajectory(tips, clear=clear)
    assert lowest(res, ik) >= white_top + 0.005
    assert res.error[-1, 2] < 3e-3  # and the pressing finger still gets to its key


def test_fixed_joints_are_held():
    ik = HandsIK()
    g = geometry()
    tips = np.tile(g.press_point(pitch_to_key(72)), (4, 10, 1))
    tips[..., 2] += 0.03
    tips[:, 5:] = np.nan
    fixed = np.full((4, ik.model.nq), np.nan)
    fixed[:, ik.scene.tx_qpos[0]] = 0.05
    res = ik.solve_trajectory(tips, fixed=fixed)
    np.testing.assert_allclose(res.qpos[:, ik.scene.tx_qpos[0]], 0.05)


def test_thumbs_stay_on_their_side():
    """Both hands asked onto one key: the inner points stay apart by the side margins."""
    ik = HandsIK()
    g = geometry()
    tips = np.tile(g.press_point(pitch_to_key(60)), (4, 10, 1))
    tips[..., 2] += 0.02
    res = ik.solve_trajectory(tips)
    data = mujoco.MjData(ik.model)
    data.qpos[:] = res.qpos[-1]
    mujoco.mj_kinematics(ik.model, data)
    right = min(data.xpos[b][1] for b in ik._hands[0]["side_bodies"])
    left = max(data.xpos[b][1] for b in ik._hands[1]["side_bodies"])
    assert right - left >= 2 * 0.012 - 2e-3


def test_thumbs_press_nearer_the_key_front():
    """A thumb's press point lies on the key, between the fingers' press point and the front."""
    g = geometry()
    for k in (pitch_to_key(60), pitch_to_key(61), pitch_to_key(67)):
        finger, thumb = g.press_point(k), g.press_point(k, thumb=True)
        assert finger[0] < thumb[0] < g.front_x[k]
        np.testing.assert_allclose(thumb[1:], finger[1:])
        np.testing.assert_allclose(g.press_points()[:, k], [finger, thumb])


def test_robot_targets_put_thumbs_on_their_press_point():
    g = geometry()
    k = pitch_to_key(64)
    kof = np.full((1, 10), -1)
    kof[0, [0, 1, 5]] = k
    out = robot_targets(np.zeros((1, 10, 3)), kof, press_depth_m=0.01)
    for f in (0, 5):
        np.testing.assert_allclose(out[0, f, :2], g.press_point(k, thumb=True)[:2])
    np.testing.assert_allclose(out[0, 1, :2], g.press_point(k)[:2])
