"""What a recording shows, read from a song's work dir: the human, the robot and the music.

Each reader returns None when its stage has not run, so a recording shows whatever is there. The
retarget stage's extra table is read only by :func:`read_robot`: a renamed column there is a
one-line change in :data:`ROBOT_COLUMNS`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pandora_data import schema, tables
from pandora_data.errors import PandoraError
from pandora_data.manifest import Song
from pandora_data.workdir import SongDir

# RobotTrack field -> retarget_extra.parquet column (written by stages/retarget.py).
ROBOT_COLUMNS = {
    "targets": "targets",
    "ik_fingertips": "ik_fingertips",
    "ik_error_m": "ik_error_m",
    "ik_joints": "ik_joints",
    "sim_fingertips": "sim_fingertips",
    "sim_joints": "sim_joints",
    "key_states": "key_states",
    "nominal_key_states": "nominal_key_states",
}
_GOAL_COLUMN = "observation.goal"  # episode.parquet: (T, lookahead + 1, 89), row 0 = this step


@dataclass(frozen=True)
class RobotTrack:
    """The retarget stage's robot, per episode step (T steps).

    Attributes:
        targets: (T, 10, 3) fingertip targets the IK solved for (piano frame, m).
        ik_fingertips: (T, 10, 3) where the IK put the fingertips (m).
        ik_error_m: (T, 10) IK fingertip error (m; NaN where a finger has no target).
        ik_joints: (T, 52) the IK's joint positions (observation.state order: right 26, left 26).
        sim_fingertips: (T, 10, 3) fingertips in the physics replay of ``action`` (m).
        sim_joints: (T, 52) joint positions in that replay (same order).
        key_states: (T, 88) keys down in that replay.
        nominal_key_states: (T, 88) keys down in the replay of ``action.nominal``.
        goal: (T, 89) the goal of each step (88 keys + sustain), as the replay scored it; None
            when episode.parquet is missing.
    """

    targets: np.ndarray
    ik_fingertips: np.ndarray
    ik_error_m: np.ndarray
    ik_joints: np.ndarray
    sim_fingertips: np.ndarray
    sim_joints: np.ndarray
    key_states: np.ndarray
    nominal_key_states: np.ndarray
    goal: np.ndarray | None = None

    @property
    def steps(self) -> int:
        return len(self.sim_joints)

    @property
    def tracking_error_m(self) -> np.ndarray:
        """(T, 10) distance of the simulated fingertips from their IK targets (m)."""
        return np.linalg.norm(self.sim_fingertips - self.targets, axis=-1)


def read_robot(wd: SongDir) -> RobotTrack | None:
    """The retarget stage's robot (retarget_extra.parquet, plus the goal from episode.parquet).

    Raises:
        PandoraError: the table lacks a column the viewer needs (written by an older retarget).
    """
    if not wd.retarget_extra.exists():
        return None
    cols, _ = tables.read_table(wd.retarget_extra)
    missing = [c for c in ROBOT_COLUMNS.values() if c not in cols]
    if missing:
        raise PandoraError(f"view: {wd.retarget_extra} lacks column(s) {', '.join(missing)}; "
                           "rerun `pandora-data retarget --force` for this song")
    fields = {name: np.asarray(cols[col]) for name, col in ROBOT_COLUMNS.items()}
    goal = None
    if wd.episode.exists():
        ep, _ = tables.read_table(wd.episode, columns=[_GOAL_COLUMN])
        goal = np.asarray(ep[_GOAL_COLUMN])[:, 0, :]
        if len(goal) != len(fields["sim_joints"]):
            goal = None  # episode and extra table from different runs: no scoring
    return RobotTrack(**fields, goal=goal)


@dataclass(frozen=True)
class Plan:
    """align's per-step plan (trajectory.parquet) and its clock.

    Attributes:
        fingertips: (T, 10, 3) human (or MIDI-only planner) fingertip targets (m; NaN unknown).
        goal: (T, 89) goal keys + sustain.
        dt: control step (s).
        shift_s: video time of step 0 (0 for a song without a video).
    """

    fingertips: np.ndarray
    goal: np.ndarray
    dt: float
    shift_s: float


def read_plan(song: Song, wd: SongDir) -> Plan | None:
    if not wd.trajectory.exists():
        return None
    cols, meta = tables.read_table(wd.trajectory)
    if "fingertips" not in cols or "goal" not in cols:
        raise PandoraError(f"view: {wd.trajectory} lacks the fingertips/goal columns; rerun "
                           "`pandora-data align --force` for this song")
    shift = 0.0
    if not song.midi_only:  # episode time -> video time
        shift = float(meta.get("episode_start_midi_s", 0.0)) + float(meta.get("offset_s", 0.0))
    return Plan(fingertips=np.asarray(cols["fingertips"], np.float32),
                goal=np.asarray(cols["goal"], np.float32),
                dt=float(meta.get("dt", schema.CONTROL_TIMESTEP_S)), shift_s=shift)


@dataclass(frozen=True)
class Notes:
    """align's notes (episode time, s), one per MIDI note in the episode.

    Attributes:
        pitch, onset_s, offset_s: (N,) MIDI pitch and episode-time span.
        hand: (N,) 0 right, 1 left. finger: (N,) 0-9, -1 unassigned. confidence: (N,).
    """

    pitch: np.ndarray
    onset_s: np.ndarray
    offset_s: np.ndarray
    hand: np.ndarray
    finger: np.ndarray
    confidence: np.ndarray


def read_notes(wd: SongDir) -> Notes | None:
    if not wd.notes.exists():
        return None
    c, _ = tables.read_table(wd.notes)
    n = len(c["pitch"])
    return Notes(pitch=np.asarray(c["pitch"]), onset_s=np.asarray(c["onset_s"]),
                 offset_s=np.asarray(c["offset_s"]),
                 hand=np.asarray(c.get("hand", np.zeros(n, np.int64))),
                 finger=np.asarray(c.get("finger", np.full(n, -1))),
                 confidence=np.asarray(c.get("confidence", np.zeros(n, np.float32))))


@dataclass(frozen=True)
class Hands:
    """track's image landmarks, one row per decoded frame.

    Attributes:
        frame_index: (F,) decoded frame indices. timestamp: (F,) video time (s).
        present: side -> (F,) bool. landmarks_px: side -> (F, 21, 2) pixels (NaN when absent).
    """

    frame_index: np.ndarray
    timestamp: np.ndarray
    present: dict[str, np.ndarray]
    landmarks_px: dict[str, np.ndarray]


def read_hands(wd: SongDir) -> Hands | None:
    if not wd.hands.exists():
        return None
    c, _ = tables.read_table(wd.hands)
    return Hands(frame_index=np.asarray(c["frame_index"], np.int64),
                 timestamp=np.asarray(c["timestamp"], np.float64),
                 present={s: np.asarray(c[f"{s}.present"], bool) for s in tables.HAND_SIDES},
                 landmarks_px={s: np.asarray(c[f"{s}.landmarks_px"], np.float32)
                               for s in tables.HAND_SIDES})


@dataclass(frozen=True)
class Fingertips:
    """depth's 3D fingertips, one row per decoded frame (piano frame, m)."""

    frame_index: np.ndarray
    timestamp: np.ndarray
    points: np.ndarray  # (F, 10, 3), NaN unknown
    valid: np.ndarray  # (F, 10)


def read_fingertips(wd: SongDir) -> Fingertips | None:
    if not wd.fingertips.exists():
        return None
    c, _ = tables.read_table(wd.fingertips)
    pts = np.asarray(c["fingertips"], np.float32)
    valid = np.asarray(c["valid"], bool) & np.isfinite(pts).all(axis=-1)
    return Fingertips(frame_index=np.asarray(c["frame_index"], np.int64),
                      timestamp=np.asarray(c["timestamp"], np.float64), points=pts, valid=valid)
