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


def test_info_lists_each_songs_figures_and_where_key_down_time_went(tmp_path: Path,
                                                                   monkeypatch) -> None:
    from cli import common
    from pandora_data import shards
    from pandora_data.metrics import COVERAGE_CAUSES
    from pandora_data.schema import EpisodeMeta
    from tests.data.test_shards import make_episode

    causes = dict(zip(COVERAGE_CAUSES, (0.6, 0.0, 0.05, 0.2, 0.0, 0.1, 0.02, 0.03, 0.0),
                      strict=True))
    figures = {"replay": {"f1": 0.75, "onset_f1": 0.875, "coverage": 0.6},
               "coverage_causes": {"replay": causes, "nominal_replay": causes}}
    eps = [(make_episode(10, seed=0), EpisodeMeta(song_id="new", task="", source="s",
                                                  license="CC0", extra={"episode": figures})),
           (make_episode(12, seed=1), EpisodeMeta(song_id="old", task="", source="s",
                                                  license="CC0", extra={}))]
    shards.write_dataset(eps, tmp_path / "ds")
    monkeypatch.setattr(common.console, "width", 200)  # one row per song, no wrapping
    res = RUNNER.invoke(app, ["info", str(tmp_path / "ds")])
    assert res.exit_code == 0, res.output
    new = next(ln for ln in res.output.splitlines() if "new" in ln)
    # plan: not planned 0.05 + let go 0.20; physics: missed 0.10 + late 0.02 + let go 0.03
    assert "0.750 / 0.875 / 0.600" in new and "0.250 / 0.150" in new
    old = next(ln for ln in res.output.splitlines() if "old" in ln)
    assert "- / - / -" in old  # shards built before the figures: a dash, not a crash
