"""Manifests: TOML song lists, loaded and validated into :class:`Song` records.

A manifest is an array of ``[[songs]]`` tables; relative paths resolve against the manifest's folder::

    [[songs]]
    id = "stan-1"                                    # [a-z0-9-]+, unique
    video = "https://www.youtube.com/watch?v=..."    # URL or path; omitted for a MIDI-only song
    midi = "midi/stan-1.mid"                         # URL, path, or "robopianist:<name>"
    offset_s = 0.0                                   # optional override of the automatic alignment
    source = "..."; license = "..."                  # provenance, copied into reports and shards

Optional per-song tables: ``[songs.keyboard]`` (calibration override: ``corners`` as four [u, v]
pixels of the visible keyboard's front-left, front-right, back-right, back-left corners, and
``lowest_pitch``, the MIDI pitch of the leftmost fully visible white key) and ``transpose``
(octaves to shift out-of-range MIDI pitches by), and ``[songs.options]``: per-song stage options
(``[songs.options.retarget]`` with ``press_depth_m = 0.012``, or dotted keys), validated against the
stages' config dataclasses (:mod:`pandora_data.config`). Unknown keys are errors so typos never
pass silently.
"""

from __future__ import annotations

import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pandora_data.errors import PandoraError

_ID_RE = re.compile(r"^[a-z0-9-]+$")
_URL_RE = re.compile(r"^[a-z][a-z0-9+.-]*://", re.IGNORECASE)
ROBOPIANIST_SCHEME = "robopianist:"
_SONG_KEYS = {"id", "video", "midi", "offset_s", "source", "license", "keyboard", "transpose",
              "task", "options"}
_KEYBOARD_KEYS = {"corners", "lowest_pitch"}
_MAX_ABS_OFFSET_S = 3600.0


@dataclass(frozen=True)
class KeyboardOverride:
    corners: tuple[tuple[float, float], ...]
    lowest_pitch: int


@dataclass(frozen=True)
class Song:
    """One song of a manifest.

    Attributes:
        id: unique id, ``[a-z0-9-]+``; names the work dir and the episode.
        midi: URL, absolute path, or ``robopianist:<relative path in robopianist/music/data>``.
        video: URL or absolute path, or None for a MIDI-only song.
        offset_s: manual alignment override (video time of MIDI time 0, s), or None for automatic.
    """

    id: str
    midi: str
    video: str | None = None
    offset_s: float | None = None
    source: str = ""
    license: str = ""
    task: str = ""
    transpose: int = 0
    keyboard: KeyboardOverride | None = None
    manifest: str = ""
    extra: dict[str, Any] = field(default_factory=dict)
    options: dict[str, Any] = field(default_factory=dict)

    @property
    def midi_only(self) -> bool:
        return self.video is None

    def provenance(self) -> dict[str, str]:
        return {"source": self.source, "license": self.license}


def is_url(s: str) -> bool:
    return bool(_URL_RE.match(s))


def _err(file: Path | str, song: str | None, fld: str | None, msg: str) -> PandoraError:
    where = str(file)
    if song is not None:
        where += f": song {song!r}"
    if fld is not None:
        where += f", field {fld!r}"
    return PandoraError(f"{where}: {msg}")


def _resolve(base: Path, value: str) -> str:
    if is_url(value) or value.startswith(ROBOPIANIST_SCHEME):
        return value
    p = Path(value).expanduser()
    return str(p if p.is_absolute() else (base / p).resolve())


def load(path: Path | str) -> list[Song]:
    """Loads and validates a manifest; raises :class:`PandoraError` naming file, song and field."""
    path = Path(path)
    if not path.exists():
        raise PandoraError(f"{path}: manifest not found; pass a .toml manifest or a video/MIDI path")
    try:
        doc = tomllib.loads(path.read_text())
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
        raise _err(path, None, None, f"not valid TOML ({e})") from None
    unknown_top = set(doc) - {"songs", "defaults"}
    if unknown_top:
        raise _err(path, None, sorted(unknown_top)[0], "unknown top-level key; expected [[songs]]")
    songs_raw = doc.get("songs")
    if not isinstance(songs_raw, list) or not songs_raw:
        raise _err(path, None, "songs", "no [[songs]] entries; add at least one [[songs]] table")
    base = path.parent.resolve()
    songs: list[Song] = []
    seen: set[str] = set()
    for i, raw in enumerate(songs_raw):
        sid = raw.get("id") if isinstance(raw, dict) else None
        label = sid if isinstance(sid, str) else f"#{i + 1}"
        songs.append(_parse_song(path, base, raw, label))
        if songs[-1].id in seen:
            raise _err(path, label, "id", "duplicate id; every song id must be unique")
        seen.add(songs[-1].id)
    return songs


def _parse_song(path: Path, base: Path, raw: Any, label: str) -> Song:
    if not isinstance(raw, dict):
        raise _err(path, label, None, "each [[songs]] entry must be a table")
    unknown = set(raw) - _SONG_KEYS
    if unknown:
        k = sorted(unknown)[0]
        raise _err(path, label, k, f"unknown field; allowed: {', '.join(sorted(_SONG_KEYS))}")
    sid = raw.get("id")
    if not isinstance(sid, str) or not _ID_RE.match(sid):
        raise _err(path, label, "id", "missing or invalid; use lowercase letters, digits and '-'")
    midi = raw.get("midi")
    if not isinstance(midi, str) or not midi.strip():
        raise _err(path, label, "midi", "missing; give a MIDI path or URL")
    midi = _resolve(base, midi)
    if not is_url(midi) and not midi.startswith(ROBOPIANIST_SCHEME) and not Path(midi).exists():
        raise _err(path, label, "midi", f"file not found: {midi}")
    video = raw.get("video")
    if video is not None:
        if not isinstance(video, str) or not video.strip():
            raise _err(path, label, "video", "must be a URL or a path (or omitted for MIDI-only)")
        video = _resolve(base, video)
        if not is_url(video) and not Path(video).exists():
            raise _err(path, label, "video", f"file not found: {video}")
    offset = raw.get("offset_s")
    if offset is not None:
        if isinstance(offset, bool) or not isinstance(offset, int | float):
            raise _err(path, label, "offset_s", "must be a number of seconds")
        if abs(offset) > _MAX_ABS_OFFSET_S:
            raise _err(path, label, "offset_s", f"|offset| > {_MAX_ABS_OFFSET_S:.0f} s is absurd")
        offset = float(offset)
    for k in ("source", "license", "task"):
        if k in raw and not isinstance(raw[k], str):
            raise _err(path, label, k, "must be a string")
    transpose = raw.get("transpose", 0)
    if isinstance(transpose, bool) or not isinstance(transpose, int) or abs(transpose) > 3:
        raise _err(path, label, "transpose", "must be an integer number of octaves in -3..3")
    keyboard = None
    if "keyboard" in raw:
        keyboard = _parse_keyboard(path, label, raw["keyboard"])
        if video is None:
            raise _err(path, label, "keyboard", "a keyboard override needs a video")
    options = _parse_options(path, label, raw.get("options", {}))
    return Song(
        id=sid, midi=midi, video=video, offset_s=offset, source=raw.get("source", ""),
        license=raw.get("license", ""), task=raw.get("task", ""), transpose=transpose,
        keyboard=keyboard, manifest=str(path), options=options,
    )


def _parse_options(path: Path, label: str, table: Any) -> dict[str, Any]:
    """``[songs.options]``: per-song stage options (``[songs.options.retarget]`` tables or
    dotted keys), checked against the stages' config dataclasses now, not when the stage runs."""
    from pandora_data.config import check_options, flatten_options

    if not isinstance(table, dict):
        raise _err(path, label, "options", "must be a table, e.g. [songs.options.retarget]")
    options = flatten_options(table)
    try:
        check_options(options, where=f"{path}: song {label!r}, field 'options'")
    except PandoraError as e:
        raise PandoraError(str(e)) from None
    return options


def _parse_keyboard(path: Path, label: str, kb: Any) -> KeyboardOverride:
    if not isinstance(kb, dict) or set(kb) - _KEYBOARD_KEYS:
        raise _err(path, label, "keyboard", "must be a table with 'corners' and 'lowest_pitch'")
    corners = kb.get("corners")
    ok = (
        isinstance(corners, list) and len(corners) == 4
        and all(isinstance(c, list) and len(c) == 2
                and all(isinstance(v, int | float) for v in c) for c in corners)
    )
    if not ok:
        raise _err(path, label, "keyboard.corners", "must be four [u, v] pixel pairs")
    lp = kb.get("lowest_pitch")
    if isinstance(lp, bool) or not isinstance(lp, int) or not 21 <= lp <= 108:
        raise _err(path, label, "keyboard.lowest_pitch", "must be a MIDI pitch in 21..108")
    return KeyboardOverride(tuple((float(u), float(v)) for u, v in corners), lp)


def single(source: str, midi: str | None, song_id: str | None = None) -> list[Song]:
    """A one-song manifest from a URL/path given on the command line.

    ``source`` may be a video (then ``midi`` is required) or a MIDI file (MIDI-only song).
    """
    src = source if is_url(source) else str(Path(source).expanduser().resolve())
    lower = source.lower().split("?")[0]
    is_midi = lower.endswith((".mid", ".midi"))
    if not is_url(source) and not Path(src).exists():
        raise PandoraError(f"{source}: file not found; pass a manifest, a video or a MIDI path/URL")
    if is_midi:
        video, midi_s = None, src
    else:
        if midi is None:
            raise PandoraError(f"{source}: a video needs its MIDI; add --midi PATH_OR_URL")
        video = src
        midi_s = midi if is_url(midi) else str(Path(midi).expanduser().resolve())
        if not is_url(midi_s) and not Path(midi_s).exists():
            raise PandoraError(f"--midi {midi}: file not found")
    sid = song_id or _slug(Path(lower).stem or "song")
    return [Song(id=sid, midi=midi_s, video=video, manifest="<command line>")]


def _slug(s: str) -> str:
    s = re.sub(r"[^a-z0-9]+", "-", s.lower()).strip("-")
    return s or "song"


def load_any(target: str, midi: str | None = None) -> list[Song]:
    """A manifest path (``.toml``), or a single video/MIDI URL or path."""
    if target.endswith(".toml"):
        if midi is not None:
            raise PandoraError("--midi is only for a single video; put MIDI paths in the manifest")
        return load(target)
    return single(target, midi)
