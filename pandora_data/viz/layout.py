"""The recording's blueprint: video beside the 3D scene, the piano roll, and the time series.

::

    +--------------------------+--------------------------+
    | video (landmarks, keys)  | 3D: keyboard, hands,     |
    |                          | fingertips, trails       |
    +--------------------------+--------------------------+
    | piano roll (goal notes, played keys, cursor)        |
    +------------+-------------+-------------+------------+
    | heights    | IK error    | tracking    | F1, sustain|
    +------------+-------------+-------------+------------+

Panels whose entities are absent (no video, no retarget yet) are left out. Trails and the time
series show a window around the time cursor instead of the whole song.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

from pandora_data import piano, schema
from pandora_data.viz import music, scene3d, series, video
from pandora_data.viz.timeline import FRAME, STEP, TIME

TRAIL_S = 1.0  # trails show the last second of each fingertip's path
PLOT_WINDOW_S = (-6.0, 2.0)  # time series show this window around the cursor
_ROLL_WINDOW_S = 12.0  # the roll opens on this much of the song
_ROW_SHARES = (3.0, 1.4, 1.6)
_ROLL_MARGIN_KEYS = 3
# The 3D eye: above the player's side of the keyboard (+x), looking at the keys, so that low
# pitches are on the left as the player sees them.
_EYE_M = (0.38, 0.0, 0.55)
_LOOK_AT_M = (-0.04, 0.0, 0.02)
_BACKGROUND_RGB = (48, 50, 58)


def _window(rrb: Any, start_s: float, end_s: float, frame_rate_hz: float) -> list[Any]:
    """The same window on every timeline (steps at the control rate, frames at the video's)."""
    ranges = [rrb.VisibleTimeRange(TIME, start=rrb.TimeRangeBoundary.cursor_relative(
        seconds=start_s), end=rrb.TimeRangeBoundary.cursor_relative(seconds=end_s))]
    for name, rate in ((STEP, schema.CONTROL_RATE_HZ), (FRAME, frame_rate_hz)):
        ranges.append(rrb.VisibleTimeRange(name, start=rrb.TimeRangeBoundary.cursor_relative(
            seq=round(start_s * rate)), end=rrb.TimeRangeBoundary.cursor_relative(
            seq=round(end_s * rate))))
    return ranges


def blueprint(paths: Iterable[str], roll_start_s: float = 0.0,
              roll_pitches: tuple[int, int] = (piano.LOWEST_PITCH, piano.HIGHEST_PITCH),
              frame_rate_hz: float = schema.CONTROL_RATE_HZ) -> Any:
    """The blueprint for a recording holding ``paths`` (entity paths logged).

    Args:
        paths: the entity paths logged.
        roll_start_s: video time (s) the piano roll opens on.
        roll_pitches: lowest and highest MIDI pitch the roll opens on.
        frame_rate_hz: the video's frame rate (trails on the frame timeline).
    """
    import rerun.blueprint as rrb

    paths = set(paths)

    def has(prefix: str) -> bool:
        return any(p == prefix or p.startswith(prefix + "/") for p in paths)

    trail = rrb.VisibleTimeRanges(_window(rrb, -TRAIL_S, 0.0, frame_rate_hz))
    top = []
    if has(video.ASSET) or has(f"{video.VIDEO}/hands"):
        top.append(rrb.Spatial2DView(origin=video.VIDEO, name="video"))
    top.append(rrb.Spatial3DView(
        origin=scene3d.SCENE, name="3D: human, robot, keyboard",
        overrides={"/" + p.lstrip("/"): trail for p in sorted(paths)
                   if p.endswith("/" + scene3d.TRAIL_SUFFIX)},
        eye_controls=rrb.EyeControls3D(position=_EYE_M, look_target=_LOOK_AT_M,
                                       eye_up=(0.0, 0.0, 1.0)),
        background=_BACKGROUND_RGB))
    rows: list[Any] = [rrb.Horizontal(*top)]
    shares = [_ROW_SHARES[0]]
    if has(music.ROLL):
        x0 = music.roll_x([roll_start_s])[0]
        rows.append(rrb.Spatial2DView(
            origin=music.ROLL, name="piano roll: goal notes (hand, finger), played keys",
            visual_bounds=rrb.VisualBounds2D(
                x_range=(x0 - music.roll_x([1.0])[0], x0 + music.roll_x([_ROLL_WINDOW_S])[0]),
                y_range=(music.roll_y([roll_pitches[1] + _ROLL_MARGIN_KEYS])[0],
                         music.roll_y([roll_pitches[0] - _ROLL_MARGIN_KEYS])[0]))))
        shares.append(_ROW_SHARES[1])
    plots = []
    # Only a window around the cursor is queried: a scrolling plot (Rerun's fixed-window plot).
    window = rrb.VisibleTimeRanges(_window(rrb, *PLOT_WINDOW_S, frame_rate_hz))
    for sub, name in (("height", "fingertip height (m)"), ("ik_error_mm", "IK error (mm)"),
                      ("tracking_error_mm", "tracking error, sim vs target (mm)"),
                      ("f1", "F1 and sustain")):
        path = f"{series.PLOTS}/{sub}"
        if has(path):
            contents = [f"{path}/**"]
            if sub == "f1":
                contents.append(f"{series.PLOTS}/sustain")
            # Ten fingers' legend would cover a small plot; hovering names each line.
            legend = rrb.PlotLegend(visible=sub == "f1")
            plots.append(rrb.TimeSeriesView(origin="/", contents=contents, name=name,
                                            time_ranges=window, plot_legend=legend))
    if has(music.NOTE_EVENTS):
        plots.append(rrb.TextLogView(origin=music.NOTE_EVENTS, name="notes (onsets)"))
    if plots:
        rows.append(rrb.Horizontal(*plots))
        shares.append(_ROW_SHARES[2])
    return rrb.Blueprint(rrb.Vertical(*rows, row_shares=shares),
                         rrb.TimePanel(timeline=TIME), rrb.BlueprintPanel(state="collapsed"),
                         rrb.SelectionPanel(state="collapsed"), auto_views=False)
