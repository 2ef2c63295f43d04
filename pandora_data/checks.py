"""Sanity checks against silently wrong data: inputs that run through without an error but yield
a dataset that is not what the user thinks (a MIDI of another, longer piece; a cut shard file).

Each check raises :class:`~pandora_data.errors.PandoraError` (one line: what, where, how to fix)
when the data is clearly wrong, and otherwise returns figures for the stage report.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from pandora_data.errors import PandoraError, StageError

# align: at least this share of the MIDI's notes must fall inside the video when the MIDI is much
# longer than the video (a MIDI of the whole piece against a short clip, or of another piece).
MIN_NOTES_IN_VIDEO = 0.5
_LONG_MIDI_RATIO = 2.0  # "much longer": MIDI note span over the video span
_LONG_MIDI_SLACK_S = 10.0  # plus this, so short clips with lead-in/out are never flagged


def midi_in_video(song_id: str, n_notes_midi: int, n_notes_episode: int, midi_span_s: float,
                  video_span_s: float) -> dict[str, Any]:
    """Checks that a MIDI is not far longer than the video it was aligned to.

    Args:
        song_id: for the message.
        n_notes_midi: notes in the whole MIDI.
        n_notes_episode: notes inside the video window after alignment.
        midi_span_s: first onset to last note end of the MIDI (s).
        video_span_s: the video's usable duration (s).

    Returns:
        Report fields: ``notes_share``, ``midi_span_s``, ``video_span_s``.

    Raises:
        StageError: the MIDI is much longer than the video and most of its notes fall outside.
    """
    share = n_notes_episode / n_notes_midi if n_notes_midi else 0.0
    long = midi_span_s > _LONG_MIDI_RATIO * video_span_s + _LONG_MIDI_SLACK_S
    if long and share < MIN_NOTES_IN_VIDEO:
        raise StageError(
            f"song {song_id!r}: the MIDI spans {midi_span_s:.0f} s but the video only "
            f"{video_span_s:.0f} s, so {100 * (1 - share):.0f} % of its {n_notes_midi} notes fall "
            "outside the video; give the MIDI of this video (or cut the MIDI to the filmed part)")
    return {"notes_share": round(share, 4), "midi_span_s": round(midi_span_s, 3),
            "video_span_s": round(video_span_s, 3)}


def shard_files(root: Path | str) -> list[str]:
    """Cheap whole-dataset check for ``info`` and ``train`` (no data decoding): meta/info.json is
    JSON, the episode table is readable, and every data file exists, is a whole Parquet file and
    holds the rows the episode table says.

    Returns:
        Problems, one line each (empty: the files are whole).
    """
    import pyarrow.parquet as pq

    root = Path(root)
    info_p = root / "meta" / "info.json"
    if not info_p.is_file():
        return [f"{root}: not a shards folder (no meta/info.json); write one with "
                "`pandora-data build`"]
    try:
        info = json.loads(info_p.read_text())
    except (OSError, UnicodeDecodeError, ValueError) as e:
        return [f"{info_p}: not valid JSON ({str(e).splitlines()[0]}); rebuild the dataset with "
                "`pandora-data build`"]
    if not isinstance(info, dict) or "data_path" not in info or "features" not in info:
        return [f"{info_p}: not a LeRobot info.json (no data_path/features); rebuild the dataset"]
    eps_dir = root / "meta" / "episodes"
    eps_files = sorted(eps_dir.rglob("*.parquet")) if eps_dir.is_dir() else []
    if not eps_files:
        return [f"{eps_dir}: no episode table; rebuild the dataset with `pandora-data build`"]
    rows: list[dict] = []
    for p in eps_files:
        try:
            rows += pq.read_table(p).to_pylist()
        except (OSError, ValueError) as e:  # pyarrow raises ArrowInvalid (a ValueError)
            return [f"{p}: unreadable ({str(e).splitlines()[0]}); the dataset is damaged: "
                    "rebuild it"]
    want: dict[tuple[int, int], int] = {}
    for e in rows:
        key = (int(e.get("data/chunk_index", 0)), int(e.get("data/file_index", 0)))
        want[key] = want.get(key, 0) + int(e.get("length", 0))
    problems = []
    for (chunk, file), n in sorted(want.items()):
        try:
            p = root / str(info["data_path"]).format(chunk_index=chunk, file_index=file)
        except (KeyError, ValueError, IndexError):
            return [f"{info_p}: data_path {info['data_path']!r} is not a LeRobot path template; "
                    "rebuild the dataset"]
        if not p.is_file():
            problems.append(f"{p}: missing (episodes table lists {n} frames in it); the dataset "
                            "is incomplete: rebuild it")
            continue
        try:
            got = pq.ParquetFile(p).metadata.num_rows
        except (OSError, ValueError) as e:
            problems.append(f"{p}: not a whole Parquet file ({str(e).splitlines()[0]}); the "
                            "dataset is truncated or damaged: rebuild it")
            continue
        if got != n:
            problems.append(f"{p}: holds {got} frames, the episodes table says {n}; rebuild the "
                            "dataset")
    total = info.get("total_frames")
    if not problems and isinstance(total, int) and total != sum(want.values()):
        problems.append(f"{info_p}: total_frames {total} but the episodes hold "
                        f"{sum(want.values())}; rebuild the dataset")
    return problems


def require_whole_shards(root: Path | str, option: str = "") -> None:
    """Raises a one-line :class:`PandoraError` naming the first problem of :func:`shard_files`
    (prefixed with ``option``, e.g. ``"--dataset"``)."""
    problems = shard_files(root)
    if problems:
        more = f" (and {len(problems) - 1} more; see `pandora-data validate`)" \
            if len(problems) > 1 else ""
        raise PandoraError(f"{option + ' ' if option else ''}{problems[0]}{more}")
