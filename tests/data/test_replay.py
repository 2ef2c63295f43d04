"""Physics replay in RoboPianist: a pressed key shows up in the key states and the metrics."""

from __future__ import annotations

import numpy as np
import pretty_midi

from pandora_data.piano import geometry, pitch_to_key
from pandora_data.robot.action import lead_compensate, qpos_to_action
from pandora_data.robot.env import replay
from pandora_data.robot.ik import HandsIK, robot_targets

_PITCH = 76


def _one_note(tmp_path):
    pm = pretty_midi.PrettyMIDI()
    inst = pretty_midi.Instrument(0)
    inst.notes.append(pretty_midi.Note(80, _PITCH, 1.0, 1.6))
    pm.instruments.append(inst)
    path = tmp_path / "one.mid"
    pm.write(str(path))
    return path


def _actions(n: int, press: bool) -> np.ndarray:
    g = geometry()
    key = pitch_to_key(_PITCH)
    tips = np.full((n, 10, 3), np.nan)
    tips[:, 1] = g.press_point(key) + np.array([0.0, 0.0, 0.02])  # right index hovers above
    kof = np.full((n, 10), -1)
    if press:
        kof[19:31, 1] = key  # press from one step before the onset (step 20) to its end
    res = HandsIK().solve_trajectory(robot_targets(tips, kof, press_depth_m=0.01))
    return lead_compensate(qpos_to_action(res.qpos), 0.05)


def test_replay_presses_the_key_and_scores_it(tmp_path):
    midi = _one_note(tmp_path)
    n = 33  # NoteTrajectory length of a note ending at 1.6 s
    rep = replay(_actions(n, press=True), midi)
    t = len(rep.key_states)
    assert rep.key_states.shape == (t, 88) and rep.goal.shape == (t, 89)
    assert rep.goal_window.shape == (t, 11, 89)
    assert rep.joints.shape == (t, 52) and rep.fingertips.shape == (t, 10, 3)
    key = pitch_to_key(_PITCH)
    assert rep.goal[:, key].sum() > 0
    assert rep.key_states[:, key].sum() >= 0.8 * rep.goal[:, key].sum()
    assert rep.metrics["onset_f1"] == 1.0
    assert rep.metrics["f1"] > 0.9
    # The index fingertip is over the key while pressing (piano frame).
    g = geometry()
    assert abs(rep.fingertips[25, 1, 1] - g.center[key, 1]) < g.half_size[key, 1]


def test_replay_of_hovering_hand_misses_and_pads(tmp_path):
    midi = _one_note(tmp_path)
    acts = _actions(10, press=False)  # shorter than the episode: padded with the last action
    rep = replay(acts, midi)
    assert len(rep.key_states) > 10
    assert not rep.key_states.any()
    assert rep.metrics["onset_f1"] == 0.0 and rep.metrics["recall"] < 1.0
