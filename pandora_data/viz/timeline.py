"""The recording's one set of timelines, and the mapping between video frames and episode steps.

Every temporal row of a PANDORA recording carries all of:

* ``video_time`` (duration, s): time in the source video (hands.parquet's clock). A song without
  a video has no video clock; its rows carry the episode time there (step k at k * dt).
* ``step`` (sequence): the episode's control step (0.05 s each, RoboPianist's). Video frames
  before the episode starts carry negative steps, frames after it steps past its end.
* ``frame`` (sequence): the decoded video frame index, only for songs with a video.

Both mappings follow Rerun's latest-at rule, so that picking a step shows the frame that was on
screen at that step's time, and picking a frame shows the last step at or before it: a step's frame
is the last frame at or before the step's video time, a frame's step the first step at or after it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

TIME = "video_time"
STEP = "step"
FRAME = "frame"
# Tolerance for comparing video times (s): decoded frame times are rounded to the container's
# time base (ms for WMV), control steps are exact multiples of 0.05 s.
_TIME_EPS_S = 1e-6


@dataclass(frozen=True)
class Clock:
    """Maps steps, frames and video times onto each other.

    Attributes:
        shift_s: video time of episode step 0 (``episode_start_midi_s + offset_s``; 0 without a
            video).
        dt: control step (s).
        frame_index: (F,) decoded frame indices, increasing; None for a song without a video.
        frame_time: (F,) their video times (s).
    """

    shift_s: float
    dt: float
    frame_index: np.ndarray | None = None
    frame_time: np.ndarray | None = None

    @property
    def names(self) -> tuple[str, ...]:
        """The timelines every temporal row carries."""
        return (TIME, STEP, FRAME) if self.frame_index is not None else (TIME, STEP)

    def step_time(self, steps: np.ndarray) -> np.ndarray:
        """Video time (s) of episode steps."""
        return self.shift_s + np.asarray(steps, dtype=np.float64) * self.dt

    def frame_at(self, times: np.ndarray) -> np.ndarray:
        """The frame on screen at each video time: the last one at or before it (first frame
        before the video starts)."""
        assert self.frame_index is not None and self.frame_time is not None
        i = np.searchsorted(self.frame_time, np.asarray(times) + _TIME_EPS_S, side="right") - 1
        return self.frame_index[np.clip(i, 0, len(self.frame_index) - 1)]

    def step_at(self, times: np.ndarray) -> np.ndarray:
        """The first episode step at or after each video time."""
        return np.ceil((np.asarray(times, dtype=np.float64) - self.shift_s) / self.dt
                       - _TIME_EPS_S).astype(np.int64)

    def at_steps(self, steps: np.ndarray) -> list[Any]:
        """Rerun time columns for rows at these episode steps."""
        steps = np.asarray(steps, dtype=np.int64)
        return self._columns(self.step_time(steps), steps,
                             None if self.frame_index is None else self.frame_at(
                                 self.step_time(steps)))

    def at_frames(self, frames: np.ndarray, times: np.ndarray) -> list[Any]:
        """Rerun time columns for rows at these video frames (``times``: their video times, s)."""
        times = np.asarray(times, dtype=np.float64)
        return self._columns(times, self.step_at(times), np.asarray(frames, dtype=np.int64))

    def at_times(self, times: np.ndarray) -> list[Any]:
        """Rerun time columns for events at video times (s), e.g. note onsets."""
        times = np.asarray(times, dtype=np.float64)
        return self._columns(times, self.step_at(times),
                             None if self.frame_index is None else self.frame_at(times))

    def start(self) -> list[Any]:
        """Time columns of one row at the recording's first instant (first frame or step 0)."""
        if self.frame_index is not None and len(self.frame_index):
            return self.at_frames(self.frame_index[:1], self.frame_time[:1])
        return self.at_steps(np.zeros(1, dtype=np.int64))

    def start_precedes_steps(self) -> bool:
        """Whether the recording starts before episode step 0 (a video with a lead-in)."""
        return self.frame_time is not None and len(self.frame_time) > 0 and bool(
            self.frame_time[0] < self.shift_s - _TIME_EPS_S)

    def _columns(self, times: np.ndarray, steps: np.ndarray, frames: np.ndarray | None
                 ) -> list[Any]:
        import rerun as rr

        cols = [rr.TimeColumn(TIME, duration=times), rr.TimeColumn(STEP, sequence=steps)]
        if self.frame_index is not None:
            assert frames is not None
            cols.append(rr.TimeColumn(FRAME, sequence=frames))
        return cols
