"""RoboPianist's ``PianoWithShadowHands`` task for one MIDI file, and physics replay of actions.

:func:`make_env` builds the dm_control composer environment exactly as RoboPianist's suite does
for a song (no silence trimming, so episode time is MIDI time; gravity compensation on, as in
RoboPianist's training setup). :func:`replay` steps it through a (T, 45) action sequence and
records what the physics did: key activations, sustain, goals, joint and fingertip positions, and
the metrics of :mod:`pandora_data.metrics`.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pandora_data.errors import StageError
from pandora_data.metrics import (
    coverage,
    onset_errors,
    onset_f1,
    onset_f1_bound,
    robopianist_prf,
)
from pandora_data.schema import CONTROL_TIMESTEP_S as _CONTROL_TIMESTEP_S
from pandora_data.schema import DATA_FEATURES, GOAL_DIM
from pandora_data.schema import N_STEPS_LOOKAHEAD as _N_STEPS_LOOKAHEAD

_STOP_CHECK_STEPS = 10  # a replay with stop_below checks its onset F1 bound this often (steps)
# The precision the shards store actions in (``action``, ``action.nominal``).
_STORED_ACTION_DTYPE = np.dtype(DATA_FEATURES["action"].dtype)


def as_stored(action: np.ndarray) -> np.ndarray:
    """``action`` rounded to the precision the shards store it in, as float64.

    Every action the physics is given goes through this first, so that an episode's stored
    actions, replayed, are exactly the commands it was played with. The physics is chaotic:
    rounding a closed-loop expert's commands to float32 only when writing them changed chorale
    bwv269's replay from 27 wrong onsets to 75.
    """
    return np.asarray(action, dtype=np.float64).astype(_STORED_ACTION_DTYPE).astype(np.float64)


def make_env(
    midi_path: Path | str,
    control_timestep: float = _CONTROL_TIMESTEP_S,
    n_steps_lookahead: int = _N_STEPS_LOOKAHEAD,
    gravity_compensation: bool = True,
    **task_kwargs,
):
    """RoboPianist's piano_with_shadow_hands task for ``midi_path`` as a composer Environment.

    Args:
        midi_path: the MIDI file (episode time = MIDI time; no silence is trimmed).
        control_timestep: seconds per action (RoboPianist's 0.05 s = 20 Hz).
        n_steps_lookahead: goal observation holds the current step plus this many ahead.
        gravity_compensation: compensate the hands' gravity (RoboPianist's default setup).
        **task_kwargs: passed on to ``PianoWithShadowHands`` (e.g. disable_colorization).

    Returns:
        a ``dm_control.composer.Environment``.
    """
    from dm_control import composer
    from robopianist.music import midi_file
    from robopianist.suite.tasks import piano_with_shadow_hands

    try:
        midi = midi_file.MidiFile.from_file(str(midi_path))
    except Exception as e:  # noqa: BLE001 - note_seq raises many types for bad files
        raise StageError(f"cannot read MIDI {midi_path}: {e}; check the file") from e
    task = piano_with_shadow_hands.PianoWithShadowHands(
        midi=midi,
        n_steps_lookahead=n_steps_lookahead,
        trim_silence=False,
        gravity_compensation=gravity_compensation,
        control_timestep=control_timestep,
        **task_kwargs,
    )
    return composer.Environment(task=task, strip_singleton_obs_buffer_dim=True)


@dataclass
class ReplayResult:
    """What the physics did over one replay (T = steps actually simulated).

    Per step k the arrays hold the outcome *after* action k, except ``goal`` / ``goal_window`` /
    ``joints_before`` / ``piano_before``, which are what the agent observed when choosing action k.

    Attributes:
        key_states: (T, 88) bool key activation.
        sustain: (T,) bool sustain activation.
        goal: (T, 89) the step's goal (88 keys + sustain).
        goal_window: (T, 11, 89) goal observation incl. lookahead.
        joints: (T, 52) hand joint positions (right 26, left 26; robopianist joints_pos order).
        joints_before: (T, 52) joint positions observed before action k.
        piano_before: (T, 89) key activation + sustain observed before action k.
        fingertips: (T, 10, 3) fingertip site positions, piano frame (m).
        metrics: precision, recall, f1 (RoboPianist's), onset_f1 (+ onset counts).
        steps_per_s: simulated control steps per wall-clock second.
        actions: (T, 45) the actions actually applied (after clipping / the controller).
        stopped_at: the steps played where ``stop_below`` cut the replay short, else None.
    """

    key_states: np.ndarray
    sustain: np.ndarray
    goal: np.ndarray
    goal_window: np.ndarray
    joints: np.ndarray
    joints_before: np.ndarray
    piano_before: np.ndarray
    fingertips: np.ndarray
    metrics: dict = field(default_factory=dict)
    steps_per_s: float = 0.0
    actions: np.ndarray | None = None
    stopped_at: int | None = None


def _joints(env, physics) -> np.ndarray:
    task = env.task
    return np.concatenate([physics.bind(task.right_hand.joints).qpos,
                           physics.bind(task.left_hand.joints).qpos])


def replay(actions: np.ndarray, midi_path: Path | str, env=None,
           control_timestep: float = _CONTROL_TIMESTEP_S, controller=None,
           stop_below: float | None = None) -> ReplayResult:
    """Plays ``actions`` in RoboPianist's physics and records the outcome.

    Args:
        actions: (T, 45) RoboPianist actions. The episode has as many steps as the MIDI's note
            trajectory; a shorter sequence is padded with its last action, a longer one cut.
        midi_path: the MIDI the task plays (episode time).
        env: an environment from :func:`make_env` to reuse (it is reset), or None.
        control_timestep: seconds per step when building a new env.
        controller: optional closed-loop corrector with ``act(k, action, env) -> action``
            (called before step k with the planned action; returns the one to apply) and
            ``observe(k, env)`` (called after step k). None replays ``actions`` open loop.
        stop_below: stop as soon as the episode's note-onset F1 can no longer reach this
            (:func:`~pandora_data.metrics.onset_f1_bound`, checked every ``_STOP_CHECK_STEPS``):
            the result then holds the steps played, with ``stopped_at`` set.
    """
    env = env or make_env(midi_path, control_timestep=control_timestep)
    task = env.task
    actions = np.asarray(actions, dtype=np.float64)
    n = len(task._notes)
    if len(actions) == 0:
        raise StageError(f"replay of {midi_path}: no actions to replay")
    if len(actions) < n:
        actions = np.concatenate([actions, np.repeat(actions[-1:], n - len(actions), axis=0)])
    spec = env.action_spec()
    actions = as_stored(np.clip(actions[:n], spec.minimum, spec.maximum))
    ts = env.reset()
    physics = env.physics
    sites_r, sites_l = task.right_hand.fingertip_sites, task.left_hand.fingertip_sites
    keys, sus, goal, window, joints, before, piano_b, tips, applied = ([] for _ in range(9))
    n_goal = stopped_at = None
    if stop_below is not None:
        full = np.zeros((n, GOAL_DIM), dtype=np.float32)
        for t, notes in enumerate(task._notes):
            full[t, [note.key for note in notes]] = 1.0
        n_goal = onset_errors(full, full)[2]
    t0 = time.perf_counter()
    for k, a in enumerate(actions):
        if controller is not None:
            a = as_stored(np.clip(controller.act(k, a, env), spec.minimum, spec.maximum))
        applied.append(a)
        obs = ts.observation
        g = np.asarray(obs["goal"]).reshape(-1, GOAL_DIM)
        window.append(g)
        goal.append(g[0])
        before.append(_joints(env, physics))
        piano_b.append(np.concatenate([task.piano.activation, task.piano.sustain_activation]))
        ts = env.step(a)
        keys.append(task.piano.activation.copy())
        sus.append(bool(task.piano.sustain_activation[0]))
        joints.append(_joints(env, physics))
        tips.append(np.concatenate([physics.bind(sites_r).xpos, physics.bind(sites_l).xpos]))
        if controller is not None:
            controller.observe(k, env)
        if ts.last():
            break
        if n_goal is not None and (k + 1) % _STOP_CHECK_STEPS == 0:
            if onset_f1_bound(np.array(keys), np.array(goal), n_goal) < stop_below:
                stopped_at = k + 1
                break
    dt = time.perf_counter() - t0
    res = ReplayResult(
        key_states=np.array(keys, dtype=bool),
        sustain=np.array(sus, dtype=bool),
        goal=np.array(goal, dtype=np.float32),
        goal_window=np.array(window, dtype=np.float32),
        joints=np.array(joints, dtype=np.float32),
        joints_before=np.array(before, dtype=np.float32),
        piano_before=np.array(piano_b, dtype=np.float32),
        fingertips=np.array(tips, dtype=np.float32),
        steps_per_s=len(keys) / dt if dt > 0 else 0.0,
        actions=np.array(applied, dtype=np.float32),
        stopped_at=stopped_at,
    )
    res.metrics = episode_metrics(res.key_states, res.goal)
    return res


def episode_metrics(key_states: np.ndarray, goal: np.ndarray) -> dict:
    """RoboPianist precision/recall/F1, note-onset F1 and key-down coverage of one episode."""
    prf = robopianist_prf(key_states, goal)
    onset = onset_f1(key_states, goal)
    return {**prf, "onset_f1": onset["f1"], "onset_precision": onset["precision"],
            "onset_recall": onset["recall"], "onsets": onset["n_goal"],
            "onsets_hit": onset["tp"], "onsets_missed": onset["fn"],
            "onsets_wrong": onset["fp"], "coverage": coverage(key_states, goal)}
