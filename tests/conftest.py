"""Shared test helpers: where the real media live, and a skip when they don't."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("MUJOCO_GL", "egl")

REPO_ROOT = Path(__file__).resolve().parents[1]
FIXTURES = REPO_ROOT.parent / "shared" / "fixtures"


def fixture_path(rel: str) -> Path:
    """A file under ../shared/fixtures, or a clean skip when it is absent."""
    p = FIXTURES / rel
    if not p.exists():
        pytest.skip(f"real media not available: {p}")
    return p


@pytest.fixture
def fixtures_dir() -> Path:
    if not FIXTURES.is_dir():
        pytest.skip(f"real media not available: {FIXTURES}")
    return FIXTURES


def write_noise_video(path: Path, n: int, width: int, height: int, seed: int = 0,
                      fps: int = 30) -> Path:
    """A small mpeg4 video of ``n`` random RGB frames (decodable with PyAV, no hands in it)."""
    import av
    import numpy as np

    path.parent.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    with av.open(str(path), "w") as c:
        s = c.add_stream("mpeg4", rate=fps)
        s.width, s.height, s.pix_fmt = width, height, "yuv420p"
        for _ in range(n):
            img = rng.integers(0, 256, (height, width, 3), dtype=np.uint8)
            for p in s.encode(av.VideoFrame.from_ndarray(img, format="rgb24")):
                c.mux(p)
        for p in s.encode():
            c.mux(p)
    return path


def write_one_note_midi(path: Path, pitch: int = 60, seconds: float = 2.0) -> Path:
    """A MIDI file holding one note from time 0 (a short RoboPianist episode to step)."""
    import pretty_midi

    pm = pretty_midi.PrettyMIDI()
    inst = pretty_midi.Instrument(0)
    inst.notes.append(pretty_midi.Note(80, pitch, 0.0, seconds))
    pm.instruments.append(inst)
    pm.write(str(path))
    return path


def put_hands_qpos(env, scene, q) -> None:
    """Sets RoboPianist's two hands to a hands-model configuration ``q`` (nq,) and runs forward."""
    task, physics = env.task, env.physics
    state = q[scene.qpos_of_state]
    physics.bind(task.right_hand.joints).qpos = state[:26]
    physics.bind(task.left_hand.joints).qpos = state[26:]
    physics.forward()
