"""`pandora-data` as a user meets it: one clear line and a non-zero exit for bad input."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from typer.testing import CliRunner

from cli.data import app

RUNNER = CliRunner()


def _run(*args: str):
    return RUNNER.invoke(app, list(args))


def test_every_stage_is_a_verb() -> None:
    res = _run("--help")
    assert res.exit_code == 0
    for verb in ("fetch", "track", "calibrate", "depth", "align", "retarget", "build", "validate",
                 "info", "view", "models"):
        assert verb in res.output


def test_bad_manifest_is_one_line_without_traceback(tmp_path: Path) -> None:
    m = tmp_path / "m.toml"
    m.write_text('[[songs]]\nid = "a"\nmidi = "missing.mid"\n')
    res = _run("fetch", str(m), "--workdir", str(tmp_path / "w"))
    assert res.exit_code == 2
    lines = [ln for ln in res.output.splitlines() if ln.strip()]
    assert len(lines) == 1 and "field 'midi'" in lines[0] and "Traceback" not in res.output
    assert not (tmp_path / "w").exists()


def test_unknown_song_and_missing_file(tmp_path: Path) -> None:
    res = _run("fetch", str(Path(__file__).parents[2] / "manifests" / "demo.toml"),
               "--workdir", str(tmp_path / "w"), "--song", "nope")
    assert res.exit_code == 2 and "no song 'nope'" in res.output
    res = _run("track", str(tmp_path / "nothing.mp4"), "--workdir", str(tmp_path / "w"))
    assert res.exit_code == 2 and "not found" in res.output


def test_console_scripts_exist() -> None:
    bindir = Path(sys.executable).parent
    for exe in ("pandora-data", "pandora"):
        p = bindir / exe
        assert p.exists(), f"{exe} console script is not installed; run make setup"
    out = subprocess.run([str(bindir / "pandora-data"), "--help"], capture_output=True, text=True)
    assert out.returncode == 0 and "build" in out.stdout
