"""Synthetic shard stores for the policy tests (written with the real shard writer).

``synthetic_episode`` builds schema-complete columns whose residual (``action - action.nominal``)
is a deterministic function of the current goal, so a policy conditioned on the goal can learn it.
``physics_episode`` builds a real episode for a short MIDI by replaying a nominal in RoboPianist.
"""

from __future__ import annotations

import base64
from pathlib import Path

import numpy as np

from pandora_data.schema import (
    ACTION_DIM,
    GOAL_DIM,
    N_STEPS_LOOKAHEAD,
    NUM_KEYS,
    EpisodeMeta,
    empty_episode,
)
from pandora_data.shards import write_dataset

_RESIDUAL_GAIN = 0.05


def _residual_map(seed: int = 123) -> np.ndarray:
    return np.random.default_rng(seed).normal(size=(NUM_KEYS, ACTION_DIM)).astype(np.float32)


def synthetic_episode(n: int, seed: int) -> dict[str, np.ndarray]:
    """Columns of one synthetic episode of ``n`` steps."""
    rng = np.random.default_rng(seed)
    ep = empty_episode(n)
    roll = np.zeros((n + N_STEPS_LOOKAHEAD + 1, GOAL_DIM), dtype=np.float32)
    for _ in range(max(1, n // 4)):
        k, s = rng.integers(30, 50), rng.integers(0, n)
        roll[s : s + rng.integers(2, 6), k] = 1.0
    for t in range(n):
        ep["observation.goal"][t] = roll[t : t + N_STEPS_LOOKAHEAD + 1]
    ep["observation.piano_state"][:] = roll[:n]
    ep["observation.state"][:] = np.cumsum(rng.normal(0, 0.01, (n, 52)), axis=0)
    ep["observation.fingertips"][:] = rng.normal(0, 0.05, (n, 10, 3))
    nominal = np.cumsum(rng.normal(0, 0.01, (n, ACTION_DIM)), axis=0).astype(np.float32)
    ep["action.nominal"][:] = nominal
    ep["action"][:] = nominal + _RESIDUAL_GAIN * np.tanh(roll[:n, :NUM_KEYS] @ _residual_map())
    return ep


def write_synthetic_shards(root: Path, n_episodes: int = 3, n_frames: int = 40) -> Path:
    """A shard store of ``n_episodes`` synthetic songs; returns its root."""
    episodes = (
        (synthetic_episode(n_frames + 3 * i, seed=i), EpisodeMeta(song_id=f"song-{i}"))
        for i in range(n_episodes)
    )
    write_dataset(episodes, root)
    return root


def two_second_midi(path: Path) -> Path:
    """A 2-second MIDI: a short C-major run in the middle of the keyboard."""
    import pretty_midi

    pm = pretty_midi.PrettyMIDI()
    inst = pretty_midi.Instrument(program=0)
    for i, pitch in enumerate((60, 62, 64, 65, 67)):
        inst.notes.append(pretty_midi.Note(80, pitch, 0.1 + 0.38 * i, 0.4 + 0.38 * i))
    inst.notes[-1].end = 2.0
    pm.instruments.append(inst)
    pm.write(str(path))
    return path


def physics_episode(midi: Path, seed: int = 0) -> dict[str, np.ndarray]:
    """A real episode: a constant mid-range nominal replayed in RoboPianist, action = nominal +
    a small goal-dependent residual; observations are what the physics showed."""
    from pandora_data.robot.env import make_env, replay

    env = make_env(midi)
    spec = env.action_spec()
    n = len(env.task._notes)
    mid = ((spec.minimum + spec.maximum) / 2).astype(np.float32)
    nominal = np.repeat(mid[None], n, axis=0)
    res = replay(nominal, midi, env=env)
    ep = empty_episode(n)
    ep["observation.state"][:] = res.joints_before
    ep["observation.goal"][:] = res.goal_window
    ep["observation.piano_state"][:] = res.piano_before
    ep["observation.fingertips"][:] = res.fingertips
    ep["action.nominal"][:] = nominal
    rng = np.random.default_rng(seed)
    ep["action"][:] = nominal + rng.normal(0, 0.01, nominal.shape).astype(np.float32)
    ep["action"][:, -1] = np.clip(ep["action"][:, -1], 0, 1)
    return ep


def write_song_shards(root: Path, midi: Path, song_id: str = "two-second") -> Path:
    """A one-song shard store from :func:`physics_episode` with the MIDI in the episode meta."""
    meta = EpisodeMeta(song_id=song_id,
                       extra={"aligned_midi_b64": base64.b64encode(midi.read_bytes()).decode()})
    write_dataset([(physics_episode(midi), meta)], root)
    return root
