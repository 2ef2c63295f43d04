"""Metric definitions: RoboPianist's P/R/F1 (vs sklearn and the evaluation wrapper) and onset F1."""

from __future__ import annotations

import numpy as np
import pretty_midi
import pytest

from pandora_data.metrics import onset_f1, robopianist_prf


def test_prf_matches_sklearn_per_step_mean():
    from sklearn.metrics import precision_recall_fscore_support

    rng = np.random.default_rng(0)
    goals = rng.random((60, 89)) < 0.03
    keys = rng.random((60, 88)) < 0.03
    goals[:10, :88] = False  # silent steps, some played silently, some not
    keys[:5] = False
    ref = np.array([precision_recall_fscore_support(g[:88].astype(float), k.astype(float),
                                                    average="binary", zero_division=1)[:3]
                    for g, k in zip(goals, keys, strict=True)]).mean(axis=0)
    got = robopianist_prf(keys, goals)
    assert got["precision"] == pytest.approx(ref[0], abs=1e-12)
    assert got["recall"] == pytest.approx(ref[1], abs=1e-12)
    assert got["f1"] == pytest.approx(ref[2], abs=1e-12)


def test_prf_matches_robopianist_wrapper_on_a_rollout(tmp_path):
    from robopianist.wrappers.evaluation import MidiEvaluationWrapper

    from pandora_data.robot.env import make_env

    pm = pretty_midi.PrettyMIDI()
    inst = pretty_midi.Instrument(0)
    for i, p in enumerate((60, 64, 67, 72)):
        inst.notes.append(pretty_midi.Note(80, p, 0.2 + 0.3 * i, 0.45 + 0.3 * i))
    pm.instruments.append(inst)
    midi = tmp_path / "song.mid"
    pm.write(str(midi))
    env = MidiEvaluationWrapper(make_env(midi))
    rng = np.random.default_rng(1)
    spec = env.action_spec()
    ts = env.reset()
    keys, goals = [], []
    while not ts.last():
        goals.append(np.asarray(ts.observation["goal"])[:89])
        ts = env.step(rng.uniform(spec.minimum, spec.maximum))
        keys.append(env.task.piano.activation.copy())
    ref = env.get_musical_metrics()
    got = robopianist_prf(np.array(keys), np.array(goals))
    assert np.array(keys).any(), "random actions should press some keys"
    for k in ("precision", "recall", "f1"):
        assert got[k] == pytest.approx(ref[k], abs=1e-12)


def _roll(t: int, notes: list[tuple[int, int, int]]) -> np.ndarray:
    a = np.zeros((t, 89), dtype=np.float32)
    for key, s, e in notes:
        a[s:e, key] = 1
    return a


def test_onset_f1_cases():
    goal = _roll(20, [(40, 2, 6), (44, 8, 12), (40, 14, 18)])
    exact = onset_f1(goal[:, :88], goal)
    assert exact["f1"] == 1.0 and exact["tp"] == 3
    silence = onset_f1(np.zeros((20, 88)), goal)
    assert silence["f1"] == 0.0 and silence["recall"] == 0.0
    late1 = onset_f1(_roll(20, [(40, 3, 7), (44, 9, 13), (40, 15, 19)])[:, :88], goal)
    assert late1["f1"] == 1.0
    late2 = onset_f1(_roll(20, [(40, 4, 7), (44, 10, 13), (40, 16, 19)])[:, :88], goal)
    assert late2["tp"] == 0 and late2["fp"] == 3 and late2["fn"] == 3
    extra = onset_f1(_roll(20, [(40, 2, 6), (44, 8, 12), (40, 14, 18), (50, 5, 7)])[:, :88],
                     goal)
    assert extra["fp"] == 1 and extra["tp"] == 3
    assert extra["precision"] == pytest.approx(0.75)
    # A held key through a re-strike is one key-down: the second note is missed.
    restrike = _roll(10, [(40, 1, 4), (40, 5, 8)])
    held = onset_f1(_roll(10, [(40, 1, 8)])[:, :88], restrike)
    assert held["tp"] == 1 and held["fn"] == 1
    assert onset_f1(np.zeros((5, 88)), np.zeros((5, 89)))["f1"] == 1.0
    with pytest.raises(ValueError):
        onset_f1(np.zeros((5, 88)), np.zeros((6, 89)))


def test_coverage_counts_goal_on_steps_with_the_key_down():
    from pandora_data.metrics import coverage

    goal = np.zeros((10, 89))
    goal[2:8, 40] = 1  # a 6-step note
    goal[4:6, 41] = 1  # a 2-step note
    keys = np.zeros((10, 88), dtype=bool)
    keys[2:7, 40] = True  # let go one step early: 5 of 6
    keys[0:2, 42] = True  # a wrong key does not count either way
    assert coverage(keys, goal) == pytest.approx(5 / 8)
    keys[4:6, 41] = True
    keys[7, 40] = True
    assert coverage(keys, goal) == 1.0
    assert coverage(np.zeros((3, 88)), np.zeros((3, 89))) == 1.0  # no goal: nothing to hold
    with pytest.raises(ValueError):
        coverage(keys[:5], goal)


def test_coverage_losses_name_the_cause_of_every_goal_on_step():
    """One note per cause, on its own key: the fractions are exact, in the documented order."""
    from pandora_data.metrics import COVERAGE_CAUSES, coverage, coverage_losses, schedule_keys

    n = 12
    goal = np.zeros((n, 89))
    keys = np.zeros((n, 88), dtype=bool)
    kof = np.full((n, 10), -1)  # the fingering: finger per key
    led = np.full((n, 10), -1)  # the plan's press schedule
    # Every note is goal-on at steps 2-7 (eight 6-step notes, 48 goal-on steps); per key, its
    # finger's fingered steps, planned steps and the key's down steps (half-open ranges).
    notes = {
        40: ((2, 8), (1, 7), [(2, 8)]),  # held; still down a step after the plan let go
        41: (None, None, []),  # no finger anywhere
        42: ((2, 8), None, []),  # fingered, never planned (dropped)
        43: ((2, 8), (1, 6), [(2, 6)]),  # the plan lets go two steps early
        44: ((2, 8), (4, 8), [(4, 8)]),  # the plan starts two steps late: a gap
        45: ((2, 8), (1, 8), []),  # commanded throughout, never down
        46: ((2, 8), (1, 8), [(3, 6)]),  # down a step late, up two steps early
        47: ((2, 8), (1, 8), [(2, 4), (5, 8)]),  # bounces up at step 4 (left hand, finger 7)
    }
    for f, (key, (fingered, planned, down)) in enumerate(notes.items()):
        goal[2:8, key] = 1
        if fingered:
            kof[slice(*fingered), f] = key
        if planned:
            led[slice(*planned), f] = key
        for span in down:
            keys[slice(*span), key] = True
    keys[0, 30] = True  # a wrong key counts nowhere
    out = coverage_losses(keys, goal, schedule_keys(kof), schedule_keys(led))
    assert tuple(out) == COVERAGE_CAUSES
    want = {"down": 6 + 4 + 4 + 3 + 5, "unfingered": 6, "unplanned": 6, "plan_let_go": 2,
            "plan_gap": 2, "key_missed": 6, "key_late": 1, "key_let_go": 2, "key_bounced": 1}
    assert out == {c: pytest.approx(want[c] / 48, abs=1e-4) for c in COVERAGE_CAUSES}
    assert out["down"] == pytest.approx(coverage(keys, goal), abs=1e-4)
    # No goal: nothing lost; mismatched lengths are an error.
    none = coverage_losses(np.zeros((3, 88)), np.zeros((3, 89)), np.zeros((3, 88), bool),
                           np.zeros((3, 88), bool))
    assert none["down"] == 1.0 and sum(none.values()) == 1.0
    with pytest.raises(ValueError):
        coverage_losses(keys[:5], goal, schedule_keys(kof), schedule_keys(led))


def test_onset_f1_bound_never_falls_below_the_final_f1():
    """After every prefix of an episode the bound is at least the whole episode's onset F1, and
    it counts a goal onset as missed only once its tolerance has passed: a key that goes down
    one step late still hits it."""
    from pandora_data.metrics import ONSET_TOLERANCE_STEPS, onset_errors, onset_f1, onset_f1_bound

    rng = np.random.default_rng(3)
    for _ in range(20):
        goal = rng.random((60, 88)) > 0.97
        keys = goal.copy()
        keys[rng.random((60, 88)) > 0.97] ^= True  # some wrong, some missing
        keys = np.roll(keys, rng.integers(-1, 2), axis=0)  # early, on time or late
        n_goal = onset_errors(goal, goal)[2]
        final = onset_f1(keys, goal)["f1"]
        for done in range(1, 61):
            assert onset_f1_bound(keys[:done], goal[:done], n_goal) >= final - 1e-12
    goal = np.zeros((10, 88), dtype=bool)
    goal[3:6, 40] = True
    late = np.roll(goal, ONSET_TOLERANCE_STEPS, axis=0)
    assert onset_f1(late, goal)["f1"] == 1.0
    assert onset_f1_bound(late[:3 + ONSET_TOLERANCE_STEPS], goal[:3 + ONSET_TOLERANCE_STEPS], 1) == 1.0
    assert onset_f1_bound(np.zeros_like(goal), goal, 1) == 0.0  # silence: missed for good
