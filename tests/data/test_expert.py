"""The closed-loop expert's pieces (pandora_data.robot.expert) on RoboPianist's real model."""

from __future__ import annotations

import numpy as np
import pytest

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
    cfg = RetargetConfig(joint_kp=0.0, wrist_kp=0.0, joint_ki=0.0, gate_mm=0.0, lookahead=False)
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
    from pandora_data.robot.expert import _STEP_WEIGHT, LOOKAHEAD_STEPS, ClosedLoopExpert
    from pandora_data.robot.ik import HandsIK

    ik = HandsIK()
    n = 20
    goal = np.zeros((n, 89), dtype=np.float32)
    goal[2:6, 40] = 1.0  # onset at step 2
    goal[3:8, 50] = 1.0  # onset at step 3
    expert = ClosedLoopExpert(ik, np.zeros((n, 10, 3)), np.full((n, 10), -1), goal,
                              np.zeros((n, ik.scene.model.nq)), None,
                              RetargetConfig(lookahead_timing=False), np.zeros((n, 45)))
    k = 0
    end = k + LOOKAHEAD_STEPS
    goals = expert._goal_window(k, end)
    assert goals == [(2, 40), (3, 50)]

    def steps(*played):  # one rollout step per entry: the (key, ...) it sounded
        return [([(k + i, key, {1}) for key in keys], np.zeros((10, 3)), None, 0.5,
                 np.zeros(88, dtype=bool)) for i, keys in enumerate(played)]

    # Nothing sounded yet after step 0: both onsets are still reachable.
    assert expert._reachable(goals, steps(()), 0, end) == 2
    # Step 2 + tol has passed without key 40: that onset is lost for good.
    s = 2 + tol
    assert expert._reachable(goals, steps(*[()] * (s + 1)), s, end) == 1
    # Key 40 sounded in time keeps its onset; a key no goal asks for costs one.
    played = steps((), (), (40, 70))
    assert expert._reachable(goals, played, 2, end) == 2 - 1
    # The bound holds the final score: the same steps scored as a whole rollout.
    full = played + steps((), (), (), (50,), ())[3:]
    assert expert._score(k, end, full)[0] <= expert._reachable(goals, played, 2, end)
    # With the per-step F1 in the score (lookahead_timing, the default), the steps played count with their
    # F1 (0.5 each here) and the later ones as perfect: still a bound of the final score.
    timed = ClosedLoopExpert(ik, np.zeros((n, 10, 3)), np.full((n, 10), -1), goal,
                             np.zeros((n, ik.scene.model.nq)), None,
                             RetargetConfig(), np.zeros((n, 45)))
    w = _STEP_WEIGHT
    assert timed._reachable(goals, played, 2, end) == pytest.approx(1 + w * (3 * 0.5 + 2))
    assert timed._score(k, end, full)[0] == pytest.approx(1 + w * 5 * 0.5)
    assert timed._score(k, end, full)[0] <= timed._reachable(goals, played, 2, end)



def test_a_bounced_hold_is_offered_a_deeper_press_before_the_lift():
    """A wrong onset of the key a finger holds (it bounced under the finger) makes that finger
    a bouncer as well as a culprit; the lookahead then offers pressing it deeper, first, and
    lifting every culprit second; with ``lookahead_hold_down`` off only the lift."""
    from pandora_data.metrics import ONSET_TOLERANCE_STEPS as tol
    from pandora_data.robot.expert import (
        _LOOK_DEEPER_M,
        _LOOK_LIFT_M,
        LOOKAHEAD_STEPS,
        ClosedLoopExpert,
    )
    from pandora_data.robot.ik import HandsIK

    ik = HandsIK()
    n = 20
    led = np.full((n, 10), -1)
    led[0:12, 1] = 40  # right index holds key 40 from step 0
    goal = np.zeros((n, 89), dtype=np.float32)
    goal[0:12, 40] = 1.0
    args = (ik, np.zeros((n, 10, 3)), led, goal, np.zeros((n, ik.scene.model.nq)), None)
    k = 4
    bounce = k + tol + 1  # key 40 sounds again long after its goal onset: a wrong onset

    def steps(*played):
        return [(fs, np.zeros((10, 3)), None, 1.0, np.zeros(88, dtype=bool)) for fs in played]

    cfg = RetargetConfig(lookahead_hold_down=True, lookahead_timing=False)
    expert = ClosedLoopExpert(*args, cfg, np.zeros((n, 45)))
    window = steps([], [(bounce, 40, {1, 2})], [(bounce + 1, 70, {3})], [], [])
    score, _, culprits, bouncers, perfect, _ = expert._score(k, k + LOOKAHEAD_STEPS, window)
    assert (score, culprits, bouncers, perfect) == (-2, {1, 2, 3}, {1}, False)

    hold_down, lift_off = expert._silence_wrong(k, culprits, bouncers)
    span = slice(k, k + LOOKAHEAD_STEPS - 1)
    hold_down()
    want = np.zeros((n, 10))
    want[span, 1] = -_LOOK_DEEPER_M
    np.testing.assert_allclose(expert.mod_z, want)
    expert.mod_z[:] = 0.0
    lift_off()
    want = np.zeros((n, 10))
    want[span, 1:4] = _LOOK_LIFT_M
    np.testing.assert_allclose(expert.mod_z, want)

    off = ClosedLoopExpert(*args, RetargetConfig(lookahead_hold_down=False), np.zeros((n, 45)))
    assert [fn.__name__ for fn in off._silence_wrong(k, culprits, bouncers)] == ["lift_off"]
    assert off._silence_wrong(k, set(), set()) == []


class _FixedView:
    """A physics view whose actuators sit at fixed lengths, with no key down."""

    def __init__(self, lengths):
        self._lengths = lengths

    def lengths(self):
        return self._lengths

    def activation(self):
        return np.zeros(88, dtype=bool)

    def tips(self):
        return np.zeros((10, 3))


class _NoContacts:
    def touches(self, view):
        return []


def test_the_tracking_error_integral_runs_on_wrists_and_pressing_fingers_only():
    """With ``joint_ki`` the next command adds ki times the leaky sum of the errors of the
    wrists and of the fingers pressing at the next step; a finger that stops pressing starts
    from zero again, and the forearms (their own MPC) get nothing."""
    from pandora_data.robot.expert import _INTEGRAL_LEAK, ClosedLoopExpert
    from pandora_data.robot.ik import HandsIK

    ik = HandsIK()
    n = 6
    led = np.full((n, 10), -1)
    led[1:3, 1] = 40  # right index presses at steps 1 and 2
    args = (ik, np.zeros((n, 10, 3)), led, np.zeros((n, 89), dtype=np.float32),
            np.zeros((n, ik.scene.model.nq)), _NoContacts())
    ki, e = 0.2, 0.01
    cfg = RetargetConfig(joint_kp=0.0, wrist_kp=0.0, joint_ki=ki)
    expert = ClosedLoopExpert(*args, cfg, np.zeros((n, 45)))
    view = _FixedView(expert.want[0] - e)  # every actuator e short of its plan
    names = [name for hand in ik.scene.actuator_names for name in hand]
    wrist = np.array(["_A_WRJ" in name for name in names])
    index = np.array([name.startswith("rh_") and "_A_FF" in name.split("/")[-1]
                      for name in names])
    assert wrist.sum() == 4 and index.sum() == 3

    def expect(wrist_sum, index_sum):
        want = np.zeros(len(names))
        want[wrist] = ki * wrist_sum
        want[index] = ki * index_sum
        np.testing.assert_allclose(expert.state["joint_corr"], want, atol=1e-12)

    expert._observe(0, view, record=False)  # the index presses at step 1: integrated
    expect(e, e)
    expert._observe(1, view, record=False)
    expect((1 + _INTEGRAL_LEAK) * e, (1 + _INTEGRAL_LEAK) * e)
    expert._observe(2, view, record=False)  # no press at step 3: the index restarts
    expect((1 + _INTEGRAL_LEAK + _INTEGRAL_LEAK ** 2) * e, 0.0)

    off = ClosedLoopExpert(*args, RetargetConfig(joint_kp=0.0, wrist_kp=0.0, joint_ki=0.0),
                           np.zeros((n, 45)))
    off._observe(0, view, record=False)
    assert not off.state["joint_corr"].any()


def _timed_expert(led, goal, **cfg):
    from pandora_data.robot.expert import ClosedLoopExpert
    from pandora_data.robot.ik import HandsIK

    ik = HandsIK()
    n = len(led)
    return ClosedLoopExpert(ik, np.zeros((n, 10, 3)), led, goal, np.zeros((n, ik.scene.model.nq)),
                            _NoContacts(), RetargetConfig(lookahead_timing=True, **cfg),
                            np.zeros((n, 45)))


def test_timing_offers_a_later_press_and_a_longer_hold_where_the_keys_are_off_the_goal():
    """Where the base rollout shows a key down before its goal onset (the press led a step
    early), the finger plays the step before's plan (back 1); where a key the goal still holds
    is up because the plan let go, the finger plays its last press step again, and once more
    at the next decision (back 2). Keys already where the goal wants them get nothing."""
    n = 16
    led = np.full((n, 10), -1)
    goal = np.zeros((n, 89), dtype=np.float32)
    led[5:10, 1] = 40  # right index: press led from step 5, goal onset at step 6
    goal[6:10, 40] = 1.0
    led[0:4, 2] = 42  # right middle lets go at step 4; the goal holds key 42 to step 7
    goal[0:7, 42] = 1.0
    led[0:3, 6] = 20  # left index lets go with the goal at step 3
    goal[0:3, 20] = 1.0
    expert = _timed_expert(led, goal)
    k = 3
    active = [np.zeros(88, dtype=bool) for _ in range(5)]  # after steps 3, 4, ...
    active[2][40] = True  # key 40 down at step 5, a step before its goal onset
    fns = expert._timing(k, active)
    assert len(fns) == 2
    for fn in fns:
        fn()
    want = np.zeros((n, 10), dtype=np.int64)
    want[4, 2] = 1  # the middle finger holds at step 4
    want[5, 1] = 1  # the index comes down one step later
    np.testing.assert_array_equal(expert.back, want)
    # Next decision: the hold is offered again, from the same press step (two back).
    (again,) = expert._timing(4, active[1:])
    again()
    assert expert.back[5, 2] == 2
    # Keys where the goal wants them: key 40 not yet down, key 42 still down.
    fresh = _timed_expert(led, goal)
    quiet = [np.zeros(88, dtype=bool) for _ in range(5)]
    quiet[1][42] = True
    assert fresh._timing(k, quiet) == []
    # The rollouts' score: one onset outweighs every step's F1 of a window.
    from pandora_data.robot.expert import _STEP_WEIGHT, LOOKAHEAD_STEPS

    assert _STEP_WEIGHT * LOOKAHEAD_STEPS < 1.0


def test_a_finger_playing_another_steps_plan_is_solved_for_it_and_not_servoed_back():
    """back[k, f] = b: step k's online IK aims finger f at step k - b's target with that step's
    clear flag, and its tracking error against step k's plan neither feeds the next command
    nor the learnt feed-forward."""
    from pandora_data.piano import geometry
    from pandora_data.robot.expert import ClosedLoopExpert
    from pandora_data.robot.ik import HandsIK

    ik = HandsIK()
    n = 4
    g = geometry()
    keys = np.array([44, 46, 48, 49, 51, 27, 25, 24, 22, 20])
    press = g.press_points()
    targets = np.zeros((n, 10, 3))
    for f, key in enumerate(keys):
        targets[:, f] = press[int(f % 5 == 0)][key]
    targets[:, :, 2] = g.top_z[keys] + 0.02  # every finger hovers ...
    targets[1, 2, 2] = g.top_z[keys[2]] - 0.01  # ... but the right middle presses at step 1
    clear = np.ones((n, 10), dtype=bool)
    clear[1, 2] = False
    led = np.full((n, 10), -1)
    led[1, 2] = keys[2]
    q_plan = np.zeros((n, ik.scene.model.nq))
    cfg = RetargetConfig(joint_kp=0.3)
    expert = ClosedLoopExpert(ik, targets, led, np.zeros((n, 89), np.float32), q_plan,
                              _NoContacts(), cfg, np.zeros((n, 45)), clear=clear)
    back = np.zeros(10, dtype=np.int64)
    back[2] = 1
    zero = np.zeros(10)
    held = expert._resolve(2, zero, zero, back)
    # The same as an expert whose step-2 plan is step 1's for that finger.
    t2, c2 = targets.copy(), clear.copy()
    t2[2, 2], c2[2, 2] = targets[1, 2], clear[1, 2]
    same = ClosedLoopExpert(ik, t2, led, np.zeros((n, 89), np.float32), q_plan, _NoContacts(),
                            cfg, np.zeros((n, 45)), clear=c2)
    np.testing.assert_allclose(held, same._resolve(2, zero, zero), atol=1e-12)
    assert not np.allclose(held, expert._resolve(2, zero, zero))
    # Its servo error is not fed back, the other fingers' is.
    names = [name for hand in ik.scene.actuator_names for name in hand]
    middle = np.array([name.startswith("rh_") and "_A_MF" in name.split("/")[-1]
                       for name in names])
    expert.back[2, 2] = 1
    expert._observe(2, _FixedView(expert.want[2] - 0.01), record=True)
    assert not expert.state["joint_corr"][middle].any()
    assert not expert.tracking_error[2, middle].any()
    assert expert.state["joint_corr"][(expert.actuator_finger >= 0) & ~middle].all()


def test_a_rollout_predicts_the_episode_exactly_where_the_plan_saturates(tmp_path):
    """The replay clips the planned action to the action bounds before the expert corrects it,
    and so must the rollouts: a plan beyond a joint's range, corrected back inside by the
    tracking-error gain, would otherwise be rolled out from the bound while the episode plays
    the corrected command, and no rollout window would ever be reused."""
    from pandora_data.robot.action import qpos_to_action
    from pandora_data.robot.env import replay
    from pandora_data.robot.expert import ClosedLoopExpert
    from pandora_data.robot.ik import HandsIK

    midi = write_one_note_midi(tmp_path / "one.mid", seconds=1.0)
    env = make_env(midi)
    n = len(env.task._notes)
    ik = HandsIK()
    q_plan = np.zeros((n, ik.scene.model.nq))
    act = qpos_to_action(q_plan)
    lo, hi = _ranges(ik.scene)
    deviation = 0  # the right wrist's side-to-side actuator (RoboPianist action 0), to one side
    act[:, deviation] = hi[deviation] + 0.3
    goal = np.zeros((n, 89), dtype=np.float32)  # nothing to play: every window is perfect
    cfg = RetargetConfig(joint_ki=0.0, gate_mm=0.0)
    expert = ClosedLoopExpert(ik, np.full((n, 10, 3), np.nan), np.full((n, 10), -1), goal,
                              q_plan, ContactMap(env), cfg, act)
    rep = replay(act, midi, env=env, controller=expert)
    # The wrist went to the bound and the gain pulled the command back inside it.
    assert (rep.actions[n // 2:, deviation] < hi[deviation] - 0.01).all()
    # Each step went as the rollout before it predicted, so every window was continued.
    assert expert.reused == n - 2
    assert expert.rollout_steps[1] == 0


def test_a_candidate_resumed_from_the_best_rollout_plays_as_a_whole_one(tmp_path):
    """A candidate whose corrections first differ at step ``start`` takes the best rollout's
    steps before it and resumes its physics and controller state there: its steps and score
    equal those of the same candidate rolled out from k. One that changes no step of the window
    is not rolled out (it would replay the best and cannot beat it)."""
    from pandora_data.robot.action import qpos_to_action
    from pandora_data.robot.expert import LOOKAHEAD_STEPS, ClosedLoopExpert
    from pandora_data.robot.ik import HandsIK

    midi = write_one_note_midi(tmp_path / "one.mid", seconds=1.0)
    env = make_env(midi)
    n = len(env.task._notes)
    ik = HandsIK()
    scene = ik.scene
    q_plan = np.zeros((n, scene.model.nq))
    curl = [scene.joint_qpos(j) for j in scene.joint_names[0]
            if j.endswith(("FFJ3", "MFJ3", "RFJ3"))]
    q_plan[:, curl] = np.minimum(np.arange(n) / 8.0, 1.0)[:, None] * 1.5  # fingers dig in
    targets = np.zeros((n, 10, 3))
    for t in range(n):
        ik.reset(q_plan[t])
        targets[t] = ik.fingertips()
    act = qpos_to_action(q_plan)
    led = np.full((n, 10), -1)
    goal = np.zeros((n, 89), dtype=np.float32)
    goal[:, 39] = 1.0
    expert = ClosedLoopExpert(ik, targets, led, goal, q_plan, ContactMap(env), RetargetConfig(),
                              act)
    env.reset()
    k = 7
    for t in range(k):
        env.step(expert.act(t, act[t], env))
        expert.observe(t, env)
    end = k + LOOKAHEAD_STEPS
    expert._rollout(k)
    ref = expert._steps
    saved = tuple(a.copy() for a in expert.corrections)
    expert.mod_z[k + 2:end, 1:4] -= 0.01  # press deeper from step k + 2
    start = expert._first_change(saved, k, end)
    assert start == k + 2
    whole = expert._rollout(k)
    whole_steps = expert._steps
    steps_before = list(expert.rollout_steps)
    resumed = expert._rollout(k, ref=ref, start=start)
    assert expert.rollout_steps[1] - steps_before[1] == end - start  # only the changed steps
    assert resumed[0] == whole[0]
    for a, b in zip(whole_steps, expert._steps, strict=True):
        assert a[0] == b[0]  # the onsets sounded
        assert np.array_equal(a[1], b[1])  # fingertips
        assert np.array_equal(a[4], b[4])  # key states
        assert np.array_equal(a[2][3], b[2][3])  # the physics state
    # The correction changed the physics after its first step (the test is not vacuous).
    assert not np.array_equal(ref[-1][1], whole_steps[-1][1])

    expert.mod_z[:] = saved[0]
    played = list(expert.rollout_steps)

    def beyond():
        expert.mod_z[end:, 1] -= 0.01

    expert._greedy(k, [beyond], whole[0])
    assert expert.skipped == 1 and expert.rollout_steps == played
