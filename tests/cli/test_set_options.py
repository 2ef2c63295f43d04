"""`--set stage.field=value` and the named flags: one config per stage, layered over the manifest."""

from __future__ import annotations

import json
from pathlib import Path

from typer.testing import CliRunner

from cli.data import app

RUNNER = CliRunner()
_TWINKLE = "robopianist:rousseau/twinkle-twinkle-trimmed.mid"


def _manifest(tmp_path: Path, options: str = "") -> Path:
    m = tmp_path / "m.toml"
    m.write_text(f'[[songs]]\nid = "a"\nmidi = "{_TWINKLE}"\n{options}')
    return m


def _one_line_error(res) -> str:
    assert res.exit_code == 2, res.output
    lines = [ln for ln in res.output.splitlines() if ln.strip()]
    assert len(lines) == 1 and "Traceback" not in res.output, res.output
    return lines[0]


def test_bad_assignments_fail_before_any_work(tmp_path: Path) -> None:
    m, w = _manifest(tmp_path), tmp_path / "w"
    for args, needle in ((["--set", "align.lead_in"], "stage.field=value"),
                         (["--set", "align.nosuch=1"], "unknown option 'align.nosuch'"),
                         (["--set", "align.drift=maybe"], "true or false"),
                         (["--set", "nostage.x=1"], "unknown option prefix 'nostage'"),
                         (["--max-height", "0"], "--max-height 0 (fetch.max_height): give a positive")):
        line = _one_line_error(RUNNER.invoke(app, ["align", str(m), "-w", str(w), *args]))
        assert needle in line, line
    assert not w.exists()


def test_set_overrides_the_manifest_and_is_hashed(tmp_path: Path) -> None:
    m = _manifest(tmp_path, "[songs.options.align]\nlead_in_s = 0.4\n")
    w = tmp_path / "w"
    res = RUNNER.invoke(app, ["align", str(m), "-w", str(w), "--set", "align.lead_in_s=0.25"])
    assert res.exit_code == 0, res.output
    rep = json.loads((w / "a" / "reports" / "align.json").read_text())
    assert rep["lead_in_s"] == 0.25 and rep["inputs"]["params"]["value"]["lead_in_s"] == 0.25
    res = RUNNER.invoke(app, ["align", str(m), "-w", str(w), "--only"])
    assert res.exit_code == 0 and "align:ok" in res.output  # the manifest's 0.4: not skipped
    rep = json.loads((w / "a" / "reports" / "align.json").read_text())
    assert rep["lead_in_s"] == 0.4
