"""The stage runner: skip by hash, --force, resume after an interruption, failure isolation."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest

from pandora_data import runner
from pandora_data.errors import StageError
from pandora_data.manifest import Song
from pandora_data.runner import StageContext, StageSpec
from pandora_data.workdir import SongDir, atomic_path

CALLS: list[str] = []


def _src(ctx: StageContext) -> Path:
    return Path(ctx.song.midi)


def _run(ctx: StageContext) -> dict:
    CALLS.append(ctx.song.id)
    if ctx.options.get("fail_song") == ctx.song.id:
        raise StageError(f"song {ctx.song.id}: no hands found in the video")
    if ctx.options.get("crash") == ctx.song.id:
        raise ZeroDivisionError("boom")
    out = ctx.wd.root / "out.txt"
    with atomic_path(out) as tmp:
        tmp.write_text(_src(ctx).read_text().upper())
        if ctx.options.get("interrupt"):
            raise KeyboardInterrupt
    return {"chars": len(out.read_text())}


SPEC = StageSpec(
    name="fetch",
    run=_run,
    inputs=lambda ctx: {"source": _src(ctx)},
    outputs=lambda ctx: [ctx.wd.root / "out.txt"],
    params=lambda ctx: {"upper": True},
)


@pytest.fixture(autouse=True)
def _fake_stage(monkeypatch: pytest.MonkeyPatch) -> None:
    CALLS.clear()
    monkeypatch.setattr(runner, "load_stage", lambda name: SPEC)


def _song(tmp_path: Path, sid: str, text: str = "abc") -> Song:
    p = tmp_path / f"{sid}.txt"
    p.write_text(text)
    return Song(id=sid, midi=str(p))


def test_skips_when_inputs_unchanged_and_reruns_on_change_or_force(tmp_path: Path) -> None:
    s = _song(tmp_path, "a")
    ctx = StageContext(song=s, wd=SongDir.of(tmp_path / "w", "a"))
    r1 = runner.run_stage("fetch", ctx)
    assert r1["skipped"] is False and r1["chars"] == 3 and r1["status"] == "ok"
    rep = ctx.wd.read_report("fetch")
    assert rep["inputs"]["source"]["hash"].startswith("sha256:") and "versions" in rep
    assert runner.run_stage("fetch", ctx)["skipped"] is True
    assert CALLS == ["a"]
    Path(s.midi).write_text("abcd")
    assert runner.run_stage("fetch", ctx)["chars"] == 4
    assert runner.run_stage("fetch", ctx, force=True)["skipped"] is False
    (ctx.wd.root / "out.txt").unlink()  # a missing output also forces a rerun
    assert runner.run_stage("fetch", ctx)["skipped"] is False
    assert CALLS == ["a"] * 4


def test_interrupted_stage_leaves_nothing_finished_and_resumes(tmp_path: Path) -> None:
    s = _song(tmp_path, "a")
    wd = SongDir.of(tmp_path / "w", "a")
    ctx = StageContext(song=s, wd=wd, options={"interrupt": True})
    with pytest.raises(KeyboardInterrupt):
        runner.run_stage("fetch", ctx)
    assert not (wd.root / "out.txt").exists() and not wd.report("fetch").exists()
    assert not [p for p in wd.root.rglob("*") if p.is_file()]
    ctx.options.clear()
    assert runner.run_stage("fetch", ctx)["skipped"] is False
    assert (wd.root / "out.txt").read_text() == "ABC"


def test_one_failing_song_does_not_stop_the_others(tmp_path: Path) -> None:
    songs = [_song(tmp_path, n) for n in ("a", "b", "c")]
    res = runner.run_songs(songs, tmp_path / "w", ["fetch"], options={"fail_song": "b"},
                           show_progress=False)
    assert [r.ok for r in res] == [True, False, True]
    assert "no hands" in res[1].error and res[1].error.startswith("fetch:")
    res = runner.run_songs(songs, tmp_path / "w2", ["fetch"], options={"crash": "a"},
                           show_progress=False)
    assert not res[0].ok and "internal error ZeroDivisionError" in res[0].error
    assert (tmp_path / "w2" / "a" / "fetch.traceback.txt").exists()
    assert res[1].ok and res[2].ok


def test_missing_input_is_a_clear_error(tmp_path: Path) -> None:
    s = Song(id="a", midi=str(tmp_path / "absent.txt"))
    res = runner.run_songs([s], tmp_path / "w", ["fetch"], show_progress=False)
    assert not res[0].ok and "run the earlier stages first" in res[0].error


def test_stage_order_and_unknown_stage() -> None:
    assert runner.stages_through("depth") == ["fetch", "track", "calibrate", "depth"]
    with pytest.raises(ValueError):
        runner.stages_through("nope")


def test_song_lock_waits_for_the_holder_then_takes_it(tmp_path: Path) -> None:
    """With ``lock.wait_s`` a second run waits (saying for whom) instead of skipping the song."""
    import threading
    import time

    from pandora_data.errors import SongBusy

    lines: list[str] = []
    held = threading.Event()
    release = threading.Event()

    def holder() -> None:
        with runner.song_lock(tmp_path / "s", "s"):
            held.set()
            release.wait(5)

    th = threading.Thread(target=holder)
    th.start()
    held.wait(5)
    with pytest.raises(SongBusy, match=r"in use by pid \d+"):
        with runner.song_lock(tmp_path / "s", "s", wait_s=0.0):
            pass
    threading.Timer(0.3, release.set).start()
    t0 = time.monotonic()
    with runner.song_lock(tmp_path / "s", "s", wait_s=10.0, log=lines.append):
        waited = time.monotonic() - t0
    th.join()
    assert 0.2 < waited < 5 and lines and "waiting for pid" in lines[0]


def test_a_new_stage_version_or_changed_code_reruns_the_stage(tmp_path: Path,
                                                             monkeypatch: pytest.MonkeyPatch
                                                             ) -> None:
    s = _song(tmp_path, "a")
    ctx = StageContext(song=s, wd=SongDir.of(tmp_path / "w", "a"))
    assert runner.run_stage("fetch", ctx)["skipped"] is False
    assert runner.run_stage("fetch", ctx)["skipped"] is True
    monkeypatch.setattr(runner, "load_stage", lambda name: dataclasses.replace(SPEC, version=2))
    assert runner.run_stage("fetch", ctx)["skipped"] is False
    assert runner.run_stage("fetch", ctx)["skipped"] is True
    # The same version with an edited algorithm module: its source hash changes the key.
    mod = tmp_path / "algo_mod.py"
    mod.write_text("X = 1\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    spec = dataclasses.replace(SPEC, version=2, code=("algo_mod",))
    monkeypatch.setattr(runner, "load_stage", lambda name: spec)
    assert runner.run_stage("fetch", ctx)["skipped"] is False
    assert runner.run_stage("fetch", ctx)["skipped"] is True
    mod.write_text("X = 2\n")
    runner._source_hash.cache_clear()
    assert runner.run_stage("fetch", ctx)["skipped"] is False
    # Docstrings and comments (where measured figures live) are not the algorithm: no re-run.
    mod.write_text('"""A module."""\n\n# a comment\nX = 2  # why two\n\n\ndef f():\n'
                   '    """Measured: 0.9."""\n    return X\n')
    runner._source_hash.cache_clear()
    assert runner.run_stage("fetch", ctx)["skipped"] is False  # f is new code
    mod.write_text('"""Edited."""\nX = 2\n\n\ndef f():\n    """Measured: 0.95."""\n'
                   '    return X\n')
    runner._source_hash.cache_clear()
    assert runner.run_stage("fetch", ctx)["skipped"] is True
    mod.write_text('"""Edited."""\nX = 2\n\n\ndef f():\n    """Measured: 0.95."""\n'
                   '    return X + 0\n')
    runner._source_hash.cache_clear()
    assert runner.run_stage("fetch", ctx)["skipped"] is False
