"""Reads a shards folder episode by episode (never the whole dataset), and its splits."""

from __future__ import annotations

import json
from collections.abc import Iterable, Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.parquet as pq

from pandora_data import schema
from pandora_data.dataset import layout, splits
from pandora_data.dataset.stats import STAT_KEYS
from pandora_data.errors import PandoraError


class ShardReader:
    """Reads a shards folder episode by episode, never loading the whole dataset.

    Attributes:
        root: the shards folder.
        info: meta/info.json.
        stats: feature -> {"mean", "std", "min", "max", "q01" .. "q99"} float32 arrays shaped
            like the feature, plus "count" (frames); keys a stats.json lacks are left out.
    """

    def __init__(self, root: Path | str) -> None:
        self.root = Path(root)
        info_p = self.root / layout.INFO_PATH
        if not info_p.exists():
            raise PandoraError(f"{self.root}: not a shards folder (no {layout.INFO_PATH}); write one "
                               "with `pandora-data build`")
        self.info: dict = json.loads(info_p.read_text())
        version = self.info.get("codebase_version")
        if version != schema.CODEBASE_VERSION:
            raise PandoraError(f"{info_p}: unknown codebase_version {version!r}; this reader "
                               f"knows {schema.CODEBASE_VERSION!r}")
        self.features: dict[str, dict] = self.info["features"]
        self.fps = float(self.info["fps"])
        self.stats = self._load_stats()
        eps = pq.read_table(self.root / layout.EPISODES_PATH).to_pylist()
        self._episodes: list[dict] = sorted(eps, key=lambda e: e["episode_index"])
        self._file_start: dict[tuple[int, int], int] = {}
        for e in self._episodes:
            key = (e["data/chunk_index"], e["data/file_index"])
            start = self._file_start.get(key, e["dataset_from_index"])
            self._file_start[key] = min(start, e["dataset_from_index"])
        self._open: tuple[tuple[int, int], pq.ParquetFile] | None = None

    def _load_stats(self) -> dict[str, dict[str, Any]]:
        p = self.root / layout.STATS_PATH
        if not p.exists():
            return {}
        out: dict[str, dict[str, Any]] = {}
        for name, s in json.loads(p.read_text()).items():
            shape = tuple(self.features.get(name, {}).get("shape", ()))
            d: dict[str, Any] = {k: np.asarray(s[k], dtype=np.float32).reshape(shape)
                                 for k in STAT_KEYS if k in s}
            d["count"] = int(np.asarray(s.get("count", [0])).reshape(-1)[0])
            out[name] = d
        return out

    @property
    def num_episodes(self) -> int:
        return len(self._episodes)

    @property
    def num_frames(self) -> int:
        return int(self.info["total_frames"])

    def __len__(self) -> int:
        return self.num_episodes

    def episode_meta(self, i: int) -> dict:
        """Episode ``i``'s row of meta/episodes, with ``meta`` parsed from JSON."""
        e = dict(self._row(i))
        e["meta"] = json.loads(e.get("meta") or "{}")
        return e

    def song_ids(self) -> list[str]:
        return [e["song_id"] for e in self._episodes]

    @property
    def splits(self) -> dict[str, list[int]]:
        """Split name -> its episode indices, from meta/info.json ``splits``."""
        out = {}
        for name, text in (self.info.get("splits") or {}).items():
            try:
                out[name] = list(splits.parse_range(text))
            except (ValueError, AttributeError) as e:
                raise PandoraError(f"{self.root / layout.INFO_PATH}: split {name!r} is {text!r}, "
                                   "not a range 'a:b'; rebuild the shards") from e
        return out

    def split_episodes(self, split: str) -> list[int]:
        """Episode indices of ``split`` (``all``: every episode).

        Raises:
            PandoraError: the dataset has no such split (names the splits it has).
        """
        if split == splits.ALL:
            return list(range(self.num_episodes))
        have = self.splits
        if split not in have:
            raise PandoraError(f"--split {split}: {self.root} has no {split!r} episodes; its "
                               f"splits are {', '.join(have) or 'none'} (or use --split all)")
        return have[split]

    def data_file(self, i: int) -> Path:
        e = self._row(i)
        return self.root / layout.data_path(self.info, e["data/chunk_index"],
                                            e["data/file_index"])

    def _row(self, i: int) -> dict:
        if not 0 <= i < len(self._episodes):
            raise IndexError(f"episode {i} out of range (dataset has {len(self._episodes)})")
        return self._episodes[i]

    def _parquet(self, key: tuple[int, int], path: Path) -> pq.ParquetFile:
        # Keep the last file open: consecutive episodes usually share it.
        if self._open is None or self._open[0] != key:
            if self._open is not None:
                self._open[1].close()
            self._open = (key, pq.ParquetFile(path))
        return self._open[1]

    def episode(self, i: int, columns: Sequence[str] | None = None) -> dict[str, np.ndarray]:
        """Episode ``i`` as ``{feature: (n_frames, *shape)}`` arrays (scalars as ``(n,)``).

        Reads only the row groups of the episode's data file that hold its row range.
        """
        e = self._row(i)
        names = list(columns) if columns is not None else list(self.features)
        unknown = [c for c in names if c not in self.features]
        if unknown:
            raise PandoraError(f"{self.root}: unknown feature(s) {', '.join(unknown)}; "
                               f"features are: {', '.join(self.features)}")
        key = (e["data/chunk_index"], e["data/file_index"])
        pf = self._parquet(key, self.data_file(i))
        lo = e["dataset_from_index"] - self._file_start[key]
        hi = e["dataset_to_index"] - self._file_start[key]
        groups, first_row, row = [], None, 0
        for g in range(pf.metadata.num_row_groups):
            n = pf.metadata.row_group(g).num_rows
            if row < hi and row + n > lo:
                groups.append(g)
                first_row = row if first_row is None else first_row
            row += n
        table = pf.read_row_groups(groups, columns=names).slice(lo - first_row, hi - lo)
        return {n: layout.column_numpy(table.column(n), self.features[n]["shape"]) for n in names}

    def iter_episodes(self, columns: Sequence[str] | None = None
                      ) -> Iterator[dict[str, np.ndarray]]:
        """Yields every episode in order, one at a time."""
        for i in range(self.num_episodes):
            yield self.episode(i, columns)

    def windows(self, episode_indices: Iterable[int], horizon: int,
                columns: Sequence[str] | None = None, stride: int = 1
                ) -> Iterator[dict[str, np.ndarray]]:
        """Yields ``horizon``-frame windows (every ``stride`` frames) of the given episodes.

        Each window maps feature -> ``(horizon, *shape)`` plus ``episode`` and ``start`` (ints).
        """
        for i in episode_indices:
            ep = self.episode(i, columns)
            n = len(next(iter(ep.values())))
            for s in range(0, n - horizon + 1, stride):
                w: dict[str, Any] = {k: v[s:s + horizon] for k, v in ep.items()}
                w["episode"], w["start"] = i, s
                yield w

    def close(self) -> None:
        if self._open is not None:
            self._open[1].close()
            self._open = None


