"""Interrupts and concurrency through the real `pandora-data`: Ctrl-C (SIGINT) exits 130 with a
line naming what was interrupted, SIGINT or SIGKILL in the long stage then a re-run gives
byte-identical shards and episode meta, and a second run on a busy song work dir says who holds
it instead of doing the work twice.
"""

from __future__ import annotations

import fcntl
import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
from test_bad_inputs import BIN, message_lines, run_script, script_env, write_midi  # noqa: E402

_WAIT_S = 180.0
_POLL_S = 0.05


def _manifest(root: Path, ids: tuple[str, ...] = ("s",)) -> Path:
    lines = []
    for k, sid in enumerate(ids):
        midi = write_midi(root / f"{sid}.mid", n=5 + k)
        lines += ["[[songs]]", f'id = "{sid}"', f'midi = "{midi}"']
    p = root / "songs.toml"
    p.write_text("\n".join(lines) + "\n")
    return p


def _start(*args: str | Path) -> subprocess.Popen:
    return subprocess.Popen([str(BIN / "pandora-data"), *map(str, args)], env=script_env(),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _when(cond, proc: subprocess.Popen) -> None:
    t0 = time.monotonic()
    while not cond():
        assert proc.poll() is None, f"the run ended early: {proc.communicate()}"
        assert time.monotonic() - t0 < _WAIT_S, "timed out waiting for the stage to start"
        time.sleep(_POLL_S)


def _digests(shards: Path) -> dict[str, str]:
    files = sorted((shards / "data").rglob("*.parquet")) + sorted(
        (shards / "meta" / "episodes").rglob("*.parquet"))
    assert files
    return {str(p.relative_to(shards)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in files}


def _interrupted_then_resumed(root: Path, manifest: Path, sig: int) -> dict:
    """Builds into a fresh work dir, sends ``sig`` while retarget runs, re-runs; returns digests.
    (The work dir's path is part of the episode meta, so every build uses the same one.)"""
    work, out = root / "w", root / "shards"
    shutil.rmtree(work, ignore_errors=True)
    shutil.rmtree(out, ignore_errors=True)
    proc = _start("build", manifest, "-w", work, "--out", out)
    _when(lambda: (work / "s" / "reports" / "align.json").exists(), proc)
    time.sleep(0.3)  # inside retarget now
    proc.send_signal(sig)
    stdout, stderr = proc.communicate(timeout=_WAIT_S)
    assert not (work / "s" / "reports" / "retarget.json").exists(), "retarget had finished"
    assert not (work / "s" / "episode.parquet").exists() and not out.exists()
    if sig == signal.SIGINT:
        assert proc.returncode == 130, stderr
        assert "Traceback" not in stderr
        lines = [ln for ln in stderr.splitlines() if ln.startswith("error:")]
        assert lines == ["error: interrupted (song s, stage retarget); finished work is kept: "
                         "re-run the same command to resume"], stderr
    else:
        assert proc.returncode == -signal.SIGKILL
    again = run_script("pandora-data", "build", manifest, "-w", work, "--out", out)
    assert again.returncode == 0, again.stderr
    assert "align:skipped" in again.stderr  # resumed, not redone
    assert not list(work.rglob(".tmp-*"))
    return {**_digests(out), "episode": hashlib.sha256(
        (work / "s" / "episode.parquet").read_bytes()).hexdigest()}


@pytest.mark.slow
def test_sigint_and_sigkill_in_retarget_then_resume_are_byte_identical(tmp_path: Path) -> None:
    manifest = _manifest(tmp_path)
    clean = run_script("pandora-data", "build", manifest, "-w", tmp_path / "w", "--out",
                       tmp_path / "shards")
    assert clean.returncode == 0, clean.stderr
    want = {**_digests(tmp_path / "shards"), "episode": hashlib.sha256(
        (tmp_path / "w" / "s" / "episode.parquet").read_bytes()).hexdigest()}
    assert _interrupted_then_resumed(tmp_path, manifest, signal.SIGINT) == want
    assert _interrupted_then_resumed(tmp_path, manifest, signal.SIGKILL) == want


def test_sigint_with_parallel_songs_stops_the_workers(tmp_path: Path) -> None:
    manifest = _manifest(tmp_path, ("a", "b"))
    work = tmp_path / "w"
    # Interrupt both songs inside retarget (seconds long): the MIDI-only align of these tiny
    # songs can end within one poll of its start, so waiting for fetch raced with align's end.
    proc = _start("build", manifest, "-w", work, "--out", tmp_path / "shards", "--jobs", "2")
    _when(lambda: (work / "a" / "reports" / "align.json").exists()
          and (work / "b" / "reports" / "align.json").exists(), proc)
    proc.send_signal(signal.SIGINT)
    _, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 130, stderr
    assert "Traceback" not in stderr
    (line,) = [ln for ln in stderr.splitlines() if ln.startswith("error:")]
    assert "interrupted (song a, stage " in line and "; song b, stage " in line
    assert "re-run the same command to resume" in line


def test_busy_song_work_dir_says_who_holds_it(tmp_path: Path) -> None:
    manifest = _manifest(tmp_path)
    work = tmp_path / "w"
    lock = work / "s" / ".lock"
    lock.parent.mkdir(parents=True)
    with open(lock, "w") as f:
        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        f.write(json.dumps({"pid": os.getpid(), "command": "pandora-data build other.toml"}))
        f.flush()
        p = run_script("pandora-data", "fetch", manifest, "-w", work)
        assert p.returncode == 1 and "Traceback" not in p.stderr
        (line,) = message_lines(p)
        assert f"in use by pid {os.getpid()} (pandora-data build other.toml)" in line
        assert "wait for that run to finish" in line
        assert not (work / "s" / "reports" / "fetch.json").exists()
    p = run_script("pandora-data", "fetch", manifest, "-w", work)  # released: runs
    assert p.returncode == 0, p.stderr
    assert json.loads(lock.read_text())["pid"] != os.getpid()


@pytest.mark.slow
def test_sigint_and_sigkill_in_track_then_resume_are_byte_identical(tmp_path: Path) -> None:
    """The video side's long stage (MediaPipe on every frame) on a real clip."""
    from tests.conftest import fixture_path

    video = fixture_path("hands/one_hand_open.mp4")
    midi = write_midi(tmp_path / "s.mid")
    m = tmp_path / "clip.toml"
    m.write_text(f'[[songs]]\nid = "s"\nvideo = "{video}"\nmidi = "{midi}"\n')
    work = tmp_path / "w"
    clean = run_script("pandora-data", "track", m, "-w", work)
    if clean.returncode != 0 and "model" in clean.stderr:
        pytest.skip(f"hand model unavailable: {clean.stderr.strip()}")
    assert clean.returncode == 0, clean.stderr
    want = hashlib.sha256((work / "s" / "hands.parquet").read_bytes()).hexdigest()
    for sig in (signal.SIGINT, signal.SIGKILL):
        shutil.rmtree(work)
        proc = _start("track", m, "-w", work)
        _when(lambda: (work / "s" / "reports" / "fetch.json").exists(), proc)
        time.sleep(1.0)  # inside track now
        proc.send_signal(sig)
        _, stderr = proc.communicate(timeout=_WAIT_S)
        if proc.returncode == 0:
            pytest.skip("track finished before the signal (a fast machine): nothing to resume")
        assert not (work / "s" / "hands.parquet").exists()
        if sig == signal.SIGINT:
            assert proc.returncode == 130 and "Traceback" not in stderr, stderr
            assert "error: interrupted (song s, stage track)" in stderr
        again = run_script("pandora-data", "track", m, "-w", work)
        assert again.returncode == 0 and "fetch:skipped" in again.stderr, again.stderr
        assert hashlib.sha256((work / "s" / "hands.parquet").read_bytes()).hexdigest() == want
