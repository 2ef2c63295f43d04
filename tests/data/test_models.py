"""HandLandmarker model provisioning: given, cached, built from the mediapipe 0.10.21 wheel."""

from __future__ import annotations

import zipfile
from pathlib import Path

import pytest

from pandora_data.errors import PandoraError
from pandora_data.vision import models

_FAKE_TFLITE = b"\x1c\x00\x00\x00TFL3" + b"\x00" * 4096  # FlatBuffer header + padding


def _task(path: Path, members: dict[str, bytes]) -> Path:
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_STORED) as z:
        for name, data in members.items():
            z.writestr(name, data)
    return path


def _fake_wheel(path: Path) -> Path:
    with zipfile.ZipFile(path, "w") as z:
        z.writestr("mediapipe/modules/palm_detection/palm_detection_full.tflite",
                   _FAKE_TFLITE + b"palm-full")
        z.writestr("mediapipe/modules/palm_detection/palm_detection_lite.tflite",
                   _FAKE_TFLITE + b"palm-lite")
        z.writestr("mediapipe/modules/hand_landmark/hand_landmark_full.tflite",
                   _FAKE_TFLITE + b"landmark-full")
    return path


def test_given_task_is_validated(tmp_path: Path) -> None:
    good = _task(tmp_path / "good.task", {m: _FAKE_TFLITE for m in models.REQUIRED_MEMBERS})
    info = models.provision(task=good, cache_dir=tmp_path / "cache", log=lambda m: None)
    assert info.how == models.HOW_GIVEN and info.path == good.resolve()

    text = tmp_path / "notes.task"
    text.write_text("hello")
    half = _task(tmp_path / "half.task", {models.DETECTOR_MEMBER: _FAKE_TFLITE})
    junk = _task(tmp_path / "junk.task", {m: b"x" * 5000 for m in models.REQUIRED_MEMBERS})
    for bad, why in [(text, "not a zip"), (half, "lacks hand_landmarks_detector.tflite"),
                     (junk, "not a TFLite model"), (tmp_path / "absent.task", "not found")]:
        with pytest.raises(PandoraError, match=why) as ei:
            models.provision(task=bad, cache_dir=tmp_path / "cache", log=lambda m: None)
        assert "\n" not in str(ei.value) and str(bad.name) in str(ei.value)


def test_task_from_wheel_uses_full_models_uncompressed(tmp_path: Path) -> None:
    dest = models.task_from_wheel(_fake_wheel(tmp_path / "mp.whl"), tmp_path / "c" / "h.task")
    with zipfile.ZipFile(dest) as z:
        assert sorted(z.namelist()) == sorted(models.REQUIRED_MEMBERS)
        assert all(i.compress_type == zipfile.ZIP_STORED for i in z.infolist())
        assert z.read(models.DETECTOR_MEMBER).endswith(b"palm-full")  # never the lite detector
        assert z.read(models.LANDMARKS_MEMBER).endswith(b"landmark-full")
    assert models.validate_task(dest) == dest.resolve()
    assert not list(dest.parent.glob(".tmp-*"))


def test_wheel_without_models_is_one_line(tmp_path: Path) -> None:
    whl = tmp_path / "empty.whl"
    with zipfile.ZipFile(whl, "w") as z:
        z.writestr("mediapipe/__init__.py", "")
    with pytest.raises(PandoraError, match="lacks mediapipe/modules") as ei:
        models.task_from_wheel(whl, tmp_path / "h.task")
    assert "\n" not in str(ei.value) and not (tmp_path / "h.task").exists()


def test_cached_then_broken_cache_is_rebuilt(tmp_path: Path, monkeypatch: pytest.MonkeyPatch
                                              ) -> None:
    cache = tmp_path / "cache"
    cache.mkdir()
    _task(cache / models.TASK_NAME, {m: _FAKE_TFLITE for m in models.REQUIRED_MEMBERS})
    lines: list[str] = []
    assert models.provision(cache_dir=cache, log=lines.append).how == models.HOW_CACHED
    assert "cached" in lines[-1]
    # The env var picks the cache when no folder is given.
    monkeypatch.setenv(models.CACHE_ENV, str(cache))
    assert models.provision(log=lines.append).how == models.HOW_CACHED

    (cache / models.TASK_NAME).write_bytes(b"truncated")
    # pip is the one outside service here: stand in a local wheel for its download.
    monkeypatch.setattr(models, "_download_wheel", lambda folder: _fake_wheel(folder / "mp.whl"))
    info = models.provision(cache_dir=cache, log=lines.append)
    assert info.how == models.HOW_BUILT == "built from mediapipe==0.10.21 wheel"
    assert "broken" in " ".join(lines)
    assert models.validate_task(cache / models.TASK_NAME)


def test_provision_builds_real_model_with_pip(tmp_path: Path) -> None:
    """The real path: pip download of the 0.10.21 wheel, then a model MediaPipe 1.2 can load."""
    try:
        info = models.provision(cache_dir=tmp_path, log=lambda m: None)
    except PandoraError as e:
        if "pip download" in str(e):
            pytest.skip(f"PyPI not reachable: {e}")
        raise
    assert info.how == models.HOW_BUILT
    from mediapipe.tasks.python import BaseOptions, vision

    opts = vision.HandLandmarkerOptions(base_options=BaseOptions(model_asset_path=str(info.path)),
                                        running_mode=vision.RunningMode.IMAGE)
    with vision.HandLandmarker.create_from_options(opts) as lm:
        assert lm is not None
    assert models.provision(cache_dir=tmp_path, log=lambda m: None).how == models.HOW_CACHED
