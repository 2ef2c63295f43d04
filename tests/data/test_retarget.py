"""The retarget stage end to end on a synthetic scale (trajectory.parquet + aligned.mid)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pretty_midi
import pytest

from pandora_data import schema, tables
from pandora_data.errors import PandoraError
from pandora_data.manifest import Song
from pandora_data.runner import StageContext, run_stage
from pandora_data.workdir import SongDir
from tests.data.retarget_demo import write_demo_song

_SCALE = (60, 62, 64, 65, 67, 65, 64, 62)  # up and down around middle C, right hand


def _scale_midi(path, start_s: float = 0.5, note_s: float = 0.3):
    pm = pretty_midi.PrettyMIDI()
    inst = pretty_midi.Instrument(0)
    for i, p in enumerate(_SCALE):
        inst.notes.append(pretty_midi.Note(80, p, start_s + i * note_s,
                                           start_s + (i + 1) * note_s - 0.05))
    pm.instruments.append(inst)
    pm.write(str(path))


@pytest.fixture
def song_dir(tmp_path):
    src = tmp_path / "scale.mid"
    _scale_midi(src)
    wd = SongDir.of(tmp_path / "work", "scale")
    write_demo_song(wd.root, src)
    return wd


def test_stage_writes_episode_and_report(song_dir):
    ctx = StageContext(song=Song(id="scale", midi=str(song_dir.aligned_midi)), wd=song_dir,
                       options={"retarget.correction_passes": 1})
    report = run_stage("retarget", ctx)
    ep, _ = tables.read_table(song_dir.episode)
    assert tuple(ep) == schema.EPISODE_COLUMNS
    n = report["frames"]
    for name in schema.EPISODE_COLUMNS:
        f = schema.FEATURES[name]
        assert ep[name].shape == (n, *f.shape), name
        assert np.isfinite(ep[name].astype(np.float64)).all(), name
    for key in ("replay", "nominal_replay"):
        assert set(report[key]) >= {"precision", "recall", "f1", "onset_f1", "coverage"}
        assert 0.0 <= report[key]["coverage"] <= 1.0
    _, meta = tables.read_table(song_dir.episode)
    assert meta["replay"] == report["replay"]  # the episode carries its figures (for info)
    # Where the key-down time went: every goal-on step once, the key-down ones the coverage.
    from pandora_data.metrics import COVERAGE_CAUSES

    assert meta["coverage_causes"] == report["coverage_causes"]
    for key in ("replay", "nominal_replay"):
        causes = report["coverage_causes"][key]
        assert tuple(causes) == COVERAGE_CAUSES
        assert sum(causes.values()) == pytest.approx(1.0, abs=1e-3)
        assert causes["down"] == pytest.approx(report[key]["coverage"], abs=1e-3)
    # The configured plan lets go one step before the goal (hold_steps -1), so the kept pass
    # loses at least a step per note to the plan's release where it kept that plan.
    if report["plan"] == "configured":
        assert report["coverage_causes"]["replay"]["plan_let_go"] > 0
    assert report["plan"] in ("configured", "held", "spliced")
    assert report["hold_steps_let_go_by_ik"] == 0  # retarget.hold_tol_mm is off by default
    assert set(report["ik_error_mm"]) == {"median", "p95"}
    assert report["ik_error_mm"]["median"] < 2.0
    assert report["correction_passes"] <= 1
    kept = report["passes"][report["best_pass"]]
    assert kept["missed"] == report["onsets"] - report["onsets_hit"]
    assert kept["onset_f1"] == report["replay"]["onset_f1"]
    assert report["presses_dropped"] >= 0
    # The closed-loop expert plays the scale, at least as well as its plan open loop (the
    # nominal), and holds most of its notes.
    assert report["replay"]["onset_f1"] >= 0.8
    assert report["replay"]["onset_f1"] >= report["nominal_replay"]["onset_f1"]
    assert report["replay"]["coverage"] >= 0.6
    assert not np.array_equal(ep["action"], ep["action.nominal"])
    assert (ep["observation.fingertips_source"] == schema.FINGERTIPS_PLANNER).all()
    extra, _ = tables.read_table(song_dir.root / "retarget_extra.parquet")
    assert extra["targets"].shape == (n, 10, 3)
    # The recorded action is the closed-loop expert's applied command, to the bit: open loop it
    # replays the same physics (the same joints every step), not just the same key presses.
    from pandora_data.robot.env import replay

    again = replay(ep["action"], song_dir.aligned_midi)
    assert np.array_equal(again.actions, ep["action"])
    assert np.array_equal(again.joints_before, ep["observation.state"])
    assert np.array_equal(again.key_states, extra["key_states"])
    assert again.metrics["onset_f1"] == pytest.approx(report["replay"]["onset_f1"], abs=1e-4)
    # A second run with the same inputs is skipped by hash.
    assert run_stage("retarget", ctx)["skipped"] is True


def test_the_nominal_is_the_best_open_loop_replay_and_replays_as_reported(song_dir,
                                                                           monkeypatch):
    """The learnt nominal: each open-loop replay after the first tracks the plan better (the
    feed-forward learnt from the last one's errors), the report's nominal figures are those of
    the kept replay, and the stored ``action.nominal`` replays in RoboPianist to its key states
    (the learning replays run on a copy of the physics; here the last is kept whatever it
    scores, so the check is of one of those)."""
    import pandora_data.robot.retargeter as retargeter
    from pandora_data.robot.env import replay
    from pandora_data.stages import retarget

    monkeypatch.setattr(retargeter, "better_nominal", lambda m, best, first, slack: True)
    options = {"retarget.correction_passes": 0, "retarget.held_plan": False,
               "retarget.nominal_passes": 2}
    ctx = StageContext(song=Song(id="scale", midi=str(song_dir.aligned_midi)), wd=song_dir,
                       options=options)
    report = run_stage("retarget", ctx)
    history = report["nominal_passes"]
    assert len(history) == 3
    rms = [h["tracking_error_rms"] for h in history]
    assert rms[1] < rms[0] and rms[2] < rms[0]
    assert report["nominal_pass"] == 2
    kept = history[2]
    assert {k: kept[k] for k in report["nominal_replay"]} == report["nominal_replay"]
    ep, _ = tables.read_table(song_dir.episode)
    extra, _ = tables.read_table(retarget.extra_path(ctx))
    again = replay(ep["action.nominal"], song_dir.aligned_midi)
    assert np.array_equal(again.actions, ep["action.nominal"])
    assert np.array_equal(again.key_states, extra["nominal_key_states"])
    assert again.metrics["f1"] == pytest.approx(report["nominal_replay"]["f1"], abs=1e-4)

    plain = StageContext(song=ctx.song, wd=song_dir,
                         options={**options, "retarget.nominal_passes": 0})
    report = run_stage("retarget", plain)
    assert report["nominal_pass"] == 0 and len(report["nominal_passes"]) == 1
    assert report["nominal_passes"][0]["tracking_error_rms"] == rms[0]


def test_a_pass_started_from_the_nominal_plays_its_feed_forward(song_dir, monkeypatch):
    """With ``retarget.start_from_nominal`` the plan's nominal is learnt first and its first
    closed-loop pass starts from that feed-forward; the episode's nominal is that one."""
    import pandora_data.robot.retargeter as retargeter

    monkeypatch.setattr(retargeter, "better_nominal", lambda m, best, first, slack: True)
    given = []
    one_pass = retargeter._one_pass

    def spy(rt, plan, goal, cmap, memo, feedforward, *rest):
        given.append((plan.nominal, feedforward))
        return one_pass(rt, plan, goal, cmap, memo, feedforward, *rest)

    monkeypatch.setattr(retargeter, "_one_pass", spy)
    ctx = StageContext(song=Song(id="scale", midi=str(song_dir.aligned_midi)), wd=song_dir,
                       options={"retarget.correction_passes": 0, "retarget.held_plan": False,
                                "retarget.nominal_passes": 1,
                                "retarget.start_from_nominal": True})
    report = run_stage("retarget", ctx)
    ((nominal, feedforward),) = given
    assert nominal is not None and nominal.best_pass == 1
    assert feedforward is nominal.feedforward and np.abs(feedforward).max() > 0
    ep, _ = tables.read_table(song_dir.episode)
    np.testing.assert_array_equal(ep["action.nominal"], nominal.actions)
    assert report["nominal_pass"] == 1


def test_a_learnt_nominal_is_kept_on_per_step_f1_within_the_onset_slack():
    from pandora_data.robot.retargeter import better_nominal

    first = {"f1": 0.46, "onset_f1": 0.76}
    assert better_nominal({"f1": 0.60, "onset_f1": 0.74}, first, first, 0.03)
    assert not better_nominal({"f1": 0.60, "onset_f1": 0.72}, first, first, 0.03)  # onsets
    assert not better_nominal({"f1": 0.45, "onset_f1": 0.80}, first, first, 0.03)
    best = {"f1": 0.60, "onset_f1": 0.74}
    assert better_nominal({"f1": 0.60, "onset_f1": 0.75}, best, first, 0.03)  # tie: onsets
    assert not better_nominal({"f1": 0.59, "onset_f1": 0.76}, best, first, 0.03)


def test_holds_the_ik_cannot_keep_are_let_go_and_counted(song_dir):
    # A tolerance below any IK residual: every hold past its first steps is let go.
    ctx = StageContext(song=Song(id="scale", midi=str(song_dir.aligned_midi)), wd=song_dir,
                       options={"retarget.correction_passes": 0, "retarget.held_plan": False,
                                "retarget.jump_m": 1.0, "retarget.hold_tol_mm": 1e-6})
    report = run_stage("retarget", ctx)
    assert report["hold_steps_let_go_by_ik"] > 0
    from pandora_data.robot.plan import _MIN_HOLD_STEPS
    from pandora_data.robot.schedule import press_starts
    from pandora_data.stages import retarget

    extra, _ = tables.read_table(retarget.extra_path(ctx))
    led = np.asarray(extra["led_key_of_finger"])

    for t, f in np.argwhere(press_starts(led)):  # no press is held past its first steps
        assert (led[t:t + _MIN_HOLD_STEPS + 1, f] == led[t, f]).sum() <= _MIN_HOLD_STEPS


def test_bad_trajectory_is_one_clear_error(song_dir):
    cols, meta = tables.read_table(song_dir.trajectory)
    del cols["key_of_finger"]
    tables.write_table(song_dir.trajectory, cols, meta)
    ctx = StageContext(song=Song(id="scale", midi="x"), wd=song_dir)
    with pytest.raises(PandoraError, match="key_of_finger"):
        run_stage("retarget", ctx)


def test_release_for_jumps_frees_the_hand_before_a_leap():
    from pandora_data.piano import pitch_to_key
    from pandora_data.robot.plan import release_for_jumps

    led = np.full((30, 10), -1)
    bass, chord, near = pitch_to_key(36), pitch_to_key(55), pitch_to_key(38)
    led[0:20, 9] = bass  # left little finger holds a bass note ...
    led[12:20, 5] = chord  # ... while the left thumb must strike 2 octaves up at step 12
    led[0:20, 4] = pitch_to_key(72)  # right hand unaffected
    out = release_for_jumps(led, speed_m_s=0.6)
    assert (out[:, 5] == led[:, 5]).all() and (out[:, 4] == led[:, 4]).all()
    assert (out[:2, 9] == bass).all()  # the bass onset is still played
    assert (out[12:, 9] == -1).all()  # and let go before the leap
    released = int(np.argmax(out[:, 9] < 0))
    assert released <= 12 - 1
    near_led = led.copy()
    near_led[12:20, 5] = near  # a neighbouring key: no leap, the hold stays
    assert (release_for_jumps(near_led, 0.6) == near_led).all()
    # The same finger leaps after a one-step lift (a re-fingered bass under a chord): its hold
    # ends early too, not just at the lift.
    solo = np.full((30, 10), -1)
    solo[0:11, 9] = chord
    solo[12:20, 9] = bass
    out = release_for_jumps(solo, speed_m_s=0.6)
    assert (out[12:20, 9] == bass).all() and (out[:2, 9] == chord).all()
    assert (out[6:12, 9] == -1).all()
    # A hand that reaches part of the way while holding lets go later, by that part's travel.
    from pandora_data.piano import geometry

    dist = abs(geometry().center[chord, 1] - geometry().center[bass, 1])
    reach = release_for_jumps(led, speed_m_s=0.6, reach_m=dist / 2)
    full_need = 12 - int(np.argmax(release_for_jumps(led, 0.6)[:, 9] < 0))
    half_need = 12 - int(np.argmax(reach[:, 9] < 0))
    assert half_need == int(np.ceil(dist / 2 / 0.6 / schema.CONTROL_TIMESTEP_S))
    assert 0 < half_need < full_need
    assert (reach[12:, 9] == -1).all()  # still let go by the leap's onset


def test_holds_to_cut_lets_go_only_where_the_configured_release_played_better():
    from pandora_data.piano import pitch_to_key
    from pandora_data.robot.plan import holds_to_cut

    n, lead = 30, 1
    bass, chord, top = pitch_to_key(36), pitch_to_key(55), pitch_to_key(72)
    held = np.full((n, 10), -1)
    held[0:20, 9] = bass  # the left little finger holds a bass note ...
    held[11:20, 5] = chord  # ... while the left thumb strikes (led) at step 11
    held[0:8, 0] = top  # the right thumb holds a note to step 8 ...
    held[14:20, 1] = top + 2  # ... and the hand plays its next one (led) at step 14
    configured = held.copy()
    configured[8:20, 9] = -1  # the configured plan lets go of the bass for the leap
    configured[6:8, 0] = -1  # and of the right thumb's note two steps early
    goal_on = np.zeros((n, 88), dtype=bool)
    goal_on[1, bass] = goal_on[12, chord] = goal_on[1, top] = goal_on[15, top + 2] = True
    none = np.zeros_like(goal_on)

    # Both passes play every onset: the holds are kept.
    cut = holds_to_cut(held, configured, goal_on, [goal_on, goal_on], [none, none], lead)
    assert not cut.any()
    # The held pass misses the chord the thumb leaps to: the bass is let go as configured; the
    # right hand's hold, judged on its own window, is kept.
    missed = goal_on.copy()
    missed[12, chord] = False
    cut = holds_to_cut(held, configured, goal_on, [missed, goal_on], [none, none], lead)
    assert cut[8:20, 9].all() and cut.sum() == 12
    # A wrong onset the held pass sounds within the right hand's window cuts that hold too; one
    # after the window does not.
    stray = none.copy()
    stray[10, top + 1] = True
    cut = holds_to_cut(held, configured, goal_on, [goal_on, goal_on], [stray, none], lead)
    assert cut[6:8, 0].all() and cut[8:20, 9].all()
    late = none.copy()
    late[25, top + 1] = True
    cut = holds_to_cut(held, configured, goal_on, [goal_on, goal_on], [late, none], lead)
    assert not cut.any()
    # Where the configured pass did worse, the held plan's hold stays.
    cut = holds_to_cut(held, configured, goal_on, [goal_on, missed], [none, none], lead)
    assert not cut.any()


def test_the_spliced_plan_is_judged_on_the_two_first_passes():
    from types import SimpleNamespace

    from pandora_data.piano import pitch_to_key
    from pandora_data.robot.config import RetargetConfig
    from pandora_data.robot.retargeter import ExpertPlan, _spliced

    n = 30
    bass, chord = pitch_to_key(36), pitch_to_key(55)
    held = np.full((n, 10), -1)
    held[0:20, 9] = bass
    held[11:20, 5] = chord
    configured = held.copy()
    configured[8:20, 9] = -1
    goal = np.zeros((n, 89))
    goal[1:21, bass] = goal[12:21, chord] = 1.0
    played = np.zeros((n, 88), dtype=bool)
    played[1:21, bass] = True  # the held pass holds the bass and never sounds the chord
    conf_played = np.zeros((n, 88), dtype=bool)
    conf_played[1:9, bass] = conf_played[12:21, chord] = True
    firsts = [(SimpleNamespace(led=configured), SimpleNamespace(key_states=conf_played)),
              (SimpleNamespace(led=held), SimpleNamespace(key_states=played))]
    cuts = []

    def splice(cut):
        cuts.append(cut)
        return ExpertPlan(*[None] * 7, name="spliced")

    assert _spliced(*firsts, firsts[1][0], goal, RetargetConfig(), splice) == []
    # Every extra hold of the held plan is cut: that is the configured plan again, not played.
    assert not cuts
    held[22:28, 0] = pitch_to_key(72)  # a right-hand note both plans hold and both passes play
    held[28:30, 0] = pitch_to_key(72)
    configured[22:28, 0] = pitch_to_key(72)
    goal[23:30, pitch_to_key(72)] = 1.0
    played[23:30, pitch_to_key(72)] = conf_played[23:29, pitch_to_key(72)] = True
    held[22:26, 1] = pitch_to_key(74)  # and another, which the configured plan lets go at 24
    configured[22:24, 1] = pitch_to_key(74)
    [plan] = _spliced(*firsts, firsts[1][0], goal, RetargetConfig(), splice)
    [cut] = cuts
    assert cut[8:20, 9].all() and cut.sum() == 12  # the bass is let go, the right hand holds on
    assert plan.splice == {"splice_round": 1, "splice_let_go": 12, "splice_kept": 4}
    # A second round judges what the first kept (the right hand's hold) on the spliced pass: it
    # sounded a wrong onset there, so that hold goes too, on top of the first round's cut.
    spliced = held.copy()
    spliced[cut] = -1
    spliced_played = played.copy()
    spliced_played[8:21, bass] = False
    spliced_played[29, pitch_to_key(73)] = True
    second = [firsts[0], (SimpleNamespace(led=spliced), SimpleNamespace(key_states=spliced_played))]
    [plan] = _spliced(*second, firsts[1][0], goal, RetargetConfig(), splice, done=1)
    assert cuts[-1][8:20, 9].all() and cuts[-1][28:30, 0].all() and cuts[-1].sum() == 14
    assert plan.splice == {"splice_round": 2, "splice_let_go": 14, "splice_kept": 2}
    # A round that would cut every hold left is the configured plan again: no plan.
    spliced_played[24, pitch_to_key(75)] = True
    assert _spliced(*second, firsts[1][0], goal, RetargetConfig(), splice, done=1) == []


def test_infeasible_holds_lets_go_only_from_where_the_ik_loses_the_key():
    from pandora_data.piano import pitch_to_key
    from pandora_data.robot.config import RetargetConfig
    from pandora_data.robot.plan import _MIN_HOLD_STEPS, expert_targets, infeasible_holds

    led = np.full((30, 10), -1)
    bass, chord = pitch_to_key(36), pitch_to_key(55)
    led[0:20, 9] = bass  # a long hold ...
    led[12:20, 5] = chord  # ... and a press the hand makes while holding it
    led[2:9, 4] = pitch_to_key(72)  # the other hand: short, its error early only
    error = np.full((30, 10), np.nan)
    error[led >= 0] = 0.001
    error[14:16, 9] = 0.009  # the IK pulls the held finger off its key at step 14
    error[17, 9] = 0.002  # ... and gets it back: the hold is not resumed
    error[2:2 + _MIN_HOLD_STEPS, 4] = 0.02  # the press's first steps: never cut
    cut = infeasible_holds(led, error, tol_m=0.006)
    assert cut[14:20, 9].all() and not cut[:14, 9].any() and not cut[20:, 9].any()
    assert not cut[:, 4].any() and not cut[:, 5].any()
    assert cut.sum() == 6
    assert not infeasible_holds(led, error, tol_m=0.01).any()
    # The plan drops those steps from the schedule, and only those.
    kof = np.full((30, 10), -1)
    kof[1:21, 9] = bass  # goal timing: expert_targets leads it by lead_steps (1)
    kof[13:21, 5] = chord
    tips = np.zeros((30, 10, 3))
    cfg = RetargetConfig(jump_m=1.0)
    _, free, _ = expert_targets(tips, kof, cfg)
    _, held, _ = expert_targets(tips, kof, cfg, cut)
    assert (held[cut] == -1).all() and (held[~cut] == free[~cut]).all()
    assert (free[cut] == bass).all()


def test_servo_forearm_moves_during_free_time_and_arrives():
    """A 15 cm leap of the left forearm between two presses: commanded early, there on time."""
    from pandora_data.robot.scene import hands_scene
    from pandora_data.robot.servo import forearm_servos, servo_forearm

    t_len, nq = 40, 52
    q = np.zeros((t_len, nq))
    q[20:, 26] = 0.15  # left forearm_tx: the IK jumps 15 cm at step 20, where a press starts
    led = np.full((t_len, 10), -1)
    led[5:12, 6] = 40
    led[20:26, 6] = 30
    adr = [np.array([0, 1]), np.array([26, 27])]
    lo = np.array([[-0.76, 0.0], [-0.46, 0.0]])
    hi = np.array([[0.46, 0.06], [0.76, 0.06]])
    fixed, cmds, terms = servo_forearm(q, led, None, adr, forearm_servos(hands_scene(), 0.05),
                                       lo, hi)
    x = fixed[:, 26]
    assert np.isnan(fixed[:, 2]).all() and not np.isnan(fixed[:, [0, 1, 26, 27]]).any()
    assert abs(x[20] - 0.15) < 0.005 and np.abs(x[5:12]).max() < 0.005  # on target while pressing
    assert x[13] > 0.01 and x[17] > 0.1  # under way as soon as the hand is free
    assert cmds[15:20, 2].max() > 0.15  # the command overshoots to make the servo hurry
    assert (cmds[:, 2] <= hi[1, 0]).all() and (cmds[:, 2] >= lo[1, 0]).all()
    assert (terms[0, 12:20, 2] == 0.15).all()  # free steps aim at the next press
    assert terms[1, 15, 2] < terms[1, 22, 2]  # ... weakly


def test_hand_over_gives_the_thumb_a_note_and_rolls_a_chord_it_cannot():
    from pandora_data.piano import geometry
    from pandora_data.robot.plan import hand_over

    g = geometry()
    t_len = 20
    kof = np.full((t_len, 10), -1)
    kof[5:12, 9] = 20  # the left pinky holds a bass key; its thumb could not reach key 32
    kof[5:12, 7] = 24
    kof[5:12, 1] = 36  # the right hand plays just above
    out, handed, rolled = hand_over(kof, [(5, 12, 5, 32)], pad=3)
    assert (handed, rolled) == (1, 0) and (out[5:12, 0] == 32).all()
    assert g.center[36, 1] - g.center[32, 1] < 0.12
    # The right hand far above: the left hand rolls the chord inside the onset tolerance.
    far = kof.copy()
    far[5:12, 1] = 70
    out, handed, rolled = hand_over(far, [(5, 12, 5, 32)], pad=3)
    assert (handed, rolled) == (0, 1)
    assert (out[5, [7, 9]] == [24, 20]).all() and (out[6:12, [7, 9]] == -1).all()
    assert out[5, 5] == -1 and (out[6:12, 5] == 32).all()


def test_shape_ahead_moves_the_hovering_fingers_with_the_approach():
    from pandora_data.robot.plan import APPROACH_STEPS, shape_ahead

    t_len = 12
    targets = np.zeros((t_len, 10, 3))
    targets[:, 5:, 1] = -0.05
    targets[8:, 5:, 1] = -0.30  # the human's left hand gets to the new position at step 8
    led = np.full((t_len, 10), -1)
    led[7:10, 9] = 18  # pinky press, led one step before that onset
    shape_ahead(targets, led, base=1)
    lo = 7 - APPROACH_STEPS
    assert np.allclose(targets[lo:8, 5:9, 1], -0.30)  # the other fingers go along
    assert np.allclose(targets[:lo, 5:9, 1], -0.05)
    assert np.allclose(targets[:, :5, 1], 0.0)  # the right hand is untouched


def test_learn_feedforward_learns_only_where_the_hand_plays():
    from pandora_data.robot.action import FOREARM_ACTIONS
    from pandora_data.robot.ilc import learn_feedforward

    n = 6
    err = np.ones((n, 44))
    led = np.full((n, 10), -1)
    led[2:4, 1] = 40  # right index presses at steps 2-3
    guided = np.zeros((n, 10), dtype=bool)
    guided[1, 1] = True  # ... after approaching at step 1
    guided[5, 7] = True  # left middle finger leaves a key at step 5
    ff = learn_feedforward(np.zeros((n, 44)), err, led, guided, 0.5)
    right = np.arange(22)
    left = np.arange(22, 44)
    assert np.allclose(ff[1:4][:, right[:20]], 0.5) and not ff[[0, 4, 5]][:, right].any()
    assert np.allclose(ff[5, left[:20]], 0.5) and not ff[:5][:, left].any()
    assert not ff[:, FOREARM_ACTIONS].any()  # the forearms are the MPC's
    again = learn_feedforward(ff, -err, led, guided, 0.5)  # errors accumulate (and cancel)
    assert not again.any()


def test_lead_schedule_leads_the_press_and_keeps_the_release():
    """A key commanded up at step t is already up after it: a press led by a step must not be
    released a step early too (twinkle lost 25 of 34 notes' last step that way)."""
    from pandora_data.robot.plan import lead_schedule

    kof = np.full((12, 10), -1)
    kof[3:7, 1] = 40  # a note on steps 3-6 ...
    kof[8:10, 1] = 40  # ... re-struck after the goal's one-step gap
    kof[4:9, 6] = 20  # another finger's held note
    out = lead_schedule(kof, lead=1, hold=0)
    assert (np.nonzero(out[:, 6] == 20)[0] == np.arange(3, 9)).all()  # led onset, same release
    # The re-strike keeps a one-step gap before its led press, where the finger lifts.
    assert out[2:6, 1].tolist() == [40] * 4 and out[6, 1] == -1 and out[7:10, 1].tolist() == [40] * 3
    held = lead_schedule(kof, lead=0, hold=1)
    assert (np.nonzero(held[:, 6] == 20)[0] == np.arange(4, 10)).all()  # held one step past
    # The held plan's defaults keep a press to its goal release (key up after the step); only a
    # re-strike gives up the step before its led re-press.
    from pandora_data.robot.config import RetargetConfig

    cfg = RetargetConfig()
    held_plan = lead_schedule(kof, cfg.lead_steps, cfg.held_hold_steps)
    assert (held_plan[4:9, 6] == 20).all() and (held_plan[3:6, 1] == 40).all()
    # The old behaviour (the whole press shifted) is hold = -lead.
    shifted = np.full_like(kof, -1)
    shifted[:-1] = kof[1:]
    assert (lead_schedule(kof, lead=1) == shifted).all()


def test_retarget_config_parses_validates_and_has_one_home_for_defaults():
    from pandora_data.config import build_config, config_params
    from pandora_data.robot.config import RetargetConfig
    from pandora_data.robot.ik import IKOptions

    cfg = build_config(RetargetConfig, {"retarget.press_depth_m": "0.009",
                                        "retarget.lookahead": "off",
                                        "retarget.correction_passes": 2.0, "other.x": 1})
    assert (cfg.press_depth_m, cfg.lookahead, cfg.correction_passes) == (0.009, False, 2)
    assert build_config(RetargetConfig, {"retarget.lead_depth_m": "none"}).lead_depth_m is None
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.press_depth_m = 0.02
    for bad in ({"retarget.press_deph_m": 0.01}, {"retarget.press_depth_m": "deep"},
                {"retarget.press_depth_m": 0.5}, {"retarget.correction_passes": 1.5}):
        with pytest.raises(PandoraError, match="retarget"):
            build_config(RetargetConfig, bad)
    assert config_params(cfg)["press_depth_m"] == 0.009
    # One home: the IK's defaults are the config's.
    base = RetargetConfig()
    assert IKOptions().clearance_m == base.clearance_m
    assert IKOptions().min_hand_gap_m == base.min_hand_gap_m


def test_later_passes_decide_again_only_around_missed_and_wrong_onsets():
    from pandora_data.robot.expert import LOOKAHEAD_STEPS
    from pandora_data.robot.retargeter import _trouble

    n = 40
    goal = np.zeros((n, 89))
    goal[10:14, 40] = 1  # played
    goal[25:28, 50] = 1  # missed
    keys = np.zeros((n, 88), dtype=bool)
    keys[10:14, 40] = True
    keys[33:35, 60] = True  # a wrong key
    decide, keep = _trouble(keys, goal)
    assert decide[25 - LOOKAHEAD_STEPS:25].all() and decide[33 - LOOKAHEAD_STEPS:33].all()
    assert not decide[:25 - LOOKAHEAD_STEPS].any() and not decide[25:33 - LOOKAHEAD_STEPS].any()
    assert keep[:25 - LOOKAHEAD_STEPS].all() and not keep[25 - LOOKAHEAD_STEPS:30].any()


def test_the_kept_pass_holds_its_notes_without_losing_onsets_or_adding_wrong_ones():
    from pandora_data.robot.retargeter import better_pass

    def m(onset, f1, wrong=3):
        return {"onset_f1": onset, "f1": f1, "onsets_wrong": wrong}

    kept = m(0.90, 0.60)
    assert better_pass(m(0.895, 0.70), kept, 0.90)  # a hair fewer onsets, notes held longer
    assert not better_pass(m(0.87, 0.80), kept, 0.90)  # clearly fewer onsets
    assert not better_pass(m(0.90, 0.70, wrong=5), kept, 0.90)  # held longer with stray notes
    assert better_pass(m(0.93, 0.50), kept, 0.93)  # clearly more onsets
    assert not better_pass(m(0.90, 0.59), kept, 0.90)


def _retarget(work: Path, src: Path, options: dict) -> tuple[np.ndarray, dict]:
    """The retarget stage of MIDI ``src`` as a demo song in ``work``: (its action, its report)."""
    wd = SongDir.of(work, "chords")
    write_demo_song(wd.root, src)
    ctx = StageContext(song=Song(id="chords", midi=str(wd.aligned_midi)), wd=wd, options=options)
    report = run_stage("retarget", ctx)
    ep, _ = tables.read_table(wd.episode)
    return ep["action"], report


def _four_chords(path: Path) -> Path:
    """A MIDI of four three-note chords, 0.3 s apart: presses enough for the lookahead to act."""
    pm = pretty_midi.PrettyMIDI()
    inst = pretty_midi.Instrument(0)
    for i, chord in enumerate(((60, 64, 67), (62, 65, 69), (64, 67, 71), (60, 65, 69))):
        for p in chord:
            inst.notes.append(pretty_midi.Note(80, p, 0.5 + 0.3 * i, 0.75 + 0.3 * i))
    pm.instruments.append(inst)
    pm.write(str(path))
    return path


def test_pruned_lookahead_rollouts_change_no_choice(tmp_path, monkeypatch):
    """Stopping a candidate's rollout once it cannot beat the best is exact: the pass applies the
    same actions as with every rollout played to its end."""
    from pandora_data.robot.expert import ClosedLoopExpert

    src = _four_chords(tmp_path / "chords.mid")

    options = {"retarget.correction_passes": 0, "retarget.held_plan": False}
    actions, report = _retarget(tmp_path / "pruned", src, options)
    first = report["passes"][0]
    monkeypatch.setattr(ClosedLoopExpert, "_reachable", lambda self, goals, steps, s, end: 10**9)
    full_actions, report = _retarget(tmp_path / "full", src, options)
    full = report["passes"][0]
    assert full["rollouts_pruned"] == 0 and first["rollouts_pruned"] > 0
    assert first["lookahead_corrections"] == full["lookahead_corrections"]
    np.testing.assert_array_equal(actions, full_actions)


def test_candidates_resumed_from_the_best_rollout_change_no_choice(tmp_path, monkeypatch):
    """Replaying a candidate only from the first step it changes (and not at all when it changes
    none) is exact: the pass applies the same actions as with every candidate rolled out from
    the decision step, for fewer physics steps."""
    from pandora_data.robot.expert import ClosedLoopExpert

    src = _four_chords(tmp_path / "chords.mid")

    options = {"retarget.correction_passes": 0, "retarget.held_plan": False}
    actions, report = _retarget(tmp_path / "resumed", src, options)
    resumed = report["passes"][0]
    monkeypatch.setattr(ClosedLoopExpert, "_first_change", lambda self, saved, k, end: k)
    whole_actions, report = _retarget(tmp_path / "whole", src, options)
    whole = report["passes"][0]
    assert resumed["candidate_rollouts"] == whole["candidate_rollouts"]
    assert resumed["rollout_steps"][1] < whole["rollout_steps"][1]
    assert resumed["lookahead_corrections"] == whole["lookahead_corrections"] > 0
    np.testing.assert_array_equal(actions, whole_actions)


def test_candidates_carried_from_the_decision_before_change_no_choice(tmp_path, monkeypatch):
    """A candidate that takes the steps a candidate of the decision before already played
    (where its corrections and the real step agree) is exact: the pass applies the same actions
    as with none carried over, for fewer physics steps."""
    from pandora_data.robot.expert import ClosedLoopExpert

    src = _four_chords(tmp_path / "chords.mid")

    options = {"retarget.correction_passes": 0, "retarget.held_plan": False}
    actions, report = _retarget(tmp_path / "carried", src, options)
    carried = report["passes"][0]
    monkeypatch.setattr(ClosedLoopExpert, "_carried", lambda self, k, end: [])
    fresh_actions, report = _retarget(tmp_path / "fresh", src, options)
    fresh = report["passes"][0]
    assert carried["candidates_carried"] > 0 and fresh["candidates_carried"] == 0
    assert carried["candidate_rollouts"] == fresh["candidate_rollouts"]
    assert carried["rollout_steps"][1] < fresh["rollout_steps"][1]
    assert carried["lookahead_corrections"] == fresh["lookahead_corrections"] > 0
    np.testing.assert_array_equal(actions, fresh_actions)


def test_a_pass_that_cannot_be_kept_stops_early_and_changes_no_result(tmp_path, monkeypatch):
    """The spliced plan's first pass stops once its onset F1 cannot come within the tie of the
    configured plan's (the held plan's, which the splice is judged on, is played to its end);
    the kept pass and its actions are those of a run with every pass played to its end."""
    import pandora_data.robot.env as env_mod

    src = tmp_path / "chords.mid"
    pm = pretty_midi.PrettyMIDI()
    inst = pretty_midi.Instrument(0)
    rng = np.random.default_rng(0)
    t = 0.5
    for _ in range(12):  # quick triads over a held bass: the held plan drops many onsets
        root, dur = int(rng.integers(48, 72)), float(rng.choice([0.15, 0.3, 0.45]))
        for p in (root, root + 4, root + 7):
            inst.notes.append(pretty_midi.Note(80, p, t, t + dur))
        inst.notes.append(pretty_midi.Note(80, int(rng.integers(36, 48)), t, t + 2 * dur))
        t += dur
    pm.instruments.append(inst)
    pm.write(str(src))

    options = {"retarget.correction_passes": 1}
    actions, report = _retarget(tmp_path / "stopping", src, options)
    stopped = [p for p in report["passes"] if "stopped_at" in p]
    assert [p["plan"] for p in report["passes"][:3]] == ["configured", "held", "spliced"]
    assert [p["plan"] for p in stopped] == ["spliced"]
    assert report["passes"][2]["splice_let_go"] > 0
    assert stopped[0]["stopped_at"] < report["frames"]
    monkeypatch.setattr(env_mod, "onset_f1_bound", lambda *args, **kwargs: 1.0)
    full_actions, full = _retarget(tmp_path / "full", src, options)
    assert not any("stopped_at" in p for p in full["passes"])
    assert full["passes"][1]["onset_f1"] < full["passes"][0]["onset_f1"] - 0.01
    assert (report["plan"], report["best_pass"]) == (full["plan"], full["best_pass"])
    np.testing.assert_array_equal(actions, full_actions)
