from __future__ import annotations

from pathlib import Path

import pytest

from pandora_data import manifest
from pandora_data.errors import PandoraError


def _write(tmp_path: Path, text: str) -> Path:
    (tmp_path / "midi").mkdir(exist_ok=True)
    (tmp_path / "midi" / "a.mid").write_bytes(b"MThd")
    (tmp_path / "v.mp4").write_bytes(b"\0")
    p = tmp_path / "m.toml"
    p.write_text(text)
    return p


def test_load_resolves_relative_paths(tmp_path: Path) -> None:
    p = _write(tmp_path, """
[[songs]]
id = "stan-1"
video = "v.mp4"
midi = "midi/a.mid"
offset_s = 1.5
source = "me"
license = "CC0"

[[songs]]
id = "midi-only"
midi = "robopianist:rousseau/twinkle-twinkle-trimmed.mid"
""")
    songs = manifest.load(p)
    assert [s.id for s in songs] == ["stan-1", "midi-only"]
    assert songs[0].video == str((tmp_path / "v.mp4").resolve())
    assert songs[0].midi == str((tmp_path / "midi" / "a.mid").resolve())
    assert songs[0].offset_s == 1.5 and songs[0].provenance() == {"source": "me", "license": "CC0"}
    assert songs[1].midi_only and songs[1].midi.startswith("robopianist:")


def test_urls_are_kept(tmp_path: Path) -> None:
    p = _write(tmp_path, """
[[songs]]
id = "yt"
video = "https://www.youtube.com/watch?v=abc"
midi = "https://example.org/a.mid"
""")
    (s,) = manifest.load(p)
    assert s.video == "https://www.youtube.com/watch?v=abc" and s.midi == "https://example.org/a.mid"


@pytest.mark.parametrize(
    ("body", "needle"),
    [
        ('[[songs]]\nid = "Bad_Id"\nmidi = "midi/a.mid"\n', "field 'id'"),
        ('[[songs]]\nid = "a"\n', "field 'midi'"),
        ('[[songs]]\nid = "a"\nmidi = "nope.mid"\n', "file not found"),
        ('[[songs]]\nid = "a"\nmidi = "midi/a.mid"\nvideo = "missing.mp4"\n', "field 'video'"),
        ('[[songs]]\nid = "a"\nmidi = "midi/a.mid"\noffset_s = "soon"\n', "field 'offset_s'"),
        ('[[songs]]\nid = "a"\nmidi = "midi/a.mid"\nofset_s = 1\n', "field 'ofset_s'"),
        ('[[songs]]\nid = "a"\nmidi = "midi/a.mid"\n[[songs]]\nid = "a"\nmidi = "midi/a.mid"\n',
         "duplicate"),
        ('songs = []\n', "no [[songs]]"),
        ('[[songs]\nid=', "not valid TOML"),
        ('[[songs]]\nid = "a"\nmidi = "midi/a.mid"\nvideo = "v.mp4"\n'
         '[songs.keyboard]\ncorners = [[0, 0], [1, 0]]\nlowest_pitch = 21\n', "keyboard.corners"),
        ('[[songs]]\nid = "a"\nmidi = "midi/a.mid"\ntranspose = 9\n', "field 'transpose'"),
    ],
)
def test_bad_manifest_names_file_song_and_field(tmp_path: Path, body: str, needle: str) -> None:
    p = _write(tmp_path, body)
    with pytest.raises(PandoraError) as e:
        manifest.load(p)
    msg = str(e.value)
    assert "\n" not in msg
    assert str(p) in msg and needle in msg


def test_keyboard_override(tmp_path: Path) -> None:
    p = _write(tmp_path, """
[[songs]]
id = "a"
midi = "midi/a.mid"
video = "v.mp4"
[songs.keyboard]
corners = [[10, 300], [630, 300], [630, 200], [10, 200]]
lowest_pitch = 48
""")
    (s,) = manifest.load(p)
    assert s.keyboard is not None and s.keyboard.lowest_pitch == 48 and len(s.keyboard.corners) == 4


def test_single_target(tmp_path: Path) -> None:
    _write(tmp_path, "")
    (s,) = manifest.single(str(tmp_path / "midi" / "a.mid"), None)
    assert s.midi_only and s.id == "a"
    (vo,) = manifest.single(str(tmp_path / "v.mp4"), None)  # video-only: video stages
    assert vo.video and vo.midi is None and not vo.has_midi and vo.id == "v"
    (v,) = manifest.single(str(tmp_path / "v.mp4"), str(tmp_path / "midi" / "a.mid"))
    assert v.video and not v.midi_only
    with pytest.raises(PandoraError, match="not found"):
        manifest.single(str(tmp_path / "nothing.mp4"), None)


def test_bundled_manifests_load() -> None:
    root = Path(__file__).resolve().parents[2] / "manifests"
    songs = manifest.load(root / "demo.toml")
    assert {s.id for s in songs} == {"twinkle-twinkle", "nocturne"}


@pytest.mark.parametrize("url, want", [
    ("https://www.youtube.com/watch?v=dQw4w9WgXcQ", "yt-dqw4w9wgxcq-"),
    ("https://youtu.be/dQw4w9WgXcQ?t=3", "yt-dqw4w9wgxcq-"),
    ("https://m.youtube.com/watch?feature=share&v=abcdefghijk", "yt-abcdefghijk"),
    ("https://www.youtube.com/shorts/abcdefghijk", "yt-abcdefghijk"),
    ("https://example.com/media/clip.mp4?sig=1", "clip"),
])
def test_single_url_ids_come_from_the_video(url: str, want: str) -> None:
    """Every watch URL used to become id "watch": different videos then shared a work dir."""
    (s,) = manifest.single(url, None)
    assert s.id.startswith(want) and s.id != "watch"
    assert manifest._ID_RE.match(s.id)


def test_single_youtube_ids_differing_in_case_stay_apart() -> None:
    a = manifest.default_id("https://www.youtube.com/watch?v=abcDEFghijk")
    b = manifest.default_id("https://www.youtube.com/watch?v=ABCdefghijk")
    assert a != b and manifest._ID_RE.match(a) and manifest._ID_RE.match(b)


@pytest.mark.parametrize("value", ["nan", "inf", "-inf"])
def test_non_finite_offset_is_rejected(tmp_path: Path, value: str) -> None:
    _write(tmp_path, f'[[songs]]\nid = "a"\nmidi = "midi/a.mid"\noffset_s = {value}\n')
    with pytest.raises(PandoraError, match="offset_s.*finite"):
        manifest.load(tmp_path / "m.toml")


def test_video_only_song_and_song_with_neither(tmp_path: Path) -> None:
    (tmp_path / "v.mp4").write_bytes(b"x")
    p = tmp_path / "v.toml"
    p.write_text('[[songs]]\nid = "v"\nvideo = "v.mp4"\n')
    (s,) = manifest.load(p)
    assert s.midi is None and not s.has_midi and not s.midi_only
    p.write_text('[[songs]]\nid = "v"\n')
    with pytest.raises(PandoraError, match="field 'midi'.*video-only"):
        manifest.load(p)
