"""The closed-loop expert's pieces (pandora_data.robot.expert) on RoboPianist's real model."""

from __future__ import annotations

import numpy as np

from pandora_data.robot.config import RetargetConfig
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


def _wrist_sweep(scene, n: int) -> np.ndarray:
    """(n, nq) hands-model plan: the right wrist swings (flexion 0..0.4 rad), the rest at rest."""
    q = np.zeros((n, scene.model.nq))
    wrist = scene.joint_qpos(next(j for j in scene.joint_names[0] if j.endswith("WRJ1")))
    q[:, wrist] = 0.2 - 0.2 * np.cos(np.linspace(0.0, 4 * np.pi, n))
    return q


def test_learnt_feedforward_lowers_the_tracking_error_in_physics(tmp_path):
    """Iterative learning: a pass played with the feed-forward learnt from the pass before
    tracks the plan more closely where the hand plays, and leaves the idle hand alone."""
    from pandora_data.robot.action import FOREARM_ACTIONS, qpos_to_action
    from pandora_data.robot.env import replay
    from pandora_data.robot.expert import ClosedLoopExpert
    from pandora_data.robot.ik import HandsIK
    from pandora_data.robot.ilc import learn_feedforward

    midi = write_one_note_midi(tmp_path / "one.mid", seconds=1.5)
    env = make_env(midi)
    n = len(env.task._notes)
    ik = HandsIK()
    q_plan = _wrist_sweep(ik.scene, n)
    act = qpos_to_action(q_plan)
    targets = np.full((n, 10, 3), np.nan)
    led = np.full((n, 10), -1)
    guided = np.zeros((n, 10), dtype=bool)
    guided[:, :5] = True  # the right hand "plays" throughout, the left is idle
    cfg = RetargetConfig(joint_kp=0.0, wrist_kp=0.0, gate_mm=0.0, lookahead=False)
    goal = np.zeros((n, 89), dtype=np.float32)
    cmap = ContactMap(env)
    ff = np.zeros((n, 44))
    rms = []
    for _ in range(3):
        expert = ClosedLoopExpert(ik, targets, led, goal, q_plan, cmap, cfg, act,
                                  feedforward=ff)
        rep = replay(act, midi, env=env, controller=expert)
        err = expert.tracking_error
        rms.append(float(np.sqrt(np.mean(err[:, :20] ** 2))))
        # The applied command is the plan plus the feed-forward (within the ctrlrange).
        assert np.allclose(rep.actions[:, :44], np.clip(act[:, :44] + ff, *_ranges(ik.scene)),
                           atol=1e-5)
        ff = learn_feedforward(ff, err, led, guided, 0.5)
        assert not ff[:, 22:].any() and not ff[:, FOREARM_ACTIONS].any()
    assert rms[2] < rms[1] < rms[0]
    assert rms[2] < 0.7 * rms[0]


def _ranges(scene):
    from pandora_data.robot.action import _action_map

    _, lo, hi = _action_map(scene)
    return lo, hi


def test_lookahead_release_lets_go_of_the_pressing_hands_holds_only():
    """The release candidate lifts the keys the pressing finger's hand already holds, to the end
    of each hold, and nothing of the other hand, of notes struck after the decision, or of the
    pressing finger itself."""
    from pandora_data.robot.expert import _LOOK_LIFT_M, ClosedLoopExpert
    from pandora_data.robot.ik import HandsIK

    ik = HandsIK()
    n = 16
    led = np.full((n, 10), -1)
    led[0:13, 1] = 40  # right index holds through the decision
    led[0:9, 4] = 47  # right little finger too, released sooner
    led[5:12, 2] = 42  # right middle finger strikes after the decision step: no hold yet
    led[6:10, 3] = 44  # right ring finger presses from step 6: the press being decided
    led[0:14, 6] = 20  # left index holds: another hand
    targets = np.zeros((n, 10, 3))
    goal = np.zeros((n, 89), dtype=np.float32)
    q_plan = np.zeros((n, ik.scene.model.nq))
    act = np.zeros((n, 45))
    k, o = 4, 6
    off = ClosedLoopExpert(ik, targets, led, goal, q_plan, None,
                           RetargetConfig(lookahead_release=False), act)
    assert off._release_holds(k, o, np.array([3])) == []
    expert = ClosedLoopExpert(ik, targets, led, goal, q_plan, None, RetargetConfig(), act)
    (release,) = expert._release_holds(k, o, np.array([3]))
    release()
    lifted = expert.mod_z > 0
    assert np.allclose(expert.mod_z[lifted], _LOOK_LIFT_M)
    want = np.zeros((n, 10), dtype=bool)
    want[k:13, 1] = True
    want[k:9, 4] = True
    np.testing.assert_array_equal(lifted, want)
    # A hand holding nothing else offers no release.
    assert expert._release_holds(k, o, np.array([6])) == []


def test_reachable_bounds_the_rollout_score_from_what_is_already_played():
    """The bound counts goal onsets hit or still within the tolerance of a later step, minus the
    wrong onsets already sounded; it never falls below the score the full rollout reaches."""
    from pandora_data.metrics import ONSET_TOLERANCE_STEPS as tol
    from pandora_data.robot.expert import LOOKAHEAD_STEPS, ClosedLoopExpert
    from pandora_data.robot.ik import HandsIK

    ik = HandsIK()
    n = 20
    goal = np.zeros((n, 89), dtype=np.float32)
    goal[2:6, 40] = 1.0  # onset at step 2
    goal[3:8, 50] = 1.0  # onset at step 3
    expert = ClosedLoopExpert(ik, np.zeros((n, 10, 3)), np.full((n, 10), -1), goal,
                              np.zeros((n, ik.scene.model.nq)), None, RetargetConfig(),
                              np.zeros((n, 45)))
    k = 0
    end = k + LOOKAHEAD_STEPS
    goals = expert._goal_window(k, end)
    assert goals == [(2, 40), (3, 50)]

    def steps(*played):  # one rollout step per entry: the (key, ...) it sounded
        return [([(k + i, key, {1}) for key in keys], np.zeros((10, 3)), None)
                for i, keys in enumerate(played)]

    # Nothing sounded yet after step 0: both onsets are still reachable.
    assert expert._reachable(goals, steps(()), 0) == 2
    # Step 2 + tol has passed without key 40: that onset is lost for good.
    s = 2 + tol
    assert expert._reachable(goals, steps(*[()] * (s + 1)), s) == 1
    # Key 40 sounded in time keeps its onset; a key no goal asks for costs one.
    played = steps((), (), (40, 70))
    assert expert._reachable(goals, played, 2) == 2 - 1
    # The bound holds the final score: the same steps scored as a whole rollout.
    full = played + steps((), (), (), (50,), ())[3:]
    assert expert._score(k, end, full)[0] <= expert._reachable(goals, played, 2)

