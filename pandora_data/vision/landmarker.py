"""MediaPipe Tasks HandLandmarker over decoded video frames, in one process or several.

Frames stream from PyAV (:mod:`pandora_data.vision.frames`); MediaPipe gets strictly increasing
millisecond timestamps taken from the decoded frames (VIDEO mode, two hands). For parallel
detection the video is cut into contiguous segments, each detected by its own process with its own
landmarker, and the results are concatenated in frame order (each segment start resets
MediaPipe's tracking, which is why ``track.jobs`` is part of the track stage's params).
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

from pandora_data.errors import PandoraError
from pandora_data.tables import NUM_LANDMARKS
from pandora_data.vision import frames as vframes
from pandora_data.vision import hands as vhands

NUM_HANDS = 2
DEFAULT_MIN_CONFIDENCE = 0.5
_PROGRESS_BATCH = 25  # frames between progress updates
_POLL_S = 0.2  # how often the parent forwards worker progress
_MS_PER_S = 1000.0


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

