"""track: 2D/3D hand landmarks per decoded frame with MediaPipe Tasks HandLandmarker (VIDEO mode).

Frames stream from PyAV (:mod:`pandora_data.vision.frames`); MediaPipe gets strictly increasing
millisecond timestamps taken from the decoded frames. The player's left/right hand is decided by
geometry and motion (:mod:`pandora_data.vision.hands`), short gaps are filled, and the tracks are
optionally One-Euro smoothed. Output: ``hands.parquet`` with the columns documented in
:mod:`pandora_data.tables` (absent hands hold NaN landmarks).

Options: ``track.model`` (a .task), ``track.jobs`` (contiguous video segments detected by that many
processes, each with its own landmarker, then labelled as one sequence), ``track.max_gap_frames``
(5), ``track.smooth`` (True), ``track.min_cutoff`` (Hz), ``track.beta``, ``track.palm_facing_camera``
(False: on a piano the camera sees the backs of the hands), ``track.min_confidence`` (0.5).

Report (public keys): ``frames`` (decoded frames), ``frames_with_hands`` ("0"/"1"/"2" -> frames
with that many hands detected), ``fps`` (frames processed per second over the whole stage); also
``frames_with_hands_present`` (after gap filling), ``model``, ``gaps`` per side, ``assignment``
(tracklets, duplicates dropped, ...), ``smoothing`` (One-Euro parameters or None), ``detect_fps``.
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import os
import queue as queue_mod
import sys
import time
from collections.abc import Callable, Iterator
from concurrent.futures import FIRST_EXCEPTION, ProcessPoolExecutor, wait
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from pandora_data.errors import PandoraError, StageError
from pandora_data.runner import StageContext, StageSpec
from pandora_data.tables import HAND_SIDES, NUM_LANDMARKS, write_table
from pandora_data.vision import frames as vframes
from pandora_data.vision import hands as vhands
from pandora_data.vision import models as vmodels

NUM_HANDS = 2
DEFAULT_MAX_GAP_FRAMES = 5
DEFAULT_MIN_CONFIDENCE = 0.5
_PROGRESS_BATCH = 25  # frames between progress updates
_POLL_S = 0.2  # how often the parent forwards worker progress
_MS_PER_S = 1000.0


# -- detection -------------------------------------------------------------------------------

@dataclass
class RawDetections:
    """MediaPipe's output for a run of decoded frames, packed for cheap pickling.

    Attributes:
        frame_index: (n,) decoded frame indices.
        timestamp: (n,) frame times (s).
        count: (n,) hands detected per frame.
        px: (m, 21, 2) image landmarks (px) of all m detections, frame-major.
        z: (m, 21) MediaPipe relative depth. world: (m, 21, 3) world landmarks (m).
        score: (m,) handedness scores.
        detect_s: wall time spent inside ``detect_for_video`` (s).
        width, height: frame size (px).
    """

    frame_index: np.ndarray
    timestamp: np.ndarray
    count: np.ndarray
    px: np.ndarray
    z: np.ndarray
    world: np.ndarray
    score: np.ndarray
    detect_s: float
    width: int
    height: int

    @staticmethod
    def concat(parts: list[RawDetections]) -> RawDetections:
        return RawDetections(
            *(np.concatenate([getattr(p, k) for p in parts]) for k in
              ("frame_index", "timestamp", "count", "px", "z", "world", "score")),
            detect_s=sum(p.detect_s for p in parts), width=parts[0].width,
            height=parts[0].height)

    def per_frame(self) -> list[list[vhands.Detection]]:
        out: list[list[vhands.Detection]] = []
        j = 0
        for c in self.count.tolist():
            out.append([vhands.Detection(self.px[k], self.z[k], self.world[k],
                                         float(self.score[k])) for k in range(j, j + c)])
            j += c
        return out


@contextlib.contextmanager
def quiet_native_stderr() -> Iterator[None]:
    """Silences the C++ INFO lines LiteRT writes to fd 2 when a model loads or closes.

    They bypass Python logging and every env switch (GLOG_minloglevel, TF_CPP_MIN_LOG_LEVEL), so
    the file descriptor itself is pointed at /dev/null for the duration. Python exceptions still
    carry MediaPipe's message.
    """
    sys.stderr.flush()
    saved = os.dup(2)
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 2)
        yield
    finally:
        os.dup2(saved, 2)
        os.close(saved)
        os.close(devnull)


def create_landmarker(model: Path, min_confidence: float = DEFAULT_MIN_CONFIDENCE) -> Any:
    """A MediaPipe HandLandmarker in VIDEO mode for two hands (caller closes it)."""
    from mediapipe.tasks.python import BaseOptions, vision

    opts = vision.HandLandmarkerOptions(
        base_options=BaseOptions(model_asset_path=str(model)),
        running_mode=vision.RunningMode.VIDEO, num_hands=NUM_HANDS,
        min_hand_detection_confidence=min_confidence,
        min_hand_presence_confidence=min_confidence, min_tracking_confidence=min_confidence)
    try:
        with quiet_native_stderr():
            return vision.HandLandmarker.create_from_options(opts)
    except (RuntimeError, ValueError) as e:
        msg = str(e).splitlines()[0] if str(e) else type(e).__name__
        raise PandoraError(f"{model}: MediaPipe cannot load this hand model ({msg}); "
                           "use a hand_landmarker.task or run `pandora-data models`") from None


def to_mp_image(rgb: np.ndarray) -> Any:
    import mediapipe as mp

    return mp.Image(image_format=mp.ImageFormat.SRGB, data=np.ascontiguousarray(rgb))


def detect_segment(video: Path | str, model: Path | str, start: int = 0, stop: int | None = None,
                   min_confidence: float = DEFAULT_MIN_CONFIDENCE,
                   progress: Callable[[int], None] | None = None) -> RawDetections:
    """Runs HandLandmarker over decoded frames ``[start, stop)`` of ``video``, streaming.

    Args:
        progress: called with the number of frames done since the last call, every few frames.
    """
    info = vframes.probe(video)
    w, h = info.width, info.height
    fidx: list[int] = []
    times: list[float] = []
    count: list[int] = []
    px: list[np.ndarray] = []
    zs: list[np.ndarray] = []
    world: list[np.ndarray] = []
    score: list[float] = []
    detect_s = 0.0
    last_ms = -1
    pending = 0
    lm = create_landmarker(Path(model), min_confidence)
    try:
        for i, t, rgb in vframes.prefetch(vframes.iter_frames(video, start=start, stop=stop)):
            ms = max(int(round(t * _MS_PER_S)), last_ms + 1)  # MediaPipe needs strictly increasing
            last_ms = ms
            image = to_mp_image(rgb)
            t0 = time.perf_counter()
            res = lm.detect_for_video(image, ms)
            detect_s += time.perf_counter() - t0
            fidx.append(i)
            times.append(t)
            count.append(len(res.hand_landmarks))
            for lms, wlms, hd in zip(res.hand_landmarks, res.hand_world_landmarks,
                                     res.handedness, strict=True):
                a = np.array([(p.x, p.y, p.z) for p in lms], np.float32)
                px.append(a[:, :2] * np.array([w, h], np.float32))
                zs.append(a[:, 2])
                world.append(np.array([(p.x, p.y, p.z) for p in wlms], np.float32))
                score.append(hd[0].score if hd else 0.0)
            pending += 1
            if progress is not None and pending >= _PROGRESS_BATCH:
                progress(pending)
                pending = 0
    finally:
        with quiet_native_stderr():
            lm.close()
    if progress is not None and pending:
        progress(pending)
    m = len(px)
    return RawDetections(
        frame_index=np.asarray(fidx, np.int64), timestamp=np.asarray(times, np.float64),
        count=np.asarray(count, np.int64),
        px=np.stack(px) if m else np.zeros((0, NUM_LANDMARKS, 2), np.float32),
        z=np.stack(zs) if m else np.zeros((0, NUM_LANDMARKS), np.float32),
        world=np.stack(world) if m else np.zeros((0, NUM_LANDMARKS, 3), np.float32),
        score=np.asarray(score, np.float32), detect_s=detect_s, width=w, height=h)


_worker_queue: Any = None


def _init_worker(q: Any) -> None:
    global _worker_queue
    _worker_queue = q
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")


def _worker(video: str, model: str, start: int, stop: int, min_conf: float) -> RawDetections:
    q = _worker_queue
    return detect_segment(video, model, start, stop, min_conf,
                          progress=(lambda n: q.put(n)) if q is not None else None)


def segments(n_frames: int, jobs: int) -> list[tuple[int, int]]:
    """Splits ``n_frames`` into ``jobs`` contiguous [start, stop) ranges of near-equal length."""
    jobs = max(1, min(jobs, n_frames))
    edges = np.linspace(0, n_frames, jobs + 1).round().astype(int)
    return [(int(a), int(b)) for a, b in zip(edges[:-1], edges[1:], strict=True) if b > a]


def detect_parallel(video: Path, model: Path, jobs: int, min_conf: float,
                    progress: Callable[[int], None], n_frames: int | None = None
                    ) -> RawDetections:
    """Detects ``jobs`` contiguous segments in as many processes and concatenates them in order."""
    n = n_frames if n_frames is not None else vframes.count_frames(video)
    segs = segments(n, jobs)
    ctx = mp.get_context("spawn")
    q = ctx.Queue()

    def drain() -> None:
        while True:
            try:
                progress(q.get_nowait())
            except queue_mod.Empty:
                return

    with ProcessPoolExecutor(max_workers=len(segs), mp_context=ctx, initializer=_init_worker,
                             initargs=(q,)) as pool:
        futs = [pool.submit(_worker, str(video), str(model), a, b, min_conf) for a, b in segs]
        pending = set(futs)
        while pending:
            done, pending = wait(pending, timeout=_POLL_S, return_when=FIRST_EXCEPTION)
            drain()
            for f in done:
                if f.exception() is not None:
                    for p in pending:
                        p.cancel()
                    raise f.exception()
        drain()
    return RawDetections.concat([f.result() for f in futs])


# -- labelling, gaps, smoothing ----------------------------------------------------------------

@dataclass
class TrackResult:
    sides: dict[str, vhands.SideArrays]
    frames_with_hands: dict[str, int]
    frames_with_hands_present: dict[str, int]
    gaps: dict[str, dict[str, int]]
    assignment: dict[str, int]


def label_tracks(raw: RawDetections, max_gap: int, smoothing: vhands.OneEuroParams | None,
                 palm_facing_camera: bool = False) -> TrackResult:
    """Left/right labels by geometry + motion, gap filling and optional smoothing."""
    n = len(raw.frame_index)
    assignment = vhands.assign_sides(raw.per_frame(), raw.frame_index, palm_facing_camera)
    sides = {s: vhands.SideArrays.empty(n) for s in HAND_SIDES}
    detected = np.zeros(n, np.int64)
    for i, out in enumerate(assignment.sides):
        for s, d in out.items():
            if d is not None:
                sides[s].set(i, d)
                detected[i] += 1
    gaps: dict[str, dict[str, int]] = {}
    for s, arr in sides.items():
        missing_runs = vhands.true_runs(~arr.present)
        g, f = vhands.fill_gaps(arr, max_gap)
        gaps[s] = {"gaps": len(missing_runs), "gaps_filled": g, "frames_filled": f,
                   "frames_missing": int((~arr.present).sum())}
        if smoothing is not None:
            vhands.smooth(arr, raw.timestamp, smoothing)
    present = sum(arr.present.astype(np.int64) for arr in sides.values())
    return TrackResult(
        sides=sides,
        frames_with_hands={str(k): int((detected == k).sum()) for k in range(NUM_HANDS + 1)},
        frames_with_hands_present={str(k): int((present == k).sum()) for k in range(NUM_HANDS + 1)},
        gaps=gaps, assignment={"tracklets": assignment.tracklets,
                               "duplicates_dropped": assignment.duplicates,
                               "against_own_chirality": assignment.against_chirality,
                               "side_conflicts_dropped": assignment.conflicts})


def hands_columns(raw: RawDetections, res: TrackResult) -> dict[str, np.ndarray]:
    """The hands.parquet columns (see :mod:`pandora_data.tables`)."""
    cols: dict[str, np.ndarray] = {"frame_index": raw.frame_index, "timestamp": raw.timestamp}
    for s in HAND_SIDES:
        a = res.sides[s]
        cols[f"{s}.present"] = a.present
        cols[f"{s}.filled"] = a.filled
        cols[f"{s}.score"] = a.score.astype(np.float32)
        cols[f"{s}.landmarks_px"] = a.px.astype(np.float32)
        cols[f"{s}.landmarks_z"] = a.z.astype(np.float32)
        cols[f"{s}.world"] = a.world.astype(np.float32)
    return cols


# -- the stage ----------------------------------------------------------------------------------

def _smoothing(ctx: StageContext) -> vhands.OneEuroParams | None:
    if not ctx.flag("track.smooth", True):
        return None
    return vhands.OneEuroParams(
        min_cutoff=float(ctx.opt("track.min_cutoff", vhands.DEFAULT_MIN_CUTOFF_HZ)),
        beta=float(ctx.opt("track.beta", vhands.DEFAULT_BETA)))


def _model(ctx: StageContext, log: Callable[[str], None]) -> vmodels.ModelInfo:
    task = ctx.opt("track.model")
    return vmodels.provision(task=Path(task) if task else None, log=log)


def _video(ctx: StageContext) -> Path:
    v = ctx.wd.video()
    # A path that does not exist makes the runner say "run the earlier stages first".
    return v if v is not None else ctx.wd.video_path("mp4")


def _inputs(ctx: StageContext) -> dict[str, Path | None]:
    return {"video": _video(ctx), "model": _model(ctx, lambda _m: None).path}


def _params(ctx: StageContext) -> dict[str, Any]:
    sm = _smoothing(ctx)
    return {
        "max_gap_frames": int(ctx.opt("track.max_gap_frames", DEFAULT_MAX_GAP_FRAMES)),
        "smooth": sm.as_dict() if sm else None,
        "palm_facing_camera": ctx.flag("track.palm_facing_camera", False),
        "min_confidence": float(ctx.opt("track.min_confidence", DEFAULT_MIN_CONFIDENCE)),
        "jobs": int(ctx.opt("track.jobs", 1)),  # segment starts reset MediaPipe's tracking
        "num_hands": NUM_HANDS,
    }


def run(ctx: StageContext) -> dict[str, Any]:
    t_start = time.perf_counter()
    video = _video(ctx)
    info = vframes.probe(video)
    model = _model(ctx, ctx.log)
    p = _params(ctx)
    jobs = max(1, p["jobs"])
    estimate = int(round(info.duration * info.fps)) or None

    def progress(k: int) -> None:
        ctx.progress("frames", None, k)

    ctx.progress("frames", estimate, 0)
    if jobs == 1:
        raw = detect_segment(video, model.path, min_confidence=p["min_confidence"],
                             progress=progress)
    else:
        n = vframes.count_frames(video)
        ctx.progress("frames", n, 0)
        raw = detect_parallel(video, model.path, jobs, p["min_confidence"], progress, n)
    t_detect = time.perf_counter() - t_start
    n = len(raw.frame_index)
    if n == 0 or int(raw.count.sum()) == 0:
        raise StageError(f"{video}: no hands found in any of {n} decoded frames; track needs a "
                         "video where the pianist's hands are visible")
    smoothing = _smoothing(ctx)
    res = label_tracks(raw, p["max_gap_frames"], smoothing, p["palm_facing_camera"])
    span = float(raw.timestamp[-1] - raw.timestamp[0]) if n > 1 else 0.0
    fps_video = (n - 1) / span if span > 0 else info.fps
    meta = {"width": raw.width, "height": raw.height, "fps": fps_video, "model": model.report(),
            "smoothing": smoothing.as_dict() if smoothing else None,
            "absent": "NaN landmarks, score 0"}
    write_table(ctx.wd.hands, hands_columns(raw, res), meta=meta)
    total_s = time.perf_counter() - t_start
    share2 = res.frames_with_hands["2"] / n
    ctx.log(f"track: {n} frames, two hands detected in {share2:.1%}, {n / total_s:.1f} frames/s")
    return {
        "frames": n,
        "frames_with_hands": res.frames_with_hands,
        "frames_with_hands_present": res.frames_with_hands_present,
        "fps": round(n / total_s, 2),
        "detect_fps": round(n / raw.detect_s, 2) if raw.detect_s > 0 else None,
        "detect_wall_s": round(t_detect, 3),
        "jobs": jobs,
        "video": {**info.as_dict(), "path": str(video), "fps_decoded": fps_video},
        "model": model.report(),
        "gaps": res.gaps,
        "max_gap_frames": p["max_gap_frames"],
        "assignment": res.assignment,
        "handedness": ("chirality, back of hand towards camera" if not p["palm_facing_camera"]
                       else "chirality, palm towards camera") + ", per nearest-centroid tracklet",
        "smoothing": smoothing.as_dict() if smoothing else None,
    }


STAGE = StageSpec(
    name="track",
    run=run,
    inputs=_inputs,
    outputs=lambda ctx: [ctx.wd.hands],
    params=_params,
    applies=lambda song: not song.midi_only,
)
