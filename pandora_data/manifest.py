"""Manifests: TOML song lists, loaded and validated into :class:`Song` records.

A manifest is an array of ``[[songs]]`` tables; relative paths resolve against the manifest's folder::

    [[songs]]
    id = "stan-1"                                    # [a-z0-9-]+, unique
    video = "https://www.youtube.com/watch?v=..."    # URL or path; omitted for a MIDI-only song
    midi = "midi/stan-1.mid"                         # URL, path, or "robopianist:<name>";
                                                     # omitted for a video-only song
    offset_s = 0.0                                   # optional override of the automatic alignment
    source = "..."; license = "..."                  # provenance, copied into reports and shards

Optional per-song tables: ``[songs.keyboard]`` (calibration override: ``corners`` as four [u, v]
pixels of the visible keyboard's front-left, front-right, back-right, back-left corners, and
``lowest_pitch``, the MIDI pitch of the leftmost fully visible white key) and ``transpose``
(octaves to shift out-of-range MIDI pitches by), and ``[songs.options]``: per-song stage options
(``[songs.options.retarget]`` with ``press_depth_m = 0.012``, or dotted keys), validated against the
stages' config dataclasses (:mod:`pandora_data.config`). A top-level ``[defaults.options]`` table
(``[defaults.options.retarget]``) gives options to every song; a song's own win. Unknown keys are
errors so typos never pass silently.

A song needs a MIDI, a video, or both. A video-only song (no ``midi``) runs the video stages
(fetch, track, calibrate, depth) and ``view``; align and later stages need the MIDI and say so.
"""

from __future__ import annotations

import math
import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pandora_data.errors import PandoraError

_ID_RE = re.compile(r"^[a-z0-9-]+$")
_URL_RE = re.compile(r"^[a-z][a-z0-9+.-]*://", re.IGNORECASE)
ROBOPIANIST_SCHEME = "robopianist:"
MUSIC21_SCHEME = "music21:"  # a score of music21's bundled corpus (pandora_data.music.corpus)
_MIDI_SCHEMES = (ROBOPIANIST_SCHEME, MUSIC21_SCHEME)
_SONG_KEYS = {"id", "video", "midi", "offset_s", "source", "license", "keyboard", "transpose",
              "task", "options"}
_KEYBOARD_KEYS = {"corners", "lowest_pitch"}
_MAX_ABS_OFFSET_S = 3600.0
_YOUTUBE_HOSTS = ("youtube.com", "www.youtube.com", "m.youtube.com", "music.youtube.com",
                  "youtu.be", "www.youtube-nocookie.com", "youtube-nocookie.com")
_ID_HASH_CHARS = 6
_YOUTUBE_ID_RE = re.compile(r"^[A-Za-z0-9_-]{6,}$")


@dataclass(frozen=True)
class KeyboardOverride:
    corners: tuple[tuple[float, float], ...]
    lowest_pitch: int


@dataclass(frozen=True)
class Song:
    """One song of a manifest.

    Attributes:
        id: unique id, ``[a-z0-9-]+``; names the work dir and the episode.
        midi: URL, absolute path, ``robopianist:<relative path in robopianist/music/data>`` or
            ``music21:<music21 corpus path>``;
            None for a video-only song (video stages only).
        video: URL or absolute path, or None for a MIDI-only song.
        offset_s: manual alignment override (video time of MIDI time 0, s), or None for automatic.
    """

    id: str
    midi: str | None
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

    @property
    def has_midi(self) -> bool:
        return self.midi is not None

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
    if is_url(value) or value.startswith(_MIDI_SCHEMES):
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
    defaults = _parse_defaults(path, doc.get("defaults", {}))
    songs: list[Song] = []
    seen: set[str] = set()
    for i, raw in enumerate(songs_raw):
        sid = raw.get("id") if isinstance(raw, dict) else None
        label = sid if isinstance(sid, str) else f"#{i + 1}"
        songs.append(_parse_song(path, base, raw, label, defaults))
        if songs[-1].id in seen:
            raise _err(path, label, "id", "duplicate id; every song id must be unique")
        seen.add(songs[-1].id)
    return songs


def _parse_defaults(path: Path, table: Any) -> dict[str, Any]:
    """``[defaults.options]``: stage options of every song (a song's own ``[songs.options]``
    win), e.g. a corpus's cheaper retarget settings."""
    if not isinstance(table, dict):
        raise _err(path, None, "defaults", "must be a table, e.g. [defaults.options.retarget]")
    unknown = set(table) - {"options"}
    if unknown:
        raise _err(path, None, f"defaults.{sorted(unknown)[0]}",
                   "unknown field; [defaults] holds only options ([defaults.options.<stage>])")
    return _parse_options(path, None, table.get("options", {}))


def _parse_song(path: Path, base: Path, raw: Any, label: str,
                defaults: dict[str, Any] | None = None) -> Song:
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
    if midi is None and raw.get("video") is None:
        raise _err(path, label, "midi", "missing; give a MIDI path or URL (or a video, for a "
                   "video-only song)")
    if midi is not None:
        if not isinstance(midi, str) or not midi.strip():
            raise _err(path, label, "midi", "must be a MIDI path or URL (or omitted for a "
                       "video-only song)")
        midi = _resolve(base, midi)
        if (not is_url(midi) and not midi.startswith(_MIDI_SCHEMES)
                and not Path(midi).is_file()):
            raise _err(path, label, "midi", f"file not found: {midi}")
    video = raw.get("video")
    if video is not None:
        if not isinstance(video, str) or not video.strip():
            raise _err(path, label, "video", "must be a URL or a path (or omitted for MIDI-only)")
        video = _resolve(base, video)
        if not is_url(video) and not Path(video).is_file():
            raise _err(path, label, "video", f"file not found: {video}")
    offset = raw.get("offset_s")
    if offset is not None:
        if isinstance(offset, bool) or not isinstance(offset, int | float):
            raise _err(path, label, "offset_s", "must be a number of seconds")
        if not math.isfinite(offset):
            raise _err(path, label, "offset_s", f"is {offset}; give a finite number of seconds "
                       "(or omit it for automatic alignment)")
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
    options = {**(defaults or {}), **_parse_options(path, label, raw.get("options", {}))}
    return Song(
        id=sid, midi=midi, video=video, offset_s=offset, source=raw.get("source", ""),
        license=raw.get("license", ""), task=raw.get("task", ""), transpose=transpose,
        keyboard=keyboard, manifest=str(path), options=options,
    )


def _parse_options(path: Path, label: str | None, table: Any) -> dict[str, Any]:
    """``[songs.options]`` (``label`` the song) or ``[defaults.options]`` (``label`` None): stage
    options (``[songs.options.retarget]`` tables or dotted keys), checked against the stages'
    config dataclasses now, not when the stage runs."""
    from pandora_data.config import check_options, flatten_options

    if label is None:
        fld, example, where = "defaults.options", "[defaults.options.retarget]", "[defaults.options]"
    else:
        fld, example, where = "options", "[songs.options.retarget]", f"song {label!r}, field 'options'"
    if not isinstance(table, dict):
        raise _err(path, label, fld, f"must be a table, e.g. {example}")
    options = flatten_options(table)
    try:
        check_options(options, where=f"{path}: {where}")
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
                and all(isinstance(v, int | float) and not isinstance(v, bool)
                        and math.isfinite(v) for v in c) for c in corners)
    )
    if not ok:
        raise _err(path, label, "keyboard.corners", "must be four [u, v] pixel pairs (finite "
                   "numbers), e.g. corners = [[10, 300], [630, 300], [630, 200], [10, 200]]")
    lp = kb.get("lowest_pitch")
    if isinstance(lp, bool) or not isinstance(lp, int) or not 21 <= lp <= 108:
        raise _err(path, label, "keyboard.lowest_pitch", "must be a MIDI pitch in 21..108")
    return KeyboardOverride(tuple((float(u), float(v)) for u, v in corners), lp)


def single(source: str, midi: str | None, song_id: str | None = None) -> list[Song]:
    """A one-song manifest from a URL/path given on the command line.

    ``source`` may be a video (with ``midi``, or without it for a video-only song) or a MIDI
    file (a MIDI-only song). A YouTube URL's song id is its video id (see :func:`default_id`).
    """
    src = source if is_url(source) else str(Path(source).expanduser().resolve())
    lower = source.lower().split("?")[0]
    is_midi = lower.endswith((".mid", ".midi"))
    if not is_url(source) and not Path(src).exists():
        raise PandoraError(f"{source}: file not found; pass a manifest, a video or a MIDI path/URL")
    if not is_url(source) and Path(src).is_dir():
        raise PandoraError(f"{source}: is a folder; pass a manifest (.toml), a video or a MIDI "
                           "file")
    if is_midi:
        if midi is not None:
            raise PandoraError(f"--midi {midi}: {source} is already a MIDI file; give a video "
                               "as the target, or drop --midi")
        video, midi_s = None, src
    else:
        video = src
        midi_s = None  # a video-only song: the video stages run, align needs --midi
        if midi is not None:
            midi_s = midi if is_url(midi) else str(Path(midi).expanduser().resolve())
            if not is_url(midi_s) and not Path(midi_s).is_file():
                raise PandoraError(f"--midi {midi}: file not found")
    sid = song_id or default_id(source)
    return [Song(id=sid, midi=midi_s, video=video, manifest="<command line>")]


def default_id(source: str) -> str:
    """The song id for a single target: a YouTube URL's video id (so that two videos never share
    a work dir), else the file name's stem."""
    vid = youtube_id(source)
    if vid is not None:
        sid = "yt-" + _slug(vid)
        if _slug(vid) != vid:  # ids are case-sensitive: keep ones differing in case apart
            import hashlib

            sid += "-" + hashlib.sha1(vid.encode()).hexdigest()[:_ID_HASH_CHARS]
        return sid
    if is_url(source):
        from urllib.parse import urlsplit

        stem = Path(urlsplit(source).path).stem
        return _slug(stem or urlsplit(source).hostname or "song")
    return _slug(Path(source.lower()).stem or "song")


def youtube_id(url: str) -> str | None:
    """The video id of a YouTube watch / short / embed / youtu.be URL, else None."""
    from urllib.parse import parse_qs, urlsplit

    if not is_url(url):
        return None
    u = urlsplit(url)
    host = (u.hostname or "").lower()
    if host not in _YOUTUBE_HOSTS:
        return None
    cand = None
    if host == "youtu.be":
        cand = u.path.strip("/").split("/")[0]
    elif u.path.rstrip("/") == "/watch":
        cand = (parse_qs(u.query).get("v") or [None])[0]
    else:
        parts = [p for p in u.path.split("/") if p]
        if len(parts) >= 2 and parts[0] in ("shorts", "embed", "live", "v"):
            cand = parts[1]
    return cand if cand and _YOUTUBE_ID_RE.match(cand) else None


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
