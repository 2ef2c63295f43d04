"""RoboPianist task for a song, seen through the policy's observation features.

:class:`SongEnv` wraps :func:`pandora_data.robot.env.make_env` (RoboPianist's
``PianoWithShadowHands`` for one MIDI) and speaks the shard schema: every observation is a dict
with ``observation.state`` (52 joint positions, right then left, as the retarget stage records
them) and ``observation.goal`` (current step + lookahead, 89 each). It also records what the
physics did (key activations, sustain, goals, robot fingertips) for the metrics and rewards.

:class:`ResidualActions` turns policy outputs into executed actions: the residual is added to the
episode's IK nominal at each step (holding the last nominal past its end) and the sum is clipped
to RoboPianist's action bounds.
"""

from __future__ import annotations

import base64
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pandora_data.dataset.layout import ALIGNED_MIDI_B64_KEY
from pandora_data.errors import PandoraError
from pandora_data.robot.env import as_stored
from pandora_data.schema import CONTROL_TIMESTEP_S, GOAL_DIM, N_STEPS_LOOKAHEAD, NUM_KEYS

from .data import GOAL, STATE


def episode_midi(meta: dict, dest_dir: str | Path) -> Path:
    """Writes the aligned MIDI an episode carries in its shard meta (base64) to ``dest_dir``.

    Args:
        meta: :meth:`ShardReader.episode_meta` row (its ``meta`` entry is the episode's extra).
        dest_dir: folder for the decoded MIDI file.

    Returns:
        Path of a MIDI file the env can load.
    """
    extra = meta.get("meta") or {}
    song = meta.get("song_id", "?")
    if extra.get(ALIGNED_MIDI_B64_KEY):
        path = Path(dest_dir) / f"{song}.mid"
        path.write_bytes(base64.b64decode(extra[ALIGNED_MIDI_B64_KEY]))
        return path
    raise PandoraError(
        f"episode of song {song!r} carries no MIDI (meta key {ALIGNED_MIDI_B64_KEY!r})"
        "; rebuild the shards with a current `pandora-data build`"
    )


@dataclass
class StepRecord:
    """Physics outcome of a rollout (T steps), RoboPianist's evaluation quantities."""

    key_states: np.ndarray  # (T, 88) bool, after each action
    sustain: np.ndarray  # (T,) bool
    goal: np.ndarray  # (T, 89) the goal of each step (what the action should produce)
    fingertips: np.ndarray  # (T, 10, 3) robot fingertip sites after each action (m)


class SongEnv:
    """RoboPianist's two-hand piano task for one MIDI, with schema-named observations.

    Args:
        midi_path: the song's aligned MIDI.
        control_timestep: seconds per action.
        n_steps_lookahead: goal lookahead (must match the training data).
        **task_kwargs: passed to ``PianoWithShadowHands`` (e.g. ``disable_colorization``).
    """

    def __init__(
        self,
        midi_path: str | Path,
        control_timestep: float = CONTROL_TIMESTEP_S,
        n_steps_lookahead: int = N_STEPS_LOOKAHEAD,
        **task_kwargs,
    ) -> None:
        from pandora_data.robot.env import make_env

        self.env = make_env(midi_path, control_timestep=control_timestep,
                            n_steps_lookahead=n_steps_lookahead, **task_kwargs)
        self.task = self.env.task
        spec = self.env.action_spec()
        self.action_min = np.asarray(spec.minimum, dtype=np.float64)
        self.action_max = np.asarray(spec.maximum, dtype=np.float64)
        self.control_timestep = control_timestep
        self._ts = None
        self._record: dict[str, list] = {}

    @property
    def num_steps(self) -> int:
        """Control steps in one episode (RoboPianist's note trajectory length)."""
        return len(self.task._notes)

    @property
    def physics(self):
        return self.env.physics

    def _obs(self) -> dict[str, np.ndarray]:
        physics = self.env.physics
        state = np.concatenate([physics.bind(self.task.right_hand.joints).qpos,
                                physics.bind(self.task.left_hand.joints).qpos])
        goal = np.asarray(self._ts.observation["goal"], dtype=np.float32).reshape(-1, GOAL_DIM)
        return {STATE: state.astype(np.float32), GOAL: goal}

    def reset(self) -> dict[str, np.ndarray]:
        """Starts the episode; returns the first observation."""
        self._ts = self.env.reset()
        self._record = {"key_states": [], "sustain": [], "goal": [], "fingertips": []}
        return self._obs()

    def step(self, action: np.ndarray) -> tuple[dict[str, np.ndarray], bool]:
        """Applies one (clipped) action; returns (next observation, episode over)."""
        goal_now = np.asarray(self._ts.observation["goal"], dtype=np.float32)[:GOAL_DIM]
        # Rounded as the shards store actions, so a stored episode replays as it was recorded.
        a = as_stored(np.clip(np.asarray(action, dtype=np.float64), self.action_min,
                              self.action_max))
        self._ts = self.env.step(a)
        physics = self.env.physics
        piano = self.task.piano
        self._record["key_states"].append(piano.activation[:NUM_KEYS].astype(bool).copy())
        self._record["sustain"].append(bool(piano.sustain_activation[0]))
        self._record["goal"].append(goal_now)
        self._record["fingertips"].append(np.concatenate([
            physics.bind(self.task.right_hand.fingertip_sites).xpos,
            physics.bind(self.task.left_hand.fingertip_sites).xpos,
        ]).astype(np.float32))
        return self._obs(), bool(self._ts.last())

    def record(self) -> StepRecord:
        """What the physics did since the last reset."""
        r = self._record
        return StepRecord(
            key_states=np.array(r["key_states"], dtype=bool).reshape(-1, NUM_KEYS),
            sustain=np.array(r["sustain"], dtype=bool),
            goal=np.array(r["goal"], dtype=np.float32).reshape(-1, GOAL_DIM),
            fingertips=np.array(r["fingertips"], dtype=np.float32).reshape(-1, 10, 3),
        )

    def render(self, width: int = 640, height: int = 480, camera_id: int | str = -1) -> np.ndarray:
        """An RGB frame (H, W, 3) of the scene (needs an offscreen GL, e.g. MUJOCO_GL=egl)."""
        return self.env.physics.render(height=height, width=width, camera_id=camera_id)


class ResidualActions:
    """Executed action = nominal[t] + residual (or the absolute prediction), clipped.

    Args:
        nominal: (N, 45) the episode's IK nominal actions; steps past N hold the last one.
        residual: whether policy outputs are residuals.
    """

    def __init__(self, nominal: np.ndarray | None, residual: bool) -> None:
        if residual and (nominal is None or len(nominal) == 0):
            raise PandoraError("a residual policy needs the episode's action.nominal")
        self.nominal = None if nominal is None else np.asarray(nominal, dtype=np.float32)
        self.residual = residual

    def nominal_at(self, t: int) -> np.ndarray:
        assert self.nominal is not None
        return self.nominal[min(t, len(self.nominal) - 1)]

    def __call__(self, t: int, output: np.ndarray) -> np.ndarray:
        if self.residual:
            return self.nominal_at(t) + output
        return np.asarray(output, dtype=np.float32)


def temp_midi_dir() -> tempfile.TemporaryDirectory:
    """A temporary folder for decoded episode MIDI files."""
    return tempfile.TemporaryDirectory(prefix="pandora-eval-")
