"""The episode schema: per-frame features (names, dtypes, shapes, units), version, control rate.

This module is the one source of truth for what a PANDORA episode contains. The shard store
(:mod:`pandora_data.dataset`), the retarget stage (which writes ``episode.parquet``) and the policy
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
# RoboPianist's hand numbering: fingers 0-4 are the right hand (hand 0), 5-9 the left (hand 1).
HAND_OF_SIDE = {"right": 0, "left": 1}
HAND_JOINTS = 26  # robopianist ShadowHand joints_pos observable, per hand.
HAND_ACTIONS = 22  # 20 actuators (coupled J1+J2 tendons) + forearm tx, ty, per hand.
ACTION_DIM = 2 * HAND_ACTIONS + 1  # right hand, left hand, sustain (RoboPianist's order).
STATE_DIM = 2 * HAND_JOINTS  # right hand joints, then left hand joints.


def hand_fingers(hand: int) -> slice:
    """The finger indices of ``hand`` (0 right, 1 left), thumb to little, as a slice."""
    return slice(hand * FINGERS_PER_HAND, (hand + 1) * FINGERS_PER_HAND)


def is_thumb(finger: int | np.ndarray) -> bool | np.ndarray:
    """Whether RoboPianist finger index ``finger`` (0-9, or an array of them) is a thumb."""
    return finger % FINGERS_PER_HAND == 0


_SIDES = ("rh", "lh")  # robopianist's hand prefixes, right hand first (its action order).
_FINGERS = ("thumb", "index", "middle", "ring", "little")
# robopianist ShadowHand joints_pos order, per hand (26; robot/scene.py reads them from the model).
_HAND_JOINT_NAMES = (
    "WRJ2", "WRJ1", "FFJ4", "FFJ3", "FFJ2", "FFJ1", "MFJ4", "MFJ3", "MFJ2", "MFJ1",
    "RFJ4", "RFJ3", "RFJ2", "RFJ1", "LFJ5", "LFJ4", "LFJ3", "LFJ2", "LFJ1",
    "THJ5", "THJ4", "THJ3", "THJ2", "THJ1", "forearm_tx", "forearm_ty",
)
# robopianist ShadowHand actuators in its action order, per hand (22; A_xxJ0 drives J1 + J2).
_HAND_ACTUATOR_NAMES = (
    "A_WRJ2", "A_WRJ1", "A_THJ5", "A_THJ4", "A_THJ3", "A_THJ2", "A_THJ1",
    "A_FFJ4", "A_FFJ3", "A_FFJ0", "A_MFJ4", "A_MFJ3", "A_MFJ0", "A_RFJ4", "A_RFJ3", "A_RFJ0",
    "A_LFJ5", "A_LFJ4", "A_LFJ3", "A_LFJ0", "forearm_tx", "forearm_ty",
)
SUSTAIN = "sustain"
_PITCH_CLASSES = ("C", "C#", "D", "D#", "E", "F", "F#", "G", "G#", "A", "A#", "B")
_LOWEST_MIDI = 21  # key 0 is A0
_SEMITONES_PER_OCTAVE = 12

FINGER_NAMES: tuple[str, ...] = tuple(f"{h}_{f}" for h in _SIDES for f in _FINGERS)
STATE_NAMES: tuple[str, ...] = tuple(f"{h}_{j}" for h in _SIDES for j in _HAND_JOINT_NAMES)
ACTION_NAMES: tuple[str, ...] = (
    *(f"{h}_{a}" for h in _SIDES for a in _HAND_ACTUATOR_NAMES), SUSTAIN)
# Scientific pitch names of keys 0..87 (A0..C8), then the sustain pedal.
KEY_NAMES: tuple[str, ...] = (
    *(f"{_PITCH_CLASSES[m % _SEMITONES_PER_OCTAVE]}{m // _SEMITONES_PER_OCTAVE - 1}"
      for m in range(_LOWEST_MIDI, _LOWEST_MIDI + NUM_KEYS)), SUSTAIN)
LOOKAHEAD_NAMES: tuple[str, ...] = tuple(f"t+{k}" for k in range(N_STEPS_LOOKAHEAD + 1))
XYZ: tuple[str, ...] = ("x", "y", "z")

Names = tuple[str, ...] | dict[str, tuple[str, ...]] | None


@dataclass(frozen=True)
class Feature:
    """One per-frame feature.

    Attributes:
        dtype: numpy dtype name ("float32", "int64", "bool").
        shape: per-frame shape; () for scalars.
        unit: human-readable unit (docs and info.json).
        description: what the feature is.
        names: LeRobot's ``names``: one name per element for a 1-D feature; for a 2-D feature a
            mapping axis name -> names along that axis (in axis order); None for scalars.
        stats: whether meta/stats.json carries statistics for it.
    """

    dtype: str
    shape: tuple[int, ...]
    unit: str = ""
    description: str = ""
    names: Names = None
    stats: bool = True

    def __post_init__(self) -> None:
        if isinstance(self.names, dict):
            got = tuple(len(v) for v in self.names.values())
        elif self.names is not None:
            got = (len(self.names),)
        else:
            return
        if got != self.shape:
            raise ValueError(f"names of shape {got} for a feature of shape {self.shape}")

    @property
    def size(self) -> int:
        return int(np.prod(self.shape)) if self.shape else 1

    def to_info(self) -> dict:
        """The feature's meta/info.json entry (LeRobot: dtype, shape, names; + unit, description)."""
        d: dict = {"dtype": self.dtype, "shape": list(self.shape) if self.shape else [1]}
        if isinstance(self.names, dict):
            d["names"] = {axis: list(v) for axis, v in self.names.items()}
        else:
            d["names"] = list(self.names) if self.names is not None else None
        if self.unit:
            d["unit"] = self.unit
        if self.description:
            d["description"] = self.description
        return d


# observation.fingertips_source codes (the align stage's trajectory ``source``).
FINGERTIPS_VIDEO, FINGERTIPS_PLANNER, FINGERTIPS_FILLED = 0, 1, 2


INDEX_FEATURES: dict[str, Feature] = {
    "timestamp": Feature("float32", (), "s", "time since episode start (MIDI time)", stats=False),
    "frame_index": Feature("int64", (), "", "step within the episode", stats=False),
    "episode_index": Feature("int64", (), "", "episode number in the dataset", stats=False),
    "index": Feature("int64", (), "", "global step number in the dataset", stats=False),
    "task_index": Feature("int64", (), "", "row of meta/tasks.parquet", stats=False),
}

DATA_FEATURES: dict[str, Feature] = {
    "observation.state": Feature(
        "float32", (STATE_DIM,), "rad|m", "hand joint positions (right 26, left 26) incl. forearm",
        names=STATE_NAMES,
    ),
    "observation.piano_state": Feature(
        "float32", (GOAL_DIM,), "", "simulated key activation (88) + sustain, from physics replay",
        names=KEY_NAMES,
    ),
    "observation.goal": Feature(
        "float32",
        (N_STEPS_LOOKAHEAD + 1, GOAL_DIM),
        "",
        "goal piano roll: current step + lookahead, 88 keys + sustain",
        names={"lookahead": LOOKAHEAD_NAMES, "key": KEY_NAMES},
    ),
    "observation.fingertips": Feature(
        "float32", (NUM_FINGERS, 3), "m", "human fingertip targets, piano frame",
        names={"finger": FINGER_NAMES, "axis": XYZ},
    ),
    "observation.fingertips_source": Feature(
        "int64", (NUM_FINGERS,), "",
        "where observation.fingertips comes from, per finger: 0 video (tracked), "
        "1 MIDI-only planner, 2 video gap filled by interpolation",
        names=FINGER_NAMES,
    ),
    "observation.fingering": Feature(
        "float32", (NUM_FINGERS,), "", "1 where the finger should press a key at this step",
        names=FINGER_NAMES,
    ),
    "action": Feature("float32", (ACTION_DIM,), "rad|m|on", "RoboPianist action, corrected expert",
                      names=ACTION_NAMES),
    "action.nominal": Feature(
        "float32", (ACTION_DIM,), "rad|m|on",
        "open-loop IK action of the expert plan, before closed-loop correction", names=ACTION_NAMES,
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
