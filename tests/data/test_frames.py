"""PyAV streaming decode: probe, frames with decoded timestamps, counting, bad files."""

from __future__ import annotations

from pathlib import Path

import av
import numpy as np
import pytest

from pandora_data.errors import StageError
from pandora_data.vision import frames

FIXTURES = Path(__file__).resolve().parents[2] / ".." / "shared" / "fixtures"
FPS = 25
N = 30
W, H = 80, 64


def _video(path: Path, n: int = N, codec: str = "libx264") -> Path:
    with av.open(str(path), "w") as c:
        s = c.add_stream(codec, rate=FPS)
        s.width, s.height, s.pix_fmt = W, H, "yuv420p"
        for i in range(n):
            img = np.zeros((H, W, 3), np.uint8)
            img[:, : 2 + 2 * i] = (255, 0, 0)  # a red bar that grows by 2 px per frame
            for pkt in s.encode(av.VideoFrame.from_ndarray(img, format="rgb24")):
                c.mux(pkt)
        for pkt in s.encode(None):
            c.mux(pkt)
    return path


@pytest.fixture(scope="module")
def clip(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return _video(tmp_path_factory.mktemp("frames") / "bar.mp4")


def test_probe(clip: Path) -> None:
    info = frames.probe(clip)
    assert (info.width, info.height, info.fps) == (W, H, FPS)
    assert info.has_audio is False and info.codec == "h264"
    assert info.duration == pytest.approx(N / FPS, abs=0.1)


def test_iter_frames_order_timestamps_content(clip: Path) -> None:
    got = list(frames.iter_frames(clip))
    assert [i for i, _, _ in got] == list(range(N))
    t = np.array([t for _, t, _ in got])
    assert np.all(np.diff(t) > 0)
    np.testing.assert_allclose(t, np.arange(N) / FPS, atol=1e-6)
    for i, _, rgb in got:
        assert rgb.shape == (H, W, 3) and rgb.dtype == np.uint8
        red = (rgb[H // 2, :, 0] > 128) & (rgb[H // 2, :, 1] < 100)
        assert abs(int(red.sum()) - (2 + 2 * i)) <= 2  # the right frame, not a neighbour
    assert frames.count_frames(clip) == N


def test_stride_and_window(clip: Path) -> None:
    idx = [i for i, _, _ in frames.iter_frames(clip, stride=4)]
    assert idx == list(range(0, N, 4))
    win = list(frames.iter_frames(clip, start=10, stop=17, stride=3))
    assert [i for i, _, _ in win] == [10, 13, 16]
    assert win[0][1] == pytest.approx(10 / FPS)
    with pytest.raises(ValueError):
        next(frames.iter_frames(clip, stride=0))


def test_bad_files_are_one_line(tmp_path: Path) -> None:
    empty = tmp_path / "empty.mp4"
    empty.write_bytes(b"")
    junk = tmp_path / "junk.mp4"
    junk.write_bytes(np.random.default_rng(0).integers(0, 255, 5000, np.uint8).tobytes())
    txt = tmp_path / "notes.mp4"
    txt.write_text("not a video at all\n" * 50)
    for bad, why in [(empty, "empty"), (junk, "not a readable video|decodes no frame|no video"),
                     (txt, "not a readable video|decodes no frame|no video"),
                     (tmp_path / "absent.mp4", "not found")]:
        for call in (frames.probe, frames.count_frames,
                     lambda p: list(frames.iter_frames(p))):
            with pytest.raises(StageError, match=why) as ei:
                call(bad)
            assert "\n" not in str(ei.value) and bad.name in str(ei.value)


def test_truncated_file_keeps_decodable_frames(tmp_path: Path, clip: Path) -> None:
    data = clip.read_bytes()
    cut = tmp_path / "cut.mp4"
    cut.write_bytes(data[: len(data) * 2 // 3])
    # An mp4 cut before its index is unreadable; either way the error is a StageError line.
    try:
        n = sum(1 for _ in frames.iter_frames(cut))
    except StageError as e:
        assert "\n" not in str(e)
    else:
        assert 0 < n <= N


def test_audio_only_file_has_no_video_stream(tmp_path: Path) -> None:
    p = tmp_path / "tone.m4a"
    with av.open(str(p), "w") as c:
        s = c.add_stream("aac", rate=16000)
        s.layout = "mono"
        x = np.zeros((1, 1024), np.float32)
        for k in range(10):
            fr = av.AudioFrame.from_ndarray(x, format="flt", layout="mono")
            fr.sample_rate, fr.pts = 16000, k * 1024
            for pkt in s.encode(fr):
                c.mux(pkt)
        for pkt in s.encode(None):
            c.mux(pkt)
    with pytest.raises(StageError, match="no video stream"):
        frames.probe(p)


@pytest.mark.parametrize(("name", "n_frames", "fps"), [
    ("piano/overhead_flipped_v10.wmv", 753, 30), ("hands/one_hand_open.mp4", 202, 25)])
def test_real_clips_count_decoded_frames(name: str, n_frames: int, fps: int) -> None:
    path = FIXTURES / name
    if not path.exists():
        pytest.skip(f"fixture {path} absent")
    info = frames.probe(path)
    assert info.fps == pytest.approx(fps) and (info.width, info.height) == (640, 360)
    assert frames.count_frames(path) == n_frames  # WMV declares no frame count at all
    t = [t for _, t, _ in frames.iter_frames(path, stop=10)]
    np.testing.assert_allclose(np.diff(t), 1 / fps, atol=2e-3)


def test_prefetch_same_frames_errors_and_early_stop(clip: Path, tmp_path: Path) -> None:
    plain = [(i, t, rgb.sum()) for i, t, rgb in frames.iter_frames(clip)]
    ahead = [(i, t, rgb.sum()) for i, t, rgb in frames.prefetch(frames.iter_frames(clip), 2)]
    assert ahead == plain
    empty = tmp_path / "empty.mp4"
    empty.write_bytes(b"")
    with pytest.raises(StageError, match="empty"):
        list(frames.prefetch(frames.iter_frames(empty)))
    it = frames.prefetch(frames.iter_frames(clip), depth=1)
    assert next(it)[0] == 0
    it.close()  # stops and joins the decoding thread instead of hanging


def test_truncated_video_is_detected(tmp_path: Path) -> None:
    """Half an mp4 with its index first (as web downloads have it) still opens and decodes fewer
    frames, silently: its packets against its declared length tell."""
    whole = tmp_path / "whole.mp4"
    rng = np.random.default_rng(0)
    with av.open(str(whole), "w", options={"movflags": "faststart"}) as c:
        s = c.add_stream("mpeg4", rate=25)
        s.width, s.height, s.pix_fmt = 64, 48, "yuv420p"
        for _ in range(75):
            img = rng.integers(0, 256, (48, 64, 3), dtype=np.uint8)
            for pk in s.encode(av.VideoFrame.from_ndarray(img, format="rgb24")):
                c.mux(pk)
        for pk in s.encode():
            c.mux(pk)
    c = frames.completeness(whole)
    assert not c.truncated and c.packets == 75
    half = tmp_path / "half.mp4"
    half.write_bytes(whole.read_bytes()[: whole.stat().st_size // 2])
    c = frames.completeness(half)
    assert c.truncated and c.packets < 75 and c.covered_s < 0.75 * c.declared_s
    assert "of its declared 3.0 s" in c.describe()
