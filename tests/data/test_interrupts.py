"""A Ctrl-C that Python swallows (it landed in a finalizer) still stops the stage before it
commits anything (:mod:`pandora_data.interrupts`)."""

from __future__ import annotations

import os
import signal
from pathlib import Path

import pytest

from pandora_data import interrupts, runner
from pandora_data.runner import StageContext
from pandora_data.workdir import SongDir, atomic_path
from tests.data.test_runner import SPEC, _song


class _SignalsWhileCollected:
    """Sends this process SIGINT from its finalizer: the handler's KeyboardInterrupt is raised
    inside ``__del__`` and Python prints and drops it, as it did in retarget's rollouts."""

    def __del__(self) -> None:
        os.kill(os.getpid(), signal.SIGINT)
        for _ in range(10_000):  # the handler runs at a bytecode boundary in here
            pass


def _swallowing_run(ctx: StageContext) -> dict:
    out = ctx.wd.root / "out.txt"
    with atomic_path(out) as tmp:
        tmp.write_text("half")
        _SignalsWhileCollected()  # collected at once: the interrupt is swallowed
        tmp.write_text("done")
    return {"chars": 4}


@pytest.fixture
def handler():
    import sys

    old, hook = signal.getsignal(signal.SIGINT), sys.unraisablehook
    interrupts.install()
    yield
    signal.signal(signal.SIGINT, old)
    sys.unraisablehook = hook
    interrupts.reset()


def test_a_swallowed_interrupt_commits_nothing_and_is_raised_again(
        tmp_path: Path, handler, monkeypatch: pytest.MonkeyPatch,
        capsys: pytest.CaptureFixture) -> None:
    import dataclasses

    monkeypatch.setattr(runner, "load_stage",
                        lambda name: dataclasses.replace(SPEC, run=_swallowing_run))
    wd = SongDir.of(tmp_path / "w", "a")
    ctx = StageContext(song=_song(tmp_path, "a"), wd=wd)
    with pytest.raises(KeyboardInterrupt):
        runner.run_stage("fetch", ctx)
    assert interrupts.requested()
    assert not (wd.root / "out.txt").exists() and not wd.report("fetch").exists()
    assert not [p for p in wd.root.rglob("*") if p.is_file()]
    assert "Traceback" not in capsys.readouterr().err  # no "Exception ignored" for Ctrl-C


def test_the_handler_still_raises_at_once_and_reset_forgets(handler) -> None:
    with pytest.raises(KeyboardInterrupt):
        os.kill(os.getpid(), signal.SIGINT)
        for _ in range(10_000):
            pass
    with pytest.raises(KeyboardInterrupt):
        interrupts.check()
    interrupts.reset()
    interrupts.check()
    assert not interrupts.requested()
