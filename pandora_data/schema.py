"""The episode schema: per-frame features (names, dtypes, shapes, units), version, control rate.

This module is the one source of truth for what a PANDORA episode contains. The shard store
(:mod:`pandora_data.shards`), the retarget stage (which writes ``episode.parquet``) and the policy
data loader all read it from here.

Conventions: the piano frame is RoboPianist's piano body frame (m); fingers use RoboPianist's
numbering (0-4 right thumb->little, 5-9 left thumb->little); keys are 0..87 for MIDI 21..108; the
89th goal entry is the sustain pedal.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

SCHEMA_VERSION = "pandora-1.0"
CODEBASE_VERSION = "v3.0"  # LeRobot dataset layout version the shards follow.

CONTROL_RATE_HZ = 20.0  # RoboPianist's default control timestep is 0.05 s.
CONTROL_TIMESTEP_S = 1.0 / CONTROL_RATE_HZ

NUM_KEYS = 88
GOAL_DIM = NUM_KEYS + 1  # 88 keys + sustain.
N_STEPS_LOOKAHEAD = 10  # RoboPianist default: goal obs holds the current step + 10 ahead.
NUM_FINGERS = 10
FINGERS_PER_HAND = NUM_FINGERS // 2  # thumb first: finger % FINGERS_PER_HAND == 0 is a thumb
HAND_JOINTS = 26  # robopianist ShadowHand joints_pos observable, per hand.
HAND_ACTIONS = 22  # 20 actuators (coupled J1+J2 tendons) + forearm tx, ty, per hand.
ACTION_DIM = 2 * HAND_ACTIONS + 1  # right hand, left hand, sustain (RoboPianist's order).
STATE_DIM = 2 * HAND_JOINTS  # right hand joints, then left hand joints.


@dataclass(frozen=True)
class Feature:
    """One per-frame feature.

    Attributes:
        dtype: numpy dtype name ("float32", "int64", "bool").
        shape: per-frame shape; () for scalars.
        names: optional axis names (LeRobot's ``names``).
        unit: human-readable unit (docs and info.json).
        description: what the feature is.
        stats: whether meta/stats.json carries mean/std/min/max for it.
    """

    dtype: str
    shape: tuple[int, ...]
    unit: str = ""
    description: str = ""
    names: list[str] | None = None
    stats: bool = True

    @property
    def size(self) -> int:
        return int(np.prod(self.shape)) if self.shape else 1

    def to_info(self) -> dict:
        d = {"dtype": self.dtype, "shape": list(self.shape) if self.shape else [1]}
        d["names"] = self.names
        if self.unit:
            d["unit"] = self.unit
        if self.description:
            d["description"] = self.description
        return d


# observation.fingertips_source codes (the align stage's trajectory ``source``).
FINGERTIPS_VIDEO, FINGERTIPS_PLANNER, FINGERTIPS_FILLED = 0, 1, 2


def _finger_names() -> list[str]:
    return [f"{h}_{f}" for h in ("rh", "lh") for f in ("thumb", "index", "middle", "ring", "little")]


INDEX_FEATURES: dict[str, Feature] = {
    "timestamp": Feature("float32", (), "s", "time since episode start (MIDI time)", stats=False),
    "frame_index": Feature("int64", (), "", "step within the episode", stats=False),
    "episode_index": Feature("int64", (), "", "episode number in the dataset", stats=False),
    "index": Feature("int64", (), "", "global step number in the dataset", stats=False),
    "task_index": Feature("int64", (), "", "row of meta/tasks.parquet", stats=False),
}

DATA_FEATURES: dict[str, Feature] = {
    "observation.state": Feature(
        "float32", (STATE_DIM,), "rad|m", "hand joint positions (right 26, left 26) incl. forearm"
    ),
    "observation.piano_state": Feature(
        "float32", (GOAL_DIM,), "", "simulated key activation (88) + sustain, from physics replay"
    ),
    "observation.goal": Feature(
        "float32",
        (N_STEPS_LOOKAHEAD + 1, GOAL_DIM),
        "",
        "goal piano roll: current step + lookahead, 88 keys + sustain",
    ),
    "observation.fingertips": Feature(
        "float32", (NUM_FINGERS, 3), "m", "human fingertip targets, piano frame", names=None
    ),
    "observation.fingertips_source": Feature(
        "int64", (NUM_FINGERS,), "",
        "where observation.fingertips comes from, per finger: 0 video (tracked), "
        "1 MIDI-only planner, 2 video gap filled by interpolation",
        names=_finger_names(), stats=False,
    ),
    "observation.fingering": Feature(
        "float32", (NUM_FINGERS,), "", "1 where the finger should press a key at this step",
        names=_finger_names(),
    ),
    "action": Feature("float32", (ACTION_DIM,), "", "RoboPianist action, corrected expert"),
    "action.nominal": Feature(
        "float32", (ACTION_DIM,), "", "open-loop IK action of the expert plan, before closed-loop correction"
    ),
}

FEATURES: dict[str, Feature] = {**INDEX_FEATURES, **DATA_FEATURES}

# Columns every episode.parquet produced by retarget must carry (index columns are added by the
# shard writer, except timestamp and frame_index which the episode already has).
EPISODE_COLUMNS: tuple[str, ...] = ("timestamp", "frame_index", *DATA_FEATURES.keys())


def empty_episode(n_frames: int) -> dict[str, np.ndarray]:
    """Zero arrays for every episode column, shaped (n_frames, *feature.shape)."""
    out: dict[str, np.ndarray] = {}
    for name in EPISODE_COLUMNS:
        f = FEATURES[name]
        out[name] = np.zeros((n_frames, *f.shape), dtype=f.dtype)
    out["frame_index"] = np.arange(n_frames, dtype=np.int64)
    out["timestamp"] = (np.arange(n_frames) * CONTROL_TIMESTEP_S).astype(np.float32)
    return out


@dataclass
class EpisodeMeta:
    """Per-episode metadata carried into meta/episodes and meta/tasks."""

    song_id: str
    task: str = ""
    source: str = ""
    license: str = ""
    extra: dict = field(default_factory=dict)
