"""fetch: local files, loopback HTTP (plain mp4 + DASH with two heights), MIDI sources, errors."""

from __future__ import annotations

import functools
import http.server
import json
import socket
import threading
import time
from collections.abc import Iterator
from fractions import Fraction
from pathlib import Path

import av
import numpy as np
import pytest
import scipy.io.wavfile

from pandora_data import runner, sources
from pandora_data.errors import PandoraError, StageError
from pandora_data.manifest import Song
from pandora_data.runner import StageContext
from pandora_data.stages import fetch
from pandora_data.workdir import SongDir

FPS = 10
N_FRAMES = 12
AUDIO_IN_RATE = 16000
TONE_HZ = 440.0
MIDI_BYTES = (b"MThd\x00\x00\x00\x06\x00\x00\x00\x01\x01\xe0"
              b"MTrk\x00\x00\x00\x0c\x00\x90\x3c\x40\x60\x80\x3c\x00\x00\xff\x2f\x00")


def make_mp4(path: Path, width: int = 64, height: int = 48, audio: bool = True,
             n_frames: int = N_FRAMES) -> Path:
    """A tiny h264 (+ AAC tone) mp4 made with PyAV."""
    with av.open(str(path), "w") as c:
        vs = c.add_stream("libx264", rate=FPS)
        vs.width, vs.height, vs.pix_fmt = width, height, "yuv420p"
        aus = None
        if audio:
            aus = c.add_stream("aac", rate=AUDIO_IN_RATE)
            aus.layout = "mono"
        for i in range(n_frames):
            img = np.full((height, width, 3), (i * 20) % 255, np.uint8)
            for pkt in vs.encode(av.VideoFrame.from_ndarray(img, format="rgb24")):
                c.mux(pkt)
        if aus is not None:
            n = int(AUDIO_IN_RATE * n_frames / FPS)
            t = np.arange(n) / AUDIO_IN_RATE
            x = (0.5 * np.sin(2 * np.pi * TONE_HZ * t)).astype(np.float32)
            step = 1024
            for k in range(0, n, step):
                fr = av.AudioFrame.from_ndarray(x[None, k:k + step], format="flt", layout="mono")
                fr.sample_rate = AUDIO_IN_RATE
                fr.pts = k
                fr.time_base = Fraction(1, AUDIO_IN_RATE)
                for pkt in aus.encode(fr):
                    c.mux(pkt)
            for pkt in aus.encode(None):
                c.mux(pkt)
        for pkt in vs.encode(None):
            c.mux(pkt)
    return path


def mpd_for(files: dict[int, str], width_of: dict[int, int]) -> str:
    reps = "\n".join(
        f'      <Representation id="v{h}" bandwidth="{h * 1000}" width="{width_of[h]}" '
        f'height="{h}" codecs="avc1.42c00d"><BaseURL>{name}</BaseURL></Representation>'
        for h, name in files.items())
    return f"""<?xml version="1.0" encoding="UTF-8"?>
<MPD xmlns="urn:mpeg:dash:schema:mpd:2011" type="static" mediaPresentationDuration="PT1.2S"
     minBufferTime="PT1S" profiles="urn:mpeg:dash:profile:isoff-on-demand:2011">
  <Period>
    <AdaptationSet mimeType="video/mp4" contentType="video">
{reps}
    </AdaptationSet>
  </Period>
</MPD>
"""


class _Quiet(http.server.SimpleHTTPRequestHandler):
    extensions_map = {**http.server.SimpleHTTPRequestHandler.extensions_map,
                      ".mpd": "application/dash+xml", ".mp4": "video/mp4", ".mid": "audio/midi"}

    def log_message(self, *args: object) -> None:
        pass


@pytest.fixture(scope="module")
def served(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[str, Path]]:
    """A loopback HTTP server (127.0.0.1 only) over a folder of synthetic media."""
    root = tmp_path_factory.mktemp("www")
    make_mp4(root / "clip.mp4")
    heights = {240: 320, 480: 640}
    for h, w in heights.items():
        make_mp4(root / f"v{h}.mp4", width=w, height=h, audio=False, n_frames=4)
    (root / "two.mpd").write_text(mpd_for({h: f"v{h}.mp4" for h in heights}, heights))
    (root / "song.mid").write_bytes(MIDI_BYTES)
    (root / "notmidi.mid").write_bytes(b"<html>not found</html>")
    handler = functools.partial(_Quiet, directory=str(root))
    srv = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    th = threading.Thread(target=srv.serve_forever, daemon=True)
    th.start()
    try:
        yield f"http://127.0.0.1:{srv.server_address[1]}", root
    finally:
        srv.shutdown()
        srv.server_close()


def _closed_port() -> int:
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def _ctx(tmp_path: Path, video: str | None, midi: str, **opts: object) -> StageContext:
    song = Song(id="s", midi=midi, video=video)
    return StageContext(song=song, wd=SongDir.of(tmp_path / "w", "s"), options=dict(opts),
                        log=lambda m: None)


def test_local_video_and_midi_with_audio(tmp_path: Path) -> None:
    vid = make_mp4(tmp_path / "in.mp4")
    mid = tmp_path / "in.mid"
    mid.write_bytes(MIDI_BYTES)
    ctx = _ctx(tmp_path, str(vid), str(mid))
    rep = runner.run_stage("fetch", ctx)
    wd = ctx.wd
    assert rep["status"] == "ok" and not rep["skipped"]
    assert wd.video() == wd.video_path("mp4") and wd.video().read_bytes() == vid.read_bytes()
    assert wd.midi.read_bytes() == MIDI_BYTES
    assert rep["video"]["hash"] == rep["inputs"]["video"]["hash"]
    assert rep["video"]["height"] == 48 and rep["has_audio"] is True
    assert rep["video"]["kind"] == "path"
    info = json.loads(wd.video_info.read_text())
    assert info["extractor"] == "local" and info["pandora"]["has_audio"] is True
    rate, x = scipy.io.wavfile.read(wd.audio)
    assert rate == fetch.AUDIO_RATE_HZ and x.dtype == np.float32 and x.ndim == 1
    # ~1.2 s of tone (AAC priming/padding may add a few ms).
    assert abs(len(x) / rate - N_FRAMES / FPS) < 0.1
    spec = np.abs(np.fft.rfft(x))
    peak_hz = np.argmax(spec) * rate / len(x)
    assert abs(peak_hz - TONE_HZ) < 5.0
    assert rep["audio"]["samples"] == len(x)
    # Same inputs: the runner skips it.
    assert runner.run_stage("fetch", ctx)["skipped"] is True


def test_video_without_audio_writes_no_wav(tmp_path: Path) -> None:
    vid = make_mp4(tmp_path / "mute.mp4", audio=False)
    mid = tmp_path / "in.mid"
    mid.write_bytes(MIDI_BYTES)
    ctx = _ctx(tmp_path, str(vid), str(mid))
    rep = runner.run_stage("fetch", ctx)
    assert rep["has_audio"] is False and rep["audio"] is None
    assert not ctx.wd.audio.exists()
    assert str(ctx.wd.audio.relative_to(ctx.wd.root)) not in rep["outputs"]
    assert runner.run_stage("fetch", ctx)["skipped"] is True


def test_http_mp4_and_midi_url_then_noop(tmp_path: Path, served: tuple[str, Path]) -> None:
    base, root = served
    ctx = _ctx(tmp_path, f"{base}/clip.mp4", f"{base}/song.mid")
    rep = runner.run_stage("fetch", ctx)
    assert ctx.wd.video().read_bytes() == (root / "clip.mp4").read_bytes()
    assert rep["video"]["kind"] == "url" and rep["has_audio"] is True
    assert ctx.wd.audio.exists() and ctx.wd.midi.read_bytes() == MIDI_BYTES
    assert rep["inputs"]["video"] is None
    assert rep["inputs"]["params"]["value"]["video_url"] == f"{base}/clip.mp4"
    t0 = time.perf_counter()
    again = runner.run_stage("fetch", ctx)
    assert again["skipped"] is True and time.perf_counter() - t0 < 1.0


@pytest.mark.parametrize(("cap", "want"), [(720, 480), (360, 240), (100, 240)])
def test_dash_height_cap(tmp_path: Path, served: tuple[str, Path], cap: int, want: int) -> None:
    base, _root = served
    mid = tmp_path / "in.mid"
    mid.write_bytes(MIDI_BYTES)
    ctx = _ctx(tmp_path, f"{base}/two.mpd", str(mid), **{"fetch.max_height": cap})
    rep = runner.run_stage("fetch", ctx)
    assert rep["video"]["height"] == want  # measured from the decoded file, not the manifest
    assert rep["has_audio"] is False and not ctx.wd.audio.exists()


def test_unreachable_host_fails_fast_with_one_line(tmp_path: Path) -> None:
    url = f"http://127.0.0.1:{_closed_port()}/x.mp4"
    ctx = _ctx(tmp_path, url, "robopianist:rousseau/twinkle-twinkle-trimmed.mid",
               **{"fetch.timeout_s": 2, "fetch.retries": 1})
    t0 = time.perf_counter()
    with pytest.raises(StageError) as ei:
        runner.run_stage("fetch", ctx)
    assert time.perf_counter() - t0 < 10.0
    msg = str(ei.value)
    assert "\n" not in msg and url in msg
    assert ctx.wd.video() is None and not ctx.wd.report("fetch").exists()


def test_unresponsive_host_times_out(tmp_path: Path) -> None:
    """A host that accepts the connection but never answers: the socket timeout ends it."""
    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen(8)  # never accept(): the kernel completes the handshake, nobody replies
    url = f"http://127.0.0.1:{srv.getsockname()[1]}/x.mp4"
    try:
        ctx = _ctx(tmp_path, url, "robopianist:rousseau/twinkle-twinkle-trimmed.mid",
                   **{"fetch.timeout_s": 1, "fetch.retries": 1})
        t0 = time.perf_counter()
        with pytest.raises(StageError) as ei:
            runner.run_stage("fetch", ctx)
        assert time.perf_counter() - t0 < 15.0
        assert "\n" not in str(ei.value) and url in str(ei.value)
    finally:
        srv.close()


def test_unreachable_midi_url_fails_fast(tmp_path: Path) -> None:
    url = f"http://127.0.0.1:{_closed_port()}/x.mid"
    ctx = _ctx(tmp_path, None, url, **{"fetch.timeout_s": 2, "fetch.retries": 1})
    t0 = time.perf_counter()
    with pytest.raises(StageError, match="cannot download") as ei:
        runner.run_stage("fetch", ctx)
    assert time.perf_counter() - t0 < 10.0 and "\n" not in str(ei.value)


def test_midi_only_robopianist(tmp_path: Path) -> None:
    ctx = _ctx(tmp_path, None, "robopianist:rousseau/twinkle-twinkle-trimmed.mid")
    rep = runner.run_stage("fetch", ctx)
    assert rep["video"] is None and ctx.wd.midi.read_bytes().startswith(b"MThd")
    assert ctx.wd.video() is None and not ctx.wd.source_dir.joinpath("video.info.json").exists()
    assert rep["midi"]["resolved"].endswith("rousseau/twinkle-twinkle-trimmed.mid")
    assert runner.run_stage("fetch", ctx)["skipped"] is True


def test_bad_sources(tmp_path: Path, served: tuple[str, Path]) -> None:
    base, _root = served
    with pytest.raises(PandoraError, match="no such file in robopianist"):
        runner.run_stage("fetch", _ctx(tmp_path, None, "robopianist:nope/missing.mid"))
    with pytest.raises(StageError, match="not a MIDI file"):
        runner.run_stage("fetch", _ctx(tmp_path, None, f"{base}/notmidi.mid"))
    with pytest.raises(StageError, match="HTTP 404"):
        runner.run_stage("fetch", _ctx(tmp_path, None, f"{base}/absent.mid"))
    mid = tmp_path / "in.mid"
    mid.write_bytes(MIDI_BYTES)
    empty = tmp_path / "empty.mp4"
    empty.write_bytes(b"")
    ctx = _ctx(tmp_path, str(empty), str(mid))
    with pytest.raises(StageError, match="empty") as ei:
        runner.run_stage("fetch", ctx)
    assert "\n" not in str(ei.value) and ctx.wd.video() is None
    junk = tmp_path / "junk.mp4"
    junk.write_bytes(b"\x00" * 4096)
    with pytest.raises(StageError, match="not a readable video"):
        runner.run_stage("fetch", _ctx(tmp_path, str(junk), str(mid)))


def test_format_selector_needs_no_merge() -> None:
    sel = sources.format_selector(720)
    assert "+" not in sel and "height<=?720" in sel
