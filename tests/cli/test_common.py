"""cli.common: one line and the shared exit code for every kind of failure; output checks."""

from __future__ import annotations

import errno
import os
from pathlib import Path

import pytest
import typer

from cli import common
from pandora_data.errors import Interrupted, PandoraError


def _exit_of(exc: BaseException, capsys, **kw) -> tuple[int, str]:
    with pytest.raises(typer.Exit) as e, common.fail_on_user_error(**kw):
        raise exc
    return e.value.exit_code, capsys.readouterr().err


@pytest.mark.parametrize("exc, code, says", [
    (PandoraError("x.toml: song 'a': add a [songs.keyboard] table"), 2,
     "error: x.toml: song 'a': add a [songs.keyboard] table"),
    (OSError(errno.ENOSPC, "No space left on device", "/data/shards/x.parquet"), 2,
     "/data/shards/x.parquet: No space left on device; free some space"),
    (PermissionError(errno.EACCES, "Permission denied", "/root/w"), 2,
     "/root/w: Permission denied; choose a folder you can write"),
    (RuntimeError("boom [red]x[/red]"), 1, "internal error RuntimeError: boom [red]x[/red]; "
     "re-run with PANDORA_DEBUG=1"),
    (Interrupted("song s, stage track"), 130, "interrupted (song s, stage track); finished work "
     "is kept: re-run the same command to resume"),
    (KeyboardInterrupt(), 130, "error: interrupted; finished work"),
])
def test_failures_become_one_line_and_the_shared_exit_code(exc, code, says, capsys,
                                                           monkeypatch) -> None:
    monkeypatch.delenv(common.DEBUG_ENV, raising=False)
    got, err = _exit_of(exc, capsys)
    assert got == code
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and says in lines[0], err


def test_debug_env_shows_the_traceback(monkeypatch) -> None:
    monkeypatch.setenv(common.DEBUG_ENV, "1")
    with pytest.raises(RuntimeError), common.fail_on_user_error():
        raise RuntimeError("boom")


def test_check_output(tmp_path: Path) -> None:
    (tmp_path / "f").write_text("x")
    assert common.check_output(tmp_path / "new" / "deeper", "--out") == tmp_path / "new" / "deeper"
    assert not (tmp_path / "new").exists()  # checked, not created
    with pytest.raises(PandoraError, match=r"--out .*f/x: .*f is a file, not a folder"):
        common.check_output(tmp_path / "f" / "x", "--out")
    with pytest.raises(PandoraError, match="is a file, not a folder; choose another -w"):
        common.check_output(tmp_path / "f", "-w")
    with pytest.raises(PandoraError, match="is a folder; give a file name"):
        common.check_output(tmp_path, "--save", folder=False)
    with pytest.raises(PandoraError, match=r"MiB free .* MiB needed; free some space"):
        common.check_output(tmp_path / "big", "--out", need_mib=1e12)
    if os.geteuid() != 0:  # root writes anywhere
        ro = tmp_path / "ro"
        ro.mkdir(mode=0o500)
        with pytest.raises(PandoraError, match="cannot write in"):
            common.check_output(ro / "x", "--out")
