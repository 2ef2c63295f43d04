"""The `pandora` CLI: train / eval / finetune verbs, and one-line user errors."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest
from typer.testing import CliRunner

from cli.main import app

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "policy"))
from policy_fixtures import write_synthetic_shards  # noqa: E402

runner = CliRunner()


@pytest.fixture(scope="module")
def shards(tmp_path_factory) -> Path:
    return write_synthetic_shards(tmp_path_factory.mktemp("cli") / "shards", 2, 12)


def _one_line_error(result) -> str:
    assert result.exit_code != 0
    text = (result.stderr or "") + (result.stdout or "")
    assert "Traceback" not in text
    lines = [ln for ln in text.strip().splitlines() if ln.strip()]
    assert len(lines) == 1, text
    return lines[0]


def test_train_then_resume(shards: Path, tmp_path: Path) -> None:
    out = tmp_path / "runs" / "tiny"
    args = ["train", "--dataset", str(shards), "--out", str(out), "--epochs", "1",
            "--batch-size", "8", "--down-dims", "16,32", "--max-steps", "2", "--threads", "1",
            "--val-fraction", "0", "--no-progress"]
    res = runner.invoke(app, args)
    assert res.exit_code == 0, res.output
    assert "trained 2 steps" in res.stdout
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["policy"]["down_dims"] == [16, 32] and cfg["policy"]["residual"] is True
    assert "already holds a run" in _one_line_error(runner.invoke(app, args))
    res = runner.invoke(app, [*args[:-3], "--no-progress", "--resume", "--max-steps", "3"])
    assert res.exit_code == 0, res.output
    assert "trained 3 steps" in res.stdout


def test_no_residual_is_recorded(shards: Path, tmp_path: Path) -> None:
    out = tmp_path / "abs"
    res = runner.invoke(app, ["train", "--dataset", str(shards), "--out", str(out),
                              "--epochs", "1", "--down-dims", "16,32", "--max-steps", "1",
                              "--no-residual", "--threads", "1", "--no-progress"])
    assert res.exit_code == 0, res.output
    assert json.loads((out / "config.json").read_text())["policy"]["residual"] is False


def test_user_errors_are_one_line(shards: Path, tmp_path: Path) -> None:
    line = _one_line_error(runner.invoke(app, ["train", "--dataset", str(tmp_path / "none"),
                                               "--out", str(tmp_path / "r")]))
    assert "not a shard store" in line
    line = _one_line_error(runner.invoke(app, ["train", "--dataset", str(shards), "--out",
                                               str(tmp_path / "r"), "--down-dims", "a,b"]))
    assert "--down-dims" in line
    line = _one_line_error(runner.invoke(app, ["train", "--dataset", str(shards), "--out",
                                               str(tmp_path / "r"), "--down-dims", "12,24"]))
    assert "GroupNorm" in line
    line = _one_line_error(runner.invoke(app, ["eval", "--checkpoint", str(tmp_path / "nope"),
                                               "--dataset", str(shards)]))
    assert "no such run dir" in line
    line = _one_line_error(runner.invoke(app, ["train", "--dataset", str(shards), "--out",
                                               str(tmp_path / "r2"), "--device", "cuda"])) \
        if not __import__("torch").cuda.is_available() else "no CUDA device"
    assert "no CUDA device" in line


def test_verbs_exist() -> None:
    res = runner.invoke(app, ["--help"])
    assert res.exit_code == 0
    for verb in ("train", "eval", "finetune"):
        assert verb in res.stdout
    res = runner.invoke(app, ["finetune", "--help"])
    assert res.exit_code == 0 and "--checkpoint" in res.stdout
