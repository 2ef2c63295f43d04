"""The composite reward R = a R_task + b R_audio + g R_style + d (R_LLM^L + R_LLM^R), per song and hand.

Terms (see each module): R_task (:mod:`.task`), R_audio (:mod:`.audio`, the per-window cosine form
enters R; the negative squared distance is reported too), R_style (:mod:`.style`, the bounded
tolerance form enters R by default; the squared form is reported), and the per-hand oracle term.

Oracle term. The oracle returns S_coh, S_sty in [0, 1] per hand. Then

    S_LLM^h = (S_coh^h + S_sty^h) / 2                      (the hand's overall judgment)
    eta_L   = smoothstep(0.7 S_coh^L + 0.3 S_sty^L)         (left: accompaniment, coherence first)
    eta_R   = smoothstep(0.3 S_coh^R + 0.7 S_sty^R)         (right: melody, style first)
    R_LLM^h = S_LLM^h * eta_h                               (in [0, 1])

with smoothstep(x) = x^2 (3 - 2x): 0 -> 0, 1 -> 1, flat at both ends, steepest at 0.5, so a hand
the oracle finds mediocre is discounted more than linearly and a good one is not saturated early.

Hands: right = keys attributed to fingers 0-4, left = 5-9 (see :func:`.task.key_hands`: the
rollout's optional ``hand_of_key``, else the nearest human fingertip for goal keys and the nearest
robot fingertip for other pressed keys, else the middle-C split).

The oracle argument: ``None`` uses the default offline :class:`~.oracle.LocalCritic`; the string
``"none"`` switches the LLM term off (the "no LLM" ablation; its terms are reported as 0); an
:class:`~.oracle.Oracle` instance or "local" / "http" pick one explicitly.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np

from pandora_data.piano import NUM_KEYS
from pandora_policy.rewards.audio import audio_reward
from pandora_policy.rewards.oracle import Oracle, OracleScore, make_oracle
from pandora_policy.rewards.style import STYLE_SIGMA_M, style_reward_by_hand
from pandora_policy.rewards.summary import summarize_hand
from pandora_policy.rewards.task import HANDS, TaskWeights, key_hands, task_reward_by_hand

_ETA_COH_WEIGHT = {"left": 0.7, "right": 0.3}  # share of S_coh in eta_h; S_sty has the rest.
_HAND_KEYS = ("left", "right")
_SUFFIX = {"left": "L", "right": "R"}


@dataclass
class Rollout:
    """One closed-loop performance of a song, per control step.

    Attributes:
        key_states: (T, 88) bool simulated key states.
        sustain: (T,) simulated sustain pedal state (0/1).
        goal: (T, 89) the goal for the current step (88 keys + sustain).
        fingertips_robot: (T, 10, 3) robot fingertip positions, piano frame (m).
        fingertips_human: (T, 10, 3) human fingertip targets, piano frame (m); NaN = untracked.
        dt: control step (s).
        song_id: song id.
        style_hints: free text about the piece's style, passed to the oracle.
        hand_of_key: optional (T, 88) int, the hand that should play each goal key (0 right,
            1 left, -1 unknown), e.g. from notes.parquet's ``hand``; derived when absent.
    """

    key_states: np.ndarray
    sustain: np.ndarray
    goal: np.ndarray
    fingertips_robot: np.ndarray
    fingertips_human: np.ndarray
    dt: float
    song_id: str
    style_hints: str = ""
    hand_of_key: np.ndarray | None = None

    @property
    def steps(self) -> int:
        return int(np.asarray(self.key_states).shape[0])


@dataclass(frozen=True)
class RewardWeights:
    """Weights and settings of the composite reward.

    Attributes:
        alpha, beta, gamma, delta: weights of R_task, R_audio, R_style, R_LLM^L + R_LLM^R.
        task: w_press / w_fp of R_task.
        style_sigma: tolerance length scale of R_style (m).
        style_form: "tolerance" (bounded, default) or "squared" enters R.
        audio_metric: "cosine" (default) or "neg_sq_dist" enters R.
        audio_window_s: audio window length (s).
        synth: "auto", "fluidsynth" or "numpy".
    """

    alpha: float = 1.0
    beta: float = 0.5
    gamma: float = 0.5
    delta: float = 0.25
    task: TaskWeights = field(default_factory=TaskWeights)
    style_sigma: float = STYLE_SIGMA_M
    style_form: str = "tolerance"
    audio_metric: str = "cosine"
    audio_window_s: float = 0.5
    synth: str = "auto"


def smoothstep(x: float) -> float:
    """x^2 (3 - 2x) on [0, 1] (clipped)."""
    x = min(1.0, max(0.0, float(x)))
    return x * x * (3.0 - 2.0 * x)


def hand_modulation(hand: str, s_coh: float, s_sty: float) -> float:
    """eta_h: left weighted to coherence (0.7), right to style (0.7), then smoothstep."""
    w = _ETA_COH_WEIGHT[hand]
    return smoothstep(w * s_coh + (1.0 - w) * s_sty)


def llm_reward(hand: str, score: OracleScore) -> dict:
    """S_LLM, eta and R_LLM of one hand from the oracle's scores."""
    s_llm = 0.5 * (score.s_coh + score.s_sty)
    eta = hand_modulation(hand, score.s_coh, score.s_sty)
    return {
        "s_coh": score.s_coh, "s_sty": score.s_sty, "s_llm": s_llm, "eta": eta,
        "r_llm": s_llm * eta, "rationale": score.rationale,
    }


def _resolve_oracle(oracle: Oracle | str | None) -> Oracle | None:
    if oracle is None:
        return make_oracle("local")
    if isinstance(oracle, str):
        return make_oracle(oracle)
    return oracle


def _hand_rolls(r: Rollout) -> tuple[dict, np.ndarray, np.ndarray]:
    """(target, played) key rolls per hand ("both", "left", "right"), goal and press hands."""
    goal = np.asarray(r.goal)[:, :NUM_KEYS] > 0.5
    pressed = np.asarray(r.key_states)[:, :NUM_KEYS] > 0.5
    goal_hand, press_hand = key_hands(goal, r.fingertips_robot, r.fingertips_human, r.hand_of_key)
    out = {"both": (goal, pressed)}
    for name, code in HANDS.items():
        out[name] = (goal & (goal_hand == code), pressed & (press_hand == code))
    return out, goal_hand, press_hand


def _check(r: Rollout) -> None:
    t = r.steps
    shapes = {
        "key_states": (np.asarray(r.key_states).shape, (t, NUM_KEYS)),
        "goal": (np.asarray(r.goal).shape[:1], (t,)),
        "sustain": (np.asarray(r.sustain).shape, (t,)),
        "fingertips_robot": (np.asarray(r.fingertips_robot).shape, (t, 10, 3)),
        "fingertips_human": (np.asarray(r.fingertips_human).shape, (t, 10, 3)),
    }
    for name, (got, want) in shapes.items():
        if tuple(got) != want:
            raise ValueError(f"Rollout.{name} has shape {tuple(got)}, expected {want}")


def _llm_terms(r: Rollout, rolls: dict, oracle: Oracle | None) -> dict:
    if oracle is None:
        zero = {"s_coh": 0.0, "s_sty": 0.0, "s_llm": 0.0, "eta": 0.0, "r_llm": 0.0,
                "rationale": "oracle off"}
        hands = {h: dict(zero) for h in _HAND_KEYS}
        name = "none"
    else:
        summaries = [
            summarize_hand(h, *rolls[h], r.dt, r.song_id, r.style_hints, r.fingertips_robot,
                           r.fingertips_human)
            for h in _HAND_KEYS
        ]
        scores = oracle.score_many(summaries)
        hands = {}
        for h, summ, sc in zip(_HAND_KEYS, summaries, scores, strict=True):
            hands[h] = {**llm_reward(h, sc), "summary": summ.to_dict()}
        name = oracle.name
    out = {"oracle": name, **hands}
    for h in _HAND_KEYS:
        sfx = _SUFFIX[h]
        out[f"S_coh_{sfx}"] = hands[h]["s_coh"]
        out[f"S_sty_{sfx}"] = hands[h]["s_sty"]
        out[f"eta_{sfx}"] = hands[h]["eta"]
        out[f"R_LLM_{sfx}"] = hands[h]["r_llm"]
    return out


def _style_value(d: dict, form: str) -> float:
    if form not in ("tolerance", "squared"):
        raise ValueError(f"style_form must be 'tolerance' or 'squared', not {form!r}")
    return d[form]


def _audio_value(d: dict, metric: str) -> float:
    if metric not in ("cosine", "neg_sq_dist"):
        raise ValueError(f"audio_metric must be 'cosine' or 'neg_sq_dist', not {metric!r}")
    return d[metric]


def score_rollout(
    rollout: Rollout, oracle: Oracle | str | None = None, weights: RewardWeights | None = None
) -> dict:
    """Every reward term of one rollout, per hand, and the composite R.

    Args:
        rollout: the performance.
        oracle: ``None`` = the offline local critic (default); "none" = no LLM term; an
            :class:`Oracle` or "local" / "http".
        weights: composite weights and settings.

    Returns:
        JSON-serialisable dict: ``song``, ``steps``, ``duration_s``, ``oracle``, ``synth``,
        ``weights``, ``task`` / ``audio`` / ``style`` (each with ``both``, ``left``, ``right``),
        ``llm`` (``oracle``, ``left`` / ``right`` with s_coh, s_sty, s_llm, eta, r_llm,
        rationale, summary; flat ``S_coh_L``, ``S_sty_L``, ``eta_L``, ``R_LLM_L`` and the
        ``_R`` ones), ``R`` (composite) and ``R_hand`` (``left`` / ``right``: the same
        combination of that hand's terms with its own R_LLM).
    """
    w = weights or RewardWeights()
    _check(rollout)
    orc = _resolve_oracle(oracle)
    rolls, goal_hand, press_hand = _hand_rolls(rollout)
    goal = np.asarray(rollout.goal)
    sustain_goal = goal[:, NUM_KEYS] if goal.shape[1] > NUM_KEYS else None
    task = {k: v.to_dict() for k, v in task_reward_by_hand(
        rollout.key_states, rollout.goal, goal_hand, press_hand, w.task).items()}
    audio, synth = {}, None
    for h, (tgt, played) in rolls.items():
        sc = audio_reward(tgt, played, rollout.dt, sustain_goal, rollout.sustain,
                          w.audio_window_s, synth or w.synth)
        synth = sc.synth
        audio[h] = sc.to_dict()
    style = {k: v.to_dict() for k, v in style_reward_by_hand(
        rollout.fingertips_robot, rollout.fingertips_human, w.style_sigma).items()}
    llm = _llm_terms(rollout, rolls, orc)

    def combine(h: str, r_llm: float) -> float:
        return float(
            w.alpha * task[h]["reward"] + w.beta * _audio_value(audio[h], w.audio_metric)
            + w.gamma * _style_value(style[h], w.style_form) + w.delta * r_llm
        )

    r_llm_sum = llm["R_LLM_L"] + llm["R_LLM_R"]
    return {
        "song": rollout.song_id,
        "steps": rollout.steps,
        "duration_s": rollout.steps * rollout.dt,
        "oracle": llm["oracle"],
        "synth": synth,
        "weights": asdict(w),
        "task": task,
        "audio": audio,
        "style": style,
        "llm": llm,
        "R": combine("both", r_llm_sum),
        "R_hand": {h: combine(h, llm[h]["r_llm"]) for h in _HAND_KEYS},
    }


def score_chunks(
    rollout: Rollout,
    chunk_len: int,
    oracle: Oracle | str | None = None,
    weights: RewardWeights | None = None,
    audio: bool = True,
) -> np.ndarray:
    """Composite reward per chunk of ``chunk_len`` steps, for reward-weighted fine-tuning.

    Chunk c covers steps [c L, (c + 1) L) (the last may be shorter). Task and style are the
    chunk's step means; audio is the cosine (or the configured metric) of the audio window that
    coincides with the chunk (window = L dt); the oracle term judges the whole performance and is
    added to every chunk (it still separates rollouts from each other).

    Args:
        rollout: the performance.
        chunk_len: steps per chunk (e.g. the policy's executed action horizon).
        oracle: as in :func:`score_rollout`.
        weights: composite weights.
        audio: False skips the audio term (faster; beta is then ignored).

    Returns:
        (n_chunks,) float64 rewards, n_chunks = ceil(T / chunk_len).
    """
    if chunk_len < 1:
        raise ValueError("chunk_len must be >= 1")
    w = weights or RewardWeights()
    _check(rollout)
    orc = _resolve_oracle(oracle)
    t_steps = rollout.steps
    n_chunks = int(np.ceil(t_steps / chunk_len))
    rolls, goal_hand, press_hand = _hand_rolls(rollout)
    task = task_reward_by_hand(rollout.key_states, rollout.goal, goal_hand, press_hand, w.task)
    style = style_reward_by_hand(rollout.fingertips_robot, rollout.fingertips_human,
                                 w.style_sigma)["both"]
    style_steps = style.tolerance_steps if w.style_form == "tolerance" else style.squared_steps
    out = np.zeros(n_chunks)
    for c in range(n_chunks):
        sl = slice(c * chunk_len, min(t_steps, (c + 1) * chunk_len))
        st = style_steps[sl]
        st_mean = float(np.nanmean(st)) if np.isfinite(st).any() else 0.0
        out[c] = w.alpha * float(task["both"].per_step[sl].mean()) + w.gamma * st_mean
    if audio:
        goal = np.asarray(rollout.goal)
        sustain_goal = goal[:, NUM_KEYS] if goal.shape[1] > NUM_KEYS else None
        sc = audio_reward(*rolls["both"], rollout.dt, sustain_goal, rollout.sustain,
                          chunk_len * rollout.dt, w.synth)
        per_window = sc.cosine_windows if w.audio_metric == "cosine" else sc.neg_sq_dist_windows
        aw = np.zeros(n_chunks)
        m = min(n_chunks, len(per_window))
        aw[:m] = per_window[:m]
        out += w.beta * aw
    if orc is not None:
        llm = _llm_terms(rollout, rolls, orc)
        out += w.delta * (llm["R_LLM_L"] + llm["R_LLM_R"])
    return out
