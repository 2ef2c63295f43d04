"""Ray executor: one task per song through the real runner, manifest order, failure isolation.

The Ray workers are separate processes, so stages registered here must travel to them: the test
module is pickled by value, and the per-song function installs this module's test stages in the
worker before calling the real ``runner._run_song`` (skip-by-hash, reports, error handling all run
for real). A local Ray instance with 2 CPUs is started by the executor itself.
"""

from __future__ import annotations

import importlib.util
import os
import sys

import pytest

from pandora_data import runner
from pandora_data.errors import PandoraError, StageError
from pandora_data.manifest import Song
from pandora_data.runner import StageContext, StageSpec
from pandora_data.workdir import SongDir, write_text

HAVE_RAY = importlib.util.find_spec("ray") is not None
_FRAMES = 3


def _marker(ctx: StageContext):
    return ctx.wd.root / "marker.txt"


def _shout(ctx: StageContext):
    return ctx.wd.root / "shout.txt"


def _first_run(ctx: StageContext) -> dict:
    if ctx.song.id == "bad-song":
        raise StageError(f"song {ctx.song.id!r}: no hands found in the video")
    ctx.progress("frames", _FRAMES, 0)
    for _ in range(_FRAMES):
        ctx.progress("frames", None, 1)
    ctx.log("first stage done")
    write_text(_marker(ctx), f"{ctx.song.id}\n")
    return {"pid": os.getpid(), "frames": _FRAMES}


def _second_run(ctx: StageContext) -> dict:
    text = _marker(ctx).read_text()
    write_text(_shout(ctx), text.upper())
    return {"pid": os.getpid(), "chars": len(text)}


TEST_STAGES = {
    "fetch": StageSpec("fetch", _first_run, inputs=lambda ctx: {},
                       outputs=lambda ctx: [_marker(ctx)],
                       params=lambda ctx: {"k": ctx.options.get("test.k", 1)}),
    "track": StageSpec("track", _second_run, inputs=lambda ctx: {"marker": _marker(ctx)},
                       outputs=lambda ctx: [_shout(ctx)]),
}


def _load_test_stage(name: str) -> StageSpec:
    return TEST_STAGES[name]


def run_song_with_test_stages(song, workdir, stages, options, force, queue=None):
    """Runs in the Ray worker: registers the test stages there, then the real per-song code."""
    from pandora_data import runner as worker_runner

    worker_runner.load_stage = _load_test_stage
    return worker_runner._run_song(song, workdir, stages, options, force, queue)


def run_song_crashing(song, workdir, stages, options, force, queue=None):
    """Kills its worker process for bad-song (as an OOM kill would); others run normally."""
    if song.id == "bad-song":
        os._exit(3)
    return run_song_with_test_stages(song, workdir, stages, options, force, queue)


SONGS = [Song(id="a-song", midi="a.mid"), Song(id="bad-song", midi="b.mid"),
         Song(id="c-song", midi="c.mid")]


@pytest.mark.slow
@pytest.mark.skipif(not HAVE_RAY, reason="ray is not installed (pip install 'pandora[scale]')")
def test_ray_executor_runs_songs_through_runner(tmp_path, monkeypatch):
    import ray.cloudpickle

    from pandora_data.scale import ray_session, run_songs_ray

    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])
    # run_songs hands runner._run_song to the Ray executor; the stand-in wraps the real one.
    monkeypatch.setattr(runner, "_run_song", run_song_with_test_stages)
    opts = {"ray.local_cpus": 2, "test.k": 7}
    wd = tmp_path / "work"
    try:
        # One local instance for both runs (starting Ray costs seconds on a busy machine).
        with ray_session(opts):
            results = runner.run_songs(SONGS, wd, ["fetch", "track"], options=opts,
                                       executor="ray", show_progress=False)
            assert ray.is_initialized()  # the executor leaves an instance it did not start
            # Second run: the same inputs are skipped by hash, through the same Ray path.
            again = runner.run_songs(SONGS, wd, ["fetch", "track"], options=opts,
                                     executor="ray", show_progress=False)
            # A worker process that dies fails only its own song.
            crashed = run_songs_ray(SONGS, str(wd), ["fetch", "track"],
                                    {**opts, "ray.max_retries": 0}, False, run_song_crashing,
                                    show_progress=False)
    finally:
        ray.cloudpickle.unregister_pickle_by_value(sys.modules[__name__])
    assert not ray.is_initialized()  # the session shut down the instance it started

    assert [r.song for r in results] == [s.id for s in SONGS]
    for r in (results[0], results[2]):
        assert r.ok, r.error
        assert [r.reports[st]["status"] for st in ("fetch", "track")] == ["ok", "ok"]
        assert not r.reports["fetch"]["skipped"]
        assert r.reports["fetch"]["pid"] != os.getpid()  # ran in a Ray worker
        assert r.reports["fetch"]["inputs"]["params"]["value"] == {"k": 7}
        d = SongDir.of(wd, r.song)
        assert (d.root / "shout.txt").read_text() == f"{r.song.upper()}\n"
        assert d.read_report("track")["chars"] == len(r.song) + 1
    bad = results[1]
    assert not bad.ok and bad.error.startswith("fetch:") and "no hands" in bad.error
    assert "track" not in bad.reports
    assert not SongDir.of(wd, "bad-song").report("track").exists()

    assert [r.song for r in again] == [s.id for s in SONGS]
    for r in (again[0], again[2]):
        assert r.ok and r.reports["fetch"]["skipped"] and r.reports["track"]["skipped"]
    assert not again[1].ok

    assert [r.ok for r in crashed] == [True, False, True]
    assert crashed[1].error.startswith("ray: task failed"), crashed[1].error


def test_ray_missing_gives_install_hint(monkeypatch, tmp_path):
    monkeypatch.setitem(sys.modules, "ray", None)  # makes `import ray` raise ImportError
    with pytest.raises(PandoraError, match=r"pip install 'pandora\[scale\]'"):
        runner.run_songs(SONGS[:1], tmp_path, ["fetch"], executor="ray", show_progress=False)


def test_no_songs_is_empty(tmp_path):
    from pandora_data.scale import run_songs_ray

    if not HAVE_RAY:
        pytest.skip("ray is not installed")
    assert run_songs_ray([], str(tmp_path), ["fetch"], {}, False, runner._run_song) == []
