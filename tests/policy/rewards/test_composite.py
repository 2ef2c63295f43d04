"""The composite reward over a synthetic two-hand rollout."""

from __future__ import annotations

import json

import numpy as np
import pytest

from pandora_data.piano import geometry
from pandora_policy.rewards.composite import (
    RewardWeights,
    Rollout,
    hand_modulation,
    score_chunks,
    score_rollout,
    smoothstep,
)
from pandora_policy.rewards.oracle import LocalCritic, Oracle, OracleScore

DT = 0.05
STEPS = 48
RIGHT_KEYS = (60, 62, 64, 65)
LEFT_KEYS = (20, 24)


def _rollout(perfect: bool = True, drop_left: bool = False) -> Rollout:
    goal = np.zeros((STEPS, 89), dtype=np.float32)
    for i, t in enumerate(range(0, STEPS - 4, 4)):
        goal[t : t + 3, RIGHT_KEYS[i % 4]] = 1
        if i % 2 == 0:
            goal[t : t + 7, LEFT_KEYS[(i // 2) % 2]] = 1
    y = geometry().center[:, 1]
    human = np.zeros((STEPS, 10, 3))
    human[:, 0:5, 1] = y[[60, 62, 64, 65, 67]]
    human[:, 5:10, 1] = y[[24, 22, 20, 19, 17]]
    human[:, :, 2] = 0.03
    keys = goal[:, :88] > 0.5
    robot = human.copy()
    if not perfect:
        keys = keys.copy()
        keys[STEPS // 2 :, 60:70] = False  # right hand stops half-way
        robot[:, 0:5, 2] += 0.02
    if drop_left:
        keys = keys.copy()
        keys[:, :39] = False
    return Rollout(keys, np.zeros(STEPS), goal, robot, human, DT, "demo", "a gentle waltz")


def test_report_has_every_term_per_hand():
    rep = score_rollout(_rollout(), weights=RewardWeights(synth="numpy"))
    json.dumps(rep)  # serialisable
    assert rep["oracle"] == "local" and rep["llm"]["oracle"] == "local"
    assert rep["synth"] == "numpy"
    for term in ("task", "audio", "style"):
        assert set(rep[term]) == {"both", "left", "right"}
    for h in ("left", "right"):
        assert set(rep["audio"][h]) >= {"cosine", "neg_sq_dist", "synth"}
        assert set(rep["style"][h]) == {"squared", "tolerance"}
        assert set(rep["llm"][h]) >= {"s_coh", "s_sty", "s_llm", "eta", "r_llm", "rationale",
                                      "summary"}
    for k in ("S_coh_L", "S_sty_L", "eta_L", "R_LLM_L", "S_coh_R", "S_sty_R", "eta_R", "R_LLM_R"):
        assert 0.0 <= rep["llm"][k] <= 1.0
    # A perfect performance: every bounded term at its maximum.
    assert rep["task"]["both"]["reward"] == pytest.approx(1.0)
    assert rep["audio"]["both"]["cosine"] == pytest.approx(1.0)
    assert rep["style"]["both"]["squared"] == 0.0
    assert rep["llm"]["R_LLM_L"] == pytest.approx(1.0) and rep["llm"]["R_LLM_R"] == pytest.approx(1.0)
    w = RewardWeights()
    assert rep["R"] == pytest.approx(w.alpha + w.beta + w.gamma + 2 * w.delta)


def test_composite_formula_and_degradation():
    w = RewardWeights(alpha=1.0, beta=2.0, gamma=3.0, delta=4.0, synth="numpy")
    good = score_rollout(_rollout(), weights=w)
    bad = score_rollout(_rollout(perfect=False), weights=w)
    expected = (bad["task"]["both"]["reward"] + 2.0 * bad["audio"]["both"]["cosine"]
                + 3.0 * bad["style"]["both"]["tolerance"]
                + 4.0 * (bad["llm"]["R_LLM_L"] + bad["llm"]["R_LLM_R"]))
    assert bad["R"] == pytest.approx(expected)
    assert bad["R"] < good["R"]
    # The right hand failed, the left did not.
    assert bad["R_hand"]["right"] < bad["R_hand"]["left"]
    assert bad["task"]["left"]["reward"] == pytest.approx(1.0)
    assert bad["llm"]["right"]["s_coh"] < bad["llm"]["left"]["s_coh"]
    assert bad["style"]["right"]["squared"] < 0.0 == bad["style"]["left"]["squared"]


def test_oracle_none_and_custom_oracle():
    rep = score_rollout(_rollout(), oracle="none", weights=RewardWeights(synth="numpy"))
    assert rep["oracle"] == "none" and rep["llm"]["R_LLM_L"] == 0.0

    class Half(Oracle):
        name = "half"

        def score(self, summary):
            return OracleScore(0.5, 0.5, "meh")

    rep = score_rollout(_rollout(), oracle=Half(), weights=RewardWeights(synth="numpy"))
    assert rep["oracle"] == "half"
    assert rep["llm"]["eta_L"] == pytest.approx(0.5) and rep["llm"]["R_LLM_R"] == pytest.approx(
        0.25)


def test_hand_modulation_design():
    assert smoothstep(0.0) == 0.0 and smoothstep(1.0) == 1.0 and smoothstep(0.5) == 0.5
    # Left weighted to coherence, right to style.
    assert hand_modulation("left", 1.0, 0.0) > hand_modulation("left", 0.0, 1.0)
    assert hand_modulation("right", 0.0, 1.0) > hand_modulation("right", 1.0, 0.0)


def test_score_chunks():
    w = RewardWeights(synth="numpy")
    good = score_chunks(_rollout(), 8, LocalCritic(), w)
    bad = score_chunks(_rollout(perfect=False), 8, LocalCritic(), w)
    assert good.shape == (STEPS // 8,) and bad.shape == good.shape
    np.testing.assert_allclose(good, good[0])  # a perfect rollout: all chunks equal
    half = STEPS // 16
    assert np.all(bad[half:] < good[half:])  # the failing second half scores lower
    assert bad[half:].mean() < bad[:half].mean()
    odd = score_chunks(_rollout(), 5, "none", w, audio=False)
    assert odd.shape == (int(np.ceil(STEPS / 5)),)
    with pytest.raises(ValueError):
        score_chunks(_rollout(), 0)


def test_bad_shapes_are_clear():
    r = _rollout()
    r.fingertips_robot = r.fingertips_robot[:, :5]
    with pytest.raises(ValueError, match="fingertips_robot"):
        score_rollout(r, oracle="none")
