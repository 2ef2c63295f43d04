from __future__ import annotations

from pathlib import Path

import pytest

from pandora_data import workdir
from pandora_data.workdir import SongDir


def test_atomic_path_renames_only_on_success(tmp_path: Path) -> None:
    dest = tmp_path / "a" / "out.json"
    with pytest.raises(RuntimeError), workdir.atomic_path(dest) as tmp:
        tmp.write_text("half")
        raise RuntimeError("interrupted")
    assert not dest.exists()
    assert list((tmp_path / "a").iterdir()) == []
    workdir.write_json(dest, {"x": 1})
    assert dest.read_text().strip().startswith("{")


def test_songdir_video_ignores_info_and_temporaries(tmp_path: Path) -> None:
    wd = SongDir.of(tmp_path, "s")
    assert wd.video() is None
    wd.source_dir.mkdir(parents=True)
    wd.video_info.write_text("{}")
    (wd.source_dir / ".tmp-123.mp4").write_bytes(b"x")
    assert wd.video() is None
    wd.video_path("webm").write_bytes(b"x")
    assert wd.video() == wd.source_dir / "video.webm"
    assert workdir.clean_temporaries(wd.root) == 1


def test_file_hash_changes_with_content(tmp_path: Path) -> None:
    p = tmp_path / "f"
    p.write_bytes(b"a")
    h1 = workdir.file_hash(p)
    p.write_bytes(b"b")
    assert h1 != workdir.file_hash(p) and h1.startswith("sha256:")
