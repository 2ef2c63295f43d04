"""A real clip with no MIDI (fingertip tracks only): the video stages run, align says it needs one."""

from __future__ import annotations

import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from test_bad_inputs import message_lines, run_script  # noqa: E402

from tests.conftest import fixture_path  # noqa: E402


def test_real_clip_without_midi_fetches_and_calibrates(tmp_path: Path) -> None:
    video = fixture_path("piano/overhead_scarlatti.mp4")
    m = tmp_path / "scarlatti.toml"
    m.write_text(f'[[songs]]\nid = "scarlatti"\nvideo = "{video}"\nlicense = "local testing"\n')
    work = tmp_path / "w"
    p = run_script("pandora-data", "fetch", m, "-w", work)
    assert p.returncode == 0 and "video-only song (no midi)" in p.stderr, p.stderr
    assert not (work / "scarlatti" / "source" / "song.mid").exists()
    p = run_script("pandora-data", "calibrate", "--only", m, "-w", work)
    assert p.returncode == 0, p.stderr
    rep = json.loads((work / "scarlatti" / "reports" / "calibrate.json").read_text())
    assert rep["midi_notes"] is None and rep["inputs"]["midi"] is None
    lo, hi = rep["pitch_range"]
    assert hi - lo + 1 >= 60
    p = run_script("pandora-data", "align", m, "-w", work)
    assert p.returncode == 2, p.stderr
    (line,) = message_lines(p)
    assert "song 'scarlatti' has no MIDI: align and later stages need one" in line
    assert str(m) in line and not (work / "scarlatti" / "reports" / "align.json").exists()
