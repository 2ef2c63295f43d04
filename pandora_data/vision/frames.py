"""Video decoding with PyAV as a stream: probe, frame iteration with decoded timestamps, counting.

Frames are decoded one at a time and yielded as RGB arrays, so a video never sits in memory whole.
Timestamps come from each decoded frame's presentation time (container metadata such as frame
counts is often wrong, e.g. for WMV), relative to the container's start time, the clock that the
fetched audio track (``audio.wav``) shares.
"""

from __future__ import annotations

import queue
import threading
from collections.abc import Iterator
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path

import av
import numpy as np

from pandora_data.errors import StageError

_FALLBACK_FPS = 30.0  # only when a stream declares no rate at all and no timestamps are usable
DEFAULT_PREFETCH_FRAMES = 8  # decoded frames buffered ahead of the consumer (bounded memory)
_PUT_POLL_S = 0.1
# A video counts as truncated when its packets stop this far short of the declared length: more
# than _TRUNCATED_MIN_S and more than _TRUNCATED_SHARE of it (container/stream durations of whole
# files differ by a frame or a pre-roll, well under both).
_TRUNCATED_MIN_S = 1.0
_TRUNCATED_SHARE = 0.05


@dataclass(frozen=True)
class VideoInfo:
    """What a video stream declares.

    Attributes:
        width, height: frame size (px).
        fps: the stream's average frame rate (frames/s).
        duration: container duration (s), 0 when unknown.
        codec: the video codec name.
        has_audio: whether the container has an audio stream.
    """

    width: int
    height: int
    fps: float
    duration: float
    codec: str = ""
    has_audio: bool = False

    def as_dict(self) -> dict[str, object]:
        return {"width": self.width, "height": self.height, "fps": self.fps,
                "duration": self.duration, "codec": self.codec, "has_audio": self.has_audio}


def _open(path: Path | str) -> av.container.InputContainer:
    p = Path(path)
    if not p.is_file():
        raise StageError(f"{p}: video not found")
    if p.stat().st_size == 0:
        raise StageError(f"{p}: video file is empty (0 bytes); fetch it again with --force")
    try:
        c = av.open(str(p))
    except (av.error.FFmpegError, OSError, UnicodeDecodeError) as e:
        raise StageError(f"{p}: not a readable video ({_why(e)}); check the file or re-fetch it"
                         ) from None
    if not c.streams.video:
        c.close()
        raise StageError(f"{p}: has no video stream; give a video file")
    return c


def _why(e: Exception) -> str:
    return str(e).splitlines()[0] if str(e) else type(e).__name__


def _rate(stream: av.video.stream.VideoStream) -> float:
    for r in (stream.average_rate, stream.guessed_rate, stream.base_rate):
        if r:
            return float(r)
    return _FALLBACK_FPS


def probe(path: Path | str) -> VideoInfo:
    """Reads the stream header of a video.

    Raises:
        StageError: missing, empty or unreadable file, or no video stream.
    """
    c = _open(path)
    try:
        s = c.streams.video[0]
        duration = float(c.duration / av.time_base) if c.duration else 0.0
        return VideoInfo(width=int(s.codec_context.width), height=int(s.codec_context.height),
                         fps=_rate(s), duration=duration, codec=s.codec_context.name or "",
                         has_audio=bool(c.streams.audio))
    finally:
        c.close()


@dataclass(frozen=True)
class Completeness:
    """How much of its declared length a video file holds (from its packets, no decoding).

    Attributes:
        declared_s: the video stream's declared duration (else the container's), s; 0 unknown.
        declared_frames: the stream's declared frame count, 0 when unknown.
        packets: video packets with data in the file.
        covered_s: end of the last packet (pts + one frame period) from the stream start, s.
        truncated: whether the packets stop clearly short of the declared length.
    """

    declared_s: float
    declared_frames: int
    packets: int
    covered_s: float
    truncated: bool

    def as_dict(self) -> dict[str, object]:
        return {"declared_s": round(self.declared_s, 4), "declared_frames": self.declared_frames,
                "packets": self.packets, "covered_s": round(self.covered_s, 4),
                "truncated": self.truncated}

    def describe(self) -> str:
        frames = (f", {self.packets} of {self.declared_frames} frames"
                  if self.declared_frames else "")
        return f"holds {self.covered_s:.1f} s of its declared {self.declared_s:.1f} s{frames}"


def completeness(path: Path | str) -> Completeness:
    """Compares a video's packets with its declared duration and frame count (demux only, fast):
    a half-downloaded or cut file decodes fewer frames than it claims, silently.

    Raises:
        StageError: unreadable file or no video stream.
    """
    c = _open(path)
    try:
        s = c.streams.video[0]
        rate = _rate(s)
        declared = 0.0
        if s.duration and s.time_base:
            declared = float(s.duration * s.time_base)
        elif c.duration:
            declared = float(c.duration / av.time_base)
        start = float(s.start_time * s.time_base) if s.start_time is not None and s.time_base \
            else 0.0
        n, end = 0, 0.0
        try:
            for pk in c.demux(s):
                if pk.size == 0:
                    continue
                n += 1
                if pk.pts is not None and pk.time_base is not None:
                    end = max(end, float(pk.pts * pk.time_base) - start + 1.0 / rate)
        except av.error.FFmpegError:
            pass  # a damaged tail: what was read so far is what the file holds
        if end == 0.0:
            end = n / rate
        frames = int(s.frames or 0)
        short_s = declared - end
        short_frames = frames - n if frames else 0
        truncated = (
            (declared > 0 and short_s > max(_TRUNCATED_MIN_S, _TRUNCATED_SHARE * declared))
            or (frames > 0 and short_frames > max(_TRUNCATED_MIN_S * rate, _TRUNCATED_SHARE
                                                   * frames))
        )
        return Completeness(declared, frames, n, end, bool(truncated))
    finally:
        c.close()


def iter_frames(path: Path | str, stride: int = 1, start: int = 0, stop: int | None = None
                ) -> Iterator[tuple[int, float, np.ndarray]]:
    """Streams decoded frames.

    Args:
        path: the video file.
        stride: yield every ``stride``-th decoded frame (indices still count every frame).
        start: first decoded frame index to yield.
        stop: decoded frame index to stop before (None = to the end).

    Yields:
        ``(frame_index, timestamp_s, rgb)`` with ``rgb`` a (height, width, 3) uint8 array and
        ``timestamp_s`` the presentation time in seconds from the first frame.

    Raises:
        StageError: unreadable file, or the stream decodes no frame at all.
    """
    if stride < 1:
        raise ValueError(f"stride must be >= 1, got {stride}")
    c = _open(path)
    p = Path(path)
    try:
        s = c.streams.video[0]
        s.thread_type = "AUTO"  # frame/slice threads inside FFmpeg; output order is unchanged
        rate = _rate(s)
        # The container's start is the common clock of video and audio (fetch writes the WAV on
        # it), so t=0 s is the container start, not necessarily the first video frame.
        t0 = container_start_s(c)
        last_t = -np.inf
        i = -1
        try:
            for frame in c.decode(s):
                i += 1
                t = _frame_time(frame, i, rate)
                if t0 is None:
                    t0 = t
                t -= t0
                # Broken timestamps (repeats, jumps back) would break MediaPipe's strictly
                # increasing clock; fall back to a step of one frame period.
                if t <= last_t:
                    t = last_t + 1.0 / rate
                last_t = t
                if stop is not None and i >= stop:
                    break
                if i < start or (i - start) % stride:
                    continue
                yield i, t, frame.to_ndarray(format="rgb24")
        except av.error.FFmpegError as e:
            if i < 0:
                raise StageError(f"{p}: decodes no frame ({_why(e)}); the file is damaged or "
                                 "not a video") from None
            # A damaged tail: keep what decoded, like every player does.
            return
        if i < 0:
            raise StageError(f"{p}: decodes no frame; the file is damaged or not a video")
    finally:
        c.close()


def container_start_s(c: av.container.InputContainer) -> float | None:
    """The container's start time (s), or None when it declares none."""
    return float(c.start_time / av.time_base) if c.start_time is not None else None


def _frame_time(frame: av.VideoFrame, index: int, rate: float) -> float:
    if frame.pts is not None and frame.time_base is not None:
        return float(Fraction(frame.pts) * frame.time_base)
    return index / rate


class _Failure:
    def __init__(self, exc: BaseException) -> None:
        self.exc = exc


_DONE = object()


def prefetch(frames: Iterator[tuple[int, float, np.ndarray]],
             depth: int = DEFAULT_PREFETCH_FRAMES) -> Iterator[tuple[int, float, np.ndarray]]:
    """Decodes ahead in a background thread, at most ``depth`` frames, so that decoding overlaps
    the consumer's work (FFmpeg and MediaPipe both release the GIL). Errors are re-raised here.
    """
    q: queue.Queue = queue.Queue(maxsize=max(1, depth))
    stop = threading.Event()

    def put(item: object) -> bool:
        while not stop.is_set():
            try:
                q.put(item, timeout=_PUT_POLL_S)
                return True
            except queue.Full:
                continue
        return False

    def work() -> None:
        try:
            for item in frames:
                if not put(item):
                    return
            put(_DONE)
        except BaseException as e:  # noqa: BLE001 - handed to the consumer thread
            put(_Failure(e))
        finally:
            close = getattr(frames, "close", None)
            if close is not None:
                close()

    th = threading.Thread(target=work, name="frame-prefetch", daemon=True)
    th.start()
    try:
        while True:
            item = q.get()
            if item is _DONE:
                return
            if isinstance(item, _Failure):
                raise item.exc
            yield item
    finally:
        stop.set()
        th.join()


def count_frames(path: Path | str) -> int:
    """Number of decoded frames (decodes the whole stream; metadata counts are unreliable)."""
    c = _open(path)
    n = 0
    try:
        s = c.streams.video[0]
        s.thread_type = "AUTO"
        try:
            for _ in c.decode(s):
                n += 1
        except av.error.FFmpegError as e:
            if n == 0:
                raise StageError(f"{Path(path)}: decodes no frame ({_why(e)})") from None
    finally:
        c.close()
    if n == 0:
        raise StageError(f"{Path(path)}: decodes no frame; the file is damaged or not a video")
    return n
