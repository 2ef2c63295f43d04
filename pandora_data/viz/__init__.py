"""Rerun recording of a song: the human, the robot and the music together, on one timeline set.

Whatever the song's work dir holds is logged (a song that only went through align shows its plan
and notes). Timelines (see :mod:`.timeline`): ``video_time``, ``step``, and ``frame`` for a song
with a video; every temporal row carries all of them. Entities::

    video/source                     the source video as an asset (static) + a frame reference
                                     per decoded frame (AssetVideo, VideoFrameReference)
    video/keys                       keyboard.json's key outlines, labelled with pitch names,
                                     coloured per step by key state (LineStrips2D)
    video/hands/{left,right}/points  every frame's 21 landmarks (Points2D; empty when absent)
    video/hands/{left,right}/bones   the hand skeleton, labelled "left"/"right" (LineStrips2D)
    scene/keyboard                   RoboPianist's 88 keys (Boxes3D, labelled "C4" ...), coloured
                                     per step: goal only (a miss), played only (wrong), both
    scene/human/fingertips           the human fingertips: depth's per frame for a video song,
                                     the MIDI-only planner's per step otherwise (Points3D,
                                     labelled "right thumb" ...)
    scene/human/fingertips/trail     each fingertip's path, one segment per row (the blueprint
                                     shows the last second)
    scene/robot/fingertips[/trail]   the simulated fingertips of the physics replay
    scene/robot/targets              the IK fingertip targets
    scene/robot/ik_fingertips        where the IK put the fingertips
    scene/robot/{right,left}/<part>  the Shadow Hands' meshes (Mesh3D, static), posed per step
                                     by the replay's joints (Transform3D)
    roll/notes                       goal notes: x video time, y pitch, coloured by finger and
                                     labelled "C4 right index" (Boxes2D, static)
    roll/played                      the replay's key presses (Boxes2D, static)
    roll/pitches                     the Cs' names down the roll (Points2D, static)
    roll/cursor                      the current step (LineStrips2D)
    music/notes                      one text event per note onset (TextLog)
    plots/height/{human,robot}       fingertip heights per finger (m)
    plots/ik_error_mm                IK fingertip error per finger (mm)
    plots/tracking_error_mm          simulated fingertip to IK target, per finger (mm)
    plots/f1                         RoboPianist F1 of each step, its running mean (the episode
                                     F1 so far) and the nominal IK's
    plots/sustain                    the goal's sustain pedal (0/1)

A blueprint (:mod:`.layout`) arranges them.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from pandora_data import piano, schema
from pandora_data.errors import PandoraError
from pandora_data.manifest import Song
from pandora_data.viz import layout, live, music, scene3d, series, style, tracks, video
from pandora_data.viz.timeline import FRAME, STEP, TIME, Clock
from pandora_data.workdir import SongDir, atomic_path

APP_ID = "pandora"
TIMELINES = (TIME, STEP, FRAME)
_FLUSH_S = 120.0  # a live viewer that takes longer than this to take the data is gone
_TARGETS_RGB = style.TARGET_RGB

__all__ = ["APP_ID", "TIMELINES", "log_song"]


def log_song(song: Song, wd: SongDir, save: Path | None = None, spawn: bool = False,
             serve: bool = False, max_frames: int | None = None,
             log: Callable[[str], None] = print) -> dict[str, Any]:
    """Logs a song's work dir to Rerun.

    Args:
        song: the manifest record (names the recording).
        wd: its work dir.
        save: write an ``.rrd`` here (atomically: a temporary sibling renamed when complete,
            removed on any error or interrupt).
        spawn: start the native viewer (the environment's ``rerun``) and stream to it.
        serve: start a loopback gRPC server + web viewer; the returned ``viewer`` is its process
            (the caller keeps it running while people look, then calls ``viewer.stop()``).
        max_frames: only video frames below this index, and the steps up to them (a song without
            a video: the first ``max_frames`` steps). None = all.
        log: progress messages.

    Returns:
        Counts of what was logged (``video_frames``, ``landmark_frames``, ``steps``, ...),
        ``entities`` (the entity paths), ``seconds``; for ``serve`` also ``web_url`` and ``viewer``.

    Raises:
        PandoraError: no sink chosen, no work dir, or a viewer that cannot start.
    """
    import rerun as rr

    if not (save or spawn or serve):
        raise PandoraError("view: choose where to show the song: --save OUT.rrd, --spawn or "
                           "--serve")
    if not wd.root.is_dir():
        raise PandoraError(f"view: {wd.root} does not exist; run `pandora-data build` for song "
                           f"{song.id!r} first")
    if max_frames is not None and max_frames < 1:
        raise PandoraError(f"view: --max-frames must be >= 1, got {max_frames}")
    t0 = time.perf_counter()
    viewers = []
    try:
        if spawn:
            viewers.append(live.spawn_viewer())
        if serve:
            viewers.append(live.serve_web())
    except BaseException:
        for v in viewers:
            v.stop()
        raise
    rec = rr.RecordingStream(APP_ID, recording_id=song.id)
    live_sinks = [rr.GrpcSink(v.grpc_url) for v in viewers]
    counts: dict[str, Any] = {}
    try:
        if save is not None:
            with atomic_path(save) as tmp:
                try:
                    rec.set_sinks(rr.FileSink(str(tmp)), *live_sinks)
                    counts.update(_log_all(rec, song, wd, max_frames, log))
                    _flush(rec, viewers)
                finally:
                    rec.disconnect()  # closes the file (footer) before the rename or removal
        else:
            rec.set_sinks(*live_sinks)
            counts.update(_log_all(rec, song, wd, max_frames, log))
            _flush(rec, viewers)
            rec.disconnect()
    except BaseException:
        for v in viewers:
            if v.web_url is not None:  # a server with half a recording: no use
                v.stop()
        raise
    counts["seconds"] = round(time.perf_counter() - t0, 2)
    if serve:
        counts["web_url"] = viewers[-1].web_url
        counts["viewer"] = viewers[-1]
    return counts


def _flush(rec: Any, viewers: list[live.Viewer]) -> None:
    try:
        rec.flush(timeout_sec=_FLUSH_S)
    except Exception as e:  # noqa: BLE001 - the bindings raise plain RuntimeErrors
        gone = [v for v in viewers if v.process.poll() is not None]
        if gone:
            raise PandoraError(f"view: the Rerun viewer exited ({gone[0].why()}); "
                               f"{live.HINT}") from None
        raise PandoraError(f"view: the viewer did not take the recording within {_FLUSH_S:.0f} s "
                           f"({str(e)[:200]}); {live.HINT}") from None


class _Logged:
    """Records every entity path logged, for the counts and the blueprint."""

    def __init__(self, rec: Any) -> None:
        self.rec = rec
        self.paths: set[str] = set()

    def log(self, path: str, *args: Any, **kwargs: Any) -> None:
        self.paths.add(path)
        self.rec.log(path, *args, **kwargs)

    def send_columns(self, path: str, *args: Any, **kwargs: Any) -> None:
        self.paths.add(path)
        self.rec.send_columns(path, *args, **kwargs)


def _log_all(rec_raw: Any, song: Song, wd: SongDir, max_frames: int | None,
             log: Callable[[str], None]) -> dict[str, Any]:
    rec = _Logged(rec_raw)
    plan = tracks.read_plan(song, wd)
    robot = tracks.read_robot(wd)
    notes = tracks.read_notes(wd)
    hands = tracks.read_hands(wd) if not song.midi_only else None
    fingertips = tracks.read_fingertips(wd) if not song.midi_only else None
    mp4 = video.playable_video(wd, log) if not song.midi_only else None
    frames = hands or fingertips
    clock = Clock(shift_s=plan.shift_s if plan else 0.0,
                  dt=plan.dt if plan else schema.CONTROL_TIMESTEP_S,
                  frame_index=frames.frame_index if frames is not None else None,
                  frame_time=frames.timestamp if frames is not None else None)
    counts: dict[str, Any] = {}

    # Steps: the robot's episode when retarget ran, else align's plan.
    n_steps = robot.steps if robot is not None else (len(plan.goal) if plan else 0)
    if max_frames is not None:
        if clock.frame_time is not None and len(clock.frame_time):
            last = clock.frame_time[min(max_frames, len(clock.frame_time)) - 1]
            n_steps = int(min(n_steps, max(0, np.searchsorted(
                clock.step_time(np.arange(n_steps)), last, side="right"))))
        else:
            n_steps = min(n_steps, max_frames)
    counts["steps"] = n_steps
    goal = None
    if robot is not None and robot.goal is not None:
        goal = robot.goal[:n_steps]
    elif plan is not None:
        goal = plan.goal[:n_steps]
    played = robot.key_states[:n_steps] if robot is not None else None
    key_colors = style.key_colors(goal, played) if goal is not None and n_steps else None

    # Video panel.
    if mp4 is not None:
        counts.update(video.log_video(rec, clock, mp4, hands, max_frames))
    if hands is not None:
        counts.update(video.log_landmarks(rec, clock, hands, max_frames))
    counts["key_outlines"] = video.log_key_outlines(rec, clock, wd, key_colors)

    # 3D panel.
    counts["keys_3d"] = scene3d.log_keyboard(rec, clock, key_colors)
    _log_human(rec, clock, fingertips, plan, n_steps, max_frames, counts)
    _log_robot(rec, clock, robot, n_steps, counts)
    _log_music(rec, clock, notes, played, goal, robot, n_steps, counts)
    if len(rec.paths) <= 1 and not counts.get("video_frames"):
        raise PandoraError(f"view: {wd.root} holds nothing to show yet; run `pandora-data build` "
                           f"for song {song.id!r} first")
    pitches = ((int(notes.pitch.min()), int(notes.pitch.max())) if notes is not None
               and len(notes.pitch) else (piano.LOWEST_PITCH, piano.HIGHEST_PITCH))
    rate = schema.CONTROL_RATE_HZ
    if clock.frame_time is not None and len(clock.frame_time) > 1:
        rate = 1.0 / float(np.median(np.diff(clock.frame_time)))
    rec_raw.send_blueprint(layout.blueprint(rec.paths, roll_start_s=clock.shift_s,
                                            roll_pitches=pitches, frame_rate_hz=rate))
    counts["entities"] = sorted(rec.paths)
    return counts


def _log_human(rec: Any, clock: Clock, fingertips: Any, plan: Any, n_steps: int,
               max_frames: int | None, counts: dict[str, Any]) -> None:
    """The human fingertips (the video's per frame, else the plan's per step) and their heights."""
    human = f"{scene3d.SCENE}/human/fingertips"
    if fingertips is not None:
        keep = (np.ones(len(fingertips.frame_index), bool) if max_frames is None
                else fingertips.frame_index < max_frames)
        fi, ft = fingertips.frame_index[keep], fingertips.timestamp[keep]

        def at_frame(r: np.ndarray) -> list[Any]:
            return clock.at_frames(fi[r], ft[r])

        pts, ok = fingertips.points[keep], fingertips.valid[keep]
        counts["human_rows"] = scene3d.log_fingertips(rec, human, at_frame, pts, ok,
                                                      scene3d.FINGERTIP_RADIUS_M)
        series.log_finger_series(rec, f"{series.PLOTS}/height/human", at_frame,
                                 series.heights(pts, ok))
    elif plan is not None and n_steps:
        pts = plan.fingertips[:n_steps]
        counts["human_rows"] = scene3d.log_fingertips(rec, human, clock.at_steps, pts, None,
                                                      scene3d.FINGERTIP_RADIUS_M)
        series.log_finger_series(rec, f"{series.PLOTS}/height/human", clock.at_steps,
                                 series.heights(pts))


def _log_robot(rec: Any, clock: Clock, robot: Any, n_steps: int, counts: dict[str, Any]) -> None:
    """The replay's fingertips, IK targets and fingertips, posed hands, heights and errors."""
    if robot is None or not n_steps:
        return
    r = f"{scene3d.SCENE}/robot"
    sim = robot.sim_fingertips[:n_steps]
    scene3d.log_fingertips(rec, f"{r}/fingertips", clock.at_steps, sim, None,
                           scene3d.FINGERTIP_RADIUS_M, colors=np.array(style.ROBOT_RGB))
    scene3d.log_fingertips(rec, f"{r}/targets", clock.at_steps, robot.targets[:n_steps],
                           None, scene3d.TARGET_RADIUS_M, colors=np.array(_TARGETS_RGB),
                           trail=False)
    scene3d.log_fingertips(rec, f"{r}/ik_fingertips", clock.at_steps,
                           robot.ik_fingertips[:n_steps], None, scene3d.TARGET_RADIUS_M,
                           trail=False)
    counts["robot_parts"] = scene3d.log_robot_hands(rec, clock, robot.sim_joints[:n_steps])
    series.log_finger_series(rec, f"{series.PLOTS}/height/robot", clock.at_steps,
                             series.heights(sim))
    series.log_finger_series(rec, f"{series.PLOTS}/ik_error_mm", clock.at_steps,
                             series.to_mm(robot.ik_error_m[:n_steps]))
    series.log_finger_series(rec, f"{series.PLOTS}/tracking_error_mm", clock.at_steps,
                             series.to_mm(robot.tracking_error_m[:n_steps]))


def _log_music(rec: Any, clock: Clock, notes: Any, played: np.ndarray | None,
               goal: np.ndarray | None, robot: Any, n_steps: int, counts: dict[str, Any]) -> None:
    """Notes, played keys, the cursor, the scores (F1 per step, sustain)."""
    if notes is not None:
        counts["notes"] = music.log_notes(rec, clock, notes)
    if played is not None and n_steps:
        counts["presses"] = music.log_played(rec, clock, played)
    if goal is not None and n_steps:
        music.log_cursor(rec, clock, n_steps)
        if played is not None:
            nominal = robot.nominal_key_states[:n_steps] if robot is not None else None
            counts.update(music.log_scores(rec, clock, played, nominal, goal))
        else:  # no replay yet: the goal's sustain only
            series.log_series(rec, f"{series.PLOTS}/sustain", clock.at_steps,
                              goal[:, schema.NUM_KEYS:schema.NUM_KEYS + 1], ["sustain (goal)"],
                              [(200, 160, 255)])
