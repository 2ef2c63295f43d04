"""MediaPipe HandLandmarker model provisioning: a given ``.task``, a cached one, or one we build.

A HandLandmarker ``.task`` file is a zip holding two TFLite models, ``hand_detector.tflite`` (the
palm detector) and ``hand_landmarks_detector.tflite`` (21-landmark regressor). mediapipe 1.2.x ships
no model and this machine cannot reach Google's model bucket, so the model is assembled from the
full-size TFLite files inside the ``mediapipe==0.10.21`` wheel (fetched with ``pip download``, which
only needs PyPI). The lite palm detector is never used: it misses small hands in overhead shots.
"""

from __future__ import annotations

import os
import struct
import subprocess
import sys
import tempfile
import zipfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from pandora_data.errors import PandoraError
from pandora_data.workdir import atomic_path

TASK_NAME = "hand_landmarker.task"
DETECTOR_MEMBER = "hand_detector.tflite"
LANDMARKS_MEMBER = "hand_landmarks_detector.tflite"
REQUIRED_MEMBERS = (DETECTOR_MEMBER, LANDMARKS_MEMBER)
CACHE_ENV = "PANDORA_CACHE"
_DEFAULT_CACHE = Path("~/.cache/pandora")

WHEEL_REQUIREMENT = "mediapipe==0.10.21"
# Any platform's wheel holds the same .tflite files; pin one that exists on PyPI for cp311.
_WHEEL_PLATFORM = "manylinux_2_28_x86_64"
_WHEEL_PYTHON = "3.11"
# Wheel member -> name inside the .task (full models only, never the lite palm detector).
_WHEEL_MEMBERS = {
    "mediapipe/modules/palm_detection/palm_detection_full.tflite": DETECTOR_MEMBER,
    "mediapipe/modules/hand_landmark/hand_landmark_full.tflite": LANDMARKS_MEMBER,
}
_PIP_TIMEOUT_S = 600
_TFLITE_MAGIC = b"TFL3"  # FlatBuffer file identifier of a TFLite model, at byte offset 4.
_TFLITE_MAGIC_OFFSET = 4
_MIN_TFLITE_BYTES = 1024

# Members are aligned like Android's zipalign so TFLite can map them in place instead of copying
# ("unaligned buffer" warning): padding goes in an extra field of the local header.
_ALIGN_BYTES = 64
_ALIGN_EXTRA_ID = 0xD935  # zipalign's extra-field id: 2 bytes alignment, then padding
_LOCAL_HEADER_BYTES = 30
_EXTRA_HEADER_BYTES = 6  # id, size, alignment (3 x uint16)
_CACHE_FILE_MODE = 0o644

HOW_GIVEN = "given"
HOW_CACHED = "cached"
HOW_BUILT = f"built from {WHEEL_REQUIREMENT} wheel"


@dataclass(frozen=True)
class ModelInfo:
    """A usable HandLandmarker model.

    Attributes:
        path: the ``.task`` file.
        how: where it came from: "given", "cached" or "built from mediapipe==0.10.21 wheel".
    """

    path: Path
    how: str

    def report(self) -> dict[str, str]:
        return {"path": str(self.path), "how": self.how}


def cache_dir_default() -> Path:
    """The model cache folder: ``$PANDORA_CACHE`` if set, else ``~/.cache/pandora``."""
    env = os.environ.get(CACHE_ENV)
    return Path(env).expanduser() if env else _DEFAULT_CACHE.expanduser()


def validate_task(path: Path | str) -> Path:
    """Checks that ``path`` is a HandLandmarker ``.task`` (zip with both TFLite models).

    Returns:
        The resolved path.

    Raises:
        PandoraError: one line naming the file and what is wrong with it.
    """
    p = Path(path).expanduser()
    if not p.is_file():
        raise PandoraError(f"{p}: hand model not found; pass a HandLandmarker .task file "
                           "or omit it to use the cached/built one (`pandora-data models`)")
    try:
        with zipfile.ZipFile(p) as zf:
            names = set(zf.namelist())
            missing = [m for m in REQUIRED_MEMBERS if m not in names]
            if missing:
                raise PandoraError(
                    f"{p}: not a HandLandmarker model (zip lacks {', '.join(missing)}); "
                    "use a hand_landmarker.task or run `pandora-data models` to build one")
            for m in REQUIRED_MEMBERS:
                with zf.open(m) as f:
                    head = f.read(_TFLITE_MAGIC_OFFSET + len(_TFLITE_MAGIC))
                if (zf.getinfo(m).file_size < _MIN_TFLITE_BYTES
                        or head[_TFLITE_MAGIC_OFFSET:] != _TFLITE_MAGIC):
                    raise PandoraError(f"{p}: member {m} is not a TFLite model; "
                                       "use a real hand_landmarker.task")
    except (zipfile.BadZipFile, OSError) as e:
        raise PandoraError(f"{p}: not a HandLandmarker model (not a zip file: {e}); "
                           "use a hand_landmarker.task or run `pandora-data models`") from None
    return p.resolve()


def provision(task: Path | str | None = None, cache_dir: Path | str | None = None,
              log: Callable[[str], None] = print) -> ModelInfo:
    """Finds or builds the HandLandmarker model.

    Order: the user's ``task`` (validated), else ``<cache>/hand_landmarker.task``, else built from
    the mediapipe 0.10.21 wheel via ``pip download`` and cached atomically.

    Args:
        task: a user-given ``.task`` file, or None.
        cache_dir: cache folder (default :func:`cache_dir_default`).
        log: receives one line saying what was used.

    Raises:
        PandoraError: a bad given/cached model, or the wheel could not be fetched.
    """
    if task is not None:
        info = ModelInfo(validate_task(task), HOW_GIVEN)
        log(f"hand model: using given {info.path}")
        return info
    cdir = Path(cache_dir).expanduser() if cache_dir is not None else cache_dir_default()
    cached = cdir / TASK_NAME
    if cached.is_file():
        try:
            info = ModelInfo(validate_task(cached), HOW_CACHED)
            log(f"hand model: using cached {info.path}")
            return info
        except PandoraError:
            log(f"hand model: cached {cached} is broken; rebuilding it")
    log(f"hand model: building {cached} from the {WHEEL_REQUIREMENT} wheel (pip download)")
    build_from_wheel(cached)
    return ModelInfo(validate_task(cached), HOW_BUILT)


def build_from_wheel(dest: Path) -> Path:
    """Downloads the mediapipe 0.10.21 wheel and writes the ``.task`` zip to ``dest`` atomically.

    The members are stored uncompressed (ZIP_STORED) because MediaPipe memory-maps them.
    """
    with tempfile.TemporaryDirectory(prefix="pandora-mpwheel-") as tmp:
        wheel = _download_wheel(Path(tmp))
        return task_from_wheel(wheel, dest)


def task_from_wheel(wheel: Path, dest: Path) -> Path:
    """Writes a ``.task`` built from a downloaded mediapipe wheel to ``dest`` atomically."""
    try:
        with zipfile.ZipFile(wheel) as whl, atomic_path(dest) as tmp:
            with zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_STORED) as out:
                for src, name in _WHEEL_MEMBERS.items():
                    try:
                        data = whl.read(src)
                    except KeyError:
                        raise PandoraError(f"{wheel}: lacks {src}; cannot build the hand model"
                                           ) from None
                    out.writestr(_aligned_info(name, out.fp.tell()), data)
            tmp.chmod(_CACHE_FILE_MODE)
    except zipfile.BadZipFile as e:
        raise PandoraError(f"{wheel}: not a wheel ({e}); cannot build the hand model") from None
    return dest


def _aligned_info(name: str, header_offset: int) -> zipfile.ZipInfo:
    """A ZipInfo whose stored data will start at a multiple of :data:`_ALIGN_BYTES`."""
    zi = zipfile.ZipInfo(name, date_time=(2025, 1, 1, 0, 0, 0))
    zi.compress_type = zipfile.ZIP_STORED
    data_start = header_offset + _LOCAL_HEADER_BYTES + len(name.encode()) + _EXTRA_HEADER_BYTES
    pad = -data_start % _ALIGN_BYTES
    zi.extra = struct.pack("<HHH", _ALIGN_EXTRA_ID, 2 + pad, _ALIGN_BYTES) + bytes(pad)
    return zi


def _download_wheel(folder: Path) -> Path:
    cmd = [sys.executable, "-m", "pip", "download", WHEEL_REQUIREMENT, "--no-deps",
           "--only-binary=:all:", "--platform", _WHEEL_PLATFORM, "--python-version",
           _WHEEL_PYTHON, "--dest", str(folder), "--quiet"]
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=_PIP_TIMEOUT_S,
                              check=False)
    except (OSError, subprocess.TimeoutExpired) as e:
        raise PandoraError(f"pip download {WHEEL_REQUIREMENT} failed ({e}); pass --task "
                           "PATH to a hand_landmarker.task instead") from None
    wheels = sorted(folder.glob("mediapipe-*.whl"))
    if proc.returncode != 0 or not wheels:
        last = (proc.stderr.strip().splitlines() or ["no wheel downloaded"])[-1]
        raise PandoraError(f"pip download {WHEEL_REQUIREMENT} failed ({last}); pass --task PATH "
                           "to a hand_landmarker.task instead")
    return wheels[0]
