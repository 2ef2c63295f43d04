"""Song-level train/val/test splits, a function of the song id alone.

A song's split is fixed by a hash of its id: ``u = first 8 bytes of sha256(id) / 2**64`` in
[0, 1); ``u < 0.8`` -> train, ``u < 0.9`` -> val, else test. So a song keeps its split in every
dataset it is built into (no test song leaks into another build's train split), whatever the
manifest order or the other songs. Episodes are written train first, then val, then test (each in
manifest order), so each split is one contiguous episode range, which meta/info.json ``splits``
gives as LeRobot does: ``{"train": "0:8", "val": "8:9", "test": "9:10"}`` (empty splits left out).
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence

from pandora_data.errors import PandoraError

SPLITS = ("train", "val", "test")  # write order
FRACTIONS = (0.8, 0.1, 0.1)  # expected share of songs per split
ALL = "all"  # the selector for every episode, whatever its split
_HASH_BYTES = 8


def song_hash(song_id: str) -> float:
    """The song's ``u`` in [0, 1) (see the module docstring): its split, and its rank in a split
    (the first N songs of a split by ``u`` are a subset of its first M > N, whatever the dataset)."""
    digest = hashlib.sha256(song_id.encode("utf-8")).digest()[:_HASH_BYTES]
    return int.from_bytes(digest, "big") / float(1 << (8 * _HASH_BYTES))


def split_of(song_id: str) -> str:
    """The split of a song: ``train``, ``val`` or ``test`` (see the module docstring)."""
    u = song_hash(song_id)
    edge = 0.0
    for name, frac in zip(SPLITS, FRACTIONS, strict=True):
        edge += frac
        if u < edge:
            return name
    return SPLITS[-1]


def ranges(splits: Sequence[str]) -> dict[str, str]:
    """info.json ``splits`` of episodes whose splits are ``splits`` (in episode order).

    Raises:
        PandoraError: the episodes are not grouped train, val, test.
    """
    out: dict[str, str] = {}
    start = 0
    for name in SPLITS:
        n = sum(1 for s in splits if s == name)
        if n and any(s != name for s in splits[start:start + n]):
            raise PandoraError(f"episodes are not ordered by split ({', '.join(SPLITS)})")
        if n:
            out[name] = f"{start}:{start + n}"
        start += n
    return out


def parse_range(text: str) -> range:
    """``"a:b"`` -> ``range(a, b)``; raises ValueError when malformed."""
    a, b = text.split(":")
    lo, hi = int(a), int(b)
    if not 0 <= lo <= hi:
        raise ValueError(text)
    return range(lo, hi)
