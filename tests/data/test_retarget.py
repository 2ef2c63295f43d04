"""The retarget stage end to end on a synthetic scale (trajectory.parquet + aligned.mid)."""

from __future__ import annotations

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
        assert set(report[key]) >= {"precision", "recall", "f1", "onset_f1"}
    assert set(report["ik_error_mm"]) == {"median", "p95"}
    assert report["ik_error_mm"]["median"] < 2.0
    assert report["correction_passes"] <= 1
    assert report["presses_dropped"] >= 0
    # Pressing at depth on the key beats the raw surface-touching nominal, and plays the scale.
    assert report["replay"]["onset_f1"] >= 0.8
    assert report["replay"]["onset_f1"] >= report["nominal_replay"]["onset_f1"]
    assert not np.array_equal(ep["action"], ep["action.nominal"])
    extra, _ = tables.read_table(song_dir.root / "retarget_extra.parquet")
    assert extra["targets"].shape == (n, 10, 3)
    # The recorded action is the closed-loop expert's applied command: open loop it replays the
    # same performance.
    from pandora_data.robot.env import replay

    again = replay(ep["action"], song_dir.aligned_midi)
    assert np.array_equal(again.key_states, extra["key_states"])
    assert again.metrics["onset_f1"] == pytest.approx(report["replay"]["onset_f1"], abs=1e-4)
    # A second run with the same inputs is skipped by hash.
    assert run_stage("retarget", ctx)["skipped"] is True


def test_bad_trajectory_is_one_clear_error(song_dir):
    cols, meta = tables.read_table(song_dir.trajectory)
    del cols["key_of_finger"]
    tables.write_table(song_dir.trajectory, cols, meta)
    ctx = StageContext(song=Song(id="scale", midi="x"), wd=song_dir)
    with pytest.raises(PandoraError, match="key_of_finger"):
        run_stage("retarget", ctx)


def test_release_for_jumps_frees_the_hand_before_a_leap():
    from pandora_data.piano import pitch_to_key
    from pandora_data.stages.retarget import release_for_jumps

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


def test_plan_forearm_asks_less_of_the_servo_and_arrives():
    """A step in the IK forearm path becomes one the servo can follow with a smaller lead."""
    from pandora_data.robot.action import actuator_lags
    from pandora_data.stages.retarget import _FOREARM_ACTIONS, plan_forearm

    t, nq = 40, 52
    q = np.zeros((t, nq))
    q[20:, 26] = 0.15  # left forearm_tx jumps 15 cm at step 20, where a press starts
    led = np.full((t, 10), -1)
    led[20:26, 6] = 30
    tau1, tau2 = actuator_lags()
    lags = (tau1[_FOREARM_ACTIONS].reshape(2, 2), tau2[_FOREARM_ACTIONS].reshape(2, 2))
    plan = plan_forearm(q, led, [np.array([0, 1]), np.array([26, 27])], lags, 0.05,
                        effort=1e-2)
    x = plan[:, 26]
    assert np.isnan(plan[:, 2]).all()  # only forearm coordinates are planned
    assert abs(x[21] - 0.15) < 0.01  # there a step after the onset

    def lead(path):
        v = np.gradient(path, 0.05)
        return np.abs(lags[0][1, 0] * v + lags[1][1, 0] * np.gradient(v, 0.05)).max()

    assert lead(x) < 0.75 * lead(q[:, 26])
    assert x[18] > 0.005  # it starts moving before the onset


def test_preposition_forearm_heads_for_the_next_press():
    from pandora_data.stages.retarget import preposition_forearm

    t_len, nq = 8, 6
    q_ik = np.arange(t_len * nq, dtype=float).reshape(t_len, nq)
    led = np.full((t_len, 10), -1)
    led[5:7, 1] = 40  # the right hand presses at steps 5-6; the left hand never does
    adr = [np.array([0, 1]), np.array([2, 3])]
    out = preposition_forearm(q_ik, led, adr, lead=3)
    for t in range(5):  # free right hand: forearm from min(t + 3, 5)
        assert np.array_equal(out[t, :2], q_ik[min(t + 3, 5), :2])
    assert np.isnan(out[5:7, :2]).all()  # pressing steps keep the IK's own forearm
    assert np.array_equal(out[7, :2], q_ik[7, :2])  # past the last press: the last step
    for t in range(t_len):  # the left hand is free throughout
        assert np.array_equal(out[t, 2:4], q_ik[min(t + 3, t_len - 1), 2:4])
    assert np.isnan(out[:, 4:]).all()  # only forearm coordinates are set
