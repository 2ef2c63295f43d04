"""Where a song's files come from: yt-dlp and HTTP(S) downloads, local copies, robopianist's MIDI,
and the video's audio track as a WAV (the fetch stage's algorithms, :mod:`pandora_data.stages.fetch`).

Video URLs go through yt-dlp's Python API (YouTube, DASH manifests, plain HTTP(S) files alike) with
a format choice capped at a maximum height that needs no ffmpeg merge: the best single file
holding audio and video, else the best video-only file, else the smallest one. A socket timeout
and bounded retries make a dead host fail in seconds with one line. MIDI URLs are plain HTTP(S)
GETs (httpx); ``robopianist:<path>`` names a MIDI file shipped in the robopianist package
(``robopianist/music/data/<path>``); ``music21:<path>`` a score of music21's bundled corpus,
written as two-hand piano MIDI by :mod:`pandora_data.music.corpus`.
"""

from __future__ import annotations

import contextlib
import os
import re
import shutil
import struct
import tempfile
import time
from pathlib import Path
from typing import Any

import av
import numpy as np

from pandora_data.errors import PandoraError, StageError
from pandora_data.manifest import MUSIC21_SCHEME, ROBOPIANIST_SCHEME, is_url
from pandora_data.vision import frames as vframes
from pandora_data.workdir import SongDir, atomic_path, file_hash, write_bytes, write_json

AUDIO_RATE_HZ = 22050
_RETRY_SLEEP_S = 0.5  # between bounded retries; short so a dead source fails in seconds
_MIDI_MAGIC = b"MThd"
_MAX_MIDI_BYTES = 50 << 20  # no real MIDI file is this big; guards against a wrong URL
_MAX_ERROR_CHARS = 300
_ANSI_RE = re.compile(r"\x1b\[[0-9;]*m")
_COPY_CHUNK_BYTES = 1 << 20
# WAV, IEEE float (format tag 3), written as a stream: header sizes are patched at the end.
_WAVE_FORMAT_IEEE_FLOAT = 3
_FLOAT_BYTES = 4
_FMT_CHUNK_BYTES = 18  # non-PCM fmt chunk carries cbSize = 0
_FACT_CHUNK_BYTES = 4
_RIFF_SIZE_OFFSET = 4
_FACT_VALUE_OFFSET = 12 + 8 + _FMT_CHUNK_BYTES + 8
_DATA_SIZE_OFFSET = _FACT_VALUE_OFFSET + _FACT_CHUNK_BYTES + 4

# -- MIDI ---------------------------------------------------------------------------------------

def robopianist_midi(name: str) -> Path:
    """Resolves ``robopianist:<relative path>`` inside the installed robopianist's music data."""
    import robopianist

    rel = name[len(ROBOPIANIST_SCHEME):] if name.startswith(ROBOPIANIST_SCHEME) else name
    root = Path(robopianist.__file__).parent / "music" / "data"
    p = (root / rel).resolve()
    if root.resolve() not in p.parents or not p.is_file():
        shipped = sorted(str(q.relative_to(root)) for q in root.rglob("*.mid"))
        raise PandoraError(f"midi {name!r}: no such file in robopianist/music/data; shipped: "
                           f"{', '.join(shipped) or 'none'}")
    return p


def _midi_input(song_midi: str | None) -> Path | None:
    if song_midi is None or is_url(song_midi):
        return None
    if song_midi.startswith(ROBOPIANIST_SCHEME):
        return robopianist_midi(song_midi)
    if song_midi.startswith(MUSIC21_SCHEME):
        from pandora_data.music import corpus

        return corpus.score_file(song_midi)  # hashed as the input: a new encoding refetches
    return Path(song_midi)


def _check_midi(data: bytes, where: str) -> None:
    if not data.startswith(_MIDI_MAGIC):
        raise StageError(f"{where}: not a MIDI file (no 'MThd' header); give a .mid file")


def http_get(url: str, timeout_s: float, retries: int, max_bytes: int = _MAX_MIDI_BYTES) -> bytes:
    """GETs a small file with a timeout and bounded retries on connection errors and 5xx.

    Raises:
        StageError: one line naming the URL and the last error.
    """
    import httpx

    last = ""
    for attempt in range(retries + 1):
        try:
            with httpx.Client(timeout=timeout_s, follow_redirects=True) as client:
                r = client.get(url)
            if r.status_code >= 500:
                last = f"HTTP {r.status_code}"
            elif r.status_code >= 400:
                raise StageError(f"{url}: HTTP {r.status_code}; check the URL")
            elif len(r.content) > max_bytes:
                raise StageError(f"{url}: {len(r.content)} bytes is too large for a MIDI file")
            else:
                return r.content
        except httpx.HTTPError as e:
            last = str(e) or type(e).__name__
        if attempt < retries:
            time.sleep(_RETRY_SLEEP_S)
    raise StageError(f"{url}: cannot download ({last}) after {retries + 1} tries; check the URL "
                     "and the network")


def fetch_midi(source: str, dest: Path, timeout_s: float, retries: int) -> dict[str, Any]:
    """Fetches the song's MIDI (URL, path or ``robopianist:``) to ``dest``; returns its report."""
    corpus_info = None
    if is_url(source):
        data = http_get(source, timeout_s, retries)
        resolved = source
    elif source.startswith(MUSIC21_SCHEME):
        from pandora_data.music import corpus

        resolved = str(corpus.score_file(source))
        data, corpus_info = corpus.piece_midi(source)
    else:
        p = _midi_input(source)
        assert p is not None
        if not p.is_file():
            raise StageError(f"midi {source}: file not found")
        data = p.read_bytes()
        resolved = str(p)
    _check_midi(data, source)
    write_bytes(dest, data)
    out = {"source": source, "resolved": resolved, "path": str(dest), "hash": file_hash(dest),
           "size_bytes": len(data)}
    if corpus_info is not None:
        out["corpus"] = corpus_info  # hands, tempo, fermatas: what was made of the score
    return out


# -- video --------------------------------------------------------------------------------------

class _YdlLogger:
    """Routes yt-dlp's messages: errors are kept for the one-line failure, the rest is dropped."""

    def __init__(self) -> None:
        self.errors: list[str] = []

    def debug(self, msg: str) -> None:
        pass

    def info(self, msg: str) -> None:
        pass

    def warning(self, msg: str) -> None:
        pass

    def error(self, msg: str) -> None:
        self.errors.append(msg)


def _one_line(msg: str) -> str:
    msg = _ANSI_RE.sub("", msg).strip()
    msg = msg.splitlines()[0] if msg else "unknown error"
    msg = re.sub(r"^ERROR:\s*", "", msg)
    msg = msg.split(" (caused by ")[0]  # yt-dlp repeats the cause verbatim
    return msg[:_MAX_ERROR_CHARS]


def format_selector(max_height: int) -> str:
    """yt-dlp format spec: one file (no merge), at most ``max_height`` px tall.

    Best file with audio and video under the cap, else best video-only under the cap, else the
    smallest video. ``<=?`` keeps formats whose height is unknown (plain files).
    """
    h = int(max_height)
    return f"b[height<=?{h}]/bv*[height<=?{h}]/wv*/w"


def ydl_download(url: str, folder: Path, max_height: int, timeout_s: float, retries: int
                 ) -> tuple[Path, dict[str, Any]]:
    """Downloads one video with yt-dlp into ``folder``; returns (file, sanitized info dict).

    Raises:
        StageError: one line when the URL cannot be fetched.
    """
    import yt_dlp

    def sleep(n: int) -> float:  # yt-dlp calls it as sleep(n=attempt)
        del n
        return _RETRY_SLEEP_S

    logger = _YdlLogger()
    opts: dict[str, Any] = {
        "format": format_selector(max_height),
        "outtmpl": {"default": str(folder / "video.%(ext)s")},
        "socket_timeout": float(timeout_s),
        "retries": int(retries), "fragment_retries": int(retries),
        "extractor_retries": int(retries), "file_access_retries": int(retries),
        "retry_sleep_functions": {"http": sleep, "fragment": sleep, "extractor": sleep},
        "quiet": True, "no_warnings": True, "noprogress": True, "noplaylist": True,
        "logger": logger, "fixup": "never", "postprocessors": [], "overwrites": True,
        "continuedl": False, "cachedir": False, "color": {"stderr": "never", "stdout": "never"},
    }
    try:
        with yt_dlp.YoutubeDL(opts) as ydl:
            info = ydl.extract_info(url, download=True)
            info = ydl.sanitize_info(info)
    except yt_dlp.utils.YoutubeDLError as e:
        why = _one_line(logger.errors[-1] if logger.errors else str(e))
        raise StageError(f"{url}: cannot fetch the video ({why}); check the URL and the network"
                         ) from None
    if info.get("_type") == "playlist":
        entries = [e for e in info.get("entries") or [] if e]
        if not entries:
            raise StageError(f"{url}: a playlist with no downloadable video; give a video URL")
        info = entries[0]
    files = [Path(d["filepath"]) for d in info.get("requested_downloads") or []
             if d.get("filepath")]
    files = [f for f in files if f.is_file()] or sorted(folder.glob("video.*"))
    if not files:
        raise StageError(f"{url}: yt-dlp downloaded no file; try another --max-height or URL")
    return files[0], info


def _copy_local(src: Path, dest: Path) -> None:
    with atomic_path(dest) as tmp, open(src, "rb") as fi, open(tmp, "wb") as fo:
        shutil.copyfileobj(fi, fo, _COPY_CHUNK_BYTES)


def _local_info(src: Path, vinfo: vframes.VideoInfo) -> dict[str, Any]:
    """The stand-in for yt-dlp's info JSON of a local file."""
    return {"id": src.stem, "title": src.stem, "extractor": "local", "webpage_url": str(src),
            "ext": src.suffix.lstrip(".").lower(), "width": vinfo.width, "height": vinfo.height,
            "fps": vinfo.fps, "duration": vinfo.duration, "vcodec": vinfo.codec,
            "filesize": src.stat().st_size}


def _ext_of(p: Path) -> str:
    return p.suffix.lstrip(".").lower() or "video"


def _remove_other_videos(wd: SongDir, keep: Path) -> None:
    for p in wd.source_dir.glob("video.*"):
        if p != keep and p != wd.video_info and not p.name.startswith("."):
            p.unlink()


# -- audio --------------------------------------------------------------------------------------

def _wav_header(rate: int, n_samples: int) -> bytes:
    data_bytes = n_samples * _FLOAT_BYTES
    riff = 4 + (8 + _FMT_CHUNK_BYTES) + (8 + _FACT_CHUNK_BYTES) + (8 + data_bytes)
    return b"".join([
        b"RIFF", struct.pack("<I", riff), b"WAVE",
        b"fmt ", struct.pack("<IHHIIHHH", _FMT_CHUNK_BYTES, _WAVE_FORMAT_IEEE_FLOAT, 1, rate,
                             rate * _FLOAT_BYTES, _FLOAT_BYTES, 8 * _FLOAT_BYTES, 0),
        b"fact", struct.pack("<II", _FACT_CHUNK_BYTES, n_samples),
        b"data", struct.pack("<I", data_bytes),
    ])


def extract_audio(video: Path, dest: Path, rate: int = AUDIO_RATE_HZ) -> dict[str, Any] | None:
    """Decodes the first audio stream to a mono float32 WAV, streaming (PyAV).

    Sample 0 is at the container's start, the clock of the frame timestamps in
    :func:`pandora_data.vision.frames.iter_frames`: leading silence is padded, a lead-in before it
    is cut.

    Returns:
        The audio report, or None when the video has no audio stream.

    Raises:
        StageError: the audio stream cannot be decoded at all.
    """
    c = av.open(str(video))
    try:
        if not c.streams.audio:
            return None
        stream = c.streams.audio[0]
        start = vframes.container_start_s(c) or 0.0
        resampler = av.AudioResampler(format="flt", layout="mono", rate=rate)
        n = 0
        skip = 0  # samples still to drop (audio that starts before the container clock's 0)
        with atomic_path(dest) as tmp, open(tmp, "wb") as f:
            f.write(_wav_header(rate, 0))

            def put(x: np.ndarray) -> None:
                nonlocal n, skip
                if skip:
                    cut = min(skip, len(x))
                    x, skip = x[cut:], skip - cut
                f.write(np.ascontiguousarray(x, "<f4").tobytes())
                n += len(x)

            first = True
            try:
                for frame in c.decode(stream):
                    if first:
                        first = False
                        if frame.pts is not None and frame.time_base is not None:
                            lead = float(frame.pts * frame.time_base) - start
                            if lead > 0:
                                put(np.zeros(int(round(lead * rate)), np.float32))
                            else:
                                skip = int(round(-lead * rate))
                    for out in resampler.resample(frame):
                        put(out.to_ndarray().reshape(-1))
                for out in resampler.resample(None):
                    put(out.to_ndarray().reshape(-1))
            except av.error.FFmpegError as e:
                if n == 0:
                    raise StageError(f"{video}: audio track cannot be decoded ({_one_line(str(e))})"
                                     ) from None
            f.seek(0)
            f.write(_wav_header(rate, n))
    finally:
        c.close()
    return {"path": str(dest), "hash": file_hash(dest), "sample_rate": rate, "samples": n,
            "duration_s": round(n / rate, 4), "codec": stream.codec_context.name}


def fetch_video(source: str, wd: SongDir, max_height: int, timeout_s: float, retries: int,
                log: Any = print) -> dict[str, Any]:
    """Fetches the video and its audio into ``wd``; returns the report's ``video`` section."""
    wd.source_dir.mkdir(parents=True, exist_ok=True)
    scratch = wd.scratch("fetch")
    with tempfile.TemporaryDirectory(prefix=".tmp-", dir=scratch) as tmpdir:
        if is_url(source):
            log(f"fetch: downloading {source} (<= {max_height}p)")
            got, info = ydl_download(source, Path(tmpdir), max_height, timeout_s, retries)
            vinfo = vframes.probe(got)  # a download that is no video fails here, not downstream
            dest = wd.video_path(_ext_of(got))
            os.replace(got, dest)
            kind = "url"
        else:
            src = Path(source)
            vinfo = vframes.probe(src)
            dest = wd.video_path(_ext_of(src))
            _copy_local(src, dest)
            info = _local_info(src, vinfo)
            kind = "path"
    with contextlib.suppress(OSError):  # leave no empty scratch folders behind
        scratch.rmdir()
        scratch.parent.rmdir()
    _remove_other_videos(wd, dest)
    whole = vframes.completeness(dest)
    if whole.truncated:
        dest.unlink()  # a cut file must not pass for the video at the next run
        raise StageError(f"{source}: the video is truncated: it {whole.describe()}; download it "
                         "again (or re-encode it whole) and re-run with --force")
    audio: dict[str, Any] | None = None
    if vinfo.has_audio:
        audio = extract_audio(dest, wd.audio)
    if audio is None and wd.audio.exists():
        wd.audio.unlink()  # a stale track of an earlier source must not pass for this one's
    chosen = {
        "kind": kind, "format_id": info.get("format_id"), "format": info.get("format"),
        "width": vinfo.width, "height": vinfo.height, "ext": _ext_of(dest), "fps": vinfo.fps,
        "duration_s": vinfo.duration, "vcodec": vinfo.codec, "has_audio": audio is not None,
        "max_height": max_height if kind == "url" else None,
        "completeness": whole.as_dict(),
    }
    info["pandora"] = chosen
    write_json(wd.video_info, info)
    return {"source": source, "path": str(dest), "hash": file_hash(dest),
            "size_bytes": dest.stat().st_size, "extractor": info.get("extractor"),
            **chosen, "audio": audio}
